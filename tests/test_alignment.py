"""The ``align`` option of every method (issue 25, "Alignment and connected pieces").

``align="rigid"`` aligns every frame rigidly (Kabsch, a proper rotation and a translation) to the
rest frame before fitting, keeps the motions in the model, model.npz and result.json's artifacts,
and puts them back in ``inverse_transform``, ``ShapeSpace.decode`` and the glTF animation (the
root node's rotation and translation channels).
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qcore import synthetic as S
from qcore.gltf_quaternion import decode_quaternion_frames
from qcore.gltf_read import read_basis_frames, read_gltf
from qcore.gltf_write import write_basis_glb
from qcore.io import ReadLimits
from qcore.methods import METHODS, SPARSE_METHODS, make_estimator, method_parameters
from qcore.rigid import kabsch, move, rotation_quaternions_xyzw, unmove
from qcore.shape_space import ShapeSpace
from service_helpers import decompose_locally, local_client, npz_bytes, wait_for_job

FAST_SPARSE = {"n_iter": 2, "n_admm_iter": 5}


def _motions(frames, seed, scale=5.0):
    """Large random rigid motions: Haar rotations and translations of ``scale`` times the mesh size."""
    R = Rotation.random(frames, random_state=seed).as_matrix()
    t = scale * np.random.default_rng(seed).standard_normal((frames, 3))
    return R, t


def _still(vertices):
    """The sequence with its own global motion removed: every frame Kabsch-aligned to frame 0, so
    that aligning it again changes nothing (the motion-free reference of the comparisons)."""
    return unmove(vertices, *kabsch(vertices, vertices[0]))


def _erms(a, b):
    return float(np.sqrt(((a - b) ** 2).sum(-1).mean()))


# ------------------------------------------------------------------------------------------------
# (1) Kabsch


def test_kabsch_recovers_a_known_motion():
    rng = np.random.default_rng(0)
    P = rng.standard_normal((50, 3))
    R, t = _motions(7, 1)
    Q = move(np.broadcast_to(P, (7, 50, 3)), R, t)
    R_est, t_est = kabsch(Q, P)
    assert np.abs(R_est - R).max() < 1e-10 and np.abs(t_est - t).max() < 1e-10
    assert np.allclose(np.linalg.det(R_est), 1.0, atol=1e-12)
    # one frame, and weights (any positive weights recover an exact motion)
    R1, t1 = kabsch(Q[3], P, weights=rng.uniform(0.1, 2.0, 50))
    assert np.abs(R1 - R[3]).max() < 1e-10 and np.abs(t1 - t[3]).max() < 1e-10


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    P = rng.standard_normal((40, 3))
    mirrored = P * np.array([1.0, 1.0, -1.0])  # no proper rotation maps P onto it exactly
    R, t = kabsch(np.stack([mirrored, -P]), P)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-12)
    assert np.allclose(np.einsum("fab,fcb->fac", R, R), np.eye(3), atol=1e-12)
    # still the best proper rotation: no random proper rotation does better
    best = ((P @ R[0].T + t[0] - mirrored) ** 2).sum()
    for Rr in Rotation.random(200, random_state=3).as_matrix():
        Y = P @ Rr.T
        assert ((Y - Y.mean(0) + mirrored.mean(0) - mirrored) ** 2).sum() >= best - 1e-9


def test_kabsch_weights_are_masses():
    """Weighted Kabsch minimizes the weighted error: vertices of zero weight do not pull."""
    rng = np.random.default_rng(4)
    P = rng.standard_normal((30, 3))
    R, t = _motions(1, 5)
    Q = move(P[None], R, t)[0]
    Q[:10] += 3.0 * rng.standard_normal((10, 3))  # outliers
    w = np.r_[np.full(10, 1e-12), np.ones(20)]
    R_w, t_w = kabsch(Q, P, w)
    assert np.abs(R_w - R[0]).max() < 1e-9 and np.abs(t_w - t[0]).max() < 1e-9


def test_rotation_quaternions_match_the_matrices():
    R = Rotation.random(20, random_state=6).as_matrix()
    q = rotation_quaternions_xyzw(R)
    assert np.allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)
    assert (q[:, 3] >= 0).all()


# ------------------------------------------------------------------------------------------------
# (2) PCA / QPCA on a moving sequence


@pytest.fixture(scope="module")
def moving_tube():
    V, F = S.articulated_tube(frames=24, n_along=20, seed=1)
    X = _still(V)
    R, t = _motions(len(X), 7)
    return X, move(X, R, t), F, (R, t)


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_rigid_alignment_restores_the_motion_free_error(moving_tube, method):
    """With align=rigid, K components reconstruct the ORIGINAL moving frames (inverse_transform of
    transform, motions put back) exactly as well as align=none does the motion-free sequence;
    align=none on the moving frames needs many more components for that error."""
    X, Vm, F, _ = moving_tube
    K = 5
    still = make_estimator(method, K).fit(X, F)
    e_still = _erms(still.inverse_transform(still.transform(X), still.frame_centroids(X)), X)
    aligned = make_estimator(method, K, {"align": "rigid"}).fit(Vm, F)
    rec = aligned.inverse_transform(aligned.transform(Vm), aligned.frame_centroids(Vm), aligned.frame_motions(Vm))
    e_aligned = _erms(rec, Vm)
    assert e_still > 1e-4  # K components do not hold everything: the comparison is about the error
    assert abs(e_aligned - e_still) <= 1e-9 * max(1.0, e_still), (e_aligned, e_still)
    # the fitted motions are those of the training frames, and the training weights agree with transform
    assert np.abs(aligned.transform(Vm) - aligned.weights_).max() < 1e-9
    R, t = aligned.motions_
    assert np.allclose(np.linalg.det(R), 1.0) and R.shape == (len(Vm), 3, 3) and t.shape == (len(Vm), 3)
    # align=none on the moving frames: the same K is far worse, and it needs many more components
    plain = make_estimator(method, None).fit(Vm, F)
    curve = [_erms(plain.reconstruct(Vm, k), Vm) for k in range(1, plain.n_components_ + 1)]
    assert curve[K - 1] > 3 * e_still
    needed = next(k for k, e in enumerate(curve, 1) if e <= e_still * (1 + 1e-6))
    # QPCA's subspace is invariant to right-multiplying frames by unit quaternions, which imitates
    # rotations (4.27): it suffers less from the motion than PCA, but still needs more components
    assert needed >= (2 * K if method == "pca" else K + 3), (needed, curve[:12])


def test_mass_weighted_fits_align_by_mass_weighted_kabsch(moving_tube):
    """With mass weighting the frames are aligned by the masses (what the fit minimizes): a
    sequence still in that sense, moved, gives the still sequence's mass-weighted error curve."""
    from qcore.evaluation import error_curve
    from qcore.preprocessing import vertex_masses

    X, _, F, _ = moving_tube
    m = vertex_masses("median", X, F)
    Xw = unmove(X, *kabsch(X, X[0], m))
    Vw = move(Xw, *_motions(len(X), 17))
    still = make_estimator("pca", 5, {"mass": "median"}).fit(Xw, F)
    aligned = make_estimator("pca", 5, {"mass": "median", "align": "rigid"}).fit(Vw, F)
    assert np.allclose(error_curve(aligned, Vw), error_curve(still, Xw), rtol=1e-8)
    assert np.allclose(aligned.masses_, m)


