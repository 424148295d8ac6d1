"""Mesh-sequence readers (qcore.io, qcore.gltf_read): round trips, limits and every rejection path."""

from __future__ import annotations

import base64
import os
import struct
import zipfile
from dataclasses import FrozenInstanceError
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from qcore.io import (
    LimitExceeded,
    MeshSequence,
    MeshSequenceError,
    ReadLimits,
    encode_frame,
    load_folder,
    load_frames_zip,
    load_gltf,
    load_npz,
    load_sequence,
    natural_key,
    save_frames_zip,
    save_npz,
)


# ------------------------------------------------------------------------------------------
# helpers


def grid(k: int = 3):
    """A k x k vertex grid triangulated into 2 (k-1)^2 triangles."""
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    vertices = np.stack([i.ravel(), j.ravel(), np.zeros(k * k)], axis=1).astype(float)
    faces = []
    for a in (r * k + c for r in range(k - 1) for c in range(k - 1)):
        faces += [[a, a + k, a + 1], [a + 1, a + k, a + k + 1]]
    return vertices, np.array(faces, dtype=np.int64)


def sequence(frames: int = 4, dtype=np.float64, seed: int = 0) -> MeshSequence:
    v, f = grid()
    rng = np.random.default_rng(seed)
    return MeshSequence((v[None] + rng.normal(scale=0.1, size=(frames, len(v), 3))).astype(dtype), f)


