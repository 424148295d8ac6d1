"""What every request passes before a route sees it (pure ASGI middleware, :class:`RequestGuard`).

In this order, each answering with the one error shape of :mod:`service.errors`:

1. **Host** (a server bound to loopback only): the ``Host`` header must name a loopback address
   or one of ``allowed_hosts``, else 400.  A web page the user visits cannot then reach the
   keyless local server through DNS rebinding (its requests carry the attacker's host name).
2. **Origin**: an unsafe request (POST, PUT, PATCH, DELETE) whose ``Origin`` is not the server's
   own (the request's ``Host``) nor one of ``allowed_origins`` (a reverse proxy's public origin,
   when the proxy rewrites ``Host``) is refused with 403, so a page on another site cannot submit
   forms to it.
3. **Authentication** of every ``/v1/`` request, before its body is read
   (:func:`service.deps.resolve_principal`, the one rule; the route's dependency reuses its
   answer): an unauthenticated client cannot make the server read or parse anything.  A client
   address with more than ``auth_failures_per_minute`` failed authentications in the last
   minute gets 429 with ``Retry-After`` instead, without its key being looked up (a key this
   process already knows to be valid passes: one noisy client behind a shared address does not
   lock out the others).
4. **Body size**: a request body, except on the routes that stream their own uploads (by path:
   ``POST /v1/datasets``, a job's ``encode`` and ``decode``), is read here up to
   ``max_json_bytes``, 413 beyond, whether the ``Content-Length`` says so up front or the stream
   shows it, and handed to the route from memory.  Every body, here and in the streaming routes,
   keeps the pace of :class:`BodyPace` (408 otherwise).
   JSON bodies are therefore small, and parsing them takes no noticeable time on the event loop.

``OPTIONS`` is answered here too (before authentication: it reveals only what the OpenAPI
document says): 204 with the methods of every route of the path.

Every early answer closes the connection, so a client refused mid-body cannot keep it open by
trickling the rest.
"""

from __future__ import annotations

import asyncio
import collections
import json
import re
import time
from urllib.parse import urlsplit

from .errors import ApiError, envelope, field
from .settings import host_name, is_loopback, origin_key

__all__ = ["RequestGuard", "BodyPace", "UNSAFE_METHODS"]

UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


async def _answer(send, status: int, detail: str, errors=None, headers=None) -> None:
    body = json.dumps(envelope(status, detail, errors)).encode()
    # the client may still be sending the body it was refused: close the connection after the answer
    # rather than drain that body (a trickle would otherwise hold the connection with no timer)
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
           (b"connection", b"close")]
    raw += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


