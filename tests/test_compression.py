"""Runtime compression: files quantized to the model's own error, the quaternion file, rate-distortion, K by target.

The compact file (meshopt) and ``basis.quaternion.glb`` must replay every training frame within
1.1 x the model's E_RMS, the quaternion file at a fraction of the compact file's bytes; the
rate-distortion table's bytes are those of the files actually written; ``target_error`` and
``max_bytes`` pick the K they promise; the Khronos validator and three.js accept the files.
"""

from __future__ import annotations

import json
import struct
import subprocess

import numpy as np
import pytest

from conftest import require
from qcore import PCA, QPCA
from qcore.gltf_quaternion import (EXTENSION, decode_quaternion_frames, encode_quaternion_glb, im_products,
                                   read_quaternion_basis, write_quaternion_glb)
from qcore.gltf_read import read_basis_extras, read_basis_frames
from qcore.gltf_write import encode_basis_glb, write_basis_glb
from qcore.io import MeshSequence
from qcore.metrics import e_rms
from qcore.quaternion import QArray
from qcore.methods import make_estimator
from qcore.rate_distortion import QUANTIZATION_SHARE, choose_k, error_budget, rate_distortion, smallest_compact_bytes
from qcore.rigid import move
from qcore.shape_space import ShapeSpace
from qcore.synthetic import articulated_tube
from service.cli import main as cli
from test_gltf import TOOLS, node_ready
from worker.pipeline import DecompositionSpec, decompose


@pytest.fixture(scope="module")
def tube():
    v, f = articulated_tube(24, n_around=12, n_along=24, seed=3)
    return v, f


def fit(method, k, v, f):
    model = (QPCA if method == "qpca" else PCA)(k).fit(v)
    return model, ShapeSpace.from_model(method, model, faces=f)


def glb_json(data: bytes) -> dict:
    length = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + length])


# ------------------------------------------------------------------------------ quantization to the error


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_compact_file_replays_within_1_1_of_the_models_error(tmp_path, tube, method):
    v, f = tube
    model, space = fit(method, 5, v, f)
    model_erms = e_rms(v, space.decode(model.weights_, model.centroids_))
    path = tmp_path / "compact.glb"
    info = write_basis_glb(path, space, model.weights_, model.centroids_, compact="meshopt",
                           error_budget=error_budget(model_erms), reference=v)
    frames = read_basis_frames(path)  # meshoptimizer's decoder, pygltflib, the node transforms
    assert e_rms(v, frames) <= 1.1 * model_erms
    assert e_rms(v, frames) == pytest.approx(info.input_e_rms, rel=1e-6)
    assert info.e_rms <= QUANTIZATION_SHARE * model_erms
    doc = glb_json(path.read_bytes())
    assert "EXT_meshopt_compression" in doc["extensionsRequired"]
    filters = {v["extensions"]["EXT_meshopt_compression"].get("filter") for v in doc["bufferViews"] if "extensions" in v}
    assert "EXPONENTIAL" in filters  # the animated weights
    assert read_basis_extras(path)["qshape"]["quantization"]["error_budget"] == pytest.approx(QUANTIZATION_SHARE * model_erms)


def test_bits_follow_the_budget(tube):
    """A coarser model needs fewer bits: the file shrinks as the budget grows, and its error stays within it."""
    v, f = tube
    model, space = fit("pca", 5, v, f)
    sizes, bits = [], []
    for budget in (2e-4, 2e-3, 2e-2):
        data, info = encode_basis_glb(space, model.weights_, model.centroids_, compact="meshopt", error_budget=budget)
        assert info.e_rms <= budget
        sizes.append(len(data))
        bits.append(max(info.bits))
    assert sizes[0] > sizes[1] > sizes[2] and bits[0] > bits[1] > bits[2]
    assert bits[0] >= 12 and bits[2] <= 8  # int8 targets where 8 bits suffice