def write_zip(path: Path, members: dict, compression=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def obj(vertices, faces) -> bytes:
    return encode_frame(np.asarray(vertices, dtype=float), faces, "obj")


def frames_zip(path: Path, seq: MeshSequence, fmt="obj", edit=None) -> Path:
    """A zip of frame0..frameN; ``edit(k, vertices, faces)`` may return changed frame bytes."""
    members = {}
    for k in range(seq.n_frames):
        data = edit(k, seq.vertices[k], seq.faces) if edit else None
        members[f"frame{k}.{fmt}"] = data if data is not None else encode_frame(seq.vertices[k], seq.faces, fmt)
    return write_zip(path, members)


def save_to(tmp_path: Path, seq: MeshSequence, fmt: str) -> Path:
    save_frames_zip(tmp_path / "s.zip", seq, fmt=fmt)
    return tmp_path / "s.zip"


def central_directory_offsets(data: bytes) -> list[int]:
    out, pos = [], data.find(b"PK\x01\x02")
    while pos >= 0:
        out.append(pos)
        pos = data.find(b"PK\x01\x02", pos + 4)
    return out


# ------------------------------------------------------------------------------------------
# round trips


def test_npz_round_trip_keeps_dtype_and_names(tmp_path):
    seq = sequence(dtype=np.float32)
    seq = MeshSequence(seq.vertices, seq.faces, tuple(f"f{k}" for k in range(seq.n_frames)))
    save_npz(tmp_path / "s.npz", seq)
    back = load_sequence(tmp_path / "s.npz")
    assert back.vertices.dtype == np.float32 and back.faces.dtype == np.int64
    np.testing.assert_array_equal(back.vertices, seq.vertices)
    np.testing.assert_array_equal(back.faces, seq.faces)
    assert back.names == seq.names
    assert load_npz(tmp_path / "s.npz").names == seq.names


@pytest.mark.parametrize("fmt, dtype", [("obj", np.float64), ("obj", np.float32), ("ply", np.float32),
                                        ("ply", np.float64), ("off", np.float64)])
def test_zip_of_frames_round_trip(tmp_path, fmt, dtype):
    seq = sequence(frames=5, dtype=dtype)
    save_frames_zip(tmp_path / "s.zip", seq, fmt=fmt)
    back = load_sequence(tmp_path / "s.zip")
    # PLY keeps the stored precision; OBJ/OFF text is read as float64 (exactly the written values)
    assert back.vertices.dtype == (dtype if fmt == "ply" else np.float64)
    np.testing.assert_array_equal(back.vertices.astype(dtype), seq.vertices)
    np.testing.assert_array_equal(back.faces, seq.faces)
    assert back.names == tuple(f"frame{k}.{fmt}" for k in range(5))


def test_folder_round_trip_ignores_dotfiles_macosx_and_other_files(tmp_path):
    seq = sequence(frames=3)
    save_frames_zip(tmp_path / "s.zip", seq, fmt="off")
    folder = tmp_path / "frames"
    with zipfile.ZipFile(tmp_path / "s.zip") as archive:
        archive.extractall(folder)
    (folder / ".DS_Store").write_bytes(b"\x00junk")
    (folder / "__MACOSX").mkdir()
    (folder / "__MACOSX" / "._frame0.off").write_bytes(b"\x00junk")
    (folder / "README.txt").write_text("not a frame")
    back = load_sequence(folder)
    np.testing.assert_array_equal(back.vertices, seq.vertices)
    assert back.names == ("frame0.off", "frame1.off", "frame2.off")


def test_single_mesh_file_is_one_frame(tmp_path):
    seq = sequence(frames=1)
    (tmp_path / "one.obj").write_bytes(encode_frame(seq.vertices[0], seq.faces, "obj"))
    back = load_sequence(tmp_path / "one.obj")
    assert back.n_frames == 1 and back.names == ("one.obj",)
    np.testing.assert_array_equal(back.vertices, seq.vertices)


def test_inputs_are_recognised_by_content_not_name(tmp_path):
    seq = sequence(frames=2, dtype=np.float32)
    (tmp_path / "upload-a").write_bytes(encode_frame(seq.vertices[0], seq.faces, "ply"))
    save_frames_zip(tmp_path / "upload-b.bin", seq, fmt="obj")
    save_npz(tmp_path / "upload-c.npz", seq)
    os.rename(tmp_path / "upload-c.npz", tmp_path / "upload-c")
    assert load_sequence(tmp_path / "upload-a").n_frames == 1
    assert load_sequence(tmp_path / "upload-b.bin").n_frames == 2
    assert load_sequence(tmp_path / "upload-c").vertices.dtype == np.float32


def test_natural_sort_order(tmp_path):
    v, f = grid()
    order = [10, 2, 1, 33, 3]
    members = {f"walk/frame{k}.obj": obj(v + [k, 0, 0], f) for k in order}
    members["walk/"] = b""  # a directory entry
    back = load_sequence(write_zip(tmp_path / "s.zip", members))
    assert back.vertices[:, 0, 0].tolist() == [1, 2, 3, 10, 33]
    assert back.names == tuple(f"walk/frame{k}.obj" for k in (1, 2, 3, 10, 33))
    assert sorted(["b10", "B2", "a1"], key=natural_key) == ["a1", "B2", "b10"]


def test_obj_texture_normal_and_relative_indices_keep_vertex_order(tmp_path):
    text = (b"mtllib missing.mtl\no thing\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 9 9 9\n"
            b"vt 0 0\nvt 1 0\nvt 1 1\nvn 0 0 1\nusemtl red\nf 1/1/1 2/2/1 3/3/1\nusemtl blue\n"
            b"f -5//1 -3//1 -2//1\n")
    (tmp_path / "a.obj").write_bytes(text)
    back = load_sequence(tmp_path / "a.obj")
    assert back.n_vertices == 5  # no vertex split by uv/normal, unreferenced vertex 4 kept
    np.testing.assert_array_equal(back.vertices[0, 4], [9, 9, 9])
    assert back.faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_quads_are_triangulated_identically_in_every_frame(tmp_path):
    quad = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nf 1 2 3 4\nf 2 5 3\n"
    moved = quad.replace(b"v 2 0 0", b"v 2 0.5 0")
    back = load_sequence(write_zip(tmp_path / "q.zip", {"a1.obj": quad, "a2.obj": moved}))
    assert back.n_faces == 3 and back.n_frames == 2
    tris = sorted(map(sorted, back.faces.tolist()))
    assert tris == [[0, 1, 2], [0, 2, 3], [1, 2, 4]]


# ------------------------------------------------------------------------------------------
# glTF with morph targets


def build_gltf(path: Path, base, displacements, faces=None, sparse=(1,), names=None, container="glb",
               quantize=False, external=False, strided=False) -> None:
    """A one-mesh glTF: base positions, one morph target per displacement (those in ``sparse``
    stored as sparse accessors), indexed when ``faces`` is given, positions as normalized SHORT
    when ``quantize``."""
    blob = bytearray()
    views, accessors = [], []

    def add(array: np.ndarray, kind: str, ctype: int, normalized=False, count=None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=array.nbytes))
        blob.extend(array.tobytes())
        if kind is None:
            return len(views) - 1
        accessors.append(pygltflib.Accessor(bufferView=len(views) - 1, componentType=ctype, count=count or len(array),
                                            type=kind, normalized=normalized or None))
        return len(accessors) - 1

    if quantize:
        position = add(base.astype("<i2"), "VEC3", pygltflib.SHORT, normalized=True)
    elif strided:  # positions interleaved with a padding float: byteStride 16
        position = add(np.hstack([base, np.full((len(base), 1), 7.0)]).astype("<f4"), "VEC3", pygltflib.FLOAT)
        views[-1].byteStride = 16
    else:
        position = add(base.astype("<f4"), "VEC3", pygltflib.FLOAT)
    targets = []
    for k, d in enumerate(displacements):
        if k in sparse:
            rows = np.flatnonzero(np.abs(d).sum(axis=1))
            iview = add(rows.astype("<u2"), None, None)
            vview = add(d[rows].astype("<f4"), None, None)
            accessors.append(pygltflib.Accessor(
                componentType=pygltflib.FLOAT, count=len(d), type="VEC3",
                sparse=pygltflib.Sparse(count=len(rows), indices=pygltflib.AccessorSparseIndices(bufferView=iview, componentType=pygltflib.UNSIGNED_SHORT),
                                        values=pygltflib.AccessorSparseValues(bufferView=vview))))
            targets.append(pygltflib.Attributes(POSITION=len(accessors) - 1))
        else:
            targets.append(pygltflib.Attributes(POSITION=add(d.astype("<f4"), "VEC3", pygltflib.FLOAT)))
    indices = None if faces is None else add(faces.astype("<u4").ravel(), "SCALAR", pygltflib.UNSIGNED_INT)
    prim = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=position), indices=indices, targets=targets)
    mesh = pygltflib.Mesh(primitives=[prim], weights=[0.0] * len(targets), extras={"targetNames": names} if names else {})
    gltf = pygltflib.GLTF2(scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(mesh=0)], meshes=[mesh],
                           accessors=accessors, bufferViews=views, buffers=[pygltflib.Buffer(byteLength=len(blob))])
    if quantize:
        gltf.extensionsUsed = gltf.extensionsRequired = ["KHR_mesh_quantization"]
    if container == "glb":
        gltf.set_binary_blob(bytes(blob))
        gltf.save_binary(str(path))
        return
    if external:
        gltf.buffers[0].uri = "mesh.bin"
    else:
        gltf.buffers[0].uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()
    path.write_text(gltf.gltf_to_json())


