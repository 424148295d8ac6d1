"""Reading and writing mesh sequences (DESIGN.md: ``vertices`` (frames, n, 3), ``faces`` (m, 3)).

Inputs (:func:`load_sequence` chooses by content first, then by the file name):

- ``.npz`` with ``vertices`` (frames, n, 3), ``faces`` (m, 3) and optionally ``names`` (frames,);
- a ``.zip`` or a folder of OBJ, PLY or OFF frames, one file per frame, in natural sort order
  (``frame2`` before ``frame10``); directories, ``__MACOSX`` and dotfiles are ignored;
- a single OBJ, PLY or OFF file (one frame);
- a glTF 2.0 / GLB mesh with morph targets: when an animation drives the mesh's morph weights,
  frames = the mesh at each of its keyframe times (node transforms applied; names ``t=<seconds>``),
  otherwise the base POSITION, then base + each target's displacement (names ``base``, then the
  target names); :func:`qcore.gltf_read.frames_from` tells which; see :mod:`qcore.gltf_read`.

Every reader is meant for untrusted uploads: sizes are bounded by :class:`ReadLimits` (checked
before anything large is allocated, and again while decompressing), archives are never extracted
to disk, object arrays (pickles) are refused, and every problem raises :class:`MeshSequenceError`
(a ValueError) whose message says what is wrong and where (file, member, frame).  A violated limit
raises its subclass :class:`LimitExceeded`, so a service can answer 413 instead of 422.

Frames must share one topology: the same vertex count and identical faces.  OBJ/PLY/OFF are
parsed by trimesh with ``process=False`` (vertices are never merged, dropped or reordered).
Polygons with more than three corners are triangulated by trimesh as fans from their first corner
(a pure function of the face's indices, so frames with the same polygons get the same triangles;
the triangle order may differ from the file's face order).
"""

from __future__ import annotations

import io as _stdio
import math
import os
import re
import struct
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .preprocessing import check_faces

__all__ = [
    "FRAME_FORMATS",
    "LimitExceeded",
    "MeshSequence",
    "MeshSequenceError",
    "ReadLimits",
    "encode_frame",
    "load_folder",
    "load_frames_zip",
    "load_gltf",
    "load_mesh_file",
    "load_npz",
    "load_sequence",
    "natural_key",
    "parse_frame",
    "save_frames_zip",
    "save_npz",
]

FRAME_FORMATS = ("obj", "ply", "off")
_CHUNK = 1 << 20
_SUPPORTED = "a .npz with 'vertices' and 'faces', a .zip or folder of OBJ/PLY/OFF frames, one OBJ/PLY/OFF file, or a glTF/GLB with morph targets (animated or not)"


# --------------------------------------------------------------------------------------------
# errors, limits, the sequence type


class MeshSequenceError(ValueError):
    """An input mesh sequence is unreadable or inconsistent; the message says where."""


class LimitExceeded(MeshSequenceError):
    """An input exceeds one of the :class:`ReadLimits`: ``limit`` names the field, ``maximum`` is
    its value, ``value`` what was found, ``where`` the file / member / frame.  (The message is the
    only positional argument, so the exception pickles and re-raises across processes.)"""

    def __init__(self, message: str, *, where: str = "", what: str = "", value=None, limit: str = "", maximum=None):
        super().__init__(message)
        self.where, self.what, self.value, self.limit, self.maximum = where, what, value, limit, maximum

    @classmethod
    def of(cls, where: str, what: str, value, limit: str, maximum) -> "LimitExceeded":
        shown = f"{value:.1f}" if isinstance(value, float) else f"{value}"
        message = f"{where}: {what} {shown} exceeds the limit {limit}={maximum}"
        return cls(message, where=where, what=what, value=value, limit=limit, maximum=maximum)


