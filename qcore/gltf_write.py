"""A shape space as glTF 2.0 morph targets (DESIGN.md, "glTF output"), and the independent read-back.

:func:`write_basis_glb` writes one GLB whose mesh, base POSITION plus morph targets, reproduces
every training frame, with an animation that replays the training sequence:

* **Targets.**  A real component ``u`` is one target.  A quaternion component ``u`` is four: the
  vector parts of ``u``, ``u i``, ``u j`` and ``u k``, because for a weight ``w = a + b i + c j + d k``

      Im(u w) = a Im(u) + b Im(u i) + c Im(u j) + d Im(u k),

  so a frame ``Im(Σ_k u_k w_k)`` (4.18, section 4.3) is a plain linear blend of targets with the
  four parts of each quaternion weight as morph weights.  With ``u = (u0, u1, u2, u3)``:
  ``Im(u) = (u1, u2, u3)``, ``Im(u i) = (u0, u3, -u2)``, ``Im(u j) = (-u3, u0, u1)``,
  ``Im(u k) = (u2, -u1, u0)``.  ``mesh.extras.targetNames`` names them ``c0`` ... (real) or
  ``c0.w, c0.x, c0.y, c0.z, c1.w, ...`` (quaternion; ``cK`` is ``components[K]`` and the suffix
  the part of its weight that drives the target).
* **Base POSITION.**  It must render sensibly with all morph weights at zero (the glTF default).
  For the sparse methods that is the rest shape of (5.3): frames are ``rest + U W`` (5.27), so
  the animated weights are the method's own weights.  For pca/qpca zero weights give the zero
  shape (all vertices at the origin, the mean shape lives in the first component, section 6.2.2),
  so the base is the reconstruction of training frame 0 (centred), and the animation carries the
  weights relative to frame 0's, ``w_i - w_0`` -- by linearity ``base + Σ (w_i - w_0) t = U w_i``.
  ``extras.qshape.base`` records the choice and ``w_0``, so absolute weights are ``animated + w_0``.
* **Animation.**  One clip of ``frames`` keyframes at ``fps``: the morph weights and, for
  pca/qpca, the per-frame centroid (4.21) as the translation of the node (the node's static
  translation is frame 0's centroid, so the file shows training frame 0 without the animation).
* **Sparse components** (the SPLOCS family) move few vertices: each target whose sparse accessor
  (an index and the values per moved vertex) is smaller than a dense one is stored that way; the
  four targets of a quaternion component share one index list.
* **Compact variants** (``compact=``): ``"quantized"`` stores the base and targets as 16-bit
  integers (KHR_mesh_quantization): positions ``o + s q`` with the dequantization ``s, o`` as the
  mesh node's scale and translation (its parent node carries the animated centroid), targets
  ``q_m = round(32767 t_m / a_m)`` with the per-target factor ``a_m / (32767 s)`` folded into the
  animated weights.  Integer, not normalized, attributes keep the file meaningful to readers that
  ignore ``normalized`` (trimesh).  ``"meshopt"`` additionally compresses the buffer views with
  EXT_meshopt_compression when the ``meshopt`` package (meshoptimizer's encoder) is installed.
  The E_RMS of the file's frames against the exact reconstruction is in ``extras.qshape.quantization``
  and in the returned :class:`GlbInfo`.

``extras.qshape`` also holds the method, eigenvalues or sparsity, the parameters and the
preprocessing (rest shape -- the base accessor --, box scale and offset, standard deviation,
centroids).  No normals are written: morph targets would have to carry normal deltas for them to
stay right while animating, and renderers (three.js) shade a mesh without normals flat.

:func:`read_basis_frames` rebuilds every keyframe from the file's own accessors with pygltflib
(base + Σ weight × target, then the node transforms with the animated translation) -- the
independent check of a written file.
"""

from __future__ import annotations

import json
import math
import numbers
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic
from .metrics import e_rms
from .shape_space import ShapeSpace

__all__ = ["write_basis_glb", "read_basis_frames", "read_basis_extras", "basis_targets", "GlbInfo", "COMPACT"]

