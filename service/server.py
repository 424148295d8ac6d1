"""The HTTP server of ``qshape serve``: uvicorn with bounds on what a connection may hold.

* Headers: the pure-Python h11 parser (httptools, uvicorn's default when installed, takes
  headers of any size) with at most ``max_header_bytes`` of request line and headers, whether
  they trickle in or arrive in one read (:class:`BoundedConnection`); beyond it the request is
  answered 400 and the connection closed.
* Framing: a request with both ``Content-Length`` and ``Transfer-Encoding`` is answered 400 and
  the connection closed (RFC 9112 6.1: the sign of a request-smuggling attempt).
* Slow headers: a request's line and headers must arrive within ``header_timeout`` seconds of
  the connection opening (or of the previous response), however slowly the bytes trickle in,
  else the connection is closed (:class:`BoundedH11Protocol`).  uvicorn's own keep-alive timer
  restarts with every byte, so it does not stop a client that sends one byte at a time.
* Connections: at most ``max_connections`` at once (uvicorn's ``limit_concurrency``: 503 beyond).
"""

from __future__ import annotations

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["BoundedConnection", "BoundedH11Protocol", "serve"]


class BoundedConnection(h11.Connection):
    """h11's connection with two more refusals, raised as h11's own protocol errors (which uvicorn
    answers 400, closing the connection): a request line and headers larger than
    ``max_incomplete_event_size`` (h11 bounds only those still incomplete, so a larger head that
    arrives in one read would pass), and a request framed by both Content-Length and
    Transfer-Encoding."""

    def __init__(self, our_role, max_incomplete_event_size: int):
        super().__init__(our_role, max_incomplete_event_size=max_incomplete_event_size)
        self.max_head_bytes = max_incomplete_event_size

    def next_event(self):
        event = super().next_event()
        if isinstance(event, h11.Request):
            names = [name for name, _ in event.headers]
            size = len(event.method) + len(event.target) + 12 + sum(len(n) + len(v) + 4 for n, v in event.headers)
            if size > self.max_head_bytes:
                raise h11.RemoteProtocolError("request line and headers are too large", error_status_hint=431)
            if b"content-length" in names and b"transfer-encoding" in names:
                raise h11.RemoteProtocolError("both Content-Length and Transfer-Encoding", error_status_hint=400)
        return event


class BoundedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a :class:`BoundedConnection` and a deadline for each request's
    line and headers."""

    header_timeout = 10.0  # set from the settings by :func:`serve`

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.conn = BoundedConnection(h11.SERVER, self.config.h11_max_incomplete_event_size)

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._arm_header_deadline()

    def _arm_header_deadline(self) -> None:
        self._cancel_header_deadline()
        self._header_deadline = self.loop.call_later(self.header_timeout, self._headers_too_slow)

    def _cancel_header_deadline(self) -> None:
        handle = getattr(self, "_header_deadline", None)
        if handle is not None:
            handle.cancel()
        self._header_deadline = None

    def _headers_too_slow(self) -> None:
        self._header_deadline = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():  # still no whole request
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:  # the request line and headers are in
            self._cancel_header_deadline()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_header_deadline()  # the next request on this connection has as long

    def connection_lost(self, exc) -> None:
        self._cancel_header_deadline()
        super().connection_lost(exc)


def serve(app, settings) -> None:
    """Run ``app`` with uvicorn on the settings' host and port, within the bounds above."""
    import uvicorn

    protocol = type("Protocol", (BoundedH11Protocol,), {"header_timeout": settings.header_timeout})
    uvicorn.run(app, host=settings.host, port=settings.port, log_config=None, access_log=False,
                timeout_graceful_shutdown=20, http=protocol, h11_max_incomplete_event_size=settings.max_header_bytes,
                limit_concurrency=settings.max_connections, timeout_keep_alive=5)