@dataclass(frozen=True)
class ReadLimits:
    """Bounds on what a reader accepts; every field may be overridden (all must be positive).

    ``max_frames``, ``max_vertices`` (per frame), ``max_faces`` (triangles) and
    ``max_total_vertices`` (frames x vertices, i.e. the size of the returned array) bound the
    result; ``max_members`` the entries of a zip/npz (or the non-hidden files of a folder);
    ``max_total_bytes`` the uncompressed bytes read from an archive or folder (and the size of a
    glTF/GLB); ``max_frame_bytes`` one frame file (zip member, folder file, single file);
    ``max_member_ratio`` a member's uncompressed/compressed size; ``max_archive_ratio`` the
    uncompressed bytes read over the archive's size on disk.
    """

    max_frames: int = 10_000
    max_vertices: int = 1_000_000
    max_faces: int = 2_000_000
    max_total_vertices: int = 50_000_000
    max_members: int = 10_000
    max_total_bytes: int = 1 << 30
    max_frame_bytes: int = 128 << 20
    max_member_ratio: float = 200.0
    max_archive_ratio: float = 100.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"ReadLimits.{f.name} must be a positive number, got {value!r}")

    def check(self, limit: str, value, where: str, what: str) -> None:
        """Raise :class:`LimitExceeded` when ``value`` is above the field ``limit``."""
        maximum = getattr(self, limit)
        if value > maximum:
            raise LimitExceeded.of(where, what, value, limit, maximum)


def _limits(limits) -> ReadLimits:
    if limits is None:
        return ReadLimits()
    if not isinstance(limits, ReadLimits):
        raise TypeError(f"limits must be a ReadLimits, got {type(limits).__name__}")
    return limits


@dataclass(frozen=True)
class MeshSequence:
    vertices: np.ndarray  # (frames, n, 3) float32 or float64
    faces: np.ndarray  # (m, 3) int64
    names: tuple = ()  # one per frame (member / file / morph target names), or empty

    @property
    def n_frames(self) -> int:
        return self.vertices.shape[0]

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[1]

    @property
    def n_faces(self) -> int:
        return self.faces.shape[0]


def natural_key(name: str):
    """Sort key putting ``frame2`` before ``frame10`` (digit runs compare as numbers)."""
    parts = re.split(r"(\d+)", name)
    return [int(p) if i % 2 else p.casefold() for i, p in enumerate(parts)], name


def _frame_where(source: str, index: int, name: str | None) -> str:
    return f"{source}, frame {index}" + (f" ({name!r})" if name else "")


def _vertex_dtype(dtype: np.dtype) -> np.dtype:
    """float32 and float64 stay; smaller types become float32, the rest float64 (native order)."""
    dt = np.result_type(dtype, np.float32)
    return dt if dt in (np.dtype(np.float32), np.dtype(np.float64)) else np.dtype(np.float64)


# --------------------------------------------------------------------------------------------
# validation of frames and sequences


def _check_frame(vertices: np.ndarray, faces: np.ndarray, where: str, limits: ReadLimits) -> None:
    """One frame: (n, 3) finite vertices, n >= 1, and (m, 3) triangles indexing them, m >= 1."""
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise MeshSequenceError(f"{where}: no vertices (empty mesh)" if vertices.size == 0 else f"{where}: vertices have shape {vertices.shape}, expected (n, 3)")
    limits.check("max_vertices", len(vertices), where, "vertex count")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshSequenceError(f"{where}: no triangles (a point cloud or an empty mesh)" if faces.size == 0 else f"{where}: faces have shape {faces.shape}, expected (m, 3)")
    limits.check("max_faces", len(faces), where, "triangle count")
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        j = int(np.argmin(finite))
        raise MeshSequenceError(f"{where}: non-finite coordinate at vertex {j} ({vertices[j].tolist()})")
    _check_face_range(faces, len(vertices), where)


def _check_face_range(faces: np.ndarray, n: int, where: str) -> None:
    bad = ((faces < 0) | (faces >= n)).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise MeshSequenceError(f"{where}: triangle {i} {faces[i].tolist()} references a missing vertex (the mesh has {n} vertices, 0..{n - 1})")


