"""The elementwise passes of the ADMM iterations (Algorithms 4, 5, 6), fused and compiled (numba).

Between its two products (the U-step GEMM and, with the Laplacian, the sparse solve of 5.18) an
ADMM iteration only adds, subtracts and shrinks n x K matrices.  Done with one numpy call per
operation, each of them is a pass through memory; here each group of operations is one pass:

* :func:`combine` -- the U-step's argument ``G + D - V_D (+ E - V_E)`` of (5.10)/(5.16), with
  G = (2/ρ) Y W* its constant part (with the Laplacian, ``D - V_D`` comes whole from its step);
* :func:`shrink` -- the group soft-threshold of (5.11)/(5.19)/(5.23), ``out = (1 - t/|x|)_+ x``
  over each group (the xyz triplet of SPLOCS, the quaternion of QSPLOCS) of ``X = U + V``
  (the U-step's result and the dual variable), with the dual update ``V = X - out`` and the
  group norms of ``out`` in the same pass; X is never stored.

The Laplacian step's counterpart, the sparse solve of ``U + V_D`` with the same dual update,
is :meth:`~qcore.laplacian_solver.LaplacianSolver.step`; it keeps V_D itself and gives D - V_D.

All arrays are C-contiguous float64 buffers of the same shape unless said otherwise.
"""

from __future__ import annotations

import numba
import numpy as np

from .sparse_kernels import KERNEL_LOCK

__all__ = ["combine", "shrink"]


@numba.njit(parallel=True, fastmath=True, cache=True)
def _combine3(g, a, b, out):  # pragma: no cover - compiled
    for i in numba.prange(a.size):
        out[i] = g[i] + (a[i] - b[i])


@numba.njit(parallel=True, fastmath=True, cache=True)
def _combine4(g, p, a, b, out):  # pragma: no cover - compiled
    for i in numba.prange(a.size):
        out[i] = g[i] + p[i] + (a[i] - b[i])


@numba.njit(parallel=True, fastmath=True, cache=True)
def _shrink(U, V, threshold, out, norms):  # pragma: no cover - compiled
    n, g, m = U.shape
    for i in numba.prange(n):
        for j in range(m):
            s = 0.0
            for p in range(g):
                x = U[i, p, j] + V[i, p, j]
                s += x * x
            norm = np.sqrt(s)
            factor = 1.0 - threshold[i, j] / max(norm, 1e-300)  # a floor far below any group norm
            factor = max(factor, 0.0)
            for p in range(g):
                x = U[i, p, j] + V[i, p, j]  # the same sum again: no buffer shared by threads
                v = x * factor
                out[i, p, j] = v
                V[i, p, j] = x - v
            norms[i, j] = factor * norm


def _flat(*arrays):
    """Flat views of C-contiguous float64 arrays of one shape (a copy would lose what is written)."""
    for a in arrays:
        if a.shape != arrays[0].shape or a.dtype != np.float64 or not a.flags.c_contiguous:
            raise ValueError(f"ADMM buffers must be C-contiguous float64 arrays of shape {arrays[0].shape}")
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


def shrink(U, V, threshold, out) -> np.ndarray:
    """Group soft-threshold of ``X = U + V`` (n, g, m) into ``out``, then ``V = X - out``; returns
    out's group norms (n, m).  X itself is never stored.

    ``threshold`` (n, m) is λ Λ_ij / ρ per group; a group whose norm is at most its threshold
    becomes zero, the others shrink towards zero by the threshold (the proximal operator of the
    l1/l2 norm of 5.4 and of the quaternion l1 norm of 5.7).
    """
    _flat(U, V, out)
    if threshold.shape != (U.shape[0], U.shape[2]):
        raise ValueError(f"threshold must have shape {(U.shape[0], U.shape[2])}, got {threshold.shape}")
    norms = np.empty(threshold.shape)
    with KERNEL_LOCK:
        _shrink(U, V, np.ascontiguousarray(threshold, dtype=float), out, norms)
    return norms
