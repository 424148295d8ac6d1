"""Quaternion singular value decomposition (thesis section 3.4).

Two ways to compute ``Y = U diag(s) V*`` for a quaternion matrix ``Y`` (n x m):

* :func:`qsvd_householder` is the direct method of section 3.4 (Sangwine and Le Bihan):
  :func:`bidiagonalize` reduces ``Y`` to a *real* bidiagonal ``Z = L* Y R`` with quaternion
  Householder transformations (Algorithm 1, with the function ``H`` as :func:`householder`), a
  real SVD of ``Z`` follows, and ``U = L U'``, ``V* = V'^T R*`` (Algorithm 2).
* :func:`qsvd` is the indirect method the same section opens with: the SVD of the 2n x 2m
  complex adjoint ``chi(Y)`` by LAPACK (``gesdd``), whose singular values come in equal pairs,
  followed by the extraction of an orthonormal quaternion basis from each pair or cluster of
  pairs.  It is meant as the fast path; section 3.4 notes that it does twice the work of a
  direct quaternion method, and ``benchmarks/bench_qsvd.py`` compares the two (at n = 400 they
  are about equally fast here: the adjoint SVD costs twice the flops but runs in LAPACK, the
  Householder loop runs in Python over BLAS-2 updates).

Both return ``(U, s, Vh)`` like :func:`numpy.linalg.svd`: ``s`` real, descending, of length
``min(n, m)``; ``U`` and ``Vh = V*`` quaternion (:class:`~qcore.quaternion.QArray`).  Unlike numpy
the default is ``full_matrices=False`` for both.

The Householder path (Algorithms 1 and 2) lives in :mod:`qcore.qhouseholder`; this module is
the fast path and the public import path of both.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .qfactor import qcholesky, qsolve_triangular
from .qhouseholder import (
    _EPS,
    LinAlgError,
    _accumulate,
    _as_matrix,
    _deinterleave,
    _empty,
    _house,
    _hstack,
    _identity,
    _interleave,
    _left_reflect,
    _qmul,
    _rescaled,
    bidiagonalize,
    householder,
    qsvd_householder,
)
from .quaternion import QArray, complex_adjoint, from_complex_adjoint_column

__all__ = ["householder", "bidiagonalize", "qsvd_householder", "qsvd"]


# ==== fast path: complex adjoint + LAPACK ======================================================
def _pivoted_qgs(C: QArray, count: int, basis: QArray | None = None) -> QArray:
    """Pick ``count`` orthonormal quaternion vectors from the span of the columns of ``C``.

    Pivoted quaternion Gram–Schmidt: the columns are first projected off ``basis`` (twice);
    then, ``count`` times, the remaining column of largest norm is normalized, taken, and
    projected out of all the others with ``C <- (I - q q*) C``.  In complex-adjoint terms the
    quaternion projection removes both ``x`` and ``J x`` (the two columns of ``chi(q)``), so a
    set of 2p orthonormal complex vectors spanning (nearly) a J-invariant space yields p
    orthonormal quaternion vectors even when the complex vectors are arbitrary rotations inside
    a cluster of equal singular values.  If the candidates run out (norm < 1e-3), canonical
    basis vectors are used instead, so the result is always orthonormal.
    """
    n = C.shape[0]
    if basis is not None and basis.shape[1]:
        for _ in range(2):
            C = C - basis @ (basis.H @ C)
    else:
        basis = None
    S = _interleave(C)
    out = np.zeros((n, 2 * count), dtype=np.complex128)
    for t in range(count):
        norms = (np.abs(S) ** 2).sum(axis=0).reshape(-1, 2).sum(axis=1) if S.shape[1] else np.zeros(0)
        j = int(np.argmax(norms)) if norms.size else -1
        if j < 0 or norms[j] < 1e-6:
            q = _canonical_candidate(n, _deinterleave(out[:, : 2 * t]), basis)
        else:
            q = S[:, 2 * j : 2 * j + 2] / np.sqrt(norms[j])
            if t:  # one reorthogonalization against the vectors already taken
                Qt = _deinterleave(out[:, : 2 * t])
                qq = QArray(q[:, 0:1], q[:, 1:2])
                qq = qq - Qt @ (Qt.H @ qq)
                nq = np.sqrt(qq.norm2().sum())
                q = np.column_stack([qq.z1[:, 0], qq.z2[:, 0]]) / nq
        out[:, 2 * t : 2 * t + 2] = q
        if t + 1 < count and S.shape[1]:
            _left_reflect(S, q)  # with ||q|| = 1, (I - q q*) is the projection off q
    return _deinterleave(out)


def _canonical_candidate(n: int, taken: QArray, basis: QArray | None) -> np.ndarray:
    """Unit quaternion vector orthogonal to ``taken`` and ``basis``, from the canonical basis."""
    E = _identity(n)
    for B in (basis, taken):
        if B is not None and B.shape[1]:
            for _ in range(2):
                E = E - B @ (B.H @ E)
    norms = E.norm2().sum(axis=0)
    j = int(np.argmax(norms))
    if norms[j] < 1e-12:
        raise LinAlgError("qsvd: could not complete an orthonormal quaternion basis")
    q = E[:, j] / np.sqrt(norms[j])
    return np.column_stack([q.z1, q.z2])


def _complement(B: QArray, count: int) -> QArray:
    """``count`` orthonormal columns orthogonal to the (orthonormal) columns of ``B`` (n x r).

    Columns ``r .. r+count`` of the unitary factor of the quaternion Householder QR of ``B``
    (the reflectors of :func:`householder`, scalars carried lazily as in :func:`_bidiag_tall`,
    accumulated in compact WY blocks).
    """
    n, r = B.shape
    if count == 0:
        return _empty(n, 0)
    if r == 0:
        return _identity(n)[:, :count]
    W = _interleave(B)
    g1, g2 = np.ones(n, dtype=np.complex128), np.zeros(n, dtype=np.complex128)  # D_L
    left = []
    for k in range(r):
        c1, c2 = _qmul(g1[k:], g2[k:], W[k:, 2 * k], W[k:, 2 * k + 1])  # true column k
        z1, z2, u1, u2, _ = _house(c1, c2)
        left.append((z1, z2, u1, u2))
        if k + 1 < r:
            _left_reflect(W[k:, 2 * k + 2 :], np.column_stack(_qmul(g1[k:].conj(), -g2[k:], u1, u2)))
            g1[k:], g2[k:] = _qmul(z1, z2, g1[k:], g2[k:])
    return _accumulate(left, n, r + count, offset=0, first_col=r)


def _orthonormalize(X: QArray) -> QArray:
    """Orthonormalize the columns of a well-conditioned quaternion matrix ``X``, in order.

    Cholesky QR, ``X <- X R^-1`` with ``X* X = R* R`` (:func:`qcore.qfactor.qcholesky`): each
    column is corrected only against the columns before it, so errors are pushed towards the
    last (smallest singular value) columns and ``X* (X_c D)`` stays upper triangular.  When
    ``X* X = I + E`` with ``||E||_F < 1e-8``, its first-order version ``R^-1 ~ I - F``,
    ``F = triu(E, 1) + diag(E)/2``, is used instead (one GEMM; it leaves ``<= 3 ||E||_F^2``).
    Raises :class:`_IllConditioned` if ``X`` is far from orthonormal (``max|E| > 0.5``).
    """
    if X.shape[1] == 0:
        return X
    r = X.shape[1]
    eye = _identity(r)
    for _ in range(3):
        E = X.H @ X - eye
        Ea = np.abs(E.to_array())
        if Ea.max() < 1e-14:
            break
        if Ea.max() > 0.5:
            raise _IllConditioned(float(Ea.max()))
        if np.sqrt(np.sum(Ea**2)) < 1e-8:
            F = QArray(np.triu(E.z1, 1), np.triu(E.z2, 1))
            F.z1[np.arange(r), np.arange(r)] = 0.5 * np.diagonal(E.z1).real
            X = X - X @ F
            break
        try:
            R = qcholesky(E + eye, check_hermitian=False)
        except LinAlgError:
            raise _IllConditioned(float(Ea.max())) from None
        X = qsolve_triangular(R, X.H, trans="C").H  # X R^-1 = (R^-* X*)*
    return X


class _IllConditioned(Exception):
    """Raised by :func:`_orthonormalize` when the columns are far from orthonormal."""


def _sequential_basis(groups) -> QArray:
    """Fallback of :func:`_qsvd_tall`: ``groups`` is a list of ``(candidates, count)``; each
    group's vectors are picked by :func:`_pivoted_qgs` orthogonally to all earlier groups."""
    basis = None
    for C, count in groups:
        B = _pivoted_qgs(C, count, basis)
        basis = B if basis is None else _hstack(basis, B)
    return basis