def _check_stacked(vertices: np.ndarray, faces: np.ndarray, names, source: str) -> MeshSequence:
    """A whole (frames, n, 3) array with one faces array (npz, glTF): finite, in range, names fit."""
    frames, n = vertices.shape[:2]
    if frames == 0 or n == 0 or len(faces) == 0:
        raise MeshSequenceError(f"{source}: empty mesh sequence ({frames} frames, {n} vertices, {len(faces)} triangles)")
    if names is not None and len(names) and len(names) != frames:
        raise MeshSequenceError(f"{source}: 'names' has {len(names)} entries for {frames} frames")
    names = tuple(_text(s) for s in names) if names is not None and len(names) else ()
    for k in range(frames):
        finite = np.isfinite(vertices[k]).all(axis=1)
        if not finite.all():
            j = int(np.argmin(finite))
            where = _frame_where(source, k, names[k] if names else None)
            raise MeshSequenceError(f"{where}: non-finite coordinate at vertex {j} ({vertices[k, j].tolist()})")
    _check_face_range(faces, n, source)
    return MeshSequence(vertices, faces, names)


def _text(value) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


class _FrameStack:
    """Collects frames into one preallocated (frames, n, 3) array; all must share frame 0's topology."""

    def __init__(self, n_frames: int, source: str, limits: ReadLimits):
        self.n_frames, self.source, self.limits = n_frames, source, limits
        self.vertices = self.faces = None
        self.names: list[str] = []

    def add(self, vertices: np.ndarray, faces: np.ndarray, name: str) -> None:
        index = len(self.names)
        where = _frame_where(self.source, index, name)
        _check_frame(vertices, faces, where, self.limits)
        if index == 0:
            self._start(vertices, faces)
        else:
            self._check_topology(vertices, faces, where)
        wider = np.result_type(self.vertices.dtype, _vertex_dtype(vertices.dtype))
        if wider != self.vertices.dtype:
            self.vertices = self.vertices.astype(wider)
        self.vertices[index] = vertices
        self.names.append(name)

    def _start(self, vertices, faces) -> None:
        n = len(vertices)
        self.limits.check("max_total_vertices", self.n_frames * n, self.source, f"frames x vertices ({self.n_frames} x {n})")
        self.vertices = np.empty((self.n_frames, n, 3), dtype=_vertex_dtype(vertices.dtype))
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)

    def _check_topology(self, vertices, faces, where) -> None:
        ref = f"frame 0 ({self.names[0]!r})"
        n0, f0 = self.vertices.shape[1], self.faces
        if len(vertices) != n0:
            raise MeshSequenceError(f"{where}: {len(vertices)} vertices, but {ref} has {n0} (all frames must share one topology)")
        if len(faces) != len(f0):
            raise MeshSequenceError(f"{where}: {len(faces)} triangles, but {ref} has {len(f0)} (all frames must share one topology)")
        differ = (faces != f0).any(axis=1)
        if differ.any():
            i = int(np.argmax(differ))
            raise MeshSequenceError(f"{where}: faces differ from {ref} at triangle {i} ({faces[i].tolist()} vs {f0[i].tolist()})")

    def sequence(self) -> MeshSequence:
        return MeshSequence(self.vertices, self.faces, tuple(self.names))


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
# zip archives (frames zip and npz): checked before anything is decompressed


