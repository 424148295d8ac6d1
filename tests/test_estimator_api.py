"""The estimators are scikit-learn estimators, and their parameter tables agree with them.

Every method of ``qcore.methods.METHODS`` is built with every parameter changed from its default
and cloned (``sklearn.base.clone``); ``get_params``/``set_params``/``repr`` work from the
constructor; a model that is not fitted raises ``NotFittedError`` (and ``hasattr`` says False);
arguments after ``n_components`` are keyword-only; the ``_parameters`` table matches the
constructor's signature; a bad value of each parameter raises ``InvalidParameterError`` naming it.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from sklearn.base import BaseEstimator, clone
from sklearn.exceptions import NotFittedError

from qcore import PCA, QPCA, QSPLOCS, SPLOCS
from qcore.methods import METHODS, make_estimator, method_parameters, method_table
from qcore.params import InvalidParameterError

ESTIMATORS = [PCA, QPCA, SPLOCS, QSPLOCS]

#: a value other than the default for every parameter (valid for every estimator that has it)
CHANGED = {
    "n_components": 3,
    "solver": "snapshots",
    "mass": "first",
    "center": "mass",
    "subtract_mean": True,
    "align": "rigid",
    "sparsity": 1.5,
    "laplacian": 2.0,
    "support_maps": False,
    "d_min": 0.1,
    "d_max": 0.5,
    "rho": 5.0,
    "n_iter": 2,
    "n_admm_iter": 7,
    "rest_shape": "mean",
    "init": "random",
    "random_state": 42,
    "scale_to_box": False,
    "normalize": False,
    "nonnegative_weights": True,
}

#: a value each parameter refuses (before any data are seen)
BAD = {
    "n_components": 0,
    "solver": "magic",
    "mass": "heaviest",
    "center": "middle",
    "subtract_mean": "yes",
    "align": "affine",
    "sparsity": -1.0,
    "laplacian": "lots",
    "support_maps": "on",
    "d_min": -0.1,
    "d_max": float("inf"),
    "rho": 1e-300,
    "n_iter": -1,
    "n_admm_iter": 0,
    "rest_shape": "middle",
    "init": "zeros",
    "random_state": -1,
    "scale_to_box": "no",
    "normalize": 0,
    "nonnegative_weights": "yes",
}


def _changed(cls) -> dict:
    params = {p.name: CHANGED[p.name] for p in cls._parameters}
    if cls is QSPLOCS:
        params["nonnegative_weights"] = False  # a quaternion weight has no sign: its default is the only value
    return params


def _built(method):
    """An estimator of ``method`` with every parameter it takes changed from its default."""
    cls, fixed = METHODS[method]
    params = {name: CHANGED[name] for name in method_parameters(method)}
    if cls is QSPLOCS:
        params.pop("nonnegative_weights")
    n = 3 if method.endswith("pca") else 4
    return make_estimator(method, n, params)


def test_every_value_differs_from_its_default():
    for cls in ESTIMATORS:
        for p in cls._parameters:
            assert CHANGED[p.name] != p.default and BAD[p.name] != p.default, (cls.__name__, p.name)


@pytest.mark.parametrize("method", METHODS)
def test_clone_round_trips_every_method(method):
    est = _built(method)
    assert isinstance(est, BaseEstimator)
    copy = clone(est)
    assert copy is not est and type(copy) is type(est)
    assert copy.get_params() == est.get_params()
    for name, value in est.get_params().items():
        default = type(est).parameter(name).default
        if name in method_parameters(method) and name != "nonnegative_weights":
            assert value != default, name
    copy._check_params()


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_clone_keeps_every_changed_parameter(cls):
    params = _changed(cls)
    est = cls(**params)
    assert clone(est).get_params() == params
    rng = np.random.default_rng(0)
    gen = cls(random_state=rng) if "random_state" in params else None
    if gen is not None:  # a numpy Generator is a parameter too; clone copies it
        assert isinstance(clone(gen).random_state, np.random.Generator)


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_set_params_then_get_params(cls):
    est = cls()
    params = _changed(cls)
    assert est.set_params(**params) is est
    assert est.get_params() == params
    assert est.get_params(deep=False) == params
    with pytest.raises(ValueError, match="Invalid parameter"):
        est.set_params(no_such_parameter=1)


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_repr_shows_the_parameters_that_differ(cls):
    text = repr(cls(3, align="rigid"))
    assert text.startswith(f"{cls.__name__}(") and "align='rigid'" in text and "n_components=3" in text
    assert repr(cls()) == f"{cls.__name__}()"


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_not_fitted_estimators_raise_not_fitted_error(cls):
    est = cls(2)
    v = np.random.default_rng(0).standard_normal((4, 10, 3))
    with pytest.raises(NotFittedError, match=f"this {cls.__name__} is not fitted yet"):
        est.transform(v)
    weights = np.zeros((4, 2, 4)) if cls in (QPCA, QSPLOCS) else np.zeros((4, 2))
    with pytest.raises(NotFittedError, match="not fitted"):
        est.inverse_transform(weights)
    assert issubclass(NotFittedError, ValueError) and issubclass(NotFittedError, AttributeError)


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_fitted_attributes_do_not_exist_before_fit(cls):
    est = cls(3)
    for name in ("components_", "weights_", "n_components_"):
        assert not hasattr(est, name), name
    assert not [name for name in vars(est) if name.endswith("_")]


def test_hasattr_of_qpca_components_is_false_and_fit_sets_it():
    assert hasattr(QPCA(3), "components_") is False
    model = QPCA(3).fit(np.random.default_rng(1).standard_normal((6, 12, 3)))
    assert model.components_.shape == (3, 12, 4)


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_arguments_after_n_components_are_keyword_only(cls):
    second = cls._parameters[1]
    with pytest.raises(TypeError):
        cls(3, second.default)
    signature = inspect.signature(cls.__init__)
    kinds = [p.kind for name, p in signature.parameters.items() if name not in ("self", "n_components")]
    assert set(kinds) == {inspect.Parameter.KEYWORD_ONLY}


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_the_table_agrees_with_the_constructor(cls):
    signature = inspect.signature(cls.__init__).parameters
    table = {p.name: p for p in cls._parameters}
    assert len(table) == len(cls._parameters), "a parameter is declared twice"
    assert set(table) == set(signature) - {"self"}
    for name, p in table.items():
        assert signature[name].default == p.default or (signature[name].default is None and p.default is None), name
        assert p.doc, name
    assert cls._get_param_names() == [p.name for p in cls._parameters]


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_the_table_defaults_are_valid(cls):
    cls()._check_params()
    cls(**_changed(cls))._check_params()


@pytest.mark.parametrize("cls", ESTIMATORS)
def test_a_bad_value_of_each_parameter_names_it(cls):
    for p in cls._parameters:
        est = cls(**{p.name: BAD[p.name]})
        with pytest.raises(InvalidParameterError) as info:
            est._check_params()
        assert info.value.param == p.name, (p.name, str(info.value))
        assert str(info.value).startswith(p.name), str(info.value)
        assert isinstance(info.value, ValueError)


def test_cross_parameter_rules_name_a_parameter():
    with pytest.raises(InvalidParameterError, match="d_min must be smaller than d_max") as info:
        SPLOCS(3, d_min=0.7, d_max=0.6)._check_params()
    assert info.value.param == "d_min"
    with pytest.raises(InvalidParameterError, match="no sign") as info:
        QSPLOCS(3, nonnegative_weights=True)._check_params()
    assert info.value.param == "nonnegative_weights"


def test_make_estimator_errors_name_the_parameter():
    with pytest.raises(InvalidParameterError, match="unknown parameter") as info:
        make_estimator("splocs", 3, {"laplacian": 1.0})
    assert info.value.param == "laplacian"
    with pytest.raises(InvalidParameterError, match="energy fraction") as info:
        make_estimator("qsplocs", 0.9)
    assert info.value.param == "n_components"
    with pytest.raises(InvalidParameterError) as info:
        QPCA(40).check_sizes(10, 30)
    assert info.value.param == "n_components"
    with pytest.raises(InvalidParameterError) as info:
        SPLOCS(3, rest_shape=12).check_sizes(10, 30)
    assert info.value.param == "rest_shape"


@pytest.mark.parametrize("method", METHODS)
def test_method_tables_are_the_estimator_tables(method):
    cls, fixed = METHODS[method]
    names = {p.name for p in cls._parameters if p.role not in ("size", "fixed")}
    taken = set(method_parameters(method))
    assert taken <= names and names - taken <= {"laplacian"}
    for p in method_table(method):
        assert p.default == fixed.get(p.name, cls.parameter(p.name).default)


def test_invalid_parameter_errors_pickle_with_their_name():
    import pickle

    err = pickle.loads(pickle.dumps(InvalidParameterError("rho", "rho must be positive")))
    assert err.param == "rho" and str(err) == "rho must be positive"
