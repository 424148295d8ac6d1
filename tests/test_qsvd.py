"""Tests for qcore/qsvd.py: Householder bidiagonalization and the two quaternion SVDs (section 3.4)."""

import numpy as np
import pytest
import scipy.linalg

from qcore.qsvd import bidiagonalize, householder, qsvd, qsvd_householder
from qcore.quaternion import QArray, complex_adjoint, identity, real_representation

TOL = 1e-12
SVDS = [qsvd_householder, qsvd]


# ---- helpers ---------------------------------------------------------------------------------
def rand_q(rng, *shape) -> QArray:
    return QArray.from_array(rng.standard_normal(shape + (4,)))


def maxabs(A) -> float:
    return float(np.max(np.abs(A.to_array()), initial=0.0))


def unitarity(U: QArray) -> float:
    """max |U* U - I|."""
    return maxabs(U.H @ U - identity(U.shape[1]))


def random_unitary(rng, n: int) -> QArray:
    """exp(S) for a random skew-Hermitian quaternion S, through the complex adjoint (a homomorphism)."""
    S = rand_q(rng, n, n)
    E = scipy.linalg.expm(complex_adjoint(S - S.H))
    return QArray(E[:n, :n], E[:n, n:])


def with_singular_values(rng, n: int, m: int, s) -> QArray:
    s = np.asarray(s, dtype=float)
    r = len(s)
    return random_unitary(rng, n)[:, :r] @ np.diag(s) @ random_unitary(rng, m)[:, :r].H


def reference_singular_values(Y: QArray) -> np.ndarray:
    """Singular values of the 4n x 4m real representation: each quaternion one four times."""
    s4 = np.linalg.svd(real_representation(Y), compute_uv=False)
    r = min(Y.shape)
    quad = s4[: 4 * r].reshape(r, 4)
    assert np.allclose(quad, quad[:, :1], atol=1e-10 * max(s4[0], 1))
    return quad[:, 0]


def diag_matrix(s, rows: int, cols: int) -> np.ndarray:
    S = np.zeros((rows, cols))
    S[np.arange(len(s)), np.arange(len(s))] = s
    return S


def check_svd(Y: QArray, U: QArray, s: np.ndarray, Vh: QArray, full: bool, k=None):
    n, m = Y.shape
    r = min(n, m) if k is None else k
    assert s.shape == (r,) and np.isrealobj(s)
    assert U.shape == ((n, n) if full else (n, r))
    assert Vh.shape == ((m, m) if full else (r, m))
    assert np.all(np.diff(s) <= 1e-14 * max(s[0], 1) if r else True), "not descending"
    assert np.all(s >= 0)
    scale = max(maxabs(Y), 1.0)
    assert unitarity(U) < TOL
    assert unitarity(Vh.H) < TOL
    if k is None:
        assert maxabs(U @ diag_matrix(s, U.shape[1], Vh.shape[0]) @ Vh - Y) < TOL * scale
    np.testing.assert_allclose(s, reference_singular_values(Y)[:r], atol=TOL * scale)


# ---- householder (function H of Algorithm 1) ---------------------------------------------------
def apply_reflector(z: QArray, u: QArray, y: QArray) -> QArray:
    """z (I - u u*) y, in the implicit form (no matrix)."""
    return z * (y - u * (u.conj() * y).sum())


def check_householder(y: QArray, v: np.ndarray):
    z, u = householder(y, v)
    assert z.shape == () and u.shape == y.shape
    assert np.all(np.isfinite(u.to_array())) and np.all(np.isfinite(z.to_array()))
    assert abs(float(abs(z)) - 1) < 1e-14
    assert abs(np.sqrt(u.norm2().sum()) - np.sqrt(2)) < 1e-14
    ny = np.sqrt(y.norm2().sum())
    target = QArray(ny * v + 0j)
    assert maxabs(apply_reflector(z, u, y) - target) <= 1e-14 * max(ny, 1e-300) + 1e-300
    # H = z (I - u u*) is unitary
    n = len(y)
    H = z * (identity(n) - u[:, None] * u.conj()[None, :])
    assert unitarity(H) < 1e-14


