"""Tests for qcore/quaternion.py: the quaternion algebra of thesis section 3.3."""

import numpy as np
import pytest

from qcore.quaternion import (
    QArray,
    as_qarray,
    complex_adjoint,
    from_complex_adjoint_column,
    identity,
    pure,
    random_unit_quaternions,
    real_representation,
    rotate,
    vector_part,
    zeros,
)


def rand_q(rng, *shape) -> QArray:
    return QArray.from_array(rng.standard_normal(shape + (4,)))


def close(a: QArray, b, atol=1e-12) -> bool:
    return as_qarray(a).allclose(b, rtol=0, atol=atol)


ONE = QArray.from_components(1, 0, 0, 0)
I_ = QArray.from_components(0, 1, 0, 0)
J_ = QArray.from_components(0, 0, 1, 0)
K_ = QArray.from_components(0, 0, 0, 1)


# ---- Hamilton's rules (section 3.3.1) ------------------------------------------------------
def test_hamilton_product_table():
    table = {
        ("i", "j"): K_, ("j", "k"): I_, ("k", "i"): J_,
        ("j", "i"): -K_, ("k", "j"): -I_, ("i", "k"): -J_,
        ("i", "i"): -ONE, ("j", "j"): -ONE, ("k", "k"): -ONE,
    }  # fmt: skip
    units = {"i": I_, "j": J_, "k": K_}
    for (a, b), expected in table.items():
        assert close(units[a] * units[b], expected), (a, b)
    assert close(I_ * J_ * K_, -ONE)  # i j k = -1
    for u in (ONE, I_, J_, K_):
        assert close(ONE * u, u) and close(u * ONE, u)


def test_product_matches_scalar_vector_formula():
    """(3.1): [r1, v1][r2, v2] = [r1 r2 - <v1, v2>, r1 v2 + r2 v1 + v1 x v2]."""
    rng = np.random.default_rng(0)
    p, q = rand_q(rng, 50), rand_q(rng, 50)
    a, b = p.to_array(), q.to_array()
    r1, v1, r2, v2 = a[:, 0], a[:, 1:], b[:, 0], b[:, 1:]
    scalar = r1 * r2 - np.sum(v1 * v2, axis=1)
    vector = r1[:, None] * v2 + r2[:, None] * v1 + np.cross(v1, v2)
    expected = np.column_stack([scalar, vector])
    np.testing.assert_allclose((p * q).to_array(), expected, atol=1e-12)


def test_associativity_and_distributivity():
    rng = np.random.default_rng(1)
    p, q, r = rand_q(rng, 20), rand_q(rng, 20), rand_q(rng, 20)
    assert close((p * q) * r, p * (q * r))
    assert close(p * (q + r), p * q + p * r)
    A, B, C = rand_q(rng, 4, 5), rand_q(rng, 5, 3), rand_q(rng, 3, 6)
    assert close((A @ B) @ C, A @ (B @ C), atol=1e-11)


def test_non_commutativity_and_real_scalars_commute():
    rng = np.random.default_rng(2)
    p, q = rand_q(rng, 10), rand_q(rng, 10)
    assert np.all(np.abs((p * q - q * p).to_array()).max(axis=1) > 1e-3)
    # p q - q p = 2 v1 x v2 (only the vector parts interact)
    diff = (p * q - q * p).to_array()
    np.testing.assert_allclose(diff[:, 0], 0, atol=1e-12)
    np.testing.assert_allclose(diff[:, 1:], 2 * np.cross(p.to_array()[:, 1:], q.to_array()[:, 1:]), atol=1e-12)
    a = rng.standard_normal(10)
    assert close(p * a, a * p)
    assert close(p * QArray(a + 0j), QArray(a + 0j) * p)
    A, B = rand_q(rng, 3, 3), rand_q(rng, 3, 3)
    assert not close(A @ B, B @ A, atol=1e-3)


