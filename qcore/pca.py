"""Real and quaternion PCA of mesh sequences (thesis chapter 4).

Both estimators solve (4.1) -- or its mass-weighted form (4.10) -- for the frames of a mesh
sequence with each frame's centroid removed (4.21).  The mean shape is not subtracted across
frames by default, so the first component carries it (section 6.2.2).

* :class:`PCA` stacks each frame's x, y, z into one real vector of length 3n.
* :class:`QPCA` writes every vertex as a pure quaternion ``x i + y j + z k`` (section 4.1), so
  a frame is a quaternion vector of length n, components are quaternion vectors and weights are
  quaternions; the subspace is invariant to right-multiplying frames by unit quaternions (4.25).

Solvers: ``"snapshots"`` diagonalizes the f x f (quaternion) Gram matrix ``Y* M Y`` (4.7, 4.13)
and lifts its eigenvectors with ``u = Y v / sqrt(λ)`` (4.9, 4.15); ``"covariance"`` diagonalizes
the covariance ``M^1/2 Y Y* M^1/2`` (4.2, 4.11) and maps back with ``U' = M^-1/2 U`` (4.12);
``"auto"`` picks the smaller problem.  The Gram matrix is accumulated over blocks of vertices so
peak memory stays near the input plus O(f^2).  Projection uses ``W = U* M Y`` (4.17, 4.19); a
quaternion reconstruction ``U W`` drops its real part (section 4.3).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.linalg import blas

from . import preprocessing as pre
from . import projection
from .qfactor import qcholesky, qsolve_triangular
from .qlinalg import FULL_SOLVE_SIZE, off_identity, qeigh, qeigvalsh
from .pca_base import SOLVERS, _ShapePCA  # noqa: F401  (SOLVERS: re-exported)
from .quaternion import QArray

__all__ = ["PCA", "QPCA", "quaternion_gram", "quaternion_gram_block"]


class PCA(_ShapePCA):
    """Real PCA of a mesh sequence, x, y, z stacked per vertex (thesis section 3.1, chapter 6).

    Parameters
    ----------
    n_components : int, float or None
        Number of components, or the fraction of the variance (4.6) to keep, or None for all.
    solver : {"auto", "snapshots", "covariance"}
        Method of snapshots on the f x f Gram matrix, or the 3n x 3n covariance matrix.
    mass : None, "first", "median", int or array (n,)
        Mass weighting (4.10): the frame whose barycentric mass matrix is used ("median": the
        frame with the median total triangle area), or vertex masses; None for no weighting.
    center : {"centroid", "mass", "none"}
        Per-frame centring by the mean (4.22) or the centre of mass (4.23).
    subtract_mean : bool
        Also subtract the mean (centred) frame; by default the first component carries it.
    align : {"none", "rigid"}
        "rigid": align every frame to the first one (Kabsch, a proper rotation and a translation,
        mass-weighted with mass weighting) before fitting; the motions are kept in
        ``rotations_``/``translations_`` and put back by ``inverse_transform(..., motions=...)``
        (see :class:`qcore.rigid.RigidAlignment`).

    Attributes
    ----------
    components_ : ndarray (K, n, 3)
        Orthonormal (M-orthonormal with mass weighting) components.
    eigenvalues_ : ndarray (K,)
        Eigenvalues λ of the Gram matrix, descending (λ = σ², 4.5).
    explained_variance_ratio_ : ndarray (K,)
        λ_i / Σ λ, the quantity of (4.6) per component.
    weights_ : ndarray (frames, K)
        Weights of the training frames.
    centroids_ : ndarray (frames, 3), masses_ : ndarray (n,) or None, mean_ : ndarray or None.
    """

    floats_per_vertex = 3

    def _max_rank(self, f, n):
        return min(f, 3 * n)

    @staticmethod
    def _gram_bytes(f):
        # G, the eigensolver's copy and workspace
        return 3 * f * f * 8

    @staticmethod
    def _covariance_bytes(n):
        # the 3n x 3n covariance, the eigensolver's copy and its workspace
        return 3 * (3 * n) ** 2 * 8

    def _covariance_size(self, n):
        return 3 * n

    def _gram(self, blocks, f, sqrt_m):
        """The Gram matrix ``Y^T M Y`` (f x f), accumulated over vertex blocks."""
        G = np.zeros((f, f), order="F")
        for sl, block in blocks:
            if sqrt_m is not None:
                block = block * sqrt_m[sl, None]
            _add_outer(G, block.reshape(f, -1))
        return _symmetric(G)

    @staticmethod
    def _solve_form(gram):
        """The matrix the snapshot solver diagonalizes from the Gram matrix :meth:`_gram` made."""
        return gram

    def _covariance(self, blocks, sqrt_m):
        """The covariance ``M^1/2 Y Y^T M^1/2`` (3n x 3n)."""
        parts = [b for _, b in blocks]
        A = np.concatenate(parts, axis=1).reshape(parts[0].shape[0], -1)
        if sqrt_m is not None:
            A = A * np.repeat(sqrt_m, 3)[None, :]
        return A.T @ A

    @staticmethod
    def _trace(G):
        return float(np.trace(G))

    @staticmethod
    def _eig(G, k, start=None):  # LAPACK: no use for a start
        N = G.shape[0]
        if N <= FULL_SOLVE_SIZE:
            lam, V = scipy.linalg.eigh(G, driver="evd", check_finite=False)
            return lam[::-1][:k], V[:, ::-1][:, :k]
        lam, V = scipy.linalg.eigh(G, subset_by_index=[N - k, N - 1], check_finite=False)
        return lam[::-1], V[:, ::-1]

    @staticmethod
    def _eigvals(G):
        return scipy.linalg.eigvalsh(G, check_finite=False)[::-1]

    @staticmethod
    def _lift_coefficients(G, V, lam):
        """C with U = Y C: V Λ^-1/2 of (4.9)/(4.15), times R^-1 from C^T G C = R^T R when rounding
        left U^T M U = C^T G C visibly off I (it drifts as eps λ_1 / λ_k): f x K work, no data pass."""
        C = V / np.sqrt(lam)
        S = C.T @ G @ C
        if np.abs(S - np.eye(len(S))).max() > 1e-12:
            C = scipy.linalg.solve_triangular(scipy.linalg.cholesky(S), C.T, trans="T").T
        return C

    @staticmethod
    def _basis_gram(U, sqrt_m):
        """U^T M U for components (K, n, 3): one SYRK."""
        flat = U.reshape(U.shape[0], -1)
        if sqrt_m is not None:
            flat = flat * np.repeat(sqrt_m, 3)[None, :]
        return flat @ flat.T

    @staticmethod
    def _off_identity(S) -> float:
        return float(np.abs(S - np.eye(len(S))).max())

    @staticmethod
    def _cholesky_qr(U, weights, S):
        """U' = U R^-1 with S = U^T M U = R^T R (M-orthonormal again, the same span), and the
        projection weights on it, U'^T M Y = R^-T (U^T M Y): W R^-1 in the frames x K layout."""
        R = scipy.linalg.cholesky(S, lower=False)
        flat = scipy.linalg.solve_triangular(R, U.reshape(U.shape[0], -1), trans="T")
        return flat.reshape(U.shape), scipy.linalg.solve_triangular(R, weights.T, trans="T").T

    def _lift(self, blocks, n, C):
        """Components ``U = Y C`` (4.9)/(4.15), block by block."""
        K = C.shape[1]
        U = np.empty((K, n, 3))
        for sl, block in blocks:
            U[:, sl] = (C.T @ block.reshape(block.shape[0], -1)).reshape(K, -1, 3)
        return U

    @staticmethod
    def _snapshot_weights(G, C):
        # W = U^T M Y = C^T (Y^T M Y) = C^T G, stored frames x K
        return G @ C

    def _unweight(self, V, sqrt_m):
        U = V.T.reshape(V.shape[1], -1, 3)
        return U if sqrt_m is None else U / sqrt_m[None, :, None]

    def _store_components(self, U):
        self.components_ = U

    @staticmethod
    def _canonical(U):
        """Sign convention: the largest-magnitude entry of every component is positive."""
        flat = U.reshape(U.shape[0], -1)
        signs = np.sign(flat[np.arange(len(flat)), np.abs(flat).argmax(axis=1)])
        signs[signs == 0] = 1.0
        U *= signs[:, None, None]
        return U, signs

    @staticmethod
    def _apply_phase_to_weights(W, signs):
        return W * signs[None, :]

    def _project(self, blocks, f):
        """Weights ``W = U^T M Y`` (4.19), frames x K."""
        W = np.zeros((f, self.n_components_))
        m = self.masses_
        for sl, block in blocks:
            W += projection.real_weights(block, self.components_[:, sl], None if m is None else m[sl])
        return W

    def _check_weights(self, weights):
        w = np.asarray(weights, dtype=float)
        if w.ndim != 2 or w.shape[1] != self.n_components_:
            raise ValueError(f"PCA weights must have shape (frames, {self.n_components_}), got {w.shape}")
        return w

    def _component_term(self, j, w):
        return w[:, j, None, None] * self.components_[j][None]

    def _reconstruct(self, w):
        return projection.real_frames(w, self.components_)

    def projector(self) -> np.ndarray:
        self._check_fitted()
        U = self.components_.reshape(self.n_components_, -1).T
        P = U @ U.T
        return P if self.masses_ is None else P * np.repeat(self.masses_, 3)[None, :]


