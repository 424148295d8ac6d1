"""Quaternion Cholesky factorization and linear solves, through complex LAPACK.

Every routine maps the quaternion problem to a complex one with the complex adjoint of
section 3.4 (``chi(q) = [[z1, z2], [-conj z2, conj z1]]`` for ``q = z1 + z2 j``), which is an
injective algebra homomorphism: ``chi(A B) = chi(A) chi(B)`` and ``chi(A*) = chi(A)^H``.

Two layouts of the adjoint are used:

* the block layout ``[[A1, A2], [-conj A2, conj A1]]`` of :func:`qcore.quaternion.complex_adjoint`
  (for general solves, where the layout does not matter);
* the *interleaved* layout, where entry ``a_ij`` becomes the 2x2 block
  ``[[z1, z2], [-conj z2, conj z1]]`` at rows/columns ``2i, 2i+1``.  It keeps triangular
  structure: a quaternion triangular matrix with a real diagonal has an interleaved adjoint that
  is complex triangular with the diagonal ``r_11, r_11, r_22, r_22, ...``.  This is what makes
  the Cholesky factor of the adjoint the adjoint of the quaternion Cholesky factor.

A quaternion matrix ``X`` (n x k) is carried through a solve by the first column of each 2x2
block, the interleaved column form ``x[2i] = X1[i]``, ``x[2i+1] = -conj(X2[i])`` (k columns, not
2k): since ``chi`` is a homomorphism, ``chi(A) chi(X) = chi(B)`` holds column by column, and the
second column of each block is determined by the first.

Functions: :func:`qcholesky`, :func:`qcho_solve`, :func:`qsolve`, :func:`qsolve_triangular`,
:func:`qinv`.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.linalg import lapack

from .quaternion import QArray, as_qarray, identity

__all__ = ["qcholesky", "qcho_solve", "qsolve", "qsolve_triangular", "qinv", "interleaved_adjoint"]

LinAlgError = np.linalg.LinAlgError

# Relative tolerance for the Hermitian check of qcholesky: |A - A*| <= tol * max|A|.
_HERMITIAN_RTOL = 1e-10


# ---- layouts ---------------------------------------------------------------------------------
def interleaved_adjoint(A: QArray) -> np.ndarray:
    """The 2m x 2n complex adjoint of ``A`` with rows and columns interleaved.

    Entry ``a_ij = z1 + z2 j`` becomes the block ``[[z1, z2], [-conj z2, conj z1]]`` at rows
    ``2i, 2i+1`` and columns ``2j, 2j+1``.  It is ``complex_adjoint(A)`` with rows and columns
    permuted by the same permutation, hence also a homomorphism that maps ``A*`` to the
    Hermitian transpose.
    """
    A = as_qarray(A)
    if A.ndim != 2:
        raise ValueError(f"expected a matrix, got shape {A.shape}")
    m, n = A.shape
    C = np.empty((2 * m, 2 * n), dtype=np.result_type(A.dtype, np.complex128))
    C[0::2, 0::2] = A.z1
    C[0::2, 1::2] = A.z2
    C[1::2, 0::2] = -A.z2.conj()
    C[1::2, 1::2] = A.z1.conj()
    return C


def _to_columns(B: QArray) -> np.ndarray:
    """Interleaved column form (2n, k) of an (n, k) quaternion matrix."""
    n, k = B.shape
    b = np.empty((2 * n, k), dtype=np.result_type(B.dtype, np.complex128))
    b[0::2] = B.z1
    b[1::2] = -B.z2.conj()
    return b


def _from_columns(x: np.ndarray) -> QArray:
    """Inverse of :func:`_to_columns`."""
    return QArray(x[0::2].copy(), -x[1::2].conj())


def _as_rhs(B, n: int, name: str = "B") -> tuple[QArray, bool]:
    """Quaternion right-hand side as a matrix, plus whether it was a vector."""
    B = as_qarray(B)
    if B.ndim == 1:
        B, vector = B.reshape(-1, 1), True
    elif B.ndim == 2:
        vector = False
    else:
        raise ValueError(f"{name} must be a quaternion vector or matrix, got shape {B.shape}")
    if B.shape[0] != n:
        raise ValueError(f"{name} has {B.shape[0]} rows but the matrix has order {n}")
    return B, vector


def _square(A, name: str = "A") -> QArray:
    A = as_qarray(A)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"{name} must be a square quaternion matrix, got shape {A.shape}")
    if not (np.all(np.isfinite(A.z1)) and np.all(np.isfinite(A.z2))):
        raise ValueError(f"{name} must not contain infs or NaNs")
    return A


# ---- Cholesky ----------------------------------------------------------------------------
def qcholesky(A, check_hermitian: bool = True) -> QArray:
    """Cholesky factor of a quaternion Hermitian positive-definite matrix: ``A = R* R``.

    Returns the upper-triangular quaternion ``R`` with a real positive diagonal (it is unique).

    Method: the interleaved complex adjoint ``chi(A)`` is complex Hermitian positive definite,
    and ``chi(A) = chi(R)^H chi(R)`` with ``chi(R)`` upper triangular with the positive diagonal
    ``r_11, r_11, r_22, r_22, ...``; by uniqueness of the complex Cholesky factor, LAPACK's
    ``zpotrf`` returns exactly ``chi(R)``, and ``R = R1 + R2 j`` is read off its even rows
    (``R1 = C[0::2, 0::2]``, ``R2 = C[0::2, 1::2]``).  ``tests/test_qfactor.py`` checks the
    claim against the scalar recurrence ``r_ii = sqrt(a_ii - sum_k |r_ki|^2)``,
    ``r_ij = (a_ij - sum_k conj(r_ki) r_kj) / r_ii``.

    Raises ``numpy.linalg.LinAlgError`` if ``A`` is not Hermitian (``|A - A*| > 1e-10 max|A|``;
    the Hermitian part is factored otherwise) or not positive definite (naming the order of the
    first leading minor that is not).
    """
    A = _square(A)
    n = A.shape[0]
    if n == 0:
        return QArray(np.zeros((0, 0), complex), np.zeros((0, 0), complex))
    AH = A.H
    if check_hermitian:
        scale = max(float(np.max(np.abs(A.to_array()))), np.finfo(float).tiny)
        dev = float(np.max(np.abs((A - AH).to_array())))
        if dev > _HERMITIAN_RTOL * scale:
            raise LinAlgError(
                f"qcholesky: matrix is not quaternion Hermitian (max |A - A*| = {dev:.3g}, "
                f"max |A| = {scale:.3g})"
            )
    Ah = QArray((A.z1 + AH.z1) / 2, (A.z2 + AH.z2) / 2)
    C = interleaved_adjoint(Ah)
    c, info = lapack.zpotrf(C, lower=0, clean=1, overwrite_a=1)
    if info > 0:
        order = (info + 1) // 2
        raise LinAlgError(
            f"qcholesky: matrix is not positive definite (the leading {order}x{order} "
            f"quaternion minor is not)"
        )
    if info < 0:  # pragma: no cover - argument error inside LAPACK
        raise LinAlgError(f"qcholesky: zpotrf reported an illegal argument ({info})")
    R1 = np.triu(c[0::2, 0::2])
    R2 = np.triu(c[0::2, 1::2], 1)
    diag = np.arange(n)
    R1[diag, diag] = R1[diag, diag].real  # exactly real (it is real up to rounding)
    return QArray(R1, R2)


def qcho_solve(R, B) -> QArray:
    """Solve ``A X = B`` given the Cholesky factor ``R`` of ``A = R* R`` (from :func:`qcholesky`).

    ``B`` is a quaternion vector (n,) or matrix (n, k) of k right-hand sides, solved together;
    the result has the shape of ``B``.  Works on the interleaved adjoint ``chi(R)``, which is
    the complex Cholesky factor of ``chi(A)`` (LAPACK ``zpotrs``).
    """
    R = _square(R, "R")
    n = R.shape[0]
    Bm, vector = _as_rhs(B, n)
    Rc = interleaved_adjoint(R)
    x = scipy.linalg.cho_solve((Rc, False), _to_columns(Bm), check_finite=False)
    X = _from_columns(x)
    return X.reshape(-1) if vector else X


# ---- general and triangular solves ----------------------------------------------------------
def qsolve(A, B) -> QArray:
    """Solve ``A X = B`` for a general square invertible quaternion matrix ``A``.

    Via the complex adjoint (section 3.4) and LAPACK's LU solver: ``chi(A) chi(X) = chi(B)`` and
    its first block column reads ``chi(A) [X1; -conj X2] = [B1; -conj B2]``.  ``B`` is a vector
    (n,) or a matrix (n, k) of k right-hand sides.  Raises ``numpy.linalg.LinAlgError`` if ``A``
    is singular.
    """
    A = _square(A)
    n = A.shape[0]
    Bm, vector = _as_rhs(B, n)
    rhs = np.vstack([Bm.z1, -Bm.z2.conj()]).astype(np.complex128, copy=False)
    try:
        x = scipy.linalg.solve(_complex_adjoint128(A), rhs, check_finite=False)
    except LinAlgError as exc:
        raise LinAlgError(f"qsolve: quaternion matrix is singular ({exc})") from None
    X = QArray(x[:n], -x[n:].conj())
    return X.reshape(-1) if vector else X


def _complex_adjoint128(A: QArray) -> np.ndarray:
    return np.block([[A.z1, A.z2], [-A.z2.conj(), A.z1.conj()]]).astype(np.complex128, copy=False)


def qsolve_triangular(R, B, lower: bool = False, trans: str = "N") -> QArray:
    """Solve ``R X = B`` (``trans="N"``) or ``R* X = B`` (``trans="C"``) for triangular quaternion ``R``.

    Only the upper (``lower=False``) or lower triangle of ``R`` is read.  The diagonal may hold
    any nonzero quaternions: writing ``R = R~ Phi`` with ``Phi = diag(r_ii / |r_ii|)`` makes the
    diagonal of ``R~`` real, so the interleaved adjoint ``chi(R~)`` is complex triangular and
    LAPACK's ``ztrtrs`` applies; then ``X = Phi* (R~^-1 B)``, or for ``trans="C"``,
    ``X = R~^-* (Phi B)``.  (A quaternion transpose without conjugation is not an
    anti-homomorphism, so ``trans="T"`` is not offered.)  Raises ``numpy.linalg.LinAlgError``
    naming the first zero diagonal entry if ``R`` is singular.
    """
    R = _square(R, "R")
    n = R.shape[0]
    if trans not in ("N", "C"):
        raise ValueError(f"trans must be 'N' or 'C' (R X = B or R* X = B), got {trans!r}")
    Bm, vector = _as_rhs(B, n)
    tri = np.tril if lower else np.triu
    R1, R2 = tri(R.z1), tri(R.z2)
    d1, d2 = np.diagonal(R1).copy(), np.diagonal(R2).copy()
    dmod = np.sqrt(np.abs(d1) ** 2 + np.abs(d2) ** 2)
    zero = np.flatnonzero(dmod == 0)
    if zero.size:
        raise LinAlgError(f"qsolve_triangular: matrix is singular (diagonal entry {int(zero[0])} is zero)")
    phi = QArray(d1 / dmod, d2 / dmod)  # unit quaternions r_ii / |r_ii|
    Rt = QArray(R1, R2) * phi.conj()[None, :]  # column j times conj(phi_j): real diagonal
    diag = np.arange(n)
    Rt.z1[diag, diag] = dmod
    Rt.z2[diag, diag] = 0
    Rc = interleaved_adjoint(Rt)
    if trans == "N":
        y = scipy.linalg.solve_triangular(Rc, _to_columns(Bm), lower=lower, check_finite=False)
        X = phi.conj()[:, None] * _from_columns(y)
    else:
        y = scipy.linalg.solve_triangular(
            Rc, _to_columns(phi[:, None] * Bm), lower=lower, trans="C", check_finite=False
        )
        X = _from_columns(y)
    return X.reshape(-1) if vector else X


def qinv(A) -> QArray:
    """Inverse of a square invertible quaternion matrix, ``qsolve(A, I)`` (it is two-sided)."""
    A = _square(A)
    return qsolve(A, identity(A.shape[0]))
