"""Receiving a mesh-sequence upload: stream it to disk, count and hash it, then read and validate it.

The multipart body is parsed as it arrives (python-multipart's streaming parser); the part named
``file`` is written in chunks to a temporary file in the store, hashed on the way, and the upload
is refused with 413 as soon as it passes the limit (or at once, when Content-Length already says
so).  The file is then read by :func:`qcore.io.load_sequence` with the configured
:class:`~qcore.io.ReadLimits` in a worker thread, never on the event loop.  Whatever fails, the
temporary file is removed: nothing is kept.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from fastapi import Request
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from qcore.io import LimitExceeded, MeshSequenceError, load_sequence

from .errors import ApiError, field
from .guard import BodyPace
from .store import BaseStore as Store

__all__ = ["Upload", "receive_upload", "read_sequence", "receive_parts", "UPLOAD_OPENAPI", "multipart_openapi"]

log = logging.getLogger("qshape.api")

_FLUSH_BYTES = 1 << 20
_MAX_FIELD_BYTES = 4096
_OVERHEAD_BYTES = 64 * 1024  # multipart headers and small fields around the file

def multipart_openapi(required: list[str], **parts: str) -> dict:
    """The ``openapi_extra`` of a route that reads its multipart body itself: one binary part per
    keyword (its description as the value), the ``required`` ones listed."""
    properties = {name: {"type": "string", "format": "binary", "description": text} for name, text in parts.items()}
    schema = {"type": "object", "required": required, "properties": properties}
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": schema}}}}


UPLOAD_OPENAPI = multipart_openapi(
    ["file"],
    file="a mesh sequence: .npz with vertices (frames, n, 3) and faces (m, 3); a .zip of "
    "OBJ/PLY/OFF frames (natural sort order); a .glb/.gltf with morph targets",
)


@dataclass
class Upload:
    path: Path
    filename: str
    suffix: str
    size: int
    sha256: str

    def remove(self) -> None:
        shutil.rmtree(self.path.parent, ignore_errors=True)


def _safe_filename(raw: str) -> str:
    name = raw.replace("\\", "/").rsplit("/", 1)[-1].strip()
    name = re.sub(r"[^A-Za-z0-9._ -]", "_", name)[:200]
    return "" if name.strip(". ") == "" else name


async def body_chunks(request: Request, limit: int):
    """The body's chunks at the pace of :class:`service.guard.BodyPace` (408 when a client stalls
    or trickles: a slow upload must not hold its connection and its temporary file), and at most
    ``limit`` bytes in all (413 beyond: a chunked body has no Content-Length to refuse up front,
    and what the parser skips, a preamble or part headers, must not stream without end)."""
    pace = BodyPace(request.app.state.services.settings)
    stream = request.stream().__aiter__()
    size = 0
    while True:
        try:
            chunk = await asyncio.wait_for(stream.__anext__(), pace.timeout)
        except StopAsyncIteration:
            return
        except asyncio.TimeoutError:
            raise ApiError(408, pace.stalled(), [field("body", "timed out", "timeout")],
                           headers={"Connection": "close"}) from None
        slow = pace.too_slow(len(chunk))
        if slow:
            raise ApiError(408, slow, [field("body", "too slow", "timeout")], headers={"Connection": "close"})
        size += len(chunk)
        if size > limit:
            raise _too_large(limit, "body")
        yield chunk


def _too_large(limit: int, name: str = "file") -> ApiError:
    return ApiError(413, f"{name}: the upload is larger than the limit of {limit} bytes", [field(name, f"larger than {limit} bytes", "too_large")])


class _PartHeaders:
    """The header callbacks of the streaming multipart parser, shared by both receivers."""

    def __init__(self):
        self.headers: dict[bytes, bytes] = {}
        self._hname, self._hvalue = b"", b""
        self.part = None
        self.ended = False

    def on_end(self):
        """The closing boundary was read: the body is whole."""
        self.ended = True

    def check_ended(self) -> None:
        """400 for a body cut before its closing boundary (a truncated upload is not stored)."""
        if not self.ended:
            raise ApiError(400, "body: the multipart body ends before its closing boundary (truncated?)",
                           [field("body", "no closing boundary", "truncated")])

    def on_part_begin(self):
        self.headers, self.part = {}, None

    def on_header_field(self, data, start, end):
        self._hname += data[start:end]

    def on_header_value(self, data, start, end):
        self._hvalue += data[start:end]

    def on_header_end(self):
        self.headers[self._hname.strip().lower()] = self._hvalue.strip()
        self._hname, self._hvalue = b"", b""

    def disposition(self, key: bytes = b"name") -> str:
        """A parameter (``name``, ``filename``) of the current part's Content-Disposition header."""
        _, options = parse_options_header(self.headers.get(b"content-disposition", b""))
        return options.get(key, b"").decode("utf-8", "replace")


