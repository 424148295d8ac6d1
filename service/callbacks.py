"""Job callbacks: when a job with a ``callback_url`` ends, its JSON is POSTed there, signed.

* **Where to.**  ``http`` or ``https`` only; a host that is, or resolves to, a loopback, private,
  link-local or otherwise non-public address is refused unless ``QSHAPE_CALLBACK_ALLOW_HOSTS``
  names it (checked when the job is created, and again before every POST, so a name that later
  resolves elsewhere is refused then).  Redirects are never followed (a 3xx is a failed attempt);
  each POST times out after ``callback_timeout`` seconds.
* **Signed.**  Every tenant has one secret (``POST /v1/callbacks/secret`` makes or replaces it and
  shows it once).  A POST carries ``X-Qshape-Timestamp: <unix seconds>`` and
  ``X-Qshape-Signature: sha256=<hex HMAC-SHA256(secret, timestamp + "." + body)>``: the receiver
  recomputes it and refuses a timestamp too far from its clock, so a recorded callback cannot be
  replayed later, nor its timestamp changed.
* **Retried.**  Until an answer is 2xx, at most ``callback_attempts`` POSTs, 2 s, 4 s, 8 s ... (at
  most 10 min) apart; each attempt is recorded (:class:`service.db.CallbackAttempt`) and shown on
  the job.  A worker takes a due delivery by compare-and-set on its ``next_at`` (which it moves a
  lease ahead), so of several workers one POSTs.

Deliveries run in the workers (:func:`deliver_due`, from the reaper's timer, in a thread of its
own so that a slow receiver never delays the reaper).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import secrets
import socket
import threading
import time
from datetime import timedelta
from typing import Optional
from urllib.parse import urlsplit

from sqlalchemy import and_, or_, select, update

from . import repository
from .db import TERMINAL_STATES, Callback, CallbackAttempt, CallbackSecret, Database, Job, utcnow
from .settings import Settings, host_name

__all__ = ["check_url", "new_secret", "secret_of", "sign", "deliver_due", "attempts_of", "CallbackRefused"]

log = logging.getLogger("qshape.callbacks")

#: how long a worker holds a delivery it is trying (longer than any POST)
LEASE_SECONDS = 300.0
MAX_BACKOFF_SECONDS = 600.0


class CallbackRefused(ValueError):
    """The callback URL may not be called: the message says why."""


def _public(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    return ip.is_global and not ip.is_multicast


def check_url(url: str, settings: Settings) -> str:
    """``url`` if a callback may be POSTed to it now, else :class:`CallbackRefused`."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise CallbackRefused("must be an http:// or https:// URL with a host")
    if parts.username or parts.password:
        raise CallbackRefused("must not carry credentials")
    host = host_name(parts.hostname)
    if host in settings.callback_allow_hosts:
        return url
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
        addresses = {info[4][0] for info in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)}
    except (OSError, ValueError, UnicodeError) as exc:
        raise CallbackRefused(f"host {host!r} does not resolve ({exc})") from None
    private = sorted(a for a in addresses if not _public(a.split("%")[0]))
    if private:
        raise CallbackRefused(f"host {host!r} is a non-public address ({', '.join(private)}); an operator may allow it "
                              "with QSHAPE_CALLBACK_ALLOW_HOSTS")
    return url


def new_secret(db: Database, tenant_id: str) -> str:
    """Make (or replace) the tenant's signing secret and return it: the only time it is shown."""
    secret = f"qcs_{secrets.token_urlsafe(32)}"
    with db.session() as s:
        row = s.get(CallbackSecret, tenant_id)
        if row is None:
            s.add(CallbackSecret(tenant_id=tenant_id, secret=secret))
        else:
            row.secret, row.created_at = secret, utcnow()
        s.commit()
    return secret


def secret_of(db: Database, tenant_id: str) -> Optional[str]:
    row = repository.callback_secret(db, tenant_id)
    return None if row is None else row.secret


def sign(secret: str, timestamp: int, body: bytes) -> str:
    """The ``X-Qshape-Signature`` value of ``body`` sent at ``timestamp``."""
    digest = hmac.new(secret.encode(), str(timestamp).encode() + b"." + body, hashlib.sha256).hexdigest()
    return f"sha256={digest}"