@pytest.mark.parametrize("container, indexed, strided", [("glb", True, False), ("gltf", False, False),
                                                         ("gltf", True, True), ("glb", False, True)])
def test_gltf_morph_targets_round_trip(tmp_path, container, indexed, strided):
    rng = np.random.default_rng(1)
    if indexed:
        base, faces = grid(4)
    else:  # a triangle soup: vertex 3t..3t+2 form triangle t
        base, faces = rng.normal(size=(12, 3)), np.arange(12).reshape(-1, 3)
    base = base.astype(np.float32)
    disp = [rng.normal(size=base.shape).astype(np.float32) for _ in range(3)]
    disp[1][:] = 0
    disp[1][[2, 5]] = rng.normal(size=(2, 3))  # sparse target: two vertices move
    path = tmp_path / f"m.{container}"
    build_gltf(path, base, disp, faces if indexed else None, sparse=(1,), names=["open", "blink", "smile"], container=container, strided=strided)
    back = load_sequence(path)
    expected = np.stack([base] + [base + d for d in disp])  # float32 sums, as a renderer does them
    assert back.vertices.dtype == np.float32
    np.testing.assert_array_equal(back.vertices, expected)
    np.testing.assert_array_equal(back.faces, faces)
    assert back.names == ("base", "open", "blink", "smile")


def test_gltf_normalized_short_positions_are_dequantized(tmp_path):
    q = np.array([[0, 0, 0], [32767, 0, 0], [0, -32768, 0], [0, 0, 16384]], dtype=np.int16)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    disp = [np.full((4, 3), 0.25, dtype=np.float32)]
    build_gltf(tmp_path / "q.glb", q, disp, faces, sparse=(), quantize=True)
    back = load_gltf(tmp_path / "q.glb")
    base = np.maximum(q.astype(np.float32) / np.float32(32767), np.float32(-1))
    np.testing.assert_array_equal(back.vertices, np.stack([base, base + disp[0]]))
    assert back.vertices[0, 2, 1] == -1.0 and back.names == ("base", "target0")


def test_gltf_external_uri_is_refused(tmp_path):
    base, faces = grid()
    build_gltf(tmp_path / "e.gltf", base, [np.ones_like(base)], faces, sparse=(), container="gltf", external=True)
    with pytest.raises(MeshSequenceError, match="external file 'mesh.bin'"):
        load_sequence(tmp_path / "e.gltf")


def test_gltf_frame_limit_checked_from_the_document(tmp_path):
    base, faces = grid()
    build_gltf(tmp_path / "m.glb", base, [np.ones_like(base)] * 3, faces, sparse=())
    with pytest.raises(LimitExceeded) as info:
        load_sequence(tmp_path / "m.glb", ReadLimits(max_frames=3))
    assert info.value.limit == "max_frames" and info.value.value == 4


# ------------------------------------------------------------------------------------------
# glTF animations: the frames are the mesh at the keyframe times


