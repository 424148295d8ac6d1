"""The artifact store: a local folder shared by the API and every worker.

Layout under the root (paths kept in the database are relative to it)::

    tmp/                       uploads being received, datasets and job outputs being written
    datasets/<id>/sequence.npz the validated mesh sequence of a dataset
    jobs/<id>/a<attempt>/      the artifacts of the attempt that succeeded

Nothing is ever visible half-written: a dataset is written under ``tmp/`` and renamed into place;
a job writes all its artifacts into a folder under ``tmp/`` that is renamed to
``jobs/<id>/a<attempt>`` as a whole, and the job record points at it only once it has succeeded.

The same layout and guarantees have a second implementation on an S3-compatible object store
(:class:`service.store_s3.S3Store`, ``QSHAPE_STORE_URL=s3://bucket/prefix``), so that workers need
no shared folder.  Everything outside this module and that one goes through the narrow interface
of :class:`BaseStore`; :func:`open_store` picks the implementation from the settings.
"""

from __future__ import annotations

import os
import re
import secrets
import socket
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Iterator, Optional

from qcore.atomic import write_bytes_atomic

__all__ = ["BaseStore", "Store", "LocalStore", "ArtifactInfo", "MEDIA_TYPES", "open_store", "media_type"]

MEDIA_TYPES = {
    ".json": "application/json",
    ".npy": "application/octet-stream",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
    ".npz": "application/octet-stream",
    ".png": "image/png",
}


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _pid_namespace() -> int:
    """The inode of this process's pid namespace (0 where the system has none): two containers may
    share a host name, but a pid means the same process only within one namespace."""
    try:
        return os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        return 0


def _owner() -> str:
    """``host.namespace.pid`` of this process, as temporary names carry it."""
    host = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:64] or "host"
    return f"{host}.{_pid_namespace()}.{os.getpid()}"


def _abandoned(name: str) -> bool:
    """A temporary entry of a process of this host and pid namespace that is gone, or that
    carries this process's id before this process wrote anything (called at start-up only)."""
    parts = name.split("~")
    if len(parts) < 3:
        return False
    where, _, pid = parts[1].rpartition(".")
    if where != _owner().rpartition(".")[0] or not pid.isdigit():
        return False
    if int(pid) == os.getpid():
        return True
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


def media_type(name: str) -> str:
    return MEDIA_TYPES.get("." + name.rsplit(".", 1)[-1].lower(), "application/octet-stream")


@dataclass(frozen=True)
class ArtifactInfo:
    """One file of a published attempt.  ``path`` is set when it is a local file (the local store):
    it is then served as a file; otherwise :meth:`BaseStore.artifact_stream` streams it."""

    name: str
    size: int
    etag: Optional[str] = None
    last_modified: Optional[datetime] = None
    path: Optional[Path] = None