def test_reconstructions_and_error_curves_are_in_the_input_pose(moving_tube):
    from qcore.evaluation import error_curve, error_curves

    X, Vm, F, _ = moving_tube
    model = make_estimator("pca", 6, {"align": "rigid"}).fit(Vm, F)
    by_rank = list(model.reconstructions_by_rank(Vm))
    assert _erms(by_rank[-1], Vm) == pytest.approx(_erms(model.reconstruct(Vm), Vm), rel=1e-12)
    direct = error_curve(model, Vm)
    gram = error_curves(make_estimator("pca", 6, {"align": "rigid"}), Vm, F, model=model)["train_erms"]
    assert np.allclose(direct, gram, rtol=1e-7)
    still = error_curve(make_estimator("pca", 6).fit(X, F), X)
    assert np.allclose(direct, still, rtol=1e-7)


def test_new_frames_are_aligned_and_their_motion_restored(moving_tube):
    """transform of moved copies of training frames gives the same weights; frame_motions gives the
    moves back, and inverse_transform with them gives the copies."""
    X, Vm, F, _ = moving_tube
    model = make_estimator("qpca", 8, {"align": "rigid"}).fit(Vm, F)
    R2, t2 = _motions(len(Vm), 11)
    moved = move(Vm, R2, t2)
    assert np.abs(model.transform(moved) - model.weights_).max() < 1e-8
    rec = model.inverse_transform(model.transform(moved), model.frame_centroids(moved), model.frame_motions(moved))
    assert _erms(rec, moved) == pytest.approx(_erms(model.reconstruct(Vm), Vm), rel=1e-8)


