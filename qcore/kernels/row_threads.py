"""Products of a big matrix, its rows in two halves on two threads (the sparse fits' BLAS calls).

The sparse fits run BLAS single-threaded: OpenBLAS's own worker threads spin between calls and
take the cores from the compiled kernels of :mod:`~qcore.kernels.sparse` and
:mod:`~qcore.kernels.admm`.  The
large products -- the U-step ``T S`` (n x K by K x K) of every iteration, and the Gram matrices
``U^T U``, ``U^T Y`` and the product ``Y W^T`` of every weight update -- are split here instead:
one half of the rows per thread, each a single-threaded GEMM.  The halves run on numba's own
worker threads, the ones that run the compiled kernels: with a Python helper thread instead,
the operating system often put both halves on one core right after a compiled kernel had used
both, and the product took as long as one thread's (figures: benchmarks/README.md, "Why the kernels are shaped so").
"""

from __future__ import annotations

import numba
import numpy as np

from .sparse import FLOATS, KERNEL_LOCK

__all__ = ["cross_product", "row_product"]

#: below this many entries a product is too small to be worth a second thread
SPLIT_ENTRIES = 1 << 20


@numba.njit(parallel=True, cache=True)
def _halves_product(T, S, out):  # pragma: no cover - compiled
    h = T.shape[0] // 2
    for half in numba.prange(2):
        lo, hi = (0, h) if half == 0 else (h, T.shape[0])
        np.dot(T[lo:hi], S, out[lo:hi])


@numba.njit(parallel=True, cache=True)
def _halves_cross(X, Z, parts):  # pragma: no cover - compiled
    h = X.shape[0] // 2
    for half in numba.prange(2):
        lo, hi = (0, h) if half == 0 else (h, X.shape[0])
        np.dot(X[lo:hi].T, Z[lo:hi], parts[half])


def _c_float(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def cross_product(X: np.ndarray, Z: np.ndarray | None = None) -> np.ndarray:
    """``X^T Z`` (``X^T X`` when Z is None) for a big X (n, k): the sum over the two row halves."""
    if X.size < SPLIT_ENTRIES:
        return X.T @ X if Z is None else X.T @ Z
    X = _c_float(X)
    Z = X if Z is None else _c_float(Z)
    if Z.shape[0] != X.shape[0]:
        raise ValueError(f"cannot multiply {X.shape} transposed by {Z.shape}")
    parts = np.empty((2, X.shape[1], Z.shape[1]))
    with KERNEL_LOCK:
        _halves_cross(X, Z, parts)
    return parts[0] + parts[1]


def row_product(T: np.ndarray, S: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out = T @ S`` for a big T (n, k) and a small S (k, m): each row half into its part of ``out``.

    The product runs in ``out``'s precision, float64 or float32 (T and S are converted to it if
    they are not already)."""
    if out.shape != (T.shape[0], S.shape[1]) or T.shape[1] != S.shape[0]:
        raise ValueError(f"cannot multiply {T.shape} by {S.shape} into {out.shape}")
    if out.dtype not in FLOATS or not out.flags.c_contiguous:
        raise ValueError(f"row_product needs a C-contiguous float64 or float32 out, got {out.dtype}")
    T = np.ascontiguousarray(T, dtype=out.dtype)
    S = np.ascontiguousarray(S, dtype=out.dtype)
    if T.size < SPLIT_ENTRIES:
        return np.matmul(T, S, out=out)
    with KERNEL_LOCK:
        _halves_product(T, S, out)
    return out
