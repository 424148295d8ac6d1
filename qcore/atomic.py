"""Atomic file writes: a temporary file in the target's folder, fsync, then rename.

A reader sees the old file, no file, or the whole new one, never half of one.  Used by qcore's
exporters (glTF, plots) and by the worker for every artifact.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = ["atomic_file", "write_bytes_atomic", "write_json_atomic", "write_npy_atomic"]


@contextlib.contextmanager
def atomic_file(path, parents: bool = True) -> Iterator[BinaryIO]:
    """A binary file to write ``path`` through: it appears, fsynced and whole, under its name when
    the block ends, and is removed if the block raises.  For files written in pieces (a decode's
    frames, chunk by chunk) that should never sit whole in memory.  ``parents``: create the
    folders above it (else a missing folder is a FileNotFoundError)."""
    path = Path(path)
    if parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual permissions
        with os.fdopen(fd, "w+b") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_bytes_atomic(path, data: bytes, parents: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (``parents``: creating its folders); returns the path."""
    with atomic_file(path, parents) as fh:
        fh.write(data)
    return Path(path)


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once at import: os.umask is process-wide and not thread-safe


def write_json_atomic(path, obj) -> Path:
    """JSON (indented, no NaN) written atomically."""
    return write_bytes_atomic(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode())


def write_npy_atomic(path, array) -> Path:
    """A ``.npy`` file (no pickles) written atomically."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return write_bytes_atomic(path, buf.getvalue())