# ---- conjugate, modulus, inverse ---------------------------------------------------------------
def test_conjugate_modulus_inverse_identities():
    rng = np.random.default_rng(3)
    p, q = rand_q(rng, 30), rand_q(rng, 30)
    c = p.conj().to_array()
    np.testing.assert_allclose(c, p.to_array() * np.array([1, -1, -1, -1]))
    assert close((p * q).conj(), q.conj() * p.conj())  # conj(pq) = conj(q) conj(p)
    # |q|^2 = q conj(q) = conj(q) q, real
    n2 = p.norm2()
    assert close(p * p.conj(), QArray(n2 + 0j))
    assert close(p.conj() * p, QArray(n2 + 0j))
    np.testing.assert_allclose(abs(p), np.linalg.norm(p.to_array(), axis=1))
    np.testing.assert_allclose(abs(p * q), abs(p) * abs(q), rtol=1e-12)  # multiplicative norm
    ones = QArray(np.ones(30) + 0j)
    assert close(p * p.inverse(), ones) and close(p.inverse() * p, ones)
    assert close(p.inverse(), p.conj() / p.norm2())
    assert close((p * q).inverse(), q.inverse() * p.inverse())
    u = random_unit_quaternions(30, rng)
    np.testing.assert_allclose(abs(u), 1.0, atol=1e-12)
    assert close(u.inverse(), u.conj())  # unit quaternions: inverse = conjugate


def test_matrix_conjugate_transpose_properties():
    """Section 3.3.2 properties 1-4."""
    rng = np.random.default_rng(4)
    X, Y = rand_q(rng, 3, 4), rand_q(rng, 4, 2)
    assert close(X.conj().T, X.T.conj())  # (1)
    assert close((X @ Y).H, Y.H @ X.H, atol=1e-12)  # (2)
    assert not close((X @ Y).conj(), X.conj() @ Y.conj(), atol=1e-3)  # (3)
    assert not close((X @ Y).T, Y.T @ X.T, atol=1e-3)  # (4)
    x, y = rand_q(rng, 5, 1), rand_q(rng, 5, 1)
    assert close(x.H @ y, (y.H @ x).conj())  # <x, y> = conj(<y, x>)
    np.testing.assert_allclose((x.H @ x).w, np.sum(x.norm2()), rtol=1e-12)


# ---- real and complex representations ----------------------------------------------------------
def test_real_representation_block_and_homomorphism():
    rng = np.random.default_rng(5)
    q = rand_q(rng, 1, 1)
    a, b, c, d = q.to_array()[0, 0]
    expected = np.array([[a, -b, -c, -d], [b, a, -d, c], [c, d, a, -b], [d, -c, b, a]])
    np.testing.assert_allclose(real_representation(q), expected)
    A, B = rand_q(rng, 3, 4), rand_q(rng, 4, 5)
    np.testing.assert_allclose(real_representation(A @ B), real_representation(A) @ real_representation(B), atol=1e-12)
    np.testing.assert_allclose(real_representation(A + A), 2 * real_representation(A))
    np.testing.assert_allclose(real_representation(A.H), real_representation(A).T)  # X'^T = X*
    np.testing.assert_allclose(real_representation(identity(3)), np.eye(12))
    # applying the representation to the (w, x, y, z) column of a vector is the product
    x = rand_q(rng, 4, 1)
    col = x.to_array().reshape(-1)
    np.testing.assert_allclose(real_representation(A) @ col, (A @ x).to_array().reshape(-1), atol=1e-12)


def test_complex_adjoint_homomorphism_and_hermitian_spectrum():
    rng = np.random.default_rng(6)
    A, B = rand_q(rng, 3, 4), rand_q(rng, 4, 2)
    np.testing.assert_allclose(complex_adjoint(A @ B), complex_adjoint(A) @ complex_adjoint(B), atol=1e-12)
    np.testing.assert_allclose(complex_adjoint(A.H), complex_adjoint(A).conj().T)
    np.testing.assert_allclose(complex_adjoint(identity(3)), np.eye(6))
    G = rand_q(rng, 4, 4)
    H = G @ G.H
    ev = np.linalg.eigvalsh(complex_adjoint(H))
    np.testing.assert_allclose(ev[0::2], ev[1::2], atol=1e-10)  # each eigenvalue twice
    ev4 = np.linalg.eigvalsh(real_representation(H))
    np.testing.assert_allclose(ev4[0::4], ev[0::2], atol=1e-10)  # four times in the real one


