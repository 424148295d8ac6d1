"""Sparse localized deformation components, real and quaternion (thesis chapter 5).

:class:`SPLOCS` minimizes (5.1) with the l1/l2 group norm of (5.4); :class:`QSPLOCS` minimizes
(5.6) with the quaternion l1 norm of (5.7).  With ``laplacian`` set they add the cotangent
Laplacian term of (5.12)/(5.20); ``support_maps`` switches the spatially varying strengths
Λ of (5.5) on or off in the optimization (they always seed the greedy initialization, 5.3.1):

============================  ==================================  ===========================
method name (DESIGN.md)       parameters                          objective
============================  ==================================  ===========================
``splocs`` / ``qsplocs``      defaults                            (5.1)/(5.6) with Λ
``splocs_lap`` / ``q..._lap`` ``support_maps=False, laplacian``   (5.12)/(5.20), λ2 constant
``..._combined``              ``laplacian``                       (5.12)/(5.20) with Λ (7.4)
============================  ==================================  ===========================

Preprocessing (sections 5.6 and 7.1): the frames are scaled uniformly into the [-0.5, 0.5] box
centred at zero, the rest shape is subtracted (5.3), and the displacements are divided by their
standard deviation.  The optimization alternates a block-coordinate descent on the weights under
the constraint max|w_i| = 1 of (5.2), the support maps of (5.5) recomputed from each component's
centre (all components' geodesic distances solved together), and ADMM on the components
(Algorithms 4, 5, 6) with the small system factorized once per outer iteration and the sparse
Laplacian system (λ1 L + ρ I) factorized once per fit; the geodesic distances are accurate up to
d_max (:class:`~qcore.operators.HeatGeodesics` with ``reach=d_max``), and infinite on other
connected pieces.  The final weights are least squares (5.26) unless that raises the objective
(``_final_step``).  Components and weights are returned in the input's units; projection of new
frames is least squares (5.24-5.28).
"""

from __future__ import annotations

import numbers

import numpy as np

from . import admm_kernels as kernels
from . import preprocessing as pre
from .cholesky import NotPositiveDefiniteError
from .laplacian_solver import LaplacianSolver
from .row_threads import row_product
from .operators import HeatGeodesics, vertex_masses
from .rigid import RigidAlignment
from .sparse_algebra import QuaternionAlgebra, RealAlgebra
from .memory import check_memory
from .threads import fit_threads

__all__ = ["SPLOCS", "QSPLOCS", "e_sparsity", "MAX_STRENGTH", "RHO_RANGE"]

INITS = ("greedy", "random")

#: The precision of the ADMM U-step (5.10)/(5.16)/(5.22): its argument ``T = G + D - V_D (+ ...)``,
#: the K x K matrix S it is multiplied by, and its result U; float64 gives a double U-step.
#: The GEMM ``T S`` is the largest product of an iteration, and in single precision it moves half
#: the bytes and runs twice the lanes.  The shrink's result
#: and dual variable and the recorded objective stay double: U only enters the proximal and
#: Laplacian steps, each of which adds it to its dual variable, so each iteration rounds it once,
#: far below what 10-20 ADMM iterations leave of their own error
#: (``benchmarks/bench_splocs.py --precision`` compares the final objectives with a double
#: U-step).  A near tie between two vertices' norms in a support-map centre (the argmax of (5.5))
#: can be broken either way by any rounding, a double one included, and then moves a fit's
#: result by more than the rounding itself.
U_STEP_DTYPE = np.float32


#: the largest ``sparsity`` (λ, λ2) and ``laplacian`` (λ1) accepted, and the range of ``rho``.  The
#: frames are normalized (section 5.6), so these weigh terms of order one: the thesis uses λ of
#: 0.1-10, λ1 = n/250 and ρ = 10.  Beyond the range, products such as (2/ρ) Y W* of the
#: single-precision U-step overflow, or λ1 L + ρ I can no longer be factorized.
MAX_STRENGTH = 1e8
RHO_RANGE = (1e-8, 1e8)


def _support_strengths(distances: np.ndarray, d_min: float, d_max: float, lam: float) -> np.ndarray:
    """Λ_ij of (5.5) from geodesic distances (K, n): λ · clip((d - d_min) / (d_max - d_min), 0, 1), as a
    C-contiguous (n, K) array, the layout in which the shrink reads it (as thresholds) in every
    ADMM iteration."""
    return np.ascontiguousarray(lam * np.clip((distances.T - d_min) / (d_max - d_min), 0.0, 1.0))


