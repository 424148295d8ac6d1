"""api-schema/result.schema.json against real result.json output of every method."""

from __future__ import annotations

import copy
import json

import jsonschema
import pytest

from conftest import REPO
from qcore.io import MeshSequence
from qcore.methods import METHODS, SPARSE_METHODS
from shape_cases import SPARSE_PARAMS, data
from worker.pipeline import DecompositionSpec, decompose

SCHEMA = json.loads((REPO / "api-schema" / "result.schema.json").read_text())


@pytest.fixture(scope="module")
def validator():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    return jsonschema.Draft202012Validator(SCHEMA, format_checker=jsonschema.FormatChecker())


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """result.json of every method: half of them with cross-validation, half without."""
    out = {}
    for i, method in enumerate(METHODS):
        v, f = data(method)
        folds = 2 if i % 2 else None
        if method in SPARSE_METHODS:
            spec = DecompositionSpec(method, n_components=3, folds=folds, params=dict(SPARSE_PARAMS))
        elif method == "qpca":
            spec = DecompositionSpec(method, energy=0.99, folds=folds, params={"mass": "median", "center": "mass"})
        else:
            spec = DecompositionSpec(method, n_components=4, folds=folds)
        folder = tmp_path_factory.mktemp(method)
        decompose(MeshSequence(v, f), spec, folder)
        out[method] = json.loads((folder / "result.json").read_text())
    return out


def errors(validator, instance) -> list[str]:
    return [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(instance)]


@pytest.mark.parametrize("method", list(METHODS))
def test_real_results_validate(method, results, validator):
    assert errors(validator, results[method]) == []


@pytest.mark.parametrize("method", ["pca", "splocs_lap"])
@pytest.mark.parametrize("key", ["method", "n_components", "params", "error_curves", "timings"])
def test_contract_keys_are_required(method, key, results, validator):
    broken = copy.deepcopy(results[method])
    del broken[key]
    assert errors(validator, broken)


def test_the_schema_tells_the_methods_apart(results, validator):
    pca, lap = results["pca"], results["splocs_lap"]
    assert errors(validator, {**pca, "history": lap["history"]})  # pca has no history
    assert errors(validator, {k: v for k, v in pca.items() if k != "eigenvalues"})
    assert errors(validator, {k: v for k, v in lap.items() if k != "history"})
    assert errors(validator, {**lap, "eigenvalues": [1.0]})
    assert errors(validator, {**lap, "method": "splocs"})  # plain splocs has no Laplacian term
    assert errors(validator, {**lap, "method": "qsplocs_lap"})  # quaternion flag contradicts
    assert errors(validator, {**pca, "method": "kpca"})
    assert errors(validator, {**pca, "params": {**pca["params"], "bogus": 1}})
    curves = pca["error_curves"]
    assert errors(validator, {**pca, "error_curves": {**curves, "train_erms": [-1.0] * len(curves["train_erms"])}})
    assert errors(validator, {**pca, "error_curves": {**curves, "folds": None, "test_erms": [0.1]}})
    assert errors(validator, {**pca, "more": "welcome"}) == []  # more keys are welcome
    assert pca["dataset_name"] is None  # decompose() without a name
    assert errors(validator, {**pca, "dataset_name": "horse-gallop"}) == []
    assert errors(validator, {**pca, "dataset_name": 3})


def test_optional_compression_block_validates(results, validator):
    from qcore.shape_space import ShapeSpace
    from shape_cases import fitted

    model, v, f = fitted("qpca")
    block = ShapeSpace.from_model("qpca", model, faces=f).compression(v.shape[0])
    assert errors(validator, {**results["qpca"], "compression": block}) == []
