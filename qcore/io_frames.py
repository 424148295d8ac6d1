"""One OBJ, PLY or OFF frame as bytes <-> arrays: :func:`parse_frame` (trimesh with
``process=False``, with the checks an untrusted upload needs), :func:`encode_frame` and
:func:`save_frames_zip`.
"""

from __future__ import annotations

import io as _stdio
import re
import zipfile

import numpy as np

from .io_sequence import MeshSequence, MeshSequenceError

FRAME_FORMATS = ("obj", "ply", "off")


# --------------------------------------------------------------------------------------------
# one OBJ / PLY / OFF frame (parsed by trimesh)

_TRIMESH_OPTIONS = {
    "obj": dict(maintain_order=True, skip_materials=True, group_material=False, split_objects=False, split_groups=False),
    "ply": dict(fix_texture=False, skip_materials=True),
    "off": {},
}
_DIGITS = np.zeros(256, dtype=bool)
_DIGITS[list(b"0123456789")] = True
_FACE_CHARS = _DIGITS.copy()
_FACE_CHARS[list(b" \n+-")] = True
_OBJ_ZERO = re.compile(rb" [+-]?0+(?= |\n|\Z)")


def parse_frame(data: bytes, fmt: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse one OBJ/PLY/OFF file's bytes into (vertices (n, 3), faces (m, 3) int64), unvalidated.

    No limits apply here (the caller bounds ``len(data)``); PLY float32 coordinates stay float32.
    """
    import trimesh

    n_obj = None
    if fmt in ("obj", "off"):
        data = _utf8(data)
    if fmt == "obj":
        data, n_obj = _clean_obj(data, where)
    try:
        loaded = trimesh.load(_stdio.BytesIO(data), file_type=fmt, process=False, **_TRIMESH_OPTIONS[fmt])
    except MemoryError:
        raise
    except IndexError as exc:
        if n_obj is None:
            raise MeshSequenceError(f"{where}: not a readable {fmt.upper()} file (IndexError: {exc})") from None
        raise MeshSequenceError(f"{where}: a face references a missing vertex (the file defines {n_obj} 'v' lines)") from None
    except Exception as exc:
        raise MeshSequenceError(f"{where}: not a readable {fmt.upper()} file ({type(exc).__name__}: {exc})") from None
    mesh = _single_mesh(loaded, fmt, where)
    vertices = np.asarray(mesh.vertices)
    if n_obj is not None and len(vertices) != n_obj:
        raise MeshSequenceError(f"{where}: malformed vertex lines (parsed {len(vertices)} vertices from {n_obj} 'v' lines)")
    if fmt == "ply":
        _check_ply_counts(mesh, where)
    if fmt == "ply" and _ply_is_float32(mesh):
        vertices = vertices.astype(np.float32)  # exact: the values were float32 in the file
    return vertices, np.asarray(mesh.faces, dtype=np.int64)


def _utf8(data: bytes) -> bytes:
    """Text as valid UTF-8 (Latin-1 otherwise), so trimesh never guesses an encoding."""
    try:
        data.decode("utf-8")
        return data
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")


def _single_mesh(loaded, fmt: str, where: str):
    """The one triangle mesh in what trimesh returned (a Trimesh, or a Scene holding exactly one)."""
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        geometry = list(loaded.geometry.values())
        if not geometry:
            raise MeshSequenceError(f"{where}: no mesh found (empty file, or not {fmt.upper()})")
        if len(geometry) != 1:
            raise MeshSequenceError(f"{where}: holds {len(geometry)} separate geometries; a frame must be one mesh")
        loaded = geometry[0]
    if isinstance(loaded, trimesh.PointCloud):
        raise MeshSequenceError(f"{where}: no triangles (a point cloud or an empty mesh)")
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshSequenceError(f"{where}: holds a {type(loaded).__name__}, not a triangle mesh")
    return loaded


def _check_ply_counts(mesh, where: str) -> None:
    """Every element holds as many entries as its header declares (a header that promises 10^9
    faces and a body with one is a broken file, not a small mesh)."""
    for name, element in (mesh.metadata.get("_ply_raw") or {}).items():
        declared, data = element.get("length"), element.get("data")
        found = len(data) if hasattr(data, "__len__") else None
        if declared is not None and found is not None and int(declared) != found:
            raise MeshSequenceError(f"{where}: the header declares {declared} {name} entries, the file holds {found}")


def _ply_is_float32(mesh) -> bool:
    try:
        data = mesh.metadata["_ply_raw"]["vertex"]["data"]
        return all(np.dtype(data[c].dtype).kind == "f" and np.dtype(data[c].dtype).itemsize == 4 for c in "xyz")
    except (KeyError, TypeError, ValueError, AttributeError, IndexError):
        return False


def _clean_obj(data: bytes, where: str) -> tuple[bytes, int]:
    """Keep only ``v`` and ``f`` lines, faces as absolute 1-based vertex indices (and count ``v``).

    So trimesh cannot split vertices by texture/normal indices or materials, or drop unreferenced
    ones: vertex k of the file stays vertex k.  Faces need at least three integer corners.
    """
    for old, new in ((b"\r\n", b"\n"), (b"\r", b"\n"), (b"\\\n", b""), (b"\t", b" ")):
        if old in data:
            data = data.replace(old, new)
    lines = [line.strip() for line in data.split(b"\n")]
    v_lines = [line for line in lines if line[:2] == b"v "]
    f_lines = [line for line in lines if line[:2] == b"f "]
    if not v_lines:
        raise MeshSequenceError(f"{where}: no vertex ('v') lines (empty file, or not OBJ)")
    if not f_lines:
        raise MeshSequenceError(f"{where}: no face ('f') lines (a point cloud, not a mesh)")
    block = re.sub(rb"/\S*", b"", b"\n".join(f_lines))
    if b"-" in block:
        block = _absolute_obj_faces(lines, where)
    _check_obj_faces(block, where)
    return b"\n".join(v_lines) + b"\n" + block + b"\n", len(v_lines)


def _absolute_obj_faces(lines: list[bytes], where: str) -> bytes:
    """Face lines with relative (negative) indices turned absolute, counting ``v`` lines so far."""
    seen, out = 0, []
    for line in lines:
        if line[:2] == b"v ":
            seen += 1
        elif line[:2] == b"f ":
            try:
                idx = [int(tok.split(b"/", 1)[0]) for tok in line.split()[1:]]
            except ValueError:
                raise MeshSequenceError(f"{where}: malformed face line {line[:80].decode('utf-8', 'replace')!r}") from None
            idx = [i + seen + 1 if i < 0 else i for i in idx]
            if min(idx, default=1) < 1:
                raise MeshSequenceError(f"{where}: face line {line[:80].decode('utf-8', 'replace')!r} refers to a vertex before the first one")
            out.append(b"f " + b" ".join(b"%d" % i for i in idx))
    return b"\n".join(out)


def _check_obj_faces(block: bytes, where: str) -> None:
    """Every face line is ``f`` and at least 3 (signed) integers, none of them 0 (vectorized)."""
    body = (b"\n" + block).replace(b"\nf ", b"\n ")  # line k: b"\n i j k ..."
    a = np.frombuffer(body, dtype=np.uint8)
    gap = (a == 32) | (a == 10)
    newlines = np.flatnonzero(a == 10)
    starts = np.flatnonzero(~gap[1:] & gap[:-1]) + 1
    corners = np.bincount(np.searchsorted(newlines, starts, side="right") - 1, minlength=len(newlines))
    signs = np.flatnonzero((a == 43) | (a == 45))
    bad_sign = signs[~gap[signs - 1] | ~_DIGITS[a[np.minimum(signs + 1, len(a) - 1)]] | (signs + 1 >= len(a))]
    bad = [np.searchsorted(newlines, np.flatnonzero(~_FACE_CHARS[a])[:1], side="right") - 1,
           np.flatnonzero(corners < 3)[:1], np.searchsorted(newlines, bad_sign[:1], side="right") - 1]
    first = min((int(x[0]) for x in bad if len(x)), default=None)
    if first is not None:
        line = block.split(b"\n")[first]
        raise MeshSequenceError(f"{where}: malformed face line {line[:80].decode('utf-8', 'replace')!r} (a face needs at least 3 vertex indices)")
    if _OBJ_ZERO.search(block):
        raise MeshSequenceError(f"{where}: a face uses vertex index 0 (OBJ indices start at 1)")


# --------------------------------------------------------------------------------------------
# writers


def save_frames_zip(path, sequence: MeshSequence, fmt: str = "obj") -> None:
    """Write each frame as ``frameNNN.<fmt>`` (zero-padded) into a deflated zip.

    OBJ/OFF are text with round-trip precision (9 significant digits for float32, 17 for float64);
    PLY is binary little-endian with ``float`` or ``double`` coordinates.  Names are not stored.
    """
    if fmt not in FRAME_FORMATS:
        raise ValueError(f"fmt must be one of {FRAME_FORMATS}, got {fmt!r}")
    width = len(str(max(sequence.n_frames - 1, 0)))
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for k in range(sequence.n_frames):
            archive.writestr(f"frame{k:0{width}d}.{fmt}", encode_frame(sequence.vertices[k], sequence.faces, fmt))


def encode_frame(vertices: np.ndarray, faces: np.ndarray, fmt: str) -> bytes:
    """One frame as OBJ, PLY (binary) or OFF bytes."""
    v = np.asarray(vertices)
    f = np.asarray(faces, dtype=np.int64)
    if fmt == "ply":
        return _encode_ply(v, f)
    number = "%.9g" if v.dtype == np.float32 else "%.17g"
    if fmt == "obj":
        body = ((f"v {number} {number} {number}\n" * len(v)) % tuple(v.ravel().tolist())
                + ("f %d %d %d\n" * len(f)) % tuple((f + 1).ravel().tolist()))
        return ("# qshape frame\n" + body).encode()
    if fmt == "off":
        body = ((f"{number} {number} {number}\n" * len(v)) % tuple(v.ravel().tolist())
                + ("3 %d %d %d\n" * len(f)) % tuple(f.ravel().tolist()))
        return f"OFF\n{len(v)} {len(f)} 0\n{body}".encode()
    raise ValueError(f"fmt must be one of {FRAME_FORMATS}, got {fmt!r}")


def _encode_ply(v: np.ndarray, f: np.ndarray) -> bytes:
    kind, dt = ("float", "<f4") if v.dtype == np.float32 else ("double", "<f8")
    header = "\n".join(["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}",
                        *(f"property {kind} {c}" for c in "xyz"), f"element face {len(f)}",
                        "property list uchar int vertex_indices", "end_header", ""])
    tri = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    tri["n"], tri["i"] = 3, f
    return header.encode() + np.ascontiguousarray(v, dtype=dt).tobytes() + tri.tobytes()
