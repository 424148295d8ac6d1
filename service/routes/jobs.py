"""``/v1/jobs``: create (202), list, get, cancel, delete; artifacts; encode frames and decode weights."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Annotated, Literal, Optional

from fastapi import APIRouter, Body, Depends, Header, Query, Request, Response
from fastapi import Path as FastAPIPath
from fastapi.responses import FileResponse, PlainTextResponse, StreamingResponse
from sqlalchemy.exc import IntegrityError
from starlette.concurrency import run_in_threadpool

from qcore.methods import SPARSE_METHODS, method_parameters
from qcore.shape_space import ShapeSpace

from .. import callbacks, codec, figures, lifecycle, quotas, repository, retention
from ..auth import Principal
from ..db import ACTIVE_STATES, Callback, Dataset, IdempotencyKey, Job, new_id
from ..deps import Services, principal, services
from ..errors import ApiError, field
from ..jobspec import (
    SIZE_FIELDS, DecompositionSpec, check_against_dataset, given_sizes, nested_only_message, size_count_message,
)
from ..logs import bind, log_event
from ..schemas import (
    ID_PATTERN, MAX_TOTAL_ITERATIONS, TOP_LEVEL_PARAMS, ArtifactList, ArtifactOut, EncodeOut,
    JobCreate, JobCreateBase, JobList, JobOut,
)
from ..codec import CodecError
from ..states import State
from ..store import ArtifactInfo, media_type as _media_type
from ..uploads import UPLOAD_OPENAPI, multipart_openapi, read_sequence, receive_parts, receive_upload
from ..views import job_out
from .common import JobId, Limit, Offset, errors, page
from .datasets import get_dataset

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=errors(400, 401, 403, 408, 413, 422, 429))

log = logging.getLogger("qshape.api")



def _get_job(svc: Services, who: Principal, job_id: str) -> Job:
    job = repository.get_job(svc.db, who.tenant_id, job_id)
    if job is None:
        raise ApiError(404, f"job {job_id} not found")
    return job


def job_spec(body: JobCreateBase, dataset: Dataset, svc: Services) -> dict:
    """The ``DecompositionSpec`` fields of a request, checked against its dataset (422 naming the field)."""
    problems = []
    given = given_sizes(body)
    message = size_count_message(given)
    if message is not None:
        problems += [field(name, message) for name in (given or ["n_components"])]
    if body.method in SPARSE_METHODS:
        problems += [field(name, nested_only_message(body.method, [name])) for name in ("target_error", "max_bytes")
                     if getattr(body, name) is not None]
    if body.folds is not None and body.folds > dataset.n_frames:
        problems.append(field("folds", f"must be between 2 and the dataset's number of frames ({dataset.n_frames}), got {body.folds}"))
    mass = body.mass
    if mass is True:
        mass = "median"
    elif mass is False:
        mass = None
    if isinstance(mass, int) and mass >= dataset.n_frames:
        problems.append(field("mass", f"frame index {mass} is outside 0..{dataset.n_frames - 1}"))
    accepted = method_parameters(body.method)
    params = body.params.model_dump(exclude_none=True)
    if body.method in SPARSE_METHODS:
        problems += _iteration_problems(params, body.folds)
    top_level = {"mass": mass, "center": body.center}
    for name in TOP_LEVEL_PARAMS:
        value = top_level[name]
        if name in accepted:
            params[name] = value
        elif value != JobCreateBase.model_fields[name].default:
            problems.append(field(name, f"method {body.method} does not take {name}"))
    if problems:
        raise ApiError.fields(problems)
    spec = {"method": body.method, "n_components": body.n_components, "energy": body.energy, "folds": body.folds,
            "seed": body.seed, "params": params, "target_error": body.target_error, "max_bytes": body.max_bytes}
    try:  # what the fit would reject about these parameters and the dataset's sizes, before queueing
        check_against_dataset(DecompositionSpec(**spec), dataset.n_frames, dataset.n_vertices,
                              lambda: svc.store.dataset_faces(dataset.path))
    except ValueError as exc:
        raise ApiError.fields([field(_field_of(exc, body), str(exc))]) from None
    return spec


def _iteration_problems(params: dict, folds) -> list:
    """More ADMM iterations than a sparse job may run: n_iter x n_admm_iter in each of its fits, the
    full one and one per fold."""
    fits = 1 + (folds or 0)
    iterations = params["n_iter"] * params["n_admm_iter"] * fits
    if iterations <= MAX_TOTAL_ITERATIONS:
        return []
    return [field("params.n_admm_iter", f"n_iter x n_admm_iter x fits ({fits}: 1 + folds) is {iterations}; "
                                        f"a job runs at most {MAX_TOTAL_ITERATIONS} ADMM iterations")]


def _field_of(exc: ValueError, body: JobCreateBase) -> str:
    """The request field a qcore error is about: the parameter its ``param`` names
    (:class:`qcore.params.InvalidParameterError`), a top-level field or one of ``params``; the
    estimator's ``n_components`` is whichever of the size fields the request gave."""
    name = getattr(exc, "param", None)
    if name == "n_components":
        return next((size for size in SIZE_FIELDS if getattr(body, size) is not None), name)
    if name in JobCreateBase.model_fields:
        return name
    if name in type(body.params).model_fields:
        return f"params.{name}"
    return "params"


