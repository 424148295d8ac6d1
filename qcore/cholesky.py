"""Sparse Cholesky factorization for repeated multi-right-hand-side solves.

The mesh operators need the same symmetric positive-definite systems solved many times: the
heat and Poisson steps of the heat method (support maps, 5.5) and the Laplacian step (5.18) of
the sparse methods.  CHOLMOD's supernodal factorization (through ``cholespy``) factors once
and solves blocks of right-hand sides several times faster than a general sparse LU.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from cholespy import CholeskySolverD, MatrixType

__all__ = ["SparseCholesky"]


class SparseCholesky:
    """``A = L L^T`` of a sparse symmetric positive-definite matrix; ``solve(B)`` gives ``A^-1 B``."""

    def __init__(self, A):
        A = sp.coo_matrix(A)
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"SparseCholesky needs a square matrix, got shape {A.shape}")
        self.shape = A.shape
        self._solver = CholeskySolverD(n, A.row.astype(np.int32), A.col.astype(np.int32), A.data.astype(float), MatrixType.COO)

    #: right-hand sides solved per call: blocks this narrow stay in cache through the
    #: supernodal sweeps, which measured ~30 % faster than one call with 150 columns
    block_columns = 32

    def solve(self, B, out: np.ndarray | None = None) -> np.ndarray:
        """A^-1 B for B of shape (n,) or (n, k); the columns go through in blocks of ``block_columns``.

        ``out``, a float64 array of B's shape, receives the result if given.
        """
        B = np.asarray(B, dtype=float)
        if B.shape[0] != self.shape[0] or B.ndim not in (1, 2):
            raise ValueError(f"right-hand side must have shape ({self.shape[0]},) or ({self.shape[0]}, k), got {B.shape}")
        rhs = B.reshape(B.shape[0], -1)
        result = np.empty(rhs.shape) if out is None else out.reshape(rhs.shape)
        for start in range(0, rhs.shape[1], self.block_columns):
            cols = slice(start, start + self.block_columns)
            block = np.ascontiguousarray(rhs[:, cols])
            solved = np.empty_like(block)
            self._solver.solve(block, solved)
            result[:, cols] = solved
        return result.reshape(B.shape) if out is None else out
