"""The Laplacian step (5.18) of the sparse methods: D = ρ (λ1 L + ρ I)^-1 X.

``λ1 L + ρ I`` is real, symmetric positive definite and the same in every ADMM iteration of a
fit, so it is factorized once and every step is one multi-right-hand-side solve: 3K columns for
SPLOCS (x, y, z of each component), 4K for QSPLOCS (the four real parts; L is real, so no
quaternion arithmetic is needed).  The factorization reuses the ordering and fill of the heat
method's factor, which has the same pattern, so only the numbers are computed.  The
quadratic form of ``λ1 L`` gives the Laplacian energy, on its own or in the pass that makes the
next U-step's argument from the same iterate.

The solve's substitution and the dual variable V_D run in single precision
(:class:`~qcore.kernels.cholesky.SparseCholesky` with ``dtype=np.float32``); U, D - V_D and the
Laplacian energy stay double.  The step is bound by memory traffic, which single precision
halves: inside a fit V_D has left the cache by the next step, and keeping it in single precision
made the combined fits on horse-gallop 4-6 % faster on top of the substitution's own 2.5x.  The
step only feeds the next ADMM iterate: on horse-gallop one step differs from the double one by
7e-8 relative, and the final objectives of the six fits by at most 6e-7, far below what 10-20
ADMM iterations leave of their own error.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from . import admm as admm_kernels
from . import sparse as sparse_kernels
from .cholesky import SparseCholesky

__all__ = ["LaplacianSolver"]


class LaplacianSolver:
    """Factorization of ``λ1 L + ρ I`` for the repeated ADMM steps ``D = ρ (λ1 L + ρ I)^-1 (U + V_D)``."""

    def __init__(self, L, laplacian_weight: float, rho: float, dtype=np.float32,
                 pattern_of: SparseCholesky | None = None):
        """``dtype``: the precision of the step's substitution and dual variable (float64 only to
        measure what single precision costs, ``benchmarks/bench_splocs.py --precision``).
        ``pattern_of``: a factorization on L's sparsity pattern (the heat method's,
        :attr:`~qcore.operators.HeatGeodesics.heat_factor`) whose ordering and fill the
        factorization reuses, so that only its numbers are computed."""
        n = L.shape[0]
        weighted = laplacian_weight * sp.csr_matrix(L, dtype=float)
        self.rho = float(rho)
        self._cholesky = SparseCholesky(weighted + self.rho * sp.identity(n, format="csr"), dtype=dtype,
                                        pattern_of=pattern_of)
        self._energy = sparse_kernels.SymmetricForm(weighted)
        self._dual = None

    def reset(self, k: int) -> None:
        """Start an ADMM run on (n, k) columns: the dual variable V_D of (5.18) becomes zero."""
        if self._dual is None or self._dual.shape != sparse_kernels.workspace_shape(self._cholesky.shape[0], k):
            self._dual = self._cholesky.dual_variable(k)
        else:
            self._dual.fill(0.0)

    def step(self, U: np.ndarray, out: np.ndarray) -> None:
        """The ADMM Laplacian step (5.18) with its dual update: ``D = ρ (λ1 L + ρ I)^-1 (U + V_D)``,
        ``V_D <- U + V_D - D``, and ``out = D - V_D``, the part of the next U-step (5.16) that
        comes from D.  V_D stays here, in the factor's order (:meth:`reset` zeroes it); U and out
        are real (n, k) C-contiguous buffers."""
        if self._dual is None:
            raise RuntimeError("LaplacianSolver.step before reset(k)")
        self._cholesky.admm_step(U, self._dual, out, scale=self.rho)

    def combine_and_energy(self, G: np.ndarray, P: np.ndarray, E: np.ndarray, VE: np.ndarray, out: np.ndarray) -> float:
        """``out = G + P + E - V_E``, the next U-step's argument (5.16/5.22), and in the same pass the
        Laplacian energy of E (:func:`~qcore.kernels.admm.combine_with_form`, which reads the
        arrays as (n, k) real columns)."""
        return 0.5 * admm_kernels.combine_with_form(G, E, VE, P, self._energy, out)

    def energy(self, C: np.ndarray) -> float:
        """(λ1 / 2) tr(C^T L C) for real columns C (n, k): the Laplacian term of (5.12)/(5.20)."""
        return 0.5 * self._energy(C)
