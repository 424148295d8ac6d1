"""Compiled loops for a sparse matrix against many dense columns (numba).

The sparse methods apply one fixed sparse operator to 3K (SPLOCS) or 4K (QSPLOCS) columns in
every ADMM iteration: the Laplacian step (5.18) solves with the factor of ``λ1 L + ρ I``, and the
recorded objective needs the Laplacian energy (5.12)/(5.20) of the iterate.  With 150-200 columns
the work is bound by memory traffic, not by flops, so the loops below go through the columns in
blocks of up to a hundred: a block of the unknowns, ``n x width`` doubles, stays in cache while
the whole factor streams past it, and the blocks run in parallel threads.  On horse-gallop
(n = 8431, 150 columns) this measured 1.4-2.4 times faster than CHOLMOD's solve (through
cholespy) and 3-6 times faster than SuperLU's, depending on the machine's load
(``benchmarks/bench_splocs.py --solver``).

The kernels are compiled on first use and cached on disk (``NUMBA_CACHE_DIR`` to move the cache).

All arrays are CSR pieces (``indptr``, ``indices``, ``data``) with sorted indices; the dense
arrays are C-contiguous float64.
"""

from __future__ import annotations

import threading

import numba
import numpy as np
import scipy.sparse as sp

__all__ = ["lu_solve", "quadratic_form", "csr64", "KERNEL_LOCK"]

#: the parallel kernels (here and in admm_kernels) run on numba's default (workqueue) threading
#: layer, which must not be entered by two Python threads at once (the service's worker thread
#: and a caller's): they take turns
KERNEL_LOCK = threading.Lock()

#: the widest block of columns: wider blocks mean fewer passes over the factor, and n x 100
#: doubles of a mesh with some ten thousand vertices (7 MB) still stay in the last-level cache
MAX_BLOCK_COLUMNS = 100


def block_width(k: int, threads: int) -> int:
    """Columns per block for ``k`` right-hand sides: as few blocks as :data:`MAX_BLOCK_COLUMNS`
    allows, in a multiple of the thread count so no thread waits on another's extra block
    (150 columns as 2 x 75 measured 20-35 % faster than 5 blocks of 32 on horse-gallop)."""
    blocks = threads * -(-k // (threads * MAX_BLOCK_COLUMNS))
    return max(1, -(-k // blocks))


def csr64(M) -> sp.csr_matrix:
    """M as CSR with sorted int64 indices, the form the kernels take (one compiled signature)."""
    M = sp.csr_matrix(M, dtype=float, copy=True)
    M.sum_duplicates()
    M.sort_indices()
    M.indptr = M.indptr.astype(np.int64)
    M.indices = M.indices.astype(np.int64)
    return M


@numba.njit(parallel=True, fastmath=True, cache=True)
def _lu_solve_columns(lp, li, lx, up, ui, ux, u_inv_diag, source, target, B, out, scale, width):  # pragma: no cover - compiled
    """``out[target[i]] = scale x[i]`` with ``L U x = B[source]`` for every column of B.

    ``L`` is unit lower triangular without its diagonal (``lp, li, lx``), ``U`` upper triangular
    without its diagonal (``up, ui, ux``) and ``u_inv_diag`` the reciprocals of U's diagonal.
    Forward substitution then back substitution, row by row, one block of ``width`` columns at a
    time; B and out may not overlap.
    """
    n, k = B.shape
    n_blocks = (k + width - 1) // width
    for block in numba.prange(n_blocks):
        c0 = block * width
        m = min(k, c0 + width) - c0
        y = np.empty((n, m))
        acc = np.empty(m)
        for i in range(n):  # L z = B[source]
            r = source[i]
            for c in range(m):
                acc[c] = B[r, c0 + c]
            for q in range(lp[i], lp[i + 1]):
                a = lx[q]
                j = li[q]
                for c in range(m):
                    acc[c] -= a * y[j, c]
            for c in range(m):
                y[i, c] = acc[c]
        for i in range(n - 1, -1, -1):  # U x = z
            for c in range(m):
                acc[c] = y[i, c]
            for q in range(up[i], up[i + 1]):
                a = ux[q]
                j = ui[q]
                for c in range(m):
                    acc[c] -= a * y[j, c]
            d = u_inv_diag[i]
            r = target[i]
            for c in range(m):
                v = acc[c] * d
                y[i, c] = v
                out[r, c0 + c] = scale * v


@numba.njit(parallel=True, fastmath=True, cache=True)
def _quadratic_form(ap, ai, ax, C):  # pragma: no cover - compiled
    """``tr(C^T A C) = Σ_i Σ_j a_ij <c_i, c_j>`` for a sparse A (CSR) and dense rows c_i of C."""
    n, k = C.shape
    total = 0.0
    for i in numba.prange(n):
        row = 0.0
        for q in range(ap[i], ap[i + 1]):
            j = ai[q]
            dot = 0.0
            for c in range(k):
                dot += C[i, c] * C[j, c]
            row += ax[q] * dot
        total += row
    return total


def lu_solve(L: sp.csr_matrix, U: sp.csr_matrix, inv_pivots, source, target, B: np.ndarray, out: np.ndarray,
             scale: float = 1.0) -> None:
    """``out[target] = scale U^-1 L^-1 B[source]`` (see :func:`_lu_solve_columns`); B and out C-contiguous, apart."""
    with KERNEL_LOCK:
        _lu_solve_columns(L.indptr, L.indices, L.data, U.indptr, U.indices, U.data, inv_pivots,
                          source, target, B, out, float(scale),
                          block_width(B.shape[1], numba.get_num_threads()))


def quadratic_form(A: sp.csr_matrix, C: np.ndarray) -> float:
    """``tr(Cᵀ A C)`` for a sparse A (CSR, int64 indices) and a dense (n, k) C, without forming A C."""
    with KERNEL_LOCK:
        return float(_quadratic_form(A.indptr, A.indices, A.data, np.ascontiguousarray(C, dtype=float)))
