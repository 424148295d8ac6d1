"""Sparse LDLᵀ (square-root-free Cholesky) factorization for repeated multi-right-hand-side solves.

The mesh operators need the same symmetric positive-definite systems solved many times: the
heat and Poisson steps of the heat method (support maps, 5.5) and the Laplacian step (5.18) of
the sparse methods, the latter with 150-200 right-hand sides in every ADMM iteration.

The factorization is SciPy's SuperLU in its symmetric mode: a minimum-degree ordering of
``A + Aᵀ`` applied to rows and columns alike and no pivoting off the diagonal, so that
``P A Pᵀ = L U`` with ``U = D Lᵀ``; for a positive-definite matrix every pivot is positive, which
is checked.  The solves run through :func:`~qcore.kernels.sparse.lu_solve`, which goes
through the right-hand sides in cache-sized blocks of columns in parallel threads.

A matrix with the sparsity pattern of one already factorized (the sparse methods' Laplacian
system ``λ1 L + ρ I`` and the heat step ``M + t L`` of the support maps, both on the cotangent
Laplacian's pattern) can reuse that factor's ordering and fill pattern (``pattern_of``): then
only the numbers are computed, by an up-looking LDLᵀ on the known pattern (:func:`_ldl_on_pattern`),
which skips the symbolic analysis and needs none of SuperLU's conversions.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from ..sparse_backend import NotPositiveDefiniteError
from . import sparse as sparse_kernels

__all__ = ["SparseCholesky", "NotPositiveDefiniteError"]

def _strict_csr(M, lower: bool) -> sp.csr_matrix:
    """The strictly lower (or upper) triangle of M as float64 CSR with sorted int64 indices."""
    return sparse_kernels.csr64(sp.tril(M, k=-1) if lower else sp.triu(M, k=1))


def _with_dtype(T: sp.csr_matrix, dtype) -> sp.csr_matrix:
    """T with values of ``dtype``, its index arrays shared."""
    return sp.csr_matrix((T.data.astype(dtype, copy=False), T.indices, T.indptr), shape=T.shape, copy=False)


def _superlu_factors(A: sp.csc_matrix):
    """``(order, L, U, pivots)`` of ``P A Pᵀ = L D Lᵀ``, ``U = D Lᵀ``, from SuperLU (see the module)."""
    try:
        lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
        raise NotPositiveDefiniteError(f"SparseCholesky: the matrix is singular ({exc})") from None
    pivots = lu.U.diagonal()
    if not (np.array_equal(lu.perm_r, lu.perm_c) and np.all(pivots > 0)):  # a row exchange means a zero pivot
        raise NotPositiveDefiniteError(
            f"SparseCholesky: the matrix is not positive definite (pivot {float(pivots.min()):.3g})")
    # SuperLU: Pr A Pc = L U with (Pr b)[i] = b[argsort(perm_r)[i]] and x[argsort(perm_c)[j]] =
    # (U^-1 L^-1 Pr b)[j]; here perm_r == perm_c, so one order serves both
    order = np.argsort(lu.perm_r).astype(np.int64)
    return order, _strict_csr(lu.L, lower=True), _strict_csr(lu.U, lower=False), pivots


#: what :func:`_ldl_on_pattern` reports
_FITS, _OUTSIDE_PATTERN, _NOT_POSITIVE = 0, 1, 2


@numba.njit(cache=True)
def _ldl_on_pattern(order, ap, ai, ax, lp, li, up, ui, l_data, u_data, pivots):  # pragma: no cover - compiled
    """Up-looking ``P A Pᵀ = L D Lᵀ`` on a known pattern, row k of L after row k - 1.

    Row k solves ``L_{<k} z = a_k`` (z_j = d_j L_kj) along its pattern: ``z_j`` is final once
    the columns before j have updated it, ``L_kj = z_j / d_j``, ``d_k = a_kk - Σ_j L_kj z_j``.
    L's pattern is given twice: by rows, strictly lower CSR (lp, li), and by columns, as U's
    strictly upper CSR (up, ui) -- column j of L is row j of U = D Lᵀ, whose entries k are
    filled in increasing k.  A comes as CSR (ap, ai, ax; its CSC, A being symmetric) in the
    original numbering; ``order`` maps factor rows to it.  Writes l_data (L's CSR order), u_data (U's) and pivots (d); returns
    (_FITS, n), (_OUTSIDE_PATTERN, k) when A or the fill of row k leaves the pattern, or
    (_NOT_POSITIVE, k) when pivot k is not positive.
    """
    n = order.shape[0]
    position = np.empty(n, dtype=np.int64)
    for k in range(n):
        position[order[k]] = k
    z = np.zeros(n)
    mark = np.full(n, -1, dtype=np.int64)  # mark[j] == k: j is in row k's pattern
    filled = up[:n].copy()  # next slot of each column of L
    for k in range(n):
        for p in range(lp[k], lp[k + 1]):
            mark[li[p]] = k
        dk = 0.0
        row = order[k]
        for q in range(ap[row], ap[row + 1]):
            j = position[ai[q]]
            if j < k:
                if mark[j] != k:
                    return _OUTSIDE_PATTERN, k
                z[j] += ax[q]
            elif j == k:
                dk += ax[q]
        for p in range(lp[k], lp[k + 1]):
            j = li[p]
            zj = z[j]
            z[j] = 0.0
            lkj = zj / pivots[j]
            end = filled[j]
            for s in range(up[j], end):  # column j's rows so far, all in (j, k): z_i -= L_ij z_j
                i = ui[s]
                if mark[i] != k:
                    return _OUTSIDE_PATTERN, k
                z[i] -= u_data[s] * lkj  # L_ij z_j = (U_ji / d_j) z_j = U_ji L_kj
            if end >= up[j + 1] or ui[end] != k:
                return _OUTSIDE_PATTERN, k
            l_data[p] = lkj
            u_data[end] = zj  # U_jk = d_j L_kj
            filled[j] = end + 1
            dk -= lkj * zj
        if not dk > 0.0:
            pivots[k] = dk
            return _NOT_POSITIVE, k
        pivots[k] = dk
    return _FITS, n


def _factors_on_pattern(A: sp.csc_matrix, pattern_of: SparseCholesky):
    """``(order, L, U, pivots)`` of A on ``pattern_of``'s ordering and pattern, or None when A does
    not fit it (see :func:`_ldl_on_pattern`)."""
    Lp, Up = pattern_of._L, pattern_of._U
    A = sparse_kernels.csr64(A)  # symmetric: its CSR is its CSC
    l_data, u_data, pivots = np.empty(Lp.nnz), np.empty(Up.nnz), np.empty(A.shape[0])
    status, k = _ldl_on_pattern(pattern_of._order, A.indptr, A.indices, A.data, Lp.indptr, Lp.indices,
                                Up.indptr, Up.indices, l_data, u_data, pivots)
    if status == _NOT_POSITIVE:
        raise NotPositiveDefiniteError(
            f"SparseCholesky: the matrix is not positive definite (pivot {pivots[k]:.3g})")
    if status == _OUTSIDE_PATTERN:
        return None
    L = sp.csr_matrix((l_data, Lp.indices, Lp.indptr), shape=Lp.shape, copy=False)
    U = sp.csr_matrix((u_data, Up.indices, Up.indptr), shape=Up.shape, copy=False)
    return pattern_of._order, L, U, pivots


class SparseCholesky:
    """``P A Pᵀ = L D Lᵀ`` of a sparse symmetric positive-definite matrix; ``solve(B)`` gives ``A^-1 B``.

    The factorization is always computed in double precision.  ``dtype`` is the precision of
    the solves' substitution: with ``np.float32`` the factor is rounded to single precision and
    the substitution runs in it, which halves its memory traffic, at a relative error of about
    ``cond(A)`` times 6e-8 in the worst case (tests/test_cholesky.py bounds it).  An ADMM step's dual
    variable is kept in the same precision; right-hand sides and results stay double.
    """

    def __init__(self, A, dtype=np.float64, pattern_of: SparseCholesky | None = None):
        """``pattern_of``: a factorization of a matrix whose sparsity pattern holds A's; its ordering
        and fill pattern are reused, and only the numbers computed.  Should A not fit that pattern
        (or that factor have dropped an entry of its fill), A is factorized afresh."""
        dtype = np.dtype(dtype)
        if dtype not in sparse_kernels.FLOATS:
            raise ValueError(f"SparseCholesky: dtype must be float32 or float64, got {dtype}")
        A = sp.csc_matrix(A, dtype=float)
        n = A.shape[0]
        if A.shape != (n, n) or n == 0:
            raise ValueError(f"SparseCholesky needs a non-empty square matrix, got shape {A.shape}")
        if not np.all(np.isfinite(A.data)):
            raise ValueError("SparseCholesky: the matrix has NaN or infinite entries")
        scale = float(abs(A).max()) if A.nnz else 0.0
        if A.nnz and float(abs(A - A.T).max()) > 1e-12 * scale:
            raise NotPositiveDefiniteError("SparseCholesky: the matrix is not symmetric")
        factors = None
        if pattern_of is not None and pattern_of.shape == A.shape:
            factors = _factors_on_pattern(A, pattern_of)
        order, L, U, pivots = factors if factors is not None else _superlu_factors(A)
        self.shape = A.shape
        self.dtype = dtype
        self.reused_pattern = factors is not None  #: whether ``pattern_of``'s pattern served
        self._L = _with_dtype(L, dtype)  # strictly lower, unit diagonal implied
        self._U = _with_dtype(U, dtype)  # strictly upper, U = D Lᵀ
        self._inv_pivots = (1.0 / pivots).astype(dtype)
        self._order = order
        self._work = None
        self.nnz = int(self._L.nnz + self._U.nnz + n)

    def solve(self, B, out: np.ndarray | None = None, scale: float = 1.0) -> np.ndarray:
        """``scale`` A^-1 B for B of shape (n,) or (n, k); ``out``, a C-contiguous float64 array of B's
        shape, receives it if given."""
        B = np.asarray(B, dtype=float)
        if B.shape[0] != self.shape[0] or B.ndim not in (1, 2):
            raise ValueError(f"right-hand side must have shape ({self.shape[0]},) or ({self.shape[0]}, k), got {B.shape}")
        rhs = np.ascontiguousarray(B.reshape(B.shape[0], -1))
        if out is None:
            result = np.empty(rhs.shape)
        else:
            _check_buffer("out", out, B.shape)
            result = out.reshape(rhs.shape)
            if np.shares_memory(result, rhs):
                rhs = rhs.copy()
        self._solve(rhs, result, scale)
        return result.reshape(B.shape) if out is None else out

    def dual_variable(self, k: int) -> np.ndarray:
        """A zero dual variable V for :meth:`admm_step` with k columns, kept in this factor's
        order, block layout (see :func:`~qcore.kernels.sparse.workspace_shape`) and dtype."""
        return np.zeros(sparse_kernels.workspace_shape(self.shape[0], k), dtype=self.dtype)

    def admm_step(self, B: np.ndarray, dual: np.ndarray, out: np.ndarray, scale: float = 1.0) -> None:
        """The ADMM step ``D = scale A^-1 (B + V)``, ``V <- B + V - D``, ``out = D - V``, R = B + V never stored.

        The Laplacian step (5.18) with its dual update, giving what the next U-step (5.16) needs.
        V is ``dual``, from :meth:`dual_variable`; B and out are C-contiguous (n, k) arrays that
        do not overlap, float64 or float32 (the single-precision U-step's result and argument).
        """
        shape = (self.shape[0], B.shape[1] if B.ndim == 2 else 0)
        _check_buffer("B", B, shape, dtypes=sparse_kernels.FLOATS)
        _check_buffer("out", out, shape, dtypes=sparse_kernels.FLOATS)
        if np.shares_memory(out, B):
            raise ValueError("admm_step: out must not overlap B")
        self._solve(B, out, scale, dual)

    def _solve(self, B, out, scale, dual=None):
        shape = sparse_kernels.workspace_shape(*B.shape)
        work = self._work  # scratch kept from the last solve of this shape (solves repeat)
        if work is None or work.shape != shape:
            work = self._work = np.empty(shape, dtype=self.dtype)
        sparse_kernels.lu_solve(self._L, self._U, self._inv_pivots, self._order, B, out, scale, dual, work)


def _check_buffer(name: str, a: np.ndarray, shape: tuple, dtypes=(np.float64,)) -> None:
    if a.shape != shape or a.dtype not in dtypes or not a.flags.c_contiguous:
        kinds = " or ".join(np.dtype(d).name for d in dtypes)
        raise ValueError(f"{name} must be a C-contiguous {kinds} array of shape {shape}, got {a.dtype} {a.shape}")