def _complex_svd(C: np.ndarray, full: bool):
    try:
        return scipy.linalg.svd(C, full_matrices=full, lapack_driver="gesdd", check_finite=False)
    except LinAlgError:
        return scipy.linalg.svd(C, full_matrices=full, lapack_driver="gesvd", check_finite=False)


def _qsvd_tall(Y: QArray, full: bool, k: int | None):
    """:func:`qsvd` for ``n >= m``."""
    n, m = Y.shape
    kk = m if k is None else k
    if m == 0:
        return (_identity(n) if full else _empty(n, 0)), np.zeros(0), _empty(0, 0)
    # Only the singular values and the right vectors are used (U is rebuilt from Y V).
    _, sig, Qh = _complex_svd(complex_adjoint(Y), False)
    Q = Qh.conj().T
    tol = max(2 * n, 2 * m) * _EPS * sig[0]
    spair = 0.5 * (sig[0::2] + sig[1::2])  # quaternion singular values, each twice in sig
    rank = int(np.count_nonzero(spair > tol))

    # Clusters of pairs: a boundary after pair i when sig[2i+1] - sig[2i+2] > tol.  Boundaries
    # only fall between pairs, so the two complex vectors of a quaternion vector stay together.
    starts = ends = np.zeros(0, dtype=int)
    if rank:
        gaps = sig[1 : 2 * rank - 1 : 2] - sig[2 : 2 * rank : 2]
        starts = np.concatenate([[0], np.flatnonzero(gaps > tol) + 1]).astype(int)
        ends = np.concatenate([starts[1:], [rank]]).astype(int)
    keep = starts < kk
    starts, ends = starts[keep], ends[keep]
    rn = int(ends[-1]) if ends.size else 0  # nonzero triplets computed (>= min(kk, rank))
    sizes = ends - starts
    singles = starts[sizes == 1]

    # Right vectors: one quaternion vector per pair, chosen by pivoted Gram–Schmidt inside each
    # cluster, then orthonormalized across clusters.
    Vc = from_complex_adjoint_column(Q[:, 0 : 2 * rn : 2]).copy()
    for a, b in zip(starts[sizes > 1], ends[sizes > 1]):
        Vc[:, a:b] = _pivoted_qgs(from_complex_adjoint_column(Q[:, 2 * a : 2 * b]), b - a)
    try:
        V = _orthonormalize(Vc)
    except _IllConditioned:  # clusters misjudged: orthogonalize group by group instead
        V = _sequential_basis(
            [(from_complex_adjoint_column(Q[:, 2 * a : 2 * b]), b - a) for a, b in zip(starts, ends)]
        )

    # Left vectors: U = Y V / s, orthonormalized; then each cluster's block M = U* Y V is
    # diagonalized exactly (a unit-quaternion phase for single pairs, Algorithm 2 on the block
    # for clusters), which makes Y V = U diag(s) hold to rounding.
    W = Y @ V
    Uc = W / spair[None, :rn]
    try:
        U = _orthonormalize(Uc)
    except _IllConditioned:
        U = _sequential_basis([(Uc[:, a:b], b - a) for a, b in zip(starts, ends)]) if rn else Uc
    s = np.zeros(rn)
    if singles.size:
        mq = (U[:, singles].conj() * W[:, singles]).sum(axis=0)  # u_i* (Y v_i)
        mabs = np.abs(mq)
        s[singles] = mabs
        safe = np.where(mabs > 0, mabs, 1.0)
        phase = QArray(np.where(mabs > 0, mq.z1 / safe, 1.0), np.where(mabs > 0, mq.z2 / safe, 0.0))
        U[:, singles] = U[:, singles] * phase[None, :]
    for a, b in zip(starts[sizes > 1], ends[sizes > 1]):
        A, sg, Bh = qsvd_householder(U[:, a:b].H @ W[:, a:b])
        U[:, a:b] = U[:, a:b] @ A
        V[:, a:b] = V[:, a:b] @ Bh.H
        s[a:b] = sg
    order = np.argsort(-s, kind="stable")
    if np.any(order != np.arange(rn)):
        U, s, V = U[:, order], s[order], V[:, order]

    # Numerically zero singular values (<= tol) and the rest of a full U: any orthonormal
    # completion is valid; take the orthogonal complement from a quaternion Householder QR.
    nz = max(kk - rn, 0)  # zero triplets wanted
    if nz:
        V = _hstack(V, _complement(V, nz))
        s = np.concatenate([s, spair[rn : rn + nz]])
    nu = (n if full else kk) - rn
    if nu > 0:
        U = _hstack(U, _complement(U, nu))
    if not full:
        U = U[:, :kk]
    return U, s[:kk], V[:, :kk].H


