"""glTF 2.0 accessors for :mod:`qcore.gltf_read`: the component types, reading an accessor (buffer
views, strides, sparse accessors, accessors without a buffer view) within its buffer, positions
(float or KHR_mesh_quantization integers, normalized or not) and triangle indices, and the
checked look-ups of fields, indices and counts of a glTF document.
"""

from __future__ import annotations

import base64
import binascii

import numpy as np

from .io_sequence import MeshSequenceError

TRIANGLES = 4
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NORMALIZED_SCALE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_INDEX_COMPONENTS = (5121, 5123, 5125)
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_SUPPORTED_EXTENSIONS = {"KHR_mesh_quantization"}
_GLB_JSON, _GLB_BIN = 0x4E4F534A, 0x004E4942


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


def _positions(reader, index: int, role: str) -> np.ndarray:
    values, ctype, normalized = reader.read(index, "VEC3", role)
    if ctype == 5126:
        return values
    if normalized:
        if ctype not in _NORMALIZED_SCALE:
            raise MeshSequenceError(f"{reader.source}: accessor {index} ({role}): normalized unsigned int is not allowed")
        return np.maximum(values.astype(np.float32) / np.float32(_NORMALIZED_SCALE[ctype]), np.float32(-1.0))
    return values.astype(np.float32)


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