def _buffers(state: dict, like: np.ndarray, *names: str, dtype=np.float64) -> list[np.ndarray]:
    """The fit's ADMM buffers of these names, shaped like ``like`` and of ``dtype``: made on first
    use, then the same memory in every ADMM run of the fit."""
    buffers = state.setdefault("admm_buffers", {})
    for name in names:
        if name not in buffers or buffers[name].dtype != dtype:
            buffers[name] = np.empty(like.shape, dtype=dtype)
    return [buffers[name] for name in names]


class _DistanceFields:
    """Geodesic distance fields from centre vertices (5.5), each solved once per fit.

    Centres rarely move between outer iterations, so a field is kept per centre vertex and
    only new centres are solved, all of them together against the precomputed factorizations.
    """

    def __init__(self, geodesics: HeatGeodesics):
        self._geodesics = geodesics
        self._rows: dict[int, np.ndarray] = {}

    def __call__(self, centres) -> np.ndarray:
        centres = [int(c) for c in np.atleast_1d(centres)]
        missing = [c for c in dict.fromkeys(centres) if c not in self._rows]
        if missing:
            self._rows.update(zip(missing, self._geodesics.distances(np.array(missing))))
        return np.stack([self._rows[c] for c in centres])


class _SparseComponents(RigidAlignment):
    """The alternating optimization shared by :class:`SPLOCS` and :class:`QSPLOCS`."""

    _algebra = RealAlgebra()
    floats_per_vertex = 3

    def __init__(
        self,
        n_components=10,
        sparsity=3.0,
        laplacian=None,
        support_maps=True,
        d_min=0.2,
        d_max=0.6,
        rho=10.0,
        n_iter=5,
        n_admm_iter=20,
        rest_shape="first",
        init="greedy",
        random_state=None,
        scale_to_box=True,
        normalize=True,
        nonnegative_weights=False,
        align="none",
    ):
        self.n_components = n_components
        self.sparsity = sparsity
        self.laplacian = laplacian
        self.support_maps = support_maps
        self.d_min = d_min
        self.d_max = d_max
        self.rho = rho
        self.n_iter = n_iter
        self.n_admm_iter = n_admm_iter
        self.rest_shape = rest_shape
        self.init = init
        self.random_state = random_state
        self.scale_to_box = scale_to_box
        self.normalize = normalize
        self.nonnegative_weights = nonnegative_weights
        self.align = align

    _PARAMS = ("n_components", "sparsity", "laplacian", "support_maps", "d_min", "d_max", "rho", "n_iter",
               "n_admm_iter", "rest_shape", "init", "random_state", "scale_to_box", "normalize", "nonnegative_weights", "align")

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in self._PARAMS}

    # ------------------------------------------------------------------ validation
    def _check_params(self):
        def positive(name, integer=False, allow_zero=False, low=None, high=None):
            v = getattr(self, name)
            kind = numbers.Integral if integer else numbers.Real
            what = f"{'non-negative' if allow_zero else 'positive'} {'integer' if integer else 'number'}"
            if not isinstance(v, kind) or isinstance(v, bool):
                raise ValueError(f"{name} must be a {what}, got {v!r}")
            if not np.isfinite(v):
                raise ValueError(f"{name} must be a finite {what}, got {v!r}")
            if not (v >= 0 if allow_zero else v > 0):
                raise ValueError(f"{name} must be a {what}, got {v!r}")
            if (low is not None and v < low) or (high is not None and v > high):
                raise ValueError(f"{name} must be between {low or 0:g} and {high:g} (the range in which the "
                                 f"iterations' arithmetic stays finite), got {v!r}")

        positive("n_components", integer=True)
        positive("sparsity", allow_zero=True, high=MAX_STRENGTH)
        positive("d_max")
        positive("d_min", allow_zero=True)
        positive("rho", low=RHO_RANGE[0], high=RHO_RANGE[1])
        positive("n_iter", integer=True, allow_zero=True)
        positive("n_admm_iter", integer=True)
        if not self.d_min < self.d_max:
            raise ValueError(f"d_min must be smaller than d_max, got d_min={self.d_min}, d_max={self.d_max}")
        if self.laplacian is not None and self.laplacian != "auto":
            lap = self.laplacian
            if not isinstance(lap, numbers.Real) or isinstance(lap, bool) or not lap > 0 or not np.isfinite(lap):
                raise ValueError(f"laplacian must be None, 'auto' (n/250) or a finite positive number, got {lap!r}")
            if lap > MAX_STRENGTH:
                raise ValueError(f"laplacian must be at most {MAX_STRENGTH:g} (the range in which the iterations' "
                                 f"arithmetic stays finite), got {lap!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        for name in ("support_maps", "scale_to_box", "normalize", "nonnegative_weights"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.nonnegative_weights and self.floats_per_vertex == 4:
            raise ValueError("nonnegative_weights applies to real weights (splocs and its variants); a quaternion "
                             "weight has no sign")
        self._check_align()
        rs = self.random_state
        if not (rs is None or isinstance(rs, np.random.Generator) or (isinstance(rs, numbers.Integral) and not isinstance(rs, bool) and rs >= 0)):
            raise ValueError(f"random_state must be None, a non-negative integer or a numpy Generator, got {rs!r}")
        rest = self.rest_shape
        if isinstance(rest, bool) or (isinstance(rest, str) and rest not in ("first", "mean")):
            raise ValueError(f"rest_shape must be 'first', 'mean', a frame index or (n, 3) positions, got {rest!r}")
        if not isinstance(rest, (str, numbers.Integral)):  # positions
            try:
                positions = np.asarray(rest)
            except ValueError:  # ragged nested lists
                positions = None
            if positions is None or positions.ndim != 2 or positions.shape[1] != 3 or positions.dtype.kind not in "iuf":
                got = ("a ragged list" if positions is None else repr(rest) if positions.ndim == 0
                       else f"an array of shape {positions.shape} and dtype {positions.dtype}")
                raise ValueError(f"rest_shape must be 'first', 'mean', a frame index or (n, 3) real positions, got {got}")
            if not np.all(np.isfinite(positions)):
                raise ValueError("rest_shape positions contain non-finite coordinates")

    def memory_bytes(self, n_frames: int, n_vertices: int) -> int:
        """Bytes of the working set of a fit (beyond the input frames), stated before it runs: the
        normalized frames and the residual (2 f x n x 3 doubles), the ADMM state of the K
        components -- U, Z, the multipliers, the supports, their single-precision copies and the
        shrink's scratch, about a dozen n x K x d arrays (d = 3 or 4) -- and the Laplacian
        factor, the geodesic fields and the operators, a few hundred bytes per vertex."""
        f, n, K, d = int(n_frames), int(n_vertices), int(self.n_components), self.floats_per_vertex
        return 2 * f * n * 3 * 8 + 12 * n * K * d * 8 + 2 * f * K * d * 8 + 512 * n

    def check_sizes(self, n_frames: int, n_vertices: int) -> None:
        """Raise the ValueError that :meth:`fit` would raise about K, the rest shape and memory for
        frames of these sizes (for a service to reject a request before the data are loaded)."""
        K, rest = int(self.n_components), self.rest_shape
        if K > n_vertices:
            raise ValueError(f"n_components must be at most the number of vertices ({n_vertices}), got {K}")
        check_memory(self.memory_bytes(n_frames, n_vertices), f"= {K} on {n_frames} frames x {n_vertices} vertices",
                     "n_components", "use fewer components")
        if isinstance(rest, numbers.Integral) and not -n_frames <= rest < n_frames:
            raise ValueError(f"rest_shape frame index {rest} is outside {-n_frames}..{n_frames - 1} "
                             f"({n_frames} frames)")
        if not isinstance(rest, (str, numbers.Integral)) and np.shape(rest) != (n_vertices, 3):
            raise ValueError(f"rest_shape positions have shape {np.shape(rest)}, the frames ({n_vertices}, 3)")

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

    # ------------------------------------------------------------------ objective
    def _terms(self, X, W, state, sums=None, products=None, laplacian=None) -> dict:
        """Data, sparsity and Laplacian terms of the objective at components X and weights W.

        The data term ||Y - X W||^2 = ||Y||^2 - 2 <X, Y W*> + <X* X, W W*> uses the products
        Y W* and W W* made once per weight update.  ``sums`` are the
        :class:`~qcore.admm_kernels.ShrinkSums` of the shrink that made X (its quadratic sum is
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
                quadratic = A.inner(A.gram(X), state["wwt"])
        else:
            if products is not None:
                quadratic, cross = A.inner(products[0], state["wwt"]), A.inner(products[1], W)
            else:
                quadratic, cross = A.inner(A.gram(X), state["wwt"]), A.inner(X, state["ywt"])
            sparsity = float(np.vdot(state["strength"], A.norms(X)))
        data = state["yy"] - 2.0 * cross + quadratic
        if laplacian is None:
            laplacian = state["lap_solver"].energy(A.columns(X)) if state["lap_solver"] is not None else 0.0
        return {"data": max(float(data), 0.0), "sparsity": sparsity, "laplacian": laplacian}

    def _objective(self, X, W, state, new_weights: bool, sums=None, products=None, laplacian=None) -> dict:
        """The terms of :meth:`_terms` and their ``total`` at (X, W); ``new_weights``: W is not the
        last record's, so the products Y W* and W W* the data term needs are made first."""
        A = self._algebra
        if new_weights:
            right = A.rmul_matrix(A.adj(W))  # Y W* = Y @ right, its row halves on two threads
            state["ywt"] = row_product(state["Y"], right, np.empty((state["Y"].shape[0], right.shape[1])))
            state["wwt"] = W @ A.adj(W)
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
        t["outer"] = state["outer"]
        t["phase"] = phase
        self.history_.append(t)
        if state["progress"] is not None:
            total = max(1, state["total_steps"])
            state["progress"]("optimize", min(1.0, len(self.history_) / total), t["iteration"])

    # ------------------------------------------------------------------ the phases
    def _initialize(self, Y, geo, n, K, rng):
        """Algorithm 3 (greedy), or random components and weights (``init="random"``)."""
        A = self._algebra
        f = Y.shape[1] // (4 if A.quaternion else 1)
        if self.init == "random":
            return A.random(n, K, rng), A.small_random(K, f, rng), np.zeros(K, dtype=np.int64)
        R = Y.copy()
        U = A.zeros(n, K)
        W = A.small_zeros(K, f)
        centres = np.zeros(K, dtype=np.int64)
        lam = max(float(self.sparsity), np.finfo(float).tiny)
        energy = A.vertex_energy(R)  # per vertex, Σ over frames of |r|^2, kept up to date below
        for i in range(K):
            j = int(np.argmax(energy))  # largest displacement over all samples
            w = A.vertex_weights(R, j)
            peak = float(A.modulus(w).max())
            if peak <= 0:
                break  # nothing left to explain
            w = w / peak  # the constraint (5.2)
            support = 1.0 - _support_strengths(geo([j]), self.d_min, self.d_max, lam) / lam  # (n, 1)
            ww = float(np.sum(A.modulus(w) ** 2))
            rw = A.cross(R, w)  # R w*
            col = A.scale_groups(rw / ww, support)  # line 6
            A.subtract_product(R, col, w)  # line 7, in place
            # |r_v - col_v w|^2 = |r_v|^2 - (2 s_v - s_v^2) |(R w*)_v|^2 / ||w||^2
            s = support[:, 0]
            energy -= (2.0 * s - s**2) * A.norms(rw)[:, 0] ** 2 / ww
            A.set_column(U, i, col)
            W[i : i + 1] = w
            centres[i] = j
        return U, W, centres

    def _update_weights(self, Y, U, W):
        """Block-coordinate descent on the rows of W (least squares) with max|w_k| = 1 (5.2).

        Uses G = U* U and P = U* Y, so one sweep costs O(K^2 f) after two products; returns the
        new W and (G, P), which also give the data term at (U, W).
        """
        A = self._algebra
        G = A.gram(U)
        P = A.gram(U, Y)
        diag = A.diagonal(G)
        scale = max(float(diag.max(initial=0.0)), np.finfo(float).tiny)
        for k in range(W.shape[0]):
            gkk = float(diag[k])
            if gkk <= 1e-12 * scale:
                W[k : k + 1] = W[k : k + 1] * 0.0
                continue
            w = (P[k : k + 1] - G[k : k + 1] @ W + W[k : k + 1] * gkk) / gkk
            if self.nonnegative_weights:  # the projection onto w >= 0 of the row's least-squares step
                w = np.maximum(w, 0.0)
            peak = float(A.modulus(w).max())
            W[k : k + 1] = w / peak if peak > 0 else w
        return W, (G, P)

    def _final_weights(self, Y, U):
        """Least-squares weights (5.26) for the final components, each row scaled to max|w_k| = 1
        (5.2) with the scale moved into its component, so U W is the best fit U allows (with
        ``nonnegative_weights``, the best with W >= 0: non-negative least squares per frame)."""
        A = self._algebra
        if self.nonnegative_weights:
            W = _nonnegative_least_squares(A.gram(U), A.gram(U, Y))
        else:
            W = A.pinvh(A.gram(U)) @ A.gram(U, Y)
        peak = A.modulus(W).max(axis=1)
        peak[peak <= 0] = 1.0
        return A.scale_columns(U, peak), W * (1.0 / peak)[:, None]

    def _update_strengths(self, U, geo, state, centres):
        """Support maps (5.5) from the current centres, all geodesic fields in one solve."""
        norms = self._algebra.norms(U)
        alive = norms.max(axis=0) > 0
        centres = np.where(alive, norms.argmax(axis=0), centres)
        state["strength"] = _support_strengths(geo(centres), self.d_min, self.d_max, float(self.sparsity))
        return centres

    def _admm(self, U, W, state):
        """Algorithm 4 (plain) or Algorithms 5/6 (Laplacian) on the components, W fixed.

        The K x K system (2 W W* + ρ I), or (2 W W* + 2ρ I) with the Laplacian, is factorized
        once (a quaternion Cholesky for QSPLOCS) and its inverse S = ρ (...)^-1 applied in every
        U-step, U = (G + D - V_D (+ E - V_E)) S with the constant G = (2/ρ) Y W*.  U is only
        ever needed as ``X = U + V_D`` (and ``X_E = U + V_E``), the arguments of the proximal
        and Laplacian steps, which read the two parts, never store X and make each dual update
        ``V = X - D`` in the same pass, and the shrink also gives the sums of the recorded
        objective at its result.  With the Laplacian, D and V_D only enter the U-step as
        D - V_D, which the Laplacian step gives whole; V_D stays inside it, in its factor's
        order.  The large matrices live in buffers allocated once per fit (fresh pages cost a
        fault each on first touch); every step is a GEMM, the sparse solve or one fused pass of
        :mod:`~qcore.admm_kernels`; the GEMM's rows are split over two threads
        (:mod:`~qcore.row_threads`).  With the Laplacian, the result is E, so the last iteration
        skips the D-step: nothing would read its D or V_D; and the Laplacian energy of each E
        but the run's last, which its record needs, comes from the pass that makes the next
        U-step's argument from it (:meth:`~qcore.laplacian_solver.LaplacianSolver.combine_and_energy`),
        so an iteration is recorded when the next one starts, and the last after the loop, with
        an energy pass of its own (on its own, the energy would read E through memory once more).
        The U-step's side -- G, T, S, U and, with the Laplacian, D - V_D -- is in the precision
        of :data:`U_STEP_DTYPE` (single); the shrink's result (D, or E) and its dual variable are
        double (the Laplacian step keeps its V_D in single precision,
        :mod:`~qcore.laplacian_solver`).
        """
        A = self._algebra
        rho = float(self.rho)
        lap = state["lap_solver"]
        K = W.shape[0]
        system = state["wwt"] * 2.0 + A.eye(K) * (2.0 * rho if lap is not None else rho)  # W W* of the weight update
        inv = A.inv_spd(system)
        # (2 Y W* + ρ T)(...)^-1 = (T + G) S: the U-step is one GEMM of the combined iterate,
        # in the precision of U_STEP_DTYPE (G, T, S and the result U)
        G = np.multiply(state["ywt"], 2.0 / rho, dtype=U_STEP_DTYPE)
        step = A.rmul_matrix(inv * rho).astype(U_STEP_DTYPE)
        T, Unew = _buffers(state, U, "T", "U", dtype=U_STEP_DTYPE)
        threshold = state["strength"] / rho
        objective_products = (A.small_parts(state["wwt"]), A.groups(state["ywt"]))  # W W* and Y W*, for the shrink's sums
        if lap is None:
            D, VD = _buffers(state, U, "D", "VD")
            if D is not U:  # U may be the last run's result, which lives in D
                np.copyto(D, U)
            VD.fill(0.0)
            for _ in range(int(self.n_admm_iter)):
                kernels.combine(G, D, VD, out=T)
                row_product(T, step, out=Unew)  # (5.10)
                sums = self._shrink(Unew, VD, threshold, D, objective_products, state)  # (5.11) / l1-l2
                self._record("admm", D, W, state, sums)
            return D
        E, VE = _buffers(state, U, "E", "VE")
        (P,) = _buffers(state, U, "P", dtype=U_STEP_DTYPE)  # D - V_D only enters the U-step's T
        lap.reset(A.columns(U).shape[1])  # V_D = 0, kept by the Laplacian step
        if E is not U:  # U may be the last run's result, which lives in E
            np.copyto(E, U)
        VE.fill(0.0)
        last = int(self.n_admm_iter) - 1
        sums = None  # the last shrink's, recorded when the next U-step's argument gives E's Laplacian energy
        for it in range(last + 1):
            if it == 0:  # D - V_D is at first D = U = E, with V_D = 0
                kernels.combine(G, E, VE, E, out=T)
            else:  # D - V_D from the Laplacian step; E is the last iteration's, and so is the record
                energy = lap.combine_and_energy(G, P, E, VE, T, A.columns)
                self._record("admm", E, W, state, sums, laplacian=energy)
            row_product(T, step, out=Unew)  # (5.16) / (5.22)
            if it < last:  # the last D and V_D would only feed an iteration that does not come
                lap.step(A.columns(Unew), out=A.columns(P))  # (5.18) and V_D's update
            sums = self._shrink(Unew, VE, threshold, E, objective_products, state)  # (5.19) / (5.23)
        self._record("admm", E, W, state, sums)
        return E

    def _shrink(self, U, V, threshold, out, objective_products, state):
        """The proximal step of (5.11)/(5.19)/(5.23) on U + V into ``out``, with V's update, and the
        recorded objective's sums at its result (:func:`~qcore.admm_kernels.shrink`).  Its own
        products give <X* X, W W*> while its results stay sparse; after a result with too few
        zero groups the next one leaves that term to the Gram matrix."""
        A = self._algebra
        sums = kernels.shrink(A.groups(U), A.groups(V), threshold, A.groups(out), *objective_products,
                              with_quadratic=state["shrink_quadratic"])
        state["shrink_quadratic"] = sums.nonzero_fraction <= kernels.MAX_SPARSE_FRACTION[A.groups(U).shape[1]]
        return sums

    # ------------------------------------------------------------------ fit
    def fit(self, vertices, faces, progress=None):
        """Fit K sparse components to the frames ``vertices`` (frames, n, 3) of mesh ``faces``.

        BLAS runs single-threaded (:func:`qcore.threads.fit_threads`): the products here are tall
        and skinny (n x K by K x K), a second BLAS thread gains little on them, and its
        spin-waiting between calls takes the core the parallel sparse solves (5.18) need; the
        large products are split over the kernels' threads (:mod:`qcore.row_threads`)."""
        with fit_threads(blas=1):
            return self._fit(self._aligned_training(vertices), faces, progress)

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

    def _fit(self, vertices, faces, progress):
        self._check_params()
        v = pre.check_vertices(vertices)
        if faces is None:
            raise ValueError(f"{type(self).__name__} needs the faces (support maps and Laplacian live on the mesh)")
        faces = pre.check_faces(faces, v.shape[1])
        f, n, _ = v.shape
        self.check_sizes(f, n)
        K = int(self.n_components)
        A = self._algebra
        rng = np.random.default_rng(self.random_state)

        rest = self._rest(v)
        # the box of section 5.6 holds every frame centred on itself: its extent, not its path, sets the scale
        lo, hi = v.min(axis=1).astype(float), v.max(axis=1).astype(float)  # (frames, 3)
        extent = float((hi - lo).max())
        offset = (rest.min(axis=0) + rest.max(axis=0)) / 2 if self.scale_to_box else np.zeros(3)
        box = 1.0 / extent if (self.scale_to_box and extent > 0) else 1.0
        disp = (v - rest[None]) * box
        std = float(disp.std()) if self.normalize else 1.0
        std = std if std > 0 else 1.0
        disp /= std
        rest_scaled = (rest - offset) * box

        Y = A.data(disp)
        heat = HeatGeodesics(rest_scaled, faces, reach=float(self.d_max))  # accurate up to d_max of (5.5)
        geo = _DistanceFields(heat)
        lap_weight = 0.0
        if self.laplacian is not None:
            lap_weight = n / 250.0 if self.laplacian == "auto" else float(self.laplacian)
        state = {
            "Y": Y, "yy": A.inner(Y, Y), "progress": progress, "outer": 0,
            "lap_solver": None,
            "shrink_quadratic": True,  # the shrink's results are sparse enough for its own products
            "strength": np.full((n, K), float(self.sparsity)),
            "total_steps": int(self.n_iter) * (int(self.n_admm_iter) + 1) + 2,
        }
        if lap_weight:
            # λ1 L + ρ I has the heat step's pattern: its factorization reuses that ordering and fill
            try:
                state["lap_solver"] = LaplacianSolver(heat.laplacian, lap_weight, float(self.rho),
                                                      pattern_of=heat.heat_factor)
            except NotPositiveDefiniteError as exc:
                raise ValueError(f"laplacian = {lap_weight:g} against rho = {float(self.rho):g} makes the Laplacian "
                                 f"system λ1 L + ρ I (5.18) numerically singular ({exc}); use a smaller laplacian "
                                 f"or a larger rho") from None

        self.history_ = []
        if not A.vertex_energy(Y).max() > 0:
            raise ValueError("the frames do not move away from the rest shape: there are no deformations to decompose")
        U, W, centres = self._optimize(Y, geo, state, n, K, rng)

        order = self._energy_order(U, W)
        U, W, centres = A.take_columns(U, order), W[order], centres[order]
        self.n_components_ = K
        self.n_frames_, self.n_vertices_ = f, n
        self.rest_shape_ = rest
        self.scale_, self.offset_, self.std_ = box, offset, std
        self.laplacian_weight_ = lap_weight
        self.centres_ = centres
        self.regularization_ = state["strength"][:, order]
        self.faces_ = faces
        self._U = U * (std / box)  # input units
        self.components_ = A.components_array(self._U)
        self.weights_ = A.weights_array(W)
        return self

    def _optimize(self, Y, geo, state, n, K, rng):
        """Initialization, then ``n_iter`` rounds of weights, support maps and ADMM, then final weights."""
        U, W, centres = self._initialize(Y, geo, n, K, rng)
        if self.support_maps:
            centres = self._update_strengths(U, geo, state, centres)
        self._record("init", U, W, state)
        for it in range(int(self.n_iter)):
            state["outer"] = it + 1
            W, products = self._update_weights(Y, U, W)
            if self.support_maps:
                centres = self._update_strengths(U, geo, state, centres)
            # U is the last record's (the initialization's or the last ADMM run's): so is its Laplacian term
            self._record("weights", U, W, state, products=products, laplacian=self.history_[-1]["laplacian"])
            U = self._admm(U, W, state)
        U, W = self._final_step(Y, U, W, state)
        return U, W, centres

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

    def _energy_order(self, U, W) -> np.ndarray:
        """Components sorted by the squared norm of their contribution, ||u_k||^2 ||w_k||^2."""
        A = self._algebra
        energy = (A.norms(U) ** 2).sum(axis=0) * (A.modulus(W) ** 2).sum(axis=1)
        return np.argsort(-energy, kind="stable")

    # ------------------------------------------------------------------ projection
    def _check_fitted(self):
        if not hasattr(self, "components_"):
            raise RuntimeError(f"this {type(self).__name__} is not fitted yet; call fit(vertices, faces) first")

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
        return A.pinvh(A.gram(U)) @ A.gram(U, Y), U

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
        return self._restore(A.frames(A.rmul(self._U, W)) + self.rest_shape_[None], motions)

    def reconstructions_by_rank(self, vertices):
        """Yield the least-squares reconstructions of frames with the first 1, 2, ..., K components."""
        self._check_fitted()
        v, motions = self._align_new(self._check_frames(vertices))
        A = self._algebra
        for k in range(1, self.n_components_ + 1):
            W, U = self._least_squares(v, k)
            yield self._restore(A.frames(A.rmul(U, W)) + self.rest_shape_[None], motions)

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


class SPLOCS(_SparseComponents):
    """Sparse localized deformation components (thesis 5.1, 5.3; Neumann et al. 2013).

    Parameters
    ----------
    n_components : int
        Number K of components.
    sparsity : float
        λ of (5.4) (plain and combined) or λ2 of (5.12) (with ``support_maps=False``), for the
        objective ``||X - W C||² + λ Σ_k Σ_i Λ_ik ||c_k,i||`` as the thesis writes it (no ½ on the
        data term; the U-step solves with ``2 W Wᵀ + ρ I``).  The public SPLOCS reference
        minimizes ``½ ||X - W C||² + λ Σ Λ ||c||`` (it solves with ``Wᵀ W + ρ I``), so its λ = 2,
        ρ = 10 are λ = 4, ρ = 20 here; both shrink by λΛ/ρ.
    laplacian : None, "auto" or float
        λ1 of the cotangent Laplacian term (5.12); "auto" is n / 250 (section 7.1).
    support_maps : bool
        Use the spatially varying strengths Λ of (5.5) in the optimization.
    d_min, d_max : float
        Geodesic distances of (5.5), in the units of the [-0.5, 0.5] box.
    rho : float
        ADMM penalty ρ.
    n_iter, n_admm_iter : int
        Outer iterations (weights, support maps, components) and ADMM iterations per outer one.
    rest_shape : "first", "mean", int or array (n, 3)
        The rest shape subtracted from the frames (5.3): the first frame, the mean frame, the
        frame of that index (negative counts from the end) or these positions.
    init : "greedy" or "random"
        Algorithm 3, or entries uniform in [-1, 1] (seeded by ``random_state``).
    scale_to_box, normalize : bool
        The preprocessing of section 5.6 (box scaling; division by the standard deviation).
    nonnegative_weights : bool
        Keep every weight >= 0 (the reference implementation's convention, and what animators
        expect of blend shapes): each weight update projects onto w >= 0 and the final weights
        are non-negative least squares (or bounded to [0, 1], as ``weights_`` says).  The
        thesis's (5.2) allows signed weights (the default).  Real methods only.
    align : {"none", "rigid"}
        "rigid": align every frame to the rest shape (Kabsch: a proper rotation and a
        translation; to the first frame when the rest shape is "mean") before fitting, so the
        components do not carry the global motion; ``rotations_``/``translations_`` keep it and
        ``inverse_transform(..., motions=...)`` puts it back (:class:`qcore.rigid.RigidAlignment`).

    Attributes
    ----------
    components_ : ndarray (K, n, 3)
        Sparse displacement components in input units, sorted by their contribution.
    weights_ : ndarray (frames, K)
        Weights of the training frames, each component's max |w| = 1 (5.2): least squares (5.26)
        unless that would raise the objective above the last ADMM iterate's, else the best fit
        under |w| <= 1 (see ``_final_step``; :meth:`transform` is least squares either way).
    rest_shape_ : ndarray (n, 3)
    history_ : list of dict
        After the initialization, every weight update and every ADMM iteration: ``data``,
        ``sparsity``, ``laplacian`` and ``total`` (the objective in normalized units),
        ``iteration``, ``outer`` and ``phase``.
    centres_ : ndarray (K,)
        Each component's support centre (the vertex of largest displacement).
    regularization_ : ndarray (n, K)
        The final sparsity strengths: Λ of (5.5) with support maps, else λ everywhere.
    scale_, offset_, std_ : the preprocessing (box scale, box centre, standard deviation).
    """


def _nonnegative_least_squares(G: np.ndarray, P: np.ndarray) -> np.ndarray:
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


class QSPLOCS(_SparseComponents):
    """Quaternion sparse localized deformation components (thesis 5.2, 5.4).

    Every vertex is a pure quaternion, components and weights are quaternion, the sparsity term
    is the quaternion l1 norm of (5.7) (λ2 of (5.20) with the Laplacian).  Parameters as for
    :class:`SPLOCS`; ``init="random"`` draws uniform unit quaternions.

    Attributes
    ----------
    components_ : ndarray (K, n, 4)
        Quaternion components (w, x, y, z) in input units.
    weights_ : ndarray (frames, K, 4)
        Quaternion weights, max |w_i| = 1 per component.
    """

    _algebra = QuaternionAlgebra()
    floats_per_vertex = 4
