"""qshape's shipped files against gltfpack's packing of the raw animation (meshoptimizer).

The alternative a user would pick to ship an animated mesh compactly is the raw animation as a
glTF with one morph target per frame, packed by gltfpack.  For each dataset this script

1. writes that raw GLB (float32): base POSITION = frame 0, target t = frame t - frame 0 for
   t = 0..f-1, the indices, and one animation of the morph weights with STEP interpolation whose
   keyframe t (time t / 30 s) has weight 1 on target t and 0 elsewhere;
2. runs the pinned gltfpack (``tools/gltfpack``, ``npm ci --prefix tools/gltfpack``) on it with
   ``-cc -vp N -af 0`` for N = 10, 12, 14.  ``-cc``: quantization (KHR_mesh_quantization) and
   EXT_meshopt_compression at the higher ratio; ``-af 0``: no resampling of the animation (the
   keyframes are at 30 Hz anyway, which is gltfpack's default rate); no ``-si``: no simplification
   (the default ratio is 1).  Its weights are stored as normalized 8-bit values, which hold 0 and
   1 exactly; the script checks that the output still has f keyframes and f targets;
3. decodes gltfpack's output with :func:`qcore.gltf_read.read_basis_frames` (pygltflib, the
   meshopt decoder, node transforms, KHR_mesh_quantization), maps every input vertex to the output
   vertex with the nearest full trajectory (a k-d tree on the (3f)-vectors; gltfpack reorders
   vertices), and measures E_RMS = sqrt(mean over frames and vertices of the squared distance),
   relative to the bounding-box diagonal of the input (all frames);
4. runs ``worker.pipeline.decompose`` for ``pca`` (K = min(f - 1, 100)) and ``qpca``
   (K = min(f - 1, 60)) and reads ``rate_distortion`` from its result: for every K the bytes of
   ``basis.compact.glb`` (both methods) and ``basis.quaternion.glb`` (qpca) and their frames'
   E_RMS against the input (``file_erms``);
5. for each gltfpack level picks qshape's smallest file (any method, K and form) whose relative
   E_RMS is at most gltfpack's, writes it (``decompose`` at that K, what a user asking for that K
   gets), decodes it here (``read_basis_frames``, or this script's own decoder of the
   ``QSHAPE_quaternion_basis`` contract) to check its E_RMS, reads its accessors, and prints file
   bytes, E_RMS, the ratio qshape / gltfpack, and the GPU-resident bytes of each;
6. for comparison, not what qshape ships: the smallest file when the quantization may spend the
   gap between the model's error and gltfpack's (``error_budget = 0.95 sqrt(E_gltfpack² - E_model²)``
   through ``encode_basis_glb`` / ``encode_quaternion_glb``) instead of rate_distortion's 0.4 of the
   model's error.

GPU-resident bytes count what a renderer uploads and keeps per file, from the accessors each file
holds: the base POSITION and the morph targets (or, for ``basis.quaternion.glb``, the quaternion
components of ``QSHAPE_quaternion_basis``) at their stored component type and stride, plus the
animation's data (weights, times, translations; the quaternion weights of the extension).  The
triangle indices are the same for both and left out.  K/f is the number of components over the
number of frames (a quaternion component is 4 targets in ``basis.compact.glb``).

    .venv/bin/python benchmarks/bench_compression.py [--datasets DIR] [--quick] [--pca-k K] [--qpca-k K]
                                                     [--gltfpack PATH] [--keep DIR]

``--datasets`` defaults to ``$QSHAPE_DATASETS`` or ``../shared/datasets``; ``--quick`` runs
horse-gallop only, with smaller K.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from qcore.gltf_read import read_basis_frames  # noqa: E402
from qcore.io import load_sequence  # noqa: E402
from worker.pipeline import DecompositionSpec, decompose  # noqa: E402

DATASETS = Path(os.environ.get("QSHAPE_DATASETS", ROOT.parent / "shared" / "datasets"))
GLTFPACK = ROOT / "tools" / "gltfpack" / "node_modules" / ".bin" / "gltfpack"
LEVELS = (10, 12, 14)
FPS = 30.0  # gltfpack's default resampling rate; -af 0 turns resampling off anyway

_FLOAT, _UINT = 5126, 5125
_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_COMPONENT_NAMES = {5120: "i8", 5121: "u8", 5122: "i16", 5123: "u16", 5125: "u32", 5126: "f32"}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# --------------------------------------------------------------------------------------------
# the raw animation as a GLB


def write_raw_glb(path: Path, vertices: np.ndarray, faces: np.ndarray) -> int:
    """Frame 0 as base POSITION, one float32 target per frame (frame t - frame 0), STEP weights."""
    v = np.asarray(vertices, dtype=np.float32)
    f, n, _ = v.shape
    chunks, views, accessors = [], [], []
    length = 0

    def view(data: bytes, target=None) -> int:
        nonlocal length
        views.append({"buffer": 0, "byteOffset": length, "byteLength": len(data), **({"target": target} if target else {})})
        pad = -len(data) % 4
        chunks.append(data + b"\0" * pad)
        length += len(data) + pad
        return len(views) - 1

    def accessor(**fields) -> int:
        accessors.append(fields)
        return len(accessors) - 1

    def vec3(a: np.ndarray) -> int:
        a = np.ascontiguousarray(a, dtype="<f4")
        return accessor(bufferView=view(a.tobytes(), 34962), componentType=_FLOAT, count=len(a), type="VEC3",
                        min=[float(x) for x in a.min(axis=0)], max=[float(x) for x in a.max(axis=0)])

    base = vec3(v[0])
    idx = np.ascontiguousarray(faces, dtype="<u4").reshape(-1)
    indices = accessor(bufferView=view(idx.tobytes(), 34963), componentType=_UINT, count=int(idx.size), type="SCALAR")
    targets = [{"POSITION": vec3(v[t] - v[0])} for t in range(f)]
    times = (np.arange(f) / FPS).astype("<f4")
    t_acc = accessor(bufferView=view(times.tobytes()), componentType=_FLOAT, count=f, type="SCALAR",
                     min=[float(times[0])], max=[float(times[-1])])
    weights = np.eye(f, dtype="<f4")  # keyframe t: weight 1 on target t
    w_acc = accessor(bufferView=view(weights.tobytes()), componentType=_FLOAT, count=f * f, type="SCALAR")
    doc = {
        "asset": {"version": "2.0", "generator": "qshape benchmarks/bench_compression.py"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"name": "sequence", "mesh": 0}],
        "meshes": [{"name": "sequence", "weights": [0.0] * f,
                    "primitives": [{"attributes": {"POSITION": base}, "indices": indices, "mode": 4, "targets": targets}]}],
        "animations": [{"name": "frames", "samplers": [{"input": t_acc, "output": w_acc, "interpolation": "STEP"}],
                        "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}],
        "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": length}],
    }
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = b"".join(chunks)
    data = (struct.pack("<4sII", b"glTF", 2, 28 + len(text) + len(binary)) + struct.pack("<II", len(text), 0x4E4F534A)
            + text + struct.pack("<II", len(binary), 0x004E4942) + binary)
    path.write_bytes(data)
    return len(data)


# --------------------------------------------------------------------------------------------
# reading files


def read_glb(path: Path) -> tuple[dict, bytes]:
    """A GLB's JSON and its BIN chunk."""
    data = path.read_bytes()
    magic, _, _ = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF":
        raise ValueError(f"{path}: not a GLB")
    length, kind = struct.unpack_from("<II", data, 12)
    if kind != 0x4E4F534A:
        raise ValueError(f"{path}: first chunk is not JSON")
    doc = json.loads(data[20:20 + length])
    rest = 20 + length
    binary = b""
    if rest + 8 <= len(data):
        blen, _ = struct.unpack_from("<II", data, rest)
        binary = data[rest + 8: rest + 8 + blen]
    return doc, binary


