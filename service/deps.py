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
from .store import Store

__all__ = ["Services", "services", "principal"]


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
    models: "OrderedDict[str, object]" = field(default_factory=OrderedDict)  # fitted models for /encode
    models_lock: threading.Lock = field(default_factory=threading.Lock)
    _auth_cache: dict = field(default_factory=dict)  # key -> (expiry, value)
    _heavy: Optional[anyio.CapacityLimiter] = None

    async def heavy(self, fn, *args):
        """Run ``fn(*args)`` in a thread among at most ``upload_concurrency``: reading, hashing and
        storing uploads and refitting models hold whole sequences in memory, and must not take
        the threads that quick requests (status polls) need."""
        if self._heavy is None:
            self._heavy = anyio.CapacityLimiter(self.settings.upload_concurrency)
        return await anyio.to_thread.run_sync(functools.partial(fn, *args), limiter=self._heavy)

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


async def principal(
    request: Request,
    credentials: Optional[HTTPAuthorizationCredentials] = Depends(_bearer),
    svc: Services = Depends(services),
) -> Principal:
    """The tenant of the request: from its bearer key, or ``local`` on a keyless loopback server.

    Answers are remembered for ``QSHAPE_AUTH_CACHE_SECONDS`` (a revoked key stops working, and a
    first key starts being required, within that time).
    """
    if credentials is None:
        if request.headers.get("authorization"):
            raise ApiError(401, "authorization: use 'Authorization: Bearer <API key>'", headers=_UNAUTHORIZED)
        if svc.settings.loopback_only:
            local = await svc.cached("anonymous", lambda: None if any_active_keys(svc.db) else svc.local_tenant_id())
            if local is not None:
                return Principal(local, LOCAL_TENANT, None)
        raise ApiError(401, "authorization: an API key is required ('Authorization: Bearer <key>')", headers=_UNAUTHORIZED)
    token = credentials.credentials
    found = await svc.cached(("key", hashlib.sha256(token.encode()).digest()), lambda: authenticate(svc.db, token))
    if found is None:
        raise ApiError(401, "authorization: unknown or revoked API key", headers=_UNAUTHORIZED)
    return found
