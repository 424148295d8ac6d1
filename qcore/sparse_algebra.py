"""The two number systems of the sparse methods, behind one small interface (thesis chapter 5).

SPLOCS and QSPLOCS are the same algorithm in matrix notation, with ``^T`` for real and ``^*``
for quaternion matrices.  The large matrices (data n x f, components n x K) are stored as real
arrays so that every product is one real GEMM and every proximal step is plain numpy:

* :class:`RealAlgebra` -- a (3n, m) array whose rows are vertex-major (x, y, z of vertex 0,
  then vertex 1, ...); a component is a column of 3n reals, a weight a real number; the group
  of entry (vertex i, component j) is its xyz triplet (5.4).
* :class:`QuaternionAlgebra` -- an (n, 4m) array holding the four real parts of an n x m
  quaternion matrix side by side, part-major: ``[X_w | X_x | X_y | X_z]``.  A product ``X S``
  with a small quaternion matrix S is ``X_real @ rho(S)`` with the real right-multiplication
  representation ``rho`` below, and ``X* Z`` is assembled from the blocks of ``X_real^T Z_real``.
  The group of an entry is the quaternion itself, whose modulus is the l1 term of (5.7).

Small matrices (K x K, K x f) are real ndarrays or :class:`~qcore.quaternion.QArray`.  The real
column view needed by the Laplacian solve (5.18) is free in both layouts: ``L`` is real, so a
quaternion solve is a real solve with four right-hand sides per component.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.linalg import blas

from .qfactor import qcho_solve, qcholesky
from .quaternion import QArray, identity, random_unit_quaternions
from .sparse_backend import cross_product

__all__ = ["RealAlgebra", "QuaternionAlgebra", "right_representation"]


class _GroupOperations:
    """What both algebras do with the groups of a big matrix, through their ``groups`` view (n, g, m)."""

    @classmethod
    def norms(cls, X) -> np.ndarray:
        """Group norms (n, m): ||x_ij||_2 of the xyz triplets (5.4), or the quaternion moduli |x_ij| (5.7)."""
        G = cls.groups(X)
        return np.sqrt(np.einsum("igm,igm->im", G, G))

    @classmethod
    def scale_groups(cls, X, s):
        """Every group (vertex i, column j) times the real s_ij."""
        return (cls.groups(X) * s[:, None, :]).reshape(X.shape)


class RealAlgebra(_GroupOperations):
    """Real SPLOCS: big matrices (3n, m), small matrices real ndarrays."""

    quaternion = False

    # ---- big matrices
    @staticmethod
    def data(displacements: np.ndarray) -> np.ndarray:
        """(frames, n, 3) displacements -> the (3n, f) data matrix Y."""
        f = displacements.shape[0]
        return np.ascontiguousarray(displacements.reshape(f, -1).T, dtype=float)

    @staticmethod
    def zeros(n: int, m: int) -> np.ndarray:
        return np.zeros((3 * n, m))

    @staticmethod
    def random(n: int, m: int, rng) -> np.ndarray:
        """Entries uniform in [-1, 1]."""
        return rng.uniform(-1.0, 1.0, size=(3 * n, m))

    @staticmethod
    def rmul(X, S):
        """X S for a big X and a small S."""
        return X @ S

    @staticmethod
    def cross(X, W):
        """X W^T: (3n, f) x (K, f) -> (3n, K)."""
        return X @ W.T

    @staticmethod
    def gram(X, Z=None):
        """X^T Z (X^T X when Z is None), a small matrix."""
        return cross_product(X, Z)

    @staticmethod
    def inner(A, B) -> float:
        """Real Frobenius inner product <A, B> = tr(A^T B) (big or small matrices)."""
        return float(np.vdot(A, B))

    @staticmethod
    def groups(X) -> np.ndarray:
        """A (n, 3, m) view: axis 1 runs over the group of entry (vertex i, column j)."""
        return X.reshape(X.shape[0] // 3, 3, X.shape[1])

    @staticmethod
    def rmul_matrix(S) -> np.ndarray:
        """The real matrix M with X S = X @ M for big X."""
        return S

    @staticmethod
    def vertex_energy(R) -> np.ndarray:
        """Per vertex, the squared displacement summed over frames, (n,)."""
        return (R.reshape(R.shape[0] // 3, -1) ** 2).sum(axis=1)

    @staticmethod
    def vertex_weights(R, j: int) -> np.ndarray:
        """The weights over frames that best explain vertex j's residual (3, f) by one direction.

        The leading right singular vector scaled by its singular value (the best rank-one fit
        ``R_j ~ d w``), signed so that its largest entry is positive; shape (1, f).
        """
        _, s, vt = np.linalg.svd(R[3 * j : 3 * j + 3], full_matrices=False)
        w = s[0] * vt[0]
        return (w if w[np.argmax(np.abs(w))] >= 0 else -w)[None, :]

    @staticmethod
    def scale_columns(X, s) -> np.ndarray:
        """Column j of a big matrix times the real s_j."""
        return X * s[None, :]

    @staticmethod
    def subtract_product(R, col, w) -> None:
        """R -= col w in place for a big R (3n, f), col (3n, 1) and a small w (1, f): one BLAS ger."""
        blas.dger(-1.0, w[0], col[:, 0], a=R.T, overwrite_a=True)

    @staticmethod
    def set_column(X, j: int, col) -> None:
        """Write column j of a big matrix from a big (., 1) matrix, in place."""
        X[:, j] = col[:, 0]

    @staticmethod
    def take_columns(X, idx) -> np.ndarray:
        return X[:, idx]

    @staticmethod
    def columns(X) -> np.ndarray:
        """(3n, m) -> (n, 3m): one real column per coordinate and component, for L solves."""
        return X.reshape(X.shape[0] // 3, -1)

    @staticmethod
    def components_array(X) -> np.ndarray:
        """(3n, K) -> (K, n, 3)."""
        return X.reshape(X.shape[0] // 3, 3, X.shape[1]).transpose(2, 0, 1).copy()

    @staticmethod
    def frames(X) -> np.ndarray:
        """(3n, f) -> (f, n, 3)."""
        return X.T.reshape(X.shape[1], X.shape[0] // 3, 3)

    # ---- small matrices
    @staticmethod
    def small_random(rows: int, cols: int, rng) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(rows, cols))

    @staticmethod
    def small_zeros(rows: int, cols: int) -> np.ndarray:
        return np.zeros((rows, cols))

    @staticmethod
    def adj(S):
        return S.T

    @staticmethod
    def small_parts(S) -> np.ndarray:
        """A small matrix as (1, k, m) real parts, the form :meth:`~qcore.sparse_backend.SparseBackend.shrink` takes."""
        return np.ascontiguousarray(S, dtype=float)[None]

    @staticmethod
    def eye(k: int) -> np.ndarray:
        return np.eye(k)

    @staticmethod
    def diagonal(G) -> np.ndarray:
        return np.diagonal(G).copy()

    @staticmethod
    def modulus(S) -> np.ndarray:
        return np.abs(S)

    @staticmethod
    def inv_spd(A) -> np.ndarray:
        """A^-1 for a symmetric positive-definite K x K matrix, through its Cholesky factor."""
        c = scipy.linalg.cho_factor(A, lower=False, check_finite=False)
        return scipy.linalg.cho_solve(c, np.eye(A.shape[0]), check_finite=False)

    @staticmethod
    def pinvh(G) -> np.ndarray:
        return scipy.linalg.pinvh(G)

    @staticmethod
    def weights_array(W) -> np.ndarray:
        """(K, f) -> (f, K)."""
        return np.ascontiguousarray(W.T)

    @staticmethod
    def from_weights_array(w, K: int) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        if w.ndim != 2 or w.shape[1] != K:
            raise ValueError(f"weights must have shape (frames, {K}), got {w.shape}")
        return np.ascontiguousarray(w.T)


def right_representation(S: QArray) -> np.ndarray:
    """The real (4k, 4m) matrix ``rho(S)`` with ``[X_w|X_x|X_y|X_z] @ rho(S)`` = the parts of ``X S``.

    From ``(x s)_w = x_w s_w - x_x s_x - x_y s_y - x_z s_z`` and its three companions; row
    block p is the part of X, column block q the part of the product.
    """
    w, x, y, z = S.w, S.x, S.y, S.z
    return np.block([[w, x, y, z], [-x, w, -z, y], [-y, z, w, -x], [-z, -y, x, w]])


class QuaternionAlgebra(_GroupOperations):
    """QSPLOCS: big matrices (n, 4m) real parts side by side, small matrices QArray."""

    quaternion = True

    # ---- big matrices
    @staticmethod
    def data(displacements: np.ndarray) -> np.ndarray:
        """(frames, n, 3) displacements -> the pure quaternion (n, f) data matrix, as (n, 4f)."""
        f, n, _ = displacements.shape
        Y = np.zeros((n, 4, f))
        Y[:, 1:, :] = displacements.transpose(1, 2, 0)
        return Y.reshape(n, 4 * f)

    @staticmethod
    def zeros(n: int, m: int) -> np.ndarray:
        return np.zeros((n, 4 * m))

    @staticmethod
    def random(n: int, m: int, rng) -> np.ndarray:
        """Entries uniform on the unit quaternions."""
        return random_unit_quaternions((n, m), rng).to_array().transpose(0, 2, 1).reshape(n, 4 * m)

    @staticmethod
    def rmul(X, S: QArray):
        """X S for a big X (n, 4k) and a small quaternion S (k, m): one real GEMM."""
        return X @ right_representation(S)

    @classmethod
    def cross(cls, X, W: QArray):
        """X W*: (n, 4f) x (K, f) -> (n, 4K)."""
        return cls.rmul(X, W.H)

    @staticmethod
    def gram(X, Z=None) -> QArray:
        """X* Z (X* X when Z is None) from the blocks C_pq = X_p^T Z_q of the real cross product.

        (conj(a) b)_w = Σ_p a_p b_p, (conj(a) b)_x = a_w b_x - a_x b_w - a_y b_z + a_z b_y, ...
        """
        k = X.shape[1] // 4
        C = cross_product(X, Z)
        m = C.shape[1] // 4
        B = C.reshape(4, k, 4, m).transpose(0, 2, 1, 3)  # B[p, q] = X_p^T Z_q
        w = B[0, 0] + B[1, 1] + B[2, 2] + B[3, 3]
        x = B[0, 1] - B[1, 0] - B[2, 3] + B[3, 2]
        y = B[0, 2] - B[2, 0] + B[1, 3] - B[3, 1]
        z = B[0, 3] - B[3, 0] - B[1, 2] + B[2, 1]
        return QArray.from_components(w, x, y, z)

    @staticmethod
    def inner(A, B) -> float:
        """Real Frobenius inner product Re tr(A* B): the dot product of all real parts."""
        if isinstance(A, QArray):
            return float(np.vdot(A.z1, B.z1).real + np.vdot(A.z2, B.z2).real)
        return float(np.vdot(A, B))

    @staticmethod
    def groups(X) -> np.ndarray:
        """A (n, 4, m) view: axis 1 runs over the four real parts of entry (i, j)."""
        return X.reshape(X.shape[0], 4, -1)

    @staticmethod
    def rmul_matrix(S: QArray) -> np.ndarray:
        """The real matrix rho(S) with X S = X @ rho(S) for big X."""
        return right_representation(S)

    @staticmethod
    def vertex_energy(R) -> np.ndarray:
        return (R**2).sum(axis=1)

    @staticmethod
    def vertex_weights(R, j: int) -> QArray:
        """The residual of vertex j over frames, the quaternion weights of Algorithm 3 line 5 (1, f)."""
        p = R[j].reshape(4, -1)
        return QArray.from_components(p[0], p[1], p[2], p[3])[None, :]

    @staticmethod
    def scale_columns(X, s) -> np.ndarray:
        """Quaternion column j of a big (n, 4m) matrix times the real s_j (all four parts)."""
        return X * np.tile(s, 4)[None, :]

    @staticmethod
    def subtract_product(R, col, w: QArray) -> None:
        """R -= col w in place for a big R (n, 4f), col (n, 4) and a small w (1, f): one BLAS gemm."""
        rho = np.asfortranarray(right_representation(w).T)  # (4f, 4)
        blas.dgemm(-1.0, rho, np.asfortranarray(col.T), beta=1.0, c=R.T, overwrite_c=True)

    @staticmethod
    def set_column(X, j: int, col) -> None:
        """Write quaternion column j of a big (n, 4m) matrix from an (n, 4) one, in place."""
        m = X.shape[1] // 4
        X[:, j::m] = col

    @staticmethod
    def take_columns(X, idx) -> np.ndarray:
        n, m4 = X.shape
        return X.reshape(n, 4, m4 // 4)[:, :, idx].reshape(n, -1)

    @staticmethod
    def columns(X) -> np.ndarray:
        """The (n, 4m) array is already one real column per part and component."""
        return X

    @staticmethod
    def components_array(X) -> np.ndarray:
        """(n, 4K) -> (K, n, 4) as (w, x, y, z)."""
        return X.reshape(X.shape[0], 4, -1).transpose(2, 0, 1).copy()

    @staticmethod
    def frames(X) -> np.ndarray:
        """(n, 4f) -> (f, n, 3) positions; the real parts are dropped (section 5.5)."""
        return X.reshape(X.shape[0], 4, -1)[:, 1:, :].transpose(2, 0, 1)

    # ---- small matrices
    @staticmethod
    def small_random(rows: int, cols: int, rng) -> QArray:
        return random_unit_quaternions((rows, cols), rng)

    @staticmethod
    def small_zeros(rows: int, cols: int) -> QArray:
        return QArray(np.zeros((rows, cols), complex), np.zeros((rows, cols), complex))

    @staticmethod
    def adj(S):
        return S.H

    @staticmethod
    def small_parts(S: QArray) -> np.ndarray:
        """A small quaternion matrix as its (4, k, m) real parts (w, x, y, z)."""
        return np.ascontiguousarray(np.stack([S.w, S.x, S.y, S.z]))

    @staticmethod
    def eye(k: int) -> QArray:
        return identity(k)

    @staticmethod
    def diagonal(G) -> np.ndarray:
        """The real diagonal of a quaternion Hermitian matrix."""
        return np.diagonal(G.z1).real.copy()

    @staticmethod
    def modulus(S) -> np.ndarray:
        return abs(S)

    @staticmethod
    def inv_spd(A) -> QArray:
        """A^-1 for a quaternion Hermitian positive-definite K x K matrix via quaternion Cholesky."""
        return qcho_solve(qcholesky(A, check_hermitian=False), identity(A.shape[0]))

    @staticmethod
    def pinvh(G) -> QArray:
        """Pseudo-inverse of a quaternion Hermitian matrix: chi(G)^+ = chi(G^+), read off its blocks."""
        k = G.shape[0]
        P = scipy.linalg.pinvh(np.block([[G.z1, G.z2], [-G.z2.conj(), G.z1.conj()]]))
        return QArray(P[:k, :k], P[:k, k:])

    @staticmethod
    def weights_array(W: QArray) -> np.ndarray:
        """(K, f) -> (f, K, 4)."""
        return W.T.to_array()

    @staticmethod
    def from_weights_array(w, K: int) -> QArray:
        if isinstance(w, QArray):
            w = w.to_array()
        w = np.asarray(w, dtype=float)
        if w.ndim != 3 or w.shape[1:] != (K, 4):
            raise ValueError(f"weights must have shape (frames, {K}, 4), got {w.shape}")
        return QArray.from_array(w).T.copy()