class QPCA(_ShapePCA):
    """Quaternion PCA of a mesh sequence (thesis chapter 4): one pure quaternion per vertex.

    Parameters are those of :class:`PCA`.  ``fit`` also accepts general quaternion frames of
    shape (frames, n, 4) as (w, x, y, z), e.g. frames right-multiplied by unit quaternions.

    Attributes
    ----------
    components_ : ndarray (K, n, 4)
        Orthonormal (M-orthonormal) quaternion components as (w, x, y, z); see :attr:`basis`.
    eigenvalues_ : ndarray (K,)
        Real eigenvalues of the quaternion Gram matrix ``Y* M Y`` (4.7, 4.13), descending.
    explained_variance_ratio_ : ndarray (K,)
    weights_ : ndarray (frames, K, 4)
        Quaternion weights ``w_ji`` of the training frames as (w, x, y, z): ``y_i = Σ_j u_j w_ji``.
    """

    floats_per_vertex = 4

    def _check_data(self, vertices):
        return pre.check_vertices(vertices, last_axis=(3, 4))

    def _max_rank(self, f, n):
        return min(f, n)

    @staticmethod
    def _gram_bytes(f):
        # the 3f x 3f coordinate Gram (72 f²), the quaternion Gram (32 f²), its 2f x 2f complex
        # adjoint (64 f²) and the eigensolver's copy of it
        return (72 + 32 + 64 + 64) * f * f

    @staticmethod
    def _covariance_bytes(n):
        # the n x n quaternion covariance (32 n²), its 2n x 2n complex adjoint and the eigensolver's copy
        return (32 + 64 + 64) * n * n

    def _covariance_size(self, n):
        return n

    @property
    def basis(self) -> QArray:
        """The components as an (n, K) quaternion matrix U."""
        self._check_fitted()
        return self.basis_

    @property
    def components_(self) -> np.ndarray:
        """The components as a (K, n, 4) real array (w, x, y, z)."""
        self._check_fitted()
        return self.basis_.T.to_array()

    def _store_components(self, U: QArray):
        self.basis_ = U

    @staticmethod
    def _centred_block(v, c, mean, sl) -> np.ndarray:
        """Coordinate-major centred block (d, frames, b): one (frames x b) matrix per part."""
        block = np.subtract(v[:, sl].transpose(2, 0, 1), c.T[:, :, None], order="C", dtype=float)
        if mean is not None:
            block -= mean[sl].T[:, None, :]
        return block

    _as_quaternions = staticmethod(projection.pure_quaternions)

    def _gram(self, blocks, f, sqrt_m):
        """The Gram matrix of the frames over vertex blocks: for pure frames the real 3f x 3f
        *coordinate* Gram ``C[(d, a), (e, b)] = Σ_v m_v y_vad y_vbe`` (index d f + a for coordinate
        d of frame a), from which :func:`quaternion_gram` gives ``Y* M Y`` (4.7, 4.13) and the
        cross-validation also the real parts that a reconstruction drops; for general (w, x, y, z)
        frames the quaternion Gram matrix itself."""
        C = None
        G = None
        for sl, block in blocks:
            if sqrt_m is not None:
                block = block * sqrt_m[sl]
            if block.shape[0] == 4:
                Y = self._as_quaternions(block)
                G = Y.H @ Y if G is None else G + Y.H @ Y
                continue
            if C is None:
                C = np.zeros((3 * f, 3 * f), order="F")
            _add_outer(C, block.reshape(3 * f, -1))
        return _symmetric(C) if C is not None else G

    @staticmethod
    def _solve_form(gram) -> QArray:
        """The quaternion Gram matrix ``Y* M Y`` the snapshot solver diagonalizes."""
        return gram if isinstance(gram, QArray) else quaternion_gram(gram)

    def _covariance(self, blocks, sqrt_m):
        """The quaternion covariance ``M^1/2 Y Y* M^1/2`` (n x n, 4.2 and 4.11)."""
        Y = self._as_quaternions(np.concatenate([b for _, b in blocks], axis=2))
        if sqrt_m is not None:
            Y = Y * sqrt_m[:, None]
        return Y @ Y.H

    @staticmethod
    def _trace(G):
        return float(np.trace(G.z1).real)

    @staticmethod
    def _eig(G, k, start=None):
        return qeigh(G, k, check=False, start=start)

    @staticmethod
    def _eigvals(G):
        return qeigvalsh(G, check=False)

    @staticmethod
    def _lift_coefficients(G, V, lam):
        """C with U = Y C: V Λ^-1/2 of (4.9)/(4.15), times R^-1 from C* G C = R* R (quaternion
        Cholesky) when rounding left U* M U = C* G C visibly off I: f x K work, no data pass."""
        C = V / np.sqrt(lam)
        S = C.H @ G @ C
        if off_identity(S) > 1e-12:
            C = qsolve_triangular(qcholesky(S, check_hermitian=False), C.H, trans="C").H
        return C

    @staticmethod
    def _basis_gram(U: QArray, sqrt_m) -> QArray:
        """U* M U for the (n, K) basis from three BLAS calls on its complex pair (no copies unweighted):
        (U* U)_1 = z1^H z1 + conj(z2^H z2), (U* U)_2 = z1^H z2 - (z1^H z2)^T."""
        z1, z2 = (U.z1, U.z2) if sqrt_m is None else (U.z1 * sqrt_m[:, None], U.z2 * sqrt_m[:, None])

        def herk(z):  # z^H z from the (K, n) Fortran view z.T: herk gives z.T conj(z.T)^T = conj(z^H z)
            c = blas.zherk(1.0, z.T, trans=0)
            c = np.triu(c) + np.triu(c, 1).conj().T
            return c.conj()

        c12 = blas.zgemm(1.0, z1.T, z2.T, trans_b=2).conj()  # z1^H z2
        return QArray(herk(z1) + herk(z2).conj(), c12 - c12.T)

    @staticmethod
    def _off_identity(S: QArray) -> float:
        return off_identity(S)

    @staticmethod
    def _cholesky_qr(U: QArray, weights: QArray, S: QArray):
        """U' = U R^-1 with S = U* M U = R* R (quaternion Cholesky; M-orthonormal again, the same
        span), and the projection weights on it, U'* M Y = R^-* (U* M Y), stored frames x K."""
        R = qcholesky(S, check_hermitian=False)
        return qsolve_triangular(R, U.H, trans="C").H, qsolve_triangular(R, weights.T, trans="C").T

    def _lift(self, blocks, n, Vs) -> QArray:
        """Basis ``U = Y C`` of (4.9)/(4.15), block by block, as real GEMMs."""
        K = Vs.shape[1]
        U = QArray(np.empty((n, K), complex), np.empty((n, K), complex))
        Vr = np.concatenate([Vs.w, Vs.x, Vs.y, Vs.z], axis=1)  # (f, 4K)
        for sl, block in blocks:
            if block.shape[0] == 4:
                U[sl] = self._as_quaternions(block) @ Vs
                continue
            # coordinate x, y, z of the frames times part (w, x, y, z) of V: three (b, 4, K) products
            X, Y, Z = ((block[d].T @ Vr).reshape(-1, 4, K) for d in range(3))
            # (x i + y j + z k) q for q = (a, b, c, d): i q = (-b, a, -d, c), j q = (-c, d, a, -b), k q = (-d, -c, b, a)
            U.z1[sl] = (-X[:, 1] - Y[:, 2] - Z[:, 3]) + 1j * (X[:, 0] + Y[:, 3] - Z[:, 2])
            U.z2[sl] = (-X[:, 3] + Y[:, 0] + Z[:, 1]) + 1j * (X[:, 2] - Y[:, 1] + Z[:, 0])
        return U

    @staticmethod
    def _snapshot_weights(G, C):
        # W = U* M Y = C* (Y* M Y) = C* G (K x frames), stored frames x K
        return (C.H @ G).T

    def _unweight(self, V, sqrt_m) -> QArray:
        return V if sqrt_m is None else V / sqrt_m[:, None]

    @staticmethod
    def _canonical(U: QArray, rows: int = 65536):
        """Phase convention: right-multiply each component by the unit quaternion that makes its
        largest-modulus entry real and positive (u -> u q leaves the subspace unchanged, 4.25).

        Works in place over blocks of rows, so no temporary as large as the basis is made.
        """
        n, K = U.shape
        best = np.full(K, -1.0)
        pivot = QArray(np.zeros(K, complex), np.zeros(K, complex))
        for start in range(0, n, rows):
            part = U[start : start + rows]
            mod2 = part.norm2()
            p = mod2.argmax(axis=0)
            cols = np.arange(K)
            better = mod2[p, cols] > best
            best[better] = mod2[p, cols][better]
            pivot[better] = part[p[better], cols[better]]
        q = pivot.conj() / np.maximum(np.sqrt(best), np.finfo(float).tiny)
        for start in range(0, n, rows):
            sl = slice(start, start + rows)
            U[sl] = U[sl] * q[None, :]
        return U, q

    @staticmethod
    def _apply_phase_to_weights(W: QArray, q):
        # y = Σ u_j w_j = Σ (u_j q_j)(conj(q_j) w_j): weights are left-multiplied by conj(q_j)
        return (q.conj()[None, :] * W).to_array()

    def _project(self, blocks, f):
        """Quaternion weights ``W = U* M Y`` (4.17, 4.19), as a (frames, K, 4) array."""
        K = self.n_components_
        W = QArray(np.zeros((K, f), complex), np.zeros((K, f), complex))
        m = self.masses_
        for sl, block in blocks:
            W = W + projection.quaternion_weights(block, self.basis_[sl], None if m is None else m[sl])
        return W.T.to_array()

    def _check_weights(self, weights):
        if isinstance(weights, QArray):
            weights = weights.to_array()
        w = np.asarray(weights, dtype=float)
        if w.ndim != 3 or w.shape[1:] != (self.n_components_, 4):
            raise ValueError(f"QPCA weights must have shape (frames, {self.n_components_}, 4), got {w.shape}")
        return w

    def _component_term(self, j, w):
        u = self.basis_[:, j]  # (n,)
        p = u[None, :] * QArray.from_array(w[:, j])[:, None]  # u_j w_ji, (frames, n)
        return np.stack([p.z1.imag, p.z2.real, p.z2.imag], axis=-1)

    def _reconstruct(self, w):
        return projection.quaternion_frames(w, self.basis)

    def projector(self) -> QArray:
        self._check_fitted()
        U = self.basis
        P = U @ U.H
        return P if self.masses_ is None else P * self.masses_[None, :]