def _eocd_entries(path: Path) -> int | None:
    """The entry count of a zip's end-of-central-directory record (zip64 aware), or None."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        tail_len = min(size, 22 + 65535)
        fh.seek(size - tail_len)
        tail = fh.read(tail_len)
        pos = tail.rfind(b"PK\x05\x06")
        if pos < 0 or len(tail) - pos < 22:
            return None
        entries = struct.unpack_from("<H", tail, pos + 10)[0]
        if entries == 0xFFFF and pos >= 20 and tail[pos - 20:pos - 16] == b"PK\x06\x07":
            fh.seek(struct.unpack_from("<Q", tail, pos - 12)[0])
            record = fh.read(56)
            if len(record) == 56 and record[:4] == b"PK\x06\x06":
                entries = struct.unpack_from("<Q", record, 32)[0]
    return entries


@contextmanager
def _open_archive(path: Path, limits: ReadLimits, kind: str = "zip archive"):
    """Open a zip after checking its member count, member names and layout; never extracts.

    Limits: ``max_members`` (read from the end record before the central directory is parsed).
    Refused: absolute paths, ``..`` components, symlinks, encrypted or duplicate members, member
    data outside the archive or overlapping another member.
    """
    source = path.name
    entries = _eocd_entries(path)
    if entries is not None:
        limits.check("max_members", entries, source, "member count")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as exc:
        raise MeshSequenceError(f"{source}: not a readable {kind} ({exc})") from None
    with archive:
        infos = archive.infolist()
        limits.check("max_members", len(infos), source, "member count")
        _check_member_names(infos, source)
        _check_member_layout(infos, path.stat().st_size, source)
        yield archive


def _unsafe_member(info: zipfile.ZipInfo) -> str | None:
    name = info.filename.replace("\\", "/")
    if "\x00" in name:
        return "NUL byte in the name"
    if name.startswith("/") or re.match(r"[A-Za-z]:", name):
        return "absolute path"
    if ".." in name.split("/"):
        return "'..' path component"
    if info.create_system == 3 and (info.external_attr >> 16) & 0o170000 == 0o120000:
        return "symbolic link"
    if info.flag_bits & 0x1:
        return "encrypted"
    return None


def _check_member_names(infos, source: str) -> None:
    seen = set()
    for info in infos:
        reason = _unsafe_member(info) or ("duplicate member name" if info.filename in seen else None)
        if reason:
            raise MeshSequenceError(f"{source}: refused member {info.filename!r}: {reason}")
        seen.add(info.filename)


def _check_member_layout(infos, archive_size: int, source: str) -> None:
    """Each member's data must lie inside the archive and before the next member (no overlap)."""
    ordered = sorted(infos, key=lambda i: i.header_offset)
    for k, info in enumerate(ordered):
        end = info.header_offset + 30 + len(info.orig_filename) + info.compress_size
        if info.header_offset < 0 or end > archive_size:
            raise MeshSequenceError(f"{source}: refused member {info.filename!r}: its data lies outside the archive")
        if k + 1 < len(ordered) and end > ordered[k + 1].header_offset:
            raise MeshSequenceError(f"{source}: refused member {info.filename!r}: it overlaps member {ordered[k + 1].filename!r}")


def _check_sizes(infos, limits: ReadLimits, source: str, archive_size: int, per_member: str | None) -> None:
    """Sizes declared by the central directory, before decompressing anything.

    Limits: ``per_member`` (e.g. ``max_frame_bytes``) and ``max_member_ratio`` per member;
    ``max_total_bytes`` and ``max_archive_ratio`` (total / archive size) over ``infos``.
    """
    total = 0
    for info in infos:
        where = f"{source}, member {info.filename!r}"
        if per_member:
            limits.check(per_member, info.file_size, where, "uncompressed size (bytes)")
        limits.check("max_member_ratio", info.file_size / max(info.compress_size, 1), where, "compression ratio")
        total += info.file_size
    limits.check("max_total_bytes", total, source, "total uncompressed size (bytes)")
    limits.check("max_archive_ratio", total / max(archive_size, 1), source, "expansion ratio (uncompressed bytes / archive size)")


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, where: str) -> bytes:
    """Decompress one member into memory, counting: never more than its declared size (+1 byte)."""
    declared, chunks, got = info.file_size, [], 0
    try:
        with archive.open(info) as fh:
            while got <= declared:
                chunk = fh.read(min(_CHUNK, declared + 1 - got))
                if not chunk:
                    break
                chunks.append(chunk)
                got += len(chunk)
    except MemoryError:
        raise
    except Exception as exc:
        raise MeshSequenceError(f"{where}: corrupt archive member ({type(exc).__name__}: {exc})") from None
    if got != declared:
        raise MeshSequenceError(f"{where}: member decompresses to {'more than' if got > declared else 'only'} {min(got, declared)} bytes, but the archive declares {declared}")
    return b"".join(chunks)


