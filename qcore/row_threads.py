"""Products of a big matrix, its rows in two halves on two threads (the sparse fits' BLAS calls).

The sparse fits run BLAS single-threaded: OpenBLAS's own worker threads spin between calls and
take the cores from the compiled kernels of :mod:`~qcore.sparse_kernels` and
:mod:`~qcore.admm_kernels` (two BLAS threads made SPLOCS on horse-gallop 1.9x slower).  The
large products of an iteration -- the U-step ``T S`` (n x K by K x K) and the Gram matrix ``X^T X``
of the recorded data term -- are split here instead: one half of the rows on a helper thread,
one on the caller's, each a single-threaded GEMM or SYRK (about 2x faster on two cores).  The
helper thread waits on a queue, so it costs nothing between calls; it is made again in a forked
child, where the parent's thread does not exist.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["cross_product", "row_product"]

#: below this many entries a product is too small to be worth a second thread
SPLIT_ENTRIES = 1 << 20

_helper = {"pid": None, "pool": None}


def _pool() -> ThreadPoolExecutor:
    if _helper["pid"] != os.getpid():
        _helper["pool"] = ThreadPoolExecutor(max_workers=1, thread_name_prefix="qshape-rows")
        _helper["pid"] = os.getpid()
    return _helper["pool"]


def cross_product(X: np.ndarray, Z: np.ndarray | None = None) -> np.ndarray:
    """``X^T Z`` (``X^T X`` when Z is None) for a big X (n, k): the sum over the two row halves."""
    if X.size < SPLIT_ENTRIES:
        return X.T @ X if Z is None else X.T @ Z
    h = X.shape[0] // 2
    top, bottom = X[:h], X[h:]
    if Z is None:
        first = _pool().submit(lambda: top.T @ top)
        rest = bottom.T @ bottom
    else:
        first = _pool().submit(lambda: top.T @ Z[:h])
        rest = bottom.T @ Z[h:]
    return first.result() + rest


def row_product(T: np.ndarray, S: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out = T @ S`` for a big T (n, k) and a small S (k, m): each row half into its part of ``out``."""
    if out.shape != (T.shape[0], S.shape[1]) or T.shape[1] != S.shape[0]:
        raise ValueError(f"cannot multiply {T.shape} by {S.shape} into {out.shape}")
    if T.size < SPLIT_ENTRIES:
        return np.matmul(T, S, out=out)
    h = T.shape[0] // 2
    first = _pool().submit(np.matmul, T[:h], S, out=out[:h])
    np.matmul(T[h:], S, out=out[h:])
    first.result()
    return out
