"""The elementwise passes of the ADMM iterations (Algorithms 4, 5, 6), fused and compiled (numba).

Between its two products (the U-step GEMM and, with the Laplacian, the sparse solve of 5.18) an
ADMM iteration only adds, subtracts and shrinks n x K matrices.  Done with one numpy call per
operation, each of them is a pass through memory; here each group of operations is one pass:

* :func:`combine` -- the U-step's argument ``G + D - V_D (+ E - V_E)`` of (5.10)/(5.16), with
  G = (2/ρ) Y W* its constant part (with the Laplacian, ``D - V_D`` comes whole from its step);
  :func:`combine_with_form` also gives, in the same pass, the quadratic form tr(Eᵀ λ1 L E) of
  E, the last iteration's result (twice its Laplacian energy, which the recorded objective needs);
* :func:`shrink` -- the group soft-threshold of (5.11)/(5.19)/(5.23), ``out = (1 - t/|x|)_+ x``
  over each group (the xyz triplet of SPLOCS, the quaternion of QSPLOCS) of ``X = U + V``
  (the U-step's result and the dual variable), with the dual update ``V = X - out`` in the
  same pass, X never stored; and, while each row is at hand, the sums that give the recorded
  objective at ``out`` (data and sparsity terms) without a Gram matrix: with the products
  ``Y W*`` and ``M = W W*`` of the weight update,
  ``||Y - X W||^2 = ||Y||^2 - 2 <X, Y W*> + Σ_i <x_i, x_i M>``, and ``x_i M`` (row i times M)
  sums over the row's nonzero groups only: on horse-gallop with K = 50, 16-50 % of them.  When
  more than :data:`MAX_SPARSE_FRACTION` of the groups are nonzero, the Gram matrix is faster
  and the caller asks for the other sums only.

The Laplacian step's counterpart, the sparse solve of ``U + V_D`` with the same dual update,
is :meth:`~qcore.kernels.laplacian.LaplacianSolver.step`; it keeps V_D itself and gives D - V_D.

All arrays are C-contiguous buffers of the same shape unless said otherwise, float64 but for
the U-step's single-precision side (:data:`~qcore.kernels.backend.U_STEP_DTYPE`): G and the combined
argument ``out`` of :func:`combine`, and the U-step's result, ``U`` of :func:`shrink`, may be
float32; the sums run in double precision either way.
"""

from __future__ import annotations

import numba
import numpy as np

from ..sparse_backend import ShrinkSums
from .sparse import FLOATS, KERNEL_LOCK, SymmetricForm, row_form

__all__ = ["combine", "combine_with_form", "shrink", "ShrinkSums", "MAX_SPARSE_FRACTION"]


@numba.njit(parallel=True, fastmath=True, cache=True)
def _combine3(g, a, b, out):  # pragma: no cover - compiled
    for i in numba.prange(a.size):
        out[i] = g[i] + (a[i] - b[i])


@numba.njit(parallel=True, fastmath=True, cache=True)
def _combine4(g, p, a, b, out):  # pragma: no cover - compiled
    for i in numba.prange(a.size):
        out[i] = g[i] + p[i] + (a[i] - b[i])


@numba.njit(parallel=True, fastmath=True, cache=True)
def _combine4_form(g, p, a, b, out, diagonal, lp, li, lx):  # pragma: no cover - compiled
    """_combine4 row by row on (n, k) arrays, and ``tr(aᵀ A a)`` for the symmetric A of
    ``diagonal`` and strict lower triangle (lp, li, lx), summed over :func:`row_form`."""
    total = 0.0
    for i in numba.prange(a.shape[0]):
        for c in range(a.shape[1]):
            out[i, c] = g[i, c] + p[i, c] + (a[i, c] - b[i, c])
        total += row_form(diagonal, lp, li, lx, a, i)
    return total


#: per group size (3: xyz triplets, 4: quaternions), the fraction of nonzero groups above which
#: the Gram matrix (two GEMMs) gives <X* X, W W*> faster than the shrink's products over the
#: nonzero groups: the shrink's cost grows with the nonzero groups, the Gram matrix's does not
#: (a quaternion product costs 16 multiplications per entry, a real one 3, but the quaternion
#: Gram matrix grows as 16 K^2 too, so the crossover is later for quaternions) (figures: benchmarks/README.md, "Why the kernels are shaped so").
MAX_SPARSE_FRACTION = {3: 0.6, 4: 0.75}