def test_a_model_finer_than_16_bits_keeps_float32(tube):
    """An exact model (K = rank) cannot be met by 16-bit integers: the file stores float32, still compressed."""
    v, f = tube
    model, space = fit("pca", 24, v, f)
    data, info = encode_basis_glb(space, model.weights_, model.centroids_, compact="meshopt", error_budget=1e-12)
    assert info.bits is None and info.e_rms < 1e-5
    doc = glb_json(data)
    assert "KHR_mesh_quantization" not in doc.get("extensionsUsed", [])
    assert doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["componentType"] == 5126


# ------------------------------------------------------------------------------ the quaternion file


def test_im_products_is_the_hamilton_product(tube):
    rng = np.random.default_rng(0)
    u, w = rng.standard_normal((3, 7, 4)), rng.standard_normal((5, 3, 4))
    expected = sum((QArray.from_array(u[k])[None] * QArray.from_array(w[:, k])[:, None]).to_array()[..., 1:]
                   for k in range(3))
    np.testing.assert_allclose(im_products(u, w), expected, atol=1e-12)


@pytest.mark.parametrize("budget", [None, "model"])
def test_quaternion_file_round_trip(tmp_path, tube, budget):
    v, f = tube
    model, space = fit("qpca", 5, v, f)
    exact = space.decode(model.weights_, model.centroids_)
    model_erms = e_rms(v, exact)
    b = None if budget is None else error_budget(model_erms)
    path = tmp_path / "basis.quaternion.glb"
    info = write_quaternion_glb(path, space, model.weights_, model.centroids_, error_budget=b, reference=v)
    frames = decode_quaternion_frames(path)
    assert e_rms(exact, frames) == pytest.approx(info.e_rms, rel=1e-6)
    assert e_rms(v, frames) <= (1.1 if b else 1.0001) * model_erms
    # the model's absolute weights and centroids decode to the same frames, but for the weights' quantization
    again = decode_quaternion_frames(path, model.weights_, model.centroids_)
    assert e_rms(v, again) <= (1.1 if b else 1.0001) * model_erms
    assert e_rms(frames, again) <= (0.5 * b if b else 1e-5 * model_erms)
    doc = glb_json(path.read_bytes())
    assert EXTENSION in doc["extensionsUsed"] and EXTENSION not in doc["extensionsRequired"]
    ext = doc["meshes"][0]["primitives"][0]["extensions"][EXTENSION]
    assert len(ext["components"]) == len(ext["scales"]) == 5
    assert doc["accessors"][ext["weights"]]["count"] == len(v) * 5
    assert all(doc["accessors"][a]["type"] == "VEC4" and doc["accessors"][a]["count"] == v.shape[1]
               for a in ext["components"])
    assert "targets" not in doc["meshes"][0]["primitives"][0]


def test_quaternion_file_costs_a_fraction_of_the_compact_one(tube):
    v, f = tube
    model, space = fit("qpca", 6, v, f)
    budget = error_budget(e_rms(v, space.decode(model.weights_, model.centroids_)))
    compact, _ = encode_basis_glb(space, model.weights_, model.centroids_, compact="meshopt", error_budget=budget)
    quaternion, _ = encode_quaternion_glb(space, model.weights_, model.centroids_, error_budget=budget)
    assert len(quaternion) < 0.5 * len(compact)


def test_the_quaternion_file_needs_a_quaternion_method(tube):
    v, f = tube
    model, space = fit("pca", 3, v, f)
    with pytest.raises(ValueError, match="real method"):
        encode_quaternion_glb(space, model.weights_, model.centroids_)


def _edited(tmp_path, data: bytes, edit) -> str:
    """The GLB with its JSON chunk edited (same BIN chunk)."""
    length = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + length])
    edit(doc)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + length:]
    out = struct.pack("<4sII", b"glTF", 2, 20 + len(text) + len(rest)) + struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    path = tmp_path / f"edited{abs(hash(text))}.glb"
    path.write_bytes(out)
    return str(path)


