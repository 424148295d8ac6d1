"""The compiled backend: :class:`qcore.sparse_backend.SparseBackend` on the numba kernels of this package.

Two choices here differ from the reference backend beyond the order of the sums:

* the U-step (5.10)/(5.16)/(5.22) runs in single precision (:data:`U_STEP_DTYPE`): its argument
  ``G + D - V_D (+ ...)``, the K x K matrix S and the result U.  The GEMM ``T S`` is the largest
  product of an iteration; single precision moves half its bytes.  U only enters the proximal
  and Laplacian steps, each of which adds it to a double dual variable, so each iteration rounds
  it once, far below what 10-20 ADMM iterations leave of their own error;
* the Laplacian step's substitution and its dual V_D run in single precision too
  (:class:`~qcore.kernels.laplacian.LaplacianSolver`), for the same reason.

The shrink also gives the quadratic sum of the recorded objective while its result is sparse
(:data:`~qcore.kernels.admm.MAX_SPARSE_FRACTION`), and the U-step's argument with the Laplacian
gives the Laplacian energy of the iterate it reads in the same pass.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from . import admm, row_threads
from .cholesky import SparseCholesky
from .laplacian import LaplacianSolver

__all__ = ["CompiledBackend", "U_STEP_DTYPE"]

#: the precision of the U-step's argument, of S and of U (float64 gives a double U-step)
U_STEP_DTYPE = np.float32


class CompiledBackend:
    """The numba kernels behind the interface; ``u_step_dtype`` and ``laplacian_dtype`` float64 give
    a double-precision variant (to measure what single precision costs)."""

    name = "compiled"

    def __init__(self, u_step_dtype=U_STEP_DTYPE, laplacian_dtype=np.float32):
        self.u_step_dtype = np.dtype(u_step_dtype).type
        self.laplacian_dtype = np.dtype(laplacian_dtype).type

    def check(self) -> None:
        """Run every kernel family once on tiny inputs, so that one which cannot compile (or load
        from numba's cache) fails here, before a fit relies on it."""
        n, k = 6, 2
        A = sp.diags([-np.ones(n - 1), 3 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csr")
        factor = SparseCholesky(A)
        factor.solve(np.ones((n, k)))
        step = self.laplacian(A, 1.0, 1.0, pattern_of=factor)
        step.reset(3 * k)
        G = np.ones((3 * n, k), dtype=self.u_step_dtype)
        X = np.ones((3 * n, k))
        out = np.empty_like(G)
        self.combine(G, X, X, out=out)
        self.combine(G, X, X, G, out=out, laplacian=step)
        step.step(G.reshape(n, -1), out.reshape(n, -1))
        for group, parts in ((3, 1), (4, 4)):
            U = np.ones((n, group, k))
            admm.shrink(U, np.zeros_like(U), np.ones((n, k)), np.empty_like(U), np.ones((parts, k, k)), U)
        self.row_product(X, np.ones((k, k)), np.empty((3 * n, k), dtype=self.u_step_dtype))

    def cross_product(self, X, Z=None):
        return row_threads.cross_product(X, Z)

    def row_product(self, T, S, out):
        return row_threads.row_product(T, S, out)

    def factorize(self, A):
        return SparseCholesky(A)

    def laplacian(self, L, weight, rho, pattern_of=None):
        # λ1 L + ρ I has the heat step's pattern: its factorization reuses that ordering and fill
        return LaplacianSolver(L, weight, rho, dtype=self.laplacian_dtype, pattern_of=pattern_of)

    def combine(self, G, X, V, P=None, *, out, laplacian=None):
        if laplacian is None:
            admm.combine(G, X, V, P, out=out)
            return None
        return laplacian.combine_and_energy(G, P, X, V, out)

    def shrink(self, U, V, threshold, out, M, YW, with_quadratic=True):
        return admm.shrink(U, V, threshold, out, M, YW, with_quadratic=with_quadratic)

    def quadratic_next(self, sums, group):
        return sums.nonzero_fraction <= admm.MAX_SPARSE_FRACTION[group]