def glb_json(path: Path) -> dict:
    return read_glb(path)[0]


class Accessors:
    """Accessors of a GLB as float64 (count, width): strides, meshopt-compressed views (and their
    filters), normalized integers, sparse and empty accessors.  Independent of qcore's readers."""

    _DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
    _NORMALIZE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}

    def __init__(self, path: Path):
        self.doc, self.binary = read_glb(path)
        self._views = {}

    def _view(self, index: int) -> tuple[bytes, int | None]:
        if index not in self._views:
            view = self.doc["bufferViews"][index]
            exts = view.get("extensions") or {}
            ext = exts.get("EXT_meshopt_compression") or exts.get("KHR_meshopt_compression")
            if ext is not None:
                import meshopt

                start = ext.get("byteOffset", 0)
                src = self._buffer(ext["buffer"])[start: start + ext["byteLength"]]
                data = np.asarray(meshopt.decode_gltf_buffer(bytes(src), ext["count"], ext["byteStride"], ext["mode"],
                                                             ext.get("filter", "NONE"))).tobytes()
            else:
                start = view.get("byteOffset", 0)
                data = self._buffer(view["buffer"])[start: start + view["byteLength"]]
            self._views[index] = (bytes(data), view.get("byteStride"))
        return self._views[index]

    def _buffer(self, index: int) -> bytes:
        if index != 0 or self.doc["buffers"][0].get("uri") is not None:
            raise ValueError(f"buffer {index} is not the GLB's binary chunk")
        return self.binary

    def _array(self, view: int, offset: int, component: int, width: int, count: int) -> np.ndarray:
        data, stride = self._view(view)
        dtype = np.dtype(self._DTYPES[component])
        return np.ndarray((count, width), dtype=dtype, buffer=data, offset=offset,
                          strides=(stride or dtype.itemsize * width, dtype.itemsize)).astype(np.float64)

    def __call__(self, index: int) -> np.ndarray:
        acc = self.doc["accessors"][index]
        component, count, width = acc["componentType"], acc["count"], _WIDTHS[acc["type"]]
        if acc.get("bufferView") is None:
            out = np.zeros((count, width))
        else:
            out = self._array(acc["bufferView"], acc.get("byteOffset", 0), component, width, count)
        sparse = acc.get("sparse")
        if sparse is not None:
            ind, val = sparse["indices"], sparse["values"]
            idx = self._array(ind["bufferView"], ind.get("byteOffset", 0), ind["componentType"], 1, sparse["count"])
            out = out.copy()
            out[idx[:, 0].astype(np.int64)] = self._array(val["bufferView"], val.get("byteOffset", 0), component, width,
                                                          sparse["count"])
        if acc.get("normalized") and component in self._NORMALIZE:
            out = np.maximum(out / self._NORMALIZE[component], -1.0)
        return out


