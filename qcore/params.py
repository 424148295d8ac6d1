"""The parameter tables of the estimators: each parameter declared once, everything else derived.

Every estimator class declares ``_parameters``, a tuple of :class:`Param` (in the style of
scikit-learn's ``_parameter_constraints``): the name, what values it takes (kind, bounds, words),
the default and a one-line doc citing the thesis.  From the table come

* the validation (:func:`check_params`, which :class:`Estimator` runs as ``_check_params``; the
  few rules that tie two parameters together stay explicit in each estimator's
  ``_check_cross_params``), raising :class:`InvalidParameterError`, which names the parameter;
* ``get_params``/``set_params``/``repr``/``sklearn.base.clone`` (:class:`Estimator` is a
  ``sklearn.base.BaseEstimator`` whose parameter names are the table's);
* the method registry's accepted parameters (:func:`qcore.methods.method_parameters`);
* the service's request models, their bounds and OpenAPI descriptions (``service.schemas``) and
  the method flags of ``qshape decompose``/``submit`` (``service.cli``).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.exceptions import NotFittedError

__all__ = ["Param", "InvalidParameterError", "NotFittedError", "Estimator", "check_params", "check_value",
           "ROLES", "STABLE_RANGE"]

#: where a parameter lives outside the estimator: ``"param"`` a method parameter (a job's ``params``,
#: a method flag), ``"size"`` the number of components (a job's n_components/energy, ``-k``/``--energy``),
#: ``"top"`` a top-level field of a job request (``mass``, ``center``), ``"fixed"`` fixed by the
#: method name (``support_maps``, which tells the sparse variants apart), ``"term"`` a parameter of
#: the methods whose name switches its term on (``laplacian``: the ``*_lap`` and ``*_combined``
#: methods take it, with the value the name fixes as its default), not of the others
ROLES = ("param", "size", "top", "fixed", "term")

#: why a strength or penalty has bounds: beyond them the fit's arithmetic overflows
STABLE_RANGE = "the range in which the iterations' arithmetic stays finite"


class InvalidParameterError(ValueError):
    """A parameter value an estimator does not accept; ``param`` is the parameter's name (a
    ``ValueError``: exit 2 on the command line, a 422 naming the field in the service)."""

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param

    def __reduce__(self):  # picklable across processes with its name
        return type(self), (self.param, str(self))


@dataclass(frozen=True)
class Param:
    """One parameter of an estimator.

    ``kind`` is ``"int"``, ``"real"`` (finite), ``"bool"`` or ``"choice"`` (one of ``choices``);
    an int or real also accepts the words in ``choices`` and, with ``none``, None.  A number's
    domain starts at ``low`` (0 or 1; ``low_open``: strictly above it), and it must lie in the range
    ``[floor, high]`` (``floor`` defaults to ``low``; ``why`` says why the range, in messages).
    ``accept(value)`` admits what the kinds do not describe (an (n, 3) array of positions, a numpy
    Generator): True to accept, False to refuse with the usual message; it may raise its own
    :class:`InvalidParameterError`.  ``what`` replaces the generated description of the values.
    ``flag`` is the command-line flag when it is not ``--name-with-dashes`` (``--no-name`` for a
    boolean that defaults to True).
    """

    name: str
    kind: str
    default: Any
    doc: str
    low: Optional[float] = None
    low_open: bool = False
    floor: Optional[float] = None
    high: Optional[float] = None
    choices: tuple = ()
    none: bool = False
    role: str = "param"
    why: str = ""
    accept: Optional[Callable[[Any], bool]] = None
    what: str = ""
    flag: str = ""

    def __post_init__(self):
        assert self.kind in ("int", "real", "bool", "choice"), self.kind
        assert self.role in ROLES, self.role
        assert self.low in (None, 0, 1), self.low

    @property
    def description(self) -> str:
        """The values it takes, for a message: "a positive integer", "one of ('auto', ...)"."""
        if self.what:
            return self.what
        if self.kind == "bool":
            return "true or false"
        if self.kind == "choice":
            return f"one of {self.choices}"
        number = "integer" if self.kind == "int" else "number"
        adjective = ""
        if self.low is not None:
            adjective = "positive " if (self.low_open or self.low == 1) else "non-negative "
        text = f"{'' if self.kind == 'int' else 'finite '}{adjective}{number}"
        text = ("an " if text[0] in "aeiou" else "a ") + text
        words = [repr(w) for w in self.choices] + [text]
        if self.none:
            words.insert(0, "None")
        return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"

    @property
    def bounds(self) -> dict:
        """The number's bounds as pydantic's ``ge``/``gt``/``le`` (empty for other kinds)."""
        if self.kind not in ("int", "real"):
            return {}
        out = {}
        if self.floor is not None:
            out["ge"] = self.floor
        elif self.low is not None:
            out["gt" if self.low_open else "ge"] = self.low
        if self.high is not None:
            out["le"] = self.high
        return out

    @property
    def cli_flag(self) -> str:
        if self.flag:
            return self.flag
        dashed = self.name.replace("_", "-")
        return f"--no-{dashed}" if self.kind == "bool" and self.default is True else f"--{dashed}"

    def error(self, value) -> InvalidParameterError:
        return InvalidParameterError(self.name, f"{self.name} must be {self.description}, got {value!r}")

    def range_error(self, value) -> InvalidParameterError:
        why = f" ({self.why})" if self.why else ""
        if self.floor is None and self.low_open:
            return InvalidParameterError(self.name, f"{self.name} must be at most {self.high:g}{why}, got {value!r}")
        low = self.floor if self.floor is not None else (self.low or 0)
        top = f" and {self.high:g}" if self.high is not None else ""
        return InvalidParameterError(self.name, f"{self.name} must be {'between ' if top else 'at least '}{low:g}{top}"
                                                f"{why}, got {value!r}")


def _is_number(value, kind: str) -> bool:
    base = numbers.Integral if kind == "int" else numbers.Real
    return isinstance(value, base) and not isinstance(value, (bool, np.bool_))


def check_value(p: Param, value) -> None:
    """Raise :class:`InvalidParameterError` unless ``value`` is one that ``p`` takes."""
    if value is None and p.none:
        return
    if isinstance(value, str) and value in p.choices:
        return
    if p.kind == "bool":
        if isinstance(value, (bool, np.bool_)):
            return
    elif p.kind in ("int", "real") and _is_number(value, p.kind):
        v = float(value) if p.kind == "real" else value
        in_domain = p.low is None or (v > p.low if p.low_open else v >= p.low)
        if np.isfinite(v) and in_domain:
            if (p.floor is not None and v < p.floor) or (p.high is not None and v > p.high):
                raise p.range_error(value)
            return
    if p.accept is not None and not isinstance(value, (str, bool, np.bool_)) and p.accept(value):
        return
    raise p.error(value)


def check_params(estimator, table) -> None:
    """Check every parameter of ``estimator`` against its entry of ``table``."""
    for p in table:
        check_value(p, getattr(estimator, p.name))


class Estimator(BaseEstimator):
    """A scikit-learn estimator whose parameters are its class's ``_parameters`` table.

    ``get_params``, ``set_params``, ``repr`` and ``sklearn.base.clone`` work from the constructor,
    which stores every argument unchanged under its own name; ``_check_params`` validates them
    (the table, then :meth:`_check_cross_params`), and ``_check_fitted`` raises scikit-learn's
    ``NotFittedError`` (a ValueError and an AttributeError: ``hasattr(model, "components_")`` is
    False before ``fit``).
    """

    _parameters: tuple = ()

    @classmethod
    def _get_param_names(cls):
        return [p.name for p in cls._parameters]

    @classmethod
    def parameter(cls, name: str) -> Param:
        """The table entry of a parameter."""
        for p in cls._parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    def _check_params(self) -> None:
        check_params(self, self._parameters)
        self._check_cross_params()

    def _check_cross_params(self) -> None:
        """The rules that relate two parameters (none by default)."""

    def _check_fitted(self) -> None:
        if not self.__sklearn_is_fitted__():
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call fit(vertices, faces) first")

    def __sklearn_is_fitted__(self) -> bool:
        return "n_components_" in vars(self)