def qsvd(Y, full_matrices: bool = False, k: int | None = None):
    """Quaternion SVD ``Y = U diag(s) V*`` through the complex adjoint and LAPACK (section 3.4).

    The 2n x 2m complex adjoint ``chi(Y) = [[Y1, Y2], [-conj Y2, conj Y1]]`` has the singular
    values of ``Y``, each twice, and for a quaternion singular vector ``v`` both columns of
    ``chi(v)``, ``x = [v1; -conj v2]`` and ``J x = [v2; conj v1]``, are complex singular
    vectors.  After LAPACK's SVD of ``chi(Y)`` (``gesdd``; an SVD rather than ``eigh`` of the
    Gram matrix, which would square the condition number), the values are grouped into pairs
    and clusters of nearly equal pairs (gap ``<= max(2n, 2m) eps s_max``), and:

    * ``V``: one quaternion vector per pair, picked inside each cluster by pivoted quaternion
      Gram–Schmidt (which projects out both ``x`` and ``J x``), orthonormalized across clusters;
    * ``U``: ``Y V / s``, orthonormalized in order (Cholesky QR); each cluster's block ``U* Y V`` is then diagonalized
      exactly (Algorithm 2 on the block, or a unit-quaternion phase for a single pair);
    * singular values ``<= max(2n, 2m) eps s_max`` count as zero: they are returned as computed
      (noise level) and their ``U``/``V`` columns (and the extra columns of a full ``U`` or
      ``V``) are an orthonormal completion, from a quaternion Householder QR of the others.

    If the quick per-pair extraction comes out far from orthonormal (a cluster misjudged by the
    tolerance), the vectors are instead orthogonalized group by group against all earlier ones.

    Returns ``(U, s, Vh)`` like :func:`numpy.linalg.svd` (``full_matrices=False`` by default):
    ``s`` real, descending, of length ``r = min(n, m)`` (or ``k``); ``U`` n x r (n x n if
    ``full_matrices``), ``Vh`` r x m (m x m).  ``k`` keeps only the ``k`` largest triplets
    (``U`` n x k, ``Vh`` k x m); it cannot be combined with ``full_matrices``.  (The adjoint's
    SVD is still computed in full; ``k`` only trims the quaternion post-processing.)
    """
    Y = _as_matrix(Y)
    n, m = Y.shape
    r = min(n, m)
    if k is not None:
        if full_matrices:
            raise ValueError("k (truncated SVD) cannot be combined with full_matrices=True")
        if int(k) != k or not 0 <= k <= r:
            raise ValueError(f"k must be an integer between 0 and min(n, m) = {r}, got {k!r}")
        k = int(k)
    Y, ex = _rescaled(Y)
    if n >= m:
        U, s, Vh = _qsvd_tall(Y, full_matrices, k)
    else:
        Vh, s, U = _qsvd_tall(Y.H, full_matrices, k)  # Y* = V s U*
        U, Vh = U.H, Vh.H
    return U, np.ldexp(s, ex), Vh
