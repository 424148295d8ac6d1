"""What :class:`qcore.pca.PCA` and :class:`qcore.pca.QPCA` share (thesis chapter 4): parameters,
the centred frames as vertex blocks, the number of components kept (4.6), the solver choice and
its memory, the fit by snapshots (4.7-4.9, 4.13-4.15) or covariance (4.2, 4.11, 4.12), and
projection and reconstruction through :mod:`qcore.projection` (4.17-4.19).  Each subclass
supplies its algebra: real 3n-vectors or pure quaternion n-vectors.
"""

from __future__ import annotations

import numbers
import warnings

import numpy as np

from . import preprocessing as pre
from .params import Param
from .quaternion import QArray
from .rigid import ALIGN, RigidAlignment
from .memory import check_memory, human_bytes, memory_budget
from .threads import fit_threads

__all__ = ["SOLVERS", "_ShapePCA"]

SOLVERS = ("auto", "snapshots", "covariance")


class _Blocks:
    """Centred data as vertex blocks, made on demand; a single block is made once and reused."""

    def __init__(self, make, slices):
        self._make, self._slices = make, slices
        self._cached = [(slices[0], make(slices[0]))] if len(slices) == 1 else None

    def __iter__(self):
        if self._cached is not None:
            return iter(self._cached)
        return ((sl, self._make(sl)) for sl in self._slices)


