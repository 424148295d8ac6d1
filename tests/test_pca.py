"""PCA and QPCA: the properties of thesis chapter 4 on small synthetic data."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.exceptions import NotFittedError

from qcore import PCA, QPCA, QArray
from qcore.evaluation import error_curve
from qcore.metrics import e_rms
from qcore.quaternion import pure, random_unit_quaternions, vector_part
from qcore.rigid import apply_rigid_motions, optimal_right_quaternion, random_rigid_motions, right_multiply


def random_sequence(rng, frames=12, n=40):
    base = rng.standard_normal((n, 3))
    return base + 0.3 * rng.standard_normal((frames, n, 3))


def quaternion_identity_error(U: QArray, masses=None) -> float:
    G = U.H @ (U if masses is None else U * masses[:, None])
    return max(np.abs(G.z1 - np.eye(G.shape[0])).max(), np.abs(G.z2).max())


@pytest.mark.parametrize("cls", [PCA, QPCA])
@pytest.mark.parametrize("solver", ["snapshots", "covariance"])
def test_full_rank_reconstruction_is_exact(cls, solver, rng):
    v = random_sequence(rng)
    model = cls(solver=solver).fit(v)
    assert model.n_components_ == v.shape[0]
    rec = model.inverse_transform(model.weights_, model.centroids_)
    np.testing.assert_allclose(rec, v, atol=1e-10)
    np.testing.assert_allclose(model.transform(v), model.weights_, atol=1e-10)


def test_qpca_basis_is_orthonormal(rng):
    v = random_sequence(rng, frames=15, n=60)
    model = QPCA(n_components=10).fit(v)
    assert quaternion_identity_error(model.basis) < 1e-12


def test_pca_basis_is_orthonormal(rng):
    v = random_sequence(rng, frames=15, n=60)
    model = PCA(n_components=10).fit(v)
    U = model.components_.reshape(10, -1)
    np.testing.assert_allclose(U @ U.T, np.eye(10), atol=1e-12)


@pytest.mark.parametrize("cls", [PCA, QPCA])
def test_mass_weighted_basis_is_m_orthonormal_and_exact(cls, rng):
    v = random_sequence(rng, frames=10, n=30)
    masses = rng.uniform(0.1, 2.0, size=30)
    model = cls(mass=masses, center="mass").fit(v)
    if cls is QPCA:
        assert quaternion_identity_error(model.basis, masses) < 1e-12
    else:
        U = model.components_.reshape(model.n_components_, -1)
        np.testing.assert_allclose((U * np.repeat(masses, 3)) @ U.T, np.eye(model.n_components_), atol=1e-12)
    np.testing.assert_allclose(model.inverse_transform(model.weights_, model.centroids_), v, atol=1e-10)
    np.testing.assert_allclose(model.centroids_, np.einsum("v,fvd->fd", masses, v) / masses.sum())


@pytest.mark.parametrize("cls", [PCA, QPCA])
@pytest.mark.parametrize("weighted", [False, True])
def test_snapshots_and_covariance_agree(cls, weighted, rng):
    v = random_sequence(rng, frames=9, n=25)
    masses = rng.uniform(0.5, 1.5, size=25) if weighted else None
    a = cls(n_components=6, solver="snapshots", mass=masses).fit(v)
    b = cls(n_components=6, solver="covariance", mass=masses).fit(v)
    np.testing.assert_allclose(a.eigenvalues_, b.eigenvalues_, rtol=1e-10)
    Pa, Pb = a.projector(), b.projector()
    if cls is QPCA:
        assert Pa.allclose(Pb, rtol=0, atol=1e-10)
    else:
        np.testing.assert_allclose(Pa, Pb, atol=1e-10)
    # the phase convention makes the components themselves agree, not only their span
    np.testing.assert_allclose(a.components_, b.components_, atol=1e-8)
    np.testing.assert_allclose(a.weights_, b.weights_, atol=1e-8)


def test_right_multiplication_leaves_qpca_unchanged(rng):
    """(4.25): frames y_i q_i give the same covariance, eigenvalues and projector."""
    v = random_sequence(rng, frames=10, n=30)
    v = v - v.mean(axis=1, keepdims=True)
    q = random_unit_quaternions(10, rng)
    moved = right_multiply(v, q)
    a = QPCA(n_components=7, center="none").fit(v)
    b = QPCA(n_components=7, center="none").fit(moved)
    np.testing.assert_allclose(a.eigenvalues_, b.eigenvalues_, rtol=1e-10)
    assert a.projector().allclose(b.projector(), rtol=0, atol=1e-10)
    # PCA on the right-multiplied frames' vector parts has no such invariance
    pa = PCA(n_components=7, center="none").fit(v)
    pb = PCA(n_components=7, center="none").fit(moved[..., 1:])
    assert not np.allclose(pa.eigenvalues_, pb.eigenvalues_, rtol=1e-3)


def test_rigid_copies_need_nine_real_and_three_quaternion_components(rng):
    """Section 6.3.1: 100 randomly rotated and translated copies of one centred frame."""
    frame = rng.standard_normal((50, 3))
    frame -= frame.mean(axis=0)
    q, t = random_rigid_motions(100, translation_scale=5.0, rng=rng)
    copies = apply_rigid_motions(np.broadcast_to(frame, (100, 50, 3)), q, t)
    with pytest.warns(RuntimeWarning, match="numerical rank"):
        qpca = QPCA(n_components=12).fit(copies)
    with pytest.warns(RuntimeWarning, match="numerical rank 9"):
        pca = PCA(n_components=12).fit(copies)
    scale = np.sqrt(np.mean(frame**2))
    q_err = error_curve(qpca, copies) / scale
    p_err = error_curve(pca, copies) / scale
    assert qpca.n_components_ == 3
    assert q_err[1] > 1e-2 and q_err[2] < 1e-10
    assert p_err[7] > 1e-2 and p_err[8] < 1e-10


def test_optimal_right_quaternion_is_the_least_squares_right_multiple(rng):
    frame = rng.standard_normal((40, 3))
    q, _ = random_rigid_motions(1, rng=rng)
    rotated = apply_rigid_motions(frame[None], q)[0]
    q_opt = optimal_right_quaternion(frame, rotated)
    assert abs(abs(q_opt) - 1.0) < 1e-12
    y, yr = pure(frame), pure(rotated)
    best = np.sum((y * q_opt - yr).norm2())
    trials = random_unit_quaternions(2000, rng)
    errs = ((y[None, :] * trials[:, None]) - yr[None, :]).norm2().sum(axis=1)
    assert best <= errs.min() + 1e-12


def test_energy_fraction_selects_the_fewest_components(rng):
    v = random_sequence(rng, frames=20, n=30)
    full = QPCA().fit(v)
    ratio = np.cumsum(full.eigenvalues_) / full.total_variance_
    model = QPCA(n_components=0.99).fit(v)
    d = model.n_components_
    assert ratio[d - 1] >= 0.99 and (d == 1 or ratio[d - 2] < 0.99)
    np.testing.assert_allclose(full.explained_variance_ratio_.sum(), 1.0)


def test_projection_of_unseen_frames_is_least_squares(rng):
    """(4.16)-(4.18): W = U* Y minimizes ||Y - U W|| over quaternion W; real parts dropped after."""
    train = random_sequence(rng, frames=15, n=30)
    test = random_sequence(rng, frames=4, n=30)
    model = QPCA(n_components=5).fit(train)
    w = model.transform(test)
    c = model.frame_centroids(test)
    centred = test - c[:, None, :]
    U = model.basis
    Y = pure(centred).T  # (n, frames)
    best = (Y - U @ QArray.from_array(w).T).norm2().sum()
    for _ in range(20):
        w2 = w + 1e-3 * rng.standard_normal(w.shape)
        assert (Y - U @ QArray.from_array(w2).T).norm2().sum() >= best
    rec = model.inverse_transform(w, c)
    full = vector_part(U @ QArray.from_array(w).T).transpose(1, 0, 2) + c[:, None, :]
    np.testing.assert_allclose(rec, full, atol=1e-12)
    # dropping the real part can only lower the error against pure data
    assert e_rms(test, rec) ** 2 * test.shape[0] * test.shape[1] <= best + 1e-9


def test_subtract_mean_option(rng):
    v = random_sequence(rng)
    model = QPCA(n_components=3, subtract_mean=True).fit(v)
    assert model.mean_.shape == (40, 3)
    with pytest.warns(RuntimeWarning, match="numerical rank 11"):
        full = QPCA(subtract_mean=True).fit(v)  # the mean frame removes one dimension
    assert full.n_components_ == v.shape[0] - 1
    np.testing.assert_allclose(full.inverse_transform(full.weights_, full.centroids_), v, atol=1e-9)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((3, 4)), "shape"),
    (np.full((2, 4, 3), np.nan), "non-finite"),
])
def test_bad_vertices_are_rejected(bad, message):
    with pytest.raises(ValueError, match=message):
        QPCA(2).fit(bad)


def test_bad_parameters_are_rejected(rng):
    v = random_sequence(rng)
    with pytest.raises(ValueError, match="solver"):
        PCA(2, solver="magic").fit(v)
    with pytest.raises(ValueError, match="n_components"):
        QPCA(500).fit(v)
    with pytest.raises(ValueError, match="faces"):
        QPCA(2, mass="median").fit(v)
    with pytest.raises(ValueError, match="center='mass'"):
        QPCA(2, center="mass").fit(v)
    model = QPCA(2).fit(v)
    with pytest.raises(ValueError, match="vertices"):
        model.transform(v[:, :10])
    with pytest.raises(ValueError, match="weights"):
        model.inverse_transform(np.zeros((3, 2)))
    with pytest.raises(NotFittedError, match="not fitted"):
        QPCA(2).transform(v)


@pytest.mark.filterwarnings("ignore:the data have numerical rank")
@pytest.mark.parametrize("subtract_mean", [False, True])
def test_quaternion_input_reconstructs_its_vector_part(rng, subtract_mean):
    """(frames, n, 4) input (e.g. right-multiplied frames): centroids and mean are put back on x, y, z."""
    v = random_sequence(rng, frames=8, n=20)
    moved = right_multiply(v, random_unit_quaternions(8, rng))
    model = QPCA(subtract_mean=subtract_mean).fit(moved)
    rec = model.inverse_transform(model.weights_, model.centroids_)
    np.testing.assert_allclose(rec, moved[..., 1:], atol=1e-9)


def test_frames_without_variation_are_rejected():
    frame = np.random.default_rng(0).standard_normal((30, 3))
    with pytest.raises(ValueError, match="do not vary"):
        QPCA(2, subtract_mean=True).fit(np.repeat(frame[None], 5, axis=0))
    with pytest.raises(ValueError, match="do not vary"):
        PCA(2, subtract_mean=True).fit(np.repeat(frame[None], 5, axis=0).astype(np.float32))


def test_partial_reconstructions_are_independent_arrays(rng):
    v = random_sequence(rng)
    model = QPCA(3).fit(v)
    parts = list(model.partial_reconstructions(model.weights_))
    assert not np.allclose(parts[0], parts[-1])


@pytest.mark.parametrize("bad", [True, "0.5", -1, 0])
def test_bad_component_counts_are_rejected(rng, bad):
    with pytest.raises(ValueError, match="n_components"):
        PCA(bad).fit(random_sequence(rng))


def test_the_design_names_are_importable_from_qcore():
    import qcore

    for name in ("PCA", "QPCA", "SPLOCS", "QSPLOCS"):
        assert hasattr(qcore, name), name
        est = getattr(qcore, name)(n_components=2)
        assert hasattr(est, "fit") and hasattr(est, "transform") and hasattr(est, "inverse_transform")


@pytest.mark.filterwarnings("ignore:the data have numerical rank")
@pytest.mark.parametrize("cls", [PCA, QPCA])
def test_snapshot_basis_stays_orthonormal_on_ill_conditioned_data(cls):
    """Singular values decaying to 1e-9: the Gram matrix's rounding would cost (4.9) orthonormality."""
    rng = np.random.default_rng(0)
    f, n = 30, 200
    U, _ = np.linalg.qr(rng.standard_normal((3 * n, f)))
    V, _ = np.linalg.qr(rng.standard_normal((f, f)))
    v = ((U * np.logspace(0, -9, f)) @ V.T).T.reshape(f, n, 3)
    model = cls(20, solver="snapshots", center="none").fit(v)
    if cls is QPCA:
        assert quaternion_identity_error(model.basis) < 1e-12
    else:
        flat = model.components_.reshape(model.n_components_, -1)
        np.testing.assert_allclose(flat @ flat.T, np.eye(model.n_components_), atol=1e-12)
    np.testing.assert_allclose(model.transform(v), model.weights_, atol=1e-9)
