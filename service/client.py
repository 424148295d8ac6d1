"""An HTTP client for a qshape server: the library behind `qshape upload|submit|status|download|encode|decode`,
`qshape datasets|jobs|cancel|delete`.

::

    from service.client import QShapeClient

    with QShapeClient("http://127.0.0.1:8000", api_key="qsk_...") as qs:   # or QShapeClient() from the environment
        ds = qs.upload("walk.npz")
        job = qs.wait(qs.submit(ds["id"], "qpca", n_components=20)["id"])
        qs.download_all(job["id"], "out/")
        enc = qs.encode(job["id"], "new-frames.npz")     # weights, centroids (numpy), e_rms, compression_ratio
        qs.decode(job["id"], enc["weights"], enc["centroids"], out="frames.glb")
        for j in qs.jobs(state="failed"):                # every page; also dataset_id=, method=, limit=
            qs.delete_job(j["id"])                       # and qs.datasets(), qs.cancel(id), qs.delete_dataset(id)

``server`` and ``api_key`` default to the environment variables ``QSHAPE_SERVER`` (else
``http://127.0.0.1:8000``) and ``QSHAPE_API_KEY``.

Errors: every 4xx/5xx answer becomes a :class:`ClientError` whose message is the server's own
(the API answers ``{"detail": ..., "errors": [{"field", "message", "type"}]}``), with ``status``
and ``errors``; a server that cannot be reached raises a ClientError with ``status`` None.
``exit_code`` is 2 for a 4xx (the request is wrong) and 1 otherwise (unreachable, 5xx).

Retries: a request that could not be delivered (connection refused or reset, connect timeout)
and a 503 answer are retried with exponential backoff (``backoff`` x 1, 2, 4 ... seconds, at most
``max_backoff``; a 503's ``Retry-After`` is honoured within that bound), ``retries`` times.
Idempotent requests (GET, and encode/decode, which change nothing) are also retried after read
timeouts, dropped connections and 502/504 answers; a job submission or an upload is not, since
the server may already have acted on it.  Downloads stream to a temporary file that is renamed
into place, so an interrupted download leaves nothing behind; their size is checked against the
server's listing.
"""

from __future__ import annotations

import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import httpx
import numpy as np

from .states import JOB_STATES, TERMINAL_STATES

__all__ = ["QShapeClient", "ClientError", "ProgressBar", "DEFAULT_SERVER", "STATES", "FINAL_STATES"]

DEFAULT_SERVER = "http://127.0.0.1:8000"
STATES = JOB_STATES
FINAL_STATES = TERMINAL_STATES

# failures where the request never reached the server: always safe to retry
_NOT_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)
# failures after the request may have been received: retried only for idempotent requests
_MAYBE_SENT = (httpx.ReadTimeout, httpx.WriteTimeout, httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError)


class ClientError(Exception):
    """A request failed.  ``status``: the HTTP status (None when the server was unreachable or the
    problem is local, e.g. a missing file); ``errors``: the server's field errors; ``exit_code``:
    what `qshape` exits with (2 for a 4xx or a local input problem, 1 otherwise)."""

    def __init__(self, message: str, status: Optional[int] = None, errors: Optional[list] = None, *,
                 unreachable: bool = False, request: str = ""):
        super().__init__(message)
        self.message, self.status, self.errors = message, status, errors or []
        self.unreachable, self.request = unreachable, request

    @property
    def exit_code(self) -> int:
        if self.unreachable or (self.status is not None and self.status >= 500):
            return 1
        return 2


def _message(response: httpx.Response) -> str:
    """The server's message: ``detail`` of the JSON error body, else the text or the reason."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and body.get("detail"):
        detail = body["detail"]
        return detail if isinstance(detail, str) else json.dumps(detail)
    text = response.text.strip()
    if text and len(text) < 500 and "<" not in text:
        return text
    return f"HTTP {response.status_code} {response.reason_phrase}".strip()


def _reason(exc: Exception) -> str:
    text = str(exc).strip()
    if not text:
        return type(exc).__name__
    return text.split("] ", 1)[-1]  # "[Errno 111] Connection refused" -> "Connection refused"


def _close_files(args: dict) -> None:
    """Close the file objects a request's ``files`` opened (one set per attempt)."""
    for value in (args.get("files") or {}).values():
        fh = value[1] if isinstance(value, tuple) and len(value) > 1 else value
        if hasattr(fh, "close") and not isinstance(fh, (bytes, str)):
            fh.close()


