"""qcore.gltf_write: every method's basis.glb, plain and compact, checked four ways.

(a) the Khronos glTF validator reports no errors, (b) trimesh loads it, (c) every training frame
rebuilt from the file's own accessors matches ``inverse_transform`` (to float32 precision; the
compact files within their reported E_RMS), (d) three.js's GLTFLoader parses it and, replaying the
animation, gives the same frames.  (a) and (d) run Node on ``tools/gltf/check.mjs``; install its
packages with ``npm ci --prefix tools/gltf``.  Without Node or those packages they skip, except
under CI=true, where they must run.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import struct
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, require
from qcore.gltf_read import read_basis_extras, read_basis_frames
from qcore.gltf_write import basis_targets, write_basis_glb
from qcore.methods import QUATERNION_METHODS, SPARSE_METHODS
from qcore.metrics import e_rms
from qcore.quaternion import QArray
from qcore.shape_space import ShapeSpace
from shape_cases import ALL_METHODS, fitted, reference

TOOLS = REPO / "tools" / "gltf"
VARIANTS = (None, "quantized", "meshopt")
CASES = [(m, c) for m in ALL_METHODS for c in VARIANTS]
EPS32 = float(np.finfo(np.float32).eps)
HAVE_MESHOPT = importlib.util.find_spec("meshopt") is not None


def case_id(case) -> str:
    method, compact = case
    return f"{method}-{compact or 'plain'}"


def need_meshopt(compact) -> None:
    if compact == "meshopt":
        require(HAVE_MESHOPT, "the meshopt package (meshoptimizer's encoder) is not installed: pip install meshopt")


def space_of(method: str) -> ShapeSpace:
    model, _, faces = fitted(method)
    return ShapeSpace.from_model(method, model, faces=faces)


@pytest.fixture(scope="module")
def glbs(tmp_path_factory):
    """(method, compact) -> (path, GlbInfo) for every method and variant that can be written here."""
    out = {}
    root = tmp_path_factory.mktemp("glb")
    for method, compact in CASES:
        if compact == "meshopt" and not HAVE_MESHOPT:
            continue
        weights, centroids, _ = reference(method)
        path = root / f"{case_id((method, compact))}.glb"
        info = write_basis_glb(path, space_of(method), weights, centroids, compact=compact,
                               extras={"note": "test"})
        out[(method, compact)] = (path, info)
    return out


def node_ready() -> tuple[bool, str]:
    node = shutil.which("node")
    if node is None:
        return False, "Node.js is not installed (the glTF validator and three.js run on it)"
    missing = [p for p in ("gltf-validator", "three") if not (TOOLS / "node_modules" / p).is_dir()]
    if missing:
        return False, f"tools/gltf/node_modules lacks {', '.join(missing)}: run `npm ci --prefix tools/gltf`"
    return True, ""


@pytest.fixture(scope="module")
def node_report(glbs):
    """tools/gltf/check.mjs run once over every written file: path -> its report."""
    ok, reason = node_ready()
    require(ok, reason)
    files = [str(p) for p, _ in glbs.values()]
    proc = subprocess.run(["node", str(TOOLS / "check.mjs"), "--frames", *files], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {item["file"]: item for item in json.loads(proc.stdout)["files"]}


def scale_of(frames) -> float:
    return max(1.0, float(np.abs(frames).max()))


# ------------------------------------------------------------------------------ (a) validator


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_khronos_validator_reports_no_errors(case, glbs, node_report):
    need_meshopt(case[1])
    path, _ = glbs[case]
    report = node_report[str(path)]["validator"]
    problems = [m for m in report["messages"] if m["severity"] <= 1]
    assert report["errors"] == 0, problems
    if case[1] == "meshopt":
        # the validator cannot decode EXT_meshopt_compression: it says so (an info), and nothing worse
        assert report["warnings"] == 0, problems
        assert {m["code"] for m in report["messages"]} <= {"UNSUPPORTED_EXTENSION", "UNUSED_OBJECT"}
    else:
        assert report["warnings"] == 0 and report["infos"] == 0, report["messages"]


# ------------------------------------------------------------------------------ (b) trimesh


# trimesh has no EXT_meshopt_compression decoder: the meshopt files are checked by the validator,
# three.js (with its bundled meshopt decoder) and read_basis_frames instead
@pytest.mark.parametrize("case", [c for c in CASES if c[1] != "meshopt"], ids=case_id)
def test_trimesh_loads_the_static_pose(case, glbs):
    import trimesh

    method, compact = case
    path, _ = glbs[case]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = trimesh.load(str(path), force="scene")
    complaints = [str(w.message) for w in caught if "extension" in str(w.message).lower()]
    assert not complaints, complaints  # e.g. an extension it could not decode
    mesh = scene.to_geometry()
    model, v, faces = fitted(method)
    _, centroids, expected = reference(method)
    # without the animation the file shows training frame 0 (pca/qpca) or the rest shape (sparse)
    static = model.rest_shape_ if method in SPARSE_METHODS else expected[0]
    assert mesh.vertices.shape == (v.shape[1], 3)
    np.testing.assert_array_equal(mesh.faces, faces)
    tol = 2e-5 * scale_of(static) if compact else 16 * EPS32 * scale_of(static)
    np.testing.assert_allclose(mesh.vertices, static, rtol=0, atol=tol)


# ------------------------------------------------------------------------------ (c) own accessors


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_frames_from_the_files_accessors_match_inverse_transform(case, glbs):
    method, compact = case
    need_meshopt(compact)
    path, info = glbs[case]
    _, _, expected = reference(method)
    frames = read_basis_frames(path)
    assert frames.shape == expected.shape
    s = scale_of(expected)
    if compact is None:
        assert np.abs(frames - expected).max() <= 16 * EPS32 * s
        assert info.e_rms <= 4 * EPS32 * s
    else:
        got = e_rms(expected, frames)
        assert 0 < info.e_rms <= 1e-4 * s, "16-bit quantization should cost about 1e-5 of the extent"
        assert got <= info.e_rms * (1 + 1e-6) + 4 * EPS32 * s, (got, info.e_rms)
        assert np.abs(frames - expected).max() <= info.max_error * (1 + 1e-6) + 4 * EPS32 * s
        assert read_basis_extras(path)["qshape"]["quantization"]["e_rms"] == pytest.approx(info.e_rms)
    assert info.bytes == path.stat().st_size


def test_compact_files_are_smaller(glbs):
    for method in ALL_METHODS:
        plain = glbs[(method, None)][1].bytes
        assert glbs[(method, "quantized")][1].bytes < plain, method


# ------------------------------------------------------------------------------ (d) three.js


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_three_gltfloader_parses_and_replays(case, glbs, node_report):
    method, compact = case
    need_meshopt(compact)
    path, info = glbs[case]
    three = node_report[str(path)]["three"]
    assert three["ok"], three.get("error")
    space = space_of(method)
    _, names = basis_targets(space)
    assert three["vertices"] == space.n_vertices
    assert three["indices"] == 3 * len(space.faces)
    assert three["morphTargets"] == info.n_targets == len(names)
    assert three["targetNames"] == names
    assert three["animations"] == 1
    assert any(t.endswith(".morphTargetInfluences") for t in three["tracks"])
    assert any(t.endswith(".position") for t in three["tracks"]) == (method not in SPARSE_METHODS)
    replayed = np.asarray(three["frames"], dtype=float).reshape(len(three["frames"]), -1, 3)
    ours = read_basis_frames(path)
    np.testing.assert_allclose(replayed, ours, rtol=0, atol=1e-9 * scale_of(ours))


# ------------------------------------------------------------------------------ structure


@pytest.mark.parametrize("method", sorted(QUATERNION_METHODS))
def test_quaternion_targets_are_the_vector_parts_of_u_times_1_i_j_k(method):
    """Im(u w) = a Im(u) + b Im(u i) + c Im(u j) + d Im(u k) for w = a + b i + c j + d k."""
    space = space_of(method)
    T, names = basis_targets(space)
    assert names[:4] == ["c0.w", "c0.x", "c0.y", "c0.z"]
    w = np.random.default_rng(0).normal(size=(space.n_components, 4))
    u = QArray.from_array(space.components)  # (K, n)
    direct = (u * QArray.from_array(w)[:, None]).to_array()[..., 1:].sum(axis=0)
    blended = np.einsum("m,mnc->nc", w.reshape(-1), T)
    np.testing.assert_allclose(blended, direct, rtol=0, atol=1e-12)


def glb_json(path: Path) -> dict:
    data = path.read_bytes()
    length, kind = struct.unpack_from("<II", data, 12)
    assert data[:4] == b"glTF" and kind == 0x4E4F534A
    return json.loads(data[20:20 + length])


@pytest.mark.parametrize("method", ALL_METHODS)
def test_extras_describe_the_file(method, glbs):
    path, info = glbs[(method, None)]
    doc = glb_json(path)
    extras = doc["meshes"][0]["extras"]
    q = extras["qshape"]
    assert q["method"] == method and q["n_components"] == fitted(method)[0].n_components_
    assert q["note"] == "test"
    assert len(extras["targetNames"]) == info.n_targets
    accessors = [doc["accessors"][t["POSITION"]] for t in doc["meshes"][0]["primitives"][0]["targets"]]
    if method in SPARSE_METHODS:
        assert q["base"]["kind"] == "rest_shape" and q["e_sparsity"] > 0 and q["sparsity"] == 3.0
        assert q["preprocessing"]["scale"] > 0 and len(q["preprocessing"]["offset"]) == 3
        assert info.sparse_targets > 0 and sum("sparse" in a for a in accessors) == info.sparse_targets
    else:
        assert q["base"]["kind"] == "frame0_reconstruction" and len(q["base"]["weights"]) == info.n_targets
        assert len(q["eigenvalues"]) == q["n_components"]
        assert "translation" in q["preprocessing"]["centroids"]  # the node translation, not a second copy
        assert not any("sparse" in a for a in accessors)
    compact = glb_json(glbs[(method, "quantized")][0])
    assert compact["extensionsRequired"] == ["KHR_mesh_quantization"]
    assert compact["meshes"][0]["extras"]["qshape"]["quantization"]["scheme"] == "KHR_mesh_quantization"


def test_absolute_weights_are_animated_plus_base(glbs):
    """pca/qpca animate w_i - w_0; adding extras.qshape.base.weights gives the model's weights back."""
    from qcore.glb import Reader as _Reader

    for method in ("pca", "qpca"):
        path, _ = glbs[(method, None)]
        r = _Reader(path)
        anim = r.gltf.animations[0]
        ch = next(c for c in anim.channels if c.target.path == "weights")
        animated = r.accessor(anim.samplers[ch.sampler].output).reshape(12, -1)
        base = np.asarray(read_basis_extras(path)["qshape"]["base"]["weights"])
        weights = fitted(method)[0].weights_.reshape(12, -1)
        np.testing.assert_allclose(animated + base, weights, rtol=0, atol=16 * EPS32 * np.abs(weights).max())


