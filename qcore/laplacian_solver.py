"""The Laplacian step (5.18) of the sparse methods: D = ρ (λ1 L + ρ I)^-1 X.

``λ1 L + ρ I`` is real, symmetric positive definite and the same in every ADMM iteration of a
fit, so it is factorized once and every step is one multi-right-hand-side solve: 3K columns for
SPLOCS (x, y, z of each component), 4K for QSPLOCS (the four real parts; L is real, so no
quaternion arithmetic is needed).  The matrix ``λ1 L`` is kept for the Laplacian energy.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from . import sparse_kernels
from .cholesky import SparseCholesky

__all__ = ["LaplacianSolver"]


class LaplacianSolver:
    """Factorization of ``λ1 L + ρ I`` for repeated solves ``ρ (λ1 L + ρ I)^-1 X``."""

    def __init__(self, L, laplacian_weight: float, rho: float):
        n = L.shape[0]
        self.weighted = sparse_kernels.csr64(laplacian_weight * sp.csr_matrix(L))
        self.rho = float(rho)
        self._cholesky = SparseCholesky(self.weighted + self.rho * sp.identity(n, format="csr"))

    def solve(self, X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """ρ (λ1 L + ρ I)^-1 X for a real (n, k) array X (into ``out`` if given)."""
        return self._cholesky.solve(X, out=out, scale=self.rho)

    def energy(self, C: np.ndarray) -> float:
        """(λ1 / 2) tr(C^T L C) for real columns C (n, k): the Laplacian term of (5.12)/(5.20)."""
        return 0.5 * sparse_kernels.quadratic_form(self.weighted, C)