def _add_outer(C: np.ndarray, A: np.ndarray) -> None:
    """``C += A Aᵀ`` on C's upper triangle, in place (BLAS syrk: half the products of a GEMM and no
    temporary the size of C).  C is Fortran-ordered; A C-ordered, so that Aᵀ is passed as is."""
    A = np.ascontiguousarray(A, dtype=float)
    out = blas.dsyrk(1.0, A.T, beta=1.0, c=C, trans=1, lower=0, overwrite_c=1)
    if out is not C:  # pragma: no cover - the wrapper copies only a C it cannot write
        C[...] = out


def _symmetric(C: np.ndarray) -> np.ndarray:
    """The symmetric matrix whose upper triangle C holds and whose strict lower triangle is zero
    (what :func:`_add_outer` accumulated into zeros), in place."""
    C += np.triu(C, 1).T
    return C


def quaternion_gram_block(C4: np.ndarray) -> QArray:
    """The block ``Y_a* M Y_b`` of (4.7, 4.13) for pure quaternion frames a and b from their
    coordinate Gram block ``C4`` (3, a, 3, b) (see :meth:`QPCA._gram`): for pure ``p, q``,
    ``conj(p) q = p . q - p x q``, so ``G_ab = Σ_v m_v (y_va . y_vb - y_va x y_vb)``."""
    X, Y, Z = 0, 1, 2
    S = C4[0, :, 0] + C4[1, :, 1] + C4[2, :, 2]
    gx = C4[Z, :, Y] - C4[Y, :, Z]
    gy = C4[X, :, Z] - C4[Z, :, X]
    gz = C4[Y, :, X] - C4[X, :, Y]
    return QArray(S + 1j * gx, gy + 1j * gz)


def quaternion_gram(C: np.ndarray) -> QArray:
    """``Y* M Y`` of pure quaternion frames from their 3f x 3f coordinate Gram matrix."""
    f = C.shape[0] // 3
    return quaternion_gram_block(C.reshape(3, f, 3, f))