# ------------------------------------------------------------------------------------------------
# (3) sparse components stay local on a moving sequence


def _localization(model, masks) -> float:
    """Mean over components of the largest fraction of its energy inside one planted support."""
    energy = (np.asarray(model.components_) ** 2).sum(-1)  # (K, n)
    inside = (energy[:, None, :] * masks[None]).sum(-1) / energy.sum(-1, keepdims=True)  # (K, regions)
    return float(inside.max(axis=1).mean())


@pytest.mark.parametrize("method", ["splocs", "qsplocs"])
def test_sparse_components_stay_local_with_alignment(method):
    V, F, masks = S.planted_deformations(frames=24, regions=3, nx=18, ny=18, direction="random", amplitude=0.3, seed=3)
    X = _still(V)
    R, t = _motions(len(X), 13, scale=3.0)
    Vm = move(X, R, t)
    params = {**FAST_SPARSE, "random_state": 0}
    still = _localization(make_estimator(method, 3, params).fit(X, F), masks)
    aligned_model = make_estimator(method, 3, {**params, "align": "rigid"}).fit(Vm, F)
    aligned = _localization(aligned_model, masks)
    moving = _localization(make_estimator(method, 3, params).fit(Vm, F), masks)
    assert still > 0.8, still
    assert aligned >= still - 0.02, (aligned, still)
    assert moving < still - 0.2, (moving, still)
    # the training frames come back in their pose
    rec = aligned_model.inverse_transform(aligned_model.weights_, aligned_model.motions_)
    same = make_estimator(method, 3, params).fit(X, F)
    # not the same fit to rounding: the box of section 5.6 is per axis, so the global pose of the
    # aligned frames (frame 0's) changes the scaling a little
    assert _erms(rec, Vm) <= 1.25 * _erms(same.inverse_transform(same.weights_), X)


# ------------------------------------------------------------------------------------------------
# (4) model.npz, decode and the glTF files