def test_writer_refuses_bad_input_and_writes_atomically(tmp_path):
    space = space_of("qpca")
    weights, centroids, _ = reference("qpca")
    target = tmp_path / "basis.glb"
    with pytest.raises(ValueError, match="compact must be one of"):
        write_basis_glb(target, space, weights, centroids, compact="draco")
    with pytest.raises(ValueError, match="weight shape"):
        write_basis_glb(target, space, weights[..., :3], centroids)
    with pytest.raises(ValueError, match="centroids must have shape"):
        write_basis_glb(target, space, weights, centroids[:3])
    with pytest.raises(ValueError, match="fps"):
        write_basis_glb(target, space, weights, centroids, fps=0)
    with pytest.raises(ValueError, match="may not replace method"):
        write_basis_glb(target, space, weights, centroids, extras={"method": "x"})
    sparse = space_of("qsplocs")
    with pytest.raises(ValueError, match="takes no centroids"):
        write_basis_glb(target, sparse, reference("qsplocs")[0], centroids)
    assert list(tmp_path.iterdir()) == []  # nothing half-written
    write_basis_glb(target, space, weights, centroids)
    assert [p.name for p in tmp_path.iterdir()] == ["basis.glb"]  # no temporary left behind


# ------------------------------------------------------------------------------ read back as an upload


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_uploaded_basis_glb_is_its_animation_not_its_targets(method, tmp_path):
    """qcore.io.load_sequence of a written basis.glb gives the training frames (decode of the
    weights + centroids, the centroids being the root node's animated translation), one per
    keyframe -- not base + one frame per morph target."""
    from qcore.gltf_read import frames_from
    from qcore.io import MeshSequenceError, load_sequence
    from qcore.methods import make_estimator
    from qcore.synthetic import articulated_tube

    v, faces = articulated_tube(9, n_around=6, n_along=7, seed=3)
    model = make_estimator(method, 3).fit(v, faces)
    space = ShapeSpace.from_model(method, model, faces=faces)
    expected = space.decode(model.weights_, model.centroids_)
    path = tmp_path / "basis.glb"
    info = write_basis_glb(path, space, model.weights_, model.centroids_)
    assert info.n_targets + 1 != len(v)  # the two meanings give different frame counts
    seq = load_sequence(path)
    assert seq.n_frames == len(v) and frames_from(seq.names) == "animation"
    assert seq.names[:2] == ("t=0", "t=0.041666668")  # the keyframe times at 24 fps
    np.testing.assert_array_equal(seq.faces, faces)
    assert np.abs(seq.vertices - expected).max() <= 16 * EPS32 * scale_of(expected)
    # the quantized file (its mesh node dequantizes, its parent carries the centroid): the file's own frames
    info = write_basis_glb(tmp_path / "q.glb", space, model.weights_, model.centroids_, compact="quantized")
    seq = load_sequence(tmp_path / "q.glb")
    own = read_basis_frames(tmp_path / "q.glb")
    assert seq.n_frames == len(v)
    assert np.abs(seq.vertices - own).max() <= 16 * EPS32 * scale_of(own)
    assert np.abs(seq.vertices - expected).max() <= info.max_error * (1 + 1e-6) + 16 * EPS32 * scale_of(expected)
    if HAVE_MESHOPT:  # not decoded: refused, and the message says what to upload instead
        write_basis_glb(tmp_path / "m.glb", space, model.weights_, model.centroids_, compact="meshopt")
        with pytest.raises(MeshSequenceError, match="EXT_meshopt_compression.*basis.glb"):
            load_sequence(tmp_path / "m.glb")
