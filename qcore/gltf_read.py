"""Reading a glTF 2.0 / GLB morph-target mesh as a mesh sequence (used by :func:`qcore.io.load_gltf`).

The mesh is the first mesh primitive with mode TRIANGLES and a POSITION attribute (the first such
primitive of the first mesh that has one).  Its frames have one of two meanings
(:func:`frames_from` tells them apart from the names):

* **animation** -- when an animation (the first that does) has a channel animating the ``weights``
  of a node holding that mesh (the first such node, "the mesh node"): one frame per keyframe
  time, the sorted union of the input times of that animation's channels that move the mesh:
  the mesh node's ``weights`` and the ``translation`` / ``rotation`` / ``scale`` of the mesh node
  and its ancestors.  Frame at time t: ``base POSITION + Σ_j w_j(t) target_j``, then mapped to
  world space by the node transforms from the root down (each node's TRS at t, animated or
  static, a static ``matrix`` as given), as glTF defines world positions -- so a node translation
  that carries a per-frame centroid (qshape's own ``basis.glb``) is part of the frame.  Each
  channel is sampled at every frame time: LINEAR interpolates (rotations by slerp), STEP holds
  the last keyframe, CUBICSPLINE evaluates the Hermite spline (at its own keyframes that is the
  keyframe value); before the first / after the last keyframe a channel holds its end value.
  Channels of other nodes (they do not move this mesh), other animations, skins and cameras are
  ignored.  Names: ``t=<seconds>`` (the float32 time, shortest form).
* **morph_targets** -- otherwise (no animation drives the mesh's weights): frame 0 is the base
  POSITION, frame k is base + the POSITION displacement of morph target k-1 (a target without
  POSITION repeats the base), in the mesh's local space: node transforms (including the
  dequantizing transform of a quantized mesh) are not applied.  Names:
  ``mesh.extras.targetNames`` when it has one name per target, else ``target0``, ``target1``,
  ...; frame 0 is ``base``.

Supported: ``.gltf`` JSON with base64 ``data:`` buffers and ``.glb`` with a BIN chunk; indexed and
non-indexed primitives; strided buffer views; accessors without a buffer view (zeros); sparse
accessors; float, and (KHR_mesh_quantization) byte/short components, normalized or not, for
positions, and float or normalized integer animation outputs (weights, rotations).  Positions are
returned as float32.  Refused: external URIs (an upload is one file), any other required
extension (Draco, EXT_meshopt_compression -- qshape's ``basis.compact.glb`` --, ...), data outside
its buffer, counts and indices that are not integers, animation times that are not finite and
strictly increasing, two channels animating one property, an animated node with a ``matrix``,
a node hierarchy with a cycle.

Limits (:class:`qcore.io.ReadLimits`), all before the data they bound is decoded:
``max_total_bytes`` (file size); ``max_vertices``, ``max_faces`` from the accessor counts;
morph targets: ``max_frames`` (1 + targets) and ``max_total_vertices`` (frames x vertices);
animation: ``max_frames`` for every channel's keyframe count (from the accessor, before its
times are read) and for the union of the times, ``max_total_vertices`` for (1 + targets) x
vertices and for frames x vertices.  ``max_archive_ratio`` bounds the decoded bytes (frames,
targets and animation data) over the file size, so a 4 kB file cannot become a huge dataset.
"""

from __future__ import annotations

import base64
import binascii
import struct
from pathlib import Path

import numpy as np

from .io import MeshSequenceError, ReadLimits

__all__ = ["frames_from", "read_gltf"]

TRIANGLES = 4
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NORMALIZED_SCALE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_INDEX_COMPONENTS = (5121, 5123, 5125)
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_SUPPORTED_EXTENSIONS = {"KHR_mesh_quantization"}
_GLB_JSON, _GLB_BIN = 0x4E4F534A, 0x004E4942
_TRS = {"translation": "VEC3", "rotation": "VEC4", "scale": "VEC3"}
_INTERPOLATIONS = ("LINEAR", "STEP", "CUBICSPLINE")
_TIME_PREFIX = "t="


def frames_from(names) -> str | None:
    """What the frames of a glTF read by :func:`read_gltf` are, from their names:
    ``"animation"`` (the keyframes of an animation), ``"morph_targets"`` (base, then one frame
    per target), None for names that are neither (another format's)."""
    names = list(names or ())
    if names and names[0] == "base":
        return "morph_targets"
    if names and all(isinstance(x, str) and x.startswith(_TIME_PREFIX) for x in names):
        return "animation"
    return None


