"""The method names of DESIGN.md and the estimator and parameters behind each."""

from __future__ import annotations

from .pca import PCA, QPCA

__all__ = ["METHODS", "QUATERNION_METHODS", "method_parameters", "make_estimator"]

#: method name -> (estimator class, fixed constructor arguments)
METHODS = {
    "pca": (PCA, {}),
    "qpca": (QPCA, {}),
}

QUATERNION_METHODS = frozenset(m for m in METHODS if m.startswith("q"))

_PCA_PARAMS = ("solver", "mass", "center", "subtract_mean")


def method_parameters(method: str) -> tuple:
    """Names of the parameters a method accepts besides the number of components."""
    _check_method(method)
    return _PCA_PARAMS


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


def make_estimator(method: str, n_components=None, params: dict | None = None):
    """An unfitted estimator for ``method`` with ``n_components`` (count or energy fraction)."""
    _check_method(method)
    params = dict(params or {})
    allowed = method_parameters(method)
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(f"unknown parameter(s) for {method}: {', '.join(unknown)}; allowed: {', '.join(allowed)}")
    cls, fixed = METHODS[method]
    estimator = cls(n_components=n_components, **fixed, **params)
    estimator._check_params()
    return estimator