def animated_gltf(path: Path, base, displacements, faces, channels, nodes=None, extra_accessors=(), required=None) -> None:
    """A .gltf (embedded buffer) of one mesh with morph targets and one animation.

    ``channels``: (node, path, times, values, interpolation) with values (keys, width) or, for
    CUBICSPLINE, (keys, 3, width); ``values`` may be ``(array, componentType, normalized)``, and
    ``times`` an int: an accessor of that many keyframes without a buffer view.  ``nodes``: the
    node list (default one node holding the mesh)."""
    blob = bytearray()
    views, accessors = [], []

    def add(array, kind, ctype=5126, normalized=False, count=None):
        accessor = {"componentType": ctype, "count": count if count is not None else len(array), "type": kind}
        if array is not None:
            while len(blob) % 4:
                blob.append(0)
            views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": array.nbytes})
            blob.extend(array.tobytes())
            accessor["bufferView"] = len(views) - 1
        if normalized:
            accessor["normalized"] = True
        accessors.append(accessor)
        return len(accessors) - 1

    position = add(np.asarray(base, "<f4"), "VEC3")
    targets = [{"POSITION": add(np.asarray(d, "<f4"), "VEC3")} for d in displacements]
    indices = add(np.asarray(faces, "<u4").ravel(), "SCALAR", 5125)
    samplers, chans = [], []
    for node, prop, times, values, interpolation in channels:
        if isinstance(times, int):
            t_acc = add(None, "SCALAR", count=times)
        else:
            t_acc = add(np.asarray(times, "<f4"), "SCALAR")
        array, ctype, normalized = values if isinstance(values, tuple) else (np.asarray(values, "<f4"), 5126, False)
        kind = "SCALAR" if prop == "weights" else {"translation": "VEC3", "scale": "VEC3", "rotation": "VEC4"}[prop]
        if array is None:  # no buffer view: as many (zero) outputs as the keyframes need
            output = add(None, kind, ctype, normalized, count=accessors[t_acc]["count"])
        else:
            output = add(array.reshape(-1) if kind == "SCALAR" else array.reshape(-1, int(kind[-1])), kind, ctype, normalized)
        samplers.append({"input": t_acc, "output": output, "interpolation": interpolation})
        chans.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": prop}})
    for item in extra_accessors:
        add(*item)
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": nodes if nodes is not None else [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": position}, "indices": indices, "targets": targets}],
                       "weights": [0.0] * len(displacements)}],
           "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()}],
           "animations": [{"samplers": samplers, "channels": chans}] if chans else []}
    if required:
        doc["extensionsUsed"] = doc["extensionsRequired"] = required
    import json

    path.write_text(json.dumps(doc))


def test_gltf_morph_targets_without_animation_keep_their_meaning(tmp_path):
    from qcore.gltf_read import frames_from

    base, faces = grid()
    disp = [np.full_like(base, 0.5), np.full_like(base, -1.0)]
    # an animation that only moves the node (no weights channel) does not make it an animation of the mesh
    animated_gltf(tmp_path / "m.gltf", base, disp, faces, [(0, "translation", [0.0, 1.0], [[0, 0, 0], [5, 0, 0]], "LINEAR")])
    back = load_sequence(tmp_path / "m.gltf")
    assert back.names == ("base", "target0", "target1") and frames_from(back.names) == "morph_targets"
    np.testing.assert_array_equal(back.vertices, np.stack([base, base + disp[0], base + disp[1]]).astype(np.float32))
    assert frames_from(("f0", "f1")) is None and frames_from(()) is None


def test_gltf_animation_step_linear_and_cubic_samplers_at_uneven_times(tmp_path):
    """Frames at the union of the channels' times; each channel interpolated by its own rule."""
    from qcore.gltf_read import frames_from

    base, faces = grid()
    rng = np.random.default_rng(4)
    disp = [rng.normal(size=base.shape), rng.normal(size=base.shape)]
    w_times, w = [0.0, 0.3, 1.0], np.array([[0.0, 1.0], [1.0, 0.5], [0.25, -1.0]])  # LINEAR
    s_times, s = [0.1, 0.5], np.array([[1.0, 1.0, 1.0], [2.0, 3.0, 4.0]])  # STEP, starting after 0
    r_times = [0.0, 1.0]  # LINEAR rotation about z, 0 -> 90 degrees: slerp
    half = np.sqrt(0.5)
    r = np.array([[0, 0, 0, 1.0], [0, 0, half, half]])
    c_times = [0.3, 0.7]  # CUBICSPLINE translation of the parent: (in-tangent, value, out-tangent)
    c = np.array([[[0, 0, 0], [1.0, 2.0, 3.0], [0.5, 0, 0]], [[0.5, 0, 0], [2.0, 2.0, 3.0], [0, 0, 0]]])
    nodes = [{"children": [1], "scale": [2.0, 2.0, 2.0]}, {"mesh": 0, "translation": [0.0, 0.0, 1.0]},
             {"name": "not in the chain"}]
    channels = [(1, "weights", w_times, w, "LINEAR"), (1, "scale", s_times, s, "STEP"),
                (1, "rotation", r_times, r, "LINEAR"), (0, "translation", c_times, c, "CUBICSPLINE"),
                (2, "translation", [0.05, 0.9], np.zeros((2, 3)), "LINEAR")]  # another node: ignored
    animated_gltf(tmp_path / "a.gltf", base, disp, faces, channels, nodes=nodes)
    back = load_sequence(tmp_path / "a.gltf")
    times = [0.0, 0.1, 0.3, 0.5, 0.7, 1.0]  # not 0.05 or 0.9 (node 2 does not move the mesh)
    assert frames_from(back.names) == "animation"
    assert back.names == tuple(f"t={np.format_float_positional(np.float32(t), trim='-')}" for t in times)

    def weight(t):
        return np.array([np.interp(t, w_times, w[:, j]) for j in range(2)])

    def scale(t):
        return s[0] if t < 0.5 else s[1]  # STEP; before its first keyframe the first value

    def angle(t):
        return np.pi / 2 * t

    def parent_translation(t):
        if t <= 0.3:
            return c[0, 1]
        if t >= 0.7:
            return c[1, 1]
        u, d = (t - 0.3) / 0.4, 0.4  # Hermite between the two keyframes
        return ((2 * u**3 - 3 * u**2 + 1) * c[0, 1] + (u**3 - 2 * u**2 + u) * d * c[0, 2]
                + (-2 * u**3 + 3 * u**2) * c[1, 1] + (u**3 - u**2) * d * c[1, 0])

    for k, t in enumerate(times):
        local = base + weight(t)[0] * disp[0] + weight(t)[1] * disp[1]
        a = angle(t)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        in_parent = (R @ (local * scale(t)).T).T + [0.0, 0.0, 1.0]
        world = 2.0 * in_parent + parent_translation(t)
        np.testing.assert_allclose(back.vertices[k], world, rtol=0, atol=1e-5, err_msg=f"t={t}")