# --------------------------------------------------------------------------------------------
# .npz


def load_npz(path, limits: ReadLimits | None = None) -> MeshSequence:
    """Read an ``.npz`` with ``vertices`` (frames, n, 3) and ``faces`` (m, 3) (``names`` optional).

    Limits: the archive checks (``max_members``, ``max_member_ratio``, ``max_total_bytes``,
    ``max_archive_ratio``), then ``max_frames``, ``max_vertices``, ``max_faces`` and
    ``max_total_vertices`` from each array's header, before its data is read.  Object arrays
    (pickles) and structured dtypes are refused.  Vertices stay float32/float64 as stored.
    """
    p, limits = Path(path), _limits(limits)
    with _open_archive(p, limits, ".npz archive") as archive:
        return _npz_from_archive(archive, p, limits)


def _npz_members(archive: zipfile.ZipFile) -> dict:
    members = {}
    for info in archive.infolist():
        if not info.is_dir():
            name = info.filename
            members[name[:-4] if name.endswith(".npy") else name] = info
    return members


def _npz_from_archive(archive: zipfile.ZipFile, path: Path, limits: ReadLimits) -> MeshSequence:
    source, members = path.name, _npz_members(archive)
    missing = [k for k in ("vertices", "faces") if k not in members]
    if missing:
        raise MeshSequenceError(f"{source}: missing array(s) {', '.join(missing)}; found {', '.join(list(members)[:10]) or 'none'}")
    wanted = [k for k in ("vertices", "faces", "names") if k in members]
    _check_sizes([members[k] for k in wanted], limits, source, path.stat().st_size, None)
    arrays = {k: _read_npy(archive, members[k], k, source, limits) for k in wanted}
    vertices = arrays["vertices"]
    vertices = vertices.astype(_vertex_dtype(vertices.dtype), copy=False)
    try:
        faces = check_faces(arrays["faces"], vertices.shape[1])
    except ValueError as exc:
        raise MeshSequenceError(f"{source}: {exc}") from None
    return _check_stacked(vertices, faces, arrays.get("names"), source)


def _read_npy(archive: zipfile.ZipFile, info: zipfile.ZipInfo, key: str, source: str, limits: ReadLimits) -> np.ndarray:
    """One ``.npy`` member: header checked against the limits, then exactly its bytes are read."""
    where = f"{source}, array {key!r}"
    try:
        with archive.open(info) as fh:
            shape, fortran, dtype = _npy_header(fh, where)
            _check_npy(key, shape, dtype, where, limits)
            nbytes = math.prod(shape) * dtype.itemsize
            if fh.tell() + nbytes != info.file_size:
                raise MeshSequenceError(f"{where}: header declares shape {shape} ({nbytes} bytes of data) but the member holds {info.file_size - fh.tell()}")
            buffer = _read_exactly(fh, nbytes, where)
    except (MeshSequenceError, MemoryError):
        raise
    except Exception as exc:
        raise MeshSequenceError(f"{where}: corrupt archive member ({type(exc).__name__}: {exc})") from None
    array = np.frombuffer(buffer, dtype=dtype)
    array = array.reshape(shape[::-1]).T if fortran else array.reshape(shape)
    return array.astype(dtype.newbyteorder("="), copy=False) if not dtype.isnative else array


def _npy_header(fh, where: str):
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(fh)
        if version == (2, 0):
            return np.lib.format.read_array_header_2_0(fh)
    except ValueError as exc:
        raise MeshSequenceError(f"{where}: not a valid .npy array ({exc})") from None
    raise MeshSequenceError(f"{where}: unsupported .npy format version {version}")


_NPY_RULES = {  # key: (ndim, last axis, allowed dtype kinds, limits on the axes)
    "vertices": (3, 3, "fiu", (("max_frames", "frame count"), ("max_vertices", "vertex count"))),
    "faces": (2, 3, "iuf", (("max_faces", "triangle count"),)),
    "names": (1, None, "US", (("max_frames", "name count"),)),
}


