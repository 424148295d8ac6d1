"""What the sparse estimators do around Algorithms 3-6: state, objective, sizes, final weights, projection.

:class:`SparseEstimatorBase` is the part of :class:`~qcore.splocs.SPLOCS` and
:class:`~qcore.splocs.QSPLOCS` that is not the alternating optimization of :mod:`qcore.splocs`:
the memory and size checks a service runs before a fit, the rest shape (5.3) and the
normalization of section 5.6, the recorded objective (``history_``), the final least-squares
weights (5.26) and the projection of new frames (5.24-5.28), and E_sparsity (7.1)/(7.2).
:class:`FitState` is what the phases of one fit share.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import preprocessing as pre
from . import projection
from .memory import check_memory
from .operators import vertex_masses
from .params import InvalidParameterError
from .rigid import RigidAlignment
from .sparse_backend import LaplacianStep, SparseBackend

__all__ = ["FitState", "SparseEstimatorBase", "e_sparsity"]


@dataclass
class FitState:
    """What the phases of one fit share (the weights and components are passed along instead)."""

    Y: np.ndarray  #: the normalized frames (section 5.6), (3n, f) real or (n, 4f) quaternion parts
    yy: float  #: ||Y||^2
    strength: np.ndarray  #: the sparsity strengths λΛ (5.5), (n, K); λ everywhere without support maps
    backend: SparseBackend  #: the arithmetic (:mod:`qcore.sparse_backend`)
    laplacian: LaplacianStep | None = None  #: the Laplacian step (5.18), with a Laplacian term
    progress: Callable | None = None  #: ``progress(stage, fraction, record)``
    total_steps: int = 1  #: the records a fit makes, for the progress fraction
    outer: int = 0  #: the outer iteration being run (0: the initialization)
    ywt: np.ndarray | None = None  #: Y W* at the current weights
    wwt: np.ndarray | None = None  #: W W* at the current weights
    shrink_quadratic: bool = True  #: whether the next shrink gives <X* X, W W*> itself (else the Gram matrix)
    _buffers: dict = field(default_factory=dict, repr=False)

    def buffers(self, like: np.ndarray, *names: str, dtype=np.float64) -> list[np.ndarray]:
        """The fit's ADMM buffers of these names, shaped like ``like``: made on first use, then the
        same memory in every ADMM run of the fit (fresh pages cost a fault each on first touch)."""
        for name in names:
            if name not in self._buffers or self._buffers[name].dtype != dtype:
                self._buffers[name] = np.empty(like.shape, dtype=dtype)
        return [self._buffers[name] for name in names]



class SparseEstimatorBase(RigidAlignment):
    """Sizes, rest shape, normalization, final weights and projection of the sparse estimators."""

    def memory_bytes(self, n_frames: int, n_vertices: int) -> int:
        """Bytes of the working set of a fit (beyond the input frames), stated before it runs: the
        normalized frames and the residual (2 f x n x 3 doubles), the ADMM state of the K
        components -- U, Z, the multipliers, the supports, their single-precision copies and the
        shrink's scratch, about a dozen n x K x d arrays (d = 3 or 4) -- and the Laplacian
        factor, the geodesic fields and the operators, a few hundred bytes per vertex."""
        f, n, K, d = int(n_frames), int(n_vertices), int(self.n_components), self.floats_per_vertex
        return 2 * f * n * 3 * 8 + 12 * n * K * d * 8 + 2 * f * K * d * 8 + 512 * n

    def check_sizes(self, n_frames: int, n_vertices: int) -> None:
        """Raise the InvalidParameterError that :meth:`fit` would raise about K, the rest shape and memory for
        frames of these sizes (for a service to reject a request before the data are loaded)."""
        K, rest = int(self.n_components), self.rest_shape
        if K > n_vertices:
            raise InvalidParameterError("n_components", f"n_components must be at most the number of vertices "
                                                        f"({n_vertices}), got {K}")
        check_memory(self.memory_bytes(n_frames, n_vertices), f"= {K} on {n_frames} frames x {n_vertices} vertices",
                     "n_components", "use fewer components")
        if isinstance(rest, numbers.Integral) and not -n_frames <= rest < n_frames:
            raise InvalidParameterError("rest_shape", f"rest_shape frame index {rest} is outside "
                                                      f"{-n_frames}..{n_frames - 1} ({n_frames} frames)")
        if not isinstance(rest, (str, numbers.Integral)) and np.shape(rest) != (n_vertices, 3):
            raise InvalidParameterError("rest_shape", f"rest_shape positions have shape {np.shape(rest)}, the frames "
                                                      f"({n_vertices}, 3)")

    def _rest(self, v: np.ndarray) -> np.ndarray:
        """The rest shape (n, 3) that the frames ``v`` are taken relative to (5.3); sizes checked
        by :meth:`check_sizes`."""
        if isinstance(self.rest_shape, str):
            return v[0].astype(float) if self.rest_shape == "first" else v.mean(axis=0, dtype=float)
        if isinstance(self.rest_shape, numbers.Integral):
            return v[self.rest_shape].astype(float)
        return np.array(self.rest_shape, dtype=float)

    def with_rest_shape_of(self, vertices):
        """A copy of this estimator whose rest shape is the positions a fit on ``vertices`` subtracts.

        For fitting subsets of a sequence (the folds of cross-validation,
        :func:`~qcore.evaluation.error_curves`) against the sequence's rest shape: "first" and a
        frame index name a frame of the whole sequence, which a subset may not hold, or hold at
        another position.  "mean" stays as it is: a statistic of the frames each fit sees.
        """
        params = self.get_params()
        if not (isinstance(self.rest_shape, str) and self.rest_shape == "mean"):
            v = pre.check_vertices(vertices)
            self._check_params()
            self.check_sizes(*v.shape[:2])
            params["rest_shape"] = self._rest(v)
        return type(self)(**params)

    def _aligned_training(self, vertices):
        """align="rigid": the frames aligned (Kabsch) to the rest shape -- to the first frame when
        the rest shape is "mean", which is then the mean of the aligned frames; align="none": the
        frames as given."""
        self._check_params()
        if self.align == "none":
            return self._align_fit(vertices, None)
        v = pre.check_vertices(vertices)
        self.check_sizes(*v.shape[:2])
        mean = isinstance(self.rest_shape, str) and self.rest_shape == "mean"
        return self._align_fit(v, v[0] if mean else self._rest(v))


    def _normalized(self, v: np.ndarray, rest: np.ndarray):
        """The frames as the optimization sees them (section 5.6): ``(Y, box, offset, std, rest_scaled)``,
        the displacements from the rest shape (5.3) scaled by the box factor and divided by their
        standard deviation, and the rest shape in the box's units."""
        # the box of section 5.6 holds every frame centred on itself: its extent, not its path, sets the scale
        lo, hi = v.min(axis=1).astype(float), v.max(axis=1).astype(float)  # (frames, 3)
        extent = float((hi - lo).max())
        offset = (rest.min(axis=0) + rest.max(axis=0)) / 2 if self.scale_to_box else np.zeros(3)
        box = 1.0 / extent if (self.scale_to_box and extent > 0) else 1.0
        disp = (v - rest[None]) * box
        std = float(disp.std()) if self.normalize else 1.0
        std = std if std > 0 else 1.0
        disp /= std
        return self._algebra.data(disp), box, offset, std, (rest - offset) * box

    # ------------------------------------------------------------------ the recorded objective
    def _terms(self, X, W, state, sums=None, products=None, laplacian=None) -> dict:
        """Data, sparsity and Laplacian terms of the objective at components X and weights W.

        The data term ||Y - X W||^2 = ||Y||^2 - 2 <X, Y W*> + <X* X, W W*> uses the products
        Y W* and W W* made once per weight update.  ``sums`` are the
        :class:`~qcore.sparse_backend.ShrinkSums` of the shrink that made X (its quadratic sum is
        None when it was left to the Gram matrix: too few zero groups).
        ``products`` are ``(X* X, X* Y)`` when the weight update made them, and then
        ``<X, Y W*> = <X* Y, W>`` needs no big product either.  ``laplacian`` is the Laplacian
        term when it is known already: a weight update leaves X, and so its Laplacian energy, as
        the last record had them.
        """
        A = self._algebra
        if sums is not None:
            quadratic, cross, sparsity = sums.quadratic, sums.cross, sums.weighted_norms * float(self.rho)
            if quadratic is None:
                quadratic = A.inner(A.gram(X), state.wwt)
        else:
            if products is not None:
                quadratic, cross = A.inner(products[0], state.wwt), A.inner(products[1], W)
            else:
                quadratic, cross = A.inner(A.gram(X), state.wwt), A.inner(X, state.ywt)
            sparsity = float(np.vdot(state.strength, A.norms(X)))
        data = state.yy - 2.0 * cross + quadratic
        if laplacian is None:
            laplacian = state.laplacian.energy(A.columns(X)) if state.laplacian is not None else 0.0
        return {"data": max(float(data), 0.0), "sparsity": sparsity, "laplacian": laplacian}


    def _objective(self, X, W, state, new_weights: bool, sums=None, products=None, laplacian=None) -> dict:
        """The terms of :meth:`_terms` and their ``total`` at (X, W); ``new_weights``: W is not the
        last record's, so the products Y W* and W W* the data term needs are made first."""
        A = self._algebra
        if new_weights:
            right = A.rmul_matrix(A.adj(W))  # Y W* = Y @ right
            state.ywt = state.backend.row_product(state.Y, right, np.empty((state.Y.shape[0], right.shape[1])))
            state.wwt = W @ A.adj(W)
        t = self._terms(X, W, state, sums, products, laplacian)
        t["total"] = t["data"] + t["sparsity"] + t["laplacian"]
        return t


    def _record(self, phase: str, X, W, state, sums=None, products=None, laplacian=None, terms=None):
        """Append the objective at (X, W) to ``history_`` and report progress (``sums``,
        ``products`` and ``laplacian`` as for :meth:`_terms`; ``terms``: the :meth:`_objective`
        at (X, W) when it is known already)."""
        t = terms if terms is not None else self._objective(X, W, state, phase != "admm", sums, products, laplacian)
        if not np.isfinite(t["total"]):
            raise ValueError(f"the objective is {t['total']} at record {len(self.history_)} ({phase}): the data or "
                             f"the parameters (sparsity = {self.sparsity!r}, rho = {self.rho!r}, laplacian = "
                             f"{self.laplacian!r}) are beyond what the iterations' arithmetic can represent")
        t["iteration"] = len(self.history_)
        t["outer"] = state.outer
        t["phase"] = phase
        self.history_.append(t)
        if state.progress is not None:
            state.progress("optimize", min(1.0, len(self.history_) / max(1, state.total_steps)), t["iteration"])


    # ------------------------------------------------------------------ final weights
    def _final_step(self, Y, U, W, state):
        """The returned components and weights: of two final weight steps on the last components,
        the one with the lower objective, which is never above the last record's.

        (U, W) are the last ADMM iterate's components and the block-coordinate weights (5.2)
        they were fitted with (after ``n_iter = 0``, the initialization's); the last record is
        their objective -- (5.1) with (5.4) and (5.5), (5.6) with (5.7), (5.12), (5.20).  The
        two steps:

        * least squares (5.26), each row's peak moved into its component so that max|w_k| = 1
          (5.2) (:meth:`_final_weights`): the best fit U allows, but it minimizes only the data
          term, and moving the peaks rescales the components' sparsity and Laplacian terms.
          Where the regularization has shrunk the components, least squares wants weights above
          1 and the regularizers grow by more than the data term falls (the Laplacian variants
          on every data set tried); with more components than the frames can tell apart (K > f,
          or nearly collinear components) it puts large weights of opposite signs on them, and
          the objective grows by orders of magnitude;
        * the weights under the constraint, relaxed to max|w_k| <= 1, for the fixed U
          (:meth:`_bounded_weights`), each row's peak then moved into its component.  Starting
          from W, which is feasible, it cannot raise the data term, and a peak p <= 1 moved into
          a component scales its sparsity term by p and its Laplacian term by p^2, so its
          objective is at most the last record's (up to rounding).

        So the final record never exceeds the last ADMM iterate's objective, and ``weights_`` is
        least squares whenever least squares does not raise the objective (:meth:`transform` is
        least squares (5.26) either way)."""
        last = self.history_[-1]
        U_ls, W_ls = self._final_weights(Y, U)
        least_squares = self._objective(U_ls, W_ls, state, new_weights=True)
        if least_squares["total"] <= last["total"]:
            self._record("final", U_ls, W_ls, state, terms=least_squares)
            return U_ls, W_ls
        U, W = self._bounded_weights(Y, U, W)
        self._record("final", U, W, state)
        return U, W

    def _bounded_weights(self, Y, U, W, sweeps: int = 10):
        """``argmin ||Y - U W||^2`` over W with every |w_kt| <= 1 (the constraint (5.2) relaxed to
        a bound), by ``sweeps`` block-coordinate sweeps over the rows from the feasible ``W``
        (each row's minimizer given the others, clipped to the bound: exact for a row, whose
        terms are separate per frame; with ``nonnegative_weights`` to [0, 1]); then each row's
        peak moved into its component, so that max|w_k| = 1 (5.2).  Each row step lowers the
        data term or leaves it."""
        A = self._algebra
        W = W.copy()
        G = A.gram(U)
        P = A.gram(U, Y)
        diag = A.diagonal(G)
        scale = max(float(diag.max(initial=0.0)), np.finfo(float).tiny)
        for _ in range(sweeps):
            for k in range(W.shape[0]):
                gkk = float(diag[k])
                if gkk <= 1e-12 * scale:
                    continue
                w = (P[k : k + 1] - G[k : k + 1] @ W + W[k : k + 1] * gkk) / gkk
                if self.nonnegative_weights:
                    w = np.maximum(w, 0.0)
                W[k : k + 1] = w * (1.0 / np.maximum(A.modulus(w), 1.0))
        peak = A.modulus(W).max(axis=1)
        peak[peak <= 0] = 1.0
        return A.scale_columns(U, peak), W * (1.0 / peak)[:, None]

    def _final_weights(self, Y, U):
        """Least-squares weights (5.26) for the final components, each row scaled to max|w_k| = 1
        (5.2) with the scale moved into its component, so U W is the best fit U allows (with
        ``nonnegative_weights``, the best with W >= 0: non-negative least squares per frame)."""
        A = self._algebra
        if self.nonnegative_weights:
            W = nonnegative_least_squares(A.gram(U), A.gram(U, Y))
        else:
            W = A.pinvh(A.gram(U)) @ A.gram(U, Y)
        peak = A.modulus(W).max(axis=1)
        peak[peak <= 0] = 1.0
        return A.scale_columns(U, peak), W * (1.0 / peak)[:, None]

    def _energy_order(self, U, W) -> np.ndarray:
        """Components sorted by the squared norm of their contribution, ||u_k||^2 ||w_k||^2."""
        A = self._algebra
        energy = (A.norms(U) ** 2).sum(axis=0) * (A.modulus(W) ** 2).sum(axis=1)
        return np.argsort(-energy, kind="stable")


    # ------------------------------------------------------------------ projection
    def _check_frames(self, vertices) -> np.ndarray:
        v = pre.check_vertices(vertices)
        if v.shape[1] != self.n_vertices_:
            raise ValueError(f"frames have {v.shape[1]} vertices but the model was fitted on {self.n_vertices_}")
        return v

    def _least_squares(self, v, k=None):
        """Weights (K, f) of (5.26) for the first k components: W = (U* U)^+ U* (Y - rest)."""
        A = self._algebra
        U = self._U if k is None else A.take_columns(self._U, np.arange(k))
        Y = A.data(v - self.rest_shape_[None])
        return projection.sparse_weights(A, U, Y), U

    def transform(self, vertices) -> np.ndarray:
        """Least-squares weights of frames (5.24-5.26): (frames, K) or (frames, K, 4); with
        align="rigid" of the frames aligned to the reference (their motions: :meth:`frame_motions`)."""
        self._check_fitted()
        W, _ = self._least_squares(self._align_new(self._check_frames(vertices))[0])
        return self._algebra.weights_array(W)

    def inverse_transform(self, weights, motions=None) -> np.ndarray:
        """Frames ``rest + U W`` (5.27, 5.28), real parts dropped for quaternions: (frames, n, 3);
        with align="rigid", ``motions`` = (rotations (frames, 3, 3), translations (frames, 3)) --
        :attr:`motions_` of the training frames, :meth:`frame_motions` of new ones -- puts each
        frame back in its pose, ``(rest + U W) @ R.T + t``."""
        self._check_fitted()
        A = self._algebra
        W = A.from_weights_array(weights, self.n_components_)
        return self._restore(projection.sparse_frames(A, self._U, W, self.rest_shape_), motions)

    def reconstructions_by_rank(self, vertices):
        """Yield the least-squares reconstructions of frames with the first 1, 2, ..., K components."""
        self._check_fitted()
        v, motions = self._align_new(self._check_frames(vertices))
        A = self._algebra
        for k in range(1, self.n_components_ + 1):
            W, U = self._least_squares(v, k)
            yield self._restore(projection.sparse_frames(A, U, W, self.rest_shape_), motions)

    def squared_errors_by_rank(self, vertices) -> np.ndarray:
        """Σ_i ||y_i - y_i^proj||^2 for the first 1..K components, from K x K matrices only.

        With G = U* U and P = U* Y, the least-squares residual of the first k components is
        ||Y||^2 - Re tr(P_k* G_k^+ P_k); for quaternions the dropped real part (section 5.5) is
        subtracted too, ||Re(U_k W_k)||^2 = tr(W_k^T S C S W_k) with C the real cross-Gram of U's
        parts and S = diag(1, -1, -1, -1).  O(K^2 f) per k instead of a reconstruction each.
        """
        self._check_fitted()
        v, _ = self._align_new(self._check_frames(vertices))  # a rigid motion leaves the errors as they are
        A = self._algebra
        Y = A.data(v - self.rest_shape_[None])
        G, P = A.gram(self._U), A.gram(self._U, Y)
        yy = A.inner(Y, Y)
        K = self.n_components_
        out = np.empty(K)
        if A.quaternion:
            C = (self._U.T @ self._U).reshape(4, K, 4, K)  # C[p, k, q, l] = U_p[:, k] . U_q[:, l]
            sign = np.array([1.0, -1.0, -1.0, -1.0])
        for k in range(1, K + 1):
            Gk, Pk = G[:k, :k], P[:k]
            Wk = A.pinvh(Gk) @ Pk
            err = yy - A.inner(Pk, Wk)
            if A.quaternion:
                Wr = sign[:, None, None] * Wk.to_array().transpose(2, 0, 1)  # (4, k, f): S W
                err -= float(np.einsum("pkf,pkql,qlf->", Wr, C[:, :k, :, :k], Wr))
            out[k - 1] = max(err, 0.0)
        return out

    def e_sparsity(self, masses=None) -> float:
        """E_sparsity of (7.1)/(7.2) of the fitted components (mass matrix of the rest shape by default)."""
        self._check_fitted()
        if masses is None:
            masses = vertex_masses(self.rest_shape_, self.faces_)
        return e_sparsity(self.components_, masses)


