"""Reading a glTF 2.0 / GLB morph-target mesh as a mesh sequence (used by :func:`qcore.io.load_gltf`).

Frames: frame 0 is the base POSITION of the first mesh primitive with mode TRIANGLES (the first
such primitive of the first mesh that has one), frame k is base + the POSITION displacement of
morph target k-1 (a target without POSITION repeats the base).  Names: ``mesh.extras.targetNames``
when it has one name per target, else ``target0``, ``target1``, ...; frame 0 is ``base``.

Supported: ``.gltf`` JSON with base64 ``data:`` buffers and ``.glb`` with a BIN chunk; indexed and
non-indexed primitives; strided buffer views; accessors without a buffer view (zeros); sparse
accessors; float, and (KHR_mesh_quantization) byte/short components, normalized or not.  Positions
are returned as float32 in the mesh's local space: node transforms (including the dequantizing
transform of a quantized mesh) are not applied.  Refused: external URIs (an upload is one file),
any other required extension (Draco, meshopt, ...), data outside its buffer, counts and indices
that are not integers.

Limits (:class:`qcore.io.ReadLimits`): ``max_total_bytes`` (file size), then ``max_frames``,
``max_vertices``, ``max_faces`` and ``max_total_vertices`` from the accessor counts, before any
buffer is decoded.
"""

from __future__ import annotations

import base64
import binascii
import struct
from pathlib import Path

import numpy as np

from .io import MeshSequenceError, ReadLimits

__all__ = ["read_gltf"]

TRIANGLES = 4
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NORMALIZED_SCALE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_INDEX_COMPONENTS = (5121, 5123, 5125)
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_SUPPORTED_EXTENSIONS = {"KHR_mesh_quantization"}
_GLB_JSON, _GLB_BIN = 0x4E4F534A, 0x004E4942


