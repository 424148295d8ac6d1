"""Quaternion Householder bidiagonalization and the direct QSVD (thesis section 3.4, Algorithms 1
and 2): :func:`householder` (the function ``H``), :func:`bidiagonalize` (``Z = L* Y R`` real
bidiagonal) and :func:`qsvd_householder` (``U = L U'``, ``V* = V'^T R*``), with the layout helpers
the fast path of :mod:`qcore.qsvd` shares.

Implementation notes (Householder path).  Reflectors are never formed: a reflector is the pair
``(z, u)``, applied with rank-1 updates.  A quaternion matrix being transformed is held as one
complex array with interleaved columns ``[A1[:, 0], A2[:, 0], A1[:, 1], ...]`` (for
``A = A1 + A2 j``), so that ``u* A`` and ``A - u (u* A)`` (and ``A u``, ``A - (A u) u*``) are
each one complex GEMM with an inner dimension of 2; the left and right updates of a step share
one pass.  The unit scalars ``z`` are carried in diagonal matrices instead of being multiplied
into the matrix (see the comment above :func:`_bidiag_tall`), and ``L`` and ``R`` are
accumulated in blocks (compact WY form), with quaternion GEMMs.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .quaternion import QArray, as_qarray

__all__ = ["householder", "bidiagonalize", "qsvd_householder"]

LinAlgError = np.linalg.LinAlgError
_SQRT2 = np.sqrt(2.0)
_EPS = np.finfo(float).eps


# ==== helpers: validation and layout ==========================================================
def _as_matrix(Y, name: str = "Y") -> QArray:
    Y = as_qarray(Y)
    if Y.ndim != 2:
        raise ValueError(f"{name} must be a quaternion matrix (2-D), got shape {Y.shape}")
    if not (np.all(np.isfinite(Y.z1)) and np.all(np.isfinite(Y.z2))):
        raise ValueError(f"{name} must not contain infs or NaNs")
    return QArray(Y.z1.astype(np.complex128, copy=False), Y.z2.astype(np.complex128, copy=False))


def _rescaled(Y: QArray) -> tuple[QArray, int]:
    """``(Y 2^-e, e)``, with the power of two chosen so that max|y_ij| is about 1 when it lies
    outside [1e-100, 1e100] (exact scaling; keeps Gram matrices and norms in range)."""
    big = max(float(np.max(np.abs(Y.z1), initial=0.0)), float(np.max(np.abs(Y.z2), initial=0.0)))
    if big == 0.0 or 1e-100 <= big <= 1e100:
        return Y, 0
    e = int(np.frexp(big)[1])

    def scale(z):
        return np.ldexp(z.real, -e) + 1j * np.ldexp(z.imag, -e)

    return QArray(scale(Y.z1), scale(Y.z2)), e


def _interleave(Y: QArray) -> np.ndarray:
    """(n, 2m) complex array with columns z1[:, 0], z2[:, 0], z1[:, 1], z2[:, 1], ..."""
    n, m = Y.shape
    W = np.empty((n, 2 * m), dtype=np.complex128)
    W[:, 0::2] = Y.z1
    W[:, 1::2] = Y.z2
    return W


def _deinterleave(W: np.ndarray) -> QArray:
    return QArray(np.ascontiguousarray(W[:, 0::2]), np.ascontiguousarray(W[:, 1::2]))


def _hstack(*blocks: QArray) -> QArray:
    return QArray(np.hstack([b.z1 for b in blocks]), np.hstack([b.z2 for b in blocks]))


def _empty(n: int, k: int) -> QArray:
    return QArray(np.zeros((n, k), complex), np.zeros((n, k), complex))


# ==== reflectors ==============================================================================
def _house(y1: np.ndarray, y2: np.ndarray, v: np.ndarray | None = None):
    """Core of :func:`householder` on the complex parts of ``y = y1 + y2 j``.

    Returns ``(z1, z2, u1, u2, norm_y)`` with ``z = z1 + z2 j`` and ``u = u1 + u2 j``.  ``v=None``
    means ``v = e1``.  See :func:`householder` for the construction.
    """
    size = y1.shape[0]
    scale = max(float(np.max(np.abs(y1), initial=0.0)), float(np.max(np.abs(y2), initial=0.0)))
    if scale == 0.0:  # y = 0: any reflector works; take u = sqrt(2) v, z = 1.
        u1 = np.zeros(size, dtype=np.complex128)
        if v is None:
            u1[0] = _SQRT2
        else:
            u1[:] = _SQRT2 * v
        return 1.0 + 0j, 0j, u1, np.zeros(size, dtype=np.complex128), 0.0
    # Scale by a power of two near max|y| (exact, also for subnormal y) so that the norms
    # below can neither overflow nor underflow.
    ex = -int(np.frexp(scale)[1])
    a1 = np.ldexp(y1.real, ex) + 1j * np.ldexp(y1.imag, ex)
    a2 = np.ldexp(y2.real, ex) + 1j * np.ldexp(y2.imag, ex)
    ny = np.sqrt(np.vdot(a1, a1).real + np.vdot(a2, a2).real)
    if v is None:
        al1, al2 = a1[0], a2[0]
    else:
        al1, al2 = v @ a1, v @ a2  # alpha = v^T y (v real)
    amod = np.hypot(abs(al1), abs(al2))
    mu1, mu2 = (al1 / amod, al2 / amod) if amod > 0 else (1.0 + 0j, 0j)
    # w = -|y| v mu;  d = y - w  (no cancellation: |d|^2 = 2|y|^2 + 2|y||alpha| >= 2|y|^2)
    d1, d2 = a1.astype(np.complex128, copy=True), a2.astype(np.complex128, copy=True)
    if v is None:
        d1[0] += ny * mu1
        d2[0] += ny * mu2
    else:
        d1 += (ny * mu1) * v
        d2 += (ny * mu2) * v
    nd = np.sqrt(np.vdot(d1, d1).real + np.vdot(d2, d2).real)
    c = _SQRT2 / nd
    # z = -conj(mu) = -conj(mu1) + mu2 j, so that z w = |y| v
    return -np.conj(mu1), mu2, d1 * c, d2 * c, float(np.ldexp(ny, -ex))


def householder(y, v=None):
    """The quaternion Householder function ``H(y, v)`` of Algorithm 1 (section 3.4).

    For a quaternion vector ``y`` (shape (n,)) and a real unit vector ``v`` (default ``e1``),
    returns the unit quaternion ``z`` (a 0-d :class:`QArray`) and the quaternion vector ``u``
    (shape (n,), ``||u|| = sqrt(2)``) with

        z (I - u u*) y = ||y|| v,

    so that ``H = z (I - u u*)`` is unitary (lines 23-27 of Algorithm 1).

    Construction: let ``alpha = v^T y`` and ``mu = alpha / |alpha|`` (``mu = 1`` if
    ``alpha = 0``).  The target ``w = -||y|| v mu`` has ``||w|| = ||y||`` and a real inner
    product ``w* y = -||y|| |alpha|``, which is what a quaternion reflection needs; then
    ``u = sqrt(2) (y - w) / ||y - w||`` gives ``(I - u u*) y = w`` and ``z = -conj(mu)`` turns
    ``w`` into ``||y|| v``.  The sign of ``w`` is chosen so that ``||y - w||^2 >= 2 ||y||^2``:
    there is no cancellation, and no division by zero even when ``y`` is already parallel to
    ``v``.  For ``y = 0``, ``z = 1`` and ``u = sqrt(2) v``.

    The reflector is meant to be kept in this implicit form ``(z, u)``; apply it to a matrix as
    ``z * (A - u (u* A))`` (a rank-1 update).
    """
    y = as_qarray(y)
    if y.ndim != 1 or y.shape[0] == 0:
        raise ValueError(f"y must be a non-empty quaternion vector, got shape {y.shape}")
    n = y.shape[0]
    if v is None:
        v = np.zeros(n)
        v[0] = 1.0
    v = np.asarray(v)
    if np.iscomplexobj(v) or v.shape != (n,):
        raise ValueError(f"v must be a real vector of length {n}, got {v.dtype} of shape {v.shape}")
    v = v.astype(float)
    if abs(np.linalg.norm(v) - 1.0) > 1e-10:
        raise ValueError(f"v must be a unit vector, got norm {np.linalg.norm(v):.6g}")
    y1 = y.z1.astype(np.complex128, copy=False)
    y2 = y.z2.astype(np.complex128, copy=False)
    if not (np.all(np.isfinite(y1)) and np.all(np.isfinite(y2))):
        raise ValueError("y must not contain infs or NaNs")
    z1, z2, u1, u2, _ = _house(y1, y2, v)
    return QArray(np.asarray(z1, dtype=complex), np.asarray(z2, dtype=complex)), QArray(u1, u2)


# Kernels on interleaved blocks S (p x 2q) of a quaternion matrix A (p x q); U = [u1, u2].
def _reflector_row(G: np.ndarray) -> np.ndarray:
    """From ``G = U^H S`` (2 x 2q) build ``Wi`` (2 x 2q) with ``U @ Wi`` = interleaved ``u (u* A)``."""
    w1 = G[0, 0::2] + G[1, 1::2].conj()  # w = u* A
    w2 = G[0, 1::2] - G[1, 0::2].conj()
    Wi = np.empty_like(G)
    Wi[0, 0::2] = w1
    Wi[1, 0::2] = -w2.conj()
    Wi[0, 1::2] = w2
    Wi[1, 1::2] = w1.conj()
    return Wi  # u w = (u1 w1 - u2 conj(w2)) + (u1 w2 + u2 conj(w1)) j


def _left_reflect(S: np.ndarray, U: np.ndarray) -> None:
    """``A <- (I - u u*) A`` in place: two GEMMs with inner dimension 2."""
    S -= U @ _reflector_row(U.conj().T @ S)


def _right_factors(U: np.ndarray):
    """``K`` (2q x 2) and ``Kr`` (2 x 2q) with ``S @ K`` = ``A u`` and ``P @ Kr`` = ``p u*``."""
    q = U.shape[0]
    K = np.empty((2 * q, 2), dtype=np.complex128)
    K[0::2] = U
    K[1::2, 0] = -U[:, 1].conj()
    K[1::2, 1] = U[:, 0].conj()
    Kr = np.empty((2, 2 * q), dtype=np.complex128)
    Kr[:, 0::2] = U.conj().T
    Kr[0, 1::2] = -U[:, 1]
    Kr[1, 1::2] = U[:, 0]
    return K, Kr


def _qmul(a1, a2, b1, b2):
    """Elementwise Hamilton product of ``a1 + a2 j`` and ``b1 + b2 j`` (complex parts)."""
    return a1 * b1 - a2 * np.conj(b2), a1 * b2 + a2 * np.conj(b1)


# ==== Algorithm 1: bidiagonalization ============================================================
#
# The unit scalars z of the reflectors H = z (I - u u*) are applied lazily.  The working matrix
# is kept as A = D_L A_s D_R with A_s stored and D_L, D_R diagonal matrices of unit quaternions
# (the scalars seen so far).  Because a diagonal unitary D satisfies
# (I - u u*) D = D (I - (D* u)(D* u)*), a reflector acting on A is a plain reflector with the
# vector D* u acting on A_s, and the scalar z only updates the diagonal (z D_L, or D_R conj(z)).
# The reflectors themselves are exactly those of Algorithm 1 (H(y, e1) of the true column or
# row y), but no pass over the matrix is spent on multiplying it by z.
def _bidiag_tall(Y: QArray, full: bool):
    """Golub–Kahan sweep of Algorithm 1 for ``n >= m``: returns ``L, d, e, R`` with
    ``Y = L B R*``, ``B`` upper bidiagonal with diagonal ``d`` and superdiagonal ``e``.

    The recursion of Algorithm 1 alternates a left transformation on column k (rows k:) and,
    through the recursive call on ``Y[:, 2:m]*``, a right one on row k (columns k+1:); this loop
    performs the same steps in the same order.  Step k applies ``H_k = z_k (I - u_k u_k*) =
    H(A[k:, k], e1)`` on the left and then ``A <- A H'_k*`` with ``H'_k = H(conj(A[k, k+1:])^T, e1)``
    on the right, so that column k becomes ``d_k e1`` and row k ``e_k e1^T``.
    """
    n, m = Y.shape
    W = _interleave(Y)  # A_s
    gl1, gl2 = np.ones(n, dtype=np.complex128), np.zeros(n, dtype=np.complex128)  # D_L
    gr1, gr2 = np.ones(m, dtype=np.complex128), np.zeros(m, dtype=np.complex128)  # D_R
    d = np.zeros(m)
    e = np.zeros(max(m - 1, 0))
    left, right = [], []
    for k in range(m):
        # true column k (rows k:) = D_L A_s[k:, k] D_R[k]
        c1, c2 = _qmul(W[k:, 2 * k], W[k:, 2 * k + 1], gr1[k], gr2[k])
        c1, c2 = _qmul(gl1[k:], gl2[k:], c1, c2)
        z1, z2, u1, u2, d[k] = _house(c1, c2)
        left.append((z1, z2, u1, u2))
        if k + 1 >= m:
            break
        # Left reflector on rows k:, fused with the right one on rows k+1: (one pass fewer):
        # with t = D_L* u and w = t* A_s, the left update is A_s - t w; row k of it gives the
        # right reflector t' = D_R u', and the trailing rows become
        #   A' - (A' t') t'*,  A' = A_s[k+1:] - t[1:] w,  A' t' = A_s[k+1:] t' - t[1:] (w t').
        T = np.column_stack(_qmul(gl1[k:].conj(), -gl2[k:], u1, u2))  # D_L* u
        S = W[k:, 2 * k + 2 :]
        Wi = _reflector_row(T.conj().T @ S)  # interleaved w = t* A_s
        row = S[0] - T[0] @ Wi  # row k after the left update
        gl1[k:], gl2[k:] = _qmul(z1, z2, gl1[k:], gl2[k:])  # D_L <- z D_L
        # true row k (columns k+1:) = D_L[k] row D_R[k+1:]; reflect b = conj(row)^T
        r1, r2 = _qmul(row[0::2], row[1::2], gr1[k + 1 :], gr2[k + 1 :])
        r1, r2 = _qmul(gl1[k], gl2[k], r1, r2)
        z1, z2, u1, u2, e[k] = _house(r1.conj(), -r2)
        right.append((z1, z2, u1, u2))
        K, Kr = _right_factors(np.column_stack(_qmul(gr1[k + 1 :], gr2[k + 1 :], u1, u2)))  # D_R u'
        rest = S[1:]
        P = rest @ K - T[1:] @ (Wi @ K)  # A' t'
        rest -= np.hstack([T[1:], P]) @ np.vstack([Wi, Kr])
        gr1[k + 1 :], gr2[k + 1 :] = _qmul(gr1[k + 1 :], gr2[k + 1 :], np.conj(z1), -z2)  # D_R conj(z')

    # L = H_0* H_1* ... H_{m-1}*, accumulated backwards on the identity (only the trailing block
    # of the partial product differs from I), with H_k* = (I - u u*) conj(z_k).
    L = _accumulate(left, n, n if full else m, offset=0)
    # R = H'_0* H'_1* ... (H'_k acting on rows/columns k+1:).
    R = _accumulate(right, m, m, offset=1)
    return L, d, e, R


_BLOCK = 32  # reflectors per compact-WY block in _accumulate


def _accumulate(reflectors, n: int, ncols: int, offset: int, first_col: int = 0) -> QArray:
    """``H_0* H_1* ... I[:, first_col:ncols]`` for ``H_k = z_k (I - u_k u_k*)`` on rows ``k+offset:``.

    ``H_k* = (I - u_k u_k*) conj(z_k)``.  With the scalars moved into a diagonal ``D`` on the
    left (as in the sweep) the product is ``D (I - t_0 t_0*) (I - t_1 t_1*) ...`` with
    ``t_k = D_k* u_k``, ``D_k`` the diagonal of the scalars ``conj(z_k) ... conj(z_{K-1})`` seen
    by each row.  The plain reflectors are applied backwards in blocks of ``_BLOCK`` in the
    compact WY form ``(I - t_a t_a*) ... (I - t_b t_b*) = I - V T V*`` (``T`` upper triangular),
    i.e. with quaternion matrix products (complex GEMMs) instead of rank-1 updates.
    """
    K = len(reflectors)
    h1, h2 = np.ones(n, dtype=np.complex128), np.zeros(n, dtype=np.complex128)
    ts = [None] * K
    for k in range(K - 1, -1, -1):
        z1, z2, u1, u2 = reflectors[k]
        j = k + offset
        h1[j:], h2[j:] = _qmul(np.conj(z1), -z2, h1[j:], h2[j:])  # D <- conj(z) D
        ts[k] = _qmul(h1[j:].conj(), -h2[j:], u1, u2)  # D* u
    M1 = np.zeros((n, ncols - first_col), dtype=np.complex128)
    M2 = np.zeros((n, ncols - first_col), dtype=np.complex128)
    idx = np.arange(first_col, min(n, ncols))
    M1[idx, idx - first_col] = 1.0
    for k1 in range(K, 0, -_BLOCK):
        k0 = max(0, k1 - _BLOCK)
        b, j0 = k1 - k0, k0 + offset
        V = _empty(n - j0, b)
        for i in range(b):
            V.z1[i:, i], V.z2[i:, i] = ts[k0 + i]
        G = V.H @ V
        T = _empty(b, b)
        T.z1[0, 0] = 1.0
        for i in range(1, b):  # T[:i, i] = -T[:i, :i] (V[:, :i]* v_i)
            x = -(T[:i, :i] @ G[:i, i : i + 1])
            T.z1[:i, i], T.z2[:i, i] = x.z1[:, 0], x.z2[:, 0]
            T.z1[i, i] = 1.0
        c0 = max(j0 - first_col, 0)  # columns of I before j0 are not touched yet
        Mv = QArray(M1[j0:, c0:], M2[j0:, c0:])
        upd = V @ (T @ (V.H @ Mv))
        M1[j0:, c0:] -= upd.z1
        M2[j0:, c0:] -= upd.z2
    return QArray(h1[:, None], h2[:, None]) * QArray(M1, M2)


def bidiagonalize(Y, full_matrices: bool = True):
    """Bidiagonalize a quaternion matrix: ``Y = L Z R*`` with ``Z`` real (Algorithm 1, section 3.4).

    ``L`` (n x n) and ``R`` (m x m) are unitary quaternion matrices and ``Z`` (n x m, real) is
    upper bidiagonal when ``m <= n`` and lower bidiagonal when ``m > n`` (then Algorithm 1 works
    on ``Y*`` and transposes, lines 4-6).  The diagonal and off-diagonal of ``Z`` are
    nonnegative: they are the norms ``||y||`` produced by the Householder function
    :func:`householder`, which makes each pivot real.

    Notation: Algorithm 1 writes the accumulated transformation as ``Z = L Y``; here, as in
    Algorithm 2 ("decompose Y into L Z R*"), ``L`` and ``R`` are the unitary factors with
    ``Y = L Z R*``.  The recursion is implemented as a loop over the Householder steps.

    With ``full_matrices=False`` only the needed columns are accumulated: for ``m <= n``,
    ``L`` is n x m and ``Z`` m x m; for ``m > n``, ``R`` is m x n and ``Z`` n x n.
    """
    Y = _as_matrix(Y)
    n, m = Y.shape
    wide = m > n
    X = Y.H if wide else Y
    p, q = X.shape  # p >= q
    if q == 0:
        L = _identity(p) if full_matrices else _empty(p, 0)
        R = _empty(0, 0)
        Z = np.zeros((p, 0)) if full_matrices else np.zeros((0, 0))
    else:
        L, d, e, R = _bidiag_tall(X, full_matrices)
        Z = np.zeros((p if full_matrices else q, q))
        idx = np.arange(q)
        Z[idx, idx] = d
        Z[idx[:-1], idx[1:]] = e
    if wide:  # Y* = L Z R*  =>  Y = R Z^T L*
        return R, Z.T.copy(), L
    return L, Z, R


def _identity(n: int) -> QArray:
    return QArray(np.eye(n, dtype=complex), np.zeros((n, n), dtype=complex))


def _real_svd(B: np.ndarray):
    try:
        return scipy.linalg.svd(B, lapack_driver="gesdd", check_finite=False)
    except LinAlgError:  # gesdd can fail to converge where gesvd does not
        return scipy.linalg.svd(B, lapack_driver="gesvd", check_finite=False)


# ==== Algorithm 2: QSVD through the real bidiagonal ============================================
def qsvd_householder(Y, full_matrices: bool = False):
    """Quaternion SVD by Householder bidiagonalization (Algorithm 2, section 3.4).

    Bidiagonalize ``Y = L Z R*`` (:func:`bidiagonalize`, Algorithm 1), take the real SVD
    ``Z = U' S V'^T`` (LAPACK), and return ``U = L U'``, ``s``, ``Vh = V* = V'^T R*``.

    Returns ``(U, s, Vh)`` like :func:`numpy.linalg.svd`: ``s`` real and descending, of length
    ``r = min(n, m)``; ``U`` is n x r (n x n with ``full_matrices=True``) and ``Vh`` is r x m
    (m x m), quaternion.
    """
    Y, ex = _rescaled(_as_matrix(Y))
    n, m = Y.shape
    r = min(n, m)
    L, Z, R = bidiagonalize(Y, full_matrices=full_matrices)
    if r == 0:
        U = _identity(n) if full_matrices else _empty(n, 0)
        V = _identity(m) if full_matrices else _empty(m, 0)
        return U, np.zeros(0), V.H
    Ub, s, Vbt = _real_svd(Z[:r, :r])
    if n >= m:
        U = L[:, :r] @ Ub
        if full_matrices:
            U = _hstack(U, L[:, r:])
        V = R @ Vbt.T
    else:
        U = L @ Ub
        V = R[:, :r] @ Vbt.T
        if full_matrices:
            V = _hstack(V, R[:, r:])
    return U, np.ldexp(s, ex), V.H