COMPACT = (None, "quantized", "meshopt")

_FLOAT, _SHORT, _USHORT, _UINT = 5126, 5122, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_POINTS, _TRIANGLES = 0, 4
_QMAX = 32767
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = b"glTF", 0x4E4F534A, 0x004E4942


@dataclass(frozen=True)
class GlbInfo:
    """What :func:`write_basis_glb` wrote.

    ``bytes``: file size; ``n_targets``: morph targets; ``sparse_targets``: those stored as sparse
    accessors; ``e_rms`` / ``max_error``: E_RMS (6.1) and the largest vertex error of the file's
    frames (as the file's numbers give them) against ``space.decode(weights, centroids)`` --
    float32 rounding for the plain file, the quantization error for the compact ones.
    """

    path: Path
    bytes: int
    compact: str | None
    n_targets: int
    sparse_targets: int
    e_rms: float
    max_error: float


# --------------------------------------------------------------------------------------------
# targets


def basis_targets(space: ShapeSpace) -> tuple[np.ndarray, list[str]]:
    """The morph target displacements (M, n, 3) of a shape space and their names.

    Real: target k is component k.  Quaternion: targets 4k..4k+3 are Im(u), Im(u i), Im(u j),
    Im(u k) of component k, driven by the w, x, y, z parts of its weight.
    """
    U = space.components
    K = space.n_components
    if not space.quaternion:
        return U.copy(), [f"c{k}" for k in range(K)]
    u0, u1, u2, u3 = (U[..., p] for p in range(4))
    T = np.stack([
        np.stack([u1, u2, u3], axis=-1),  # Im(u)
        np.stack([u0, u3, -u2], axis=-1),  # Im(u i)
        np.stack([-u3, u0, u1], axis=-1),  # Im(u j)
        np.stack([u2, -u1, u0], axis=-1),  # Im(u k)
    ], axis=1)  # (K, 4, n, 3)
    names = [f"c{k}.{p}" for k in range(K) for p in "wxyz"]
    return T.reshape(4 * K, U.shape[1], 3), names


# --------------------------------------------------------------------------------------------
# the binary buffer