def read_gltf(path: Path, limits: ReadLimits) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read ``path`` (glTF or GLB) into (vertices (frames, n, 3) float32, faces (m, 3) int64, names).

    The frames are the animation's keyframes or base + morph targets (see the module docstring;
    :func:`frames_from` says which from the names).  Faces are not range-checked here (the caller
    validates the whole sequence).
    """
    source = path.name
    limits.check("max_total_bytes", path.stat().st_size, source, "file size (bytes)")
    data = path.read_bytes()
    if data[:4] != b"glTF" and path.suffix.lower() == ".glb":
        raise MeshSequenceError(f"{source}: not a GLB file (it does not start with the 'glTF' magic)")
    text, bin_chunk = _split_glb(data, source) if data[:4] == b"glTF" else (_json_text(data, source), None)
    gltf = _parse(text, source)
    _check_extensions(gltf, source)
    mesh_index, mesh, prim = _pick_primitive(gltf, source)
    reader = _AccessorReader(gltf, bin_chunk, source)
    targets = list(_get(prim, "targets") or [])
    base_index = _get(_get(prim, "attributes"), "POSITION")
    n = reader.count(base_index)
    found = _find_animation(gltf, mesh_index, source)
    if found is not None:
        return _read_animated(gltf, reader, prim, base_index, targets, n, found, limits, len(data), source)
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
                           "indices", "mode", "POSITION", "mesh", "node", "sampler", "input", "output"})


def _check_integers(doc, source: str) -> None:
    """The integer properties the reader uses, as the JSON states them: pygltflib turns ``"30"``
    into 30 and 29.5 into 29, so a count that is not an integer would otherwise pass.  (An
    integral number such as 30.0 is an integer, as JSON Schema counts.)"""
    stack = [(doc.get(key), key) for key in ("accessors", "bufferViews", "meshes", "nodes", "animations")] if isinstance(doc, dict) else []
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
        hint = ("; EXT_meshopt_compression buffers are not decoded: upload the uncompressed file (a job's basis.glb "
                "rather than basis.compact.glb)" if "EXT_meshopt_compression" in required else "")
        raise MeshSequenceError(f"{source}: requires unsupported glTF extension(s) {', '.join(sorted(map(str, required)))}{hint}")
    for i, buffer in enumerate(_get(gltf, "buffers") or ()):
        uri = _get(buffer, "uri")
        if uri is not None and not (isinstance(uri, str) and uri.startswith("data:")):
            raise MeshSequenceError(f"{source}: buffer {i} refers to the external file {str(uri)[:80]!r}; "
                                    "an upload must be one file (use .glb, or embed buffers as data: URIs)")


def _pick_primitive(gltf, source: str):
    for index, mesh in enumerate(_get(gltf, "meshes") or ()):
        for prim in _get(mesh, "primitives") or ():
            mode = _get(prim, "mode")
            if (TRIANGLES if mode is None else mode) == TRIANGLES and _get(_get(prim, "attributes"), "POSITION") is not None:
                return index, mesh, prim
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
# animation: the frames are the mesh at the keyframe times of the animation driving its weights


def _find_animation(gltf, mesh_index: int, source: str):
    """(animation index, mesh node) of the first animation with a ``weights`` channel on a node
    holding mesh ``mesh_index`` (the first such channel's node), else None."""
    nodes = list(_get(gltf, "nodes") or ())
    holders = {i for i, node in enumerate(nodes) if _get(node, "mesh") == mesh_index}
    if not holders:
        return None
    for a, anim in enumerate(_get(gltf, "animations") or ()):
        for channel in _get(anim, "channels") or ():
            target = _get(channel, "target")
            node = _get(target, "node")
            if _get(target, "path") == "weights" and isinstance(node, int) and node in holders:
                return a, _get(target, "node")
    return None


def _node_chain(nodes: list, node: int, source: str) -> list[int]:
    """The nodes from the root down to ``node`` (children indices checked, cycles refused)."""
    parent: dict[int, int] = {}
    for i, item in enumerate(nodes):
        for c in _get(item, "children") or ():
            c = _index(c, len(nodes), f"node {i} child", source)
            if c in parent and parent[c] != i:
                raise MeshSequenceError(f"{source}: node {c} is a child of both node {parent[c]} and node {i}")
            parent[c] = i
    chain = [node]
    while chain[-1] in parent:
        chain.append(parent[chain[-1]])
        if len(chain) > len(nodes):
            raise MeshSequenceError(f"{source}: the node hierarchy above node {node} has a cycle")
    return chain[::-1]


class _Channel:
    """One channel that moves the mesh: node, path, sampler index, interpolation, accessors, keyframes."""

    def __init__(self, node, path, sampler, interpolation, input_index, output_index, keys):
        self.node, self.path, self.sampler, self.interpolation = node, path, sampler, interpolation
        self.input, self.output, self.keys = input_index, output_index, keys
        self.times = None


def _read_animated(gltf, reader, prim, base_index, targets, n, found, limits: ReadLimits, file_size: int, source: str):
    a, mesh_node = found
    anim = (_get(gltf, "animations") or ())[a]
    nodes = list(_get(gltf, "nodes") or ())
    chain = _node_chain(nodes, mesh_node, source)
    M = len(targets)
    samplers = list(_get(anim, "samplers") or ())
    where = f"animation {a}"
    channels: dict[tuple[int, str], _Channel] = {}
    sampler_bytes = 0
    for c, channel in enumerate(_get(anim, "channels") or ()):
        target = _get(channel, "target")
        node, path = _get(target, "node"), _get(target, "path")
        if not isinstance(path, str) or not isinstance(node, int):
            continue  # no node (e.g. KHR_animation_pointer) or not a glTF path: nothing this reader animates
        moves = (path == "weights" and node == mesh_node) or (path in _TRS and node in chain)
        if not moves:
            continue  # another node, or a property that does not move this mesh
        if (node, path) in channels:
            raise MeshSequenceError(f"{source}: {where}: two channels animate the {path} of node {node}")
        if path in _TRS and _get(nodes[node], "matrix") is not None:
            raise MeshSequenceError(f"{source}: {where} channel {c} animates the {path} of node {node}, which has a matrix "
                                    "(glTF allows animating only nodes given by translation/rotation/scale)")
        s = _index(_get(channel, "sampler"), len(samplers), f"{where} channel {c} sampler", source)
        sampler = samplers[s]
        interpolation = _get(sampler, "interpolation") or "LINEAR"
        if interpolation not in _INTERPOLATIONS:
            raise MeshSequenceError(f"{source}: {where} sampler {s}: unknown interpolation {interpolation!r}")
        input_index, output_index = _get(sampler, "input"), _get(sampler, "output")
        keys = reader.count(input_index)
        # the keyframes are frames: bounded before anything is decoded (a 4 kB file may declare 10^7)
        limits.check("max_frames", keys, source, f"keyframe count of {where} sampler {s} ({path} of node {node})")
        if keys == 0:
            raise MeshSequenceError(f"{source}: {where} sampler {s} has no keyframes")
        per_key = (3 if interpolation == "CUBICSPLINE" else 1) * (M if path == "weights" else 1)
        if reader.count(output_index) != keys * per_key:
            raise MeshSequenceError(f"{source}: {where} sampler {s}: output accessor {output_index} has "
                                    f"{reader.count(output_index)} elements, expected {keys * per_key} "
                                    f"({keys} keyframes{f' x {M} targets' if path == 'weights' else ''}"
                                    f"{' x 3 (CUBICSPLINE)' if interpolation == 'CUBICSPLINE' else ''})")
        width = 1 if path == "weights" else int(_TRS[path][-1])  # VEC3 / VEC4
        sampler_bytes += 4 * (keys + keys * per_key * width)
        channels[(node, path)] = _Channel(node, path, s, interpolation, input_index, output_index, keys)

    _check_sizes(reader, prim, n, limits, source)
    limits.check("max_total_vertices", (1 + M) * n, source, "(base + morph targets) x vertices")
    decoded = (1 + M) * n * 3 * 4 + sampler_bytes
    limits.check("max_archive_ratio", decoded / max(file_size, 1), source,
                 f"decoded size over file size ({decoded} bytes of targets and animation data from {file_size})")
    for ch in channels.values():
        ch.times = _times(reader, ch.input, f"{where} sampler {ch.sampler} input", source)
    times = np.unique(np.concatenate([ch.times for ch in channels.values()]))
    F = len(times)
    limits.check("max_frames", F, source, f"frame count (keyframe times of {where})")
    limits.check("max_total_vertices", F * n, source, f"frames x vertices ({F} x {n})")
    decoded += F * n * 3 * 4
    limits.check("max_archive_ratio", decoded / max(file_size, 1), source,
                 f"decoded size over file size ({decoded} bytes of frames, targets and animation data from {file_size})")

    faces = _faces(reader, prim, n, source)
    t = times.astype(np.float64)
    weights = _weights_at(reader, channels.get((mesh_node, "weights")), M, t, source)
    A, b = _world_at(reader, nodes, chain, channels, t, source)
    base = _positions(reader, base_index, "POSITION").astype(np.float64)
    T = _displacements(reader, targets, n, source).reshape(M, -1)
    frames = np.empty((F, n, 3), dtype=np.float32)
    step = max(1, (1 << 20) // max(n, 1))  # frames per block: float64 temporaries of ~24 MB
    for i in range(0, F, step):
        j = min(F, i + step)
        local = base[None] + (weights[i:j] @ T).reshape(j - i, n, 3) if M else np.repeat(base[None], j - i, axis=0)
        frames[i:j] = np.einsum("fij,fnj->fni", A[i:j], local) + b[i:j, None, :]
    names = [_TIME_PREFIX + np.format_float_positional(np.float32(x), trim="-") for x in times]
    return frames, faces, names


def _check_sizes(reader, prim, n: int, limits: ReadLimits, source: str) -> None:
    limits.check("max_vertices", n, source, "vertex count")
    indices = _get(prim, "indices")
    m = (reader.count(indices) if indices is not None else n) // 3
    limits.check("max_faces", m, source, "triangle count")


def _times(reader, index, role: str, source: str) -> np.ndarray:
    values, ctype, _ = reader.read(index, "SCALAR", role)
    if ctype != 5126:
        raise MeshSequenceError(f"{source}: accessor {index} ({role}) must be FLOAT keyframe times")
    if not np.isfinite(values).all():
        raise MeshSequenceError(f"{source}: accessor {index} ({role}) has a non-finite keyframe time")
    if len(values) > 1 and not (np.diff(values) > 0).all():
        k = int(np.argmax(np.diff(values) <= 0))
        raise MeshSequenceError(f"{source}: accessor {index} ({role}): keyframe times must increase strictly "
                                f"(time {k + 1} is {float(values[k + 1])!r} after {float(values[k])!r})")
    return values


def _outputs(reader, index, want_type: str, role: str, source: str) -> np.ndarray:
    """An animation output as float64: float, or normalized integers (KHR_mesh_quantization)."""
    values, ctype, normalized = reader.read(index, want_type, role)
    if ctype == 5126:
        out = values.astype(np.float64)
    elif normalized and ctype in _NORMALIZED_SCALE:
        out = np.maximum(values.astype(np.float64) / _NORMALIZED_SCALE[ctype], -1.0)
    else:
        raise MeshSequenceError(f"{source}: accessor {index} ({role}) must be FLOAT or normalized byte/short")
    if not np.isfinite(out).all():
        raise MeshSequenceError(f"{source}: accessor {index} ({role}) has a non-finite value")
    return out


def _sample(keys: np.ndarray, values: np.ndarray, interpolation: str, t: np.ndarray, rotation: bool = False) -> np.ndarray:
    """A sampler at the times ``t``: ``values`` (K, w), or (K, 3, w) in-tangent/value/out-tangent
    for CUBICSPLINE; clamped to the end values outside the keyframes.  Returns (len(t), w)."""
    K = len(keys)
    cubic = interpolation == "CUBICSPLINE"
    v = values[:, 1] if cubic else values
    i = np.clip(np.searchsorted(keys, t, side="right") - 1, 0, K - 1)  # the last keyframe at or before t
    if interpolation == "STEP" or K == 1:
        out = v[i]
    else:
        j = np.minimum(i + 1, K - 1)
        d = (keys[j] - keys[i]).astype(np.float64)
        s = np.clip(np.divide(t - keys[i], d, out=np.zeros_like(t), where=d > 0), 0.0, 1.0)[:, None]
        if cubic:
            s2, s3, dd = s * s, s * s * s, d[:, None]
            out = ((2 * s3 - 3 * s2 + 1) * v[i] + (s3 - 2 * s2 + s) * dd * values[i, 2]
                   + (-2 * s3 + 3 * s2) * v[j] + (s3 - s2) * dd * values[j, 0])
        elif rotation:
            out = _slerp(v[i], v[j], s)
        else:
            out = v[i] + s * (v[j] - v[i])
    if rotation:
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.divide(out, norm, out=np.full_like(out, np.nan), where=norm > 0)
    return out


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    q0 = q0 / np.maximum(np.linalg.norm(q0, axis=1, keepdims=True), 1e-300)
    q1 = q1 / np.maximum(np.linalg.norm(q1, axis=1, keepdims=True), 1e-300)
    dot = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-6
    a = np.where(near, 1 - s, np.sin((1 - s) * theta) / np.where(near, 1, sin))
    b = np.where(near, s, np.sin(s * theta) / np.where(near, 1, sin))
    return a * q0 + b * q1


def _weights_at(reader, ch, M: int, t: np.ndarray, source: str) -> np.ndarray:
    if ch is None or M == 0:
        return np.zeros((len(t), M))
    values = _outputs(reader, ch.output, "SCALAR", f"animation weights of node {ch.node}", source)
    shape = (ch.keys, 3, M) if ch.interpolation == "CUBICSPLINE" else (ch.keys, M)
    return _sample(ch.times, values.reshape(shape), ch.interpolation, t)


def _static(node, key: str, default: list, i: int, source: str) -> np.ndarray:
    value = _get(node, key)
    if value is None:
        return np.asarray(default, dtype=np.float64)
    try:
        out = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        out = np.zeros(0)
    if out.shape != (len(default),) or not np.isfinite(out).all():
        raise MeshSequenceError(f"{source}: node {i} {key} must be {len(default)} finite numbers, got {value!r}")
    return out


def _rotation_matrices(q: np.ndarray) -> np.ndarray:
    x, y, z, w = (q[:, k] for k in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def _world_at(reader, nodes, chain, channels, t: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """The mesh node's world transform at each time: (F, 3, 3) linear part and (F, 3) offset."""
    F = len(t)
    A, b = np.broadcast_to(np.eye(3), (F, 3, 3)), np.zeros((F, 3))
    for i in chain:
        node = nodes[i]
        matrix = _get(node, "matrix")
        if matrix is not None:
            m = _static(node, "matrix", [0.0] * 16, i, source).reshape(4, 4).T  # column-major
            L, o = np.broadcast_to(m[:3, :3], (F, 3, 3)), np.broadcast_to(m[:3, 3], (F, 3))
        else:
            trs = {}
            for path, default in (("translation", [0.0] * 3), ("rotation", [0.0, 0.0, 0.0, 1.0]), ("scale", [1.0] * 3)):
                ch = channels.get((i, path))
                if ch is None:
                    trs[path] = np.broadcast_to(_static(node, path, default, i, source), (F, len(default)))
                    continue
                width = len(default)
                values = _outputs(reader, ch.output, _TRS[path], f"animation {path} of node {i}", source)
                shape = (ch.keys, 3, width) if ch.interpolation == "CUBICSPLINE" else (ch.keys, width)
                trs[path] = _sample(ch.times, values.reshape(shape), ch.interpolation, t, rotation=path == "rotation")
            q = trs["rotation"]
            norm = np.linalg.norm(q, axis=1, keepdims=True)
            if not (norm > 0).all():
                raise MeshSequenceError(f"{source}: node {i} has a zero rotation quaternion")
            L = _rotation_matrices(q / norm) * trs["scale"][:, None, :]
            o = trs["translation"]
        b = b + np.einsum("fij,fj->fi", A, o)
        A = A @ L
    return A, b


def _displacements(reader, targets: list, n: int, source: str) -> np.ndarray:
    out = np.zeros((len(targets), n, 3), dtype=np.float64)
    for k, target in enumerate(targets):
        index = _get(target, "POSITION")
        if index is None:
            continue
        d = _positions(reader, index, f"morph target {k} POSITION")
        if len(d) != n:
            raise MeshSequenceError(f"{source}: morph target {k} POSITION has {len(d)} vertices, the base has {n}")
        out[k] = d
    return out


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