def e_sparsity(components: np.ndarray, masses: np.ndarray) -> float:
    """E_sparsity = sqrt( Σ_i Σ_j m_ii ||u_ij|| / (d ||1||_M^2) ) of (7.1) and (7.2).

    ``components`` is (K, n, 3) (real, the l1/l2 group norm) or (K, n, 4) (quaternion modulus).
    """
    c = np.asarray(components, dtype=float)
    if c.ndim != 3 or c.shape[2] not in (3, 4) or c.shape[0] == 0:
        raise ValueError(f"components must have shape (K, n, 3) or (K, n, 4) with K >= 1, got {c.shape}")
    m = np.asarray(masses, dtype=float)
    if m.shape != (c.shape[1],):
        raise ValueError(f"masses must have shape ({c.shape[1]},), one per vertex, got {m.shape}")
    if not (np.all(np.isfinite(m)) and np.all(m >= 0) and m.sum() > 0):
        raise ValueError("masses must be finite, non-negative and not all zero")
    norms = np.sqrt((c**2).sum(axis=-1))  # (K, n)
    return float(np.sqrt((norms @ m).sum() / (c.shape[0] * m.sum())))


def nonnegative_least_squares(G: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``argmin_{W >= 0} ||Y - Uᵀ W||²`` column by column from ``G = U Uᵀ`` (K x K) and ``P = U Y``
    (K x f), without the data: with ``G + εI = L Lᵀ``, each column solves ``min ||Lᵀ w - L⁻¹ p||``
    (scipy's NNLS); ε = 1e-12 tr(G)/K keeps a collinear pair of components from stalling it."""
    import scipy.linalg
    import scipy.optimize

    K = G.shape[0]
    eps = 1e-12 * max(float(np.trace(G)) / max(K, 1), np.finfo(float).tiny)
    L = scipy.linalg.cholesky(G + eps * np.eye(K), lower=True)
    B = scipy.linalg.solve_triangular(L, P, lower=True)
    return np.column_stack([scipy.optimize.nnls(L.T, B[:, t])[0] for t in range(P.shape[1])]) if P.shape[1] else \
        np.zeros((K, 0))