def _ext(doc):
    return doc["meshes"][0]["primitives"][0]["extensions"][EXTENSION]


BAD_FILES = [
    (lambda d: d["meshes"][0]["primitives"][0].pop("extensions"), "no QSHAPE_quaternion_basis extension"),
    (lambda d: _ext(d).update(components=[]), "non-empty list"),
    (lambda d: _ext(d).update(scales=[1.0]), "finite numbers, one per component"),
    (lambda d: d["accessors"][_ext(d)["weights"]].update(count=7), "count frames x components"),
    (lambda d: d["accessors"][_ext(d)["components"][1]].update(type="VEC3"), "component 1"),
    (lambda d: d["accessors"][_ext(d)["translations"]].update(count=3), "translations must be VEC3 with count 24"),
    (lambda d: _ext(d).pop("times"), "no 'times' accessor"),
    (lambda d: _ext(d).update(weights=999), "accessor 999 does not exist"),
]


@pytest.mark.parametrize("edit, needle", BAD_FILES)
def test_decode_refuses_inconsistent_quaternion_files(tmp_path, tube, edit, needle, capsys):
    v, f = tube
    model, space = fit("qpca", 3, v, f)
    data, _ = encode_quaternion_glb(space, model.weights_, model.centroids_)
    path = _edited(tmp_path, data, edit)
    with pytest.raises(ValueError, match=needle):
        read_quaternion_basis(path)
    out = tmp_path / "frames.npz"
    assert cli(["decode", "--model", path, "--out", str(out)]) == 2
    assert needle in capsys.readouterr().err and not out.exists()


def test_cli_decodes_the_quaternion_file(tmp_path, tube, capsys):
    v, f = tube
    np.savez(tmp_path / "tube.npz", vertices=v, faces=f)
    assert cli(["decompose", str(tmp_path / "tube.npz"), "--method", "qpca", "-k", "4", "--out", str(tmp_path / "out"),
                "--quiet"]) == 0
    out = tmp_path / "out"
    assert cli(["decode", "--model", str(out / "basis.quaternion.glb"), "--out", str(tmp_path / "f.npz")]) == 0
    with np.load(tmp_path / "f.npz") as z:
        frames, faces = z["vertices"], z["faces"]
    result = json.loads((out / "result.json").read_text())
    assert e_rms(v, frames) == pytest.approx(result["artifacts"]["basis.quaternion.glb"]["input_e_rms"], rel=1e-4)
    np.testing.assert_array_equal(np.sort(faces, axis=1)[np.lexsort(np.sort(faces, axis=1).T)],
                                  np.sort(f, axis=1)[np.lexsort(np.sort(f, axis=1).T)])
    assert cli(["decode", "--model", str(out / "basis.quaternion.glb"), str(out / "weights.npy"),
                "--centroids", str(out / "centroids.npy"), "--out", str(tmp_path / "g.npz")]) == 0
    with np.load(tmp_path / "g.npz") as z:
        placed = z["vertices"]
        assert e_rms(v, placed) <= 1.1 * result["rate_distortion"][-1]["train_erms"]
    # a job's weights.npy finds its centroids.npy beside it, as downloaded; model.npz decodes alike
    for model in ("basis.quaternion.glb", "model.npz"):
        assert cli(["decode", "--model", str(out / model), str(out / "weights.npy"), "--out", str(tmp_path / "h.npz")]) == 0
        assert "using the centroids in" in capsys.readouterr().err
        with np.load(tmp_path / "h.npz") as z:
            if model == "model.npz":  # the exact model: its own training error
                assert e_rms(v, z["vertices"]) == pytest.approx(result["rate_distortion"][-1]["train_erms"], rel=1e-4)
            else:
                np.testing.assert_array_equal(z["vertices"], placed)
    assert cli(["decode", "--model", str(out / "basis.quaternion.glb"), "--out", str(tmp_path / "x.glb")]) == 2
    assert "writes frames as .npz" in capsys.readouterr().err
    # weights that are not finite, and a single .npy given as the model: exit 2, nothing written
    w = np.load(out / "weights.npy")
    w[0, 0, 0] = np.nan
    np.save(tmp_path / "nan.npy", w)
    for model in ("basis.quaternion.glb", "model.npz"):
        assert cli(["decode", "--model", str(out / model), str(tmp_path / "nan.npy"), "--out", str(tmp_path / "n.npz")]) == 2
        assert "non-finite" in capsys.readouterr().err and not (tmp_path / "n.npz").exists()
    assert cli(["decode", "--model", str(out / "weights.npy"), str(out / "weights.npy"), "--out", str(tmp_path / "n.npz")]) == 2
    assert "not a shape space" in capsys.readouterr().err and not (tmp_path / "n.npz").exists()