def _npy_bytes(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return buf.getvalue()


def _array_source(value, name: str) -> bytes:
    """The .npy bytes of an array, or of a .npy file named by a path."""
    if isinstance(value, (str, os.PathLike)):
        path = Path(value)
        if not path.is_file():
            raise ClientError(f"{path}: no such file")
        data = path.read_bytes()
        if not data.startswith(b"\x93NUMPY"):
            raise ClientError(f"{path}: {name} must be a .npy file (numpy.save)")
        return data
    return _npy_bytes(value)


class QShapeClient:
    """Talks to ``server`` (default ``$QSHAPE_SERVER``, else http://127.0.0.1:8000) with the bearer
    ``api_key`` (default ``$QSHAPE_API_KEY``).

    ``timeout``: seconds to wait for an answer (connecting: at most 10 s); ``retries``: how many
    times a failed delivery is tried again; ``backoff``: the first wait between tries (doubling,
    at most ``max_backoff``); ``on_retry(message, delay)``: called before each wait (the CLI
    prints it).
    """

    def __init__(self, server: Optional[str] = None, api_key: Optional[str] = None, *, timeout: float = 60.0,
                 retries: int = 4, backoff: float = 0.5, max_backoff: float = 8.0,
                 on_retry: Callable[[str, float], None] | None = None, transport: Optional[httpx.BaseTransport] = None):
        server = server or os.environ.get("QSHAPE_SERVER") or DEFAULT_SERVER
        api_key = api_key if api_key is not None else os.environ.get("QSHAPE_API_KEY") or None
        if "://" not in server:
            server = "http://" + server
        self.server = server.rstrip("/")
        if retries < 0 or backoff < 0 or timeout <= 0:
            raise ValueError("retries and backoff must be >= 0 and timeout > 0")
        self.retries, self.backoff, self.max_backoff = int(retries), float(backoff), float(max_backoff)
        self.on_retry = on_retry
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        headers["User-Agent"] = "qshape-client"
        try:
            url = httpx.URL(self.server)
        except httpx.InvalidURL as exc:
            raise ClientError(f"{self.server}: not a usable server URL ({exc}); give e.g. {DEFAULT_SERVER}") from None
        if url.scheme not in ("http", "https") or not url.host:
            raise ClientError(f"{self.server}: not a usable server URL (use http:// or https:// and a host); "
                              f"give e.g. {DEFAULT_SERVER}")
        self._http = httpx.Client(base_url=url, headers=headers, transport=transport,
                                  timeout=httpx.Timeout(timeout, connect=min(10.0, timeout)))

    def close(self) -> None:
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ transport
    def _delay(self, attempt: int, retry_after: Optional[str] = None) -> float:
        delay = min(self.max_backoff, self.backoff * 2 ** attempt)
        if retry_after and retry_after.isdigit():
            delay = min(self.max_backoff, max(delay, float(retry_after)))
        return delay

    def _request(self, method: str, url: str, *, idempotent: Optional[bool] = None, stream: bool = False,
                 body: Callable[[], dict] | None = None, **kwargs) -> httpx.Response:
        """Send one request, retrying as the module docstring says; raise ClientError on failure.

        ``body()`` gives fresh keyword arguments (files, json) for each attempt, so a retried
        upload starts again from the first byte.
        """
        if idempotent is None:
            idempotent = method in ("GET", "HEAD", "OPTIONS")
        where = f"{method} {url}"
        last = ""
        for attempt in range(self.retries + 1):
            args = {**kwargs, **(body() if body is not None else {})}
            retry_after = None
            try:
                request = self._http.build_request(method, url, **args)
                response = self._http.send(request, stream=stream)
            except _NOT_SENT as exc:
                _close_files(args)
                last = f"cannot connect: {_reason(exc)}"
            except _MAYBE_SENT as exc:
                _close_files(args)
                if not idempotent:
                    raise ClientError(f"{self.server}: the connection failed during {where} ({_reason(exc)}); the server "
                                      f"may or may not have acted on it: check before sending it again",
                                      unreachable=True, request=where) from None
                last = f"the connection failed: {_reason(exc)}"
            except (httpx.UnsupportedProtocol, httpx.InvalidURL) as exc:
                _close_files(args)
                raise ClientError(f"{self.server}: not a usable server URL ({_reason(exc)}); give e.g. "
                                  f"http://127.0.0.1:8000", request=where) from None
            except httpx.TransportError as exc:  # proxies, TLS, local protocol errors: not worth retrying
                _close_files(args)
                raise ClientError(f"{self.server}: {where} failed ({type(exc).__name__}: {_reason(exc)})",
                                  unreachable=True, request=where) from None
            else:
                _close_files(args)
                status = response.status_code
                retryable = status == 503 or (idempotent and status in (502, 504))
                if retryable and attempt < self.retries:
                    retry_after = response.headers.get("retry-after")
                    last = f"HTTP {status}"
                    response.close()
                elif status >= 400:
                    if stream:
                        response.read()
                    try:
                        errors = response.json().get("errors", [])
                    except (ValueError, AttributeError):
                        errors = []
                    raise ClientError(_message(response), status, errors, request=where)
                else:
                    return response
            if attempt == self.retries:
                break
            delay = self._delay(attempt, retry_after)
            if self.on_retry is not None:
                self.on_retry(f"{self.server}: {last}; retrying in {delay:g} s (attempt {attempt + 2} of {self.retries + 1})",
                              delay)
            time.sleep(delay)
        tries = self.retries + 1
        raise ClientError(f"cannot reach {self.server} after {tries} attempt{'s' if tries > 1 else ''} ({last})",
                          unreachable=True, request=where)

    def _json(self, method: str, url: str, **kwargs):
        response = self._request(method, url, **kwargs)
        try:
            return response.json()
        except ValueError:
            raise ClientError(f"{self.server} answered {method} {url} with something that is not JSON "
                              f"(is it a qshape server?)", response.status_code) from None

    def _listing(self, url: str, params: dict, limit: Optional[int], offset: int, page_size: int) -> list:
        """The items of a paged listing (``{items, next_offset}``), page after page until ``next_offset``
        is None or ``limit`` items are in."""
        items: list = []
        while offset is not None and (limit is None or len(items) < limit):
            size = page_size if limit is None else min(page_size, limit - len(items))
            body = self._json("GET", url, params={**params, "limit": size, "offset": offset})
            items += body["items"]
            offset = body.get("next_offset")
        return items

    # ------------------------------------------------------------------ server
    def health(self) -> dict:
        return self._json("GET", "/healthz")

    # ------------------------------------------------------------------ datasets
    def upload(self, path) -> dict:
        """POST /v1/datasets with the file as multipart field ``file``; returns the dataset."""
        path = Path(path)
        if not path.is_file():
            raise ClientError(f"{path}: no such file")

        def body():
            return {"files": {"file": (path.name, path.open("rb"), "application/octet-stream")}}

        return self._json("POST", "/v1/datasets", body=body)

    def dataset(self, dataset_id: str) -> dict:
        return self._json("GET", f"/v1/datasets/{dataset_id}")

    def datasets(self, limit: Optional[int] = None, *, offset: int = 0, page_size: int = 100) -> list:
        """The caller's datasets, newest first: every page (at most ``limit``, after the first ``offset``)."""
        return self._listing("/v1/datasets", {}, limit, offset, page_size)

    def delete_dataset(self, dataset_id: str) -> None:
        self._request("DELETE", f"/v1/datasets/{dataset_id}", idempotent=True)

    # ------------------------------------------------------------------ jobs
    def submit(self, dataset_id: str, method: str, *, n_components: Optional[int] = None, energy: Optional[float] = None,
               folds: Optional[int] = None, seed: int = 0, mass=None, center: str = "centroid",
               params: Optional[dict] = None, target_error: Optional[float] = None,
               max_bytes: Optional[int] = None) -> dict:
        """POST /v1/jobs; returns the job (state ``queued``).  Give one of n_components, energy,
        target_error and max_bytes."""
        body = {"dataset_id": dataset_id, "method": method, "seed": seed, "center": center, "params": params or {}}
        for key, value in (("n_components", n_components), ("energy", energy), ("target_error", target_error),
                           ("max_bytes", max_bytes), ("folds", folds), ("mass", mass)):
            if value is not None:
                body[key] = value
        return self._json("POST", "/v1/jobs", json=body)

    def status(self, job_id: str) -> dict:
        return self._json("GET", f"/v1/jobs/{job_id}")

    def jobs(self, limit: Optional[int] = None, state=None, *, dataset_id: Optional[str] = None, method: Optional[str] = None,
             offset: int = 0, page_size: int = 100) -> list:
        """The caller's jobs, newest first: every page (at most ``limit``, after the first ``offset``).

        Filters: ``state`` (one of :data:`STATES` or a list of them), ``dataset_id``, ``method``.
        """
        params = {"state": [state] if isinstance(state, str) else state, "dataset_id": dataset_id, "method": method}
        return self._listing("/v1/jobs", {k: v for k, v in params.items() if v}, limit, offset, page_size)

    def cancel(self, job_id: str) -> dict:
        return self._json("POST", f"/v1/jobs/{job_id}/cancel")

    def delete_job(self, job_id: str) -> None:
        self._request("DELETE", f"/v1/jobs/{job_id}", idempotent=True)

    def wait(self, job_id: str, *, interval: float = 0.5, timeout: Optional[float] = None,
             on_progress: Callable[[dict], None] | None = None) -> dict:
        """Poll until the job is succeeded, failed or cancelled; ``on_progress(job)`` after each poll.

        The interval grows gently (x1.25 per poll, at most 2 s) for long jobs.  ``timeout``:
        ClientError if the job is still active after that many seconds.
        """
        start = time.monotonic()
        delay = interval
        while True:
            job = self.status(job_id)
            if on_progress is not None:
                on_progress(job)
            if job["state"] in FINAL_STATES:
                return job
            if timeout is not None and time.monotonic() - start > timeout:
                raise ClientError(f"job {job_id} is still {job['state']} after {timeout:g} s", unreachable=True)
            time.sleep(delay)
            delay = min(max(interval, 2.0), delay * 1.25)

    # ------------------------------------------------------------------ artifacts
    def artifacts(self, job_id: str) -> list:
        """The job's artifacts: ``[{name, size_bytes, media_type, url}]`` (409 until it succeeded)."""
        return self._json("GET", f"/v1/jobs/{job_id}/artifacts")["items"]

    def download(self, job_id: str, name: str, out, *, size: Optional[int] = None) -> Path:
        """GET /v1/jobs/{id}/artifacts/{name} into ``out`` (a file, or an existing folder to put ``name`` in).

        Streams to ``.NAME.part`` beside the target and renames it when complete (and, when
        ``size`` is given, of that size); a dropped connection starts the download again.
        """
        out = Path(out)
        target = out / name if out.is_dir() else out
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.part")
        for attempt in range(self.retries + 1):
            response = self._request("GET", f"/v1/jobs/{job_id}/artifacts/{name}", stream=True)
            try:
                written = 0
                with tmp.open("wb") as fh:
                    for chunk in response.iter_bytes(1 << 20):
                        fh.write(chunk)
                        written += len(chunk)
                if size is not None and written != size:
                    raise httpx.ReadError(f"got {written} of {size} bytes")
                os.replace(tmp, target)
                return target
            except (httpx.ReadError, httpx.ReadTimeout, httpx.RemoteProtocolError) as exc:
                if attempt == self.retries:
                    raise ClientError(f"downloading {name} of job {job_id} failed after {attempt + 1} attempts "
                                      f"({_reason(exc)})", unreachable=True) from None
                delay = self._delay(attempt)
                if self.on_retry is not None:
                    self.on_retry(f"{self.server}: the download of {name} broke off ({_reason(exc)}); retrying in "
                                  f"{delay:g} s", delay)
                time.sleep(delay)
            finally:
                response.close()
                if tmp.exists():
                    tmp.unlink()
        raise AssertionError("unreachable")

    def download_all(self, job_id: str, folder, names: Optional[list] = None) -> list[Path]:
        """Download the job's artifacts (all, or ``names``) into ``folder``; returns the paths."""
        folder = Path(folder)
        listing = {a["name"]: a for a in self.artifacts(job_id)}
        wanted = list(listing) if not names else list(names)
        unknown = [n for n in wanted if n not in listing]
        if unknown:
            raise ClientError(f"job {job_id} has no artifact {', '.join(map(repr, unknown))}; available: "
                              f"{', '.join(listing)}", 404)
        folder.mkdir(parents=True, exist_ok=True)
        return [self.download(job_id, n, folder / n, size=listing[n]["size_bytes"]) for n in wanted]

    # ------------------------------------------------------------------ runtime compression
    def encode(self, job_id: str, frames, faces=None) -> dict:
        """POST /v1/jobs/{id}/encode: frames of the job's mesh -> their weights in the job's shape space.

        ``frames``: a mesh-sequence file (any dataset format), or a ``(frames, n, 3)`` array with
        its ``faces``.  Returns the server's answer with ``weights`` (``(frames, K)`` or
        ``(frames, K, 4)``) and ``centroids`` (pca/qpca, ``(frames, 3)``, else None) as numpy
        arrays, and ``e_rms`` (per frame), ``e_rms_all``, ``compression_ratio``, ``compression``.
        """
        if isinstance(frames, (str, os.PathLike)):
            path = Path(frames)
            if not path.is_file():
                raise ClientError(f"{path}: no such file")

            def body():
                return {"files": {"file": (path.name, path.open("rb"), "application/octet-stream")}}
        else:
            if faces is None:
                raise ClientError("encode: give the faces (m, 3) with a frames array")
            buf = io.BytesIO()
            np.savez(buf, vertices=np.asarray(frames), faces=np.asarray(faces))
            data = buf.getvalue()

            def body():
                return {"files": {"file": ("frames.npz", data, "application/octet-stream")}}

        out = self._json("POST", f"/v1/jobs/{job_id}/encode", body=body, idempotent=True)
        out["weights"] = np.asarray(out["weights"], dtype=np.float64)
        if out.get("centroids") is not None:
            out["centroids"] = np.asarray(out["centroids"], dtype=np.float64)
        return out

    def decode(self, job_id: str, weights, centroids=None, *, format: Optional[str] = None, out=None,
               fps: Optional[float] = None) -> dict:
        """POST /v1/jobs/{id}/decode: weights (an array, or a ``.npy`` path) -> frames of the job's mesh.

        ``format``: ``npz`` (``vertices`` float32 (frames, n, 3) and ``faces``) or ``glb`` (the
        shape space as morph targets animated by the weights); default: ``out``'s suffix, else
        npz.  ``out``: a file to write (atomically); without it the bytes are returned.  Returns
        ``{format, n_frames, compression_ratio, raw_bytes, compressed_bytes, path | content}``.
        """
        if format is None:
            suffix = Path(out).suffix.lower().lstrip(".") if out is not None else ""
            format = suffix if suffix in ("npz", "glb") else "npz"
        if format not in ("npz", "glb"):
            raise ClientError(f"format must be npz or glb, got {format!r}")
        parts = {"weights": ("weights.npy", _array_source(weights, "weights"), "application/octet-stream")}
        if centroids is not None:
            parts["centroids"] = ("centroids.npy", _array_source(centroids, "centroids"), "application/octet-stream")
        params = {"format": format, **({"fps": fps} if fps is not None else {})}
        response = self._request("POST", f"/v1/jobs/{job_id}/decode", params=params, idempotent=True,
                                 body=lambda: {"files": dict(parts)})
        h = response.headers
        info = {"format": format, "n_frames": int(h.get("x-qshape-frames", 0)),
                "compression_ratio": float(h["x-qshape-compression-ratio"]) if "x-qshape-compression-ratio" in h else None,
                "raw_bytes": int(h.get("x-qshape-raw-bytes", 0)), "compressed_bytes": int(h.get("x-qshape-compressed-bytes", 0))}
        if out is None:
            info["content"] = response.content
        else:
            from qcore.atomic import write_bytes_atomic

            info["path"] = write_bytes_atomic(out, response.content)
        return info


class ProgressBar:
    """A progress line on a stream (default stderr) following a job's state, stage and iteration.

    On a terminal the line is redrawn in place; elsewhere (logs, pipes) a line is written each
    time the state, stage, iteration or whole percent changes.  ``iteration`` is the optimizer's
    outer iteration during ``optimize`` and the cross-validation fold during ``evaluation``.
    """

    _ITERATION = {"optimize": "iteration", "evaluation": "fold"}

    def __init__(self, stream=None, width: int = 30):
        self.stream = stream or sys.stderr
        self.width = width
        self._last_key = None
        self._shown = 0
        self._start = time.monotonic()
        try:
            self._tty = self.stream.isatty()
        except (AttributeError, ValueError):
            self._tty = False

    def __call__(self, job: dict) -> None:
        p = job.get("progress") or {}
        state = job.get("state", "?")
        fraction = 1.0 if state == "succeeded" else min(max(float(p.get("fraction") or 0.0), 0.0), 1.0)
        stage = p.get("stage") or state
        iteration = p.get("iteration")
        key = (state, stage, iteration, int(100 * fraction))
        if key == self._last_key:
            if self._tty:
                self._draw(job, state, stage, iteration, fraction)  # keep the clock ticking
            return
        self._last_key = key
        self._draw(job, state, stage, iteration, fraction)

    def _draw(self, job, state, stage, iteration, fraction) -> None:
        filled = int(round(fraction * self.width))
        line = f"[{'#' * filled}{'.' * (self.width - filled)}] {100 * fraction:5.1f}% {state:<9} {stage}"
        if iteration is not None and state == "running":
            line += f" ({self._ITERATION.get(stage, 'step')} {iteration})"
        line += f"  {time.monotonic() - self._start:5.1f}s"
        final = state in FINAL_STATES
        if self._tty:
            self.stream.write("\r" + line.ljust(self._shown) + ("\n" if final else ""))
            self._shown = 0 if final else len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
