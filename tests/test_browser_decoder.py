"""clients/three/quaternion-basis.js decodes basis.quaternion.glb on a GPU as qcore does.

A small articulated tube (12 frames, 1282 vertices: K n = 5128 texels, two rows of the components'
texture) is fitted with QPCA(4) and written by :func:`qcore.gltf_quaternion.write_quaternion_glb`
three ways: the default (16-bit integer components, meshopt-compressed), a coarse error budget (8-
and 16-bit integers, weights through meshopt's EXPONENTIAL filter) and a budget finer than 16 bits
allow (float32, meshopt); a fourth file is written here by hand from the contract alone (float32, no
compression, no scales, no centroids, a scaled and moved mesh node), and a fifth is the artifact of
``qshape decompose --method qpca -k 4``.  A local HTTP server (a thread) serves
``tools/gltf/readback.html``, the module and three.js; ``tools/gltf/browser.mjs`` opens every file
in Debian's headless Chromium (playwright-core, WebGL2 on SwiftShader), which reads back the world
positions computed on the GPU for every frame (a point per vertex into a float render target,
through the module's own material patch).  They must match
:func:`qcore.gltf_quaternion.decode_quaternion_frames` to 1e-5 of the bounding box's diagonal.

Needs Node, ``npm ci --prefix tools/gltf`` (three, playwright-core) and /usr/bin/chromium (or
$CHROMIUM); without them the tests skip, except under CI=true, where they must run.
"""

from __future__ import annotations

import dataclasses
import http.server
import json
import os
import shutil
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, require
from qcore import QPCA
from qcore.gltf_quaternion import EXTENSION, decode_quaternion_frames, read_quaternion_basis, write_quaternion_glb
from qcore.shape_space import ShapeSpace
from qcore.synthetic import articulated_tube

TOOLS = REPO / "tools" / "gltf"
CHROMIUM = Path(os.environ.get("CHROMIUM", "/usr/bin/chromium"))
TOLERANCE = 1e-5  # of the bounding box's diagonal
K = 4
CASES = ("default", "coarse", "float32", "contract", "cli", "aligned")


def browser_ready() -> tuple[bool, str]:
    if shutil.which("node") is None:
        return False, "Node.js is not installed (tools/gltf/browser.mjs runs on it)"
    missing = [p for p in ("three", "playwright-core") if not (TOOLS / "node_modules" / p).is_dir()]
    if missing:
        return False, f"tools/gltf/node_modules lacks {', '.join(missing)}: run `npm ci --prefix tools/gltf`"
    if not os.access(CHROMIUM, os.X_OK):
        return False, f"no Chromium at {CHROMIUM}: apt-get install chromium (or set CHROMIUM)"
    return True, ""


def hamilton_im(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Im(u ⊗ w) of (w, x, y, z) quaternions, written out as in DESIGN.md."""
    a1, b1, c1, d1 = np.moveaxis(u, -1, 0)
    a2, b2, c2, d2 = np.moveaxis(w, -1, 0)
    return np.stack([a1 * b2 + b1 * a2 + c1 * d2 - d1 * c2,
                     a1 * c2 - b1 * d2 + c1 * a2 + d1 * b2,
                     a1 * d2 + b1 * c2 - c1 * b2 + d1 * a2], axis=-1)


def write_contract_glb(path: Path, faces, n: int, frames: int, seed: int = 5) -> np.ndarray:
    """A basis.quaternion.glb from DESIGN.md's layout alone, in plain float32; returns its frames."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 3)).astype(np.float32)
    u = (0.2 * rng.normal(size=(K, n, 4))).astype(np.float32)
    w = rng.normal(size=(frames, K, 4)).astype(np.float32)
    times = (np.arange(frames) / 30.0).astype(np.float32)
    scale, move = 1.5, np.array([0.25, -2.0, 0.5])
    blobs, views, accessors = [], [], []

    def add(array, kind, target=None, **extra):
        data = np.ascontiguousarray(array).tobytes()
        views.append({"buffer": 0, "byteOffset": sum(len(b) for b in blobs), "byteLength": len(data),
                      **({"target": target} if target else {})})
        blobs.append(data + b"\0" * (-len(data) % 4))
        ctype = {np.dtype(np.float32): 5126, np.dtype(np.uint16): 5123}[array.dtype]
        accessors.append({"bufferView": len(views) - 1, "componentType": ctype, "count": len(array),
                          "type": kind, **extra})
        return len(accessors) - 1

    position = add(base, "VEC3", 34962, min=base.min(0).tolist(), max=base.max(0).tolist())
    indices = add(np.asarray(faces, dtype=np.uint16).reshape(-1), "SCALAR", 34963)
    ext = {"components": [add(u[k], "VEC4") for k in range(K)], "weights": add(w.reshape(-1, 4), "VEC4"),
           "times": add(times, "SCALAR", min=[float(times[0])], max=[float(times[-1])])}
    binary = b"".join(blobs)
    doc = {"asset": {"version": "2.0", "generator": "tests/test_browser_decoder.py"}, "scene": 0,
           "scenes": [{"nodes": [0]}], "extensionsUsed": [EXTENSION],
           "nodes": [{"name": "root", "children": [1]},
                     {"name": "mesh", "mesh": 0, "translation": move.tolist(), "scale": [scale] * 3}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": position}, "indices": indices, "mode": 4,
                                       "extensions": {EXTENSION: ext}}]}],
           "buffers": [{"byteLength": len(binary)}], "bufferViews": views, "accessors": accessors}
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<III", 0x46546C67, 2, 28 + len(text) + len(binary)))
        fh.write(struct.pack("<II", len(text), 0x4E4F534A) + text)
        fh.write(struct.pack("<II", len(binary), 0x004E4942) + binary)
    local = base.astype(float)[None] + hamilton_im(u.astype(float)[None], w.astype(float)[:, :, None]).sum(axis=1)
    return scale * local + move