@pytest.mark.parametrize("method", ["pca", "qpca", "splocs_combined", "qsplocs"])
def test_model_npz_and_gltf_round_trip(tmp_path, moving_tube, method):
    X, Vm, F, _ = moving_tube
    sparse = method in SPARSE_METHODS
    model = make_estimator(method, 6, {"align": "rigid", **(FAST_SPARSE if sparse else {})}).fit(Vm, F)
    c = None if sparse else model.centroids_
    exact = (model.inverse_transform(model.weights_, model.motions_) if sparse
             else model.inverse_transform(model.weights_, c, model.motions_))
    space = ShapeSpace.from_model(method, model, faces=F)
    space.save(tmp_path / "model.npz")
    loaded = ShapeSpace.load(tmp_path / "model.npz")
    assert loaded.align == "rigid" and np.array_equal(loaded.rotations, model.rotations_)
    assert np.abs(loaded.decode(model.weights_, c, loaded.motions) - exact).max() < 1e-10
    enc = loaded.encode(Vm)  # least squares for the sparse methods (their weights_ may be bounded ones)
    projected = (model.inverse_transform(model.transform(Vm), model.frame_motions(Vm)) if sparse else
                 model.inverse_transform(model.transform(Vm), model.frame_centroids(Vm), model.frame_motions(Vm)))
    assert np.abs(loaded.decode(enc.weights, enc.centroids, enc.motions) - projected).max() < 1e-8
    assert enc.e_rms == pytest.approx(_erms(projected, Vm), rel=1e-8)
    with pytest.raises(ValueError, match="proper rotation"):
        loaded.decode(model.weights_, c, (-loaded.rotations, loaded.translations))

    # basis.glb: the root node's animated rotation and translation times the morphed mesh
    glb = tmp_path / "basis.glb"
    write_basis_glb(glb, loaded, model.weights_, c, motions=loaded.motions)
    scale = np.abs(Vm).max()
    assert np.abs(read_basis_frames(glb) - exact).max() < 1e-5 * scale
    frames, faces, _ = read_gltf(glb, ReadLimits())  # the upload reader: any glTF's animated node chain
    assert np.array_equal(faces, F) and np.abs(frames - exact).max() < 1e-5 * scale
    doc = json.loads(glb.read_bytes()[20:20 + int.from_bytes(glb.read_bytes()[12:16], "little")])
    paths = {ch["target"]["path"] for ch in doc["animations"][0]["channels"]}
    assert {"rotation", "translation", "weights"} <= paths
    if space.quaternion:
        q = tmp_path / "basis.quaternion.glb"
        from qcore.gltf_quaternion import write_quaternion_glb

        write_quaternion_glb(q, loaded, model.weights_, c, motions=loaded.motions)
        assert np.abs(decode_quaternion_frames(q) - exact).max() < 1e-3 * scale  # 16-bit integers


