"""The container readers of :mod:`qcore.io`: zip archives checked before anything is decompressed
(member names, layout, sizes, ratios), ``.npz`` (``vertices``, ``faces``, ``names``; no pickles),
frames in a zip or a folder in natural order, and a single OBJ/PLY/OFF file.
"""

from __future__ import annotations

import math
import os
import re
import struct
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .io_frames import FRAME_FORMATS, parse_frame
from .io_sequence import (
    LimitExceeded,
    MeshSequence,
    MeshSequenceError,
    ReadLimits,
    _check_stacked,
    _frame_where,
    _FrameStack,
    _limits,
    _vertex_dtype,
    natural_key,
)
from .mesh_checks import check_faces

_CHUNK = 1 << 20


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
    faces = check_faces(arrays["faces"], vertices.shape[1], where=source, error=MeshSequenceError)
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
