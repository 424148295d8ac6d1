"""The sparse methods of thesis chapter 5 on synthetic meshes with planted localized deformations."""

from __future__ import annotations

import numpy as np
import pytest

from qcore import QArray
from qcore.evaluation import error_curve
from qcore.kernels import admm as admm_kernels
from qcore.kernels.backend import CompiledBackend
from qcore.methods import SPARSE_METHODS, make_estimator
from qcore.operators import cotangent_laplacian
from qcore.quaternion import pure
from qcore.sparse_backend import REFERENCE
from qcore.sparse_estimator import FitState
from qcore.splocs import QSPLOCS, SPLOCS
from qcore.synthetic import planted_deformations

METHODS = sorted(SPARSE_METHODS)
KERNELS = ["compiled", "reference"]  # QSHAPE_KERNELS: the backends the sparse fits run on


@pytest.fixture(scope="module")
def planted():
    v, faces, masks = planted_deformations(40, regions=3, support_radius=0.3, direction="random", seed=0)
    return v, faces, masks


@pytest.fixture(scope="module")
def fitted(planted):
    v, faces, _ = planted
    return {name: make_estimator(name, 3, {"random_state": 0}).fit(v, faces) for name in METHODS}


def energy_fractions(components, masks):
    """(K, regions): the share of each component's squared norm inside each planted region."""
    c = (components**2).sum(axis=-1)
    return np.array([[c[k][m].sum() / c[k].sum() for m in masks] for k in range(len(c))])


@pytest.mark.parametrize("name", METHODS)
def test_planted_supports_are_recovered(fitted, planted, name):
    _, _, masks = planted
    frac = energy_fractions(fitted[name].components_, masks)
    best = frac.max(axis=1)
    assert np.all(best > 0.95), f"components spill out of the planted regions: {np.round(frac, 3)}"
    assert sorted(frac.argmax(axis=1)) == [0, 1, 2], "every planted region gets its own component"


@pytest.mark.parametrize("name", METHODS)
def test_admm_never_raises_the_objective(fitted, name):
    h = fitted[name].history_
    for prev, cur in zip(h, h[1:]):
        if prev["phase"] == cur["phase"] == "admm" and prev["outer"] == cur["outer"]:
            assert cur["total"] <= prev["total"] * (1 + 1e-9) + 1e-12, (prev, cur)
    assert h[-1]["total"] < h[0]["total"]


def objective(m, v, faces, components, weights) -> dict:
    """The terms of (5.1)/(5.6)/(5.12)/(5.20), in normalized units, of a fitted model's frames
    ``v`` at these components (K, n, 3|4) and weights (f, K) | (f, K, 4) in input units, with
    the model's final strengths and Laplacian weight: computed here, independently of the fit."""
    box, std = m.scale_, m.std_
    Y = (v - m.rest_shape_[None]) * box / std
    U = components * box / std  # (K, n, 3|4) in normalized units
    if isinstance(m, QSPLOCS):
        Uq = QArray.from_array(U).T  # (n, K)
        Wq = QArray.from_array(weights).T  # (K, f)
        data = (pure(Y).T - Uq @ Wq).norm2().sum()
    else:
        data = ((Y - np.einsum("fk,knc->fnc", weights, U)) ** 2).sum()
    norms = np.sqrt((U**2).sum(axis=-1)).T  # (n, K)
    sparsity = (m.regularization_ * norms).sum()
    lap = 0.0
    if m.laplacian_weight_:
        L = cotangent_laplacian((m.rest_shape_ - m.offset_) * box, faces)
        lap = 0.5 * m.laplacian_weight_ * sum(float(np.vdot(U[k], L @ U[k])) for k in range(len(U)))
    return {"data": float(data), "sparsity": float(sparsity), "laplacian": lap, "total": float(data + sparsity + lap)}


