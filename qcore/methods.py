"""The method names of DESIGN.md and the estimator and parameters behind each."""

from __future__ import annotations

import numbers

from .pca import PCA, QPCA
from .splocs import QSPLOCS, SPLOCS

__all__ = ["METHODS", "QUATERNION_METHODS", "SPARSE_METHODS", "method_parameters", "make_estimator"]

_LAPLACIAN = {"support_maps": False, "laplacian": "auto"}
_COMBINED = {"support_maps": True, "laplacian": "auto"}

#: method name -> (estimator class, fixed constructor arguments)
METHODS = {
    "pca": (PCA, {}),
    "qpca": (QPCA, {}),
    "splocs": (SPLOCS, {}),
    "qsplocs": (QSPLOCS, {}),
    "splocs_lap": (SPLOCS, _LAPLACIAN),
    "qsplocs_lap": (QSPLOCS, _LAPLACIAN),
    "splocs_combined": (SPLOCS, _COMBINED),
    "qsplocs_combined": (QSPLOCS, _COMBINED),
}

QUATERNION_METHODS = frozenset(m for m in METHODS if m.startswith("q"))
SPARSE_METHODS = frozenset(m for m in METHODS if "splocs" in m)

_PCA_PARAMS = ("solver", "mass", "center", "subtract_mean", "align")
_SPARSE_PARAMS = ("sparsity", "d_min", "d_max", "rho", "n_iter", "n_admm_iter", "rest_shape", "init",
                  "random_state", "scale_to_box", "normalize", "nonnegative_weights", "align")


def method_parameters(method: str) -> tuple:
    """Names of the parameters a method accepts besides the number of components.

    The sparse methods accept ``laplacian`` (λ1, a number or "auto") only when they have the
    Laplacian term; ``support_maps`` is what tells the variants apart, so it is fixed by the name.
    """
    _check_method(method)
    if method not in SPARSE_METHODS:
        return _PCA_PARAMS
    return _SPARSE_PARAMS + (("laplacian",) if "laplacian" in METHODS[method][1] else ())


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


def make_estimator(method: str, n_components=None, params: dict | None = None):
    """An unfitted estimator for ``method`` with ``n_components`` (count; energy fraction for pca/qpca)."""
    _check_method(method)
    params = dict(params or {})
    allowed = method_parameters(method)
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(f"unknown parameter(s) for {method}: {', '.join(unknown)}; allowed: {', '.join(allowed)}")
    cls, fixed = METHODS[method]
    if method in SPARSE_METHODS and not (isinstance(n_components, numbers.Integral) and not isinstance(n_components, bool)):
        raise ValueError(f"{method} needs a number of components K, not an energy fraction")
    if params.get("laplacian", "auto") is None:
        raise ValueError(f"laplacian (λ1) of {method} must be 'auto' or a positive number, not null")
    estimator = cls(n_components=n_components, **{**fixed, **params})
    estimator._check_params()
    return estimator