class BaseStore:
    """The narrow interface every store implements (the routes, the uploads, the worker and the
    retention sweep use nothing else).  Relative names (``datasets/<id>/sequence.npz``,
    ``jobs/<id>/a<n>``) are what the database keeps.

    ``tmp`` is a local scratch folder of this process (uploads being received, a dataset being
    written, a job's staging folder, a downloaded copy); :meth:`temp_path` and :meth:`clean_tmp`
    manage it the same way for both stores.
    """

    tmp: Path

    def describe(self) -> str:
        """Where the store is, for logs."""
        raise NotImplementedError

    def ensure(self) -> None:
        raise NotImplementedError

    def check(self) -> None:
        """Raise (OSError or the backend's error) unless the store is writable."""
        raise NotImplementedError

    # scratch ----------------------------------------------------------------------------------
    def temp_path(self, prefix: str, suffix: str = "") -> Path:
        """A fresh name in ``tmp/`` that says which process owns it (:func:`_owner`)."""
        self.tmp.mkdir(parents=True, exist_ok=True)
        return self.tmp / f"{prefix}~{_owner()}~{secrets.token_hex(8)}{suffix}"

    def clean_tmp(self, older_than: float = 24 * 3600, everything: bool = False) -> int:
        """Remove leftovers of processes that died while writing, at start-up: everything a process of
        this host and pid namespace owned that no longer runs (or that had this process's id),
        anything older than ``older_than`` seconds (other hosts and containers sharing the store,
        whose processes cannot be asked), and with ``everything`` (a process that owns the store
        alone: the embedded server) all of it."""
        if not self.tmp.exists():
            return 0
        count, limit = 0, time.time() - older_than
        for entry in self.tmp.iterdir():
            try:
                if everything or _abandoned(entry.name) or entry.lstat().st_mtime < limit:
                    _remove(entry)
                    count += 1
            except FileNotFoundError:
                pass
        return count

    # datasets ---------------------------------------------------------------------------------
    def put_dataset(self, dataset_id: str, sequence) -> str:
        """Store a validated sequence as ``datasets/<id>/sequence.npz`` (atomically); the relative name."""
        raise NotImplementedError

    @contextmanager
    def local_copy(self, relative: str) -> Iterator[Path]:
        """A local file with the content of a stored file (a dataset's ``sequence.npz``, an artifact),
        valid inside the ``with``."""
        raise NotImplementedError
        yield  # pragma: no cover

    def dataset_faces(self, relative: str):
        raise NotImplementedError

    def dataset_names(self, relative: str) -> list[str]:
        raise NotImplementedError

    def delete_dataset(self, dataset_id: str) -> None:
        raise NotImplementedError

    # job artifacts ----------------------------------------------------------------------------
    def staging_dir(self, job_id: str, attempt: int) -> Path:
        """A fresh local folder name for one attempt's artifacts (created by the writer)."""
        return self.temp_path(f"job-{job_id}-a{attempt}")

    def publish(self, staging: Path, job_id: str, attempt: int) -> str:
        """Store a complete staging folder as ``jobs/<id>/a<attempt>``; returns the relative name.
        Nothing points at it until the job record does."""
        raise NotImplementedError

    def discard(self, path) -> None:
        """Remove a staging folder (an absolute local path) or a published attempt (relative)."""
        raise NotImplementedError

    def delete_job(self, job_id: str) -> None:
        raise NotImplementedError

    def add_artifact(self, relative: str, name: str, data: bytes) -> None:
        """Add a file derived from an attempt's own artifacts (a figure drawn on request) to the
        published attempt ``relative``.  Equal inputs give equal bytes, so two processes adding
        the same file race harmlessly.  The local store never recreates an attempt's folder that
        is gone (FileNotFoundError); a file that lands as a deletion runs is the caller's to remove
        (:func:`service.figures.draw_figures` looks at the job's record after each)."""
        raise NotImplementedError

    def artifact_names(self, relative: str) -> list[str]:
        raise NotImplementedError

    def artifact_info(self, relative: str, name: str) -> Optional[ArtifactInfo]:
        """Size (and where known the ETag, the modification time, the local path) of one artifact."""
        raise NotImplementedError

    def artifact_stream(self, relative: str, name: str, start: int = 0, end: Optional[int] = None,
                        chunk: int = 256 * 1024) -> Iterator[bytes]:
        """The bytes ``start..end`` (inclusive; ``end`` None: to the end) of one artifact, in chunks."""
        raise NotImplementedError

    # leftovers --------------------------------------------------------------------------------
    def stored_groups(self) -> Iterator[tuple[str, str, str, float]]:
        """``(kind, id, relative, newest_mtime)`` of every group of stored objects, for the sweep of
        leftovers nothing points at (:func:`service.retention.sweep_unpublished`): kind ``job``
        (relative ``jobs/<id>/a<n>``), ``dataset`` (``datasets/<id>``) or ``tmp``.  The local store
        yields nothing: its temporary files are cleaned at start-up (:meth:`clean_tmp`)."""
        return iter(())

    def discard_group(self, relative: str) -> None:
        """Remove every stored object under ``relative`` (a group of :meth:`stored_groups`)."""
        raise NotImplementedError


