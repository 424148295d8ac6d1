"""The GLB container shared by qshape's two file formats, and how their numbers are quantized.

:mod:`qcore.gltf_write` (morph targets, DESIGN.md "glTF output") and :mod:`qcore.gltf_quaternion`
(the ``QSHAPE_quaternion_basis`` extension) both build one GLB buffer of views and accessors
(:class:`Builder`), optionally compress the views with EXT_meshopt_compression
(:func:`apply_meshopt`, meshoptimizer's own codecs and filters through the ``meshopt`` package) and
wrap the JSON and the buffer in the GLB container (:func:`glb`).  :class:`Reader` reads any such
file back with pygltflib and meshoptimizer's decoder, independently of the writers.

**Quantization to an error budget.**  A file reproduces frames as a base shape plus a sum of
stored vectors times per-frame weights, ``p = base + Σ_m a_tm x_m``.  Storing each vector as
integers ``x_m ≈ d_m q_m`` (and the base as ``s q_base``) adds rounding noise of variance
``d²/12`` per coordinate, so the E_RMS (6.1) that quantization adds is about

    E_q² ≈ s²/4 + Σ_m r_m² d_m² / 4,        r_m² = mean_t a_tm²  (3 coordinates per vertex).

Minimising the stored bits ``Σ log2(A_m / d_m)`` under ``E_q ≤ budget`` (a Lagrange multiplier)
gives every term the same share: ``s = r_m d_m = 2 budget / sqrt(M + 1)``.  :func:`choose_steps`
returns those steps, never finer than 16-bit integers over the data's range; the writers then
measure the file's actual error and refine once if it is above the budget.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np

__all__ = ["Builder", "Reader", "apply_meshopt", "glb", "choose_steps", "integer_type", "bounds_of", "exp_filter",
           "weight_bits", "to_float32", "bound", "meshopt_module",
           "FLOAT", "BYTE", "SHORT", "USHORT", "UINT", "ARRAY_BUFFER", "ELEMENT_ARRAY_BUFFER", "QMAX"]

BYTE, SHORT, USHORT, UINT, FLOAT = 5120, 5122, 5123, 5125, 5126
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
QMAX = 32767  # the largest 16-bit integer: the finest quantization a file uses
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = b"glTF", 0x4E4F534A, 0x004E4942


def meshopt_module():
    """The ``meshopt`` package (meshoptimizer's encoder and decoder)."""
    try:
        import meshopt
    except ImportError:
        raise ValueError("EXT_meshopt_compression needs the meshopt package (pip install meshopt), "
                         "meshoptimizer's encoder and decoder") from None
    return meshopt


def to_float32(a: np.ndarray) -> np.ndarray:
    out = np.asarray(a, dtype=np.float32)
    if not np.isfinite(out).all():
        raise ValueError("values overflow float32 (|x| > 3.4e38)")
    return out


def bound(values, integer: bool) -> list:
    """accessor.min/max entries: exact float32 values, or integers for integer accessors."""
    if integer:
        return [int(v) for v in values]
    return [float(np.float32(v)) for v in values]


def bounds_of(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-coordinate min and max of each vector of ``values`` (M, count, width): (M, width) each.

    The same numbers as ``values.min(axis=1)``, reduced along contiguous rows: a reduction over
    the middle axis would step by ``width`` elements."""
    rows = np.ascontiguousarray(np.asarray(values).transpose(0, 2, 1))
    return rows.min(axis=2), rows.max(axis=2)


def integer_type(q: np.ndarray) -> tuple[int, str, int]:
    """The smallest signed integer type holding ``q``: (componentType, numpy dtype, bytes)."""
    peak = int(np.abs(q).max()) if q.size else 0
    return (BYTE, "<i1", 1) if peak <= 127 else (SHORT, "<i2", 2)


# --------------------------------------------------------------------------------------------
# quantization


@dataclass(frozen=True)
class Steps:
    """Quantization steps: ``base`` for the base shape, ``vectors[m]`` for stored vector m."""

    base: float
    vectors: np.ndarray


def choose_steps(base_half_range: float, amplitudes, weight_rms, budget: float | None) -> Steps:
    """Steps that spend ``budget`` (an E_RMS) equally over the base and the weighted vectors.

    ``amplitudes[m]``: the largest |coordinate| of vector m; ``weight_rms[m]``: the RMS over the
    frames of its weight.  ``budget`` None (or 0): the finest steps, 16-bit integers over each
    range.  See the module docstring for the allocation.
    """
    amp = np.asarray(amplitudes, dtype=float)
    rms = np.asarray(weight_rms, dtype=float)
    finest_base = base_half_range / QMAX if base_half_range > 0 else 1.0
    finest = np.where(amp > 0, amp / QMAX, 1.0)
    if not budget or budget <= 0 or not math.isfinite(budget):
        return Steps(finest_base, finest)
    share = 2.0 * budget / math.sqrt(np.count_nonzero(rms > 0) + 1)
    base = max(share, finest_base)
    with np.errstate(divide="ignore"):
        wanted = np.where(rms > 0, share / np.where(rms > 0, rms, 1.0), np.inf)
    # a vector whose weights never move it is stored at one level: it adds nothing to any frame
    vectors = np.maximum(np.minimum(wanted, np.where(amp > 0, 2 * amp, 1.0)), finest)
    return Steps(base, vectors)


def weight_bits(signal_rms: float, budget: float | None) -> int:
    """Mantissa bits of the EXPONENTIAL filter for weights whose frames move by ``signal_rms``.

    A weight rounded to b mantissa bits moves its frame by at most 2^-b of its contribution, so
    b = log2(signal / (budget / 4)) keeps that noise at a quarter of the budget; 23 bits (float32)
    without a budget.
    """
    if not budget or budget <= 0 or not math.isfinite(budget) or signal_rms <= 0:
        return 23
    return int(np.clip(math.ceil(math.log2(signal_rms / (budget / 4))) + 1, 8, 23))


def exp_filter(values: np.ndarray, bits: int, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """meshoptimizer's EXPONENTIAL filter: (the encoded int32 rows, the float32 values they decode to).

    ``values`` (count, width); ``mode`` "Separate" or "SharedVector".  Each encoded value is a
    signed 24-bit mantissa and an 8-bit exponent, value = mantissa * 2^exponent.
    """
    meshopt = meshopt_module()
    v = np.ascontiguousarray(values, dtype=np.float32)
    encoded = meshopt.encode_filter_exp(v, bits, mode).view("<i4").reshape(v.shape)
    mantissa = (encoded << 8) >> 8
    exponent = encoded >> 24
    decoded = (mantissa.astype(np.float64) * np.exp2(exponent.astype(np.float64))).astype(np.float32)
    return encoded, decoded


# --------------------------------------------------------------------------------------------
# the buffer


class Builder:
    """Buffer views (4-byte aligned) and accessors of one GLB buffer.

    ``meshopt`` of a view says how EXT_meshopt_compression may encode it: (mode, byteStride,
    count, filter) with mode "ATTRIBUTES" or "TRIANGLES", or None to store it as it is.
    """

    def __init__(self):
        self.chunks: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []
        self.meshopt: list[tuple | None] = []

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

    def attributes(self, values: np.ndarray, *, integer: bool, vertex: bool = True, bounds=None) -> list[int]:
        """Dense VEC3/VEC4 attributes, one accessor and view per ``values[m]`` ((M, count, 3|4)).

        ``integer``: the values are integers, stored in the smallest of int8 and int16 that holds
        each (rows padded to 4 bytes, as vertex attributes must be); else float32.  Each row
        stride and min/max is computed once for the whole stack; ``bounds`` = (lo, hi) (M, width),
        each vector's per-coordinate min and max when the caller knows them (see :func:`bounds_of`).
        """
        M, count, width = values.shape
        lo, hi = bounds_of(values) if bounds is None else bounds  # (M, width)
        if integer:
            small = np.maximum(-lo, hi).max(axis=1) <= 127
            kinds = [(BYTE, "<i1", 1) if s else (SHORT, "<i2", 2) for s in small]
        else:
            kinds = [(FLOAT, "<f4", 4)] * M
        rows = {}
        for kind, dtype, size in set(kinds):  # one padded array per storage type, filled in one pass
            pick = [m for m in range(M) if kinds[m][0] == kind]
            stride = -(-width * size // 4) * 4
            padded = np.zeros((len(pick), count, stride // size), dtype=dtype)
            padded[:, :, :width] = values[pick]
            rows.update({m: (padded[i], stride) for i, m in enumerate(pick)})
        out = []
        for m in range(M):
            kind, _, _ = kinds[m]
            data, stride = rows[m]
            view = self.view(data.tobytes(), target=ARRAY_BUFFER if vertex else None, stride=stride,
                             meshopt=("ATTRIBUTES", stride, count, None))
            out.append(self.accessor(bufferView=view, componentType=kind, count=count, type=f"VEC{width}",
                                     min=bound(lo[m], integer), max=bound(hi[m], integer)))
        return out

    def float_attribute(self, values: np.ndarray, *, vertex: bool = True) -> int:
        """A dense float32 VEC3/VEC4 attribute (values (count, 3|4))."""
        return self.attributes(np.asarray(values)[None], integer=False, vertex=vertex)[0]

    def integer_attribute(self, q: np.ndarray, *, vertex: bool = True) -> int:
        """A dense VEC3/VEC4 attribute of integers (q (count, 3|4)), int8 or int16."""
        return self.attributes(np.asarray(q)[None], integer=True, vertex=vertex)[0]

    def filtered_floats(self, values: np.ndarray, bits: int, mode: str, compress: bool) -> tuple[int, np.ndarray]:
        """A float accessor (SCALAR, VEC3 or VEC4 by the width of ``values`` (count, width)),
        EXPONENTIAL-filtered to ``bits`` mantissa bits when ``compress`` and bits < 23.

        Returns the accessor and the float32 values a reader decodes (the filtered ones).
        """
        count, width = values.shape
        if compress and bits < 23:
            encoded, decoded = exp_filter(values, bits, mode)
            view = self.view(encoded.tobytes(), meshopt=("ATTRIBUTES", 4 * width, count, "EXPONENTIAL"))
        else:
            decoded = to_float32(values)
            view = self.view(decoded.tobytes(), meshopt=("ATTRIBUTES", 4 * width, count, None))
        acc = self.accessor(bufferView=view, componentType=FLOAT, count=count,
                            type="SCALAR" if width == 1 else f"VEC{width}")
        return acc, decoded

    def bin(self) -> bytes:
        return b"".join(self.chunks)


def apply_meshopt(doc: dict, b: Builder) -> bytes:
    """Compress every eligible buffer view with EXT_meshopt_compression; returns the new BIN chunk.

    Buffer 0 (the GLB's BIN chunk) holds the compressed streams; buffer 1 is the fallback the
    extension requires, declared with no data.  Views without a ``meshopt`` plan (sparse
    accessors' indices and values) stay uncompressed in buffer 0.  Adds the extension to
    ``extensionsUsed`` and ``extensionsRequired`` and the fallback buffer to ``doc["buffers"]``.
    """
    meshopt = meshopt_module()
    raw = b.bin()
    chunks, length, fallback_length = [], 0, 0
    for view, how in zip(b.views, b.meshopt):
        data = raw[view["byteOffset"]: view["byteOffset"] + view["byteLength"]]
        ext = None
        if how is None:
            enc = data
        else:
            mode, stride, count, filt = how[:4]
            if mode == "TRIANGLES":
                enc = meshopt.encode_index_buffer(np.frombuffer(data, dtype="<u2" if stride == 2 else "<u4"))
            else:
                enc = meshopt.encode_vertex_buffer_level(np.frombuffer(data, dtype=np.uint8).reshape(count, stride), 3, 0)
            enc = bytes(enc)
            ext = {"buffer": 0, "byteLength": len(enc), "byteStride": stride, "count": count, "mode": mode}
            if filt is not None:
                ext["filter"] = filt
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
    doc.setdefault("extensionsUsed", []).append("EXT_meshopt_compression")
    doc.setdefault("extensionsRequired", []).append("EXT_meshopt_compression")
    doc["_fallback_buffer"] = {"byteLength": max(fallback_length, 1),
                               "extensions": {"EXT_meshopt_compression": {"fallback": True}}}
    return b"".join(chunks)


def glb(doc: dict, b: Builder, compress: bool) -> bytes:
    """The whole GLB of ``doc`` and the buffer ``b``: accessors, views and buffers filled in."""
    binary = apply_meshopt(doc, b) if compress else b.bin()
    doc["accessors"] = b.accessors
    doc["bufferViews"] = b.views
    doc["buffers"] = [{"byteLength": len(binary)}]
    fallback = doc.pop("_fallback_buffer", None)
    if fallback is not None:
        doc["buffers"].append(fallback)
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + (8 + len(binary) if binary else 0)
    out = [struct.pack("<4sII", _GLB_MAGIC, 2, total), struct.pack("<II", len(text), _GLB_JSON), text]
    if binary:
        out += [struct.pack("<II", len(binary), _GLB_BIN), binary]
    return b"".join(out)


# --------------------------------------------------------------------------------------------
# reading back, independently: pygltflib and meshoptimizer's decoder

_DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NORMALIZE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def get(obj, key, default=None):
    """A field of a pygltflib object or of a plain dict (extensions are dicts)."""
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


class Reader:
    """A GLB read with pygltflib: accessors as float64 arrays, meshopt views decoded."""

    def __init__(self, path):
        import pygltflib

        try:
            self.gltf = pygltflib.GLTF2().load(str(path))
        except Exception as exc:  # pygltflib raises whatever its parser meets
            raise ValueError(f"{path}: not a readable glTF file ({type(exc).__name__}: {exc})") from None
        if self.gltf is None:
            raise ValueError(f"{path}: pygltflib could not read the file")
        self.path = path
        self.blob = self.gltf.binary_blob() or b""
        self._views = {}

    def view_bytes(self, index: int) -> tuple[bytes, int | None]:
        """A buffer view's bytes (decompressed for EXT_meshopt_compression) and its byteStride."""
        if index not in self._views:
            view = self.gltf.bufferViews[index]
            ext = (get(view, "extensions") or {}).get("EXT_meshopt_compression")
            if ext is not None:
                meshopt = meshopt_module()
                start = get(ext, "byteOffset", 0) or 0
                src = self._buffer(get(ext, "buffer"))[start: start + get(ext, "byteLength")]
                count, stride, mode = get(ext, "count"), get(ext, "byteStride"), get(ext, "mode")
                decoded = meshopt.decode_gltf_buffer(bytes(src), count, stride, mode, get(ext, "filter", "NONE") or "NONE")
                data = np.asarray(decoded).tobytes()
            else:
                start = get(view, "byteOffset", 0) or 0
                data = self._buffer(get(view, "buffer"))[start: start + get(view, "byteLength")]
            self._views[index] = (bytes(data), get(view, "byteStride"))
        return self._views[index]

    def _buffer(self, index: int) -> bytes:
        buffer = self.gltf.buffers[index]
        if get(buffer, "uri") is None and index == 0:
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

    def accessor(self, index) -> np.ndarray:
        """Accessor ``index`` as float64 (count, width): strides, normalization, sparse and empty accessors."""
        accessors = self.gltf.accessors or []
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(accessors):
            raise ValueError(f"accessor {index!r} does not exist (the file has {len(accessors)})")
        acc = accessors[index]
        component, count, width = get(acc, "componentType"), get(acc, "count"), _WIDTHS[get(acc, "type")]
        if get(acc, "bufferView") is None:
            out = np.zeros((count, width))
        else:
            out = self._array(get(acc, "bufferView"), get(acc, "byteOffset", 0) or 0, component, width, count)
        sparse = get(acc, "sparse")
        if sparse is not None:
            m = get(sparse, "count")
            ind, val = get(sparse, "indices"), get(sparse, "values")
            idx = self._array(get(ind, "bufferView"), get(ind, "byteOffset", 0) or 0, get(ind, "componentType"), 1, m)
            values = self._array(get(val, "bufferView"), get(val, "byteOffset", 0) or 0, component, width, m)
            out = out.copy()
            out[idx[:, 0].astype(np.int64)] = values
        if get(acc, "normalized") and component in _NORMALIZE:
            out = np.maximum(out / _NORMALIZE[component], -1.0)
        return out

    def mesh_node(self) -> int:
        nodes = self.gltf.nodes or []
        found = next((i for i, node in enumerate(nodes) if get(node, "mesh") is not None), None)
        if found is None:
            raise ValueError(f"{self.path}: no node has a mesh")
        return found

    def node_chain(self, node: int) -> list[int]:
        """The nodes from the root down to ``node``."""
        nodes = self.gltf.nodes or []
        parent = {c: i for i, n in enumerate(nodes) for c in (get(n, "children") or [])}
        chain = [node]
        while chain[-1] in parent:
            chain.append(parent[chain[-1]])
        return chain[::-1]


def node_matrix(node, translation=None, rotation=None) -> np.ndarray:
    """The node's local matrix, with ``translation`` (frames, 3) and ``rotation`` (frames, 4, glTF's
    (x, y, z, w), normalized here) overriding its own: (frames, 4, 4)."""
    matrix = get(node, "matrix")
    if matrix is not None and translation is None and rotation is None:
        return np.asarray(matrix, dtype=float).reshape(4, 4).T[None]
    t = np.asarray(get(node, "translation") or [0.0, 0.0, 0.0], dtype=float)
    q = np.asarray(get(node, "rotation") or [0.0, 0.0, 0.0, 1.0], dtype=float)[None] if rotation is None \
        else np.asarray(rotation, dtype=float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    s = np.asarray(get(node, "scale") or [1.0, 1.0, 1.0], dtype=float)
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                  np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                  np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)
    trans = t[None] if translation is None else np.asarray(translation, dtype=float)
    out = np.zeros((max(len(trans), len(R)), 4, 4))
    out[:, :3, :3] = R * s[None, None, :]
    out[:, :3, 3] = trans
    out[:, 3, 3] = 1.0
    return out
