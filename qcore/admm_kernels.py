"""The elementwise passes of the ADMM iterations (Algorithms 4, 5, 6), fused and compiled (numba).

Between its two products (the U-step GEMM and, with the Laplacian, the sparse solve of 5.18) an
ADMM iteration only adds, subtracts and shrinks n x K matrices.  Done with one numpy call per
operation, each of them is a pass through memory; here each group of operations is one pass:

* :func:`combine` -- the U-step's argument ``D - V_D (+ E - V_E)`` of (5.10)/(5.16);
* :func:`offset` -- ``X = U + F + V_D`` (and ``X_E = U + F + V_E``) with F the constant part of the
  U-step, the arguments of the proximal and Laplacian steps;
* :func:`shrink` -- the group soft-threshold of (5.11)/(5.19)/(5.23), ``out = (1 - t/|x|)_+ x``
  over each group (the xyz triplet of SPLOCS, the quaternion of QSPLOCS), with the dual update
  ``V = X - out`` and the group norms of ``out`` in the same pass.

All arrays are C-contiguous float64 buffers of the same shape unless said otherwise.
"""

from __future__ import annotations

import numba
import numpy as np

from .sparse_kernels import KERNEL_LOCK

__all__ = ["combine", "offset", "shrink"]


@numba.njit(parallel=True, fastmath=True, cache=True)
def _combine4(a, b, c, d, out):  # pragma: no cover - compiled
    for i in numba.prange(a.size):
        out[i] = (a[i] - b[i]) + (c[i] - d[i])


@numba.njit(parallel=True, fastmath=True, cache=True)
def _offset1(u, f, v, x):  # pragma: no cover - compiled
    for i in numba.prange(u.size):
        x[i] = u[i] + f[i] + v[i]


@numba.njit(parallel=True, fastmath=True, cache=True)
def _offset2(u, f, v, w, x, y):  # pragma: no cover - compiled
    for i in numba.prange(u.size):
        s = u[i] + f[i]
        x[i] = s + v[i]
        y[i] = s + w[i]


@numba.njit(parallel=True, fastmath=True, cache=True)
def _shrink(X, threshold, out, dual, norms):  # pragma: no cover - compiled
    n, g, m = X.shape
    for i in numba.prange(n):
        for j in range(m):
            s = 0.0
            for p in range(g):
                s += X[i, p, j] * X[i, p, j]
            norm = np.sqrt(s)
            factor = 1.0 - threshold[i, j] / max(norm, 1e-300)  # a floor far below any group norm
            factor = max(factor, 0.0)
            for p in range(g):
                x = X[i, p, j]
                v = x * factor
                out[i, p, j] = v
                dual[i, p, j] = x - v
            norms[i, j] = factor * norm


def _flat(*arrays):
    """Flat views of C-contiguous float64 arrays of one shape (a copy would lose what is written)."""
    for a in arrays:
        if a.shape != arrays[0].shape or a.dtype != np.float64 or not a.flags.c_contiguous:
            raise ValueError(f"ADMM buffers must be C-contiguous float64 arrays of shape {arrays[0].shape}")
    return [a.reshape(-1) for a in arrays]


def combine(D, VD, E=None, VE=None, out=None) -> np.ndarray:
    """``D - VD`` (plain, 5.10), or ``D - VD + E - VE`` (with the Laplacian, 5.16/5.22), into ``out``."""
    out = np.empty_like(D) if out is None else out
    if E is None:
        return np.subtract(D, VD, out=out)
    with KERNEL_LOCK:
        _combine4(*_flat(D, VD, E, VE, out))
    return out


def offset(U, F, VD, X, VE=None, XE=None) -> None:
    """``X = U + F + VD`` and, if VE is given, ``XE = U + F + VE``, in place."""
    with KERNEL_LOCK:
        if VE is None:
            _offset1(*_flat(U, F, VD, X))
        else:
            _offset2(*_flat(U, F, VD, VE, X, XE))


def shrink(X, threshold, out, dual) -> np.ndarray:
    """Group soft-threshold of X (n, g, m) into ``out``, ``dual = X - out``; returns out's group norms (n, m).

    ``threshold`` (n, m) is λ Λ_ij / ρ per group; a group whose norm is at most its threshold
    becomes zero, the others shrink towards zero by the threshold (the proximal operator of the
    l1/l2 norm of 5.4 and of the quaternion l1 norm of 5.7).
    """
    _flat(X, out, dual)
    if threshold.shape != (X.shape[0], X.shape[2]):
        raise ValueError(f"threshold must have shape {(X.shape[0], X.shape[2])}, got {threshold.shape}")
    norms = np.empty(threshold.shape)
    with KERNEL_LOCK:
        _shrink(X, np.ascontiguousarray(threshold, dtype=float), out, dual, norms)
    return norms