def _local_matrix(node: dict) -> np.ndarray:
    if node.get("matrix") is not None:
        return np.asarray(node["matrix"], dtype=float).reshape(4, 4).T
    x, y, z, w = node.get("rotation") or [0.0, 0.0, 0.0, 1.0]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    out = np.eye(4)
    out[:3, :3] = R * np.asarray(node.get("scale") or [1.0, 1.0, 1.0], dtype=float)[None, :]
    out[:3, 3] = node.get("translation") or [0.0, 0.0, 0.0]
    return out


def read_quaternion_frames(path: Path) -> np.ndarray:
    """Every frame of a ``basis.quaternion.glb`` by the contract of DESIGN.md:
    ``frame t = M (POSITION + sum_k Im(u_k w_tk)) + c_t`` (Hamilton product, basis on the left),
    with M the transform of the node that holds the mesh (its dequantization)."""
    acc = Accessors(path)
    doc = acc.doc
    node = next(nd for nd in doc["nodes"] if nd.get("mesh") is not None)
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    ext = prim["extensions"]["QSHAPE_quaternion_basis"]
    base = acc(prim["attributes"]["POSITION"])
    scales = ext.get("scales") or [1.0] * len(ext["components"])
    U = np.stack([s * acc(a) for s, a in zip(scales, ext["components"])])  # (K, n, 4) as (w, x, y, z)
    K = len(U)
    W = acc(ext["weights"]).reshape(-1, K, 4)  # (f, K, 4)
    u0, u1, u2, u3 = (U[..., p] for p in range(4))
    T = np.stack([np.stack(c, axis=-1) for c in ((u1, u2, u3), (u0, u3, -u2), (-u3, u0, u1), (u2, -u1, u0))],
                 axis=1)  # (K, 4, n, 3): Im(u), Im(u i), Im(u j), Im(u k)
    local = base[None] + np.einsum("fkp,kpnc->fnc", W, T)
    M = _local_matrix(node)
    frames = local @ M[:3, :3].T + M[:3, 3]
    if ext.get("translations") is not None:
        frames = frames + acc(ext["translations"])[:, None, :]
    return frames