_CHUNKS = 64  # row ranges of the shrink, shared out among the threads (each has its own scratch)


@numba.njit(inline="always")
def _add_real_product(t, X, i, k, M):  # pragma: no cover - compiled
    """``t += x_ik M[k]`` for the xyz triplet x_ik and the real (1, K, K) M."""
    a0, a1, a2 = X[i, 0, k], X[i, 1, k], X[i, 2, k]
    m = M[0, k]
    for l in range(m.shape[0]):
        t[0, l] += a0 * m[l]
        t[1, l] += a1 * m[l]
        t[2, l] += a2 * m[l]


@numba.njit(inline="always")
def _add_quaternion_product(t, X, i, k, M):  # pragma: no cover - compiled
    """``t += a M[k]`` for the quaternion a = x_ik and row k of the quaternion M, parts (4, K, K):
    (a m)_w = a_w m_w - a_x m_x - a_y m_y - a_z m_z,  (a m)_x = a_w m_x + a_x m_w + a_y m_z - a_z m_y,
    (a m)_y = a_w m_y - a_x m_z + a_y m_w + a_z m_x,  (a m)_z = a_w m_z + a_x m_y - a_y m_x + a_z m_w."""
    aw, ax, ay, az = X[i, 0, k], X[i, 1, k], X[i, 2, k], X[i, 3, k]
    mw, mx, my, mz = M[0, k], M[1, k], M[2, k], M[3, k]
    for l in range(mw.shape[0]):
        t[0, l] += aw * mw[l] - ax * mx[l] - ay * my[l] - az * mz[l]
        t[1, l] += aw * mx[l] + ax * mw[l] + ay * mz[l] - az * my[l]
        t[2, l] += aw * my[l] - ax * mz[l] + ay * mw[l] + az * mx[l]
        t[3, l] += aw * mz[l] + ax * my[l] - ay * mx[l] + az * mw[l]