def test_gltf_animation_normalized_integer_weights(tmp_path):
    base, faces = grid()
    disp = [np.full_like(base, 1.0)]
    weights = (np.array([[0], [255], [51]], dtype=np.uint8), 5121, True)  # KHR_mesh_quantization: 0, 1, 0.2
    animated_gltf(tmp_path / "q.gltf", base, disp, faces, [(0, "weights", [0.0, 0.5, 2.0], weights, "STEP")],
                  required=["KHR_mesh_quantization"])
    back = load_sequence(tmp_path / "q.gltf")
    assert back.n_frames == 3
    np.testing.assert_allclose(back.vertices, np.stack([base, base + 1.0, base + 0.2]), rtol=0, atol=1e-6)


def test_gltf_animation_keyframe_bomb_is_refused_before_decoding(tmp_path):
    base, faces = grid()
    disp = [np.ones_like(base)]
    path = tmp_path / "bomb.gltf"
    # 10^7 keyframes declared by accessors without a buffer view: a file of about 2 kB
    animated_gltf(path, base, disp, faces, [(0, "weights", 10**7, (None, 5126, False), "LINEAR")])
    assert path.stat().st_size < 4096
    with pytest.raises(LimitExceeded, match="keyframe count of animation 0 sampler 0") as info:
        load_sequence(path)
    assert info.value.limit == "max_frames" and info.value.value == 10**7
    # within max_frames, but frames x vertices far beyond what the file holds: the size ratio
    times = np.arange(5000, dtype=np.float32)
    animated_gltf(path, base, disp, faces, [(0, "weights", times, np.zeros((5000, 1)), "STEP")])
    with pytest.raises(LimitExceeded) as info:
        load_sequence(path, ReadLimits(max_archive_ratio=5))
    assert info.value.limit == "max_archive_ratio" and "frames" in str(info.value)
    with pytest.raises(LimitExceeded) as info:
        load_sequence(path, ReadLimits(max_total_vertices=9 * 4999))
    assert info.value.limit == "max_total_vertices"
    with pytest.raises(LimitExceeded) as info:
        load_sequence(path, ReadLimits(max_frames=4999))
    assert info.value.limit == "max_frames"
    assert load_sequence(path).n_frames == 5000


