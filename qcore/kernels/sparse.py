"""Compiled loops for a sparse matrix against many dense columns (numba).

The sparse methods apply one fixed sparse operator to 3K (SPLOCS) or 4K (QSPLOCS) columns in
every ADMM iteration: the Laplacian step (5.18) solves with the factor of ``λ1 L + ρ I``, and the
recorded objective needs the Laplacian energy (5.12)/(5.20) of the iterate.  With 150-200 columns
the work is bound by memory traffic, not by flops, so the solve goes through the columns in
blocks of up to a hundred, one block per thread: the block of unknowns, ``n x width`` numbers,
stays in cache while the whole factor streams past it, and the running sum of a row stays in
vector registers (see :func:`_make_lu_solve`); ``benchmarks/bench_splocs.py --solver`` compares
it with CHOLMOD's and SuperLU's solves.  The substitution runs in the factor's precision: in
single precision (the Laplacian step's) it moves half the bytes.

The kernels are compiled on first use and cached on disk (``NUMBA_CACHE_DIR`` to move the cache).

All arrays are CSR pieces (``indptr``, ``indices``, ``data``) with sorted indices; the dense
arrays are C-contiguous, float64 but for a solve's scratch, which has the factor's dtype.
"""

from __future__ import annotations

import threading

import numba
import numpy as np
import scipy.sparse as sp
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["lu_solve", "workspace_shape", "SymmetricForm", "csr64", "KERNEL_LOCK", "FLOATS"]

#: the precisions the compiled kernels take: double, and single for the Laplacian step and the U-step
FLOATS = (np.float64, np.float32)

#: the parallel kernels (here and in :mod:`~qcore.kernels.admm`) run on the threading layer numba finds:
#: OpenMP where libgomp is installed (as on these machines), else its own workqueue layer, which
#: must not be entered by two Python threads at once (the service's worker thread and a
#: caller's), so they take turns.  OpenMP is the faster of the two (the Dockerfile installs
#: libgomp for it).
KERNEL_LOCK = threading.Lock()

#: the widest block of columns: wider blocks mean fewer passes over the factor, and n x 104
#: doubles of a mesh with some ten thousand vertices (7 MB) still stay in the last-level cache
MAX_BLOCK_COLUMNS = 104

#: block widths are rounded up to a multiple of this (one AVX-512 register of doubles), so that
#: a handful of compiled widths serve every column count (one column alone is a block of width 1)
LANES = 8


#: compiled block widths from 17 to 47 columns are slower per column than 16 or 48 and more
#: (LLVM splits the short running sum into scalars), so such blocks are widened to this
NARROWEST_WIDE_BLOCK = 48


def block_width(k: int, threads: int) -> int:
    """Columns per block for ``k > 1`` right-hand sides, a multiple of :data:`LANES`: as few blocks as
    :data:`MAX_BLOCK_COLUMNS` allows, in a multiple of the thread count so that no thread waits on
    another's extra block.  A width between 16 and 48 becomes 48, so that 50 columns (the support
    maps' geodesics) are one wide block and a narrow one rather than two narrow ones: each pass
    streams the whole factor, whatever the block's width.  A single column (the greedy
    initialization's geodesics, one centre at a time) is a block of its own width, 1, not padded
    to :data:`LANES` (figures: benchmarks/README.md, "Why the kernels are shaped so")."""
    if k == 1:
        return 1
    blocks = threads * -(-k // (threads * MAX_BLOCK_COLUMNS))
    per_block = -(-k // blocks)
    width = LANES * -(-per_block // LANES)
    return NARROWEST_WIDE_BLOCK if 2 * LANES < width < NARROWEST_WIDE_BLOCK else width


def csr64(M) -> sp.csr_matrix:
    """M as CSR with sorted int64 indices, the form the kernels take (one compiled signature)."""
    M = sp.csr_matrix(M, dtype=float, copy=True)
    M.sum_duplicates()
    M.sort_indices()
    M.indptr = M.indptr.astype(np.int64)
    M.indices = M.indices.astype(np.int64)
    return M


@intrinsic
def _stack_row(typingctx, size, like):  # pragma: no cover - compiled
    """A pointer to ``size`` elements of ``like``'s dtype on the calling thread's stack; ``size``
    must be a compile-time constant.  Unlike a heap array, the compiler may keep such a scratch
    row in vector registers."""
    if not isinstance(size, types.IntegerLiteral):
        raise numba.core.errors.TypingError("_stack_row needs a compile-time constant size")
    count = size.literal_value

    def codegen(context, builder, signature, args):
        return cgutils.alloca_once(builder, context.get_value_type(like.dtype),
                                   size=context.get_constant(types.intp, count))

    return types.CPointer(like.dtype)(size, like), codegen


#: rows ahead of the one being written that the scatter asks the cache for
PREFETCH_ROWS = 8

#: doubles in a 64-byte cache line, the step of those requests
CACHE_LINE_DOUBLES = 8


@intrinsic
def _prefetch_for_write(typingctx, array, offset):  # pragma: no cover - compiled
    """Ask the cache for the line holding flat element ``offset`` of ``array``, to be written soon
    (``llvm.prefetch``, write, high locality): no effect on results."""

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, value=args[0]).data
        byte_pointer = ir.IntType(8).as_pointer()
        prefetch = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [byte_pointer] + [ir.IntType(32)] * 3), "llvm.prefetch.p0i8")
        flags = [ir.Constant(ir.IntType(32), v) for v in (1, 3, 1)]  # write, keep in all levels, data
        builder.call(prefetch, [builder.bitcast(builder.gep(data, [args[1]]), byte_pointer)] + flags)
        return context.get_dummy_value()

    return types.void(array, offset), codegen


