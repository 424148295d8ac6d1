"""The artifact store on an S3-compatible object store (``QSHAPE_STORE_URL=s3://bucket/prefix``).

The same layout as the local store (:mod:`service.store`), under the URL's prefix::

    <prefix>/datasets/<id>/sequence.npz   the validated mesh sequence of a dataset
    <prefix>/jobs/<id>/a<attempt>/<name>  the artifacts of one attempt
    <prefix>/tmp/.probe-...               the readiness probe's object (deleted at once)

Atomic publishing without a rename: one PUT (or a completed multipart upload) is atomic per
object, so a dataset is never seen half-written; a job's attempt uploads every artifact under its
own prefix ``jobs/<id>/a<attempt>/``, which nothing points at until the job record does, and the
worker sets that pointer (:func:`service.lifecycle.finish`) only after the last upload completed.
A failed upload deletes what it wrote; what a process killed mid-upload leaves behind (objects
no record points at) is deleted by the workers' sweep once older than ``QSHAPE_S3_ORPHAN_SECONDS``
(:func:`service.retention.sweep_unpublished`).  A bucket lifecycle rule that aborts incomplete
multipart uploads after a day frees the parts of uploads killed in the middle.

Each process keeps a local scratch folder (``QSHAPE_SCRATCH_DIR``) for uploads being received,
staging folders and downloaded copies; it shares no folder with any other process.

Credentials and region come from boto3's own chain (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_DEFAULT_REGION``, ``AWS_PROFILE``, instance
roles); ``QSHAPE_S3_ENDPOINT_URL`` names a non-AWS endpoint (MinIO, moto).
"""

from __future__ import annotations

import io
import os
import secrets
import shutil
import threading
import time
import weakref
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

from .store import ArtifactInfo, BaseStore, _remove, media_type

__all__ = ["S3Store", "parse_store_url"]

#: listings of published attempts kept (an attempt never changes once published)
_LISTING_CACHE = 1024


def parse_store_url(url: str) -> tuple[str, str]:
    """``s3://bucket/some/prefix`` -> ``("bucket", "some/prefix")``."""
    if not url.startswith("s3://"):
        raise ValueError(f"not an s3:// URL: {url!r}")
    bucket, _, prefix = url[len("s3://"):].partition("/")
    return bucket, prefix.strip("/")


class _RangeReader(io.RawIOBase):
    """A seekable, read-only file over one object, each read a ranged GET: ``numpy.load`` reads one
    member of a stored ``.npz`` (a zip) without downloading the others."""

    def __init__(self, client, bucket: str, key: str):
        super().__init__()
        self.client, self.bucket, self.key = client, bucket, key
        self.size = int(client.head_object(Bucket=bucket, Key=key)["ContentLength"])
        self.pos = 0

    def readable(self):
        return True

    def seekable(self):
        return True

    def tell(self):
        return self.pos

    def seek(self, offset, whence=io.SEEK_SET):
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.pos, io.SEEK_END: self.size}[whence]
        self.pos = max(0, base + offset)
        return self.pos

    def readinto(self, buffer):
        if self.pos >= self.size or len(buffer) == 0:
            return 0
        end = min(self.size, self.pos + len(buffer)) - 1
        body = self.client.get_object(Bucket=self.bucket, Key=self.key, Range=f"bytes={self.pos}-{end}")["Body"]
        n = 0
        view = memoryview(buffer)
        for chunk in body.iter_chunks(256 * 1024):
            view[n:n + len(chunk)] = chunk
            n += len(chunk)
        self.pos += n
        return n


