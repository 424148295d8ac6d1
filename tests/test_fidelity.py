"""Defects found on unseen data (issue 25): each pinned by a test."""

from __future__ import annotations

import numpy as np
import pytest

from qcore import PCA, QPCA
from qcore.evaluation import error_curve, error_curves, memory_floats
from qcore.methods import make_estimator
from qcore.synthetic import articulated_tube_with_n_vertices, tube


def test_error_curves_of_general_quaternion_frames():
    """QPCA accepts (frames, n, 4) frames; their error curves measure the vector part, which is
    what a reconstruction returns."""
    rng = np.random.default_rng(0)
    v4 = rng.standard_normal((12, 40, 4))
    model = QPCA(n_components=5).fit(v4)
    curve = error_curve(model, v4)
    assert curve.shape == (5,) and np.all(np.diff(curve) <= 1e-12)
    rec = model.reconstruct(v4, 3)
    assert np.isclose(curve[2], np.sqrt(np.mean(np.sum((rec - v4[..., 1:]) ** 2, axis=-1))))
    cv = error_curves(QPCA(n_components=5), v4, folds=3)
    assert len(cv["test_erms"]) == 5 and all(np.isfinite(cv["test_erms"]))


@pytest.mark.parametrize("cls", [PCA, QPCA])
@pytest.mark.parametrize("scale", [1e-6, 1e-9])
def test_mass_weighted_fits_do_not_depend_on_the_scale(cls, scale):
    """The 'do not vary' test compares mass-weighted totals with mass-weighted offsets: a small
    mesh fits as a large one does (masses scale with area, so eigenvalues with scale^4)."""
    (V,), F = tube()
    frames = V[None] + 0.01 * np.random.default_rng(0).standard_normal((8,) + V.shape)
    reference = cls(n_components=3, mass="first").fit(frames, F)
    small = cls(n_components=3, mass="first").fit(frames * scale, F)
    np.testing.assert_allclose(small.eigenvalues_ / scale**4, reference.eigenvalues_, rtol=1e-6)
    points = np.broadcast_to(np.arange(4.0)[:, None, None], (4,) + V.shape) * scale  # each frame one point
    with pytest.raises(ValueError, match="do not vary"):
        cls(n_components=3).fit(points)


def test_a_fold_that_cannot_be_fitted_says_which():
    V, F = articulated_tube_with_n_vertices(200, 2, seed=0)
    with pytest.raises(ValueError, match=r"fold 2 of 2 trains on frames 0: the frames do not move.*use fewer folds"):
        error_curves(make_estimator("splocs", 2, {"n_iter": 2}), V, F, folds=2)


@pytest.mark.parametrize("method", ["splocs", "qsplocs"])
def test_memory_of_a_sparse_basis_counts_what_its_storage_holds(method):
    V, F = articulated_tube_with_n_vertices(400, 10, seed=1)
    model = make_estimator(method, 4, {"n_iter": 5, "sparsity": 2.0}).fit(V, F)
    d = model.floats_per_vertex
    rows = [int(np.any(c != 0, axis=-1).sum()) for c in model.components_]
    assert memory_floats(model) == np.cumsum([r * (d + 1) for r in rows]).tolist()
    assert memory_floats(model)[-1] < 4 * 400 * d  # sparse: less than the dense basis
    dense = PCA(n_components=4).fit(V)
    assert memory_floats(dense) == [k * 400 * 3 for k in range(1, 5)]


@pytest.mark.parametrize("method", ["splocs", "splocs_combined"])
def test_nonnegative_weights_reproduce_the_reference_convention(method):
    """With nonnegative_weights every weight is >= 0 (each update projected, the final step NNLS),
    each component's peak weight is 1, and the fit stays close to the signed one."""
    V, F = articulated_tube_with_n_vertices(400, 12, seed=2)
    signed = make_estimator(method, 4, {"n_iter": 4}).fit(V, F)
    model = make_estimator(method, 4, {"n_iter": 4, "nonnegative_weights": True}).fit(V, F)
    assert model.weights_.min() >= 0 and (signed.weights_ < 0).any()
    np.testing.assert_allclose(np.abs(model.weights_).max(axis=0)[np.abs(model.weights_).max(axis=0) > 0], 1.0)
    errors = [error_curve(m, V)[-1] for m in (signed, model)]
    assert errors[1] <= 3 * errors[0] + 1e-9


def test_nonnegative_least_squares_is_optimal():
    """The final step against scipy's NNLS on the data itself."""
    import scipy.optimize

    from qcore.sparse_estimator import nonnegative_least_squares

    rng = np.random.default_rng(3)
    U = rng.standard_normal((5, 60))
    Y = rng.standard_normal((60, 7))
    W = nonnegative_least_squares(U @ U.T, U @ Y)
    for t in range(7):
        np.testing.assert_allclose(W[:, t], scipy.optimize.nnls(U.T, Y[:, t])[0], atol=1e-8)


def test_nonnegative_weights_are_for_real_methods_and_booleans():
    V, F = articulated_tube_with_n_vertices(200, 6, seed=0)
    with pytest.raises(ValueError, match="quaternion weight has no sign"):
        make_estimator("qsplocs", 2, {"nonnegative_weights": True}).fit(V, F)
    with pytest.raises(ValueError, match="nonnegative_weights must be true or false"):
        make_estimator("splocs", 2, {"nonnegative_weights": "yes"}).fit(V, F)


def test_cli_nonnegative_weights(tmp_path):
    from service.cli import main as cli

    V, F = articulated_tube_with_n_vertices(200, 8, seed=4)
    np.savez(tmp_path / "s.npz", vertices=V, faces=F)
    assert cli(["decompose", str(tmp_path / "s.npz"), "--method", "splocs", "-k", "3", "--iterations", "2",
                "--nonnegative-weights", "--out", str(tmp_path / "o")]) == 0
    assert np.load(tmp_path / "o" / "weights.npy").min() >= 0
