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

The accessors are read by :mod:`qcore.gltf_accessors`, animations by :mod:`qcore.gltf_animation`.

:func:`read_basis_frames` and :func:`read_basis_extras` read qshape's own ``basis.glb`` files
(any compaction, EXT_meshopt_compression included) with pygltflib through :class:`qcore.glb.Reader`,
independently of the writer: every keyframe rebuilt from the file's accessors, and ``mesh.extras``.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .gltf_accessors import (
    _GLB_BIN,
    _GLB_JSON,
    _SUPPORTED_EXTENSIONS,
    TRIANGLES,
    _AccessorReader,
    _faces,
    _get,
    _positions,
)
from .gltf_animation import _TIME_PREFIX, _find_animation, _read_animated
from .io_sequence import MeshSequenceError, ReadLimits

__all__ = ["frames_from", "read_gltf", "read_basis_frames", "read_basis_extras"]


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


# --------------------------------------------------------------------------------------------
# limits, faces, frames, names


def _check_counts(reader, prim, n_targets: int, n: int, limits: ReadLimits, source: str) -> None:
    limits.check("max_frames", 1 + n_targets, source, "frame count (base + morph targets)")
    limits.check("max_vertices", n, source, "vertex count")
    indices = _get(prim, "indices")
    m = (reader.count(indices) if indices is not None else n) // 3
    limits.check("max_faces", m, source, "triangle count")
    limits.check("max_total_vertices", (1 + n_targets) * n, source, "frames x vertices")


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


def _names(mesh, n_targets: int) -> list[str]:
    extras = _get(mesh, "extras") or {}
    given = extras.get("targetNames") if isinstance(extras, dict) else None
    if isinstance(given, list) and len(given) == n_targets:
        return ["base", *(str(name) for name in given)]
    return ["base", *(f"target{k}" for k in range(n_targets))]


# --------------------------------------------------------------------------------------------
# qshape's own basis.glb, read back with pygltflib (the tests' independent check of the writer)


def read_basis_frames(path) -> np.ndarray:
    """Every keyframe of the file's first animation rebuilt from its own accessors: (frames, n, 3).

    Frame i is ``base + Σ_m weight_im target_m`` of the first mesh node's first primitive, mapped
    by the node transforms from the root down, with the animated translations of frame i.  Without
    an animation the one frame uses ``mesh.weights``.  Reads with pygltflib (and the meshopt
    decoder for EXT_meshopt_compression, :class:`qcore.glb.Reader`) and nothing from qcore's writer:
    the independent check of a written ``basis.glb`` / ``basis.compact.glb``.
    """
    from . import glb as G

    r = G.Reader(path)
    g = r.gltf
    nodes = g.nodes or []
    mesh_node = r.mesh_node()
    mesh = g.meshes[G.get(nodes[mesh_node], "mesh")]
    prim = mesh.primitives[0]
    base = r.accessor(G.get(G.get(prim, "attributes"), "POSITION"))
    targets = [r.accessor(G.get(t, "POSITION")) for t in (G.get(prim, "targets") or [])]
    M, n = len(targets), len(base)
    chain = r.node_chain(mesh_node)

    weights, moves, times = None, {}, None
    if g.animations:
        anim = g.animations[0]
        for ch in anim.channels:
            sampler = anim.samplers[G.get(ch, "sampler")]
            if (G.get(sampler, "interpolation") or "LINEAR") == "CUBICSPLINE":
                raise ValueError(f"{path}: CUBICSPLINE samplers are not supported")
            t = r.accessor(G.get(sampler, "input"))[:, 0]
            if times is None:
                times = t
            elif len(t) != len(times) or not np.array_equal(t, times):
                raise ValueError(f"{path}: the animation's samplers do not share keyframes")
            target = G.get(ch, "target")
            node, prop = G.get(target, "node"), G.get(target, "path")
            out = r.accessor(G.get(sampler, "output"))
            if prop == "weights" and node == mesh_node:
                weights = out.reshape(len(times), M)
            elif prop in ("translation", "rotation") and node in chain:
                moves.setdefault(node, {})[prop] = out
            elif node in chain:
                raise ValueError(f"{path}: animated {prop} of node {node} is not supported")
    f = 1 if times is None else len(times)
    if weights is None:
        default = G.get(mesh, "weights") or [0.0] * M
        weights = np.tile(np.asarray(default, dtype=float), (f, 1))
    local = base[None] + (weights @ np.asarray(targets).reshape(M, -1)).reshape(f, n, 3) if M else np.repeat(base[None], f, 0)
    world = np.broadcast_to(np.eye(4), (f, 4, 4))
    for i in chain:
        world = world @ G.node_matrix(nodes[i], **moves.get(i, {}))
    return np.einsum("fij,fnj->fni", world[:, :3, :3], local) + world[:, None, :3, 3]


def read_basis_extras(path) -> dict:
    """``mesh.extras`` of the first mesh of a GLB (``targetNames`` and ``qshape``)."""
    from . import glb as G

    r = G.Reader(path)
    extras = G.get(r.gltf.meshes[0], "extras") or {}
    return dict(extras)
