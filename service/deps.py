"""FastAPI dependencies: the services of the app, and the authenticated principal of a request."""

from __future__ import annotations

import functools
import hashlib
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Optional

import anyio
import anyio.to_thread
from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from .auth import LOCAL_TENANT, Principal, any_active_keys, authenticate, tenant_id_for
from .db import Database
from .errors import ApiError
from .metrics import Metrics
from .settings import Settings
from .store import BaseStore as Store

__all__ = ["Services", "services", "principal", "LRUCache", "SESSION_COOKIE", "request_authorization"]

#: shape spaces (model.npz) kept loaded for /encode and /decode
SPACE_CACHE_SIZE = 8


class LRUCache:
    """A small thread-safe least-recently-used cache: ``get(key, load)`` runs ``load()`` once per
    missing key even when several threads ask at once (the others wait for it), and keeps at most
    ``capacity`` values.  A failing ``load`` caches nothing."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._items: "OrderedDict[object, object]" = OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict = {}  # key -> the lock its loader holds

    def get(self, key, load):
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            key_lock = self._loading.setdefault(key, threading.Lock())
        with key_lock:
            with self._lock:
                if key in self._items:  # loaded by the thread we waited for
                    self._items.move_to_end(key)
                    return self._items[key]
            try:
                value = load()
                with self._lock:
                    self._items[key] = value
                    self._items.move_to_end(key)
                    while len(self._items) > self.capacity:
                        self._items.popitem(last=False)
                return value
            finally:
                with self._lock:
                    if self._loading.get(key) is key_lock:
                        del self._loading[key]

    def discard(self, match) -> None:
        """Drop every key for which ``match(key)`` is true."""
        with self._lock:
            for key in [k for k in self._items if match(k)]:
                del self._items[key]

    def keys(self) -> list:
        with self._lock:
            return list(self._items)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


@dataclass
class Services:
    settings: Settings
    db: Database
    store: Store
    runtime: object  # worker.tasks.Runtime: publishes jobs
    celery: object
    metrics: Metrics
    embedded_worker: object = None
    _local_tenant: Optional[str] = None
    spaces: LRUCache = field(default_factory=lambda: LRUCache(SPACE_CACHE_SIZE))  # (job id, artifacts) -> ShapeSpace
    _auth_cache: dict = field(default_factory=dict)  # key -> (expiry, value)
    _heavy: Optional[anyio.CapacityLimiter] = None
    _drawing: Optional[anyio.CapacityLimiter] = None

    async def heavy(self, fn, *args):
        """Run ``fn(*args)`` in a thread among at most ``upload_concurrency``: reading, hashing and
        storing uploads and encoding or decoding frames hold whole sequences in memory, and must not take
        the threads that quick requests (status polls) need."""
        if self._heavy is None:
            self._heavy = anyio.CapacityLimiter(self.settings.upload_concurrency)
        return await anyio.to_thread.run_sync(functools.partial(fn, *args), limiter=self._heavy)

    async def drawing(self, fn, *args):
        """Run ``fn(*args)`` in a thread, one at a time: drawing a job's figures
        (:func:`service.figures.draw_figures`) keeps a core busy, so it neither
        waits behind nor holds up the uploads and decodes of :meth:`heavy`, and requests waiting
        for the same figure find it drawn instead of drawing it again."""
        if self._drawing is None:
            self._drawing = anyio.CapacityLimiter(1)
        return await anyio.to_thread.run_sync(functools.partial(fn, *args), limiter=self._drawing)

    def local_tenant_id(self) -> str:
        if self._local_tenant is None:
            self._local_tenant = tenant_id_for(self.db, LOCAL_TENANT)
        return self._local_tenant

    async def cached(self, key, compute):
        """``compute()`` (run in a thread), remembered for ``auth_cache_seconds``."""
        ttl = self.settings.auth_cache_seconds
        now = time.monotonic()
        hit = self._auth_cache.get(key)
        if hit is not None and hit[0] > now:
            return hit[1]
        value = await run_in_threadpool(compute)
        if ttl > 0:
            if len(self._auth_cache) > 10_000:
                self._auth_cache.clear()
            self._auth_cache[key] = (now + ttl, value)
        return value


async def services(request: Request) -> Services:
    return request.app.state.services


_bearer = HTTPBearer(auto_error=False, description="an API key from `qshape keys create`")

_UNAUTHORIZED = {"WWW-Authenticate": "Bearer"}


#: the cookie of the viewer's session (``POST /v1/session``): the API key the page's user entered,
#: HttpOnly and SameSite=Strict, so that pages can be opened by URL without the key in the URL
SESSION_COOKIE = "qshape_session"


def request_authorization(headers) -> Optional[str]:
    """The ``Authorization`` a request carries: its header, else the viewer's session cookie as a
    bearer value.  ``headers``: any mapping with lower-case names (Starlette's, or the guard's dict)."""
    authorization = headers.get("authorization")
    if authorization:
        return authorization
    for part in (headers.get("cookie") or "").split(";"):
        name, _, value = part.strip().partition("=")
        if name == SESSION_COOKIE and value:
            return f"Bearer {value.strip()}"
    return None


def bearer_token(authorization: Optional[str]) -> Optional[str]:
    """The token of an ``Authorization: Bearer <token>`` value (at most 200 characters), else None."""
    scheme, _, token = (authorization or "").strip().partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token and len(token) <= 200 else None


async def resolve_principal(svc: Services, authorization: Optional[str]) -> Principal:
    """The tenant of a request from its ``Authorization`` (:func:`request_authorization`): its bearer key, or ``local`` on
    a keyless loopback server; :class:`ApiError` 401 otherwise.  The one rule, applied by
    :class:`service.guard.RequestGuard` before a body is read and reused by :func:`principal`.

    Answers are remembered for ``QSHAPE_AUTH_CACHE_SECONDS`` (a revoked key stops working, and a
    first key starts being required, within that time).
    """
    if not authorization:
        if svc.settings.loopback_only:
            local = await svc.cached("anonymous", lambda: None if any_active_keys(svc.db) else svc.local_tenant_id())
            if local is not None:
                return Principal(local, LOCAL_TENANT, None)
        raise ApiError(401, "authorization: an API key is required ('Authorization: Bearer <key>')", headers=_UNAUTHORIZED)
    token = bearer_token(authorization)
    if token is None:
        raise ApiError(401, "authorization: use 'Authorization: Bearer <API key>'", headers=_UNAUTHORIZED)
    found = await svc.cached(("key", hashlib.sha256(token.encode()).digest()), lambda: authenticate(svc.db, token))
    if found is None:
        raise ApiError(401, "authorization: unknown or revoked API key", headers=_UNAUTHORIZED)
    return found


def known_principal(svc: Services, authorization: Optional[str]) -> Optional[Principal]:
    """The principal of a bearer key this process has recently found valid (its cache only, no
    database): what the failed-authentication limit lets through."""
    token = bearer_token(authorization)
    if token is None:
        return None
    hit = svc._auth_cache.get(("key", hashlib.sha256(token.encode()).digest()))
    return hit[1] if hit is not None and hit[0] > time.monotonic() else None


async def principal(
    request: Request,
    credentials: Optional[HTTPAuthorizationCredentials] = Depends(_bearer),
    svc: Services = Depends(services),
) -> Principal:
    """The tenant of the request (:func:`resolve_principal`), as the guard found it."""
    found = getattr(request.state, "principal", None)
    if found is not None:
        return found
    return await resolve_principal(svc, request_authorization(request.headers))