def test_gltf_animation_of_another_node_or_mesh(tmp_path):
    from qcore.gltf_read import frames_from

    base, faces = grid()
    disp = [np.ones_like(base)]
    # the weights channel animates node 1, which holds no mesh: the mesh is not animated
    nodes = [{"mesh": 0}, {"name": "empty"}]
    animated_gltf(tmp_path / "o.gltf", base, disp, faces, [(1, "weights", [0.0, 1.0], [[0.0], [1.0]], "LINEAR")], nodes=nodes)
    back = load_sequence(tmp_path / "o.gltf")
    assert frames_from(back.names) == "morph_targets" and back.n_frames == 2
    # the mesh node's weights animated, another node's translation too: only the mesh's times count
    channels = [(0, "weights", [0.0, 1.0], [[0.0], [1.0]], "LINEAR"), (1, "translation", [0.5, 3.0], np.ones((2, 3)), "STEP")]
    animated_gltf(tmp_path / "p.gltf", base, disp, faces, channels, nodes=nodes)
    back = load_sequence(tmp_path / "p.gltf")
    assert back.names == ("t=0", "t=1")
    np.testing.assert_allclose(back.vertices, np.stack([base, base + 1.0]), rtol=0, atol=1e-6)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["animations"][0]["channels"].append(dict(d["animations"][0]["channels"][0])), "two channels animate the weights"),
    (lambda d: d["nodes"][0].update(matrix=[1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]), "which has a matrix"),
    (lambda d: d["nodes"][0].update(children=[0]), "cycle|child"),
    (lambda d: d["animations"][0]["samplers"][0].update(interpolation="SMOOTH"), "unknown interpolation"),
    (lambda d: d["accessors"][d["animations"][0]["samplers"][0]["output"]].update(count=5), "expected 2"),
    (lambda d: d["animations"][0]["channels"][0].update(sampler=7), "sampler 7 does not exist"),
    (lambda d: d["animations"][0]["channels"][0].update(sampler="0"), "must be an integer"),
])
def test_gltf_animation_rejections(tmp_path, edit, message):
    import json

    base, faces = grid()
    channels = [(0, "weights", [0.0, 1.0], [[0.0], [1.0]], "LINEAR"), (0, "translation", [0.0, 1.0], np.ones((2, 3)), "LINEAR")]
    path = tmp_path / "r.gltf"
    animated_gltf(path, base, [np.ones_like(base)], faces, channels)
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(MeshSequenceError, match=message):
        load_sequence(path)


def test_gltf_animation_times_must_increase(tmp_path):
    base, faces = grid()
    animated_gltf(tmp_path / "t.gltf", base, [np.ones_like(base)], faces,
                  [(0, "weights", [0.0, 1.0, 1.0], [[0.0], [1.0], [2.0]], "LINEAR")])
    with pytest.raises(MeshSequenceError, match="increase strictly"):
        load_sequence(tmp_path / "t.gltf")


# ------------------------------------------------------------------------------------------
# archive safety


@pytest.mark.parametrize("name", ["../x.obj", "/abs.obj", "walk/../../x.obj", "C:/x.obj", "..\\x.obj"])
def test_zip_slip_member_names_are_refused(tmp_path, name):
    v, f = grid()
    path = write_zip(tmp_path / "s.zip", {"frame0.obj": obj(v, f), name: obj(v, f)})
    with pytest.raises(MeshSequenceError, match="refused member"):
        load_sequence(path)


def test_symlink_member_is_refused(tmp_path):
    v, f = grid()
    link = zipfile.ZipInfo("frame1.obj")
    link.create_system, link.external_attr = 3, 0o120777 << 16
    with zipfile.ZipFile(tmp_path / "s.zip", "w") as archive:
        archive.writestr("frame0.obj", obj(v, f))
        archive.writestr(link, "/etc/passwd")
    with pytest.raises(MeshSequenceError, match="frame1.obj.*symbolic link"):
        load_sequence(tmp_path / "s.zip")


@pytest.mark.parametrize("field, value, message", [(42, 10**9, "outside the archive"), (42, 0, "overlaps")])
def test_crafted_member_offsets_are_refused(tmp_path, field, value, message):
    v, f = grid()
    path = write_zip(tmp_path / "s.zip", {"frame0.obj": obj(v, f), "frame1.obj": obj(v, f)})
    data = bytearray(path.read_bytes())
    second = central_directory_offsets(data)[1]
    struct.pack_into("<I", data, second + field, value)
    path.write_bytes(bytes(data))
    with pytest.raises(MeshSequenceError, match=message):
        load_sequence(path)


def test_zip_bomb_is_refused_before_decompressing(tmp_path, monkeypatch):
    v, f = grid()
    bomb = obj(v, f) + b"#" + b" " * (4 << 20)  # a valid frame padded with 4 MiB of spaces
    path = write_zip(tmp_path / "bomb.zip", {"frame0.obj": obj(v, f), "frame1.obj": bomb})

    def no_decompression(*args, **kwargs):
        raise AssertionError("a member was decompressed")

    monkeypatch.setattr(zipfile.ZipFile, "open", no_decompression)
    with pytest.raises(LimitExceeded, match="frame1.obj.*compression ratio") as info:
        load_sequence(path)
    assert info.value.limit == "max_member_ratio" and info.value.value > 200


def test_archive_ratio_and_total_size_limits(tmp_path):
    path = save_to(tmp_path, sequence(frames=6), "obj")
    with pytest.raises(LimitExceeded) as info:
        load_sequence(path, ReadLimits(max_archive_ratio=1.2))
    assert info.value.limit == "max_archive_ratio"
    with pytest.raises(LimitExceeded) as info:
        load_sequence(path, ReadLimits(max_total_bytes=2000))
    assert info.value.limit == "max_total_bytes"
    with pytest.raises(LimitExceeded, match="frame0.obj") as info:
        load_sequence(path, ReadLimits(max_frame_bytes=100))
    assert info.value.limit == "max_frame_bytes"


