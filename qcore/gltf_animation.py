"""The frames of an animated glTF morph-target mesh, for :mod:`qcore.gltf_read`: the mesh at every
keyframe time of the animation driving its weights, ``base + Σ_j w_j(t) target_j`` mapped to world
space by the node transforms at t (LINEAR with slerp for rotations, STEP, CUBICSPLINE), within
the read limits.
"""

from __future__ import annotations

import numpy as np

from .gltf_accessors import _NORMALIZED_SCALE, _faces, _get, _index, _positions
from .io_sequence import MeshSequenceError, ReadLimits

_TRS = {"translation": "VEC3", "rotation": "VEC4", "scale": "VEC3"}
_INTERPOLATIONS = ("LINEAR", "STEP", "CUBICSPLINE")
_TIME_PREFIX = "t="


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