class _Builder:
    """Buffer views (4-byte aligned) and accessors of one GLB buffer."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []
        self.meshopt: list[dict | None] = []  # per view: how EXT_meshopt_compression may encode it

    def view(self, data: bytes, *, target=None, stride=None, meshopt=None) -> int:
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if stride is not None:
            view["byteStride"] = stride
        if target is not None:
            view["target"] = target
        self.chunks.append(data)
        self.length += len(data)
        pad = -self.length % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.length += pad
        self.views.append(view)
        self.meshopt.append(meshopt)
        return len(self.views) - 1

    def accessor(self, **fields) -> int:
        self.accessors.append({k: v for k, v in fields.items() if v is not None})
        return len(self.accessors) - 1

    def vec3_attribute(self, values: np.ndarray, quantized: bool) -> int:
        """A dense VEC3 vertex attribute: float32, or int16 padded to 8-byte rows."""
        if quantized:
            rows = np.zeros((len(values), 4), dtype="<i2")
            rows[:, :3] = values
            view = self.view(rows.tobytes(), target=_ARRAY_BUFFER, stride=8, meshopt=("ATTRIBUTES", 8, len(values)))
            kind = _SHORT
        else:
            data = np.ascontiguousarray(values, dtype="<f4")
            view = self.view(data.tobytes(), target=_ARRAY_BUFFER, stride=12, meshopt=("ATTRIBUTES", 12, len(values)))
            kind = _FLOAT
        return self.accessor(bufferView=view, componentType=kind, count=len(values), type="VEC3",
                             min=_bound(values.min(axis=0), quantized), max=_bound(values.max(axis=0), quantized))

    def bin(self) -> bytes:
        return b"".join(self.chunks)


def _bound(values, integer: bool) -> list:
    """accessor.min/max entries: exact float32 values, or integers for integer accessors."""
    if integer:
        return [int(v) for v in values]
    return [float(np.float32(v)) for v in values]


def _to_float32(a: np.ndarray) -> np.ndarray:
    out = np.asarray(a, dtype=np.float32)
    if not np.isfinite(out).all():
        raise ValueError("values overflow float32 (|x| > 3.4e38)")
    return out


# --------------------------------------------------------------------------------------------
# writing


def _check_args(space, weights, centroids, compact, fps, extras):
    if not isinstance(space, ShapeSpace):
        raise ValueError(f"space must be a ShapeSpace, got {type(space).__name__}")
    if compact not in COMPACT:
        raise ValueError(f"compact must be one of {COMPACT}, got {compact!r}")
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    w = space.check_weights(weights)
    c = space.check_centroids(centroids, len(w))
    if extras is not None:
        if not isinstance(extras, dict):
            raise ValueError(f"extras must be a dict of JSON values, got {type(extras).__name__}")
        try:
            json.dumps(extras, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"extras must be JSON values: {exc}") from None
    if compact == "meshopt":
        _meshopt_module()
    return w, c


def _meshopt_module():
    try:
        import meshopt
    except ImportError:
        raise ValueError("compact='meshopt' needs the meshopt package (pip install meshopt), "
                         "meshoptimizer's encoder; use compact='quantized' without it") from None
    return meshopt


def write_basis_glb(path, space: ShapeSpace, weights, centroids=None, *, compact=None, extras=None,
                    fps: float = 24.0) -> GlbInfo:
    """Write ``space`` with the training ``weights`` (and pca/qpca ``centroids``) as a GLB at ``path``.

    See the module docstring for the layout.  ``compact``: None (float32), ``"quantized"``
    (KHR_mesh_quantization) or ``"meshopt"`` (quantized plus EXT_meshopt_compression).
    ``extras``: more JSON values for ``mesh.extras.qshape`` (e.g. ``e_sparsity``, timings); they
    may not replace the keys written here.  The file is written atomically.
    """
    w, c = _check_args(space, weights, centroids, compact, fps, extras)
    f, n = len(w), space.n_vertices
    T, names = basis_targets(space)
    M = len(T)
    flat = w.reshape(f, M)
    exact = space.decode(w, c)

    if space.sparse:
        base, anim, base_weights = space.rest_shape, flat, None
        base_kind = "rest_shape"
    else:
        base_weights = flat[0].copy()
        base = space.decode(w[:1])[0]  # training frame 0, centred (+ mean)
        anim = flat - base_weights[None]
        base_kind = "frame0_reconstruction"
    translations = None if c is None else c

    quantized = compact in ("quantized", "meshopt")
    b = _Builder()
    quant_info = None
    if quantized:
        lo, hi = base.min(axis=0), base.max(axis=0)
        offset = (lo + hi) / 2
        half = float(((hi - lo) / 2).max())
        step = half / _QMAX if half > 0 else 1.0
        base_q = np.rint((base - offset) / step).astype(np.int64)
        amp = np.abs(T).reshape(M, -1).max(axis=1)
        safe = np.where(amp > 0, amp, 1.0)
        T_q = np.rint(T * (_QMAX / safe)[:, None, None]).astype(np.int64)
        factor = np.where(amp > 0, amp / (_QMAX * step), 0.0)
        anim32 = _to_float32(anim * factor[None])
        local = base_q[None].astype(float) + (anim32.astype(float) @ T_q.reshape(M, -1)).reshape(f, n, 3)
        predicted = offset[None, None] + step * local
        base_store, targets_store = base_q, T_q
    else:
        base32, T32, anim32 = _to_float32(base), _to_float32(T), _to_float32(anim)
        predicted = base32[None].astype(float) + (anim32.astype(float) @ T32.reshape(M, -1).astype(float)).reshape(f, n, 3)
        base_store, targets_store = base32, T32
    trans32 = None if translations is None else _to_float32(translations)
    if trans32 is not None:
        predicted = predicted + trans32.astype(float)[:, None, :]
    file_erms = e_rms(exact, predicted, space.masses)
    max_error = float(np.sqrt(((exact - predicted) ** 2).sum(axis=-1)).max())

    # ---- geometry
    position = b.vec3_attribute(base_store, quantized)
    attributes = {"POSITION": position}
    primitive = {"attributes": attributes, "mode": _TRIANGLES if space.faces is not None else _POINTS}
    if space.faces is not None:
        small = n <= 65535  # the largest index value is reserved for primitive restart
        idx = space.faces.reshape(-1).astype("<u2" if small else "<u4")
        view = b.view(idx.tobytes(), target=_ELEMENT_ARRAY_BUFFER, meshopt=("TRIANGLES", idx.itemsize, idx.size))
        primitive["indices"] = b.accessor(bufferView=view, componentType=_USHORT if small else _UINT,
                                          count=int(idx.size), type="SCALAR")
    target_accessors, n_sparse = _write_targets(b, space, targets_store, quantized)
    primitive["targets"] = [{"POSITION": a} for a in target_accessors]

    # ---- animation
    times = (np.arange(f) / float(fps)).astype(np.float32)
    t_view = b.view(times.astype("<f4").tobytes(), meshopt=("ATTRIBUTES", 4, f))
    t_acc = b.accessor(bufferView=t_view, componentType=_FLOAT, count=f, type="SCALAR",
                       min=[float(times[0])], max=[float(times[-1])])
    w_view = b.view(anim32.astype("<f4").tobytes(), meshopt=("ATTRIBUTES", 4, f * M))
    w_acc = b.accessor(bufferView=w_view, componentType=_FLOAT, count=f * M, type="SCALAR")

    mesh_node = 1 if quantized else 0
    samplers = [{"input": t_acc, "output": w_acc, "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": mesh_node, "path": "weights"}}]
    root = {"name": "qshape"}
    if trans32 is not None:
        tr_view = b.view(trans32.astype("<f4").tobytes(), meshopt=("ATTRIBUTES", 12, f))
        tr_acc = b.accessor(bufferView=tr_view, componentType=_FLOAT, count=f, type="VEC3",
                            min=_bound(trans32.min(axis=0), False), max=_bound(trans32.max(axis=0), False))
        samplers.append({"input": t_acc, "output": tr_acc, "interpolation": "LINEAR"})
        channels.append({"sampler": 1, "target": {"node": 0, "path": "translation"}})
        root["translation"] = [float(x) for x in trans32[0]]
    nodes = [root]
    if quantized:
        root["children"] = [1]
        nodes.append({"name": "qshape-basis", "mesh": 0, "translation": [float(x) for x in offset],
                      "scale": [float(step)] * 3})
        quant_info = {
            "scheme": "KHR_mesh_quantization",
            "position": "SHORT (integer), position = node.translation + node.scale * value",
            "node_scale": float(step), "node_translation": [float(x) for x in offset],
            "target_amplitudes": amp.tolist(),
            "weight_factors": "animated weight = weight * target_amplitude / (32767 * node_scale)",
            "e_rms": file_erms, "max_error": max_error,
        }
    else:
        root["mesh"] = 0

    qshape = _extras(space, f, fps, names, base_kind, base_weights, c, quant_info, n_sparse, compact)
    if extras:
        clash = sorted(set(extras) & set(qshape))
        if clash:
            raise ValueError(f"extras may not replace {', '.join(clash)}")
        qshape.update(extras)
    doc = {
        "asset": {"version": "2.0", "generator": f"qshape {_version()} (qcore.gltf_write)"},
        "scene": 0,
        "scenes": [{"name": "qshape", "nodes": [0]}],
        "nodes": nodes,
        "meshes": [{"name": f"{space.method} basis", "primitives": [primitive], "weights": [0.0] * M,
                    "extras": {"targetNames": names, "qshape": qshape}}],
        "animations": [{"name": "training", "samplers": samplers, "channels": channels}],
    }
    if quantized:
        doc["extensionsUsed"] = ["KHR_mesh_quantization"]
        doc["extensionsRequired"] = ["KHR_mesh_quantization"]
    binary = b.bin()
    if compact == "meshopt":
        binary = _apply_meshopt(doc, b)
    doc["accessors"] = b.accessors
    doc["bufferViews"] = b.views
    doc["buffers"] = [{"byteLength": len(binary)}] + doc.pop("_extra_buffers", [])
    data = _glb(doc, binary)
    path = write_bytes_atomic(path, data)
    return GlbInfo(path=Path(path), bytes=len(data), compact=compact, n_targets=M, sparse_targets=n_sparse,
                   e_rms=file_erms, max_error=max_error)


def _write_targets(b: _Builder, space: ShapeSpace, T: np.ndarray, quantized: bool) -> tuple[list[int], int]:
    """One POSITION accessor per target: dense, sparse (SPLOCS family, when smaller) or empty (zeros)."""
    M, n = T.shape[:2]
    q = M // space.n_components
    kind = _SHORT if quantized else _FLOAT
    vbytes = 6 if quantized else 12  # one VEC3 of sparse values (tightly packed)
    dense_bytes = 8 if quantized else 12
    small = n <= 65536
    out, n_sparse = [], 0
    for k in range(space.n_components):
        block = T[q * k: q * (k + 1)]  # the q targets of component k
        moved = np.flatnonzero(np.any(block != 0, axis=(0, 2)))
        if moved.size == 0:
            for _ in range(q):  # no bufferView: all zeros
                out.append(b.accessor(componentType=kind, count=n, type="VEC3", min=[0] * 3 if quantized else [0.0] * 3,
                                      max=[0] * 3 if quantized else [0.0] * 3))
            continue
        sparse_cost = moved.size * ((2 if small else 4) + q * vbytes)
        if not (space.sparse and sparse_cost < q * n * dense_bytes):
            out.extend(b.vec3_attribute(t, quantized) for t in block)
            continue
        idx = moved.astype("<u2" if small else "<u4")
        i_view = b.view(idx.tobytes())
        for t in block:
            values = t[moved]
            data = values.astype("<i2" if quantized else "<f4").tobytes()
            v_view = b.view(data)
            lo, hi = values.min(axis=0), values.max(axis=0)
            if moved.size < n:  # the untouched vertices are zeros
                lo, hi = np.minimum(lo, 0), np.maximum(hi, 0)
            out.append(b.accessor(componentType=kind, count=n, type="VEC3",
                                  sparse={"count": int(moved.size),
                                          "indices": {"bufferView": i_view, "componentType": _USHORT if small else _UINT},
                                          "values": {"bufferView": v_view}},
                                  min=_bound(lo, quantized), max=_bound(hi, quantized)))
            n_sparse += 1
    return out, n_sparse


def _extras(space, f, fps, names, base_kind, base_weights, centroids, quant_info, n_sparse, compact) -> dict:
    """``mesh.extras.qshape``: what the file is and what reproduces its frames."""
    qshape = {
        "format": "qshape.basis", "version": 1,
        "method": space.method, "quaternion": space.quaternion,
        "n_components": space.n_components, "n_vertices": space.n_vertices, "n_frames": f,
        "n_targets": len(names), "sparse_targets": n_sparse, "compact": compact,
        "targets": ("cK = Im(u_K), driven by the weight of component K" if not space.quaternion else
                    "cK.w, cK.x, cK.y, cK.z = Im(u_K), Im(u_K i), Im(u_K j), Im(u_K k), driven by the w, x, y, z "
                    "parts of component K's quaternion weight: Im(u w) = a Im(u) + b Im(u i) + c Im(u j) + d Im(u k)"),
        "params": space.params,
        "animation": {"name": "training", "fps": float(fps), "frames": f,
                      "weights": "relative to base.weights" if base_weights is not None else "the method's weights"},
    }
    if base_kind == "rest_shape":
        qshape["base"] = {"kind": "rest_shape", "weights": None,
                          "why": "frames are rest + U W (5.27): zero morph weights show the rest shape"}
    else:
        qshape["base"] = {"kind": "frame0_reconstruction", "frame": 0, "weights": base_weights.tolist(),
                          "why": "zero weights would collapse the mesh to the origin (the first component carries "
                                 "the mean shape); the base is training frame 0 reconstructed (centred) and the "
                                 "animation holds w_i - w_0, so absolute weights are animated + base.weights"}
    if space.sparse:
        qshape["sparsity"] = space.params.get("sparsity")
        qshape["e_sparsity"] = space.e_sparsity
        qshape["preprocessing"] = {
            "rest_shape": "the base POSITION", "rest_shape_rule": space.params.get("rest_shape"),
            "scale": space.scale, "offset": None if space.offset is None else space.offset.tolist(), "std": space.std,
            "note": "components and weights are in input units; scale, offset and std are the fit's normalization "
                    "(section 5.6)",
        }
    else:
        qshape["eigenvalues"] = None if space.eigenvalues is None else space.eigenvalues.tolist()
        qshape["explained_variance_ratio"] = (None if space.explained_variance_ratio is None
                                              else space.explained_variance_ratio.tolist())
        qshape["preprocessing"] = {
            "center": space.center, "mass_weighted": space.masses is not None,
            "subtract_mean": space.mean is not None,
            "mean": "added into the base POSITION" if space.mean is not None else None,
            "centroids": None if centroids is None else centroids.tolist(),
            "note": "frame i = U w_i (+ mean) + centroid_i; the centroid is the node translation (4.21)",
        }
    qshape["quantization"] = quant_info
    return qshape


def _version() -> str:
    from . import __version__

    return __version__


def _glb(doc: dict, binary: bytes) -> bytes:
    """The GLB container: header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + (8 + len(binary) if binary else 0)
    out = [struct.pack("<4sII", _GLB_MAGIC, 2, total), struct.pack("<II", len(text), _GLB_JSON), text]
    if binary:
        out += [struct.pack("<II", len(binary), _GLB_BIN), binary]
    return b"".join(out)


