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

This module is the public import path and chooses the reader; the readers live in
:mod:`qcore.io_sequence` (the type, errors, limits and frame checks), :mod:`qcore.io_frames`
(OBJ/PLY/OFF bytes), :mod:`qcore.io_archives` (zip, npz, folders) and :mod:`qcore.gltf_read`.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from .io_archives import _npz_from_archive, _npz_members, _open_archive, _frames_from_archive
from .io_archives import load_folder, load_frames_zip, load_mesh_file, load_npz, save_npz
from .io_frames import FRAME_FORMATS, encode_frame, parse_frame, save_frames_zip
from .io_sequence import LimitExceeded, MeshSequence, MeshSequenceError, ReadLimits, _check_stacked, _limits, natural_key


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


_SUPPORTED = "a .npz with 'vertices' and 'faces', a .zip or folder of OBJ/PLY/OFF frames, one OBJ/PLY/OFF file, or a glTF/GLB with morph targets (animated or not)"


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
