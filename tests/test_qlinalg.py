"""The quaternion Hermitian eigendecomposition (4.3, 4.7) against independent computations."""

from __future__ import annotations

import numpy as np
import pytest

from qcore.qlinalg import qeigh, qeigvalsh
from qcore.qsvd import qsvd
from qcore.quaternion import QArray, real_representation


def random_q(rng, shape):
    return QArray.from_array(rng.standard_normal(shape + (4,)))


def random_unitary(rng, n):
    """A random quaternion unitary, from the QSVD (independent of qeigh)."""
    V, _, _ = qsvd(random_q(rng, (n, n)))
    return V


def hermitian_with_spectrum(rng, values, V=None):
    """V diag(values) V* with V a random quaternion unitary."""
    V = random_unitary(rng, len(values)) if V is None else V
    return (V * np.asarray(values, dtype=float)) @ V.H


def orthonormality_error(U):
    G = U.H @ U
    return max(np.abs(G.z1 - np.eye(G.shape[0])).max(), np.abs(G.z2).max())


def residual(H, w, U):
    R = H @ U - U * w
    return max(np.abs(R.z1).max(), np.abs(R.z2).max())


@pytest.mark.parametrize("n", [1, 2, 7, 40])
def test_random_hermitian(rng, n):
    Y = random_q(rng, (n + 3, n))
    H = Y.H @ Y
    w, U = qeigh(H)
    assert np.all(np.diff(w) <= 1e-12)
    assert orthonormality_error(U) < 1e-12
    assert residual(H, w, U) < 1e-10 * max(1.0, w[0])
    # the 4x4 real representation has the same eigenvalues, each four times
    real = np.sort(np.linalg.eigvalsh(real_representation(H)))[::-1]
    np.testing.assert_allclose(real[::4], w, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(qeigvalsh(H), w, rtol=1e-10, atol=1e-10)


def test_eigenvalues_are_squared_singular_values(rng):
    Y = random_q(rng, (12, 9))
    w, _ = qeigh(Y.H @ Y)
    _, s, _ = qsvd(Y)
    np.testing.assert_allclose(w, s**2, rtol=1e-10)


@pytest.mark.parametrize("values", [
    [5, 5, 5, 3, 3, 1, 1, 1, 1, 0.5, 0, 0],
    [2.0] * 8,
    [4, 4, 0, 0, 0, 0],
])
def test_repeated_eigenvalues_give_an_orthonormal_basis(rng, values):
    values = np.sort(values)[::-1]
    V = random_unitary(rng, len(values))
    H = hermitian_with_spectrum(rng, values, V)
    w, U = qeigh(H)
    np.testing.assert_allclose(w, values, atol=1e-10)
    assert orthonormality_error(U) < 1e-12
    assert residual(H, w, U) < 1e-10
    # the eigenspace of the largest (repeated) eigenvalue is the one H was built with
    top = np.flatnonzero(np.isclose(values, values[0]))
    assert (U[:, top] @ U[:, top].H).allclose(V[:, top] @ V[:, top].H, atol=1e-10)


@pytest.mark.parametrize("gap", [1e-14, 1e-12, 1e-10, 1e-8, 1e-6])
def test_nearly_repeated_eigenvalues_keep_the_basis_orthonormal(rng, gap):
    """Two eigenvalues closer than LAPACK can separate cleanly: still an orthonormal eigenbasis."""
    values = np.sort(rng.uniform(1, 2, 10))[::-1]
    values[4] = values[3] - gap
    H = hermitian_with_spectrum(rng, values)
    w, U = qeigh(H)
    np.testing.assert_allclose(w, values, atol=1e-12)
    assert orthonormality_error(U) < 1e-13
    assert residual(H, w, U) < 1e-12


def test_top_k_matches_the_full_decomposition(rng):
    H = hermitian_with_spectrum(rng, np.linspace(10, 1, 30))
    w, U = qeigh(H)
    wk, Uk = qeigh(H, k=5)
    np.testing.assert_allclose(wk, w[:5], rtol=1e-12)
    Pa, Pb = U[:, :5] @ U[:, :5].H, Uk @ Uk.H
    assert Pa.allclose(Pb, atol=1e-10)


def test_top_k_with_a_cluster_across_the_cut(rng):
    """k = 3 cuts a triple eigenvalue: the returned vectors still lie in its eigenspace."""
    values = [9, 7, 7, 7, 2, 1, 1, 0.5] + [0.1] * 12
    H = hermitian_with_spectrum(rng, values)
    w, U = qeigh(H, k=3)
    np.testing.assert_allclose(w, [9, 7, 7], atol=1e-10)
    assert orthonormality_error(U) < 1e-12
    assert residual(H, w, U) < 1e-10


KRYLOV_CASES = {
    "decaying": np.geomspace(1e4, 1e-8, 192),
    "repeated at the top and across the cut": np.r_[[50.0] * 3, [20.0] * 2, [9.0, 9.0, 9.0], np.geomspace(5, 1e-2, 184)],
    "slowly decaying": np.linspace(10, 1, 192),
    "rank-deficient": np.r_[np.geomspace(100, 1, 12), np.zeros(180)],
}


@pytest.mark.parametrize("case", sorted(KRYLOV_CASES))
def test_krylov_top_k_agrees_with_lapack(rng, monkeypatch, case):
    """The block Krylov solver for the top k (large matrices, small k) gives LAPACK's eigenvalues
    and eigenspaces: to 1e-10 relative, clusters and zero eigenvalues included; when it does not
    converge, LAPACK answers instead."""
    from qcore import qlinalg

    values = KRYLOV_CASES[case]
    H = hermitian_with_spectrum(rng, values)
    k = 13 if case == "rank-deficient" else 8  # 12 nonzero eigenvalues, then a null vector
    reference, U_ref = qeigh(H, k=k)  # LAPACK: 192 is below KRYLOV_MIN_SIZE
    monkeypatch.setattr(qlinalg, "KRYLOV_MIN_SIZE", 128)
    top = qlinalg._krylov_top(H, k)
    if case != "slowly decaying":  # gaps of 1 % at the cut: LAPACK's turn
        assert top is not None
    w, U = qeigh(H, k=k)
    np.testing.assert_allclose(w, reference, rtol=1e-10, atol=1e-10 * values[0])
    assert orthonormality_error(U) < 1e-12 and residual(H, w, U) < 1e-9 * values[0]
    cut = {"repeated at the top and across the cut": 5, "rank-deficient": 12}.get(case, k)  # whole eigenspaces
    assert (U[:, :cut] @ U[:, :cut].H).allclose(U_ref[:, :cut] @ U_ref[:, :cut].H, atol=1e-9)
    monkeypatch.setattr(qlinalg, "KRYLOV_MAX_CYCLES", 0)
    assert qlinalg._krylov_top(H, k) is None
    np.testing.assert_allclose(qeigh(H, k=k)[0], reference, rtol=1e-10, atol=1e-10 * values[0])


def test_rejects_non_hermitian_and_bad_k(rng):
    A = random_q(rng, (4, 4))
    with pytest.raises(ValueError, match="Hermitian"):
        qeigh(A)
    H = A.H @ A
    with pytest.raises(ValueError, match="k must be"):
        qeigh(H, k=5)
    with pytest.raises(ValueError, match="square"):
        qeigh(random_q(rng, (3, 4)))


@pytest.mark.parametrize("start", ["near", "poor"])
def test_krylov_start_vectors_change_only_the_work(rng, monkeypatch, start):
    """A start near the top eigenvectors (a perturbation of them, as a fold's rows of the full fit's
    eigenvectors are) or a poor one (repeated random columns) gives LAPACK's top k to 1e-10."""
    from qcore import qlinalg

    values = KRYLOV_CASES["decaying"]
    H = hermitian_with_spectrum(rng, values)
    k = 8
    reference, U_ref = qeigh(H, k=k)
    monkeypatch.setattr(qlinalg, "KRYLOV_MIN_SIZE", 128)
    if start == "near":
        X = U_ref + random_q(rng, U_ref.shape) * 1e-3
    else:
        col = random_q(rng, (H.shape[0], 1))
        X = QArray(np.repeat(col.z1, 5, axis=1), np.repeat(col.z2, 5, axis=1))
    assert qlinalg._krylov_top(H, k, X) is not None
    w, U = qeigh(H, k=k, start=X)
    np.testing.assert_allclose(w, reference, rtol=1e-10, atol=1e-10 * values[0])
    assert (U @ U.H).allclose(U_ref @ U_ref.H, atol=1e-9)


def test_orthonormal_block_by_cholesky_qr_or_column_by_column(rng, monkeypatch):
    """A well-conditioned block is orthonormalized by Cholesky QR; a block with a column that is
    (nearly) a combination of the others goes column by column and drops what is only rounding.
    Either way the result is orthonormal, orthogonal to Q and spans the part of Y outside Q."""
    from qcore import qlinalg

    Q = qlinalg._orthonormal_block(random_q(rng, (60, 4)), None)
    calls = []
    real = qlinalg._cholesky_qr2
    monkeypatch.setattr(qlinalg, "_cholesky_qr2", lambda Y: calls.append(1) or real(Y))

    def projector(B):
        return B @ B.H

    Y = random_q(rng, (60, 6))
    B = qlinalg._orthonormal_block(Y, Q)
    assert len(calls) == 1 and B.shape == (60, 6) and orthonormality_error(B) < 1e-13
    assert float(np.abs((Q.H @ B).to_array()).max()) < 1e-13
    outside = Y - Q @ (Q.H @ Y)
    assert (projector(B) @ outside).allclose(outside, atol=1e-12)

    dependent = QArray(Y.z1.copy(), Y.z2.copy())
    dependent[:, 5:6] = Y[:, :1] * 0.5 + Y[:, 1:2] * 2.0  # rank 5
    assert real(dependent) is None  # too close to dependent for Cholesky QR
    B = qlinalg._orthonormal_block(dependent, None)
    assert B.shape == (60, 5) and orthonormality_error(B) < 1e-13
    assert (projector(B) @ dependent).allclose(dependent, atol=1e-12)


def test_krylov_start_spanning_the_wrong_eigenvectors_still_finds_the_top(rng, monkeypatch):
    """A start that spans an invariant subspace without the top eigenvectors (as many columns as
    the block) leaves random columns in the block, so the top k are still found."""
    from qcore import qlinalg

    monkeypatch.setattr(qlinalg, "KRYLOV_MIN_SIZE", 128)
    f, k = 192, 4
    U = qlinalg._orthonormal_block(random_q(rng, (f, f)), None)
    lam = 0.8 ** np.arange(f)
    H = (U * lam) @ U.H
    H = (H + H.H) * 0.5
    p = k + max(4, k // 2)
    for cols in (slice(20, 20 + p), slice(k, k + p)):
        w, V = qeigh(H, k, check=False, start=U[:, cols])
        np.testing.assert_allclose(w, lam[:k], rtol=1e-10)


def test_cholesky_qr_refuses_an_ill_conditioned_block(rng):
    """A Kahan-type block: every column keeps 1e-4 of its norm against the columns before it, yet
    its condition number is about 1e14, more than Cholesky QR twice can orthonormalize; it goes
    column by column and comes out orthonormal."""
    from qcore import qlinalg

    n, p = 300, 40
    s = 1.01e-4 ** (1 / (p - 1))
    K = np.diag(s ** np.arange(p)) @ (np.triu(-np.sqrt(1 - s * s) * np.ones((p, p)), 1) + np.eye(p))
    assert np.linalg.cond(K) > 1e12
    Y = qlinalg._orthonormal_block(random_q(rng, (n, p)), None) @ QArray(K.astype(complex), np.zeros((p, p), complex))
    assert qlinalg._cholesky_qr2(Y) is None
    B = qlinalg._orthonormal_block(Y, None)
    assert B.shape == (n, p) and orthonormality_error(B) < 1e-13


def test_small_indefinite_matrices_keep_their_pairs(rng):
    """Whole-spectrum solves keep the cluster tolerance of the whole spectrum: negative eigenvalues
    far larger in magnitude than the wanted ones do not split the wanted pairs."""
    from qcore import qlinalg

    f, k = 10, 8
    U = qlinalg._orthonormal_block(random_q(rng, (f, f)), None)
    lam = np.array([8, 7, 6, 5, 4, 3, 2, 1, -1e9, -2e9], float) * 1e-9
    H = (U * lam) @ U.H
    H = (H + H.H) * 0.5
    w, V = qeigh(H, k, check=False)
    np.testing.assert_allclose(w, lam[:k], rtol=1e-6)
    assert orthonormality_error(V) < 1e-12 and residual(H, w, V) < 1e-14