def _accessor_bytes(doc: dict, index: int, vertex: bool) -> int:
    """Bytes that accessor ``index`` occupies once decoded: count x (stride or element size).

    A vertex attribute takes its buffer view's byteStride (glTF aligns attribute elements to 4
    bytes, so a tightly packed one is rounded up to 4); animation data is tightly packed.
    """
    acc = doc["accessors"][index]
    size = _COMPONENT_BYTES[acc["componentType"]] * _WIDTHS[acc["type"]]
    stride = size
    if vertex:
        stride = (size + 3) // 4 * 4
        if acc.get("bufferView") is not None:
            stride = doc["bufferViews"][acc["bufferView"]].get("byteStride") or stride
    return int(acc["count"]) * int(stride)


def _kinds(doc: dict, indices) -> str:
    seen = {}
    for i in indices:
        acc = doc["accessors"][i]
        key = f"{_COMPONENT_NAMES[acc['componentType']]}{acc['type'].lower().replace('scalar', '')}"
        seen[key] = seen.get(key, 0) + 1
    return ", ".join(f"{c} {k}" for k, c in seen.items())


def resident_bytes(path: Path) -> dict:
    """GPU-resident bytes of a file: base + targets (or quaternion components) + animation data."""
    doc = glb_json(path)
    prim = doc["meshes"][0]["primitives"][0]
    base = [prim["attributes"]["POSITION"]]
    ext = (prim.get("extensions") or {}).get("QSHAPE_quaternion_basis")
    if ext is not None:  # the quaternion runtime: components, not the 12n-float morph targets
        shape = list(ext["components"])
        anim = [ext["weights"]] + [ext[k] for k in ("times", "translations") if ext.get(k) is not None]
    else:
        shape = [t["POSITION"] for t in prim.get("targets") or []]
        anim = sorted({s[k] for a in doc.get("animations") or [] for s in a["samplers"] for k in ("input", "output")})
    vertex = sum(_accessor_bytes(doc, i, True) for i in base + shape)
    animation = sum(_accessor_bytes(doc, i, False) for i in anim)
    return {"vertex": vertex, "animation": animation, "total": vertex + animation, "n_shape": len(shape),
            "base_kinds": _kinds(doc, base), "shape_kinds": _kinds(doc, shape),
            "n_keyframes": _keyframes(doc, ext)}


def _keyframes(doc: dict, ext) -> int | None:
    if ext is not None and ext.get("times") is not None:
        return int(doc["accessors"][ext["times"]]["count"])
    anims = doc.get("animations") or []
    if not anims:
        return None
    return int(doc["accessors"][anims[0]["samplers"][0]["input"]]["count"])


def match_trajectories(reference: np.ndarray, decoded: np.ndarray) -> np.ndarray:
    """For every reference vertex the decoded vertex with the nearest full trajectory: (n,) indices."""
    f = reference.shape[0]
    if decoded.shape[0] != f:
        raise ValueError(f"decoded {decoded.shape[0]} frames, expected {f}")
    ref = reference.transpose(1, 0, 2).reshape(reference.shape[1], 3 * f)
    dec = decoded.transpose(1, 0, 2).reshape(decoded.shape[1], 3 * f)
    _, idx = cKDTree(dec).query(ref)
    return idx


def rel_erms(reference: np.ndarray, frames: np.ndarray, diag: float) -> float:
    return float(np.sqrt(np.mean(np.sum((frames - reference) ** 2, axis=-1)))) / diag


# --------------------------------------------------------------------------------------------
# the two sides


def run_gltfpack(gltfpack: Path, raw: Path, out: Path, bits: int) -> float:
    cmd = [str(gltfpack), "-i", str(raw), "-o", str(out), "-cc", "-vp", str(bits), "-af", "0"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}{proc.stderr}")
    return time.perf_counter() - t0


def gltfpack_side(gltfpack: Path, raw: Path, work: Path, v: np.ndarray, diag: float) -> list[dict]:
    f, n = v.shape[:2]
    rows = []
    for bits in LEVELS:
        out = work / f"gltfpack-vp{bits}.glb"
        seconds = run_gltfpack(gltfpack, raw, out, bits)
        res = resident_bytes(out)
        if res["n_keyframes"] != f or res["n_shape"] != f:
            raise SystemExit(f"{out}: gltfpack kept {res['n_keyframes']} keyframes and {res['n_shape']} targets "
                             f"of {f}; the comparison needs every frame")
        decoded = read_basis_frames(out)
        idx = match_trajectories(v, decoded)
        rows.append({"bits": bits, "path": out, "bytes": out.stat().st_size, "seconds": seconds,
                     "n_out": decoded.shape[1], "matched": int(np.unique(idx).size),
                     "erms": rel_erms(v, decoded[:, idx], diag), "resident": res})
    return rows