#: what an Idempotency-Key may be: printable, no spaces, at most 200 characters
IDEMPOTENCY_KEY = r"^[A-Za-z0-9._:~+/=-]{1,200}$"


def _body_digest(body: JobCreateBase) -> str:
    """sha256 of the request as validated (defaults filled, key order fixed): the same job asked twice
    has the same digest whatever its JSON spacing or key order."""
    text = json.dumps(body.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _keyed_job(svc: Services, who: Principal, key: str, digest: str) -> Optional[Job]:
    """The job an earlier request with this Idempotency-Key created (409 if its body differed)."""
    row, job = repository.keyed_job(svc.db, who.tenant_id, key)
    if row is None or job is None:
        return None
    if row.body_sha256 != digest:
        raise ApiError(409, f"idempotency-key: {key!r} was sent with another body (job {row.job_id}); use a new key "
                            "for another job", [field("idempotency-key", "used with another body", "conflict")])
    return job


def _same_succeeded_job(svc: Services, who: Principal, dataset: Dataset, spec: dict) -> Optional[Job]:
    """A succeeded job of this tenant that ran exactly ``spec`` on ``dataset`` (the newest)."""
    rows = repository.succeeded_jobs(svc.db, who.tenant_id, dataset.id, spec["method"])
    return next((job for job in rows if job.spec == spec), None)


@router.post("", status_code=202, response_model=JobOut, responses={
    **errors(401, 409, 422, 429),
    200: {"model": JobOut, "description": "an earlier job: the one this Idempotency-Key created, or (reuse) a "
                                          "succeeded job that ran exactly this"}}, summary="Start a decomposition")
def create_job(response: Response, body: Annotated[JobCreate, Body()], who: Principal = Depends(principal),
               svc: Services = Depends(services),
               idempotency_key: Annotated[Optional[str], Header(
                   pattern=IDEMPOTENCY_KEY, description="a key of the client's choosing: a retry with the same key and "
                                                        "body returns the same job (200), another body with it is 409")] = None):
    """Answers 202 with the job and its ``Location``; poll it until ``succeeded``, ``failed`` or ``cancelled``.
    A tenant with ``QSHAPE_MAX_ACTIVE_JOBS`` jobs queued or running gets 429 until one ends.

    Retries are safe with ``Idempotency-Key``: the same key and body answer 200 with the job the
    first request created; with ``"reuse": true`` a succeeded job that ran exactly this request
    (same dataset, method and parameters) answers 200 instead of a new run."""
    digest = _body_digest(body)
    if idempotency_key is not None:
        earlier = _keyed_job(svc, who, idempotency_key, digest)
        if earlier is not None:
            return _earlier(response, earlier, svc, "idempotency-key")
    dataset = get_dataset(svc, who, body.dataset_id)
    if dataset is None:
        raise ApiError.fields([field("dataset_id", f"no dataset {body.dataset_id}")])
    spec = job_spec(body, dataset, svc)
    if body.callback_url is not None:
        _check_callback(svc, who, body.callback_url)
    if body.reuse:
        same = _same_succeeded_job(svc, who, dataset, spec)
        if same is not None:
            return _earlier(response, same, svc, "reuse")
    quotas.check_active_jobs(svc.db, svc.settings, who.tenant_id)
    job = Job(id=new_id("job"), tenant_id=who.tenant_id, dataset_id=dataset.id, method=body.method, spec=spec, state="queued",
              progress_fraction=0.0, progress_stage="queued", attempt=0)
    with svc.db.session() as s:
        s.add(job)
        retention.set_expiry(s, "job", job.id, who.tenant_id, body.expires_in)
        if body.callback_url is not None:
            s.add(Callback(job_id=job.id, tenant_id=who.tenant_id, url=body.callback_url, state="pending", attempts=0))
        if idempotency_key is not None:  # in the job's own transaction: two racing retries make one job
            s.add(IdempotencyKey(tenant_id=who.tenant_id, key=idempotency_key, body_sha256=digest, job_id=job.id))
        try:
            s.commit()
        except IntegrityError:
            s.rollback()
            earlier = _keyed_job(svc, who, idempotency_key, digest) if idempotency_key is not None else None
            if earlier is None:
                raise
            return _earlier(response, earlier, svc, "idempotency-key")
    with bind(job_id=job.id, tenant_id=who.tenant_id):
        log_event(log, "job_created", method=body.method, dataset_id=dataset.id)
        svc.runtime.dispatch(job.id)  # if the broker is down the job stays queued and the reaper publishes it later
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(job, svc)


def _check_callback(svc: Services, who: Principal, url: str) -> None:
    """422 naming callback_url when it may not be called, or the tenant has no secret to sign with."""
    try:
        callbacks.check_url(url, svc.settings)
    except callbacks.CallbackRefused as exc:
        raise ApiError.fields([field("callback_url", str(exc))]) from None
    if callbacks.secret_of(svc.db, who.tenant_id) is None:
        raise ApiError.fields([field("callback_url", "this tenant has no callback secret to sign with: make one with "
                                                     "POST /v1/callbacks/secret")])


def _earlier(response: Response, job: Job, svc: Services, why: str) -> JobOut:
    """200 with an earlier job, and the header that says why (``X-QShape-Earlier-Job``)."""
    response.status_code = 200
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    response.headers["X-QShape-Earlier-Job"] = why
    return job_out(job, svc)


@router.get("", response_model=JobList, responses=errors(401, 422), summary="List jobs")
def list_jobs(state: Optional[list[State]] = Query(None, description="only these states (repeatable)"),
              dataset_id: Optional[str] = Query(None, pattern=ID_PATTERN["ds"]),
              method: Optional[str] = Query(None, pattern=r"^[a-z_]{1,40}$"),
              limit: Limit = 100, offset: Offset = 0,
              who: Principal = Depends(principal), svc: Services = Depends(services)):
    rows = repository.list_jobs(svc.db, who.tenant_id, states=state, dataset_id=dataset_id, method=method,
                                limit=limit + 1, offset=offset)
    items, nxt = page(rows, limit, offset)
    return JobList(items=[job_out(j, svc) for j in items], next_offset=nxt)


@router.get("/{job_id}", response_model=JobOut, responses=errors(401, 404), summary="Get a job")
def read_job(job_id: JobId, who: Principal = Depends(principal), svc: Services = Depends(services)):
    return job_out(_get_job(svc, who, job_id), svc)


@router.post("/{job_id}/cancel", response_model=JobOut, responses=errors(401, 404, 409), summary="Cancel a job")
def cancel_job(job_id: JobId, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """A queued job never starts; a running one stops at its next progress report and keeps no artifacts."""
    done, state = lifecycle.cancel(svc.db, job_id, who.tenant_id)
    if state is None:
        raise ApiError(404, f"job {job_id} not found")
    if not done:
        raise ApiError(409, f"job {job_id} is already {state}")
    with bind(job_id=job_id, tenant_id=who.tenant_id):
        log_event(log, "job_cancelled", was=state)
    return job_out(_get_job(svc, who, job_id), svc)


@router.delete("/{job_id}", status_code=204, responses=errors(401, 404, 409), summary="Delete a finished job")
def delete_job(job_id: JobId, who: Principal = Depends(principal), svc: Services = Depends(services)):
    job = _get_job(svc, who, job_id)
    if job.state in ACTIVE_STATES:
        raise ApiError(409, f"job {job_id} is {job.state}; cancel it first")
    retention.delete_job(svc.db, svc.store, job_id)
    svc.spaces.discard(lambda key: key[0] == job_id)
    return Response(status_code=204)


def _succeeded(svc: Services, who: Principal, job_id: str) -> Job:
    job = _get_job(svc, who, job_id)
    if job.state != "succeeded":
        detail = f"job {job_id} is {job.state}; artifacts exist once it has succeeded"
        raise ApiError(409, detail + (f" (error: {job.error})" if job.error else ""))
    return job


@router.get("/{job_id}/artifacts", response_model=ArtifactList, responses=errors(401, 404, 409), summary="List a job's artifacts")
async def list_artifacts(job_id: JobId, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """Every artifact with its size; the figures a job has not drawn yet are drawn first (once)."""
    job = await _with_figures(svc, who, await run_in_threadpool(_succeeded, svc, who, job_id))

    def listing():
        items = []
        for name in svc.store.artifact_names(job.artifacts_path):
            info = svc.store.artifact_info(job.artifacts_path, name)
            if info is not None:
                items.append(ArtifactOut(name=name, size_bytes=info.size, media_type=_media_type(name),
                                         url=f"/v1/jobs/{job_id}/artifacts/{name}"))
        return ArtifactList(items=items)

    return await run_in_threadpool(listing)


async def _with_figures(svc: Services, who: Principal, job: Job, names=None) -> Job:
    """``job`` once ``names`` (default all) of its figures are drawn (:mod:`service.figures`); 404
    when the job was deleted meanwhile."""
    if await run_in_threadpool(figures.missing_figures, svc.store, job, names):
        await svc.drawing(figures.draw_figures, svc.db, svc.store, job, names)
        job = await run_in_threadpool(_succeeded, svc, who, job.id)
    return job


#: media types a browser shows in place: served inline, everything else as an attachment
INLINE_MEDIA_TYPES = frozenset({"image/png"})


_ARTIFACT_RESPONSES = {**errors(401, 404, 409), 200: {"content": {
    "application/json": {}, "application/octet-stream": {}, "model/gltf-binary": {}, "image/png": {}},
    "description": "the artifact"}}


@router.get("/{job_id}/artifacts/{name}", responses=_ARTIFACT_RESPONSES, response_class=FileResponse,
            summary="Download an artifact")
@router.head("/{job_id}/artifacts/{name}", responses=_ARTIFACT_RESPONSES, response_class=FileResponse,
             operation_id="artifact_headers", summary="An artifact's headers (its size, type and ETag), without the body")
async def download_artifact(job_id: JobId, name: Annotated[str, FastAPIPath(pattern=r"^[A-Za-z0-9._-]{1,100}$")],
                            request: Request, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """``result.json``, ``weights.npy``, ``basis.glb`` (when written): the files ``qshape decompose`` writes.

    The figures (``*.png``) are served as ``image/png`` with ``Content-Disposition: inline`` (a
    browser shows them); a figure is drawn when first asked for (:mod:`service.figures`).  Every
    other file is an attachment.  ``Range: bytes=...`` answers 206 with ``Content-Range`` (416
    when no byte of it exists), whichever store keeps the file.  ``HEAD`` answers the same headers
    (``Content-Length``, ``Content-Type``, ``ETag``...) without the body."""
    job = await run_in_threadpool(_succeeded, svc, who, job_id)
    info = await run_in_threadpool(svc.store.artifact_info, job.artifacts_path, name)
    if info is None and name in figures.job_figures(job):
        job = await _with_figures(svc, who, job, [name])
        info = await run_in_threadpool(svc.store.artifact_info, job.artifacts_path, name)
    if info is None:
        available = ", ".join(figures.artifact_names(svc.store, job))
        raise ApiError(404, f"job {job_id} has no artifact {name!r}; available: {available}")
    media_type = _media_type(name)
    disposition = "inline" if media_type in INLINE_MEDIA_TYPES else "attachment"
    if info.path is not None:  # a local file
        return FileResponse(info.path, media_type=media_type, filename=name, content_disposition_type=disposition)
    return _streamed(svc, job, info, request, media_type, disposition)


def _byte_range(header: str, size: int) -> Optional[tuple[int, int]]:
    """The one range ``(start, end)`` (inclusive) of a ``Range`` header, as Starlette's FileResponse
    reads it for local files; None to answer the whole file (several ranges: a server may ignore
    Range).  Raises ``ValueError`` (400) when malformed, ``IndexError`` (416) when unsatisfiable."""
    units, sep, spec = header.partition("=")
    if not sep or units.strip().lower() != "bytes":
        raise ValueError("Malformed range header." if not sep else "Only support bytes range")
    ranges = []
    for part in spec.split(","):
        first, dash, last = part.strip().partition("-")
        if not dash or not (first.strip() or last.strip()):
            continue
        try:
            first, last = first.strip(), last.strip()
            start = int(first) if first else max(size - int(last), 0)
            end = min(int(last), size - 1) if first and last else size - 1
        except ValueError:
            continue
        ranges.append((start, end))
    if not ranges:
        raise ValueError("Range header: range must be requested")
    if any(not 0 <= start < size for start, _ in ranges):
        raise IndexError(size)
    if any(start > end for start, end in ranges):
        raise ValueError("Range header: start must be less than end")
    return ranges[0] if len(ranges) == 1 else None


def _streamed(svc: Services, job: Job, info: ArtifactInfo, request: Request, media_type: str, disposition: str):
    """An artifact of the object store, streamed from one (ranged) GET, never held whole in memory."""
    from email.utils import formatdate

    headers = {"Accept-Ranges": "bytes", "Content-Disposition": f'{disposition}; filename="{info.name}"'}
    if info.etag:
        headers["ETag"] = info.etag
    if info.last_modified is not None:
        headers["Last-Modified"] = formatdate(info.last_modified.timestamp(), usegmt=True)
    wanted = request.headers.get("range")
    if_range = request.headers.get("if-range")
    if wanted is not None and if_range is not None and if_range not in (headers.get("ETag"), headers.get("Last-Modified")):
        wanted = None  # the client's copy is of another version: the whole file
    span = None
    if wanted is not None:
        try:
            span = _byte_range(wanted, info.size)
        except ValueError as exc:
            return PlainTextResponse(str(exc), status_code=400)
        except IndexError:
            return PlainTextResponse("", status_code=416, headers={"Content-Range": f"bytes */{info.size}"})
    start, end = span if span is not None else (0, info.size - 1)
    headers["Content-Length"] = str(max(end - start + 1, 0))
    if span is not None:
        headers["Content-Range"] = f"bytes {start}-{end}/{info.size}"
    if request.method == "HEAD":  # the headers a GET would answer, without reading the object
        return Response(status_code=206 if span is not None else 200, media_type=media_type, headers=headers)
    try:
        chunks = svc.store.artifact_stream(job.artifacts_path, info.name, start, end if span is not None else None)
    except FileNotFoundError:
        raise ApiError(404, f"job {job.id} has no artifact {info.name!r}") from None
    return StreamingResponse(chunks, status_code=206 if span is not None else 200, media_type=media_type, headers=headers)


# ------------------------------------------------------------------------------------------------
# encode and decode with the job's shape space (model.npz)
# ------------------------------------------------------------------------------------------------


def _space(svc: Services, job: Job) -> ShapeSpace:
    """The job's ``model.npz``, loaded once and kept in the services' LRU cache."""
    if svc.store.artifact_info(job.artifacts_path, "model.npz") is None:
        raise ApiError(409, f"job {job.id} has no model.npz (it ran before jobs stored their shape space); "
                            f"run the job again to encode or decode with it")

    def load():
        try:
            with svc.store.local_copy(f"{job.artifacts_path}/model.npz") as path:
                return ShapeSpace.load(path)
        except (ValueError, OSError) as exc:
            with bind(job_id=job.id):
                log.error("model.npz of job %s cannot be read", job.id, exc_info=True)
            raise ApiError(409, f"job {job.id}: its model.npz cannot be read ({exc}); run the job again") from None

    return svc.spaces.get((job.id, job.artifacts_path), load)


def _codec_error(exc: CodecError) -> ApiError:
    return ApiError(exc.status, str(exc), [field(exc.field, exc.message, exc.type)])


@router.post("/{job_id}/encode", response_model=EncodeOut, responses=errors(401, 404, 409, 413, 415, 422),
             openapi_extra=UPLOAD_OPENAPI, summary="Weights and E_RMS of new frames of the same mesh")
async def encode(job_id: JobId, request: Request, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """Multipart field ``file`` with frames of the job's mesh (same vertices and faces), in any dataset format.

    The frames are projected onto the job's stored shape space (its ``model.npz``; nothing is
    refitted): the answer holds their weights (quaternion weights for quaternion methods), the
    per-frame centroids of pca/qpca, their E_RMS (6.1) against the input and the compression
    ratio of basis plus weights against the raw float32 frames.  Post ``weights`` (and
    ``centroids``) to ``/decode`` to get the frames back.
    """
    job = await run_in_threadpool(_succeeded, svc, who, job_id)
    space = await svc.heavy(_space, svc, job)
    upload = await receive_upload(request, svc.store, svc.settings.max_upload_bytes)
    try:
        frames = await read_sequence(upload, svc.settings.limits(), run=svc.heavy)
    finally:
        upload.remove()
    try:
        out = await svc.heavy(codec.encode, space, frames.vertices, frames.faces)
    except CodecError as exc:
        raise _codec_error(exc) from None
    return EncodeOut(method=out["method"], n_frames=out["n_frames"], n_components=out["n_components"], quaternion=out["quaternion"],
                     weights=out["weights"].tolist(), centroids=None if out["centroids"] is None else out["centroids"].tolist(),
                     e_rms=out["e_rms"], e_rms_all=out["e_rms_all"], compression_ratio=out["compression"]["ratio"],
                     compression=out["compression"],
                     rotations=None if out["rotations"] is None else out["rotations"].tolist(),
                     translations=None if out["translations"] is None else out["translations"].tolist())


DECODE_OPENAPI = multipart_openapi(
    ["weights"],
    weights="a .npy file (numpy.save, no pickles) of real numbers: (frames, K) for pca and the real sparse methods, "
    "(frames, K, 4) as (w, x, y, z) for the quaternion methods -- e.g. the job's weights.npy, or the weights /encode "
    "answered",
    centroids="optional, pca/qpca only: a .npy (frames, 3) of per-frame centroids (as /encode answers); without it "
    "the frames are centred at the origin",
    rotations="optional, jobs with align='rigid' only, with translations: a .npy (frames, 3, 3) of each frame's "
    "rotation (as /encode answers, or the job's rotations.npy); the frames are then moved back into their pose",
    translations="optional, with rotations: a .npy (frames, 3) of each frame's translation (frame = aligned @ R.T + t)",
)
_DECODE_HEADERS = {
    "X-QShape-Compression-Ratio": {"description": "raw float32 frames / (basis + weights + centroids or rest shape) bytes",
                                   "schema": {"type": "number"}},
    "X-QShape-Raw-Bytes": {"description": "bytes of the frames as float32", "schema": {"type": "integer"}},
    "X-QShape-Compressed-Bytes": {"description": "float32 bytes of basis, weights and centroids or rest shape",
                                  "schema": {"type": "integer"}},
    "X-QShape-Frames": {"description": "number of frames decoded", "schema": {"type": "integer"}},
}


@router.post("/{job_id}/decode", response_class=Response, openapi_extra=DECODE_OPENAPI, summary="Frames from weights",
             responses={**errors(401, 404, 409, 413, 415, 422), 200: {
                 "description": "the decoded frames: an .npz (format=npz) or a .glb (format=glb)",
                 "content": {"application/octet-stream": {}, "model/gltf-binary": {}}, "headers": _DECODE_HEADERS}})
async def decode(job_id: JobId, request: Request,
                 fmt: Literal["npz", "glb"] = Query("npz", alias="format", description=(
                     "npz: a mesh sequence, 'vertices' float32 (frames, n, 3) and 'faces' (m, 3), readable by every qshape "
                     "input; glb: glTF 2.0, the job's shape space as morph targets with an animation of these weights "
                     "(and the centroids as node translation), as basis.glb replays the training frames")),
                 fps: float = Query(24.0, gt=0, le=1000, description="glb: frames per second of the animation"),
                 who: Principal = Depends(principal), svc: Services = Depends(services)):
    """Turn weights back into frames of the job's mesh with its stored shape space (``model.npz``).

    Multipart body: the field ``weights``, a ``.npy`` of shape (frames, K) (real methods) or
    (frames, K, 4) (quaternion methods, (w, x, y, z)), and for pca/qpca optionally ``centroids``,
    a ``.npy`` (frames, 3); for a job with align='rigid' optionally ``rotations`` (frames, 3, 3)
    and ``translations`` (frames, 3), which move each frame back into its pose.  The frames are ``U W`` plus the mean and the centroids (pca/qpca,
    real parts dropped for quaternions) or ``rest + U W`` (sparse methods).  The answer is the
    file; its headers state the compression ratio (``X-QShape-Compression-Ratio``: raw float32
    frames against basis plus weights).  A wrong shape, dtype, non-finite value or a file that
    is not a ``.npy`` answers 422 naming the field.
    """
    job = await run_in_threadpool(_succeeded, svc, who, job_id)
    space = await svc.heavy(_space, svc, job)
    limits = svc.settings.limits()
    per_frame = space.n_components * (4 if space.quaternion else 1) + 3 + (12 if space.align == "rigid" else 0)
    cap = min(svc.settings.max_upload_bytes, limits.max_frames * per_frame * 8 + 2 * 4096)
    parts = await receive_parts(request, ("weights", "centroids", "rotations", "translations"), ("weights",), cap)

    def compute():
        weights = codec.load_npy(parts["weights"], "weights")
        centroids = codec.load_npy(parts["centroids"], "centroids") if "centroids" in parts else None
        motions = {k: codec.load_npy(parts[k], k) if k in parts else None for k in ("rotations", "translations")}
        if weights.ndim >= 1:
            codec.check_decode_size(space, int(weights.shape[0]), limits, svc.settings.max_decode_bytes)
        path = svc.store.temp_path("decode", f".{fmt}")
        try:
            with open(path, "wb") as fh:
                return path, codec.write_decoded(fh, space, weights, centroids, fmt, fps=fps, **motions)
        except BaseException:
            path.unlink(missing_ok=True)
            raise

    try:
        path, comp = await svc.heavy(compute)
    except CodecError as exc:
        raise _codec_error(exc) from None
    headers = {
        "X-QShape-Compression-Ratio": repr(comp["ratio"]),
        "X-QShape-Raw-Bytes": str(comp["raw_bytes"]),
        "X-QShape-Compressed-Bytes": str(comp["bytes"]),
        "X-QShape-Frames": str(comp["n_frames"]),
    }
    return ScratchFileResponse(path, media_type=codec.FORMATS[fmt], headers=headers, filename=f"{job.id}-frames.{fmt}")


class ScratchFileResponse(FileResponse):
    """A scratch file streamed as the answer and removed when the answer ends, sent or not.  It
    is the answer to one POST, so it offers no byte ranges and no validators (ETag, Last-Modified)
    a client could not use again."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        del self.headers["accept-ranges"]

    def set_stat_headers(self, stat_result) -> None:
        self.headers.setdefault("content-length", str(stat_result.st_size))

    async def __call__(self, scope, receive, send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            Path(self.path).unlink(missing_ok=True)