def _apply_meshopt(doc: dict, b: _Builder) -> bytes:
    """Compress every eligible buffer view with EXT_meshopt_compression.

    Buffer 0 (the GLB's BIN chunk) holds the compressed streams; buffer 1 is the fallback that the
    extension requires, declared with no data.  Views that meshopt cannot encode (sparse
    values of odd stride, index lists of sparse accessors) stay uncompressed in buffer 0.
    """
    meshopt = _meshopt_module()
    raw = b.bin()
    chunks, length = [], 0
    fallback_length = 0
    for view, how in zip(b.views, b.meshopt):
        data = raw[view["byteOffset"]: view["byteOffset"] + view["byteLength"]]
        if how is None:
            enc, ext = data, None
        else:
            mode, stride, count = how
            if mode == "TRIANGLES":
                enc = meshopt.encode_gltf_buffer(np.frombuffer(data, dtype="<u2" if stride == 2 else "<u4"),
                                                 "TRIANGLES")
            else:
                enc = meshopt.encode_gltf_buffer(np.frombuffer(data, dtype=np.uint8).reshape(count, stride),
                                                 "ATTRIBUTES")
            enc = bytes(enc)
            ext = {"buffer": 0, "byteLength": len(enc), "byteStride": stride, "count": count, "mode": mode}
        offset = length
        chunks.append(enc)
        length += len(enc)
        pad = -length % 4
        if pad:
            chunks.append(b"\0" * pad)
            length += pad
        if ext is None:
            view["byteOffset"] = offset
        else:
            ext["byteOffset"] = offset
            view["buffer"] = 1
            view["byteOffset"] = fallback_length
            fallback_length += view["byteLength"] + (-view["byteLength"] % 4)
            view["extensions"] = {"EXT_meshopt_compression": ext}
    doc["_extra_buffers"] = [{"byteLength": max(fallback_length, 1),
                              "extensions": {"EXT_meshopt_compression": {"fallback": True}}}]
    doc["extensionsUsed"] = doc.get("extensionsUsed", []) + ["EXT_meshopt_compression"]
    doc["extensionsRequired"] = doc.get("extensionsRequired", []) + ["EXT_meshopt_compression"]
    return b"".join(chunks)


