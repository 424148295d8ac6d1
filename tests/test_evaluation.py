"""The error curves from one Gram matrix against the reference that refits every fold.

Pins the equalities of :mod:`qcore.evaluation`: a fold's Gram matrix is a block of the full one
(the fold's mean frame removed in Gram space), a held-out frame's weights on the fold's basis
follow from the Gram block between it and the training frames (4.9, 4.15, 4.17), and dropping
the real part of a quaternion reconstruction (section 4.3) is a quadratic form in the weights.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

from qcore.evaluation import error_curves, fold_of_frame, gram_error_curves, kfold_splits, refit_error_curves
from qcore.pca import PCA, QPCA
from qcore.synthetic import articulated_tube


@pytest.fixture(scope="module")
def frames():
    v, faces = articulated_tube(frames=22, seed=3)[:2]
    noise = 1e-3 * np.random.default_rng(7).standard_normal(v.shape)  # full rank: no error is at rounding level
    return v + noise, faces


CASES = [(cls, mass, center, mean, k) for cls, mass, center, mean, k in
         itertools.product([PCA, QPCA], [None, "median"], ["centroid", "mass"], [False, True], [5, 0.97])
         if not (center == "mass" and mass is None)]


@pytest.mark.parametrize("cls, mass, center, mean, k", CASES)
@pytest.mark.parametrize("folds", [None, 4])
def test_gram_curves_equal_the_refit_curves(frames, cls, mass, center, mean, k, folds):
    v, faces = frames
    est = cls(n_components=k, mass=mass, center=center, subtract_mean=mean)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        reference = refit_error_curves(est, v, faces, folds=folds, seed=2)
        model = cls(**est.get_params()).fit(v, faces)
        fast = gram_error_curves(est, v, faces, folds=folds, seed=2, model=model)
    assert fast["components"] == reference["components"]
    np.testing.assert_allclose(fast["train_erms"], reference["train_erms"], rtol=1e-9)
    if folds is None:
        assert fast["test_erms"] is None and fast["fold_of_frame"] is None
    else:
        np.testing.assert_allclose(fast["test_erms"], reference["test_erms"], rtol=1e-9)
        assert fast["fold_of_frame"] == reference["fold_of_frame"]
    assert fast["memory_floats"] == reference["memory_floats"]


def test_gram_curves_fit_nothing_and_reuse_the_fits_gram_matrix(frames, monkeypatch):
    v, faces = frames
    model = QPCA(n_components=4).fit(v, faces)
    est = QPCA(n_components=4)

    def no_fit(*args, **kwargs):
        raise AssertionError("the Gram path must not fit")

    monkeypatch.setattr(QPCA, "fit", no_fit)
    monkeypatch.setattr(QPCA, "centred_gram", no_fit)  # the fit's own Gram matrix is reused
    curves = error_curves(est, v, faces, folds=3, model=model)
    assert len(curves["test_erms"]) == 4


def test_held_out_error_exceeds_training_error_and_both_fall_with_k(frames):
    v, faces = frames
    curves = gram_error_curves(QPCA(n_components=6), v, faces, folds=4)
    train, test = np.array(curves["train_erms"]), np.array(curves["test_erms"])
    assert (np.diff(train) < 0).all() and (np.diff(test) <= 1e-12).all()
    assert (test > train).all()


def test_fold_of_frame_is_the_splits(frames):
    f = len(frames[0])
    owner = np.array(fold_of_frame(f, 4, seed=5))
    for i, (train, test) in enumerate(kfold_splits(f, 4, seed=5)):
        assert (owner[test] == i).all() and (owner[train] != i).all()


@pytest.mark.parametrize("cls", [PCA, QPCA])
def test_spectrum_from_the_fits_gram_matrix_is_the_spectrum_of_the_frames(frames, cls):
    v, faces = frames
    model = cls(n_components=3, mass="median").fit(v, faces)
    np.testing.assert_allclose(model.spectrum(), model.spectrum(v, faces), rtol=1e-12, atol=1e-12 * model.spectrum()[0])
    np.testing.assert_allclose(model.spectrum()[:3], model.eigenvalues_, rtol=1e-10)


def test_a_covariance_fit_keeps_no_gram_matrix_and_says_so(frames):
    v, faces = frames
    model = PCA(n_components=2, solver="covariance").fit(v[:, :20], None)
    assert model.gram_ is None
    with pytest.raises(ValueError, match="covariance solver"):
        model.spectrum()
    # the curves still come from one Gram matrix, made once from the frames
    fast = gram_error_curves(PCA(n_components=2, solver="covariance"), v[:, :20], folds=3, model=model)
    ref = refit_error_curves(PCA(n_components=2, solver="covariance"), v[:, :20], folds=3)
    np.testing.assert_allclose(fast["test_erms"], ref["test_erms"], rtol=1e-9)


@pytest.mark.parametrize("mean", [False, True])
def test_folds_solved_by_krylov_from_the_fits_eigenvectors_equal_the_refit_curves(frames, monkeypatch, mean):
    """Where QPCA's eigensolver is the Krylov one, each fold starts from the fit's eigenvectors on
    its training frames when the fit's Gram matrix is the folds' (no mean frame subtracted); the
    curves stay those of the refit path (which starts from random)."""
    from qcore import qlinalg

    v, faces = frames
    est = QPCA(n_components=2, mass="median", subtract_mean=mean)
    reference = refit_error_curves(est, v, faces, folds=4, seed=2)
    monkeypatch.setattr(qlinalg, "KRYLOV_MIN_SIZE", 8)
    starts = []
    real = qlinalg._krylov_top
    monkeypatch.setattr(qlinalg, "_krylov_top", lambda H, k, start=None: starts.append(start) or real(H, k, start))
    model = QPCA(**est.get_params()).fit(v, faces)
    fast = gram_error_curves(est, v, faces, folds=4, seed=2, model=model)
    assert len(starts) == 5 and starts[0] is None  # the fit's own solve
    if mean:  # a Gram matrix of frames centred by each fold's own mean: made anew, no start
        assert all(s is None for s in starts[1:])
    else:
        assert all(s is not None and s.shape == (16 + (i > 1), 2) for i, s in enumerate(starts[1:]))
    np.testing.assert_allclose(fast["train_erms"], reference["train_erms"], rtol=1e-9)
    np.testing.assert_allclose(fast["test_erms"], reference["test_erms"], rtol=1e-9)


def test_a_model_of_other_frames_is_no_start_for_the_folds(frames):
    """A model fitted on other frames (its Gram matrix not reused) gives the folds nothing: the
    curves are those without a model."""
    v, faces = frames
    est = QPCA(n_components=3, subtract_mean=True)
    other = QPCA(n_components=3, subtract_mean=True).fit(v[:8])
    with_model = gram_error_curves(est, v, None, folds=3, model=other)
    without = gram_error_curves(est, v, None, folds=3)
    np.testing.assert_allclose(with_model["test_erms"], without["test_erms"], rtol=1e-12)