def read_gltf(path: Path, limits: ReadLimits) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read ``path`` (glTF or GLB) into (vertices (frames, n, 3) float32, faces (m, 3) int64, names).

    Faces are not range-checked here (the caller validates the whole sequence).
    """
    source = path.name
    limits.check("max_total_bytes", path.stat().st_size, source, "file size (bytes)")
    data = path.read_bytes()
    if data[:4] != b"glTF" and path.suffix.lower() == ".glb":
        raise MeshSequenceError(f"{source}: not a GLB file (it does not start with the 'glTF' magic)")
    text, bin_chunk = _split_glb(data, source) if data[:4] == b"glTF" else (_json_text(data, source), None)
    gltf = _parse(text, source)
    _check_extensions(gltf, source)
    mesh, prim = _pick_primitive(gltf, source)
    reader = _AccessorReader(gltf, bin_chunk, source)
    targets = list(_get(prim, "targets") or [])
    base_index = _get(_get(prim, "attributes"), "POSITION")
    n = reader.count(base_index)
    _check_counts(reader, prim, len(targets), n, limits, source)
    # accessors without a bufferView decode to zeros, and sparse ones to mostly zeros: bound what a
    # file of this size may become, as for archives (a 4 kB GLB must not become 600 MB of frames)
    decoded = (1 + len(targets)) * n * 3 * 4
    limits.check("max_archive_ratio", decoded / max(len(data), 1), source,
                 f"decoded size over file size ({decoded} bytes of frames from {len(data)})")
    faces = _faces(reader, prim, n, source)
    return _frames(reader, base_index, targets, n, source), faces, _names(mesh, len(targets))


# --------------------------------------------------------------------------------------------
# container and JSON


def _split_glb(data: bytes, source: str) -> tuple[str, memoryview | None]:
    """The JSON text and the BIN chunk of a GLB container (lengths checked)."""
    if len(data) < 20:
        raise MeshSequenceError(f"{source}: truncated GLB ({len(data)} bytes)")
    _, version, length = struct.unpack_from("<4sII", data, 0)
    if version != 2:
        raise MeshSequenceError(f"{source}: GLB version {version} is not supported (only glTF 2.0)")
    if length > len(data):
        raise MeshSequenceError(f"{source}: truncated GLB (header says {length} bytes, file has {len(data)})")
    pos, json_chunk, bin_chunk = 12, None, None
    while pos + 8 <= length:
        size, kind = struct.unpack_from("<II", data, pos)
        pos += 8
        if pos + size > length:
            raise MeshSequenceError(f"{source}: GLB chunk at byte {pos - 8} overruns the file")
        if kind == _GLB_JSON and json_chunk is None:
            json_chunk = data[pos:pos + size]
        elif kind == _GLB_BIN and bin_chunk is None:
            bin_chunk = memoryview(data)[pos:pos + size]
        pos += size
    if json_chunk is None:
        raise MeshSequenceError(f"{source}: GLB has no JSON chunk")
    return _json_text(json_chunk, source), bin_chunk


def _json_text(data: bytes, source: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MeshSequenceError(f"{source}: glTF JSON is not UTF-8 ({exc})") from None


#: the integer properties of accessors, buffer views and mesh primitives that the reader uses
_INTEGER_KEYS = frozenset({"buffer", "bufferView", "byteLength", "byteOffset", "byteStride", "componentType", "count",
                           "indices", "mode", "POSITION"})


def _check_integers(doc, source: str) -> None:
    """The integer properties the reader uses, as the JSON states them: pygltflib turns ``"30"``
    into 30 and 29.5 into 29, so a count that is not an integer would otherwise pass.  (An
    integral number such as 30.0 is an integer, as JSON Schema counts.)"""
    stack = [(doc.get(key), key) for key in ("accessors", "bufferViews", "meshes")] if isinstance(doc, dict) else []
    while stack:  # no recursion: the document may nest as deep as the JSON parser allows
        node, where = stack.pop()
        if isinstance(node, list):
            stack += [(value, f"{where}[{i}]") for i, value in enumerate(node)]
        elif isinstance(node, dict):
            for key, value in node.items():
                if key in ("extras", "extensions"):
                    continue
                if isinstance(value, (dict, list)):
                    stack.append((value, f"{where}.{key}"))
                elif key in _INTEGER_KEYS and value is not None and (
                        isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer()))):
                    raise MeshSequenceError(f"{source}: {where}.{key} must be an integer, got {value!r}")


def _parse(text: str, source: str):
    import json

    import pygltflib

    try:
        _check_integers(json.loads(text), source)
        gltf = pygltflib.GLTF2.gltf_from_json(text)
    except (MemoryError, MeshSequenceError):
        raise
    except Exception as exc:
        raise MeshSequenceError(f"{source}: not valid glTF JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(gltf, pygltflib.GLTF2):
        raise MeshSequenceError(f"{source}: not a glTF document")
    return gltf


def _check_extensions(gltf, source: str) -> None:
    required = set(_get(gltf, "extensionsRequired") or ()) - _SUPPORTED_EXTENSIONS
    if required:
        raise MeshSequenceError(f"{source}: requires unsupported glTF extension(s) {', '.join(sorted(map(str, required)))}")
    for i, buffer in enumerate(_get(gltf, "buffers") or ()):
        uri = _get(buffer, "uri")
        if uri is not None and not (isinstance(uri, str) and uri.startswith("data:")):
            raise MeshSequenceError(f"{source}: buffer {i} refers to the external file {str(uri)[:80]!r}; "
                                    "an upload must be one file (use .glb, or embed buffers as data: URIs)")


def _pick_primitive(gltf, source: str):
    for mesh in _get(gltf, "meshes") or ():
        for prim in _get(mesh, "primitives") or ():
            mode = _get(prim, "mode")
            if (TRIANGLES if mode is None else mode) == TRIANGLES and _get(_get(prim, "attributes"), "POSITION") is not None:
                return mesh, prim
    raise MeshSequenceError(f"{source}: no mesh primitive with mode TRIANGLES and a POSITION attribute")


def _get(obj, key, default=None):
    """A field of a pygltflib object, or of a dict where pygltflib left one."""
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _index(value, length: int, what: str, source: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < length:
        raise MeshSequenceError(f"{source}: {what} {value!r} does not exist (there are {length})")
    return value


def _count(value, what: str, source: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise MeshSequenceError(f"{source}: {what} must be a non-negative integer, got {value!r}")
    return value


# --------------------------------------------------------------------------------------------
# limits, faces, frames, names


def _check_counts(reader, prim, n_targets: int, n: int, limits: ReadLimits, source: str) -> None:
    limits.check("max_frames", 1 + n_targets, source, "frame count (base + morph targets)")
    limits.check("max_vertices", n, source, "vertex count")
    indices = _get(prim, "indices")
    m = (reader.count(indices) if indices is not None else n) // 3
    limits.check("max_faces", m, source, "triangle count")
    limits.check("max_total_vertices", (1 + n_targets) * n, source, "frames x vertices")


def _faces(reader, prim, n: int, source: str) -> np.ndarray:
    index = _get(prim, "indices")
    if index is None:
        if n % 3:
            raise MeshSequenceError(f"{source}: non-indexed TRIANGLES primitive has {n} vertices, not a multiple of 3")
        return np.arange(n, dtype=np.int64).reshape(-1, 3)
    values, ctype, normalized = reader.read(index, "SCALAR", "indices")
    if ctype not in _INDEX_COMPONENTS or normalized:
        raise MeshSequenceError(f"{source}: accessor {index} (indices) must be unsigned byte/short/int, not normalized")
    if len(values) % 3:
        raise MeshSequenceError(f"{source}: accessor {index} (indices) has {len(values)} entries, not a multiple of 3")
    return values.astype(np.int64).reshape(-1, 3)


def _frames(reader, base_index: int, targets: list, n: int, source: str) -> np.ndarray:
    base = _positions(reader, base_index, "POSITION")
    frames = np.empty((1 + len(targets), n, 3), dtype=np.float32)
    frames[0] = base
    for k, target in enumerate(targets):
        index = _get(target, "POSITION")
        if index is None:
            frames[k + 1] = base
            continue
        displacement = _positions(reader, index, f"morph target {k} POSITION")
        if len(displacement) != n:
            raise MeshSequenceError(f"{source}: morph target {k} POSITION has {len(displacement)} vertices, the base has {n}")
        np.add(base, displacement, out=frames[k + 1])
    return frames


def _positions(reader, index: int, role: str) -> np.ndarray:
    values, ctype, normalized = reader.read(index, "VEC3", role)
    if ctype == 5126:
        return values
    if normalized:
        if ctype not in _NORMALIZED_SCALE:
            raise MeshSequenceError(f"{reader.source}: accessor {index} ({role}): normalized unsigned int is not allowed")
        return np.maximum(values.astype(np.float32) / np.float32(_NORMALIZED_SCALE[ctype]), np.float32(-1.0))
    return values.astype(np.float32)


def _names(mesh, n_targets: int) -> list[str]:
    extras = _get(mesh, "extras") or {}
    given = extras.get("targetNames") if isinstance(extras, dict) else None
    if isinstance(given, list) and len(given) == n_targets:
        return ["base", *(str(name) for name in given)]
    return ["base", *(f"target{k}" for k in range(n_targets))]


# --------------------------------------------------------------------------------------------
# accessors


class _AccessorReader:
    """Decodes accessors (dense, strided, sparse) from the document's embedded buffers."""

    def __init__(self, gltf, bin_chunk, source: str):
        self.gltf, self.bin_chunk, self.source = gltf, bin_chunk, source
        self.accessors = list(_get(gltf, "accessors") or ())
        self.views = list(_get(gltf, "bufferViews") or ())
        self.buffers_meta = list(_get(gltf, "buffers") or ())
        self._buffers: dict[int, memoryview] = {}

    def accessor(self, index):
        return self.accessors[_index(index, len(self.accessors), "accessor", self.source)]

    def count(self, index) -> int:
        return _count(_get(self.accessor(index), "count"), f"accessor {index} count", self.source)

    def read(self, index, want_type: str, role: str) -> tuple[np.ndarray, int, bool]:
        """(values (count, width) in the stored component type, componentType, normalized)."""
        acc, where = self.accessor(index), f"accessor {index} ({role})"
        if _get(acc, "type") != want_type:
            raise MeshSequenceError(f"{self.source}: {where} has type {_get(acc, 'type')!r}, expected {want_type}")
        ctype = _get(acc, "componentType")
        if ctype not in _COMPONENTS:
            raise MeshSequenceError(f"{self.source}: {where} has unknown componentType {ctype!r}")
        dtype, width, count = np.dtype(_COMPONENTS[ctype]).newbyteorder("<"), _WIDTH[want_type], self.count(index)
        values = self._dense(acc, count, width, dtype, where)
        if _get(acc, "sparse") is not None:
            self._apply_sparse(values, _get(acc, "sparse"), width, dtype, where)
        values = values.reshape(-1) if want_type == "SCALAR" else values
        return values, ctype, bool(_get(acc, "normalized"))

    def _dense(self, acc, count: int, width: int, dtype: np.dtype, where: str) -> np.ndarray:
        view_index = _get(acc, "bufferView")
        if view_index is None:
            return np.zeros((count, width), dtype=dtype)
        view, stride = self.view(view_index)
        element = width * dtype.itemsize
        stride = stride or element
        offset = _count(_get(acc, "byteOffset") or 0, f"{where} byteOffset", self.source)
        if stride < element:
            raise MeshSequenceError(f"{self.source}: {where}: byteStride {stride} is smaller than an element ({element} bytes)")
        if count and offset + stride * (count - 1) + element > len(view):
            raise MeshSequenceError(f"{self.source}: {where} reads past the end of buffer view {view_index}")
        if not count:
            return np.zeros((0, width), dtype=dtype)
        return np.ndarray((count, width), dtype=dtype, buffer=view, offset=offset, strides=(stride, dtype.itemsize)).copy()

    def _apply_sparse(self, values: np.ndarray, sparse, width: int, dtype: np.dtype, where: str) -> None:
        s = _count(_get(sparse, "count"), f"{where} sparse count", self.source)
        if not 1 <= s <= len(values):
            raise MeshSequenceError(f"{self.source}: {where}: sparse count {s} is outside 1..{len(values)}")
        idx_info, val_info = _get(sparse, "indices"), _get(sparse, "values")
        ictype = _get(idx_info, "componentType")
        if ictype not in _INDEX_COMPONENTS:
            raise MeshSequenceError(f"{self.source}: {where}: sparse indices must be unsigned byte/short/int")
        idx = self._packed(idx_info, s, np.dtype(_COMPONENTS[ictype]).newbyteorder("<"), f"{where} sparse indices")
        if idx.max() >= len(values):
            raise MeshSequenceError(f"{self.source}: {where}: sparse index {int(idx.max())} is outside 0..{len(values) - 1}")
        values[idx.astype(np.int64)] = self._packed(val_info, s * width, dtype, f"{where} sparse values").reshape(s, width)

    def _packed(self, info, count: int, dtype: np.dtype, where: str) -> np.ndarray:
        view, _ = self.view(_get(info, "bufferView"))
        offset = _count(_get(info, "byteOffset") or 0, f"{where} byteOffset", self.source)
        if offset + count * dtype.itemsize > len(view):
            raise MeshSequenceError(f"{self.source}: {where} read past the end of their buffer view")
        return np.frombuffer(view, dtype=dtype, count=count, offset=offset).copy()

    def view(self, index) -> tuple[memoryview, int | None]:
        """The bytes of buffer view ``index`` and its byteStride (None: tightly packed)."""
        bv = self.views[_index(index, len(self.views), "bufferView", self.source)]
        buffer = self.buffer(_get(bv, "buffer"))
        offset = _count(_get(bv, "byteOffset") or 0, f"bufferView {index} byteOffset", self.source)
        length = _count(_get(bv, "byteLength"), f"bufferView {index} byteLength", self.source)
        if offset + length > len(buffer):
            raise MeshSequenceError(f"{self.source}: bufferView {index} ({offset}+{length} bytes) lies outside its buffer ({len(buffer)} bytes)")
        stride = _get(bv, "byteStride")
        if stride is not None:
            stride = _count(stride, f"bufferView {index} byteStride", self.source)
        return buffer[offset:offset + length], stride

    def buffer(self, index) -> memoryview:
        index = _index(index, len(self.buffers_meta), "buffer", self.source)
        if index not in self._buffers:
            self._buffers[index] = self._load_buffer(index)
        return self._buffers[index]

    def _load_buffer(self, index: int) -> memoryview:
        uri = _get(self.buffers_meta[index], "uri")
        if uri is None:
            if index != 0 or self.bin_chunk is None:
                raise MeshSequenceError(f"{self.source}: buffer {index} has no uri and there is no GLB binary chunk for it")
            return self.bin_chunk
        head, comma, payload = uri.partition(",")
        if not comma or not head.endswith(";base64"):
            raise MeshSequenceError(f"{self.source}: buffer {index}: only base64 data: URIs are supported")
        try:
            return memoryview(base64.b64decode(payload, validate=True))
        except (binascii.Error, ValueError) as exc:
            raise MeshSequenceError(f"{self.source}: buffer {index}: invalid base64 data ({exc})") from None