def test_lying_size_in_central_directory_is_caught_while_decompressing(tmp_path):
    v, f = grid()
    big = obj(v, f) + b"#" + b"x" * (1 << 20)
    path = write_zip(tmp_path / "s.zip", {"frame0.obj": big})
    data = bytearray(path.read_bytes())
    (cd,) = central_directory_offsets(data)
    compressed = struct.unpack_from("<I", data, cd + 20)[0]
    struct.pack_into("<I", data, cd + 24, compressed + 100)  # claims a harmless ratio
    path.write_bytes(bytes(data))
    with pytest.raises(MeshSequenceError, match="frame0.obj") as info:
        load_sequence(path)
    assert not isinstance(info.value, LimitExceeded)


def test_too_many_members_and_frames(tmp_path):
    v, f = grid()
    path = write_zip(tmp_path / "s.zip", {f"frame{k}.obj": obj(v, f) for k in range(12)})
    with pytest.raises(LimitExceeded, match="member count 12") as info:
        load_sequence(path, ReadLimits(max_members=10))
    assert (info.value.limit, info.value.value, info.value.maximum) == ("max_members", 12, 10)
    with pytest.raises(LimitExceeded, match="frame count 12 exceeds the limit max_frames=5"):
        load_sequence(path, ReadLimits(max_frames=5))


def test_vertex_face_and_total_vertex_limits(tmp_path):
    path = save_to(tmp_path, sequence(frames=3), "ply")
    for limits, name in [(ReadLimits(max_vertices=8), "max_vertices"), (ReadLimits(max_faces=7), "max_faces"),
                         (ReadLimits(max_total_vertices=26), "max_total_vertices")]:
        with pytest.raises(LimitExceeded) as info:
            load_sequence(path, limits)
        assert info.value.limit == name


def test_read_limits_are_validated_and_frozen():
    with pytest.raises(ValueError, match="max_frames"):
        ReadLimits(max_frames=0)
    with pytest.raises(FrozenInstanceError):
        ReadLimits().max_frames = 3


# ------------------------------------------------------------------------------------------
# topology and content errors name the frame


def test_vertex_count_differing_in_frame_k_names_it(tmp_path):
    def edit(k, v, f):
        return obj(np.vstack([v, [[5, 5, 5]]]), f) if k == 2 else None

    path = frames_zip(tmp_path / "s.zip", sequence(), edit=edit)
    with pytest.raises(MeshSequenceError, match=r"frame 2 \('frame2.obj'\): 10 vertices, but frame 0 \('frame0.obj'\) has 9"):
        load_sequence(path)


def test_faces_differing_in_frame_k_name_the_triangle(tmp_path):
    def edit(k, v, f):
        return obj(v, np.vstack([f[:1, [1, 2, 0]], f[1:]])) if k == 3 else None

    path = frames_zip(tmp_path / "s.zip", sequence(), edit=edit)
    with pytest.raises(MeshSequenceError, match=r"frame 3 \('frame3.obj'\): faces differ from frame 0 .* at triangle 0"):
        load_sequence(path)


def test_nan_coordinate_in_frame_k_names_it(tmp_path):
    seq = sequence()

    def edit(k, v, f):
        if k == 1:
            v = np.array(v)
            v[4, 2] = np.nan
            return obj(v, f)
        return None

    path = frames_zip(tmp_path / "s.zip", seq, edit=edit)
    with pytest.raises(MeshSequenceError, match=r"frame 1 \('frame1.obj'\): non-finite coordinate at vertex 4"):
        load_sequence(path)
    vertices = seq.vertices.copy()
    vertices[2, 3, 1] = np.inf
    save_npz(tmp_path / "s.npz", MeshSequence(vertices, seq.faces, ("a", "b", "c", "d")))
    with pytest.raises(MeshSequenceError, match=r"frame 2 \('c'\): non-finite coordinate at vertex 3"):
        load_sequence(tmp_path / "s.npz")


@pytest.mark.parametrize("fmt", ["obj", "ply", "off"])
def test_face_index_out_of_range(tmp_path, fmt):
    v, f = grid()
    bad = f.copy()
    bad[5, 1] = 99
    path = write_zip(tmp_path / "s.zip", {f"a0.{fmt}": encode_frame(v, f, fmt), f"a1.{fmt}": encode_frame(v, bad, fmt)})
    with pytest.raises(MeshSequenceError, match=rf"frame 1 \('a1.{fmt}'\).*(missing vertex|outside)"):
        load_sequence(path)