def test_from_complex_adjoint_column_round_trip():
    rng = np.random.default_rng(7)
    v = rand_q(rng, 5, 3)
    chi = complex_adjoint(v)
    assert close(from_complex_adjoint_column(chi[:, :3]), v)
    x = chi[:, 0]
    assert close(from_complex_adjoint_column(x), v[:, 0])
    Jx = np.concatenate([-x[5:].conj(), x[:5].conj()])  # J x = [z2; conj z1]
    np.testing.assert_allclose(Jx, chi[:, 3])
    # J x is the image of v j (up to sign): the same quaternion line
    assert close(from_complex_adjoint_column(Jx), -(v[:, 0] * J_))


# ---- rotations (section 3.3.3) -----------------------------------------------------------------
def test_rotate_is_rodrigues_by_twice_the_angle():
    """(3.2): q p conj(q) with q = [cos t, sin t v] rotates p by 2t about v."""
    rng = np.random.default_rng(8)
    axis = rng.standard_normal((20, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    theta = rng.uniform(-np.pi, np.pi, 20)
    q = QArray.from_components(np.cos(theta), *(np.sin(theta)[:, None] * axis).T)
    p = rng.standard_normal((20, 3))
    rotated = rotate(q, p)
    np.testing.assert_allclose(rotated.w, 0, atol=1e-12)  # stays pure
    a = 2 * theta[:, None]
    vp = np.sum(axis * p, axis=1, keepdims=True)
    rodrigues = (1 - np.cos(a)) * vp * axis + np.cos(a) * p + np.sin(a) * np.cross(axis, p)
    np.testing.assert_allclose(vector_part(rotated), rodrigues, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(vector_part(rotated), axis=1), np.linalg.norm(p, axis=1))


def test_rotation_about_z_by_quarter_turn():
    t = np.pi / 4  # q = [cos t, sin t e_z] rotates by 2t = 90 degrees
    q = QArray.from_components(np.cos(t), 0, 0, np.sin(t))
    np.testing.assert_allclose(vector_part(rotate(q, np.array([1.0, 0, 0]))), [0, 1, 0], atol=1e-15)


# ---- construction and containers ---------------------------------------------------------------
def test_pure_vector_part_and_array_round_trips():
    rng = np.random.default_rng(9)
    xyz = rng.standard_normal((6, 3))
    p = pure(xyz)
    np.testing.assert_allclose(p.w, 0)
    np.testing.assert_allclose(vector_part(p), xyz)
    a = rng.standard_normal((2, 3, 4))
    np.testing.assert_allclose(QArray.from_array(a).to_array(), a)
    q = QArray.from_components(1, 2, 3, 4)
    assert (q.w, q.x, q.y, q.z) == (1, 2, 3, 4)
    assert close(q, ONE + 2 * I_ + 3 * J_ + 4 * K_)


def test_real_arrays_mix_in_and_complex_is_rejected():
    rng = np.random.default_rng(10)
    A = rand_q(rng, 3, 3)
    R = rng.standard_normal((3, 3))
    assert close(R @ A, as_qarray(R) @ A)
    assert close(A @ R, A @ as_qarray(R))
    assert close(A + R, A + as_qarray(R))
    with pytest.raises(TypeError):
        as_qarray(np.ones(3, dtype=complex))
    with pytest.raises(ValueError):
        QArray(np.ones(3), np.ones(4))
    assert close(identity(3) @ A, A)
    assert np.all(zeros((2, 2)).to_array() == 0)