def qshape_runs(sequence, work: Path, k_pca: int, k_qpca: int) -> dict:
    runs = {}
    for method, k in (("pca", k_pca), ("qpca", k_qpca)):
        out = work / f"{method}-K{k}"
        t0 = time.perf_counter()
        with warnings.catch_warnings():  # "numerical rank r; keeping r of the K requested": printed below
            warnings.simplefilter("ignore", RuntimeWarning)
            result = decompose(sequence, DecompositionSpec(method, n_components=k, folds=None), out)
        runs[method] = {"result": result, "dir": out, "seconds": time.perf_counter() - t0, "requested": k,
                        "k": int(result["n_components"])}
    return runs


FORMS = {"compact_glb": "basis.compact.glb", "quaternion_glb": "basis.quaternion.glb"}


def qshape_candidates(runs: dict, diag: float) -> list[dict]:
    """Every (method, K, form) of the rate_distortion lists with its bytes and relative file E_RMS."""
    out = []
    for method, run in runs.items():
        rd = run["result"].get("rate_distortion")
        if not rd:
            continue
        for entry in rd:
            for form in FORMS:
                size = (entry.get("bytes") or {}).get(form)
                err = (entry.get("file_erms") or {}).get(form)
                if size is None or err is None:
                    continue
                out.append({"method": method, "k": int(entry["components"]), "form": form, "bytes": int(size),
                            "erms": float(err) / diag, "train_erms": entry.get("train_erms")})
    return out


def materialize(sequence, pick: dict, work: Path) -> Path:
    """Write the picked file by a decomposition at its K, so that its accessors can be read."""
    out = work / f"{pick['method']}-K{pick['k']}-pick"
    if not (out / FORMS[pick["form"]]).exists():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            decompose(sequence, DecompositionSpec(pick["method"], n_components=pick["k"], folds=None), out)
    return out / FORMS[pick["form"]]


def at_target(runs: dict, v: np.ndarray, target: float, work: Path, tag: str) -> dict | None:
    """qshape's smallest file at E_RMS <= ``target`` (absolute) when its quantization may spend the gap
    between the model's error and the target, ``error_budget = 0.95 sqrt(target² - train_erms²)``,
    instead of rate_distortion's fixed share of the model's error.  Not what qshape ships: what a
    target-driven budget would give.  Every K whose model error is below the target is tried."""
    from qcore.gltf_quaternion import encode_quaternion_glb
    from qcore.gltf_write import encode_basis_glb
    from qcore.shape_space import ShapeSpace

    best = None
    for method, run in runs.items():
        result, folder = run["result"], run["dir"]
        train = result["error_curves"]["train_erms"]
        ks = [k for k in range(1, len(train) + 1) if train[k - 1] < target]
        if not ks:
            continue
        full = ShapeSpace.load(folder / "model.npz")
        weights = np.load(folder / "weights.npy").astype(np.float64)
        centroids = np.load(folder / "centroids.npy").astype(np.float64)
        extras = {"input_sha256": result["input_sha256"]}
        for k in ks:
            space = full if k == full.n_components else full.truncated(k)
            w = weights[:, :k]
            budget = 0.95 * float(np.sqrt(target ** 2 - train[k - 1] ** 2))
            encoders = {"compact_glb": lambda: encode_basis_glb(space, w, centroids, compact="meshopt", error_budget=budget,
                                                                extras=extras, reference=v)}
            if space.quaternion:
                encoders["quaternion_glb"] = lambda: encode_quaternion_glb(space, w, centroids, error_budget=budget,
                                                                           extras=extras, reference=v)
            for form, encode in encoders.items():
                data, info = encode()
                if info.input_e_rms <= target and (best is None or len(data) < best["bytes"]):
                    best = {"method": method, "k": k, "form": form, "bytes": len(data), "erms_abs": info.input_e_rms,
                            "data": data, "budget": budget}
    if best is None:
        return None
    path = work / f"target-{tag}-{best['method']}-K{best['k']}-{FORMS[best['form']]}"
    path.write_bytes(best.pop("data"))
    best["path"] = path
    return best


# --------------------------------------------------------------------------------------------