def _check_npy(key: str, shape: tuple, dtype: np.dtype, where: str, limits: ReadLimits) -> None:
    if dtype.hasobject:
        raise MeshSequenceError(f"{where}: an object array (pickled Python objects) is refused; store plain numeric arrays")
    ndim, last, kinds, axis_limits = _NPY_RULES[key]
    if dtype.names is not None or dtype.kind not in kinds:
        raise MeshSequenceError(f"{where}: dtype {dtype} is not allowed here")
    if len(shape) != ndim or (last is not None and shape[-1] != last):
        want = {"vertices": "(frames, n, 3)", "faces": "(m, 3)", "names": "(frames,)"}[key]
        raise MeshSequenceError(f"{where}: shape {shape}, expected {want}")
    for size, (limit, what) in zip(shape, axis_limits):
        limits.check(limit, size, where, what)
    if key == "vertices":
        limits.check("max_total_vertices", shape[0] * shape[1], where, "frames x vertices")


def _read_exactly(fh, nbytes: int, where: str) -> bytearray:
    buffer = bytearray(nbytes)
    view, pos = memoryview(buffer), 0
    while pos < nbytes:
        got = fh.readinto(view[pos:pos + _CHUNK])
        if not got:
            raise MeshSequenceError(f"{where}: truncated data ({pos} of {nbytes} bytes)")
        pos += got
    return buffer


def save_npz(path, sequence: MeshSequence) -> None:
    """Write ``vertices``, ``faces`` and ``names`` (uncompressed, no pickles)."""
    np.savez(path, vertices=sequence.vertices, faces=sequence.faces, names=np.array(sequence.names, dtype=str))


# --------------------------------------------------------------------------------------------
# frames: zip, folder, single file


def _frame_format(name: str) -> str | None:
    """'obj'/'ply'/'off' for a frame file to read; None for directories, dotfiles, __MACOSX, others."""
    parts = name.replace("\\", "/").split("/")
    if not parts[-1] or any(p.startswith(".") or p == "__MACOSX" for p in parts if p):
        return None
    suffix = parts[-1].rsplit(".", 1)[-1].lower() if "." in parts[-1] else ""
    return suffix if suffix in FRAME_FORMATS else None


def load_frames_zip(path, limits: ReadLimits | None = None) -> MeshSequence:
    """Read a ``.zip`` of OBJ/PLY/OFF frames (members in natural sort order), in memory.

    Limits: the archive checks (``max_members``, refused names, layout), ``max_frames``, and per
    frame member ``max_frame_bytes`` and ``max_member_ratio``; over them ``max_total_bytes`` and
    ``max_archive_ratio``; each decompression is counted; then per frame ``max_vertices`` and
    ``max_faces``, and ``max_total_vertices``.
    """
    p, limits = Path(path), _limits(limits)
    with _open_archive(p, limits) as archive:
        return _frames_from_archive(archive, p, limits)


def _frames_from_archive(archive: zipfile.ZipFile, path: Path, limits: ReadLimits) -> MeshSequence:
    source = path.name
    infos = [i for i in archive.infolist() if not i.is_dir() and _frame_format(i.filename)]
    if not infos:
        seen = ", ".join(repr(i.filename) for i in archive.infolist()[:5]) or "nothing"
        raise MeshSequenceError(f"{source}: no OBJ, PLY or OFF frames found (members: {seen})")
    infos.sort(key=lambda i: natural_key(i.filename))
    limits.check("max_frames", len(infos), source, "frame count")
    _check_sizes(infos, limits, source, path.stat().st_size, "max_frame_bytes")
    stack = _FrameStack(len(infos), source, limits)
    for index, info in enumerate(infos):
        where = _frame_where(source, index, info.filename)
        data = _read_member(archive, info, where)
        stack.add(*parse_frame(data, _frame_format(info.filename), where), info.filename)
    return stack.sequence()


