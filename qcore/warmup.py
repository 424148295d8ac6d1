"""Compile (or load from the disk cache) every compiled kernel a sparse fit uses, before the first job.

The sparse methods' compiled kernels (:mod:`qcore.kernels`) are compiled by numba on first use and cached
on disk (``NUMBA_CACHE_DIR``, else ``__pycache__`` beside the sources).  Compiling them all takes
tens of seconds once; loading them from the cache takes a fraction of that.  So that no job pays
either, the service warms them before it reports ready (the embedded worker before ``/readyz``
answers ready, ``qshape worker`` before it takes a task), and the container image runs
``qshape warmup`` at build time so that the cache ships inside it.

:func:`warm_kernels` does three things, inside :func:`~qcore.threads.fit_threads` so that the
kernels are those of the process's thread setting:

1. a small fit of every sparse method, which compiles each kernel in the types a fit passes it;
2. the row-split products of large matrices, in both precisions;
3. the sparse substitution for every block width :func:`~qcore.kernels.sparse.block_width` can
   return at this thread count, in the two precisions a fit runs it in, since its kernel is
   compiled per width and a fit's widths follow from its K.

Should a kernel fail to compile, the process falls back to the reference backend with a warning
(:func:`qcore.sparse_backend.mark_broken`) and the warm-up ends there; with
``QSHAPE_KERNELS=reference`` there is nothing to compile and it only fits the small case once.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import scipy.sparse as sp

__all__ = ["warm_kernels", "kernels_warm", "block_widths"]

_lock = threading.Lock()
_done = threading.Event()


def kernels_warm() -> bool:
    """Whether :func:`warm_kernels` has finished in this process."""
    return _done.is_set()


def block_widths(threads: int) -> dict[int, int]:
    """Each block width of the sparse substitution at ``threads`` threads, with a column count that
    yields it (every count beyond the largest repeats the widths below it)."""
    from .kernels.sparse import MAX_BLOCK_COLUMNS, block_width

    widths: dict[int, int] = {}
    for k in range(1, 2 * threads * MAX_BLOCK_COLUMNS + 1):
        widths.setdefault(block_width(k, threads), k)
    return widths


def _fit_every_sparse_method() -> None:
    from .methods import SPARSE_METHODS, make_estimator
    from .synthetic import grid

    (V,), F = grid(8, 8)
    rng = np.random.default_rng(0)
    frames = V[None] + 0.05 * rng.standard_normal((6, *V.shape)) * np.exp(-4 * (V ** 2).sum(1))[None, :, None]
    for method in sorted(SPARSE_METHODS):
        make_estimator(method, 2, {"n_iter": 2, "n_admm_iter": 2}).fit(frames, F)


def _solve_every_width() -> None:
    """The substitution in the two forms a fit runs it: double precision for the heat method's
    solves, single precision for the ADMM Laplacian step (5.18) on the U-step's single-precision
    columns (:data:`qcore.kernels.backend.U_STEP_DTYPE`)."""
    import numba

    from .kernels.backend import U_STEP_DTYPE
    from .kernels.cholesky import SparseCholesky

    n = 12
    A = sp.diags([-np.ones(n - 1), 3 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csr")
    double, single = SparseCholesky(A, dtype=np.float64), SparseCholesky(A, dtype=np.float32)
    for k in block_widths(numba.get_num_threads()).values():
        double.solve(np.ones((n, k)))
        B = np.ones((n, k), dtype=U_STEP_DTYPE)
        single.admm_step(B, single.dual_variable(k), np.empty_like(B))


def _split_products() -> None:
    """The row-split products (:mod:`qcore.kernels.row_threads`), which only matrices of at least
    :data:`~qcore.kernels.row_threads.SPLIT_ENTRIES` entries reach (not the small fits above)."""
    from .kernels.row_threads import SPLIT_ENTRIES, cross_product, row_product
    from .kernels.sparse import FLOATS

    rows = SPLIT_ENTRIES // 8 + 1
    X = np.ones((rows, 8))
    cross_product(X)
    for dtype in FLOATS:
        row_product(X, np.ones((8, 8)), np.empty((rows, 8), dtype=dtype))


def warm_kernels() -> float:
    """Compile or load every kernel a sparse fit uses (see the module docstring); the seconds it
    took.  Safe to call from several threads and more than once: later calls return 0."""
    from . import sparse_backend
    from .threads import fit_threads

    with _lock:
        if _done.is_set():
            return 0.0
        start = time.perf_counter()
        with fit_threads(blas=1):
            if sparse_backend.active_backend().name == "compiled":
                try:
                    _fit_every_sparse_method()
                    _solve_every_width()
                    _split_products()
                except Exception as exc:  # a kernel numba cannot compile: the reference backend takes over
                    if sparse_backend._choice() == "compiled":
                        raise
                    sparse_backend.mark_broken(f"{type(exc).__name__}: {exc}")
            if sparse_backend.active_backend().name == "reference":
                _fit_every_sparse_method()
        _done.set()
        return time.perf_counter() - start


def main() -> None:
    """``python -m qcore.warmup``: warm the kernels in a process of their own (so that a parent that
    forks workers starts none of the kernels' threads) and say how long it took."""
    seconds = warm_kernels()
    from .sparse_backend import active_backend

    print(f"qshape: {active_backend().name} kernels ready in {seconds:.1f} s")


if __name__ == "__main__":
    main()