async def _sign_in_page(send, path: str) -> None:
    """401 for a browser's page request without a valid key: the index page, which asks for the key
    and opens ``path`` again once the session holds it."""
    from .routes.viewer import sign_in_page

    body, headers = sign_in_page(path)
    raw = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers.items()]
    raw += [(b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": 401, "headers": raw})
    await send({"type": "http.response.body", "body": body})


class BodyPace:
    """The pace every request body keeps: no pause longer than ``body_timeout`` seconds, and once
    ``body_timeout`` seconds have passed, an average of at least ``min_body_rate`` bytes a second.
    A client trickling a byte now and then would otherwise hold its connection, its buffer or its
    temporary file for as long as it likes (``max_connections`` such clients: the whole server)."""

    def __init__(self, settings):
        self.timeout, self.rate = settings.body_timeout, settings.min_body_rate
        self._start, self._size = time.monotonic(), 0

    def too_slow(self, n_bytes: int) -> str | None:
        """Count ``n_bytes`` more; the reason for a 408 when the body is now behind its pace."""
        self._size += n_bytes
        elapsed = time.monotonic() - self._start
        if self.rate and elapsed > self.timeout and self._size < self.rate * elapsed:
            return (f"body: {self._size} bytes in {elapsed:.0f} s, slower than {self.rate} bytes/s "
                    "(QSHAPE_MIN_BODY_RATE)")
        return None

    def stalled(self) -> str:
        return f"body: nothing received for {self.timeout:g} s (QSHAPE_BODY_TIMEOUT)"


#: the routes that stream their own (multipart) bodies within their own limits; every other body
#: is read here within max_json_bytes, whatever its Content-Type says
_STREAMING = re.compile(r"^/v1/datasets$|^/v1/jobs/job_[0-9a-f]{24}/(encode|decode)$")


def _netloc(origin: str) -> str | None:
    """The host and port of an ``Origin`` value, lower case; None when it is not a URL."""
    try:
        return urlsplit(origin).netloc.lower()
    except ValueError:
        return None


class _FailureWindow:
    """Failed authentications per client address over the last minute (a bounded table)."""

    WINDOW = 60.0
    MAX_CLIENTS = 10_000

    def __init__(self):
        self._times: dict[str, collections.deque] = {}

    def _recent(self, client: str, now: float) -> collections.deque:
        times = self._times.get(client)
        if times is None:
            if len(self._times) >= self.MAX_CLIENTS:
                self._times.clear()  # under a flood of addresses, forget rather than grow
            times = self._times[client] = collections.deque()
        while times and times[0] <= now - self.WINDOW:
            times.popleft()
        return times

    def retry_after(self, client: str, limit: int) -> int:
        """Seconds until ``client`` may try again, 0 if it is under ``limit``."""
        now = time.monotonic()
        times = self._recent(client, now)
        return 0 if len(times) < limit else max(1, int(times[0] + self.WINDOW - now) + 1)

    def add(self, client: str) -> None:
        now = time.monotonic()
        self._recent(client, now).append(now)


class RequestGuard:
    def __init__(self, app, services):
        self.app, self.svc = app, services
        self.failures = _FailureWindow()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        settings = self.svc.settings
        headers = {}
        for key, value in scope.get("headers") or []:
            headers.setdefault(key.decode("latin-1").lower(), value.decode("latin-1"))
        host = headers.get("host", "")
        path = scope.get("path", "")
        if "://" in path and not path.startswith("/"):  # absolute-form: its authority is the host (RFC 9112 3.2.2)
            host = _netloc(path) or ""
        root = scope.get("root_path", "")
        if root and path.startswith(root):
            path = path[len(root):]
        if settings.loopback_only and not (is_loopback(host_name(host)) or host_name(host) in settings.allowed_hosts):
            return await _answer(send, 400, f"host: {host[:100]!r} is not this server's loopback address; a server "
                                            "bound to loopback answers only requests for 127.0.0.1, localhost or "
                                            "QSHAPE_ALLOWED_HOSTS", [field("host", "not a loopback host")])
        origin = headers.get("origin")
        if scope.get("method") in UNSAFE_METHODS and origin is not None and origin != "null" and \
                _netloc(origin) != host.strip().lower() and origin_key(origin) not in settings.allowed_origins:
            return await _answer(send, 403, f"origin: cross-origin {scope['method']} from {origin[:100]!r} is refused",
                                 [field("origin", "cross-origin request")])
        if origin == "null" and scope.get("method") in UNSAFE_METHODS:
            return await _answer(send, 403, "origin: requests from an opaque origin are refused",
                                 [field("origin", "opaque origin")])
        if scope.get("method") == "OPTIONS":
            return await self._options(scope, send)
        if path.startswith("/v1/"):
            from .deps import known_principal, request_authorization, resolve_principal

            client = (scope.get("client") or ("", 0))[0]
            authorization = request_authorization(headers)
            wait = self.failures.retry_after(client, settings.auth_failures_per_minute)
            if wait and known_principal(self.svc, authorization) is None:  # a known key passes
                return await _answer(send, 429, f"authorization: too many failed authentications from this address; "
                                                f"retry in {wait} s", [field("authorization", "rate limited")],
                                     {"Retry-After": str(wait)})
            try:
                principal = await resolve_principal(self.svc, authorization)
            except ApiError as exc:
                if exc.status == 401:
                    self.failures.add(client)
                    if scope.get("method") == "GET" and "text/html" in headers.get("accept", ""):
                        return await _sign_in_page(send, path)  # a person opened a viewer page
                return await _answer(send, exc.status, exc.detail, exc.errors, exc.headers)
            scope.setdefault("state", {})["principal"] = principal
        if scope.get("method") in UNSAFE_METHODS and not _STREAMING.match(path):
            receive = await self._bounded_body(headers, receive, send)
            if receive is None:
                return
        return await self.app(scope, receive, send)

    async def _options(self, scope, send) -> None:
        """``OPTIONS``: 204 with every method the path's routes take (Starlette would answer 405 with
        the methods of the first matching route only), 404 for a path no route takes."""
        from starlette.routing import Match

        routes = getattr(scope.get("app"), "routes", ())
        methods = {method for method in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")
                   if any(route.matches({**scope, "method": method})[0] == Match.FULL for route in routes)}
        if not methods:
            return await _answer(send, 404, "not found", [field("path", "no such route")])
        allow = ", ".join(sorted(methods | {"OPTIONS"}))
        await send({"type": "http.response.start", "status": 204,
                    "headers": [(b"allow", allow.encode()), (b"content-length", b"0")]})
        await send({"type": "http.response.body", "body": b""})

    async def _bounded_body(self, headers, receive, send):
        """The body read whole (at most ``max_json_bytes``) and a ``receive`` that replays it; None
        when it was too large (413 sent) or the client went away."""
        cap = self.svc.settings.max_json_bytes
        too_large = (f"body: larger than {cap} bytes (QSHAPE_MAX_JSON_BYTES); uploads go in a multipart form "
                     "to POST /v1/datasets")
        declared = headers.get("content-length", "0").strip()
        if not declared.isdigit():
            await _answer(send, 400, "content-length: not a number of bytes", [field("body", "bad content-length")])
            return None
        if int(declared) > cap:
            await _answer(send, 413, too_large, [field("body", "too large")])
            return None
        chunks, size, more, pace = [], 0, True, BodyPace(self.svc.settings)
        while more:
            try:
                message = await asyncio.wait_for(receive(), pace.timeout)
            except asyncio.TimeoutError:
                await _answer(send, 408, pace.stalled(), [field("body", "timed out")])
                return None
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > cap:
                await _answer(send, 413, too_large, [field("body", "too large")])
                return None
            slow = pace.too_slow(len(chunk))
            if slow:
                await _answer(send, 408, slow, [field("body", "too slow")])
                return None
            chunks.append(chunk)
            more = message.get("more_body", False)
        body, sent = b"".join(chunks), False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: the disconnect, when it comes

        return replay