# ------------------------------------------------------------------------------ rate-distortion and K by target


@pytest.fixture(scope="module")
def qpca_result(tmp_path_factory, tube):
    v, f = tube
    out = tmp_path_factory.mktemp("rd")
    return decompose(MeshSequence(v, f), DecompositionSpec("qpca", n_components=6, folds=3), out), out


def test_rate_distortion_lists_every_k_with_the_bytes_of_real_files(qpca_result, tube):
    result, out = qpca_result
    table = result["rate_distortion"]
    assert [e["components"] for e in table] == list(range(1, 7))
    last = table[-1]
    for key, name in (("glb", "basis.glb"), ("compact_glb", "basis.compact.glb"), ("quaternion_glb", "basis.quaternion.glb")):
        assert last["bytes"][key] == (out / name).stat().st_size == result["artifacts"][name]["bytes"]
    assert last["bytes"]["native"] == result["compression"]["basis"]["bytes"]
    for e in table:
        assert e["file_erms"]["compact_glb"] <= 1.1 * e["train_erms"]
        assert e["file_erms"]["quaternion_glb"] <= 1.1 * e["train_erms"]
        assert e["test_erms"] is not None
        assert e["bytes"]["quaternion_glb"] < e["bytes"]["compact_glb"] < e["bytes"]["glb"]
    assert [e["bytes"]["compact_glb"] for e in table] == sorted(e["bytes"]["compact_glb"] for e in table)
    np.testing.assert_allclose([e["test_erms"] for e in table], result["error_curves"]["test_erms"])
    assert (out / "rate_distortion.png").stat().st_size > 0


@pytest.mark.parametrize("method, params", [("pca", {}), ("qpca", {}), ("pca", {"align": "rigid", "mass": "median"}),
                                            ("qpca", {"align": "rigid"})])