@pytest.mark.parametrize("n", [1, 2, 5, 17])
def test_householder_random(n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        v = rng.standard_normal(n)
        check_householder(rand_q(rng, n), v / np.linalg.norm(v))
    e1 = np.eye(n)[0]
    check_householder(rand_q(rng, n), e1)
    z, u = householder(rand_q(rng, n))  # default v = e1
    assert abs(float(abs(z)) - 1) < 1e-14


def test_householder_degenerate_inputs():
    rng = np.random.default_rng(11)
    n = 4
    v = np.array([0.0, 0.6, 0.0, 0.8])
    zero = QArray(np.zeros(n, complex), np.zeros(n, complex))
    check_householder(zero, v)
    z, u = householder(zero, v)
    assert maxabs(u - QArray(np.sqrt(2) * v + 0j)) < 1e-15
    # already parallel to v: positive, negative, and a quaternion multiple of v
    for c in (QArray.from_components(3, 0, 0, 0), QArray.from_components(-3, 0, 0, 0), rand_q(rng)):
        check_householder(c * QArray(v + 0j), v)
    # y orthogonal to v (alpha = v^T y = 0)
    check_householder(QArray(np.array([1.0, 0, 0, 0]) + 0j), v)
    # extreme scales: no overflow, underflow or NaN
    for scale in (1e-300, 1e300, 5e-324):
        y = rand_q(rng, n) * scale
        z, u = householder(y, v)
        assert np.all(np.isfinite(u.to_array())) and abs(float(abs(z)) - 1) < 1e-14
        assert abs(np.sqrt(u.norm2().sum()) - np.sqrt(2)) < 1e-14


def test_householder_rejects_bad_arguments():
    with pytest.raises(ValueError, match="unit"):
        householder(QArray(np.ones(3) + 0j), np.array([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="length"):
        householder(QArray(np.ones(3) + 0j), np.array([1.0, 0.0]))
    with pytest.raises(ValueError):
        householder(QArray(np.ones((2, 2)) + 0j))


# ---- bidiagonalize (Algorithm 1) ----------------------------------------------------------------
def reference_algorithm1(Y: QArray):
    """Literal recursive transcription of Algorithm 1 with dense H = z (I - u u*).

    Returns (A, Z, B) with Z = A Y B (quaternion, real up to rounding); so Y = L Z R* with
    L = A*, R = B.
    """
    n, m = Y.shape
    z, u = householder(Y[:, 0])
    H = z * (identity(n) - u[:, None] * u.conj()[None, :])
    Z = H @ Y
    if m == 1:
        return H, Z, identity(1)
    A2, Z2, B2 = reference_algorithm1(Z[:, 1:].H)  # Z2 = A2 Z[:, 1:]* B2, B2 = diag(1, ...)
    A = B2.H @ H
    Zfull = QArray(np.hstack([Z.z1[:, :1], Z2.H.z1]), np.hstack([Z.z2[:, :1], Z2.H.z2]))
    B = identity(m)
    B.z1[1:, 1:], B.z2[1:, 1:] = A2.H.z1, A2.H.z2
    return A, Zfull, B


@pytest.mark.parametrize("shape", [(6, 6), (7, 4), (4, 7), (5, 1), (1, 5), (1, 1), (2, 3)])
def test_bidiagonalize_matches_recursive_algorithm1(shape):
    rng = np.random.default_rng(sum(shape))
    Y = rand_q(rng, *shape)
    L, Z, R = bidiagonalize(Y)
    if shape[1] <= shape[0]:
        A, Zr, B = reference_algorithm1(Y)
        Lr, Rr = A.H, B
    else:  # lines 4-6: bidiagonalize Y* and transpose
        A, Zr, B = reference_algorithm1(Y.H)
        Lr, Rr, Zr = B, A.H, Zr.T
    assert maxabs(QArray(Zr.z1.imag + 0j, Zr.z2)) < 1e-12  # the reference Z is real
    np.testing.assert_allclose(Z, Zr.w, atol=1e-12)
    assert maxabs(L - Lr) < 1e-12 and maxabs(R - Rr) < 1e-12


@pytest.mark.parametrize("shape", [(8, 8), (9, 5), (5, 9), (3, 1), (1, 3)])
@pytest.mark.parametrize("full", [True, False])
def test_bidiagonalize_structure(shape, full):
    rng = np.random.default_rng(3 * sum(shape))
    n, m = shape
    Y = rand_q(rng, n, m)
    L, Z, R = bidiagonalize(Y, full_matrices=full)
    r = min(n, m)
    if full:
        assert L.shape == (n, n) and Z.shape == (n, m) and R.shape == (m, m)
    else:
        assert L.shape == (n, r) and Z.shape == (r, r) and R.shape == (m, r)
    assert np.isrealobj(Z) and np.all(Z >= 0)
    band = np.triu(np.tril(Z, 1)) if m <= n else np.tril(np.triu(Z, -1))  # upper / lower bidiagonal
    np.testing.assert_array_equal(Z, band)
    assert unitarity(L) < TOL and unitarity(R) < TOL
    assert maxabs(L @ Z @ R.H - Y) < TOL * maxabs(Y)


def test_bidiagonalize_rank_deficient_and_zero():
    rng = np.random.default_rng(12)
    for Y in (rand_q(rng, 6, 2) @ rand_q(rng, 2, 5), QArray(np.zeros((4, 3), complex))):
        L, Z, R = bidiagonalize(Y)
        assert np.all(np.isfinite(Z))
        assert unitarity(L) < TOL and unitarity(R) < TOL
        assert maxabs(L @ Z @ R.H - Y) < TOL * max(maxabs(Y), 1)


# ---- the two QSVDs --------------------------------------------------------------------------------
SHAPES = [(6, 6), (9, 5), (5, 9), (1, 1), (1, 4), (4, 1), (12, 3)]


@pytest.mark.parametrize("svd", SVDS)
@pytest.mark.parametrize("full", [False, True])
@pytest.mark.parametrize("shape", SHAPES)
def test_random(svd, full, shape):
    rng = np.random.default_rng(7 * shape[0] + shape[1])
    Y = rand_q(rng, *shape)
    check_svd(Y, *svd(Y, full_matrices=full), full=full)


RANK_DEFICIENT = [(7, 7, 3), (9, 5, 2), (5, 9, 2), (6, 6, 0), (8, 8, 1), (6, 4, 3)]


@pytest.mark.parametrize("svd", SVDS)
@pytest.mark.parametrize("full", [False, True])
@pytest.mark.parametrize("n, m, rank", RANK_DEFICIENT)
def test_rank_deficient(svd, full, n, m, rank):
    rng = np.random.default_rng(n * m + rank)
    Y = rand_q(rng, n, rank) @ rand_q(rng, rank, m) if rank else QArray(np.zeros((n, m), complex))
    U, s, Vh = svd(Y, full_matrices=full)
    check_svd(Y, U, s, Vh, full=full)
    assert np.all(s[rank:] < 1e-13 * max(s[0], 1))


REPEATED = [
    (6, 6, [3, 3, 3, 1, 1, 0.5]),
    (8, 5, [2, 2, 2, 2, 2]),
    (5, 8, [1, 1, 0, 0, 0]),
    (7, 7, [1] * 7),
    (6, 6, [1, 1 + 1e-13, 1 + 2e-13, 1 - 1e-12, 0.5, 0.5 + 1e-15]),
    (7, 7, [2, 1 + 1e-9, 1 + 1e-11, 1 + 1e-13, 1, 1e-14, 0]),
    (9, 6, [4, 4, 1e-3, 1e-3, 1e-3, 0]),
]


@pytest.mark.parametrize("svd", SVDS)
@pytest.mark.parametrize("full", [False, True])
@pytest.mark.parametrize("n, m, s", REPEATED)
def test_repeated_singular_values(svd, full, n, m, s):
    rng = np.random.default_rng(n + 10 * m + len(set(s)))
    Y = with_singular_values(rng, n, m, s)
    U, sv, Vh = svd(Y, full_matrices=full)
    check_svd(Y, U, sv, Vh, full=full)
    np.testing.assert_allclose(sv, np.sort(s)[::-1], atol=1e-12)


def test_identity_and_unitary_inputs():
    """Every singular value equal: any orthonormal basis is a valid answer, pairs must not be split."""
    rng = np.random.default_rng(13)
    for Y in (identity(6), random_unitary(rng, 7), random_unitary(rng, 9)[:, :4] * 2.5):
        for svd in SVDS:
            check_svd(Y, *svd(Y), full=False)
            check_svd(Y, *svd(Y, full_matrices=True), full=True)


def test_gaps_close_to_the_clustering_tolerance():
    """Distinct singular values whose gaps straddle the tolerance max(2n, 2m) eps s_max."""
    rng = np.random.default_rng(14)
    n = 8
    tol = 2 * n * np.finfo(float).eps
    for c in (0.3, 0.9, 1.1, 3.0, 30.0):
        s = 1 + c * tol * np.arange(n)[::-1]
        Y = with_singular_values(rng, n, n, s)
        for svd in SVDS:
            U, sv, Vh = svd(Y)
            check_svd(Y, U, sv, Vh, full=False)


def test_real_and_complex_inputs():
    rng = np.random.default_rng(15)
    for Y in (
        QArray(rng.standard_normal((6, 4)) + 0j),
        QArray(rng.standard_normal((4, 6)) + 1j * rng.standard_normal((4, 6))),
        QArray.from_components(0, *rng.standard_normal((3, 5, 5))),  # pure quaternions (section 4.1)
    ):
        for svd in SVDS:
            check_svd(Y, *svd(Y), full=False)


def test_the_two_methods_agree_on_singular_vectors():
    """For distinct singular values the vectors agree up to one unit quaternion per triplet,
    the same on both sides (u -> u q, v -> v q)."""
    rng = np.random.default_rng(16)
    for shape in [(7, 7), (9, 5), (5, 9)]:
        Y = with_singular_values(rng, *shape, np.linspace(5, 1, min(shape)))
        U1, s1, Vh1 = qsvd_householder(Y)
        U2, s2, Vh2 = qsvd(Y)
        np.testing.assert_allclose(s1, s2, atol=1e-12)
        Pu, Pv = U1.H @ U2, Vh1 @ Vh2.H  # diag(q_i)
        r = len(s1)
        off = np.ones((r, r), bool) & ~np.eye(r, dtype=bool)
        assert np.max(abs(Pu)[off]) < 1e-10 and np.max(abs(Pv)[off]) < 1e-10
        np.testing.assert_allclose(np.diag(abs(Pu)), 1, atol=1e-10)
        d = np.arange(r)
        assert maxabs(Pu[d, d] - Pv[d, d]) < 1e-10


def test_cluster_subspaces_agree():
    rng = np.random.default_rng(17)
    Y = with_singular_values(rng, 6, 6, [3, 3, 3, 1, 1, 0.5])
    U1, _, Vh1 = qsvd_householder(Y)
    U2, _, Vh2 = qsvd(Y)
    for group in (slice(0, 3), slice(3, 5), slice(5, 6)):
        P1 = U1[:, group] @ U1[:, group].H
        P2 = U2[:, group] @ U2[:, group].H
        assert maxabs(P1 - P2) < 1e-10


def test_against_the_real_representation_larger():
    rng = np.random.default_rng(18)
    Y = rand_q(rng, 40, 25)
    for svd in SVDS:
        check_svd(Y, *svd(Y), full=False)
    # a quaternion Hermitian covariance (the QPCA use case): s are its eigenvalues
    X = rand_q(rng, 30, 50)
    C = X @ X.H
    for svd in SVDS:
        U, s, Vh = svd(C)
        check_svd(C, U, s, Vh, full=False)
        ev = np.linalg.eigvalsh(complex_adjoint(C))[::-1][::2]
        np.testing.assert_allclose(s, ev, rtol=1e-10)


# ---- truncation and arguments -------------------------------------------------------------------
def test_qsvd_k_returns_the_top_triplets():
    rng = np.random.default_rng(19)
    Y = rand_q(rng, 10, 7)
    U, s, Vh = qsvd(Y)
    for k in (0, 1, 3, 7):
        Uk, sk, Vhk = qsvd(Y, k=k)
        check_svd(Y, Uk, sk, Vhk, full=False, k=k)
        np.testing.assert_allclose(sk, s[:k], atol=1e-13)
        if k:  # the best rank-k approximation
            assert maxabs(Uk @ np.diag(sk) @ Vhk - U[:, :k] @ np.diag(s[:k]) @ Vh[:k]) < 1e-10
    # k cutting through a cluster, and k reaching into the zero singular values
    Y = with_singular_values(rng, 6, 6, [2, 2, 2, 1, 0, 0])
    for k in (2, 5, 6):
        Uk, sk, Vhk = qsvd(Y, k=k)
        check_svd(Y, Uk, sk, Vhk, full=False, k=k)
    Uk, sk, Vhk = qsvd(Y.H, k=4)  # wide
    check_svd(Y.H, Uk, sk, Vhk, full=False, k=4)


def test_bad_arguments():
    Y = QArray(np.ones((3, 2)) + 0j)
    with pytest.raises(ValueError):
        qsvd(Y, k=3)
    with pytest.raises(ValueError):
        qsvd(Y, k=1, full_matrices=True)
    with pytest.raises(ValueError):
        qsvd(QArray(np.ones(3) + 0j))
    with pytest.raises(ValueError, match="NaN"):
        qsvd_householder(QArray(np.array([[np.nan, 1.0]]) + 0j))


def test_empty_matrices():
    for n, m in [(0, 3), (3, 0)]:
        Y = QArray(np.zeros((n, m), complex))
        for svd in SVDS:
            U, s, Vh = svd(Y)
            assert s.shape == (0,) and U.shape == (n, 0) and Vh.shape == (0, m)


def test_fast_path_accepts_any_complex_svd(monkeypatch):
    """Inside a cluster of equal singular values LAPACK may return any orthonormal basis of the
    complex singular subspace, not the pairs (x, J x).  Rotate every cluster by a random unitary
    (the same on both sides), in the worst case with x and J x at the positions a per-pair
    extraction would take: the result is still an SVD of the adjoint, and qsvd must still
    return orthonormal quaternion vectors."""
    import qcore.qsvd as mod

    original = mod._complex_svd
    rng = np.random.default_rng(20)

    def scrambled_svd(C, full):
        P, sig, Qh = original(C, full)
        Q = Qh.conj().T.copy()
        P = P.copy()
        edges = np.flatnonzero(np.abs(np.diff(sig)) > 1e-9 * sig[0]) + 1
        for g in np.split(np.arange(len(sig)), edges):
            G = rng.standard_normal((len(g), len(g))) + 1j * rng.standard_normal((len(g), len(g)))
            Theta = np.linalg.qr(G)[0]
            Pg = P[:, g] @ Theta
            if len(g) >= 4:  # worst case: put x and J x at the even positions 0 and 2
                x = Pg[:, 0]
                h = len(x) // 2
                Jx = np.concatenate([-x[h:].conj(), x[:h].conj()])
                rest = Pg[:, 1:] - np.outer(x, x.conj() @ Pg[:, 1:]) - np.outer(Jx, Jx.conj() @ Pg[:, 1:])
                rest = np.linalg.qr(rest)[0][:, : len(g) - 2]
                Pg = np.column_stack([x, rest[:, 0], Jx, rest[:, 1:]])
                Theta = P[:, g].conj().T @ Pg  # unitary: the same rotation on both sides
            P[:, g], Q[:, g] = P[:, g] @ Theta, Q[:, g] @ Theta
        return P, sig, Q.conj().T

    def no_fallback(groups):
        raise AssertionError("the cluster extraction should not need the group-by-group fallback")

    monkeypatch.setattr(mod, "_complex_svd", scrambled_svd)
    monkeypatch.setattr(mod, "_sequential_basis", no_fallback)
    cases = [
        (6, 6, [3, 3, 3, 1, 1, 0.5]),
        (8, 5, [2] * 5),
        (5, 8, [1, 1, 0, 0, 0]),
        (9, 6, [4, 4, 1e-3, 1e-3, 1e-3, 0]),
    ]
    for n, m, s in cases:
        Y = with_singular_values(rng, n, m, s)
        for full in (False, True):
            U, sv, Vh = qsvd(Y, full_matrices=full)
            check_svd(Y, U, sv, Vh, full=full)
    check_svd(identity(5), *qsvd(identity(5)), full=False)


def test_fast_path_survives_misjudged_clusters(monkeypatch):
    """If LAPACK's values inside a cluster came out further apart than the clustering tolerance,
    the pairs of the cluster are treated separately; with the worst-case basis (x and J x at
    the even positions) the quick per-pair extraction is then singular, and qsvd must fall back
    to group-by-group orthogonalization."""
    import qcore.qsvd as mod

    original = mod._complex_svd

    def split_clusters(C, full):
        P, sig, Qh = original(C, full)
        P, Q = P.copy(), Qh.conj().T.copy()
        x = P[:, 0]
        h = len(x) // 2
        Jx = np.concatenate([-x[h:].conj(), x[:h].conj()])
        rest = P[:, 1:4] - np.outer(x, x.conj() @ P[:, 1:4]) - np.outer(Jx, Jx.conj() @ P[:, 1:4])
        Pg = np.column_stack([x, np.linalg.qr(rest)[0][:, 0], Jx, np.linalg.qr(rest)[0][:, 1]])
        Theta = P[:, :4].conj().T @ Pg
        P[:, :4], Q[:, :4] = P[:, :4] @ Theta, Q[:, :4] @ Theta
        sig = sig.copy()
        sig[:2] += 1e-12  # now the first two pairs look distinct
        return P, sig, Q.conj().T

    monkeypatch.setattr(mod, "_complex_svd", split_clusters)
    rng = np.random.default_rng(21)
    for n, m in [(6, 6), (8, 5)]:
        Y = with_singular_values(rng, n, m, [3, 3] + [1] * (m - 2))
        U, s, Vh = qsvd(Y)
        check_svd(Y, U, s, Vh, full=False)
