"""The method names of DESIGN.md and the estimator and parameters behind each."""

from __future__ import annotations

import dataclasses
import numbers

from .params import InvalidParameterError
from .pca import PCA, QPCA
from .splocs import QSPLOCS, SPLOCS

__all__ = ["METHODS", "QUATERNION_METHODS", "SPARSE_METHODS", "method_parameters", "method_table", "make_estimator"]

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

def method_parameters(method: str) -> tuple:
    """Names of the parameters a method accepts besides the number of components: its estimator's
    table (:attr:`~qcore.params.Estimator._parameters`) without the size and the parameters that
    the method's name fixes.

    The sparse methods accept ``laplacian`` (λ1, a number or "auto") only when they have the
    Laplacian term; ``support_maps`` is what tells the variants apart, so it is fixed by the name.
    """
    return tuple(p.name for p in method_table(method))


def method_table(method: str) -> tuple:
    """The :class:`~qcore.params.Param` entries of :func:`method_parameters`, in table order; the
    default of one the method's name sets (``laplacian="auto"`` of the Laplacian variants) is that value."""
    _check_method(method)
    cls, fixed = METHODS[method]
    out = []
    for p in cls._parameters:
        if p.role in ("size", "fixed"):
            continue
        if p.name in fixed:
            p = dataclasses.replace(p, default=fixed[p.name], none=False)
        elif p.role == "term":  # the methods without that term
            continue
        out.append(p)
    return tuple(out)


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


def make_estimator(method: str, n_components=None, params: dict | None = None):
    """An unfitted estimator for ``method`` with ``n_components`` (count; energy fraction for pca/qpca);
    :class:`~qcore.params.InvalidParameterError` names a parameter it does not take."""
    _check_method(method)
    params = dict(params or {})
    allowed = method_parameters(method)
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise InvalidParameterError(unknown[0], f"unknown parameter(s) for {method}: {', '.join(unknown)}; "
                                                f"allowed: {', '.join(allowed)}")
    cls, fixed = METHODS[method]
    if method in SPARSE_METHODS and not (isinstance(n_components, numbers.Integral) and not isinstance(n_components, bool)):
        raise InvalidParameterError("n_components", f"{method} needs a number of components K, not an energy fraction")
    if params.get("laplacian", "auto") is None:
        raise InvalidParameterError("laplacian", f"laplacian (λ1) of {method} must be 'auto' or a positive number, "
                                                 "not null")
    estimator = cls(n_components=n_components, **{**fixed, **params})
    estimator._check_params()
    return estimator
