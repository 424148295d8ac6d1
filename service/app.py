"""The FastAPI app: ``create_app(settings)``.

Creating the app touches nothing (the OpenAPI schema is generated from it); starting it (the
lifespan) creates the tables and the store folders and, in embedded mode, starts the in-process
worker, which stops again -- handing its running job back to the queue -- when the app stops.
"""

from __future__ import annotations

import logging
import re
import secrets
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

import qcore
from worker import make_celery, start_embedded

from .db import redact_url
from .deps import Services
from .errors import install_handlers
from .guard import RequestGuard
from .logs import bind, log_event
from .metrics import Metrics
from .routes import callbacks, datasets, health, jobs, viewer
from .settings import Settings

__all__ = ["create_app"]

log = logging.getLogger("qshape.api")

DESCRIPTION = """Quaternion shape spaces for mesh sequences, over HTTP.

Upload a mesh sequence (`POST /v1/datasets`), start a decomposition (`POST /v1/jobs`), poll it
(`GET /v1/jobs/{id}`) and download its artifacts (`GET /v1/jobs/{id}/artifacts/{name}`): the
same `result.json`, `weights.npy`, `model.npz` and `basis.glb` that `qshape decompose` writes.
Compress new frames of the same mesh with the job's stored shape space: `POST /v1/jobs/{id}/encode`
(frames -> weights, E_RMS and the compression ratio) and `POST /v1/jobs/{id}/decode` (weights as
`.npy` -> frames as `.npz` or an animated `.glb`). Authenticate with
`Authorization: Bearer <API key>` (keys come from `qshape keys create`). Every error answers
`{"detail": ..., "errors": [{"field", "message", "type"}]}`.
"""

_JOB_IN_PATH = re.compile(r"/v1/jobs/(job_[0-9a-f]+)")


class _RequestContext:
    """Pure ASGI middleware: a request id, the job id in logs, one access log line and the HTTP metrics."""

    def __init__(self, app, services: Services):
        self.app, self.svc = app, services

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        rid = headers.get(b"x-request-id", b"").decode("latin-1")[:64] or secrets.token_hex(8)
        m = _JOB_IN_PATH.match(scope.get("path", ""))
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + [(b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        t0 = time.perf_counter()
        with bind(request_id=rid, job_id=m.group(1) if m else None):
            try:
                await self.app(scope, receive, send_wrapper)
            finally:
                seconds = time.perf_counter() - t0
                route = getattr(scope.get("route"), "path", None) or "unmatched"
                self.svc.metrics.observe(scope.get("method", ""), route, status["code"], seconds)
                if route not in ("/healthz", "/metrics"):
                    log_event(log, "request", logging.INFO, method=scope.get("method"), path=scope.get("path"),
                              status=status["code"], duration_ms=round(seconds * 1000, 2))


def _start(svc: Services) -> None:
    svc.db.upgrade()
    svc.store.ensure()
    svc.store.clean_tmp(everything=svc.settings.embedded)  # embedded: this process is the store's only writer
    if svc.settings.embedded:
        svc.embedded_worker = start_embedded(svc.celery, svc.settings.queue)
    log_event(log, "api_started", mode="embedded" if svc.settings.embedded else "distributed",
              database=redact_url(svc.settings.resolved_database_url), store=svc.store.describe())


def _stop(svc: Services) -> None:
    if svc.embedded_worker is not None:
        svc.embedded_worker.stop()
        svc.embedded_worker = None
    svc.db.dispose()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings.from_env()
    celery = make_celery(settings)
    runtime = celery.qshape_runtime
    svc = Services(settings=settings, db=runtime.db, store=runtime.store, runtime=runtime, celery=celery, metrics=Metrics(runtime.db))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await run_in_threadpool(_start, svc)
        try:
            yield
        finally:
            await run_in_threadpool(_stop, svc)

    # /docs and /redoc come from service.routes.viewer, with their assets from the package (no CDN)
    app = FastAPI(title="qshape", version=qcore.__version__, description=DESCRIPTION, lifespan=lifespan,
                  docs_url=None, redoc_url=None)
    app.state.services = svc
    install_handlers(app)
    app.include_router(datasets.router)
    app.include_router(jobs.router)
    app.include_router(callbacks.router)
    app.include_router(health.router)
    app.include_router(viewer.router)
    app.mount("/static", StaticFiles(directory=viewer.STATIC_DIR), name="static")
    app.add_middleware(RequestGuard, services=svc)  # inner: host, origin, key and body size, before any route
    app.add_middleware(_RequestContext, services=svc)
    return app