def glb_json(path: Path) -> dict:
    data = path.read_bytes()
    (length,) = struct.unpack("<I", data[12:16])
    return json.loads(data[20:20 + length])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """case -> (path, the frames qcore's reference decoder reads from it, expected frames or None)."""
    vertices, faces = articulated_tube(12, n_around=16, n_along=80, joints=2, seed=3)
    model = QPCA(K).fit(vertices)
    space = ShapeSpace.from_model("qpca", model, faces=faces)
    weights = model.transform(vertices)
    diagonal = float(np.linalg.norm(np.ptp(vertices.reshape(-1, 3), axis=0)))
    root = tmp_path_factory.mktemp("quaternion-glb")
    out = {}
    for case, budget in (("default", None), ("coarse", 1e-3 * diagonal), ("float32", 1e-9)):
        path = root / f"{case}.glb"
        write_quaternion_glb(path, space, weights, model.centroids_, error_budget=budget)
        out[case] = (path, decode_quaternion_frames(path), None)
    path = root / "contract.glb"
    expected = write_contract_glb(path, faces, vertices.shape[1], len(vertices))
    out["contract"] = (path, decode_quaternion_frames(path), expected)
    # the artifact itself: what `qshape decompose --method qpca` writes
    np.savez(root / "sequence.npz", vertices=vertices, faces=faces)
    proc = subprocess.run([sys.executable, "-m", "service.cli", "decompose", str(root / "sequence.npz"),
                           "--method", "qpca", "-k", str(K), "--out", str(root / "cli")],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    path = root / "cli" / "basis.quaternion.glb"
    out["cli"] = (path, decode_quaternion_frames(path), None)
    # align="rigid": the frames moved by large rotations and translations, the motions in the file's
    # rotations and translations (the root node's quaternion and position in three.js)
    from qcore.rigid import move
    from scipy.spatial.transform import Rotation

    # (within the view of the page's camera, which frames the first frame)
    R = Rotation.from_rotvec(np.linspace(0, 1.5, len(vertices))[:, None] * np.array([0.6, 0.0, 0.8])).as_matrix()
    t = np.linspace(0, 0.3 * diagonal, len(vertices))[:, None] * np.array([1.0, 0.5, 0.0])
    aligned = QPCA(K, align="rigid").fit(move(vertices, R, t))
    space = ShapeSpace.from_model("qpca", aligned, faces=faces)
    path = root / "aligned.glb"
    write_quaternion_glb(path, space, aligned.weights_, aligned.centroids_, motions=space.motions)
    out["aligned"] = (path, decode_quaternion_frames(path), None)
    return out


@pytest.fixture(scope="module")
def server(files, tmp_path_factory):
    """http://127.0.0.1:PORT serving /tools/gltf/ (page, three), /clients/ (the module) and /files/."""
    site = tmp_path_factory.mktemp("site")
    (site / "tools").mkdir()
    (site / "tools" / "gltf").symlink_to(TOOLS, target_is_directory=True)
    (site / "clients").symlink_to(REPO / "clients", target_is_directory=True)
    (site / "files").symlink_to(files["default"][0].parent, target_is_directory=True)

    class Handler(http.server.SimpleHTTPRequestHandler):
        extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                          ".js": "text/javascript", ".mjs": "text/javascript", ".glb": "model/gltf-binary"}

        def __init__(self, *args, **kwargs):
            super().__init__(*args, directory=str(site), **kwargs)

        def log_message(self, *args):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(5)