def test_rate_distortion_entries_are_the_files_written_at_every_k(tmp_path, tube, method, params):
    """Every K's bytes are the size of the file the writers produce for the truncated model (each
    form, real and quaternion, mass-weighted, align="rigid" with its animated root rotation), and
    each quantized file's E_RMS is that of its read-back frames against the input."""
    v, f = tube
    if params.get("align"):
        from scipy.spatial.transform import Rotation
        R = Rotation.random(len(v), random_state=5).as_matrix()
        v = move(v, R, 3.0 * np.random.default_rng(5).standard_normal((len(v), 3)))
    model = make_estimator(method, 5, params).fit(v, f)
    space = ShapeSpace.from_model(method, model, faces=f)
    w, c, motions = model.weights_, model.centroids_, space.motions
    assert (motions is not None) == bool(params.get("align"))
    K_max = space.n_components
    subs = [space.truncated(K) for K in range(1, K_max + 1)]
    train = [e_rms(v, sub.decode(w[:, :K], c, motions), space.masses) for K, sub in enumerate(subs, 1)]
    extras = {"input_sha256": "0" * 64}
    table, files = rate_distortion(space, v, w, c, train, extras=extras, motions=motions)
    assert [e["components"] for e in table] == list(range(1, K_max + 1))
    forms = [("glb", "basis.glb", None), ("compact_glb", "basis.compact.glb", "meshopt")]
    if space.quaternion:
        forms.append(("quaternion_glb", "basis.quaternion.glb", "quaternion"))
    for K, (e, sub) in enumerate(zip(table, subs), 1):
        assert e["train_erms"] == train[K - 1] and e["test_erms"] is None
        assert e["bytes"]["native"] == sub.compression(len(v))["basis"]["bytes"]
        for key, name, compact in forms:
            path = tmp_path / f"k{K}.{name}"
            kw = dict(extras=extras, reference=v, motions=motions)
            if compact == "quaternion":
                info = write_quaternion_glb(path, sub, w[:, :K], c, error_budget=error_budget(train[K - 1]), **kw)
                frames = decode_quaternion_frames(path)
            else:
                info = write_basis_glb(path, sub, w[:, :K], c, compact=compact,
                                       error_budget=None if compact is None else error_budget(train[K - 1]), **kw)
                frames = read_basis_frames(path)
            assert e["bytes"][key] == path.stat().st_size == info.bytes, (K, name)
            if K == K_max:
                assert files[name][0] == path.read_bytes(), name
            if compact is not None:
                assert e["file_erms"][key] == pytest.approx(info.input_e_rms, rel=1e-12), (K, name)
                read_back = e_rms(v, frames, space.masses)
                assert e["file_erms"][key] == pytest.approx(read_back, rel=1e-9 if motions is None else 1e-4), (K, name)
    assert set(files) == {name for _, name, _ in forms}


def test_nested_work_is_for_truncations_of_its_own_model(tube):
    from qcore.glb import bounds_of
    from qcore.gltf_write import NestedWork

    v, f = tube
    model, space = fit("qpca", 4, v, f)
    nested = NestedWork(space, v)
    lo, hi = bounds_of(space.components)
    assert np.array_equal(lo, space.components.min(axis=1)) and np.array_equal(hi, space.components.max(axis=1))
    data, _ = encode_quaternion_glb(space.truncated(2), model.weights_[:, :2], model.centroids_, error_budget=1e-3,
                                    reference=v, nested=nested)
    assert data == encode_quaternion_glb(space.truncated(2), model.weights_[:, :2], model.centroids_, error_budget=1e-3,
                                         reference=v)[0]
    _, other = fit("qpca", 3, v[::-1].copy(), f)
    with pytest.raises(ValueError, match="not a truncation"):
        encode_basis_glb(other, model.weights_[:, :3], model.centroids_, reference=v, nested=nested)
    with pytest.raises(ValueError, match="reference frames"):
        encode_basis_glb(space, model.weights_, model.centroids_, reference=v.copy(), nested=nested)
    with pytest.raises(ValueError, match="not nested"):
        NestedWork(ShapeSpace("splocs", space.components[..., 1:], faces=f, rest_shape=v[0]), v)