@numba.njit(inline="always")
def _block_columns(k, block, width):  # pragma: no cover - compiled
    """First column and number of columns of block ``block`` (of ``width`` columns) out of k, unsigned."""
    c0 = block * width
    return np.uint64(c0), np.uint64(min(k, c0 + width) - c0)


@numba.njit(inline="always")
def _block_views(work, dual, block, k, width):  # pragma: no cover - compiled
    """Block ``block``'s first column and column count out of k, and flat views of its scratch
    and (for an ADMM step, else an empty view) its dual variable."""
    c0, m = _block_columns(k, block, width)
    y = work[block].reshape(-1)
    v = dual[block].reshape(-1) if dual.shape[0] > 0 else dual.reshape(-1)
    return c0, m, y, v


@numba.njit(inline="always")
def _row_offsets(order, i, k, c0, width):  # pragma: no cover - compiled
    """Where row ``i`` of a block starts: in the (n, k) array (row ``order[i]``, column c0) and
    in the block's (n, width) scratch (row i), as unsigned flat offsets."""
    return np.uint64(order[i]) * np.uint64(k) + c0, np.uint64(i) * np.uint64(width)


@numba.njit(inline="always")
def _subtract_row_products(acc, y, i, columns, values, width):  # pragma: no cover - compiled
    """``acc = y[i] - Σ_q values[q] y[columns[q]]``: one row of a triangular solve."""
    for c in range(width):
        acc[c] = y[i, c]
    for q in range(columns.shape[0]):
        a = values[q]
        j = columns[q]
        for c in range(width):
            acc[c] -= a * y[j, c]


@numba.njit(inline="always")
def _gather(order, b, k, y, v, admm, c0, m, width):  # pragma: no cover - compiled
    """Phase 1 of a block's solve (:func:`_make_lu_solve`): y = R[order], R = B (+ dual)."""
    n = order.shape[0]
    for i in range(n):
        src, dst = _row_offsets(order, i, k, c0, width)
        if admm:
            for c in range(m):
                r = b[src + c] + v[dst + c]
                y[dst + c] = r
                v[dst + c] = r
        else:
            for c in range(m):
                y[dst + c] = b[src + c]
        for c in range(m, np.uint64(width)):
            y[dst + c] = 0.0


@numba.njit(inline="always")
def _substitute(lp, li, lx, up, ui, ux, u_inv_diag, y, width):  # pragma: no cover - compiled
    """Phase 2: y <- U^-1 L^-1 y in place, the running sum of ``width`` numbers on the stack."""
    n = y.shape[0]
    acc = numba.carray(_stack_row(width, y), width)
    for i in range(n):  # L z = y
        _subtract_row_products(acc, y, i, li[lp[i]:lp[i + 1]], lx[lp[i]:lp[i + 1]], width)
        for c in range(width):
            y[i, c] = acc[c]
    for i in range(n - 1, -1, -1):  # U x = z
        _subtract_row_products(acc, y, i, ui[up[i]:up[i + 1]], ux[up[i]:up[i + 1]], width)
        d = u_inv_diag[i]
        for c in range(width):
            y[i, c] = acc[c] * d