@pytest.mark.parametrize("name", METHODS)
def test_history_is_the_minimized_objective(fitted, planted, name):
    """Recompute the objective of (5.1)/(5.6)/(5.12)/(5.20) from the returned model, independently."""
    v, faces, _ = planted
    m = fitted[name]
    got = objective(m, v, faces, m.components_, m.weights_)
    last = m.history_[-1]
    np.testing.assert_allclose([last["data"], last["sparsity"], last["laplacian"]],
                               [got["data"], got["sparsity"], got["laplacian"]], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(last["total"], got["total"], rtol=1e-8)


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("name", ["splocs", "qsplocs", "splocs_lap", "qsplocs_combined"])
@pytest.mark.parametrize("admm_iterations", [1, 4])
def test_every_record_is_the_objective_at_the_iterate_it_records(planted, name, admm_iterations, kernels,
                                                                monkeypatch):
    """Each record's data, sparsity and Laplacian terms, recomputed from the components X, weights
    W and strengths at the moment of the record: ||Y - X W||^2, Σ Λ_ij ||x_ij|| and
    (λ1/2) tr(Xᵀ L X).  Every ADMM iteration is recorded at its result; the Laplacian term is
    carried over where a weight update leaves the components alone.  On either backend."""
    monkeypatch.setenv("QSHAPE_KERNELS", kernels)
    v, faces, _ = planted
    from qcore.splocs import _SparseComponents

    recorded = []
    record = _SparseComponents._record

    def capture(self, phase, X, W, state, *args, **kwargs):
        A = self._algebra
        assert state.backend.name == kernels
        data = float(np.sum((state.Y - X @ A.rmul_matrix(W)) ** 2))
        sparsity = float(np.vdot(state.strength, A.norms(X)))
        recorded.append((data, sparsity, A.columns(X).copy()))
        return record(self, phase, X, W, state, *args, **kwargs)

    monkeypatch.setattr(_SparseComponents, "_record", capture)
    params = {"random_state": 0, "n_iter": 3, "n_admm_iter": admm_iterations}
    m = make_estimator(name, 3, params).fit(v, faces)
    L = cotangent_laplacian((m.rest_shape_ - m.offset_) * m.scale_, faces)
    lap = [0.5 * m.laplacian_weight_ * float(np.vdot(C, L @ C)) for _, _, C in recorded]
    assert {h["phase"] for h in m.history_} == {"init", "weights", "admm", "final"}
    assert len(m.history_) == 3 * (admm_iterations + 1) + 2
    scale = max(h["total"] for h in m.history_)
    for got, (data, sparsity, _), energy in zip(m.history_, recorded, lap):
        np.testing.assert_allclose([got["data"], got["sparsity"], got["laplacian"]], [data, sparsity, energy],
                                   rtol=1e-9, atol=1e-11 * scale)


@pytest.mark.parametrize("cls", [SPLOCS, QSPLOCS])
def test_seeded_runs_are_reproducible_and_random_init_is_finite(planted, cls):
    v, faces, _ = planted
    a = cls(4, init="random", random_state=7, n_iter=2).fit(v, faces)
    b = cls(4, init="random", random_state=7, n_iter=2).fit(v, faces)
    c = cls(4, init="random", random_state=8, n_iter=2).fit(v, faces)
    np.testing.assert_array_equal(a.components_, b.components_)
    np.testing.assert_array_equal(a.weights_, b.weights_)
    assert np.isfinite(a.components_).all() and np.isfinite(a.weights_).all()
    assert not np.allclose(a.components_, c.components_)


@pytest.mark.parametrize("name", METHODS)
def test_weights_satisfy_the_constraint_and_projection_is_least_squares(fitted, planted, name):
    v, _, _ = planted
    m = fitted[name]
    w = m.weights_
    peak = np.sqrt((w**2).sum(axis=-1)).max(axis=0) if w.ndim == 3 else np.abs(w).max(axis=0)
    np.testing.assert_allclose(peak[peak > 0], 1.0)  # max |w_i| = 1 (5.2)
    lsq = m.transform(v)
    err = ((m.inverse_transform(lsq) - v) ** 2).sum()
    assert err <= ((m.inverse_transform(w) - v) ** 2).sum() + 1e-12
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert err <= ((m.inverse_transform(lsq + 1e-4 * rng.standard_normal(lsq.shape)) - v) ** 2).sum()
    curve = error_curve(m, v)
    assert curve.shape == (3,) and np.all(np.diff(curve) <= 1e-12)


def test_quaternion_components_beat_real_ones_on_rotations():
    """Rotating parts: QSPLOCS reconstructs a twisting tube better than SPLOCS at the same K."""
    from qcore.synthetic import articulated_tube

    v, faces = articulated_tube(30, n_around=12, n_along=24, joints=2, seed=3)
    q = QSPLOCS(4, random_state=0).fit(v, faces)
    r = SPLOCS(4, random_state=0).fit(v, faces)
    assert error_curve(q, v)[-1] < error_curve(r, v)[-1]


def test_laplacian_variants_are_smoother(planted):
    v, faces, _ = planted
    def energy(m):
        L = cotangent_laplacian(m.rest_shape_, faces)
        U = m.components_
        return sum(float(np.vdot(U[k], L @ U[k])) for k in range(len(U)))
    for plain, lap in (("splocs", "splocs_lap"), ("qsplocs", "qsplocs_lap")):
        a = make_estimator(plain, 3, {"random_state": 0}).fit(v, faces)
        b = make_estimator(lap, 3, {"random_state": 0, "laplacian": 50.0}).fit(v, faces)
        assert energy(b) < energy(a)


@pytest.mark.parametrize("kwargs, message", [
    ({"n_components": 0}, "n_components"),
    ({"sparsity": -1.0}, "sparsity"),
    ({"d_min": 0.7, "d_max": 0.6}, "d_min"),
    ({"rho": 0}, "rho"),
    ({"laplacian": "lots"}, "laplacian"),
    ({"init": "magic"}, "init"),
    ({"rest_shape": "middle"}, "rest_shape"),
    ({"n_admm_iter": 0}, "n_admm_iter"),
    ({"sparsity": np.inf}, "sparsity must be a finite non-negative number"),
    ({"d_max": np.inf}, "d_max must be a finite positive number"),
    ({"laplacian": np.nan}, "laplacian must be None, 'auto' .* or a finite positive number"),
    # beyond these, (2/ρ) Y W* overflows single precision or λ1 L + ρ I cannot be factorized
    ({"sparsity": 1e300}, r"sparsity must be between 0 and 1e\+08"),
    ({"rho": 1e-300}, r"rho must be between 1e-08 and 1e\+08"),
    ({"rho": 1e300}, r"rho must be between 1e-08 and 1e\+08"),
    ({"laplacian": 1e300}, r"laplacian must be at most 1e\+08"),
    ({"rest_shape": np.zeros((5, 2))}, r"rest_shape must be .* \(n, 3\) real positions, got an array of shape \(5, 2\)"),
    ({"rest_shape": np.zeros((625, 3), complex)}, "real positions, got an array of shape .* and dtype complex128"),
    ({"rest_shape": [[1, 2, 3], [1, 2]]}, "real positions, got a ragged list"),
    ({"rest_shape": np.full((625, 3), np.nan)}, "rest_shape positions: non-finite coordinate"),
    ({"rest_shape": np.zeros((7, 3))}, r"rest_shape positions have shape \(7, 3\), the frames \(625, 3\)"),
])
def test_bad_parameters_are_rejected(planted, kwargs, message):
    v, faces, _ = planted
    params = {"n_components": 3, **kwargs}
    with pytest.raises(ValueError, match=message):
        SPLOCS(**params).fit(v, faces)


def test_inputs_are_validated(planted):
    v, faces, _ = planted
    with pytest.raises(ValueError, match="faces"):
        SPLOCS(3).fit(v, None)
    with pytest.raises(ValueError, match="rest_shape frame index"):
        SPLOCS(3, rest_shape=99).fit(v, faces)
    m = SPLOCS(3, n_iter=1).fit(v, faces)
    with pytest.raises(ValueError, match="vertices"):
        m.transform(v[:, :10])
    with pytest.raises(ValueError, match="weights"):
        m.inverse_transform(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="energy fraction"):
        make_estimator("splocs", 0.9)
    with pytest.raises(ValueError, match="unknown parameter"):
        make_estimator("splocs", 3, {"laplacian": 1.0})


def _modulus(w):
    return np.sqrt((w**2).sum(axis=-1)) if w.ndim == 3 else np.abs(w)


@pytest.mark.parametrize("name", METHODS)
def test_training_weights_are_least_squares_unless_that_raises_the_objective(fitted, planted, name):
    """weights_ are least squares (5.26), each component's peak moved into it (5.2), when that
    does not raise the objective above the last ADMM iterate's; else they are the best fit
    under |w| <= 1 (no feasible perturbation fits better), with max|w_k| = 1.  The Laplacian
    variants are the second case here: least squares undoes the shrinkage of their components
    and the regularizers grow by more than the data term falls."""
    v, faces, _ = planted
    m = fitted[name]
    last_admm = [h for h in m.history_ if h["phase"] == "admm"][-1]["total"]
    assert m.history_[-1]["phase"] == "final" and m.history_[-1]["total"] <= last_admm * (1 + 1e-12)

    def error(w):
        return ((m.inverse_transform(w) - v) ** 2).sum()

    lsq = m.transform(v)
    peak = _modulus(lsq).max(axis=0)
    scale = peak[:, None, None]
    weights = lsq / (peak[None, :, None] if lsq.ndim == 3 else peak[None, :])
    least_squares = objective(m, v, faces, m.components_ * scale, weights)["total"]
    if least_squares <= last_admm:
        np.testing.assert_allclose(error(m.weights_), error(lsq), rtol=1e-8, atol=1e-14)
        return
    assert m.history_[-1]["total"] < least_squares
    w = m.weights_
    np.testing.assert_allclose(_modulus(w).max(axis=0), 1.0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        moved = w + 1e-3 * rng.standard_normal(w.shape)
        moved = moved / np.maximum(_modulus(moved), 1.0)[..., None] if w.ndim == 3 else np.clip(moved, -1.0, 1.0)
        assert error(w) <= error(moved) * (1 + 1e-9)


def test_static_frames_and_bad_seeds_are_rejected(planted):
    v, faces, _ = planted
    with pytest.raises(ValueError, match="do not move"):
        SPLOCS(2).fit(np.repeat(v[:1], 4, axis=0), faces)
    with pytest.raises(ValueError, match="random_state"):
        SPLOCS(2, random_state="abc").fit(v, faces)
    with pytest.raises(ValueError, match="normalize"):
        SPLOCS(2, normalize="no").fit(v, faces)
    assert make_estimator("splocs", np.int64(2)).n_components == 2


@pytest.mark.parametrize("cls", [SPLOCS, QSPLOCS])
@pytest.mark.parametrize("laplacian, rho, sparsity", [(1e8, 1e-8, 1e8), (1e8, 1e8, 0.0), (None, 1e-8, 1e8)])
def test_the_corners_of_the_parameter_range_stay_finite(cls, laplacian, rho, sparsity):
    v, faces, _ = planted_deformations(12, nx=10, ny=10, seed=1)
    m = cls(3, laplacian=laplacian, rho=rho, sparsity=sparsity, n_iter=2, n_admm_iter=3).fit(v, faces)
    assert np.isfinite([h["total"] for h in m.history_]).all() and np.isfinite(m.components_).all()


def test_rest_shape_given_as_positions_is_that_frame(planted):
    v, faces, _ = planted
    by_index = SPLOCS(3, n_iter=2, n_admm_iter=5, rest_shape=-3).fit(v, faces)
    by_positions = SPLOCS(3, n_iter=2, n_admm_iter=5, rest_shape=v[-3].tolist()).fit(v, faces)
    np.testing.assert_array_equal(by_positions.components_, by_index.components_)
    np.testing.assert_array_equal(by_positions.rest_shape_, v[-3])
    from qcore.shape_space import ShapeSpace

    space = ShapeSpace.from_model("splocs", by_positions)  # the positions are its rest_shape, not a parameter
    assert space.params["rest_shape"] == "positions"
    np.testing.assert_array_equal(space.rest_shape, v[-3])


@pytest.mark.parametrize("rest, frame", [("first", 0), (9, 9), (-1, 39)])
def test_cross_validation_folds_subtract_the_sequence_rest_frame(planted, rest, frame):
    """Every fold's fit subtracts the frame the full fit does, held out or not, not the fold's own
    first or rest_shape-th frame (a fold of 40 frames in 4 holds 30: index 39 is not in it)."""
    from qcore.evaluation import error_curves

    seen = []

    class Recording(SPLOCS):
        def fit(self, vertices, faces, progress=None):
            super().fit(vertices, faces, progress)
            seen.append(self.rest_shape_)
            return self

    v, faces, _ = planted
    curves = error_curves(Recording(3, n_iter=1, n_admm_iter=2, rest_shape=rest), v, faces, folds=4)
    assert len(seen) == 4 and all(np.array_equal(r, v[frame]) for r in seen)
    assert np.isfinite(curves["test_erms"]).all()
    seen.clear()
    error_curves(Recording(3, n_iter=1, n_admm_iter=2, rest_shape="mean"), v, faces, folds=4)
    assert all(not np.allclose(r, v.mean(axis=0)) for r in seen)  # each fold's own mean


@pytest.mark.parametrize("cls", [SPLOCS, QSPLOCS])
def test_zero_frames_and_bad_masses(planted, cls):
    v, faces, _ = planted
    m = cls(3, n_iter=1, n_admm_iter=2).fit(v, faces)
    weights = m.transform(v[:2])[:0]
    assert weights.shape == (0, 3) + ((4,) if cls is QSPLOCS else ())
    assert m.inverse_transform(weights).shape == (0, v.shape[1], 3)
    with pytest.raises(ValueError, match=r"masses must have shape \(625,\)"):
        m.e_sparsity(np.ones(5))
    with pytest.raises(ValueError, match="not all zero"):
        m.e_sparsity(np.zeros(v.shape[1]))


@pytest.mark.parametrize("name", ["splocs", "qsplocs", "qsplocs_combined"])
def test_error_curve_from_small_matrices_matches_reconstructions(fitted, planted, name):
    from qcore.metrics import e_rms

    v, _, _ = planted
    m = fitted[name]
    direct = np.array([e_rms(v, rec) for rec in m.reconstructions_by_rank(v)])
    np.testing.assert_allclose(error_curve(m, v), direct, rtol=1e-8)


@pytest.fixture
def sparse_sums(monkeypatch):
    """Per shrink of the ADMM, in order: did it give the quadratic sum of the recorded objective
    itself (True), or leave it to the Gram matrix (False)."""
    paths = []
    real_shrink = admm_kernels.shrink

    def recording_shrink(*args, **kwargs):
        sums = real_shrink(*args, **kwargs)
        paths.append(sums.quadratic is not None)
        return sums

    monkeypatch.setattr(admm_kernels, "shrink", recording_shrink)
    return paths


# the backends the transcriptions check, with their tolerances: the reference backend and the
# compiled one in double precision are the algorithm to rounding; the compiled one in the fits'
# single precision (U-step, Laplacian substitution) agrees to 1e-6 of the largest entry
BACKENDS = {"reference": (lambda: REFERENCE, 1e-9, 1e-11),
            "compiled-double": (lambda: CompiledBackend(np.float64, np.float64), 1e-9, 1e-11),
            "compiled": (lambda: CompiledBackend(), 1e-6, 1e-6)}


def fit_state(backend, Y, strength, W, ywt, laplacian=None):
    """The state an ADMM run reads, as a fit's weight update leaves it."""
    return FitState(Y=Y, yy=float(np.vdot(Y, Y)), strength=strength, backend=backend, laplacian=laplacian,
                    outer=1, ywt=ywt, wwt=W @ (W.H if isinstance(W, QArray) else W.T))


@pytest.mark.parametrize("backend_name", sorted(BACKENDS))
@pytest.mark.parametrize("laplacian", [None, 2.5])
def test_admm_matches_a_direct_transcription_of_algorithms_4_and_5(planted, laplacian, backend_name, monkeypatch,
                                                                   sparse_sums):
    """The buffered ADMM on the components, on each backend, gives what Algorithm 4 (plain) or 5
    (with the Laplacian) give written out step by step with numpy and SciPy's sparse solve."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    make_backend, rtol, atol = BACKENDS[backend_name]
    backend = make_backend()

    v, faces, _ = planted
    f, n, _ = v.shape
    K, rho, iterations = 3, 7.0, 6
    rng = np.random.default_rng(4)
    Y = (v - v[0]).reshape(f, -1).T.copy()  # (3n, f), rows vertex-major xyz
    U0, W = rng.standard_normal((3 * n, K)), rng.uniform(-1, 1, (K, f))
    strength = rng.uniform(0.02, 0.2, (n, K))  # groups of several components at a vertex survive the prox
    L = cotangent_laplacian(v[0], faces)

    model = SPLOCS(K, rho=rho, n_admm_iter=iterations, laplacian=laplacian)
    model.history_ = []
    state = fit_state(backend, Y, strength, W, Y @ W.T,
                      None if laplacian is None else backend.laplacian(L, laplacian, rho))
    got = model._admm(U0.copy(), W, state).copy()
    again = model._admm(U0.copy(), W, state)  # a second run in the same (reused) buffers
    np.testing.assert_array_equal(again, got)

    def prox(X):  # (5.4)/(5.19): group soft-threshold with threshold λ Λ / ρ per vertex and component
        G = X.reshape(n, 3, K)
        norm = np.linalg.norm(G, axis=1, keepdims=True)
        return (G * np.maximum(1 - strength[:, None, :] / rho / np.maximum(norm, 1e-300), 0)).reshape(X.shape)

    D, VD = U0.copy(), np.zeros_like(U0)
    E, VE = U0.copy(), np.zeros_like(U0)
    A_lap = None if laplacian is None else sp.csc_matrix(laplacian * L + rho * sp.identity(n))
    for _ in range(iterations):
        if A_lap is None:  # Algorithm 4: (5.10), (5.11), dual update
            U = (2 * Y @ W.T + rho * (D - VD)) @ np.linalg.inv(2 * W @ W.T + rho * np.eye(K))
            D = prox(U + VD)
            VD = VD + U - D
        else:  # Algorithm 5: (5.16), (5.18), (5.19), dual updates
            U = (2 * Y @ W.T + rho * (D - VD + E - VE)) @ np.linalg.inv(2 * W @ W.T + 2 * rho * np.eye(K))
            D = (rho * sla.spsolve(A_lap, (U + VD).reshape(n, 3 * K))).reshape(3 * n, K)
            E = prox(U + VE)
            VD, VE = VD + U - D, VE + U - E
    expected = D if A_lap is None else E
    np.testing.assert_allclose(got, expected, rtol=rtol, atol=atol * np.abs(expected).max())
    # the history records the objective at the returned iterate: here the last shrink's result is
    # sparse (the compiled shrink's own products) without the Laplacian, dense (the Gram matrix) with it
    compiled = backend.name == "compiled"
    assert sparse_sums[-1] == (laplacian is None) if compiled else not sparse_sums
    norms = np.linalg.norm(got.reshape(n, 3, K), axis=1)
    C = got.reshape(n, 3 * K)
    lap = 0.0 if A_lap is None else 0.5 * laplacian * float(np.vdot(C, L @ C))
    objective = [((Y - got @ W) ** 2).sum(), (strength * norms).sum(), lap]
    last = model.history_[-1]
    assert last["phase"] == "admm"
    np.testing.assert_allclose([last["data"], last["sparsity"], last["laplacian"]], objective, rtol=1e-9)
    explained = state.yy - objective[0]  # 2 <X, Y W*> - <X* X, W W*>, small next to ||Y||^2 here
    np.testing.assert_allclose(state.yy - last["data"], explained, rtol=1e-8)
    # with every result counted as dense, the Gram matrix gives each quadratic term: the same
    monkeypatch.setattr(admm_kernels, "MAX_SPARSE_FRACTION", {3: -1.0, 4: -1.0})
    state.shrink_quadratic = False
    del sparse_sums[:]
    model._admm(U0.copy(), W, state)
    assert not any(sparse_sums) and (len(sparse_sums) == iterations if compiled else not sparse_sums)
    dense = model.history_[-1]
    np.testing.assert_allclose(state.yy - dense["data"], explained, rtol=1e-8)


@pytest.mark.parametrize("backend_name", sorted(BACKENDS))
def test_quaternion_admm_matches_a_direct_transcription_of_algorithm_6(planted, backend_name, sparse_sums):
    """QSPLOCS_lap's ADMM on the components against Algorithm 6 written with quaternion matrices
    (QArray products, the inverse through the complex adjoint) and SciPy's sparse solve."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    from qcore.quaternion import complex_adjoint, random_unit_quaternions

    make_backend, rtol, atol = BACKENDS[backend_name]
    backend = make_backend()

    v, faces, _ = planted
    f, n, _ = v.shape
    K, rho, lam1, iterations = 3, 7.0, 2.5, 6
    rng = np.random.default_rng(5)
    Yq = pure((v - v[0]).transpose(1, 0, 2))  # (n, f) pure quaternions
    Wq = random_unit_quaternions((K, f), rng)
    Uq = QArray.from_components(*rng.standard_normal((4, n, K)))
    strength = rng.uniform(0.02, 0.2, (n, K))  # groups of several components at a vertex survive the prox
    L = cotangent_laplacian(v[0], faces)

    def real(q):  # the estimator's (n, 4K) layout: the four parts side by side
        return np.concatenate([q.w, q.x, q.y, q.z], axis=1)

    def quaternion(X):
        return QArray.from_components(*np.split(X, 4, axis=1))

    model = QSPLOCS(K, rho=rho, n_admm_iter=iterations, laplacian=lam1, support_maps=False)
    model.history_ = []
    Y = real(Yq)
    state = fit_state(backend, Y, strength, Wq, real(Yq @ Wq.H), backend.laplacian(L, lam1, rho))
    got = quaternion(model._admm(real(Uq), Wq, state))
    if backend.name == "compiled":  # the last result is sparse: the history's quadratic term is the shrink's
        assert sparse_sums[-1]

    chi = complex_adjoint(Wq @ Wq.H * 2.0 + QArray(2 * rho * np.eye(K, dtype=complex)))
    inv = np.linalg.inv(chi)
    system_inverse = QArray(inv[:K, :K], inv[:K, K:])
    A_lap = sp.csc_matrix(lam1 * L + rho * sp.identity(n))

    def prox(X):  # (5.11)/(5.23): the quaternion soft-threshold on each entry's modulus
        factor = np.maximum(1 - strength / rho / np.maximum(abs(X), 1e-300), 0)
        return X * factor

    D, E = Uq.copy(), Uq.copy()
    VD, VE = QArray(np.zeros((n, K), complex)), QArray(np.zeros((n, K), complex))
    for _ in range(iterations):
        U = (Yq @ Wq.H * 2.0 + (D - VD + E - VE) * rho) @ system_inverse  # (5.22)
        D = quaternion(rho * sla.spsolve(A_lap, real(U + VD)))  # (5.18), the four parts at once
        E = prox(U + VE)
        VD, VE = VD + U - D, VE + U - E
    np.testing.assert_allclose(real(got), real(E), rtol=rtol, atol=atol * np.abs(real(E)).max())
    # the history records the objective at the returned iterate
    C = real(got)
    objective = [(Yq - got @ Wq).norm2().sum(), (strength * abs(got)).sum(), 0.5 * lam1 * float(np.vdot(C, L @ C))]
    last = model.history_[-1]
    assert last["phase"] == "admm"
    np.testing.assert_allclose([last["data"], last["sparsity"], last["laplacian"]], objective, rtol=1e-9)
    explained = state.yy - objective[0]  # 2 <X, Y W*> - <X* X, W W*>, small next to ||Y||^2 here
    np.testing.assert_allclose(state.yy - last["data"], explained, rtol=1e-8)


@pytest.mark.parametrize("cls", [SPLOCS, QSPLOCS])
def test_weight_update_products_give_the_same_objective(planted, cls):
    """After a weight update the data term comes from its U* U and U* Y (<U, Y W*> = <U* Y, W>),
    not from products of the big matrices: both ways agree."""
    v, faces, _ = planted
    model = cls(3, random_state=1)
    A = model._algebra
    rng = np.random.default_rng(2)
    n = v.shape[1]
    Y = A.data((v - v[0]) * 3.0)
    U, W = A.random(n, 3, rng), A.small_random(3, v.shape[0], rng)
    state = FitState(Y=Y, yy=A.inner(Y, Y), strength=rng.uniform(0.5, 2.0, (n, 3)), backend=REFERENCE, outer=1)
    model.history_ = []
    W, products = model._update_weights(Y, U, W)
    model._record("weights", U, W, state, products=products)
    model._record("weights", U, W, state)
    with_products, direct = model.history_
    for term in ("data", "sparsity", "total"):
        np.testing.assert_allclose(with_products[term], direct[term], rtol=1e-10)
    assert direct["data"] > 0.01 * state.yy  # a real fit residual, not a cancellation


@pytest.mark.parametrize("name", METHODS)
def test_the_final_step_never_raises_the_objective_with_more_components_than_frames(name):
    """9 frames, K = 20: least squares (5.26) on nearly collinear components gives huge weights of
    opposite signs, moved into the components by (5.2); the final step keeps the objective at
    most the last ADMM iterate's and the components within a small multiple of the data."""
    v, faces, _ = planted_deformations(9, regions=3, direction="random", seed=0)
    m = make_estimator(name, 20, {"random_state": 0}).fit(v, faces)
    last_admm = [h for h in m.history_ if h["phase"] == "admm"][-1]["total"]
    assert m.history_[-1]["phase"] == "final"
    assert m.history_[-1]["total"] <= last_admm * (1 + 1e-9), (m.history_[-1], last_admm)
    Y = (v - m.rest_shape_[None]) * m.scale_ / m.std_
    U = m.components_ * m.scale_ / m.std_
    assert np.abs(U).max() <= 2 * np.abs(Y).max()
    assert np.isfinite(m.weights_).all() and _modulus(m.weights_).max() <= 1 + 1e-12


def two_pieces(frames=12):
    """Two separate grids, 3 apart, each with one planted bump moving with its own weights:
    (vertices, faces, vertices of the first piece)."""
    va, fa, _ = planted_deformations(frames, regions=1, nx=12, ny=12, seed=1)
    vb, fb, _ = planted_deformations(frames, regions=1, nx=12, ny=12, seed=2)
    n = va.shape[1]
    return np.concatenate([va, vb + np.array([3.0, 0.0, 0.0])], axis=1), np.concatenate([fa, fb + n]), n


@pytest.mark.parametrize("name", METHODS)
def test_support_maps_do_not_reach_another_piece(name):
    """The distances from a centre to the other piece are inf, so Λ (5.5) has the full strength λ
    there (as everywhere for the Laplacian variants), and with support maps and no Laplacian
    term the components centred on one piece are exactly zero on the other (with finite
    distances there, e.g. 0, the first piece's component picks up the second's bump).  The
    Laplacian term of (5.12)/(5.20) is quadratic, so it rewards splitting a deformation between
    components whose weights correlate: there a component may keep entries on the other piece,
    penalized by the full λ like any entry beyond d_max."""
    v, faces, n = two_pieces()
    m = make_estimator(name, 2, {"random_state": 0}).fit(v, faces)
    first = m.centres_ < n
    assert sorted(first) == [False, True], "one component centred on each piece"
    other = np.where(first[None, :], np.arange(len(v[0]))[:, None] >= n, np.arange(len(v[0]))[:, None] < n)  # (n, K)
    np.testing.assert_array_equal(m.regularization_[other], float(m.sparsity))
    if name in ("splocs", "qsplocs"):
        norms = np.sqrt((m.components_**2).sum(axis=-1)).T  # (n, K)
        assert np.all(norms[other] == 0.0) and np.all(norms[~other].max(axis=0) > 0)