class Store(BaseStore):
    """The local folder (shared by every process in distributed mode)."""

    def __init__(self, root):
        self.root = Path(root).absolute()
        self.tmp = self.root / "tmp"

    def describe(self) -> str:
        return str(self.root)

    def ensure(self) -> None:
        for sub in ("tmp", "datasets", "jobs"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    def check(self) -> None:
        """Raise OSError unless the store is writable."""
        self.ensure()
        probe = self.tmp / f".probe-{secrets.token_hex(4)}"
        probe.write_bytes(b"ok")
        probe.unlink()

    def path(self, relative: str) -> Path:
        p = (self.root / relative).resolve()
        if self.root.resolve() not in p.parents and p != self.root.resolve():
            raise ValueError(f"{relative!r} is outside the store")
        return p

    # ------------------------------------------------------------------ datasets
    def put_dataset(self, dataset_id: str, sequence) -> str:
        """Write a validated sequence as ``datasets/<id>/sequence.npz``; returns the relative path."""
        from qcore.io import save_npz

        tmp = self.temp_path(f"dataset-{dataset_id}", ".npz")
        try:
            save_npz(tmp, sequence)
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            final_dir = self.root / "datasets" / dataset_id
            final_dir.mkdir(parents=True, exist_ok=True)
            os.replace(tmp, final_dir / "sequence.npz")
            _fsync_dir(final_dir)
        except BaseException:
            _remove(tmp)
            raise
        return f"datasets/{dataset_id}/sequence.npz"

    @contextmanager
    def local_copy(self, relative: str) -> Iterator[Path]:
        yield self.path(relative)

    def dataset_faces(self, relative: str):
        """The faces (m, 3) of a stored dataset, read alone from its ``sequence.npz``."""
        import numpy as np

        with np.load(self.path(relative), allow_pickle=False) as data:
            return data["faces"]

    def dataset_names(self, relative: str) -> list[str]:
        """The frame names of a stored dataset (what its reader called each frame), read alone."""
        import numpy as np

        with np.load(self.path(relative), allow_pickle=False) as data:
            return [str(x) for x in data["names"]] if "names" in data.files else []

    def delete_dataset(self, dataset_id: str) -> None:
        _remove(self.root / "datasets" / dataset_id)

    # ------------------------------------------------------------------ job artifacts
    def publish(self, staging: Path, job_id: str, attempt: int) -> str:
        """Rename a complete staging folder to ``jobs/<id>/a<attempt>``; returns the relative path."""
        parent = self.root / "jobs" / job_id
        parent.mkdir(parents=True, exist_ok=True)
        final = parent / f"a{attempt}"
        if final.exists():  # left by a publish whose record update never happened
            _remove(final)
        os.rename(staging, final)
        _fsync_dir(parent)
        return f"jobs/{job_id}/a{attempt}"

    def discard(self, path) -> None:
        _remove(self.root / path if not Path(path).is_absolute() else Path(path))

    def delete_job(self, job_id: str) -> None:
        _remove(self.root / "jobs" / job_id)

    def add_artifact(self, relative: str, name: str, data: bytes) -> None:
        write_bytes_atomic(self.root / relative / name, data, parents=False)  # a folder that is gone stays gone

    def artifact_names(self, relative: str) -> list[str]:
        """Names of the files of an artifact folder (``relative`` comes from a job record)."""
        try:
            with os.scandir(self.root / relative) as entries:
                return sorted(e.name for e in entries if e.is_file() and not e.name.startswith("."))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def artifact_file(self, relative: str, name: str) -> Path | None:
        """The file ``name`` of an artifact folder, or None (names are matched against the listing)."""
        if name not in self.artifact_names(relative):
            return None
        return self.root / relative / name

    def artifact_info(self, relative: str, name: str) -> Optional[ArtifactInfo]:
        path = self.artifact_file(relative, name)
        if path is None:
            return None
        try:
            st = path.stat()
        except FileNotFoundError:
            return None
        return ArtifactInfo(name=name, size=st.st_size, path=path)

    def artifact_stream(self, relative: str, name: str, start: int = 0, end: Optional[int] = None,
                        chunk: int = 256 * 1024) -> Iterator[bytes]:
        path = self.artifact_file(relative, name)
        if path is None:
            raise FileNotFoundError(f"{relative}/{name}")
        fh = open(path, "rb")

        def chunks():
            with fh:
                fh.seek(start)
                left = None if end is None else end - start + 1
                while left is None or left > 0:
                    data = fh.read(chunk if left is None else min(chunk, left))
                    if not data:
                        return
                    if left is not None:
                        left -= len(data)
                    yield data

        return chunks()

    def discard_group(self, relative: str) -> None:
        _remove(self.path(relative))


#: the local store under its interface's name
LocalStore = Store


def open_store(settings) -> BaseStore:
    """The store the settings name: ``QSHAPE_STORE_URL=s3://...`` an object store (with a local
    scratch folder), otherwise the local folder ``QSHAPE_STORE_DIR``."""
    if settings.store_url:
        from .store_s3 import S3Store

        return S3Store(settings.store_url, scratch=settings.resolved_scratch_dir, endpoint_url=settings.s3_endpoint_url,
                       region=settings.s3_region, addressing_style=settings.s3_addressing_style)
    return Store(settings.resolved_store_dir)


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink()
    except FileNotFoundError:
        pass
