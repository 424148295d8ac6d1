"""qcore.plots: the figures of a result.json, from the result alone."""

from __future__ import annotations

import json

import pytest

from qcore.io import MeshSequence
from qcore.methods import SPARSE_METHODS
from qcore.plots import plot_convergence, plot_error_curves, plot_rate_distortion, plot_variance, write_plots
from shape_cases import SPARSE_PARAMS, data
from worker.pipeline import DecompositionSpec, decompose

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """result.json of pca, qpca (3 folds) and qsplocs_combined (no folds), as written by the pipeline."""
    out = {}
    for method in ("pca", "qpca", "qsplocs_combined"):
        v, f = data(method)
        if method in SPARSE_METHODS:
            spec = DecompositionSpec(method, n_components=3, params=dict(SPARSE_PARAMS))
        else:
            spec = DecompositionSpec(method, n_components=4, folds=3)
        folder = tmp_path_factory.mktemp(method)
        decompose(MeshSequence(v, f), spec, folder)
        out[method] = json.loads((folder / "result.json").read_text())  # from the file: a result alone
    return out


def is_png(path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG)


@pytest.mark.parametrize("method", ["pca", "qpca", "qsplocs_combined"])
def test_write_plots_writes_the_figures_that_apply(method, results, tmp_path):
    paths = write_plots(results[method], tmp_path)
    names = sorted(p.name for p in paths)
    expected = sorted((["convergence.png"] if method in SPARSE_METHODS else ["variance.png"])
                      + ["error_curves.png", "rate_distortion.png"])
    assert names == expected
    assert sorted(p.name for p in tmp_path.iterdir()) == expected  # nothing else (no temporaries)
    assert all(is_png(p) for p in paths)


def test_plots_are_deterministic(results, tmp_path):
    a = plot_error_curves(results["qpca"], tmp_path / "a.png").read_bytes()
    b = plot_error_curves(results["qpca"], tmp_path / "b.png").read_bytes()
    assert a == b


def test_rate_distortion_needs_its_table(results, tmp_path):
    assert is_png(plot_rate_distortion(results["qpca"], tmp_path / "rd.png"))
    with pytest.raises(ValueError, match="no rate_distortion table"):
        plot_rate_distortion({k: v for k, v in results["pca"].items() if k != "rate_distortion"}, tmp_path / "x.png")


def test_error_curves_overlay_several_results(results, tmp_path):
    assert is_png(plot_error_curves([results["pca"], results["qpca"]], tmp_path / "both.png"))


def test_plots_say_what_is_missing(results, tmp_path):
    with pytest.raises(ValueError, match="only pca and qpca"):
        plot_variance(results["qsplocs_combined"], tmp_path / "v.png")
    with pytest.raises(ValueError, match="only the sparse methods"):
        plot_convergence(results["pca"], tmp_path / "c.png")
    broken = {**results["pca"], "error_curves": {**results["pca"]["error_curves"], "train_erms": [1.0]}}
    with pytest.raises(ValueError, match="train_erms has 1 entries"):
        plot_error_curves(broken, tmp_path / "e.png")
    with pytest.raises(ValueError, match="error_curves is missing"):
        plot_error_curves({"method": "pca"}, tmp_path / "e.png")
    assert not list(tmp_path.iterdir())