def test_obj_zero_index_and_short_faces_are_refused(tmp_path):
    (tmp_path / "z.obj").write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    with pytest.raises(MeshSequenceError, match="index 0"):
        load_sequence(tmp_path / "z.obj")
    (tmp_path / "s.obj").write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2\n")
    with pytest.raises(MeshSequenceError, match="malformed face line 'f 1 2'"):
        load_sequence(tmp_path / "s.obj")


@pytest.mark.parametrize("content, message", [(b"v 0 0 0\nv 1 0 0\n", "no face"), (b"", "no vertex"),
                                              (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n", "no triangles")])
def test_empty_meshes_and_point_clouds_are_refused(tmp_path, content, message):
    (tmp_path / "e.obj").write_bytes(content)
    with pytest.raises(MeshSequenceError, match=message):
        load_sequence(tmp_path / "e.obj")


def test_unknown_extension_is_refused(tmp_path):
    (tmp_path / "mesh.xyz").write_bytes(b"\x13\x37" * 50)
    with pytest.raises(MeshSequenceError, match="unsupported input"):
        load_sequence(tmp_path / "mesh.xyz")


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off", ".zip", ".npz", ".glb", ".gltf"])
def test_garbage_bytes_raise_mesh_sequence_error(tmp_path, suffix):
    path = tmp_path / f"junk{suffix}"
    path.write_bytes(np.random.default_rng(7).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    with pytest.raises(MeshSequenceError):
        load_sequence(path)


def test_garbage_glb_header_and_zip_without_frames(tmp_path):
    (tmp_path / "t.glb").write_bytes(b"glTF" + struct.pack("<II", 2, 10**6) + b"\x00" * 40)
    with pytest.raises(MeshSequenceError, match="truncated GLB"):
        load_sequence(tmp_path / "t.glb")
    with pytest.raises(MeshSequenceError, match="no OBJ, PLY or OFF frames"):
        load_sequence(write_zip(tmp_path / "n.zip", {"notes.txt": b"hi", ".hidden.obj": b"v 0 0 0"}))


# ------------------------------------------------------------------------------------------
# npz specifics


def test_npz_with_pickled_object_array_is_refused(tmp_path):
    v, f = grid()
    objects = np.empty(2, dtype=object)
    objects[:] = [v, v]
    np.savez(tmp_path / "p.npz", vertices=objects, faces=f)
    with pytest.raises(MeshSequenceError, match="object array"):
        load_sequence(tmp_path / "p.npz")


def test_npz_header_limits_and_missing_arrays(tmp_path):
    seq = sequence(frames=12)
    save_npz(tmp_path / "s.npz", seq)
    with pytest.raises(LimitExceeded, match="array 'vertices': frame count 12") as info:
        load_npz(tmp_path / "s.npz", ReadLimits(max_frames=10))
    assert info.value.limit == "max_frames"
    np.savez(tmp_path / "n.npz", vertices=seq.vertices, faces=seq.faces, names=np.array([b"a", b"b"] * 6))
    assert load_npz(tmp_path / "n.npz").names[:2] == ("a", "b")
    np.savez(tmp_path / "m.npz", vertices=seq.vertices)
    with pytest.raises(MeshSequenceError, match="missing array"):
        load_sequence(tmp_path / "m.npz")


# ------------------------------------------------------------------------------------------
# folders


def test_folder_symlink_is_refused(tmp_path):
    seq = sequence(frames=2)
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "frame0.obj").write_bytes(encode_frame(seq.vertices[0], seq.faces, "obj"))
    (folder / "frame1.obj").symlink_to(tmp_path / "elsewhere.obj")
    with pytest.raises(MeshSequenceError, match="frame1.obj.*symbolic link"):
        load_folder(folder)


def test_folder_limits(tmp_path):
    seq = sequence(frames=3)
    path = save_to(tmp_path, seq, "obj")
    with zipfile.ZipFile(path) as archive:
        archive.extractall(tmp_path / "d")
    with pytest.raises(LimitExceeded) as info:
        load_sequence(tmp_path / "d", ReadLimits(max_members=2))
    assert info.value.limit == "max_members"
    with pytest.raises(LimitExceeded, match="frame0.obj") as info:
        load_sequence(tmp_path / "d", ReadLimits(max_frame_bytes=50))
    assert info.value.limit == "max_frame_bytes"
    assert load_frames_zip(path).n_frames == 3


def test_limit_exceeded_pickles_with_its_fields():
    import pickle

    with pytest.raises(LimitExceeded) as info:
        ReadLimits(max_frames=2).check("max_frames", 3, "s.zip", "frame count")
    again = pickle.loads(pickle.dumps(info.value))
    assert str(again) == str(info.value) == "s.zip: frame count 3 exceeds the limit max_frames=2"
    assert (again.limit, again.value, again.maximum, again.where) == ("max_frames", 3, 2, "s.zip")
    assert isinstance(again, MeshSequenceError) and isinstance(again, ValueError)