@pytest.fixture(scope="module")
def gpu(files, server):
    """case -> the page's report (tools/gltf/readback.mjs) for that file, one Chromium for all."""
    ok, reason = browser_ready()
    require(ok, reason)
    root = files["default"][0].parent
    urls = [f"{server}/tools/gltf/readback.html?glb=/files/{files[c][0].relative_to(root).as_posix()}" for c in CASES]
    started = time.perf_counter()
    proc = subprocess.run(["node", str(TOOLS / "browser.mjs"), "--timeout", "120", "--chromium", str(CHROMIUM),
                           *urls], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    pages = json.loads(proc.stdout)["pages"]
    print(f"\nbrowser: {time.perf_counter() - started:.1f} s for {len(pages)} files")
    return dict(zip(CASES, pages))


def deviation(gpu_positions, reference: np.ndarray) -> float:
    """max |gpu - reference| over the bounding box's diagonal of ``reference``."""
    got = np.asarray(gpu_positions, dtype=float).reshape(reference.shape)
    diagonal = float(np.linalg.norm(np.ptp(reference.reshape(-1, 3), axis=0)))
    return float(np.abs(got - reference).max()) / diagonal


def test_the_files_cover_the_formats(files):
    """The writer's cases hold what they are meant to test: integers, meshopt, the EXPONENTIAL filter."""
    def kinds(case):
        doc = glb_json(files[case][0])
        ext = doc["meshes"][0]["primitives"][0]["extensions"][EXTENSION]
        types = {doc["accessors"][a]["componentType"] for a in ext["components"]}
        filters = {v.get("extensions", {}).get("EXT_meshopt_compression", {}).get("filter", "NONE")
                   for v in doc["bufferViews"] if "EXT_meshopt_compression" in v.get("extensions", {})}
        return types, filters, "scales" in ext, "translations" in ext

    assert kinds("default")[:1] == ({5122},)                       # SHORT
    types, filters, scales, translations = kinds("coarse")
    assert 5120 in types and "EXPONENTIAL" in filters and scales and translations  # BYTE, filtered weights
    assert kinds("float32")[0] == {5126} and kinds("float32")[1]   # FLOAT, compressed
    assert kinds("contract") == ({5126}, set(), False, False)      # plain: no meshopt, no scales, no c_t
    assert kinds("cli")[2:] == (True, True)


@pytest.mark.parametrize("case", CASES)
def test_gpu_frames_match_the_reference_decoder(case, files, gpu):
    _, reference, expected = files[case]
    page = gpu[case]
    result = page["result"]
    assert result["gpu"]["webgl2"] and result["gpu"]["colorBufferFloat"], result["gpu"]
    assert (result["n"], result["K"], result["frameCount"]) == (reference.shape[1], K, len(reference))
    assert result["frameIndices"] == list(range(len(reference)))
    assert result["textureSize"] == [4096, 2]  # K n > 4096: the 2D layout is exercised
    worst = deviation(result["frames"], reference)
    print(f"\n{case}: max |GPU - decode_quaternion_frames| = {worst:.2e} of the bbox diagonal "
          f"({result['gpu']['renderer']})")
    assert worst <= TOLERANCE
    if expected is not None:  # the contract file: qcore's reader and the GPU against DESIGN.md's formula
        assert deviation(reference, expected) <= 1e-6
        assert deviation(result["frames"], expected) <= TOLERANCE


@pytest.mark.parametrize("case", CASES)
def test_set_time_and_set_weights(case, files, gpu):
    """setTime halfway between keyframes 0 and 1 is the mean frame; setWeights(0) the base shape."""
    path, reference, _ = files[case]
    result = gpu[case]["result"]
    numbers = read_quaternion_basis(path)
    if numbers.rotations is None:
        mid = 0.5 * (reference[0] + reference[1])
    else:  # halfway: mean weights and translations, the rotations slerped (glTF's LINEAR rotation)
        q0, q1 = (q / np.linalg.norm(q) for q in numbers.rotations[:2].astype(float))
        q = q0 + np.sign(q0 @ q1) * q1
        halfway = dataclasses.replace(numbers, weights=numbers.weights[:2].mean(0, keepdims=True),
                                      translations=numbers.translations[:2].mean(0, keepdims=True),
                                      rotations=(q / np.linalg.norm(q))[None], times=numbers.times[:1])
        mid = decode_quaternion_frames(halfway)[0]
    assert deviation(result["mid"], mid) <= TOLERANCE
    still = dataclasses.replace(numbers, weights=np.zeros_like(numbers.weights))
    assert deviation(result["zero"], decode_quaternion_frames(still)[result["zeroFrame"]]) <= TOLERANCE


@pytest.mark.parametrize("case", CASES)
def test_the_patched_material_renders(case, gpu):
    """The glTF's own material, patched, compiles, draws, and moves with the weights alone."""
    page = gpu[case]
    errors = [m["text"] for m in page["console"] if m["type"] == "error"]
    assert not errors and not page["pageErrors"], (errors, page["pageErrors"])
    assert page["result"]["rendered"] > 100
    assert page["result"]["visibleChanges"]