def bench_dataset(path: Path, gltfpack: Path, work: Path, caps: tuple[int, int]) -> dict:
    sequence = load_sequence(path)
    v = sequence.vertices.astype(np.float64)
    f, n = v.shape[:2]
    flat = v.reshape(-1, 3)
    diag = float(np.linalg.norm(flat.max(axis=0) - flat.min(axis=0)))
    work.mkdir(parents=True, exist_ok=True)
    raw = work / "raw.glb"
    raw_bytes = write_raw_glb(raw, sequence.vertices, sequence.faces)
    print(f"\n== {path.name}: {f} frames x {n} vertices, {sequence.n_faces} faces; bbox diagonal {diag:.4g}")
    print(f"raw animation GLB (float32, {f} targets, STEP weights): {raw_bytes:,} bytes; "
          f"raw float32 frames {f * n * 12:,} bytes")

    packed = gltfpack_side(gltfpack, raw, work, v, diag)
    print("\ngltfpack " + _gltfpack_version(gltfpack) + " -cc -vp N -af 0:")
    print(f"{'-vp':>4} {'bytes':>11} {'E_RMS/diag':>11} {'vertices':>9} {'GPU bytes':>11}  stored as")
    for r in packed:
        res = r["resident"]
        print(f"{r['bits']:>4} {r['bytes']:>11,} {r['erms']:>11.3e} {r['n_out']:>9} {res['total']:>11,}  "
              f"base {res['base_kinds']}; targets {res['shape_kinds']}")

    k_cap_pca, k_cap_qpca = caps
    runs = qshape_runs(sequence, work, min(f - 1, k_cap_pca), min(f - 1, k_cap_qpca))
    for method, run in runs.items():
        kept = "" if run["k"] == run["requested"] else f" (asked {run['requested']}; the data's numerical rank)"
        print(f"qshape {method} K = {run['k']}{kept}: decompose {run['seconds']:.1f} s")
    cands = qshape_candidates(runs, diag)
    summary = {"dataset": path.name, "frames": f, "vertices": n, "diag": diag, "raw_glb_bytes": raw_bytes,
               "gltfpack": [{k: r[k] for k in ("bits", "bytes", "erms", "n_out")} | {"gpu": r["resident"]["total"]}
                            for r in packed], "picks": []}
    if not cands:
        print("\nqshape: result.json has no rate_distortion (with bytes and file_erms) yet; no comparison")
        return summary

    print(f"\nqshape's smallest file with E_RMS <= gltfpack's (any of pca K <= {runs['pca']['k']}, "
          f"qpca K <= {runs['qpca']['k']}; compact_glb, quaternion_glb):")
    head = (f"{'-vp':>4} {'gltfpack B':>11} {'E_RMS':>9} | {'qshape pick':<26} {'bytes':>10} {'E_RMS':>9} "
            f"{'ratio':>6} | {'GPU gltfpack':>12} {'GPU qshape':>11} {'ratio':>6} {'K/f':>7}")
    print(head)
    print("-" * len(head))
    for r in packed:
        fits = [c for c in cands if c["erms"] <= r["erms"]]
        if not fits:
            best = min(cands, key=lambda c: c["erms"])
            print(f"{r['bits']:>4} {r['bytes']:>11,} {r['erms']:>9.2e} | none reaches it (best: {best['method']} "
                  f"K={best['k']} {best['form']} E_RMS {best['erms']:.2e}, {best['bytes']:,} B)")
            summary["picks"].append({"bits": r["bits"], "pick": None})
            continue
        pick = min(fits, key=lambda c: (c["bytes"], c["erms"]))
        file = materialize(sequence, pick, work)
        res = resident_bytes(file)
        written = file.stat().st_size
        frames = read_quaternion_frames(file) if pick["form"] == "quaternion_glb" else read_basis_frames(file)
        checked = rel_erms(v, frames, diag)
        note = f"  decoded here: E_RMS {checked:.2e}"
        if written != pick["bytes"]:
            note += f"; the file written at K={pick['k']} has {written:,} B"
        k_over_f = pick["k"] / f
        label = f"{pick['method']} K={pick['k']} {pick['form']}"
        print(f"{r['bits']:>4} {r['bytes']:>11,} {r['erms']:>9.2e} | {label:<26} {pick['bytes']:>10,} "
              f"{pick['erms']:>9.2e} {pick['bytes'] / r['bytes']:>6.3f} | {r['resident']['total']:>12,} "
              f"{res['total']:>11,} {res['total'] / r['resident']['total']:>6.3f} {pick['k']:>3}/{f:<3}{note}")
        summary["picks"].append({"bits": r["bits"], **pick, "gpu": res["total"], "gpu_kinds": res["shape_kinds"],
                                 "k_over_f": k_over_f, "checked_erms": checked, "written_bytes": written})
    print("\nGPU bytes: base POSITION + morph targets (quaternion_glb: its VEC4 components) at their stored types "
          "and strides, plus the animation data (weights, times, translations); indices left out (the same in both)")
    for p in summary["picks"]:
        if p.get("pick", True) is not None and "method" in p:
            print(f"  -vp {p['bits']}: qshape {p['method']} K={p['k']} {p['form']}: components stored as {p['gpu_kinds']}")

    print("\nnot shipped, for comparison: qshape's smallest file when its quantization may spend the gap to gltfpack's "
          "error\n(error_budget = 0.95 sqrt(E_gltfpack² - E_model²), every K whose model error is below it; "
          "rate_distortion spends 0.4 E_model):")
    print(f"{'-vp':>4} {'gltfpack B':>11} {'E_RMS':>9} | {'qshape at target':<26} {'bytes':>10} {'E_RMS':>9} "
          f"{'ratio':>6} | {'GPU qshape':>11} {'ratio':>6}")
    for r in packed:
        best = at_target(runs, v, r["erms"] * diag, work, f"vp{r['bits']}")
        if best is None:
            print(f"{r['bits']:>4} {r['bytes']:>11,} {r['erms']:>9.2e} | no K's model error is below it")
            continue
        res = resident_bytes(best["path"])
        frames = read_quaternion_frames(best["path"]) if best["form"] == "quaternion_glb" else read_basis_frames(best["path"])
        checked = rel_erms(v, frames, diag)
        label = f"{best['method']} K={best['k']} {best['form']}"
        print(f"{r['bits']:>4} {r['bytes']:>11,} {r['erms']:>9.2e} | {label:<26} {best['bytes']:>10,} {checked:>9.2e} "
              f"{best['bytes'] / r['bytes']:>6.3f} | {res['total']:>11,} {res['total'] / r['resident']['total']:>6.3f}"
              f"  {res['shape_kinds']}")
        summary["at_target"] = summary.get("at_target", []) + [{"bits": r["bits"], "method": best["method"], "k": best["k"],
                                                                "form": best["form"], "bytes": best["bytes"],
                                                                "erms": checked, "gpu": res["total"]}]
    return summary


