"""Data-driven checks on horse-gallop (shared/datasets), the thesis's sequence of chapter 6."""

from __future__ import annotations

import numpy as np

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
