"""How many threads one fit uses: the one setting of the process (``QSHAPE_FIT_THREADS``).

A worker shares its machine with other workers and the API, so a fit must not assume the cores
are free.  OpenBLAS's worker threads spin-wait between calls, so when other processes use the
cores a multi-threaded fit's time swings widely from run to run, with CPU time equal to wall
time, while a single-threaded fit stays steady (benchmarks/README.md, "Answers in seconds").
Every fit therefore runs inside :func:`fit_threads`:

* BLAS (threadpoolctl) uses :func:`thread_count` threads for pca/qpca, and one thread for the
  sparse methods, whose large products are split over the compiled kernels' threads instead
  (:mod:`qcore.kernels.row_threads`);
* the compiled kernels (numba) use :func:`thread_count` threads.

``QSHAPE_FIT_THREADS`` (default 1) sets the count for the whole process, read once; a deployment
that runs one worker per otherwise idle host may raise it.  Nested uses keep the outer limits.
"""

from __future__ import annotations

import contextlib
import os
import threading

__all__ = ["ENV_VAR", "DEFAULT_THREADS", "thread_count", "fit_threads"]

ENV_VAR = "QSHAPE_FIT_THREADS"
#: one thread: the count that is steady when other processes share the cores (BLAS threads spin
#: rather than wait); a host that runs one fit and nothing else may raise it
DEFAULT_THREADS = 1

_local = threading.local()


def thread_count() -> int:
    """The threads one fit may use: ``QSHAPE_FIT_THREADS``, a whole number >= 1 (default 1)."""
    raw = os.environ.get(ENV_VAR)
    if raw is None or raw.strip() == "":
        return DEFAULT_THREADS
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"{ENV_VAR} must be a whole number of threads >= 1, got {raw!r}") from None
    if value < 1:
        raise ValueError(f"{ENV_VAR} must be a whole number of threads >= 1, got {raw!r}")
    return value


@contextlib.contextmanager
def fit_threads(blas: int | None = None):
    """Run a fit with the process's thread setting: BLAS limited to ``blas`` threads (default
    :func:`thread_count`) and the compiled kernels to :func:`thread_count`.  Re-entrant: an inner
    use inside an outer one changes nothing unless it asks for fewer BLAS threads."""
    from threadpoolctl import threadpool_limits

    n = thread_count()
    want = n if blas is None else min(int(blas), n)
    outer = getattr(_local, "blas", None)
    if outer is not None and want >= outer:
        yield
        return
    try:
        import numba
    except ImportError:  # the reference backend runs without it (qcore.sparse_backend)
        numba = None

    previous_kernels = numba.get_num_threads() if numba is not None else None
    _local.blas = want
    try:
        if numba is not None:
            numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
        with threadpool_limits(limits=want, user_api="blas"):
            yield
    finally:
        if numba is not None:
            numba.set_num_threads(previous_kernels)
        _local.blas = outer
