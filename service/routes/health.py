"""Probes and metrics: ``/healthz`` (the process answers), ``/readyz`` (it can serve), ``/metrics``."""

from __future__ import annotations

import asyncio
import hmac

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool

import qcore

from ..deps import Services, bearer_token, services
from ..errors import ApiError
from ..schemas import ErrorResponse, Health, Readiness
from ..settings import is_loopback

router = APIRouter(tags=["health"])

CHECK_TIMEOUT = 3.0


@router.get("/healthz", response_model=Health, summary="Liveness")
def healthz():
    return Health(status="ok", version=qcore.__version__)


def _check_broker(svc: Services) -> None:
    with svc.celery.connection_for_write() as conn:
        conn.ensure_connection(max_retries=1, timeout=CHECK_TIMEOUT)
        client = getattr(conn.default_channel, "client", None)
        if hasattr(client, "ping"):  # redis
            client.ping()


def _check_worker(svc: Services) -> None:
    if svc.embedded_worker is None or not svc.embedded_worker.alive():
        raise RuntimeError("the in-process worker is not running")
    if not svc.embedded_worker.ready():
        raise RuntimeError("warming the compiled kernels (once per machine it compiles them, about two "
                           "minutes; then they load from the disk cache in about a second)")


async def _run(fn, svc) -> str:
    try:
        await asyncio.wait_for(run_in_threadpool(fn, svc), CHECK_TIMEOUT + 1)
        return "ok"
    except asyncio.TimeoutError:
        return "timed out"
    except Exception as exc:
        return f"failed: {type(exc).__name__}: {exc}"[:300]


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness, "description": "not ready"}},
            summary="Readiness: database, broker, store (and the in-process worker)")
async def readyz(svc: Services = Depends(services)):
    checks = {
        "database": _run(lambda s: s.db.check(), svc),
        "broker": _run(_check_broker, svc),
        "store": _run(lambda s: s.store.check(), svc),
    }
    if svc.settings.embedded:
        checks["worker"] = _run(_check_worker, svc)
    results = dict(zip(checks, await asyncio.gather(*checks.values())))
    ready = all(v == "ok" for v in results.values())
    body = Readiness(status="ready" if ready else "not ready", mode="embedded" if svc.settings.embedded else "distributed",
                     checks=results)
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get("/metrics", response_class=Response, summary="Prometheus metrics (loopback clients, or the metrics token)",
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "text exposition format"},
                       403: {"model": ErrorResponse, "description": "neither a loopback client nor the metrics token"}})
def metrics(request: Request, svc: Services = Depends(services)):
    """Every tenant's job counts: for the operator only, a client on this machine or one holding
    ``QSHAPE_METRICS_TOKEN`` (``Authorization: Bearer <token>``).  A request that a proxy
    forwarded (``Forwarded``, ``X-Forwarded-For``, ``X-Real-IP``) comes from elsewhere, whatever
    its peer address: a proxy on this machine would otherwise make every client local."""
    token = svc.settings.metrics_token
    given = bearer_token(request.headers.get("authorization")) or ""
    client = request.client.host if request.client else ""
    forwarded = any(h in request.headers for h in ("forwarded", "x-forwarded-for", "x-real-ip"))
    local = is_loopback(client) and not forwarded
    if not (local or (token and hmac.compare_digest(given.encode(), token.encode()))):
        raise ApiError(403, "metrics: only loopback clients, or 'Authorization: Bearer <QSHAPE_METRICS_TOKEN>'")
    return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)