def test_choose_k_rules():
    table = [{"components": k, "train_erms": 1.0 / k, "test_erms": 2.0 / k,
              "bytes": {"compact_glb": 1000 * k}} for k in range(1, 6)]
    assert choose_k(table, target_error=0.5)[0] == 4  # held-out 2/k <= 0.5
    assert choose_k(table, max_bytes=3500)[0] == 3
    with pytest.raises(ValueError, match="below the best the data allows: held-out E_RMS 0.4 at K = 5"):
        choose_k(table, target_error=0.1)
    with pytest.raises(ValueError, match="smallest basis.compact.glb this data allows is 1000 bytes"):
        choose_k(table, max_bytes=999)


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_target_error_and_max_bytes_choose_k(tmp_path, tube, method):
    v, f = tube
    seq = MeshSequence(v, f)
    free = decompose(seq, DecompositionSpec(method, n_components=12), tmp_path / "all")
    table = free["rate_distortion"]
    target = table[4]["train_erms"] * 1.0001  # K = 5 meets it, K = 4 does not
    r = decompose(seq, DecompositionSpec(method, target_error=target), tmp_path / "t")
    assert r["n_components"] == 5 and r["selection"]["components"] == 5 and "smallest K" in r["selection"]["rule"]
    assert len(r["error_curves"]["train_erms"]) == 5 and np.load(tmp_path / "t" / "weights.npy").shape[1] == 5
    # the curves chose K before any file: the table is the shipped model's K = 1..5, each entry as the
    # table of a fit of all components gives it (the same first components, to their last bits or so)
    assert [e["components"] for e in r["rate_distortion"]] == [1, 2, 3, 4, 5] and r["selection"]["k_max"] > 5
    for mine, full in zip(r["rate_distortion"], table):
        assert mine["train_erms"] == pytest.approx(full["train_erms"], rel=1e-6)
        assert abs(mine["bytes"]["compact_glb"] - full["bytes"]["compact_glb"]) <= 8
    assert (tmp_path / "t" / "basis.compact.glb").stat().st_size == r["rate_distortion"][-1]["bytes"]["compact_glb"]
    budget = table[6]["bytes"]["compact_glb"]
    r = decompose(seq, DecompositionSpec(method, max_bytes=budget), tmp_path / "b")
    K = r["n_components"]  # 7, unless the K_max fit's seventh file is a few bytes larger than the K = 12 fit's
    assert K in (6, 7) and (tmp_path / "b" / "basis.compact.glb").stat().st_size <= budget
    assert all(e["bytes"]["compact_glb"] > budget for e in r["rate_distortion"][K:])  # the largest K that fits
    floor = smallest_compact_bytes(f, v.shape[1])
    with pytest.raises(ValueError, match=f"less than the {floor} bytes that the mesh's triangles take"):
        decompose(seq, DecompositionSpec(method, max_bytes=floor - 1), tmp_path / "none")
    with pytest.raises(ValueError, match="too small: the smallest basis.compact.glb this data allows is"):
        decompose(seq, DecompositionSpec(method, max_bytes=floor), tmp_path / "none")
    assert not (tmp_path / "none").exists()


def test_cli_target_errors_exit_2(tmp_path, tube, capsys):
    v, f = tube
    np.savez(tmp_path / "tube.npz", vertices=v, faces=f)
    assert cli(["decompose", str(tmp_path / "tube.npz"), "--method", "pca", "--target-error", "1e-30",
                "--folds", "2", "--out", str(tmp_path / "o")]) == 2
    assert "below the best the data allows" in capsys.readouterr().err and not (tmp_path / "o").exists()
    assert cli(["decompose", str(tmp_path / "tube.npz"), "--method", "splocs", "--max-bytes", "100000",
                "--out", str(tmp_path / "o")]) == 2
    assert "nested components" in capsys.readouterr().err


# ------------------------------------------------------------------------------ consumers: validator, three.js


def test_validator_and_three_accept_the_shipped_files(qpca_result):
    ok, reason = node_ready()
    require(ok, reason)
    _, out = qpca_result
    files = [str(out / name) for name in ("basis.compact.glb", "basis.quaternion.glb")]
    proc = subprocess.run(["node", str(TOOLS / "check.mjs"), "--frames", *files], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = {item["file"]: item for item in json.loads(proc.stdout)["files"]}
    for name in files:
        assert report[name]["validator"]["errors"] == 0, report[name]["validator"]["messages"]
        assert report[name]["three"]["ok"], report[name]["three"].get("error")
    compact = report[files[0]]["three"]
    replayed = np.asarray(compact["frames"], dtype=float).reshape(len(compact["frames"]), -1, 3)
    np.testing.assert_allclose(replayed, read_basis_frames(files[0]), atol=1e-6 * np.abs(replayed).max())
    quaternion = report[files[1]]["three"]
    assert quaternion["morphTargets"] == 0 and quaternion["vertices"] == read_quaternion_basis(files[1]).base.shape[0]