def load_folder(path, limits: ReadLimits | None = None) -> MeshSequence:
    """Read a folder (recursively) of OBJ/PLY/OFF frames, in natural sort order of relative paths.

    Dotfiles, dot-folders and ``__MACOSX`` are ignored; symbolic links are refused.  Limits:
    ``max_members`` (non-hidden files seen), ``max_frames``, ``max_frame_bytes`` per file (also counted while
    reading), ``max_total_bytes``, then per frame ``max_vertices``, ``max_faces``, and
    ``max_total_vertices``.
    """
    root, limits = Path(path), _limits(limits)
    files = _folder_frames(root, limits)
    if not files:
        raise MeshSequenceError(f"{root.name}: no OBJ, PLY or OFF frames found in the folder")
    limits.check("max_frames", len(files), root.name, "frame count")
    sizes = [(root / rel).stat().st_size for rel in files]
    for rel, size in zip(files, sizes):
        limits.check("max_frame_bytes", size, f"{root.name}, file {rel!r}", "file size (bytes)")
    limits.check("max_total_bytes", sum(sizes), root.name, "total size (bytes)")
    stack = _FrameStack(len(files), root.name, limits)
    for index, rel in enumerate(files):
        where = _frame_where(root.name, index, rel)
        data = _read_file(root / rel, limits.max_frame_bytes, where)
        stack.add(*parse_frame(data, _frame_format(rel), where), rel)
    return stack.sequence()


def _folder_frames(root: Path, limits: ReadLimits) -> list[str]:
    """Relative posix paths of the frame files under ``root``, naturally sorted."""
    found, seen = [], 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        rel_dir = Path(dirpath).relative_to(root)
        dirnames[:] = [d for d in dirnames if not d.startswith(".") and d != "__MACOSX"]
        for name in dirnames + filenames:
            if (Path(dirpath) / name).is_symlink() and not name.startswith("."):
                raise MeshSequenceError(f"{root.name}: refused {(rel_dir / name).as_posix()!r}: symbolic link")
        seen += sum(not f.startswith(".") for f in filenames)
        limits.check("max_members", seen, root.name, "file count")
        found += [(rel_dir / f).as_posix() for f in filenames if _frame_format(f)]
    return sorted(found, key=natural_key)