class _Receiver(_PartHeaders):
    """Callbacks of the streaming multipart parser: the ``file`` part goes to disk, nothing else is kept."""

    def __init__(self, store: Store, limit: int):
        super().__init__()
        self.store, self.limit = store, limit
        self.part = None  # "file", "other" or None
        self.file_seen = False
        self.fh = None
        self.path: Path | None = None
        self.filename = ""
        self.size = 0
        self.sha = hashlib.sha256()
        self.pending: list[bytes] = []
        self.pending_bytes = 0
        self.other_bytes = 0
        self.error: ApiError | None = None

    # parser callbacks (synchronous, cheap: data is only queued here)
    def on_headers_finished(self):
        name = self.disposition()
        if name != "file":
            if self.disposition(b"filename"):  # a file under another name: say what is missing, now
                message = f"field required: the file came in a part named {name[:40]!r}; name that part 'file'"
                raise _Stop(ApiError(422, f"file: {message}", [field("file", message, "missing")]))
            self.part = "other"
            return
        if self.file_seen:
            raise _Stop(ApiError(422, "file: send exactly one file", [field("file", "send exactly one file part named 'file'")]))
        self.file_seen, self.part = True, "file"
        # the reader recognises formats by content, so a missing name is fine
        self.filename = _safe_filename(self.disposition(b"filename")) or "upload"
        folder = self.store.temp_path("upload")  # the file keeps its name, so readers' messages name it
        folder.mkdir(parents=True)
        self.path = folder / self.filename
        self.fh = open(self.path, "wb")

    def on_part_data(self, data, start, end):
        n = end - start
        if self.part == "file":
            self.size += n
            if self.size > self.limit:
                raise _Stop(_too_large(self.limit))
            self.pending.append(data[start:end])
            self.pending_bytes += n
        else:
            self.other_bytes += n
            if self.other_bytes > _MAX_FIELD_BYTES:
                raise _Stop(ApiError(422, "body: form fields other than 'file' are too large",
                                     [field("body", f"fields other than 'file' over {_MAX_FIELD_BYTES} bytes", "too_large")]))

    def on_part_end(self):
        self.part = None

    # disk work, off the event loop
    def flush(self):
        if not self.pending:
            return
        chunk = b"".join(self.pending)
        self.pending, self.pending_bytes = [], 0
        self.sha.update(chunk)
        self.fh.write(chunk)

    def close(self):
        if self.fh is not None:
            self.fh.close()
            self.fh = None

    def discard(self):
        self.close()
        if self.path is not None:
            shutil.rmtree(self.path.parent, ignore_errors=True)


class _Stop(Exception):
    def __init__(self, error: ApiError):
        super().__init__(error.detail)
        self.error = error


@contextlib.contextmanager
def _multipart_errors():
    """The streaming parser's failures as the API's answers: the receiver's own 4xx, 400 otherwise."""
    try:
        yield
    except _Stop as stop:
        raise stop.error from None
    except FormParserError as exc:
        raise ApiError(400, f"body: malformed multipart data ({exc})", [field("body", str(exc), "malformed")]) from None
    except ClientDisconnect:
        raise ApiError(400, "body: the client disconnected during the upload",
                       [field("body", "client disconnected", "disconnected")]) from None


async def receive_upload(request: Request, store: Store, limit: int) -> Upload:
    """Stream the multipart ``file`` field of ``request`` to a temporary file (413 past ``limit``)."""
    ctype = request.headers.get("content-type", "")
    kind, params = parse_options_header(ctype)
    if kind != b"multipart/form-data" or b"boundary" not in params:
        raise ApiError(415, "body: send multipart/form-data with the mesh sequence in the field 'file'",
                       [field("body", "expected multipart/form-data", "unsupported_media_type")])
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit + _OVERHEAD_BYTES:
        raise _too_large(limit)

    rx = _Receiver(store, limit)
    callbacks = {name: getattr(rx, name) for name in (
        "on_part_begin", "on_header_field", "on_header_value", "on_header_end", "on_headers_finished", "on_part_data", "on_part_end", "on_end")}
    parser = MultipartParser(params[b"boundary"], callbacks)
    try:
        try:
            with _multipart_errors():
                async for chunk in body_chunks(request, limit + _OVERHEAD_BYTES):
                    parser.write(chunk)
                    if rx.pending_bytes >= _FLUSH_BYTES:
                        await run_in_threadpool(rx.flush)
                parser.finalize()
                rx.check_ended()
                await run_in_threadpool(rx.flush)
        except OSError as exc:
            log.error("upload: the store could not write", exc_info=True)
            raise ApiError(507, f"the store could not write the upload ({exc.strerror or exc})") from None
        if not rx.file_seen:
            raise ApiError(422, "file: field required (a multipart part named 'file')", [field("file", "field required", "missing")])
        rx.close()
        return Upload(rx.path, rx.filename, Path(rx.filename).suffix.lower(), rx.size, rx.sha.hexdigest())
    except BaseException:
        rx.discard()
        raise


