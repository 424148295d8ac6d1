"""Tests for qcore/qfactor.py: quaternion Cholesky and linear solves through the complex adjoint."""

import numpy as np
import pytest
import scipy.linalg

from qcore.qfactor import interleaved_adjoint, qcho_solve, qcholesky, qinv, qsolve, qsolve_triangular
from qcore.quaternion import QArray, complex_adjoint, identity, real_representation

LinAlgError = np.linalg.LinAlgError


def rand_q(rng, *shape) -> QArray:
    return QArray.from_array(rng.standard_normal(shape + (4,)))


def maxabs(A) -> float:
    return float(np.max(np.abs(A.to_array()), initial=0.0))


def hermitian_pd(rng, n: int, shift: float = 1.0) -> QArray:
    G = rand_q(rng, n, n)
    return G.H @ G + shift * identity(n)


def cholesky_recurrence(A: QArray) -> QArray:
    """Direct quaternion Cholesky, entry by entry, from A = R* R:

    r_ii = sqrt(a_ii - sum_{k<i} |r_ki|^2),  r_ij = (a_ij - sum_{k<i} conj(r_ki) r_kj) / r_ii.
    """
    n = A.shape[0]
    R = QArray(np.zeros((n, n), complex), np.zeros((n, n), complex))
    for i in range(n):
        acc = A[i, i]
        for k in range(i):
            acc = acc - R[k, i].conj() * R[k, i]
        rii = np.sqrt(acc.w)
        R[i, i] = QArray(np.asarray(rii + 0j))
        for j in range(i + 1, n):
            acc = A[i, j]
            for k in range(i):
                acc = acc - R[k, i].conj() * R[k, j]
            R[i, j] = acc / rii
    return R


# ---- interleaved adjoint -------------------------------------------------------------------
def test_interleaved_adjoint_is_a_permuted_homomorphism():
    rng = np.random.default_rng(0)
    A, B = rand_q(rng, 3, 4), rand_q(rng, 4, 2)
    np.testing.assert_allclose(interleaved_adjoint(A @ B), interleaved_adjoint(A) @ interleaved_adjoint(B), atol=1e-12)
    np.testing.assert_allclose(interleaved_adjoint(A.H), interleaved_adjoint(A).conj().T)
    perm_r = np.ravel(np.column_stack([np.arange(3), 3 + np.arange(3)]))
    perm_c = np.ravel(np.column_stack([np.arange(4), 4 + np.arange(4)]))
    np.testing.assert_array_equal(interleaved_adjoint(A), complex_adjoint(A)[np.ix_(perm_r, perm_c)])


# ---- Cholesky ------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 5, 12])
def test_qcholesky_factor(n):
    rng = np.random.default_rng(n)
    A = hermitian_pd(rng, n)
    R = qcholesky(A)
    assert R.shape == (n, n)
    # upper triangular, real positive diagonal
    assert np.all(np.tril(R.z1, -1) == 0) and np.all(np.tril(R.z2, -1) == 0)
    d = np.arange(n)
    assert np.all(R.z1[d, d].imag == 0) and np.all(R.z2[d, d] == 0) and np.all(R.z1[d, d].real > 0)
    assert maxabs(R.H @ R - A) < 1e-12 * maxabs(A)


def test_qcholesky_matches_the_direct_recurrence():
    rng = np.random.default_rng(1)
    A = hermitian_pd(rng, 6, shift=0.5)
    assert maxabs(qcholesky(A) - cholesky_recurrence(A)) < 1e-12


def test_complex_cholesky_of_the_interleaved_adjoint_is_the_adjoint_of_R():
    """The claim qcholesky rests on: LAPACK's factor of chi(A) (interleaved) equals chi(R)."""
    rng = np.random.default_rng(2)
    A = hermitian_pd(rng, 5)
    C = scipy.linalg.cholesky(interleaved_adjoint(A), lower=False)
    # it has the 2x2 block structure [[r1, r2], [-conj r2, conj r1]] of a quaternion matrix ...
    np.testing.assert_allclose(C[1::2, 1::2], C[0::2, 0::2].conj(), atol=1e-13)
    np.testing.assert_allclose(C[1::2, 0::2], -C[0::2, 1::2].conj(), atol=1e-13)
    # ... with diagonal blocks r_ii I
    d = np.arange(5)
    np.testing.assert_allclose(C[2 * d, 2 * d + 1], 0, atol=1e-13)
    np.testing.assert_allclose(C[2 * d, 2 * d], C[2 * d + 1, 2 * d + 1], atol=1e-13)
    # ... and it is the adjoint of the quaternion factor from the recurrence
    np.testing.assert_allclose(C, interleaved_adjoint(cholesky_recurrence(A)), atol=1e-12)


def test_qcholesky_rejects_non_hermitian_and_non_positive_definite():
    rng = np.random.default_rng(3)
    indefinite = QArray(np.diag([2.0, -1.0, 3.0]) + 0j)
    with pytest.raises(LinAlgError, match=r"not positive definite.*2x2"):
        qcholesky(indefinite)
    G = rand_q(rng, 4, 2)
    with pytest.raises(LinAlgError, match="not positive definite"):
        qcholesky(G @ G.H)  # rank 2: semidefinite
    with pytest.raises(LinAlgError, match="not positive definite"):
        qcholesky(QArray(np.zeros((3, 3), complex)))
    A = hermitian_pd(rng, 4)
    B = A.copy()
    B[0, 1] = B[0, 1] + QArray.from_components(0, 0, 1, 0)  # breaks A = A*
    with pytest.raises(LinAlgError, match="not quaternion Hermitian"):
        qcholesky(B)
    C = A.copy()
    C[2, 2] = C[2, 2] + QArray.from_components(0, 1, 0, 0)  # non-real diagonal
    with pytest.raises(LinAlgError, match="not quaternion Hermitian"):
        qcholesky(C)
    with pytest.raises(ValueError, match="square"):
        qcholesky(rand_q(rng, 3, 2))
    with pytest.raises(ValueError, match="NaN"):
        qcholesky(QArray(np.array([[np.nan]]) + 0j))