def _read_file(path: Path, cap: int, where: str) -> bytes:
    """Read a regular file (not following a symlink), at most ``cap`` bytes."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as fh:
            data = fh.read(cap + 1)
    except OSError as exc:
        raise MeshSequenceError(f"{where}: cannot read ({exc.strerror or exc})") from None
    if len(data) > cap:
        raise LimitExceeded.of(where, "file size (bytes) at least", len(data), "max_frame_bytes", cap)
    return data


def load_mesh_file(path, limits: ReadLimits | None = None, fmt: str | None = None) -> MeshSequence:
    """Read one OBJ/PLY/OFF file as a one-frame sequence (``fmt`` defaults to the suffix).

    Limits: ``max_frame_bytes`` (file size), ``max_vertices``, ``max_faces``.
    """
    p, limits = Path(path), _limits(limits)
    fmt = fmt or p.suffix.lower().lstrip(".")
    if fmt not in FRAME_FORMATS:
        raise MeshSequenceError(f"{p.name}: not an OBJ, PLY or OFF file")
    where = _frame_where(p.name, 0, None)
    limits.check("max_frame_bytes", p.stat().st_size, p.name, "file size (bytes)")
    stack = _FrameStack(1, p.name, limits)
    stack.add(*parse_frame(_read_file(p, limits.max_frame_bytes, where), fmt, where), p.name)
    return stack.sequence()


# --------------------------------------------------------------------------------------------
# glTF / GLB


def load_gltf(path, limits: ReadLimits | None = None) -> MeshSequence:
    """Read a glTF/GLB morph-target mesh.  Animated (an animation drives the mesh's morph
    weights): one frame per keyframe time, base + Σ w_j(t) target_j mapped by the node transforms
    at t, names ``t=<seconds>``.  Otherwise frame 0 is the base POSITION, frame k base + target
    k-1, names ``base`` and the target names.  :func:`qcore.gltf_read.frames_from` (names ->
    "animation" / "morph_targets") says which.

    Limits: ``max_total_bytes`` (file size), ``max_frames`` (1 + targets; animated: every
    channel's keyframe count and the frame count), ``max_vertices``, ``max_faces``,
    ``max_total_vertices`` and ``max_archive_ratio`` from the accessor counts, before decoding.
    See :mod:`qcore.gltf_read` for what is supported.
    """
    from .gltf_read import read_gltf

    p, limits = Path(path), _limits(limits)
    vertices, faces, names = read_gltf(p, limits)
    return _check_stacked(vertices, faces, names, p.name)


# --------------------------------------------------------------------------------------------
# dispatch

_OBJ_KEYWORDS = {b"v", b"vt", b"vn", b"vp", b"f", b"o", b"g", b"s", b"mtllib", b"usemtl", b"l", b"p"}
_BY_SUFFIX = {".npz": "archive", ".zip": "archive", ".glb": "gltf", ".gltf": "gltf", ".obj": "obj", ".ply": "ply", ".off": "off"}


def _sniff(path: Path) -> str | None:
    """The input kind from the first bytes ('archive', 'gltf', 'ply', 'off', 'obj'), else by suffix."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "archive"
    if head[:4] == b"glTF":
        return "gltf"
    text = head.removeprefix(b"\xef\xbb\xbf").lstrip()
    if text[:4] == b"ply\n" or text[:5] == b"ply\r\n":
        return "ply"
    if text[:1] == b"{":
        return "gltf"
    first = next((line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith(b"#")), [b""])
    if first and first[0] in (b"OFF", b"COFF"):
        return "off"
    if first and first[0] in _OBJ_KEYWORDS:
        return "obj"
    return _BY_SUFFIX.get(path.suffix.lower())


def input_format(path) -> str:
    """The format of an input file from its content: 'npz', 'zip', 'glb', 'gltf', 'ply', 'off' or
    'obj' (the reader's own recognition, :func:`load_sequence`), 'unknown' if none."""
    p = Path(path)
    kind = _sniff(p)
    if kind == "archive":
        try:
            with zipfile.ZipFile(p) as archive:
                return "npz" if "vertices" in _npz_members(archive) else "zip"
        except (zipfile.BadZipFile, OSError):
            return "unknown"
    if kind == "gltf":
        with open(p, "rb") as fh:
            return "glb" if fh.read(4) == b"glTF" else "gltf"
    return kind or "unknown"


def _load_archive(path: Path, limits: ReadLimits) -> MeshSequence:
    """A zip: an npz if it holds ``vertices.npy``, otherwise a zip of frames."""
    kind = ".npz archive" if path.suffix.lower() == ".npz" else "zip archive"
    with _open_archive(path, limits, kind) as archive:
        if "vertices" in _npz_members(archive):
            return _npz_from_archive(archive, path, limits)
        return _frames_from_archive(archive, path, limits)


def load_sequence(path, limits: ReadLimits = ReadLimits()) -> MeshSequence:
    """Read any supported mesh sequence (see the module docstring), within ``limits``.

    A folder is read as frames; a file is recognised by its first bytes (zip/npz, GLB, glTF JSON,
    PLY, OFF, OBJ), else by its suffix, so an upload saved under any name works.
    """
    p, limits = Path(path), _limits(limits)
    if not p.exists():
        raise MeshSequenceError(f"{p}: no such file or folder")
    if p.is_dir():
        return load_folder(p, limits)
    if not p.is_file():
        raise MeshSequenceError(f"{p.name}: not a regular file")
    kind = _sniff(p)
    if kind is None:
        raise MeshSequenceError(f"{p.name}: unsupported input (supported: {_SUPPORTED})")
    if kind == "archive":
        return _load_archive(p, limits)
    if kind == "gltf":
        return load_gltf(p, limits)
    return load_mesh_file(p, limits, fmt=kind)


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