class _ShapePCA(RigidAlignment):
    """Shared machinery of :class:`PCA` and :class:`QPCA`; see their docstrings."""

    #: memory in floats of one component per vertex (3 for PCA, 4 for QPCA)
    floats_per_vertex: int = 3
    #: eigenvalues below rtol * f * eps * λ_1 are at the Gram matrix's rounding level: numerically zero
    _rank_rtol = 100.0

    _parameters = (
        Param("n_components", "int", None, "the number of components K, or the fewest explaining this variance "
              "fraction (4.6); None: as many as the rank allows", low=1, none=True, role="size",
              accept=lambda v: pre.is_energy_fraction(v), what="None, a count >= 1 or an energy fraction in (0, 1]"),
        Param("solver", "choice", "auto", "eigen solver: the f x f Gram matrix (snapshots, 4.7/4.13), the covariance "
              "(4.2/4.11), or the smaller (auto)", choices=SOLVERS),
        Param("mass", "int", None, "mass weighting (4.10): the mass matrix of the frame 'median' (median area), "
              "'first' or a frame index, or (n,) masses; None: none", choices=pre.MASS_SAMPLES, none=True, role="top",
              accept=lambda v: np.ndim(v) == 1, what="None, 'first', 'median', a frame index or an (n,) array"),
        Param("center", "choice", "centroid", "per-frame centring (4.21-4.23)", choices=pre.CENTERS, role="top"),
        Param("subtract_mean", "bool", False, "also subtract the mean frame (default: the first component carries it)"),
        ALIGN,
    )

    def __init__(self, n_components=None, *, solver="auto", mass=None, center="centroid", subtract_mean=False,
                 align="none"):
        self.n_components = n_components
        self.solver = solver
        self.mass = mass
        self.center = center
        self.subtract_mean = subtract_mean
        self.align = align

    def _prepare(self, vertices, faces, store=True):
        """Validate, compute masses, align (``align="rigid"``: to the first frame, mass-weighted when
        the fit is), centroids and (optionally) the mean frame of the training data."""
        self._check_params()
        v = self._check_data(vertices)
        masses = pre.vertex_masses(self.mass, v, faces)
        v = self._align_fit(v, v[0], masses, store=store)
        c = pre.centroids(v, self.center, masses)
        mean = None
        if self.subtract_mean:
            mean = np.empty(v.shape[1:])
            for sl in pre.vertex_blocks(v.shape[1], v.shape[0], v.shape[2]):
                mean[sl] = (v[:, sl] - c[:, None, :]).mean(axis=0)
        return v, masses, c, mean

    def _check_data(self, vertices) -> np.ndarray:
        return pre.check_vertices(vertices)

    def _blocks(self, v, c, mean) -> "_Blocks":
        """The centred frames as float64 blocks over vertices, in this estimator's layout."""
        return _Blocks(lambda sl: self._centred_block(v, c, mean, sl), pre.vertex_blocks(v.shape[1], v.shape[0], v.shape[2]))

    @staticmethod
    def _centred_block(v, c, mean, sl) -> np.ndarray:
        """Frames of vertices ``sl`` minus their centroids (and the mean frame): (frames, b, d)."""
        block = v[:, sl] - c[:, None, :]
        if mean is not None:
            block -= mean[sl]
        return block

    # ---------------------------------------------------------------- fitting
    def _kept(self, lam, total, mode, value, rows):
        """Eigenvalues clipped at 0, the number of components the parameters keep (K, or the
        fewest reaching the energy fraction of 4.6) and the numerical rank: eigenvalues below
        ``rtol * rows * eps * λ_1`` are at the Gram matrix's rounding level.  The one rule of the
        fit and of the cross-validation (:mod:`qcore.evaluation`)."""
        lam = np.clip(lam, 0.0, None)
        k = value
        if mode == "energy":
            ratio = np.cumsum(lam) / total if total > 0 else np.ones_like(lam)
            k = int(min(len(lam), np.searchsorted(ratio, value - 1e-12) + 1))
        floor = self._rank_rtol * rows * np.finfo(float).eps * max(lam[0], np.finfo(float).tiny)
        return lam, int(k), int(np.count_nonzero(lam > floor))

    def centred_gram(self, vertices, faces=None):
        """The Gram matrix of the centroid-centred (never mean-subtracted), mass-weighted frames in
        the form :attr:`gram_` holds, and the vertex masses: what the cross-validation of
        :mod:`qcore.evaluation` takes every fold's Gram matrix from (one pass over the vertices)."""
        self._check_params()
        v = self._check_data(vertices)
        masses = pre.vertex_masses(self.mass, v, faces)
        v = self._align_fit(v, v[0], masses, store=False)
        c = pre.centroids(v, self.center, masses)
        sqrt_m = None if masses is None else np.sqrt(masses)
        return self._gram(self._blocks(v, c, None), v.shape[0], sqrt_m), masses

    def check_sizes(self, n_frames: int, n_vertices: int) -> None:
        """Raise the ValueError that :meth:`fit` would raise about K and memory for frames of these
        sizes (for a service to reject a request before the data are loaded)."""
        self._check_params()
        pre.check_n_components(self.n_components, self._max_rank(n_frames, n_vertices))
        solver = self.solver_for(n_frames, n_vertices)
        hint = "use fewer frames or vertices"
        if solver == "covariance":
            hint = (f"solver='snapshots' needs {human_bytes(self.memory_bytes(n_frames, n_vertices, 'snapshots'))} "
                    "(it grows with the frames squared, not the vertices)")
        check_memory(self.memory_bytes(n_frames, n_vertices, solver),
                     f"= '{solver}' on {n_frames} frames x {n_vertices} vertices", "solver", hint)

    def solver_for(self, n_frames: int, n_vertices: int) -> str:
        """The solver a fit of these sizes runs: ``solver``, or for "auto" the smaller problem,
        snapshots whenever the covariance matrix would not fit the memory budget."""
        if self.solver != "auto":
            return self.solver
        if n_frames <= self._covariance_size(n_vertices):
            return "snapshots"
        within = self.memory_bytes(n_frames, n_vertices, "covariance") <= memory_budget()
        return "covariance" if within else "snapshots"

    def memory_bytes(self, n_frames: int, n_vertices: int, solver: str | None = None) -> int:
        """Bytes of the working set of a fit (beyond the input frames), stated before it runs.

        Snapshots: the Gram matrix and its eigensolver's copies, O(f²) (:meth:`_gram_bytes`),
        plus a vertex block and the components; covariance: the (3n)² or quaternion n² matrix
        and its eigensolver's copies, plus the centred frames in one piece."""
        f, n = int(n_frames), int(n_vertices)
        solver = self.solver_for(f, n) if solver in (None, "auto") else solver
        k = self._max_rank(f, n) if not isinstance(self.n_components, numbers.Integral) else int(self.n_components)
        components = 2 * k * n * 8 * self.floats_per_vertex  # the basis and its Cholesky QR copy
        block = 2 * min(f * n * 3 * 8, 2 * pre.BLOCK_BYTES)  # a centred block and its weighted copy
        if solver == "snapshots":
            return self._gram_bytes(f) + block + components + 2 * f * k * 16
        return self._covariance_bytes(n) + 2 * f * n * 3 * 8 + components


    def fit(self, vertices, faces=None, progress=None):
        """Fit the subspace to the frames ``vertices`` (frames, n, 3); ``faces`` for mass weighting.

        ``progress(stage, fraction, iteration)``, if given, is called as the fit advances.
        """
        with fit_threads():
            return self._fit(vertices, faces, progress)

    def _fit(self, vertices, faces, progress):
        if progress is not None:
            progress("fit", 0.0, None)
        v, masses, c, mean = self._prepare(vertices, faces)
        f, n = v.shape[:2]
        max_rank = self._max_rank(f, n)
        mode, value = pre.check_n_components(self.n_components, max_rank)
        self.check_sizes(f, n)  # K and the memory budget, before anything is allocated
        solver = self.solver_for(f, n)
        sqrt_m = None if masses is None else np.sqrt(masses)

        blocks = self._blocks(v, c, mean)
        stored = None
        if solver == "snapshots":
            stored = self._gram(blocks, f, sqrt_m)
            G = self._solve_form(stored)
            total = self._trace(G)
            lam, V = self._eig(G, max_rank if mode == "energy" else value)
        else:
            weights = None
            Gamma = self._covariance(blocks, sqrt_m)
            total = self._trace(Gamma)
            lam, V = self._eig(Gamma, max_rank if mode == "energy" else value)

        lam, k, rank = self._kept(lam, total, mode, value, f)
        # the squared size of what centring removed, in the units of ``total`` (mass-weighted when it is:
        # Σ_t Σ_v m_v |c_t|² and f Σ_v m_v |mean_v|²), so that the test below does not depend on the scale
        m = np.ones(n) if masses is None else np.asarray(masses, dtype=float)
        offsets = float(m.sum()) * float(np.sum(c**2)) + (f * float(m @ np.sum(mean**2, axis=-1)) if mean is not None else 0.0)
        if rank == 0 or total <= 100 * np.finfo(float).eps * (total + offsets):
            raise ValueError("the centred frames do not vary (zero up to rounding): there is nothing to decompose")
        if rank < k:
            warnings.warn(
                f"the data have numerical rank {rank}; keeping {rank} of the {k} requested components",
                RuntimeWarning,
                stacklevel=2,
            )
            k = rank
        lam, V = lam[:k], V[:, :k]

        if solver == "snapshots":
            C = self._lift_coefficients(G, V, lam)
            components = self._lift(blocks, n, C)
            weights = self._snapshot_weights(G, C)
            # rounding in the Gram matrix costs (4.9) orthonormality as eps λ_1 / λ_k: mend it if visible
            S = self._basis_gram(components, sqrt_m)
            if self._off_identity(S) > 1e-11:
                components, weights = self._cholesky_qr(components, weights, S)
        else:
            components = self._unweight(V, sqrt_m)
        components, phase = self._canonical(components)

        self.masses_ = masses
        self.gram_ = stored
        self.centroids_ = c
        self.mean_ = mean
        self.solver_ = solver
        self.n_frames_, self.n_vertices_ = f, n
        self.n_components_ = k
        self.eigenvalues_ = lam
        self.total_variance_ = float(total)
        self.explained_variance_ratio_ = lam / total if total > 0 else np.zeros_like(lam)
        self._store_components(components)
        if weights is not None:
            self.weights_ = self._apply_phase_to_weights(weights, phase)
        else:
            self.weights_ = self._project(blocks, f)
        return self

    def fit_transform(self, vertices, faces=None) -> np.ndarray:
        return self.fit(vertices, faces).weights_

    # ---------------------------------------------------------------- projection
    def frame_centroids(self, vertices) -> np.ndarray:
        """Centroids of new frames by the fitted centering rule (4.22 or 4.23); with align="rigid",
        of the frames aligned to the reference (what :meth:`inverse_transform` adds before the motions)."""
        self._check_fitted()
        v, _ = self._align_new(self._check_frames(vertices))
        return pre.centroids(v, self.center, self.masses_)

    def _check_frames(self, vertices) -> np.ndarray:
        v = self._check_data(vertices)
        if v.shape[1] != self.n_vertices_:
            raise ValueError(f"frames have {v.shape[1]} vertices but the model was fitted on {self.n_vertices_}")
        return v

    def transform(self, vertices) -> np.ndarray:
        """Weights of frames in the subspace, ``W = U* M Y`` (4.17, 4.19), each frame centred first
        (and with align="rigid" first aligned to the reference; :meth:`frame_motions` gives the
        motions that :meth:`inverse_transform` puts back)."""
        self._check_fitted()
        v, _ = self._align_new(self._check_frames(vertices))
        return self._project(self._blocks(v, pre.centroids(v, self.center, self.masses_), self.mean_), v.shape[0])

    def inverse_transform(self, weights, centroids=None, motions=None) -> np.ndarray:
        """Frames (frames, n, 3) from weights, ``Y = U W`` (4.18); real parts dropped for QPCA.

        The result is centred (the fitted mean frame is added back if it was subtracted); pass
        ``centroids`` (frames, 3), e.g. from :meth:`frame_centroids`, to translate the frames back,
        and with align="rigid" ``motions`` = (rotations (frames, 3, 3), translations (frames, 3)),
        :attr:`motions_` for the training frames or :meth:`frame_motions` of new ones, to put each
        frame back in its pose: ``(U W + mean + c) @ R.T + t``.
        """
        self._check_fitted()
        frames = self._reconstruct(self._check_weights(weights))
        if self.mean_ is not None:
            frames = frames + self.mean_[..., -3:]  # the vector part of (w, x, y, z) input
        if centroids is not None:
            c = np.asarray(centroids, dtype=float)
            if c.ndim != 2 or c.shape[0] != len(frames) or c.shape[1] not in (3, 4):
                raise ValueError(f"centroids must have shape ({len(frames)}, 3), got {c.shape}")
            frames = frames + c[:, None, -3:]
        return self._restore(frames, motions)

    def reconstruct(self, vertices, n_components: int | None = None) -> np.ndarray:
        """Project frames on the first ``n_components`` components and map back, in place (with centroids)."""
        self._check_fitted()
        v, motions = self._align_new(self._check_frames(vertices))
        c = pre.centroids(v, self.center, self.masses_)
        w = self._project(self._blocks(v, c, self.mean_), v.shape[0])
        k = self.n_components_ if n_components is None else int(n_components)
        if not 1 <= k <= self.n_components_:
            raise ValueError(f"n_components must be in 1..{self.n_components_}, got {k}")
        w = w.copy()
        w[:, k:] = 0
        return self.inverse_transform(w, c, motions)

    def partial_reconstructions(self, weights):
        """Yield the centred reconstructions with the first 1, 2, ..., K components (4.18).

        Built incrementally, one component term ``u_j w_j`` at a time (real parts dropped for
        QPCA, which is linear), so a whole error curve costs one reconstruction.
        """
        self._check_fitted()
        w = self._check_weights(weights)
        acc = np.zeros((len(w), self.n_vertices_, 3))
        if self.mean_ is not None:
            acc += self.mean_[..., -3:]
        for j in range(self.n_components_):
            acc += self._component_term(j, w)
            yield acc.copy()

    def reconstructions_by_rank(self, vertices):
        """Yield frames (frames, n, 3) projected on the first 1, 2, ..., K components, with their centroids."""
        self._check_fitted()
        v, motions = self._align_new(self._check_frames(vertices))
        c = pre.centroids(v, self.center, self.masses_)
        weights = self._project(self._blocks(v, c, self.mean_), v.shape[0])
        for rec in self.partial_reconstructions(weights):
            yield self._restore(rec + c[:, None, -3:], motions)

    def spectrum(self, vertices=None, faces=None) -> np.ndarray:
        """All eigenvalues (descending) of the Gram or covariance matrix these parameters fit.

        This is the full variance distribution of Figure 6.3, of length min(f, rank bound);
        :meth:`fit` computes only the ones it keeps.  Without ``vertices``: the spectrum of the
        frames the model was fitted on, from the Gram matrix the fit kept (:attr:`gram_`, no pass
        over the data; a ``covariance`` fit keeps none and needs the frames again).
        """
        if vertices is None:
            self._check_fitted()
            if self.gram_ is None:
                raise ValueError("this model was fitted with the covariance solver and kept no Gram matrix; "
                                 "pass the vertices it was fitted on")
            return np.clip(self._eigvals(self._solve_form(self.gram_)), 0.0, None)
        v, masses, c, mean = self._prepare(vertices, faces, store=False)
        f, n = v.shape[:2]
        sqrt_m = None if masses is None else np.sqrt(masses)
        blocks = self._blocks(v, c, mean)
        if f <= self._covariance_size(n):
            return np.clip(self._eigvals(self._solve_form(self._gram(blocks, f, sqrt_m))), 0.0, None)
        return np.clip(self._eigvals(self._covariance(blocks, sqrt_m)), 0.0, None)[:f]

    def projector(self) -> np.ndarray | QArray:
        """The (n x n quaternion or 3n x 3n real) projector ``U U* M`` onto the subspace (4.20)."""
        raise NotImplementedError
