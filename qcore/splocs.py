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
standard deviation.  Then, top to bottom in :class:`_SparseComponents`: the greedy
initialization (Algorithm 3, :meth:`~_SparseComponents._initialize`), and ``n_iter`` rounds
(:meth:`~_SparseComponents._optimize`) of a block-coordinate descent on the weights under the
constraint max|w_i| = 1 of (5.2), the support maps of (5.5) recomputed from each component's
centre (:mod:`qcore.support_maps`), and ADMM on the components (Algorithms 4, 5, 6,
:meth:`~_SparseComponents._admm`) with the small system factorized once per outer iteration and
the sparse Laplacian system (λ1 L + ρ I) once per fit.  The arithmetic of the ADMM steps is the
backend's (:mod:`qcore.sparse_backend`: the reference numpy/SciPy one, or the compiled
:mod:`qcore.kernels`).  The final weights are least squares (5.26) unless that raises the
objective, and projection of new frames is least squares (5.24-5.28)
(:mod:`qcore.sparse_estimator`).  Components and weights are returned in the input's units.
"""

from __future__ import annotations

import numpy as np

from . import preprocessing as pre
from .mesh_checks import first_non_finite, non_finite_message
from .operators import HeatGeodesics
from .params import STABLE_RANGE, InvalidParameterError, Param
from .rigid import ALIGN
from .sparse_algebra import QuaternionAlgebra, RealAlgebra
from .sparse_backend import NotPositiveDefiniteError, active_backend
from .sparse_estimator import FitState, SparseEstimatorBase, e_sparsity
from .support_maps import DistanceFields, support_strengths
from .threads import fit_threads

__all__ = ["SPLOCS", "QSPLOCS", "e_sparsity", "MAX_STRENGTH", "RHO_RANGE"]

INITS = ("greedy", "random")

#: the largest ``sparsity`` (λ, λ2) and ``laplacian`` (λ1) accepted, and the range of ``rho``.  The
#: frames are normalized (section 5.6), so these weigh terms of order one: the thesis uses λ of
#: 0.1-10, λ1 = n/250 and ρ = 10.  Beyond the range, products such as (2/ρ) Y W* of the
#: single-precision U-step of the compiled backend overflow, or λ1 L + ρ I can no longer be factorized.
MAX_STRENGTH = 1e8
RHO_RANGE = (1e-8, 1e8)


def _rest_positions(rest) -> bool:
    """``rest_shape`` given as (n, 3) real, finite positions (their n is checked against the frames')."""
    try:
        positions = np.asarray(rest)
    except ValueError:  # ragged nested lists
        positions = None
    if positions is None or positions.ndim != 2 or positions.shape[1] != 3 or positions.dtype.kind not in "iuf":
        got = ("a ragged list" if positions is None else repr(rest) if positions.ndim == 0
               else f"an array of shape {positions.shape} and dtype {positions.dtype}")
        raise InvalidParameterError("rest_shape", "rest_shape must be 'first', 'mean', a frame index or (n, 3) real "
                                                  f"positions, got {got}")
    bad = first_non_finite(positions)
    if bad is not None:
        raise InvalidParameterError("rest_shape", f"rest_shape positions: {non_finite_message(bad)}")
    return True


class _SparseComponents(SparseEstimatorBase):
    """The alternating optimization shared by :class:`SPLOCS` and :class:`QSPLOCS`."""

    _algebra = RealAlgebra()
    floats_per_vertex = 3

    _parameters = (
        Param("n_components", "int", 10, "the number of components K", low=1, role="size"),
        Param("sparsity", "real", 3.0, "λ of (5.4)/(5.7); λ2 of (5.12)/(5.20) with a Laplacian; for ||X - W C||² "
              "without ½, so twice the SPLOCS reference's λ (which halves the data term)", low=0, high=MAX_STRENGTH,
              why=STABLE_RANGE),
        Param("laplacian", "real", None, "λ1 of the Laplacian term (5.12)/(5.20): a positive number, or 'auto' (n/250)",
              low=0, low_open=True, high=MAX_STRENGTH, choices=("auto",), none=True,
              why=STABLE_RANGE, what="None, 'auto' (n/250) or a finite positive number", role="term"),
        Param("support_maps", "bool", True, "the spatially varying strengths Λ of (5.5) in the objective (they always "
              "seed the greedy initialization, 5.3.1)", role="fixed"),
        Param("d_min", "real", 0.2, "support maps (5.5): geodesic distance below which a vertex is free", low=0),
        Param("d_max", "real", 0.6, "support maps (5.5): distance beyond which the full penalty applies", low=0,
              low_open=True),
        Param("rho", "real", 10.0, "ADMM penalty parameter ρ (Algorithms 4-6)", low=0, low_open=True,
              floor=RHO_RANGE[0], high=RHO_RANGE[1], why=STABLE_RANGE),
        Param("n_iter", "int", 5, "outer iterations", low=0, flag="--iterations"),
        Param("n_admm_iter", "int", 20, "ADMM iterations per outer iteration", low=1, flag="--admm-iterations"),
        Param("rest_shape", "int", "first", "rest shape subtracted (5.3): 'first', 'mean' or a frame index",
              choices=("first", "mean"), accept=_rest_positions,
              what="'first', 'mean', a frame index or (n, 3) positions"),
        Param("init", "choice", "greedy", "initialization (5.3.1)", choices=INITS),
        Param("random_state", "int", None, "seed of random choices", low=0,
              none=True, accept=lambda v: isinstance(v, np.random.Generator),
              what="None, a non-negative integer or a numpy Generator"),
        Param("scale_to_box", "bool", True, "scale the frames into the unit box first (7.1)"),
        Param("normalize", "bool", True, "divide the displacements by their standard deviation"),
        Param("nonnegative_weights", "bool", False, "keep every weight >= 0 (the SPLOCS reference's convention; the "
              "thesis's (5.2) allows signed weights); real methods only"),
        ALIGN,
    )

    def __init__(
        self,
        n_components=10,
        *,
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

    # ------------------------------------------------------------------ validation
    def _check_cross_params(self):
        """The rules between parameters; each one alone is checked against :attr:`_parameters`."""
        if not self.d_min < self.d_max:
            raise InvalidParameterError("d_min", f"d_min must be smaller than d_max, got d_min={self.d_min}, "
                                                 f"d_max={self.d_max}")
        if self.nonnegative_weights and self.floats_per_vertex == 4:
            raise InvalidParameterError("nonnegative_weights", "nonnegative_weights applies to real weights (splocs and "
                                        "its variants); a quaternion weight has no sign")

    def _optimize(self, Y, geo, state, n, K, rng):
        """The alternating optimization: Algorithm 3 (or a random start), then ``n_iter`` rounds of the
        weight update (5.2), the support maps (5.5) and ADMM on the components (Algorithms 4-6), then
        the final weights (5.26)."""
        U, W, centres = self._initialize(Y, geo, n, K, rng)
        if self.support_maps:
            centres = self._update_strengths(U, geo, state, centres)
        self._record("init", U, W, state)
        for it in range(int(self.n_iter)):
            state.outer = it + 1
            W, products = self._update_weights(Y, U, W)
            if self.support_maps:
                centres = self._update_strengths(U, geo, state, centres)
            # U is the last record's (the initialization's or the last ADMM run's): so is its Laplacian term
            self._record("weights", U, W, state, products=products, laplacian=self.history_[-1]["laplacian"])
            U = self._admm(U, W, state)
        U, W = self._final_step(Y, U, W, state)
        return U, W, centres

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
            support = 1.0 - support_strengths(geo([j]), self.d_min, self.d_max, lam) / lam  # (n, 1)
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

    def _update_strengths(self, U, geo, state, centres):
        """Support maps (5.5) from the current centres, all geodesic fields in one solve."""
        norms = self._algebra.norms(U)
        alive = norms.max(axis=0) > 0
        centres = np.where(alive, norms.argmax(axis=0), centres)
        state.strength = support_strengths(geo(centres), self.d_min, self.d_max, float(self.sparsity))
        return centres

    def _admm(self, U, W, state: FitState):
        """Algorithm 4 (plain) or Algorithms 5/6 (Laplacian) on the components, W fixed.

        The U-step (5.10)/(5.16)/(5.22), ``U = (2 Y W* + ρ T)(2 W W* + ρ I)^-1`` (``2ρ I`` with the
        Laplacian), is ``U = (G + T) S`` with the constant ``G = (2/ρ) Y W*`` and ``S = ρ (...)^-1``,
        the K x K system factorized once per run (a quaternion Cholesky for QSPLOCS);
        ``T = D - V_D`` (``+ E - V_E``).  With the Laplacian, D and V_D only enter the U-step as
        ``D - V_D``, which the Laplacian step (5.18) gives whole, its V_D kept inside it; the
        run's result is E, so the last iteration skips the D-step, which nothing would read.
        Every iteration is recorded at its result.  The U-step runs in the backend's
        ``u_step_dtype``; the large matrices are the fit's buffers (:meth:`FitState.buffers`).
        """
        A, backend, lap = self._algebra, state.backend, state.laplacian
        rho, K = float(self.rho), W.shape[0]
        inv = A.inv_spd(state.wwt * 2.0 + A.eye(K) * (2.0 * rho if lap is not None else rho))
        S = A.rmul_matrix(inv * rho).astype(backend.u_step_dtype)
        G = np.multiply(state.ywt, 2.0 / rho, dtype=backend.u_step_dtype)
        T, Unew = state.buffers(U, "T", "U", dtype=backend.u_step_dtype)
        threshold = state.strength / rho
        products = (A.small_parts(state.wwt), A.groups(state.ywt))  # W W* and Y W*, for the shrink's sums
        if lap is None:  # Algorithm 4
            D, VD = state.buffers(U, "D", "VD")
            if D is not U:  # U may be the last run's result, which lives in D
                np.copyto(D, U)
            VD.fill(0.0)
            for _ in range(int(self.n_admm_iter)):
                backend.combine(G, D, VD, out=T)  # T = G + D - V_D
                backend.row_product(T, S, out=Unew)  # (5.10)
                sums = self._shrink(Unew, VD, threshold, D, products, state)  # (5.11), V_D += U - D
                self._record("admm", D, W, state, sums)
            return D
        # Algorithms 5 (real) and 6 (quaternion)
        E, VE = state.buffers(U, "E", "VE")
        (P,) = state.buffers(U, "P", dtype=backend.u_step_dtype)  # D - V_D, from the Laplacian step
        lap.reset(A.columns(U).shape[1])  # V_D = 0
        if E is not U:  # U may be the last run's result, which lives in E
            np.copyto(E, U)
        VE.fill(0.0)
        backend.combine(G, E, VE, E, out=T)  # at first D = U = E and V_D = 0: T = G + E + E - V_E
        last = int(self.n_admm_iter) - 1
        for it in range(last + 1):
            backend.row_product(T, S, out=Unew)  # (5.16) / (5.22)
            if it < last:
                lap.step(A.columns(Unew), out=A.columns(P))  # (5.18), V_D += U - D, P = D - V_D
            sums = self._shrink(Unew, VE, threshold, E, products, state)  # (5.19) / (5.23), V_E += U - E
            energy = None  # the Laplacian term at E: of the pass below, or of one of its own
            if it < last:  # the next U-step's argument G + P + E - V_E, and E's Laplacian energy
                energy = backend.combine(G, E, VE, P, out=T, laplacian=lap)
            self._record("admm", E, W, state, sums, laplacian=energy)
        return E

    def _shrink(self, U, V, threshold, out, products, state: FitState):
        """The proximal step of (5.11)/(5.19)/(5.23) on U + V into ``out``, with V's update, and the
        recorded objective's sums at its result; after a result with too few zero groups the
        backend may leave the next one's quadratic term to the Gram matrix."""
        A = self._algebra
        sums = state.backend.shrink(A.groups(U), A.groups(V), threshold, A.groups(out), *products,
                                    with_quadratic=state.shrink_quadratic)
        state.shrink_quadratic = state.backend.quadratic_next(sums, A.groups(U).shape[1])
        return sums

    # ------------------------------------------------------------------ fit
    def fit(self, vertices, faces, progress=None):
        """Fit K sparse components to the frames ``vertices`` (frames, n, 3) of mesh ``faces``.

        BLAS runs single-threaded (:func:`qcore.threads.fit_threads`): the products here are tall
        and skinny (n x K by K x K), a second BLAS thread gains little on them, and its
        spin-waiting between calls takes the core the parallel sparse solves (5.18) need; the
        compiled backend splits the large products over its own threads (:mod:`qcore.kernels`)."""
        with fit_threads(blas=1):
            return self._fit(self._aligned_training(vertices), faces, progress)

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
        Y, box, offset, std, rest_scaled = self._normalized(v, rest)
        backend = active_backend()
        heat = HeatGeodesics(rest_scaled, faces, reach=float(self.d_max))  # accurate up to d_max of (5.5)
        geo = DistanceFields(heat)
        lap_weight = 0.0
        if self.laplacian is not None:
            lap_weight = n / 250.0 if self.laplacian == "auto" else float(self.laplacian)
        state = FitState(Y=Y, yy=A.inner(Y, Y), strength=np.full((n, K), float(self.sparsity)), backend=backend,
                         progress=progress, total_steps=int(self.n_iter) * (int(self.n_admm_iter) + 1) + 2)
        if lap_weight:
            try:
                state.laplacian = backend.laplacian(heat.laplacian, lap_weight, float(self.rho),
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
        self.regularization_ = state.strength[:, order]
        self.faces_ = faces
        self._U = U * (std / box)  # input units
        self.components_ = A.components_array(self._U)
        self.weights_ = A.weights_array(W)
        return self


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
