"""The mesh sequence type of :mod:`qcore.io` and what every reader shares: :class:`MeshSequence`
(``vertices`` (frames, n, 3), ``faces`` (m, 3), ``names``), the errors :class:`MeshSequenceError`
and :class:`LimitExceeded`, the size bounds :class:`ReadLimits`, the validation of frames and
stacked sequences, and the stack that gathers frames sharing one topology.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, fields

import numpy as np

from .mesh_checks import check_face_range, first_non_finite, non_finite_message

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
    bad = first_non_finite(vertices)
    if bad is not None:
        raise MeshSequenceError(f"{where}: {non_finite_message(bad)} ({vertices[bad].tolist()})")
    check_face_range(faces, len(vertices), where=where, error=MeshSequenceError)


def _check_stacked(vertices: np.ndarray, faces: np.ndarray, names, source: str) -> MeshSequence:
    """A whole (frames, n, 3) array with one faces array (npz, glTF): finite, in range, names fit."""
    frames, n = vertices.shape[:2]
    if frames == 0 or n == 0 or len(faces) == 0:
        raise MeshSequenceError(f"{source}: empty mesh sequence ({frames} frames, {n} vertices, {len(faces)} triangles)")
    if names is not None and len(names) and len(names) != frames:
        raise MeshSequenceError(f"{source}: 'names' has {len(names)} entries for {frames} frames")
    names = tuple(_text(s) for s in names) if names is not None and len(names) else ()
    bad = first_non_finite(vertices)
    if bad is not None:
        k, j = bad
        where = _frame_where(source, k, names[k] if names else None)
        raise MeshSequenceError(f"{where}: {non_finite_message((j,))} ({vertices[k, j].tolist()})")
    check_face_range(faces, n, where=source, error=MeshSequenceError)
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
