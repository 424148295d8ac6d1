"""Reading mesh sequences (DESIGN.md: ``vertices`` (frames, n, 3), ``faces`` (m, 3)).

Supported now: ``.npz`` archives with ``vertices`` and ``faces`` arrays (as in
``shared/datasets``).  Every reader validates what it returns, so callers get one error type
(:class:`MeshSequenceError`, a ValueError) that says what is wrong and where.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .preprocessing import check_faces, check_vertices

__all__ = ["MeshSequence", "MeshSequenceError", "load_sequence", "load_npz", "save_npz"]


class MeshSequenceError(ValueError):
    """An input mesh sequence is unreadable or inconsistent; the message says where."""


@dataclass(frozen=True)
class MeshSequence:
    vertices: np.ndarray  # (frames, n, 3)
    faces: np.ndarray  # (m, 3) int64
    names: tuple = ()

    @property
    def n_frames(self) -> int:
        return self.vertices.shape[0]

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[1]

    @property
    def n_faces(self) -> int:
        return self.faces.shape[0]


def _validated(vertices, faces, names=()) -> MeshSequence:
    try:
        v = check_vertices(vertices)
        f = check_faces(faces, v.shape[1])
    except ValueError as exc:
        raise MeshSequenceError(str(exc)) from None
    return MeshSequence(v, f, tuple(str(n) for n in names))


def load_npz(path) -> MeshSequence:
    """Read an ``.npz`` with ``vertices`` (frames, n, 3) and ``faces`` (m, 3) (``names`` optional)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("vertices", "faces") if k not in data.files]
            if missing:
                raise MeshSequenceError(f"{Path(path).name}: missing array(s) {', '.join(missing)}; found {', '.join(data.files) or 'none'}")
            names = data["names"] if "names" in data.files else ()
            return _validated(data["vertices"], data["faces"], names)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise MeshSequenceError(f"{Path(path).name}: not a readable .npz archive ({exc})") from None


def save_npz(path, sequence: MeshSequence) -> None:
    np.savez(path, vertices=sequence.vertices, faces=sequence.faces, names=np.array(sequence.names, dtype=str))


def load_sequence(path) -> MeshSequence:
    """Read any supported mesh sequence, chosen by the file name."""
    p = Path(path)
    if not p.exists():
        raise MeshSequenceError(f"{p}: no such file or folder")
    if p.suffix.lower() == ".npz":
        return load_npz(p)
    raise MeshSequenceError(f"{p.name}: unsupported input (supported: .npz with 'vertices' and 'faces')")