@numba.njit(inline="always")
def _scatter(order, o, k, y, v, admm, c0, m, scale, width):  # pragma: no cover - compiled
    """Phase 3: out[order] = scale y (and, for an ADMM step, the dual update and D - V)."""
    n = order.shape[0]
    for i in range(n):
        dst, src = _row_offsets(order, i, k, c0, width)
        if i + PREFETCH_ROWS < n:  # the rows of out are written in the factor's order, scattered
            ahead = np.uint64(order[i + PREFETCH_ROWS]) * np.uint64(k) + c0
            for c in range(0, m, np.uint64(CACHE_LINE_DOUBLES)):
                _prefetch_for_write(o, ahead + c)
            _prefetch_for_write(o, ahead + m - 1)  # the row need not start on a line
        if admm:
            for c in range(m):
                x = scale * y[src + c]
                r = v[src + c] - x
                v[src + c] = r
                o[dst + c] = x - r
        else:
            for c in range(m):
                o[dst + c] = scale * y[src + c]


def _make_lu_solve(width: int):
    """The kernel of a solve for blocks of ``width`` columns, a compile-time constant.

    Each task is one block of columns, ``work[block]`` (n x width) its unknowns, in three phases
    run one after the other on one thread:

    1. ``gather``: ``y = R[order]`` for the block's columns, with ``R = B``, or ``R = B[order] +
       dual`` for an ADMM step, which also keeps R in ``dual``; the columns past k are zero;
    2. ``substitute``: ``y <- U^-1 L^-1 y`` in place, forward then back substitution row by row.
       The running sum of a row, ``width`` numbers of the scratch's dtype on the stack, stays in
       vector registers for the whole row of the factor (a compile-time width, where a run-time
       one would keep it in memory), and no loop has a run-time length;
    3. ``scatter``: ``out[order] = x`` with ``x = scale y``; for an ADMM step ``dual <- R - x``
       (the dual update) and ``out[order] = x - dual``.

    ``dual``, of :func:`workspace_shape`, holds an ADMM step's dual variable in the factor's
    order, the blocks' layout and the factor's precision, so that it is only ever read and
    written in order of memory, and in single precision moves half the bytes (inside a fit it
    has left the cache by the next step).
    Gathering and scattering are passes of their own, apart from the substitution, so that the
    substitution reads only contiguous memory.  The blocks are independent, so the phases need
    no barrier between them and run as one parallel region, one kernel instead of three.  The
    scatter asks the cache for the rows of ``out`` it will write :data:`PREFETCH_ROWS` rows
    ahead: they come in the factor's order, scattered over ``out``, which the hardware
    prefetcher cannot foresee (figures: benchmarks/README.md, "Why the kernels are shaped so").  Unsigned flat indices spare the
    copies numba's checks for negative indices.

    The phases are module-level functions that take ``width`` from the kernel's closure, where
    it is a constant: the closure then holds nothing but that number, so numba's disk cache,
    which keys a closure on its pickled cells, finds the kernel again in the next process (with
    the phases as closures of their own it compiled every width anew in every process, 2-8 s).
    """

    @numba.njit(parallel=True, fastmath=True, cache=True)
    def solve(order, B, out, scale, dual, work, lp, li, lx, up, ui, ux, u_inv_diag):  # pragma: no cover - compiled
        n, k = B.shape
        admm = dual.shape[0] > 0
        b = B.reshape(-1)
        o = out.reshape(-1)
        for block in numba.prange(work.shape[0]):
            c0, m, y, v = _block_views(work, dual, block, k, width)
            _gather(order, b, k, y, v, admm, c0, m, width)
            _substitute(lp, li, lx, up, ui, ux, u_inv_diag, work[block], width)
            _scatter(order, o, k, y, v, admm, c0, m, scale, width)

    return solve


_LU_SOLVE = {}  # width -> its compiled kernel