@pytest.mark.parametrize("method", ["pca", "qsplocs"])
def test_gltf_with_motions_validates_and_replays_in_three(tmp_path, moving_tube, method):
    """The Khronos validator finds nothing wrong with the rotation channel, and three.js's
    GLTFLoader replays the same world positions as read_basis_frames: the original moving frames."""
    import shutil
    import subprocess

    from conftest import REPO, require

    tools = REPO / "tools" / "gltf"
    require(shutil.which("node") is not None and (tools / "node_modules" / "three").is_dir()
            and (tools / "node_modules" / "gltf-validator").is_dir(),
            "Node.js and tools/gltf/node_modules (npm ci --prefix tools/gltf) run the validator and three.js")
    X, Vm, F, _ = moving_tube
    sparse = method in SPARSE_METHODS
    model = make_estimator(method, 4, {"align": "rigid", **(FAST_SPARSE if sparse else {})}).fit(Vm, F)
    space = ShapeSpace.from_model(method, model, faces=F)
    c = None if sparse else model.centroids_
    exact = space.decode(model.weights_, c, space.motions)
    paths = {}
    for compact in (None, "quantized"):
        paths[compact] = tmp_path / f"{method}-{compact or 'plain'}.glb"
        write_basis_glb(paths[compact], space, model.weights_, c, compact=compact, motions=space.motions)
    proc = subprocess.run(["node", str(tools / "check.mjs"), "--frames", *map(str, paths.values())],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reports = {item["file"]: item for item in json.loads(proc.stdout)["files"]}
    for compact, path in paths.items():
        report = reports[str(path)]
        v = report["validator"]
        assert v["errors"] == 0 and v["warnings"] == 0, [m for m in v["messages"] if m["severity"] <= 1]
        three = report["three"]
        assert three["ok"], three.get("error")
        assert any(t.endswith(".quaternion") for t in three["tracks"]), three["tracks"]
        replayed = np.asarray(three["frames"], dtype=float).reshape(len(three["frames"]), -1, 3)
        ours = read_basis_frames(path)
        scale = np.abs(Vm).max()
        assert np.abs(replayed - ours).max() < 1e-6 * scale
        assert np.abs(ours - exact).max() < (1e-5 if compact is None else 1e-2) * scale


def test_align_none_is_unchanged(moving_tube, tmp_path):
    """align="none" (the default) fits exactly what the estimators fitted before the option: the
    same numbers as an explicit "none", no motions, and model.npz without alignment arrays."""
    X, Vm, F, _ = moving_tube
    for method in METHODS:
        assert "align" in method_parameters(method)
        params = FAST_SPARSE if method in SPARSE_METHODS else {}
        default = make_estimator(method, 3, {**params, "random_state": 0} if params else {}).fit(Vm, F)
        explicit = make_estimator(method, 3, {**params, "align": "none", **({"random_state": 0} if params else {})}).fit(Vm, F)
        assert default.align == "none" and default.motions_ is None
        assert np.array_equal(default.components_, explicit.components_)
        assert np.array_equal(default.weights_, explicit.weights_)
        space = ShapeSpace.from_model(method, default, faces=F)
        assert not {"reference", "rotations", "translations"} & set(space.to_arrays())
        with pytest.raises(ValueError, match="align='none'"):
            space.decode(default.weights_, None, (np.eye(3)[None].repeat(len(Vm), 0), np.zeros((len(Vm), 3))))


def test_bad_align_values():
    for value in ("affine", 1, None, True):
        with pytest.raises(ValueError, match="align must be one of"):
            make_estimator("pca", 2, {"align": value})._check_params()
        with pytest.raises(ValueError, match="align must be one of"):
            make_estimator("splocs", 2, {"align": value})._check_params()
    with pytest.raises(ValueError, match="needs \\(frames, n, 3\\) positions"):
        make_estimator("qpca", 2, {"align": "rigid"}).fit(np.random.default_rng(0).standard_normal((5, 8, 4)))


# ------------------------------------------------------------------------------------------------
# (5) the CLI and the API


def test_cli_decompose_align_rigid(tmp_path, moving_tube):
    """`qshape decompose --align rigid`: result.json records it, the motions are artifacts, and
    model.npz + weights.npy + centroids.npy + the motions decode the input back (K = frames: exact)."""
    X, Vm, F, _ = moving_tube
    data = npz_bytes(Vm.astype(np.float32), F)
    K = len(Vm)
    result, _ = decompose_locally(tmp_path, data, "moving.npz", ["--method", "pca", "-k", str(K), "--align", "rigid"])
    assert result["params"]["align"] == "rigid"
    assert result["alignment"]["align"] == "rigid" and result["alignment"]["max_rotation_degrees"] > 30
    out = max(tmp_path.glob("decompose-*"))
    space = ShapeSpace.load(out / "model.npz")
    w, c = np.load(out / "weights.npy"), np.load(out / "centroids.npy")
    R, t = np.load(out / "rotations.npy").astype(float), np.load(out / "translations.npy").astype(float)
    R = np.linalg.svd(R)[0] @ np.linalg.svd(R)[2]  # float32 file: re-orthonormalize
    frames = space.decode(w, c, (R, t))
    v32 = Vm.astype(np.float32).astype(float)
    assert np.abs(frames - v32).max() < 1e-4 * np.abs(v32).max()
    glb_frames, _, _ = read_gltf(out / "basis.glb", ReadLimits())
    assert np.abs(glb_frames - v32).max() < 1e-4 * np.abs(v32).max()
    plain, _ = decompose_locally(tmp_path, data, "moving.npz", ["--method", "pca", "-k", "3"])
    assert plain["params"]["align"] == "none" and "alignment" not in plain


def test_cli_align_flag_reaches_submit_params():
    from service.cli import _method_params, build_parser

    for method in ("qpca", "qsplocs_lap"):
        args = build_parser().parse_args(["submit", "ds_" + "0" * 24, "--method", method, "-k", "3", "--align", "rigid"])
        own, _ = _method_params(args)
        assert own["align"] == "rigid"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["decompose", "x.npz", "--method", "pca", "-k", "3", "--align", "affine"])


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("align-api"), progress_interval=0.0,
                              auth_cache_seconds=0.0))
    with local_client(app) as client:
        yield client


