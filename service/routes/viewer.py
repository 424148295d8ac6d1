"""The pages a person looks at: the viewer (``/``, a job's ``view``, a dataset's ``compare``), the
viewer's session, and ``/docs`` / ``/redoc``, all from assets inside the package (``service/static``).

Pages are HTML shells: the modules in ``static/viewer`` fetch everything they show from the API,
with the caller's key, so a page shows exactly what the API shows its tenant.  A browser cannot
add an ``Authorization`` header to a page it opens by URL, so the index page asks for the key once
and ``POST /v1/session`` keeps it in an HttpOnly, SameSite=Strict cookie that the request guard
reads like the header (:func:`service.deps.request_authorization`); no key is ever put in a URL.

Every page carries a Content-Security-Policy that allows scripts, styles, images and connections
from this origin only (the import map inline by its hash), so a page cannot load anything from the
internet even by mistake.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from starlette.concurrency import run_in_threadpool

from .. import repository
from ..auth import Principal
from ..db import Job
from ..deps import SESSION_COOKIE, Services, bearer_token, principal, services
from ..errors import ApiError
from ..schemas import ID_PATTERN
from .common import DatasetId, JobId, errors

__all__ = ["router", "STATIC_DIR", "sign_in_page", "MAX_COMPARED"]

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
#: jobs one comparison page puts side by side
MAX_COMPARED = 8

router = APIRouter(tags=["viewer"])

_IMPORT_MAP = json.dumps({"imports": {"three": "/static/vendor/three/three.module.js",
                                      "three/addons/": "/static/vendor/three/addons/"}})
_IMPORT_MAP_HASH = base64.b64encode(hashlib.sha256(_IMPORT_MAP.encode()).digest()).decode()
_CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval' 'sha256-" + _IMPORT_MAP_HASH + "'; style-src 'self'; "
        "img-src 'self' data: blob:; connect-src 'self' blob: data:; worker-src 'self' blob:; "
        "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'")
_PAGE_HEADERS = {"Content-Security-Policy": _CSP, "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
                 "Cache-Control": "no-store"}


def _page(title: str, module: str, config: dict) -> tuple[bytes, dict]:
    """An HTML shell that runs ``static/viewer/<module>`` with ``config`` (JSON, not executed)."""
    text = f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title>
<link rel="icon" href="data:,">
<link rel="stylesheet" href="/static/viewer/style.css">
<script type="importmap">{_IMPORT_MAP}</script>
<script type="application/json" id="qshape-config">{html.escape(json.dumps(config), quote=False)}</script>
<script type="module" src="/static/viewer/{module}"></script>
</head>
<body>
<header><a href="/" class="brand">qshape</a><span id="who"></span></header>
<main id="main"><p class="muted">Loading…</p></main>
</body>
</html>
"""
    return text.encode(), {**_PAGE_HEADERS, "Content-Type": "text/html; charset=utf-8"}


def _html(title: str, module: str, config: dict, status: int = 200) -> Response:
    body, headers = _page(title, module, config)
    return Response(body, status_code=status, headers=headers)


def sign_in_page(path: str) -> tuple[bytes, dict]:
    """The index page asking for a key, to open ``path`` again once signed in (the guard's 401)."""
    return _page("qshape: sign in", "index.js", {"next": path if path.startswith("/") else "/"})


@router.get("/", include_in_schema=False)
def index() -> Response:
    """The caller's datasets and jobs (fetched by the page with its session)."""
    return _html("qshape", "index.js", {})


# ------------------------------------------------------------------ the session


@router.get("/v1/session", responses=errors(401), summary="Who the session is")
def read_session(who: Principal = Depends(principal)) -> dict:
    """The tenant the request authenticates as (its key, or the session cookie): 401 without one."""
    return {"tenant": who.tenant, "key_id": who.key_id}


@router.post("/v1/session", status_code=204, responses=errors(401, 422), summary="Open a viewer session")
def open_session(request: Request, who: Principal = Depends(principal)) -> Response:
    """Keep the request's bearer key in an HttpOnly, SameSite=Strict cookie, so that the viewer's
    pages can be opened by URL (a browser cannot add a header to a page it navigates to)."""
    token = bearer_token(request.headers.get("authorization"))
    response = Response(status_code=204)
    if who.key_id is None:  # keyless loopback server: nothing to keep
        return response
    if token is None:
        raise ApiError(422, "authorization: open a session with 'Authorization: Bearer <API key>'")
    response.set_cookie(SESSION_COOKIE, token, httponly=True, samesite="strict", path="/",
                        secure=request.url.scheme == "https")
    return response