# --------------------------------------------------------------------------------------------
# reading back, independently: pygltflib and the file's own numbers

_DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NORMALIZE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _get(obj, key, default=None):
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


class _Reader:
    def __init__(self, path):
        import pygltflib

        self.gltf = pygltflib.GLTF2().load(str(path))
        if self.gltf is None:
            raise ValueError(f"{path}: pygltflib could not read the file")
        self.blob = self.gltf.binary_blob() or b""
        self._views = {}

    def view_bytes(self, index: int) -> tuple[bytes, int | None]:
        """A buffer view's bytes (decompressed for EXT_meshopt_compression) and its byteStride."""
        if index not in self._views:
            view = self.gltf.bufferViews[index]
            ext = (_get(view, "extensions") or {}).get("EXT_meshopt_compression")
            if ext is not None:
                meshopt = _meshopt_module()
                start = _get(ext, "byteOffset", 0) or 0
                src = self._buffer(_get(ext, "buffer"))[start: start + _get(ext, "byteLength")]
                count, stride, mode = _get(ext, "count"), _get(ext, "byteStride"), _get(ext, "mode")
                decoded = meshopt.decode_gltf_buffer(bytes(src), count, stride, mode, _get(ext, "filter", "NONE") or "NONE")
                data = np.asarray(decoded).tobytes()
            else:
                start = _get(view, "byteOffset", 0) or 0
                data = self._buffer(_get(view, "buffer"))[start: start + _get(view, "byteLength")]
            self._views[index] = (bytes(data), _get(view, "byteStride"))
        return self._views[index]

    def _buffer(self, index: int) -> bytes:
        buffer = self.gltf.buffers[index]
        if _get(buffer, "uri") is None and index == 0:
            return self.blob
        raise ValueError(f"buffer {index} is not the GLB's binary chunk")

    def _array(self, view_index, offset, component, width, count) -> np.ndarray:
        data, stride = self.view_bytes(view_index)
        dtype = np.dtype(_DTYPES[component])
        stride = stride or dtype.itemsize * width
        need = offset + (count - 1) * stride + dtype.itemsize * width if count else 0
        if need > len(data):
            raise ValueError(f"accessor data run past buffer view {view_index}")
        return np.ndarray((count, width), dtype=dtype, buffer=data, offset=offset,
                          strides=(stride, dtype.itemsize)).astype(np.float64)

    def accessor(self, index: int) -> np.ndarray:
        """Accessor ``index`` as float64 (count, width): strides, normalization, sparse and empty accessors."""
        acc = self.gltf.accessors[index]
        component, count, width = _get(acc, "componentType"), _get(acc, "count"), _WIDTHS[_get(acc, "type")]
        if _get(acc, "bufferView") is None:
            out = np.zeros((count, width))
        else:
            out = self._array(_get(acc, "bufferView"), _get(acc, "byteOffset", 0) or 0, component, width, count)
        sparse = _get(acc, "sparse")
        if sparse is not None:
            m = _get(sparse, "count")
            ind, val = _get(sparse, "indices"), _get(sparse, "values")
            idx = self._array(_get(ind, "bufferView"), _get(ind, "byteOffset", 0) or 0, _get(ind, "componentType"), 1, m)
            values = self._array(_get(val, "bufferView"), _get(val, "byteOffset", 0) or 0, component, width, m)
            out = out.copy()
            out[idx[:, 0].astype(np.int64)] = values
        if _get(acc, "normalized") and component in _NORMALIZE:
            out = np.maximum(out / _NORMALIZE[component], -1.0)
        return out