def _make_shrink(quaternion: bool):
    """The shrink kernel of one algebra: xyz groups and a real M, or quaternion groups and the
    parts of a quaternion M.  (A compile-time constant: numba's disk cache keys on it, as it
    could not on a compiled helper passed in.)"""

    @numba.njit(parallel=True, fastmath=True, cache=True)
    def kernel(U, V, threshold, out, M, YW, with_quadratic):  # pragma: no cover - compiled
        n, g, m = U.shape
        sums = np.zeros((_CHUNKS, 4))  # per chunk: quadratic, cross, weighted norms, nonzero groups
        for chunk in numba.prange(_CHUNKS):
            t = np.empty((g, m))  # t = x_i M for the row being shrunk
            norm = np.empty(m)  # the row's group norms |x_ij|
            factor = np.empty(m)  # and their factors (1 - t_ij/|x_ij|)_+
            q_sum, c_sum, w_sum, nz = 0.0, 0.0, 0.0, 0
            for i in range(chunk * n // _CHUNKS, (chunk + 1) * n // _CHUNKS):
                # each loop below runs over the row's m groups, part by part: contiguous, so
                # it is vectorized, the square roots and divisions included (group by group, with
                # the parts innermost, it was scalar and took 4-5 times as long)
                for j in range(m):
                    norm[j] = 0.0
                for p in range(g):
                    for j in range(m):
                        x = U[i, p, j] + V[i, p, j]
                        norm[j] += x * x
                for j in range(m):
                    r = np.sqrt(norm[j])
                    norm[j] = r
                    factor[j] = max(1.0 - threshold[i, j] / max(r, 1e-300), 0.0)  # a floor far below any norm
                    w_sum += threshold[i, j] * factor[j] * r  # zero for a zero group
                for p in range(g):  # x again: kept in a scratch array instead, the real shrink took 1.4x as long
                    for j in range(m):
                        x = U[i, p, j] + V[i, p, j]
                        v = x * factor[j]
                        out[i, p, j] = v
                        V[i, p, j] = x - v
                for j in range(m):
                    if factor[j] > 0.0 and norm[j] > 0.0:
                        nz += 1
                for p in range(g):
                    for l in range(m):
                        c_sum += YW[i, p, l] * out[i, p, l]
                if with_quadratic:
                    t[:] = 0.0
                    for j in range(m):
                        if factor[j] > 0.0 and norm[j] > 0.0:  # the products skip the zero groups
                            if quaternion:
                                _add_quaternion_product(t, out, i, j, M)
                            else:
                                _add_real_product(t, out, i, j, M)
                    for p in range(g):
                        for l in range(m):
                            q_sum += t[p, l] * out[i, p, l]
            sums[chunk, 0] = q_sum
            sums[chunk, 1] = c_sum
            sums[chunk, 2] = w_sum
            sums[chunk, 3] = nz
        return sums.sum(axis=0)

    return kernel


#: (parts of a group, parts of the small matrix) -> the shrink of that algebra
_SHRINK = {(3, 1): _make_shrink(quaternion=False), (4, 4): _make_shrink(quaternion=True)}


def _flat(*arrays):
    """Flat views of C-contiguous float64 or float32 arrays of one shape (a copy would lose what
    is written)."""
    for a in arrays:
        if a.shape != arrays[0].shape or a.dtype not in FLOATS or not a.flags.c_contiguous:
            raise ValueError(f"ADMM buffers must be C-contiguous float64 or float32 arrays of shape "
                             f"{arrays[0].shape}, got {a.dtype} {a.shape}")
    return [a.reshape(-1) for a in arrays]


def combine(G, X, V, P=None, out=None) -> np.ndarray:
    """``G + X - V`` (plain, 5.10: X = D), or ``G + P + X - V`` (with the Laplacian, 5.16/5.22:
    X = E, V = V_E and P = D - V_D from the Laplacian step), into ``out``."""
    out = np.empty_like(X) if out is None else out
    with KERNEL_LOCK:
        if P is None:
            _combine3(*_flat(G, X, V, out))
        else:
            _combine4(*_flat(G, P, X, V, out))
    return out


def combine_with_form(G, X, V, P, form: SymmetricForm, out) -> float:
    """``out = G + P + X - V`` as :func:`combine` makes it, and in the same pass the quadratic
    form ``tr(Xᵀ A X)`` of ``form``'s sparse symmetric A (n x n) on X as n rows (with A = λ1 L,
    twice the Laplacian energy of 5.12/5.20 of the shrink's last result, which the U-step's
    argument reads anyway: on its own, the form streams X through memory once more).  Returns
    the form."""
    _flat(G, P, X, V, out)
    n = form.diagonal.shape[0]
    if X.size % max(n, 1):
        raise ValueError(f"{X.shape} does not split into the {n} rows of the quadratic form")
    L = form.lower
    rows = [a.reshape(n, -1) for a in (G, P, X, V, out)]
    with KERNEL_LOCK:
        return float(_combine4_form(*rows, form.diagonal, L.indptr, L.indices, L.data))


def shrink(U, V, threshold, out, M, YW, with_quadratic=True) -> ShrinkSums:
    """Group soft-threshold of ``X = U + V`` (n, g, m) into ``out``, then ``V = X - out``; X is
    never stored.  Returns the sums of the recorded objective at the result (:class:`ShrinkSums`).

    ``threshold`` (n, m) is Λ_ij / ρ per group (Λ of 5.5, λ included); a group whose norm is at
    most its threshold becomes zero, the others shrink towards zero by the threshold (the
    proximal operator of the l1/l2 norm of 5.4 and of the quaternion l1 norm of 5.7).  ``M`` is
    the small matrix W W*: (1, m, m) real with xyz groups (g = 3), the (4, m, m) parts of a
    quaternion matrix with quaternion groups (g = 4); ``YW`` = Y W*, shaped like U.  The
    quadratic sum is ``Σ_i <out_i, out_i M>`` over the rows, each product over the row's
    nonzero groups only; with more than :data:`MAX_SPARSE_FRACTION` of the groups nonzero, the
    Gram matrix of out (two GEMMs) is the faster way to it, and ``with_quadratic=False`` skips it.
    """
    _flat(U, V, out, YW)
    if threshold.shape != (U.shape[0], U.shape[2]):
        raise ValueError(f"threshold must have shape {(U.shape[0], U.shape[2])}, got {threshold.shape}")
    kernel = _SHRINK.get((U.shape[1], M.shape[0]))
    if kernel is None or M.shape[1:] != (U.shape[2],) * 2:
        raise ValueError(f"groups {U.shape} and small matrix parts {M.shape} are neither real nor quaternion")
    with KERNEL_LOCK:
        quadratic, cross, weighted, nonzero = kernel(U, V, np.ascontiguousarray(threshold, dtype=float), out,
                                                     np.ascontiguousarray(M, dtype=float), YW, bool(with_quadratic))
    return ShrinkSums(float(quadratic) if with_quadratic else None, float(cross), float(weighted),
                      float(nonzero) / max(threshold.size, 1))