@router.delete("/v1/session", status_code=204, responses=errors(401), summary="Close the viewer session")
def close_session(_: Principal = Depends(principal)) -> Response:
    response = Response(status_code=204)
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return response


# ------------------------------------------------------------------ a job, several jobs


def _visible_jobs(svc: Services, who: Principal, job_ids: list[str]) -> dict[str, Job]:
    return repository.jobs_by_id(svc.db, who.tenant_id, job_ids)


@router.get("/v1/jobs/{job_id}/view", response_class=HTMLResponse, responses=errors(401, 404),
            summary="View a job in the browser")
def view_job(job_id: JobId, who: Principal = Depends(principal), svc: Services = Depends(services)) -> Response:
    """The viewer of one job: its training animation beside the original frames with the error per
    vertex, each component as the mean shape moved by -3..+3 standard deviations, the reconstruction
    with the first 1..K components, sparse components as heat maps, and the job's curves."""
    job = _visible_jobs(svc, who, [job_id]).get(job_id)
    if job is None:
        raise ApiError(404, f"job {job_id} not found")
    return _html(f"qshape: {job.method} job {job_id}", "job.js", {"job": job_id})


_JOB_ID = ID_PATTERN["job"].removeprefix("^").removesuffix("$")


@router.get("/v1/datasets/{dataset_id}/compare", response_class=HTMLResponse, responses=errors(401, 404, 422),
            summary="Compare jobs of one dataset in the browser")
async def compare_jobs(dataset_id: DatasetId,
                       jobs: Annotated[str, Query(max_length=MAX_COMPARED * 40 + 40,
                                                  description=f"comma-separated job ids, 1 to {MAX_COMPARED}, "
                                                              "succeeded, of this dataset")],
                       who: Principal = Depends(principal), svc: Services = Depends(services)) -> Response:
    """Several jobs of one dataset side by side: their curves on one set of axes (E_RMS against K
    and against memory), the same frame reconstructed by each, the same component of each."""
    import re

    ids = [j.strip() for j in jobs.split(",") if j.strip()]
    if not ids:
        raise ApiError(422, "jobs: give 1 to 8 job ids, separated by commas")
    if len(ids) > MAX_COMPARED:
        raise ApiError(422, f"jobs: {len(ids)} jobs; a comparison holds at most {MAX_COMPARED}")
    if len(set(ids)) != len(ids):
        raise ApiError(422, "jobs: a job is listed twice")
    if await run_in_threadpool(repository.get_dataset, svc.db, who.tenant_id, dataset_id) is None:
        raise ApiError(404, f"dataset {dataset_id} not found")
    found = await run_in_threadpool(_visible_jobs, svc, who, [j for j in ids if re.fullmatch(_JOB_ID, j)])
    for job_id in ids:
        job = found.get(job_id)
        if job is None:
            raise ApiError(404, f"job {job_id[:40]} not found")
        if job.dataset_id != dataset_id:
            raise ApiError(422, f"jobs: job {job_id} is of dataset {job.dataset_id}, not {dataset_id}")
        if job.state != "succeeded":
            raise ApiError(422, f"jobs: job {job_id} is {job.state}; only succeeded jobs can be compared")
    return _html(f"qshape: comparing {len(ids)} jobs", "compare.js", {"dataset": dataset_id, "jobs": ids})


# ------------------------------------------------------------------ API documentation, offline


#: /docs and /redoc: their HTML (FastAPI's) starts the bundles inline, and ReDoc styles inline; nothing
#: leaves this origin (ReDoc's sidebar logo from its CDN is refused and hidden)
_DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
             "img-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; object-src 'none'; base-uri 'none'")


def _docs(response: Response) -> Response:
    response.headers["Content-Security-Policy"] = _DOCS_CSP
    return response


@router.get("/docs", include_in_schema=False)
def swagger_ui() -> Response:
    return _docs(get_swagger_ui_html(openapi_url="/openapi.json", title="qshape API",
                                     swagger_js_url="/static/vendor/swagger-ui/swagger-ui-bundle.js",
                                     swagger_css_url="/static/vendor/swagger-ui/swagger-ui.css",
                                     swagger_favicon_url="data:,", swagger_ui_parameters={"validatorUrl": None}))


@router.get("/redoc", include_in_schema=False)
def redoc() -> Response:
    return _docs(get_redoc_html(openapi_url="/openapi.json", title="qshape API",
                                redoc_js_url="/static/vendor/redoc/redoc.standalone.js", redoc_favicon_url="data:,",
                                with_google_fonts=False))
