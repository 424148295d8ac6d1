"""Data-driven checks on horse-gallop (shared/datasets), the thesis's sequence of chapter 6."""

from __future__ import annotations

import numpy as np
import pytest

from qcore import PCA, QPCA
from qcore.evaluation import error_curve, error_curves


def test_qpca_error_is_at_most_pca_error_for_every_k(horse):
    vertices, faces = horse
    q = error_curve(QPCA(n_components=20).fit(vertices), vertices)
    p = error_curve(PCA(n_components=20).fit(vertices), vertices)
    assert q.shape == p.shape == (20,)
    assert np.all(q <= p), f"QPCA worse than PCA at K = {np.flatnonzero(q > p) + 1}"


def test_qpca_test_error_beats_pca_under_cross_validation(horse):
    """Figure 6.2(b): on unseen frames (5-fold) QPCA reconstructs better at the same K."""
    vertices, faces = horse
    q = error_curves(QPCA(n_components=10), vertices, folds=5, seed=0)
    p = error_curves(PCA(n_components=10), vertices, folds=5, seed=0)
    assert np.all(np.array(q["test_erms"]) < np.array(p["test_erms"]))


def test_mass_weighted_qpca_runs_on_the_real_mesh(horse):
    vertices, faces = horse
    model = QPCA(n_components=5, mass="median", center="mass").fit(vertices, faces)
    U = model.basis
    G = U.H @ (U * model.masses_[:, None])
    assert np.abs(G.z1 - np.eye(5)).max() < 1e-9 and np.abs(G.z2).max() < 1e-9


# ---- the sparse methods (chapter 7) ----------------------------------------------------------

from qcore.methods import make_estimator  # noqa: E402
from qcore.operators import cotangent_laplacian  # noqa: E402


@pytest.fixture(scope="module")
def sparse_models(horse):
    vertices, faces = horse
    names = ["splocs", "qsplocs", "splocs_lap", "qsplocs_lap", "splocs_combined", "qsplocs_combined"]
    return {name: make_estimator(name, 10).fit(vertices, faces) for name in names}


def laplacian_energy(model, faces):
    L = cotangent_laplacian(model.rest_shape_, faces)
    U = model.components_
    return sum(float(np.vdot(U[k], L @ U[k])) for k in range(len(U)))


@pytest.mark.parametrize("real, quat", [("splocs", "qsplocs"), ("splocs_lap", "qsplocs_lap"), ("splocs_combined", "qsplocs_combined")])
def test_quaternion_sparse_methods_reach_lower_error(horse, sparse_models, real, quat):
    vertices, _ = horse
    assert error_curve(sparse_models[quat], vertices)[-1] < error_curve(sparse_models[real], vertices)[-1]


@pytest.mark.parametrize("plain, lap", [("splocs", "splocs_lap"), ("qsplocs", "qsplocs_lap"),
                                        ("splocs", "splocs_combined"), ("qsplocs", "qsplocs_combined")])
def test_laplacian_variants_have_lower_laplacian_energy(horse, sparse_models, plain, lap):
    _, faces = horse
    assert laplacian_energy(sparse_models[lap], faces) < laplacian_energy(sparse_models[plain], faces)