def test_qcholesky_tolerates_rounding_asymmetry():
    rng = np.random.default_rng(4)
    X = rand_q(rng, 7, 20)
    A = X @ X.H  # Hermitian only up to rounding
    R = qcholesky(A)
    assert maxabs(R.H @ R - A) < 1e-12 * maxabs(A)


# ---- solves ----------------------------------------------------------------------------------
def test_qcho_solve_many_right_hand_sides_and_vectors():
    rng = np.random.default_rng(5)
    n = 8
    A = hermitian_pd(rng, n)
    R = qcholesky(A)
    B = rand_q(rng, n, 7)
    X = qcho_solve(R, B)
    assert X.shape == (n, 7)
    assert maxabs(A @ X - B) < 1e-11
    b = rand_q(rng, n)
    x = qcho_solve(R, b)
    assert x.shape == (n,)
    assert maxabs(A @ x.reshape(n, 1) - b.reshape(n, 1)) < 1e-11
    # real right-hand sides are real quaternions
    Br = rng.standard_normal((n, 3))
    assert maxabs(A @ qcho_solve(R, Br) - QArray(Br + 0j)) < 1e-11


@pytest.mark.parametrize("n", [1, 3, 9])
def test_qsolve_general_matrix(n):
    rng = np.random.default_rng(10 + n)
    A = rand_q(rng, n, n) + 3 * identity(n)
    B = rand_q(rng, n, 5)
    X = qsolve(A, B)
    assert maxabs(A @ X - B) < 1e-11
    # independent check through the real representation: X' = A'^-1 B'
    Xr = np.linalg.solve(real_representation(A), real_representation(B))
    np.testing.assert_allclose(real_representation(X), Xr, atol=1e-11)
    b = rand_q(rng, n)
    x = qsolve(A, b)
    assert x.shape == (n,) and maxabs(A @ x.reshape(n, 1) - b.reshape(n, 1)) < 1e-11


def test_qsolve_singular_and_shape_errors():
    rng = np.random.default_rng(6)
    singular = rand_q(rng, 4, 4)
    singular[:, 2] = QArray(np.zeros(4, complex))  # a zero column: an exact zero pivot
    with pytest.raises(LinAlgError, match="singular"):
        qsolve(singular, rand_q(rng, 4, 2))
    with pytest.raises(ValueError, match="rows"):
        qsolve(identity(3), rand_q(rng, 4, 2))
    with pytest.raises(ValueError, match="square"):
        qsolve(rand_q(rng, 3, 4), rand_q(rng, 3))


@pytest.mark.parametrize("lower", [False, True])
@pytest.mark.parametrize("trans", ["N", "C"])
def test_qsolve_triangular_with_quaternion_diagonal(lower, trans):
    rng = np.random.default_rng(7)
    n = 6
    T = rand_q(rng, n, n) + 2 * identity(n)  # diagonal entries are general quaternions
    tri = np.tril if lower else np.triu
    T = QArray(tri(T.z1), tri(T.z2))
    B = rand_q(rng, n, 4)
    X = qsolve_triangular(T, B, lower=lower, trans=trans)
    op = T if trans == "N" else T.H
    assert maxabs(op @ X - B) < 1e-11
    # only the named triangle is read
    other_triangle = np.triu(np.ones((n, n)), 1)  # strictly upper
    if not lower:
        other_triangle = other_triangle.T
    noisy = T + QArray(other_triangle + 0j)
    assert maxabs(qsolve_triangular(noisy, B, lower=lower, trans=trans) - X) < 1e-12
    x = qsolve_triangular(T, B[:, 0], lower=lower, trans=trans)
    assert x.shape == (n,) and maxabs(x - X[:, 0]) < 1e-12


def test_qsolve_triangular_errors():
    T = QArray(np.triu(np.ones((3, 3))) + 0j)
    T.z1[1, 1] = 0
    with pytest.raises(LinAlgError, match="diagonal entry 1"):
        qsolve_triangular(T, identity(3))
    with pytest.raises(ValueError, match="trans"):
        qsolve_triangular(identity(3), identity(3), trans="T")


def test_cholesky_factor_solves_through_triangular_solves():
    rng = np.random.default_rng(8)
    A = hermitian_pd(rng, 5)
    R = qcholesky(A)
    B = rand_q(rng, 5, 3)
    Y = qsolve_triangular(R, B, trans="C")  # R* Y = B
    X = qsolve_triangular(R, Y)  # R X = Y
    assert maxabs(X - qcho_solve(R, B)) < 1e-12


def test_qinv_is_a_two_sided_inverse():
    rng = np.random.default_rng(9)
    for n in (1, 4, 10):
        A = rand_q(rng, n, n) + 2 * identity(n)
        Ai = qinv(A)
        assert maxabs(A @ Ai - identity(n)) < 1e-11
        assert maxabs(Ai @ A - identity(n)) < 1e-11
    u = QArray.from_array(rng.standard_normal((1, 1, 4)))
    assert qinv(u).allclose(u.inverse())  # 1x1: the quaternion inverse