class S3Store(BaseStore):
    def __init__(self, url: str, scratch, endpoint_url: Optional[str] = None, region: Optional[str] = None,
                 addressing_style: str = "auto"):
        self.url = url
        self.bucket, self.prefix = parse_store_url(url)
        self.tmp = Path(scratch).absolute()
        self.endpoint_url, self.region = endpoint_url, region
        self.addressing_style = ("path" if endpoint_url else "auto") if addressing_style == "auto" else addressing_style
        self._client = None
        self._client_pid = None
        self._lock = threading.Lock()
        self._listings: OrderedDict = OrderedDict()  # relative -> {name: ArtifactInfo}
        self._names: OrderedDict = OrderedDict()  # dataset relative -> frame names
        if hasattr(os, "register_at_fork"):  # a pool child forked while another thread held the lock
            ref = weakref.WeakMethod(self._after_fork)
            os.register_at_fork(after_in_child=lambda: ref() and ref()())

    def _after_fork(self) -> None:
        self._lock = threading.Lock()
        self._client = None

    # ------------------------------------------------------------------ plumbing
    @property
    def client(self):
        """One boto3 client per process (clients are thread-safe; a forked pool child makes its own)."""
        with self._lock:
            if self._client is None or self._client_pid != os.getpid():
                import boto3
                from botocore.config import Config

                session = boto3.session.Session()
                self._client = session.client(
                    "s3", endpoint_url=self.endpoint_url, region_name=self.region,
                    config=Config(s3={"addressing_style": self.addressing_style}, connect_timeout=5, read_timeout=60,
                                  retries={"max_attempts": 5, "mode": "standard"}, max_pool_connections=32))
                self._client_pid = os.getpid()
            return self._client

    def key(self, relative: str) -> str:
        relative = relative.strip("/")
        if not relative or any(part in ("", ".", "..") for part in relative.split("/")):
            raise ValueError(f"{relative!r} is outside the store")
        return f"{self.prefix}/{relative}" if self.prefix else relative

    def _relative(self, key: str) -> str:
        return key[len(self.prefix) + 1:] if self.prefix else key

    def _list(self, relative_prefix: str) -> Iterator[dict]:
        """Every object under ``relative_prefix`` (which ends in ``/``)."""
        paginator = self.client.get_paginator("list_objects_v2")
        for page in paginator.paginate(Bucket=self.bucket, Prefix=self.key(relative_prefix.rstrip("/")) + "/"):
            yield from page.get("Contents", [])

    def _delete_prefix(self, relative_prefix: str) -> int:
        keys = [obj["Key"] for obj in self._list(relative_prefix)]
        for i in range(0, len(keys), 1000):
            self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": [{"Key": k} for k in keys[i:i + 1000]],
                                                                   "Quiet": True})
        return len(keys)

    def _forget(self, relative_prefix: str) -> None:
        with self._lock:
            for cache in (self._listings, self._names):
                for k in [k for k in cache if k == relative_prefix or k.startswith(relative_prefix.rstrip("/") + "/")]:
                    del cache[k]

    @staticmethod
    def _remember(cache: OrderedDict, key, value, size: int = _LISTING_CACHE):
        cache[key] = value
        cache.move_to_end(key)
        while len(cache) > size:
            cache.popitem(last=False)

    # ------------------------------------------------------------------ the interface
    def describe(self) -> str:
        return self.url + (f" at {self.endpoint_url}" if self.endpoint_url else "")

    def ensure(self) -> None:
        self.tmp.mkdir(parents=True, exist_ok=True)

    def check(self) -> None:
        """A probe object written and deleted (and the scratch folder writable)."""
        self.ensure()
        probe = self.tmp / f".probe-{secrets.token_hex(4)}"
        probe.write_bytes(b"ok")
        probe.unlink()
        key = self.key(f"tmp/.probe-{secrets.token_hex(8)}")
        self.client.put_object(Bucket=self.bucket, Key=key, Body=b"ok")
        self.client.delete_object(Bucket=self.bucket, Key=key)

    # datasets
    def put_dataset(self, dataset_id: str, sequence) -> str:
        from qcore.io import save_npz

        relative = f"datasets/{dataset_id}/sequence.npz"
        tmp = self.temp_path(f"dataset-{dataset_id}", ".npz")
        try:
            save_npz(tmp, sequence)
            self._upload(tmp, relative)
        finally:
            _remove(tmp)
        return relative

    def _upload(self, path: Path, relative: str) -> None:
        """One object (a multipart upload above boto3's threshold: visible only once complete)."""
        try:
            self.client.upload_file(str(path), self.bucket, self.key(relative),
                                    ExtraArgs={"ContentType": media_type(path.name)})
        except OSError:
            raise
        except Exception as exc:  # botocore's errors as the OSError the callers answer 507 for
            raise OSError(f"object store: {exc}") from exc

    @contextmanager
    def local_copy(self, relative: str) -> Iterator[Path]:
        folder = self.temp_path("copy")
        folder.mkdir(parents=True)
        path = folder / relative.rsplit("/", 1)[-1]
        try:
            try:
                self.client.download_file(self.bucket, self.key(relative), str(path))
            except OSError:
                raise
            except Exception as exc:  # botocore's: a missing object as a missing file, the rest as OSError
                code = str(getattr(exc, "response", {}).get("Error", {}).get("Code", ""))
                if code in ("404", "NoSuchKey", "NotFound"):
                    raise FileNotFoundError(f"{self.url}: no object {relative}") from None
                raise OSError(f"object store: {exc}") from exc
            yield path
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    @contextmanager
    def _npz(self, relative: str):
        import numpy as np

        reader = io.BufferedReader(_RangeReader(self.client, self.bucket, self.key(relative)), buffer_size=1024 * 1024)
        with reader, np.load(reader, allow_pickle=False) as data:
            yield data

    def dataset_faces(self, relative: str):
        with self._npz(relative) as data:
            return data["faces"]

    def dataset_names(self, relative: str) -> list[str]:
        with self._lock:
            if relative in self._names:
                return list(self._names[relative])
        with self._npz(relative) as data:
            names = [str(x) for x in data["names"]] if "names" in data.files else []
        with self._lock:
            self._remember(self._names, relative, names)
        return list(names)

    def delete_dataset(self, dataset_id: str) -> None:
        self._delete_prefix(f"datasets/{dataset_id}/")
        self._forget(f"datasets/{dataset_id}")

    # job artifacts
    def publish(self, staging: Path, job_id: str, attempt: int) -> str:
        """Upload every file of ``staging`` under ``jobs/<id>/a<attempt>/`` (first removing what an
        earlier publish of this attempt left, whose record update never happened), then remove
        the staging folder.  A failure deletes what was uploaded."""
        relative = f"jobs/{job_id}/a{attempt}"
        self._delete_prefix(relative + "/")
        self._forget(relative)
        try:
            for path in sorted(Path(staging).iterdir()):
                if path.is_file() and not path.name.startswith("."):
                    self._upload(path, f"{relative}/{path.name}")
        except BaseException:
            try:
                self._delete_prefix(relative + "/")
            except Exception:  # the sweep deletes it later
                pass
            raise
        _remove(Path(staging))
        return relative

    def discard(self, path) -> None:
        if isinstance(path, Path) and path.is_absolute():
            _remove(path)
            return
        self.discard_group(str(path))

    def delete_job(self, job_id: str) -> None:
        self._delete_prefix(f"jobs/{job_id}/")
        self._forget(f"jobs/{job_id}")

    def _listing(self, relative: str) -> dict:
        with self._lock:
            if relative in self._listings:
                self._listings.move_to_end(relative)
                return self._listings[relative]
        listing = {}
        for obj in self._list(relative + "/"):
            name = self._relative(obj["Key"])[len(relative) + 1:]
            if name and "/" not in name and not name.startswith("."):
                listing[name] = ArtifactInfo(name=name, size=int(obj["Size"]), etag=obj.get("ETag"),
                                             last_modified=obj.get("LastModified"))
        if listing:  # a published attempt never changes: remember it (not an absent one)
            with self._lock:
                self._remember(self._listings, relative, listing)
        return listing

    def add_artifact(self, relative: str, name: str, data: bytes) -> None:
        try:
            self.client.put_object(Bucket=self.bucket, Key=self.key(f"{relative}/{name}"), Body=data,
                                   ContentType=media_type(name))
        except Exception as exc:  # botocore's errors as the OSError the callers answer 507 for
            raise OSError(f"object store: {exc}") from exc
        self._forget(relative)  # the listing this process remembered has one file more

    def artifact_names(self, relative: str) -> list[str]:
        return sorted(self._listing(relative))

    def artifact_info(self, relative: str, name: str) -> Optional[ArtifactInfo]:
        return self._listing(relative).get(name)

    def artifact_stream(self, relative: str, name: str, start: int = 0, end: Optional[int] = None,
                        chunk: int = 256 * 1024) -> Iterator[bytes]:
        """The object's body from one (ranged) GET, read in chunks as the response is sent: the
        GET is made here, so a vanished object raises before any byte is answered."""
        if name not in self._listing(relative):
            raise FileNotFoundError(f"{relative}/{name}")
        args = {"Bucket": self.bucket, "Key": self.key(f"{relative}/{name}")}
        if start or end is not None:
            args["Range"] = f"bytes={start}-{'' if end is None else end}"
        try:
            body = self.client.get_object(**args)["Body"]
        except self.client.exceptions.NoSuchKey:
            raise FileNotFoundError(f"{relative}/{name}") from None

        def chunks():
            try:
                yield from body.iter_chunks(chunk)
            finally:
                body.close()

        return chunks()

    # leftovers
    def stored_groups(self) -> Iterator[tuple[str, str, str, float]]:
        groups: dict = {}
        for top in ("jobs", "datasets", "tmp"):
            for obj in self._list(top + "/"):
                parts = self._relative(obj["Key"]).split("/")
                if top == "jobs" and len(parts) >= 4:
                    group = ("job", parts[1], "/".join(parts[:3]))
                elif top == "datasets" and len(parts) >= 3:
                    group = ("dataset", parts[1], "/".join(parts[:2]))
                elif top == "tmp":
                    group = ("tmp", parts[-1], "/".join(parts))
                else:
                    group = ("other", "", "/".join(parts))
                mtime = obj["LastModified"].timestamp() if obj.get("LastModified") else time.time()
                groups[group] = max(groups.get(group, 0.0), mtime)
        for (kind, ident, relative), mtime in groups.items():
            yield kind, ident, relative, mtime

    def discard_group(self, relative: str) -> None:
        relative = relative.strip("/")
        if relative.startswith("tmp/"):
            self.client.delete_object(Bucket=self.bucket, Key=self.key(relative))
        else:
            self._delete_prefix(relative + "/")
        self._forget(relative)