def attempts_of(db: Database, job_id: str) -> tuple[Optional[Callback], list[CallbackAttempt]]:
    with db.session() as s:
        callback = s.get(Callback, job_id)
        if callback is None:
            return None, []
        rows = s.execute(select(CallbackAttempt).where(CallbackAttempt.job_id == job_id).order_by(CallbackAttempt.id)).scalars().all()
        return callback, list(rows)


def _backoff(attempts: int) -> float:
    return min(MAX_BACKOFF_SECONDS, 2.0 ** attempts)


def _take(db: Database, callback: Callback) -> bool:
    """Compare-and-set: this worker tries ``callback`` now (its ``next_at`` moves a lease ahead)."""
    where = [Callback.job_id == callback.job_id, Callback.state == "pending", Callback.attempts == callback.attempts,
             Callback.next_at.is_(None) if callback.next_at is None else Callback.next_at == callback.next_at]
    with db.session() as s:
        res = s.execute(update(Callback).where(*where).values(next_at=utcnow() + timedelta(seconds=LEASE_SECONDS))
                        .execution_options(synchronize_session=False))
        s.commit()
        return res.rowcount == 1


def _post(url: str, body: bytes, secret: str, settings: Settings) -> tuple[Optional[int], Optional[str]]:
    """One POST: (status, None), or (status or None, the reason it failed)."""
    import httpx

    try:
        check_url(url, settings)
    except CallbackRefused as exc:
        return None, f"refused: {exc}"
    timestamp = int(time.time())
    headers = {"Content-Type": "application/json", "User-Agent": "qshape-callbacks", "X-Qshape-Timestamp": str(timestamp),
               "X-Qshape-Signature": sign(secret, timestamp, body)}
    try:
        response = httpx.post(url, content=body, headers=headers, timeout=settings.callback_timeout, follow_redirects=False)
    except httpx.HTTPError as exc:
        return None, f"{type(exc).__name__}: {exc}"[:500]
    if 200 <= response.status_code < 300:
        return response.status_code, None
    reason = "redirects are not followed" if 300 <= response.status_code < 400 else "not a 2xx answer"
    return response.status_code, reason


def deliver_due(db: Database, settings: Settings, job_json) -> int:
    """POST every callback whose job has ended and whose next try is due; the number tried.

    ``job_json(job) -> dict`` is the job's JSON, as ``GET /v1/jobs/{id}`` answers it."""
    now = utcnow()
    with db.session() as s:
        due = s.execute(
            select(Callback, Job).join(Job, Job.id == Callback.job_id).where(
                Callback.state == "pending", Job.state.in_(tuple(TERMINAL_STATES)),
                or_(Callback.next_at.is_(None), and_(Callback.next_at <= now))).limit(50)).all()
    tried = 0
    for callback, job in due:
        if not _take(db, callback):
            continue  # another worker has it
        secret = secret_of(db, callback.tenant_id)
        body = json.dumps(job_json(job), default=str).encode()
        t0 = time.perf_counter()
        status, error = _post(callback.url, body, secret, settings) if secret else (None, "the tenant has no callback secret")
        seconds = time.perf_counter() - t0
        attempts = callback.attempts + 1
        state = "delivered" if error is None else ("failed" if attempts >= settings.callback_attempts else "pending")
        with db.session() as s:
            s.add(CallbackAttempt(job_id=callback.job_id, status=status, error=error, seconds=seconds))
            s.execute(update(Callback).where(Callback.job_id == callback.job_id).values(
                state=state, attempts=attempts,
                next_at=None if state != "pending" else utcnow() + timedelta(seconds=_backoff(attempts))))
            s.commit()
        log.info("callback_attempt", extra={"fields": {"job_id": callback.job_id, "status": status, "error": error,
                                                       "state": state, "attempt": attempts}})
        tried += 1
    return tried


class Deliverer:
    """Runs :func:`deliver_due` in a thread of its own, one pass at a time (a pass in progress is not doubled)."""

    def __init__(self, db: Database, settings: Settings, job_json):
        self.db, self.settings, self.job_json = db, settings, job_json
        self._busy = threading.Lock()

    def kick(self) -> None:
        if not self._busy.acquire(blocking=False):
            return

        def run():
            try:
                deliver_due(self.db, self.settings, self.job_json)
            except Exception:  # the database went away, ...: the next pass tries again
                log.warning("callback pass failed", exc_info=True)
            finally:
                self._busy.release()

        threading.Thread(target=run, name="qshape-callbacks", daemon=True).start()