def _gltfpack_version(gltfpack: Path) -> str:
    proc = subprocess.run([str(gltfpack), "-v"], capture_output=True, text=True)
    return (proc.stdout or proc.stderr).strip().split("\n")[0].replace("gltfpack ", "") or "?"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", type=Path, default=DATASETS,
                        help="folder with horse-gallop.npz and pcow.npz (default $QSHAPE_DATASETS or ../shared/datasets)")
    parser.add_argument("--quick", action="store_true", help="horse-gallop only, pca K <= 20, qpca K <= 12")
    parser.add_argument("--gltfpack", type=Path, default=GLTFPACK, help="gltfpack executable (default: tools/gltfpack's)")
    parser.add_argument("--pca-k", type=int, default=None, help="largest pca K (default min(f - 1, 100); --quick 20)")
    parser.add_argument("--qpca-k", type=int, default=None, help="largest qpca K (default min(f - 1, 60); --quick 12)")
    parser.add_argument("--keep", type=Path, default=None, help="keep the files written here (default: a temporary folder)")
    args = parser.parse_args()
    if not args.gltfpack.exists():
        raise SystemExit(f"{args.gltfpack}: not found; run npm ci --prefix tools/gltfpack")
    names = ["horse-gallop.npz"] if args.quick else ["horse-gallop.npz", "pcow.npz"]
    paths = [args.datasets / name for name in names]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise SystemExit(f"missing datasets: {', '.join(missing)} (--datasets DIR or $QSHAPE_DATASETS)")
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-compression-"))
    try:
        for p in paths:
            caps = (args.pca_k or (20 if args.quick else 100), args.qpca_k or (12 if args.quick else 60))
            bench_dataset(p, args.gltfpack, work / p.stem, caps)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