def test_api_job_with_align_rigid(api, moving_tube):
    X, Vm, F, _ = moving_tube
    ds = api.post("/v1/datasets", files={"file": ("moving.npz", npz_bytes(Vm.astype(np.float32), F))})
    assert ds.status_code == 201, ds.text
    r = api.post("/v1/jobs", json={"dataset_id": ds.json()["id"], "method": "qpca", "n_components": 6, "folds": 3,
                                   "params": {"align": "rigid"}})
    assert r.status_code == 202, r.text
    done = wait_for_job(api.get, r.json()["id"], timeout=120)
    assert done["state"] == "succeeded", done
    job = done["id"]
    assert {"rotations.npy", "translations.npy", "model.npz", "basis.glb"} <= set(done["artifacts"])
    result = api.get(f"/v1/jobs/{job}/artifacts/result.json").json()
    assert result["params"]["align"] == "rigid" and result["alignment"]["reference"] == "first frame"
    # encode answers the motions; decode with them gives the frames back in their pose
    enc = api.post(f"/v1/jobs/{job}/encode", files={"file": ("moving.npz", npz_bytes(Vm.astype(np.float32), F))})
    assert enc.status_code == 200, enc.text
    e = enc.json()
    assert np.array(e["rotations"]).shape == (len(Vm), 3, 3) and np.array(e["translations"]).shape == (len(Vm), 3)

    def npy(a):
        buf = io.BytesIO()
        np.save(buf, np.asarray(a, dtype=np.float64))
        return buf.getvalue()

    parts = {"weights": ("w.npy", npy(e["weights"])), "centroids": ("c.npy", npy(e["centroids"])),
             "rotations": ("r.npy", npy(e["rotations"])), "translations": ("t.npy", npy(e["translations"]))}
    dec = api.post(f"/v1/jobs/{job}/decode", files=parts)
    assert dec.status_code == 200, dec.text
    frames = np.load(io.BytesIO(dec.content))["vertices"].astype(float)
    assert _erms(frames, Vm) == pytest.approx(e["e_rms_all"], rel=1e-3, abs=1e-6)
    assert _erms(frames, Vm) < 0.1 * _erms(Vm, Vm.mean(0))
    bad = api.post(f"/v1/jobs/{job}/decode", files={**parts, "rotations": ("r.npy", npy(-np.array(e["rotations"])))})
    assert bad.status_code == 422 and any(x["field"] == "rotations" for x in bad.json()["errors"])
    alone = api.post(f"/v1/jobs/{job}/decode", files={k: parts[k] for k in ("weights", "centroids", "rotations")})
    assert alone.status_code == 422 and any(x["field"] == "translations" for x in alone.json()["errors"])


@pytest.mark.parametrize("value", ["affine", 2, None, True])
def test_api_bad_align_is_422_naming_align(api, moving_tube, value):
    X, Vm, F, _ = moving_tube
    ds = api.post("/v1/datasets", files={"file": ("moving.npz", npz_bytes(Vm.astype(np.float32), F))}).json()
    for method in ("pca", "splocs_combined"):
        r = api.post("/v1/jobs", json={"dataset_id": ds["id"], "method": method, "n_components": 3,
                                       "params": {"align": value}})
        assert r.status_code == 422, r.text
        assert any(x["field"].endswith("align") for x in r.json()["errors"]), r.json()