@numba.njit(inline="always")
def row_form(diagonal, lp, li, lx, C, i):  # pragma: no cover - compiled
    """Row i's share of ``tr(Cᵀ A C)``: ``d_i |c_i|^2 + 2 Σ_{j<i} a_ij <c_i, c_j>`` for A's
    diagonal and strictly lower triangle (CSR).  The rows j < i are the ones a pass in row order
    has just read, still in cache (on a mesh, neighbours are numbered close together): with the
    upper triangle, the pass over horse-gallop's 150-200 columns took some 10 % longer."""
    k = C.shape[1]
    own = 0.0
    for c in range(k):
        own += C[i, c] * C[i, c]
    cross = 0.0
    for q in range(lp[i], lp[i + 1]):
        j = li[q]
        dot = 0.0
        for c in range(k):
            dot += C[i, c] * C[j, c]
        cross += lx[q] * dot
    return diagonal[i] * own + 2.0 * cross


@numba.njit(parallel=True, fastmath=True, cache=True)
def _symmetric_quadratic_form(diagonal, lp, li, lx, C):  # pragma: no cover - compiled
    """``tr(Cᵀ A C)``, the sum of :func:`row_form` over the rows."""
    total = 0.0
    for i in numba.prange(C.shape[0]):
        total += row_form(diagonal, lp, li, lx, C, i)
    return total


def workspace_shape(n: int, k: int) -> tuple[int, int, int]:
    """The scratch space of a solve with k right-hand sides of length n: (blocks, n, width)."""
    width = block_width(k, numba.get_num_threads())
    return -(-k // width), n, width


def lu_solve(L: sp.csr_matrix, U: sp.csr_matrix, inv_pivots, order, B: np.ndarray, out: np.ndarray,
             scale: float = 1.0, dual: np.ndarray | None = None, work: np.ndarray | None = None) -> None:
    """``out[order] = scale U^-1 L^-1 B[order]``; with ``dual`` (V, of :func:`workspace_shape`),
    the ADMM step ``D = scale A^-1 (B + V)``, ``V <- B + V - D``, ``out = D - V`` instead (see
    :func:`_make_lu_solve`).  B and out C-contiguous float64 of one shape, apart.  The
    substitution runs in the precision of the factor (L, U and inv_pivots alike: float64, or
    float32 for half the memory traffic); ``dual`` and ``work``, scratch space of
    :func:`workspace_shape` to reuse between calls (allocated if missing or of another shape),
    have the factor's dtype."""
    precision = L.data.dtype
    if not (U.data.dtype == precision == inv_pivots.dtype and precision in FLOATS):
        raise ValueError(f"L, U and inv_pivots must share one float dtype, got {L.data.dtype}, {U.data.dtype}, "
                         f"{inv_pivots.dtype}")
    shape = workspace_shape(*B.shape)
    width = shape[2]
    if width not in _LU_SOLVE:
        _LU_SOLVE[width] = _make_lu_solve(width)
    if work is None or work.shape != shape or work.dtype != precision:
        work = np.empty(shape, dtype=precision)
    if dual is not None and (dual.shape != shape or dual.dtype != precision):
        raise ValueError(f"the dual variable has shape {dual.shape} and dtype {dual.dtype}, "
                         f"not the workspace's {shape} and the factor's {precision}")
    solve = _LU_SOLVE[width]
    dual = np.empty((0, 0, 0), dtype=precision) if dual is None else dual
    with KERNEL_LOCK:
        solve(order, B, out, float(scale), dual, work, L.indptr, L.indices, L.data, U.indptr, U.indices, U.data,
              inv_pivots)


class SymmetricForm:
    """The quadratic form ``C -> tr(Cᵀ A C)`` of a sparse symmetric A, from its diagonal and strictly
    lower triangle: each off-diagonal pair is visited once, not twice (:func:`row_form`)."""

    def __init__(self, A):
        A = sp.csr_matrix(A, dtype=float)
        self.diagonal = np.ascontiguousarray(A.diagonal())
        self.lower = csr64(sp.tril(A, k=-1))

    def __call__(self, C: np.ndarray) -> float:
        """``tr(Cᵀ A C)`` for a dense (n, k) C, without forming A C."""
        L = self.lower
        with KERNEL_LOCK:
            return float(_symmetric_quadratic_form(self.diagonal, L.indptr, L.indices, L.data,
                                                   np.ascontiguousarray(C, dtype=float)))