def _describe(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__


async def read_sequence(upload: Upload, limits, run=None):
    """Read and validate an upload in a thread (``run(fn)``, default the threadpool): 413 for a
    limit, 422 for anything unreadable (:func:`load_upload`)."""
    return await (run or run_in_threadpool)(load_upload, upload, limits)


def load_upload(upload: Upload, limits):
    """Read and validate an upload (blocking): 413 for a limit, 422 for anything unreadable."""
    try:
        return load_sequence(upload.path, limits)
    except LimitExceeded as exc:
        raise ApiError(413, f"file: {_describe(exc)}", [field("file", _describe(exc), "limit_exceeded")]) from None
    except MeshSequenceError as exc:
        raise ApiError(422, f"file: {_describe(exc)}", [field("file", _describe(exc), "invalid_mesh_sequence")]) from None
    except MemoryError:
        raise ApiError(413, "file: too large to read into memory", [field("file", "too large to read", "limit_exceeded")]) from None
    except Exception as exc:  # third-party readers raise anything on garbage; it is still the input's fault
        log.warning("reader failed on %s", upload.filename, exc_info=True)
        msg = f"{upload.filename}: could not be read as a mesh sequence ({type(exc).__name__}: {_describe(exc)})"
        raise ApiError(422, f"file: {msg}", [field("file", msg, "invalid_mesh_sequence")]) from None


# ------------------------------------------------------------------------------------------------
# small multipart bodies kept in memory (the arrays of /decode)
# ------------------------------------------------------------------------------------------------


class _PartsReceiver(_PartHeaders):
    """Callbacks of the streaming parser: the allowed parts go to memory, within ``limit`` bytes in all."""

    def __init__(self, allowed: tuple, limit: int):
        super().__init__()
        self.allowed, self.limit = allowed, limit
        self.parts: dict[str, list[bytes]] = {}
        self.total = 0

    def on_headers_finished(self):
        name = self.disposition()
        if name not in self.allowed:
            shown = name[:40] or "(a part without a name)"
            raise _Stop(ApiError(422, f"{shown}: unknown field; send {' and '.join(repr(a) for a in self.allowed)}",
                                 [field(shown, f"unknown field; allowed: {', '.join(self.allowed)}", "extra_forbidden")]))
        if name in self.parts:
            raise _Stop(ApiError(422, f"{name}: sent more than once", [field(name, "send it once")]))
        self.part = name
        self.parts[name] = []

    def on_part_data(self, data, start, end):
        self.total += end - start
        if self.total > self.limit:
            raise _Stop(_too_large(self.limit, "body"))
        self.parts[self.part].append(data[start:end])

    def on_part_end(self):
        self.part = None


async def receive_parts(request: Request, allowed: tuple, required: tuple, limit: int) -> dict[str, bytes]:
    """The parts ``allowed`` of a multipart body, in memory (413 past ``limit`` bytes; 422 for
    unknown, repeated or missing ``required`` parts; 415 for another content type)."""
    kind, params = parse_options_header(request.headers.get("content-type", ""))
    if kind != b"multipart/form-data" or b"boundary" not in params:
        raise ApiError(415, f"body: send multipart/form-data with the fields {', '.join(allowed)}",
                       [field("body", "expected multipart/form-data", "unsupported_media_type")])
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit + _OVERHEAD_BYTES:
        raise _too_large(limit, "body")
    rx = _PartsReceiver(allowed, limit)
    callbacks = {name: getattr(rx, name) for name in (
        "on_part_begin", "on_header_field", "on_header_value", "on_header_end", "on_headers_finished", "on_part_data", "on_part_end", "on_end")}
    parser = MultipartParser(params[b"boundary"], callbacks)
    with _multipart_errors():
        async for chunk in body_chunks(request, limit + _OVERHEAD_BYTES):
            parser.write(chunk)
        parser.finalize()
    rx.check_ended()
    missing = [name for name in required if name not in rx.parts]
    if missing:
        raise ApiError.fields([field(name, "field required (a multipart part of that name)", "missing") for name in missing])
    return {name: b"".join(chunks) for name, chunks in rx.parts.items()}
