"""`qshape decompose`: the local CLI of DESIGN.md writes result.json and weights.npy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from service.cli import main

RESULT_KEYS = {"method", "n_vertices", "n_frames", "n_components", "params", "eigenvalues",
               "explained_variance_ratio", "error_curves", "timings"}


@pytest.fixture
def sequence_file(tmp_path, rng):
    base = rng.standard_normal((30, 3))
    vertices = (base + 0.2 * rng.standard_normal((16, 30, 3))).astype(np.float32)
    faces = np.array([[i, i + 1, i + 2] for i in range(28)])
    path = tmp_path / "seq.npz"
    np.savez(path, vertices=vertices, faces=faces)
    return path, vertices


@pytest.mark.parametrize("method, weights_shape", [("pca", (16, 4)), ("qpca", (16, 4, 4))])
def test_decompose_writes_the_contracted_artifacts(tmp_path, sequence_file, method, weights_shape):
    path, vertices = sequence_file
    out = tmp_path / method
    assert main(["decompose", str(path), "--method", method, "-k", "4", "--folds", "4", "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert RESULT_KEYS <= set(result)
    assert result["method"] == method and result["n_components"] == 4
    assert (result["n_frames"], result["n_vertices"]) == (16, 30)
    assert len(result["eigenvalues"]) == len(result["explained_variance_ratio"]) == 16
    assert result["eigenvalues"] == sorted(result["eigenvalues"], reverse=True)
    np.testing.assert_allclose(sum(result["explained_variance_ratio"]), 1.0)
    curves = result["error_curves"]
    assert curves["components"] == [1, 2, 3, 4] and curves["folds"] == 4
    assert len(curves["train_erms"]) == len(curves["test_erms"]) == len(curves["memory_floats"]) == 4
    per = 3 if method == "pca" else 4
    assert curves["memory_floats"] == [k * per * 30 for k in (1, 2, 3, 4)]
    assert result["timings"]["fit_seconds"] >= 0
    assert result["dataset_name"] == "seq"  # INPUT's name, in the figures' titles
    for figure in ("error_curves.png", "variance.png", "rate_distortion.png", "components.png"):
        assert (out / figure).read_bytes().startswith(b"\x89PNG\r\n\x1a\n"), figure
    weights = np.load(out / "weights.npy")
    assert weights.shape == weights_shape
    assert not list(out.glob(".*.tmp"))  # no temporary files left behind


def test_decompose_energy_and_mass_options(tmp_path, sequence_file):
    path, _ = sequence_file
    out = tmp_path / "e"
    assert main(["decompose", str(path), "--method", "qpca", "--energy", "0.9", "--mass", "first",
                 "--center", "mass", "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["params"]["mass"] == "first" and result["params"]["center"] == "mass"
    assert np.cumsum(result["explained_variance_ratio"])[result["n_components"] - 1] >= 0.9 - 1e-9
    assert result["error_curves"]["test_erms"] is None


def test_decompose_errors_are_readable(tmp_path, sequence_file, capsys):
    path, _ = sequence_file
    assert main(["decompose", str(tmp_path / "missing.npz"), "--method", "qpca", "-k", "2", "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    np.savez(bad, vertices=np.zeros((2, 3, 3)))
    assert main(["decompose", str(bad), "--method", "qpca", "-k", "2", "--out", str(tmp_path / "y")]) == 2
    assert "missing array(s) faces" in capsys.readouterr().err
    assert main(["decompose", str(path), "--method", "qpca", "-k", "99", "--out", str(tmp_path / "z")]) == 2
    assert "n_components" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()


def test_console_script_runs(tmp_path, sequence_file):
    path, _ = sequence_file
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, "-m", "service.cli", "decompose", str(path), "--method", "pca", "-k", "2",
                           "--out", str(out)], capture_output=True, text=True, check=True)
    summary = json.loads(proc.stdout)
    assert summary["n_components"] == 2 and (out / "result.json").exists()


def test_energy_with_folds_and_too_many_components_for_a_fold(tmp_path, sequence_file, capsys):
    path, _ = sequence_file
    out = tmp_path / "energy-folds"
    assert main(["decompose", str(path), "--method", "qpca", "--energy", "0.999999", "--folds", "4",
                 "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert len(result["error_curves"]["test_erms"]) == len(result["error_curves"]["components"])
    assert main(["decompose", str(path), "--method", "pca", "-k", "16", "--folds", "4", "--out", str(tmp_path / "k")]) == 2
    assert "training frames of a fold" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()


def test_sparse_rest_frame_with_folds_is_the_sequence_frame(tmp_path, capsys):
    """A rest frame index counts the sequence's frames in every fold: the last of 16 frames works with
    4 folds, whose training sets hold 12 frames each."""
    from qcore.synthetic import planted_deformations

    vertices, faces, _ = planted_deformations(16, nx=10, ny=10, seed=2)
    path = tmp_path / "planted.npz"
    np.savez(path, vertices=vertices, faces=faces)
    out = tmp_path / "last"
    assert main(["decompose", str(path), "--method", "splocs", "-k", "2", "--rest-shape", "15", "--folds", "4",
                 "--iterations", "1", "--admm-iterations", "2", "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["params"]["rest_shape"] == 15 and np.isfinite(result["error_curves"]["test_erms"]).all()
    assert main(["decompose", str(path), "--method", "splocs", "-k", "2", "--rest-shape", "16",
                 "--out", str(tmp_path / "outside")]) == 2
    assert "rest_shape frame index 16 is outside -16..15" in capsys.readouterr().err
    assert not (tmp_path / "outside").exists()