def _node_matrix(node, translation=None) -> np.ndarray:
    """The node's local matrix (4, 4), with ``translation`` (frames, 3) overriding its own: (frames, 4, 4)."""
    matrix = _get(node, "matrix")
    if matrix is not None and translation is None:
        return np.asarray(matrix, dtype=float).reshape(4, 4).T[None]
    t = np.asarray(_get(node, "translation") or [0.0, 0.0, 0.0], dtype=float)
    x, y, z, w = np.asarray(_get(node, "rotation") or [0.0, 0.0, 0.0, 1.0], dtype=float)
    s = np.asarray(_get(node, "scale") or [1.0, 1.0, 1.0], dtype=float)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    trans = t[None] if translation is None else translation
    out = np.zeros((len(trans), 4, 4))
    out[:, :3, :3] = R * s[None, :]
    out[:, :3, 3] = trans
    out[:, 3, 3] = 1.0
    return out


def read_basis_frames(path) -> np.ndarray:
    """Every keyframe of the file's first animation rebuilt from its own accessors: (frames, n, 3).

    Frame i is ``base + Σ_m weight_im target_m`` of the first mesh node's first primitive, mapped
    by the node transforms from the root down, with the animated translations of frame i.  Without
    an animation the one frame uses ``mesh.weights``.  Reads with pygltflib (and the meshopt
    decoder for EXT_meshopt_compression) and nothing from qcore's writer.
    """
    r = _Reader(path)
    g = r.gltf
    nodes = g.nodes or []
    mesh_node = next((i for i, node in enumerate(nodes) if _get(node, "mesh") is not None), None)
    if mesh_node is None:
        raise ValueError(f"{path}: no node has a mesh")
    mesh = g.meshes[_get(nodes[mesh_node], "mesh")]
    prim = mesh.primitives[0]
    base = r.accessor(_get(_get(prim, "attributes"), "POSITION"))
    targets = [r.accessor(_get(t, "POSITION")) for t in (_get(prim, "targets") or [])]
    M, n = len(targets), len(base)

    parent = {c: i for i, node in enumerate(nodes) for c in (_get(node, "children") or [])}
    chain = [mesh_node]
    while chain[-1] in parent:
        chain.append(parent[chain[-1]])
    chain.reverse()

    weights, moves, times = None, {}, None
    if g.animations:
        anim = g.animations[0]
        for ch in anim.channels:
            sampler = anim.samplers[_get(ch, "sampler")]
            if (_get(sampler, "interpolation") or "LINEAR") == "CUBICSPLINE":
                raise ValueError(f"{path}: CUBICSPLINE samplers are not supported")
            t = r.accessor(_get(sampler, "input"))[:, 0]
            if times is None:
                times = t
            elif len(t) != len(times) or not np.array_equal(t, times):
                raise ValueError(f"{path}: the animation's samplers do not share keyframes")
            target = _get(ch, "target")
            node, prop = _get(target, "node"), _get(target, "path")
            out = r.accessor(_get(sampler, "output"))
            if prop == "weights" and node == mesh_node:
                weights = out.reshape(len(times), M)
            elif prop == "translation" and node in chain:
                moves[node] = out
            elif node in chain:
                raise ValueError(f"{path}: animated {prop} of node {node} is not supported")
    f = 1 if times is None else len(times)
    if weights is None:
        default = _get(mesh, "weights") or [0.0] * M
        weights = np.tile(np.asarray(default, dtype=float), (f, 1))
    local = base[None] + (weights @ np.asarray(targets).reshape(M, -1)).reshape(f, n, 3) if M else np.repeat(base[None], f, 0)
    world = np.broadcast_to(np.eye(4), (f, 4, 4))
    for i in chain:
        world = world @ _node_matrix(nodes[i], moves.get(i))
    return np.einsum("fij,fnj->fni", world[:, :3, :3], local) + world[:, None, :3, 3]


def read_basis_extras(path) -> dict:
    """``mesh.extras`` of the first mesh of a GLB (``targetNames`` and ``qshape``)."""
    r = _Reader(path)
    extras = _get(r.gltf.meshes[0], "extras") or {}
    return dict(extras)
