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
