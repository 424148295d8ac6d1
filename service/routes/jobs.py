"""``/v1/jobs``: create (202), list, get, cancel, delete; artifacts; encode new frames."""

from __future__ import annotations

import logging
from typing import Annotated, Literal, Optional

import numpy as np
from fastapi import APIRouter, Body, Depends, Query, Request, Response
from fastapi.responses import FileResponse
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from qcore.methods import QUATERNION_METHODS, method_parameters
from qcore.metrics import e_rms
from worker.pipeline import DecompositionSpec

from .. import lifecycle
from ..auth import Principal
from ..db import ACTIVE_STATES, Dataset, Job, new_id
from ..deps import Services, principal, services
from ..errors import ApiError, field
from ..logs import bind, log_event
from ..schemas import (
    TOP_LEVEL_PARAMS, ArtifactList, ArtifactOut, EncodeOut, JobCreate, JobCreateBase, JobList, JobOut, Progress, Timings,
)
from ..store import MEDIA_TYPES
from ..uploads import UPLOAD_OPENAPI, read_sequence, receive_upload
from .common import aware, errors, page
from .datasets import get_dataset

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=errors(401, 422))

log = logging.getLogger("qshape.api")

State = Literal["queued", "running", "succeeded", "failed", "cancelled"]
_MODEL_CACHE = 4


def job_out(job: Job, svc: Services) -> JobOut:
    artifacts = svc.store.artifact_names(job.artifacts_path) if job.state == "succeeded" and job.artifacts_path else []
    return JobOut(
        id=job.id, dataset_id=job.dataset_id, method=job.method, state=job.state,
        progress=Progress(fraction=min(max(job.progress_fraction or 0.0, 0.0), 1.0), stage=job.progress_stage,
                          iteration=job.progress_iteration),
        error=job.error,
        timings=Timings(created_at=aware(job.created_at), started_at=aware(job.started_at), finished_at=aware(job.finished_at),
                        queue_seconds=job.queue_seconds, run_seconds=job.run_seconds),
        attempts=job.attempt, spec=job.spec, n_components=job.n_components, artifacts=artifacts,
    )


def _get_job(svc: Services, who: Principal, job_id: str) -> Job:
    with svc.db.session() as s:
        job = s.execute(select(Job).where(Job.id == job_id, Job.tenant_id == who.tenant_id)).scalar_one_or_none()
    if job is None:
        raise ApiError(404, f"job {job_id} not found")
    return job


def job_spec(body: JobCreateBase, dataset: Dataset) -> dict:
    """The ``DecompositionSpec`` fields of a request, checked against its dataset (422 naming the field)."""
    problems = []
    if (body.n_components is None) == (body.energy is None):
        problems.append(field("n_components", "give exactly one of n_components (K) and energy"))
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
            "seed": body.seed, "params": params}
    try:
        DecompositionSpec(**spec).estimator()
    except ValueError as exc:
        raise ApiError.fields([field(_field_of(str(exc), body), str(exc))]) from None
    return spec


def _field_of(message: str, body: JobCreateBase) -> str:
    """The request field a qcore parameter error is about (its messages start with or name it)."""
    for name in ("energy", "n_components", *TOP_LEVEL_PARAMS):
        if message.startswith(name) or f" {name} " in message or f"({name})" in message:
            return name
    for name in type(body.params).model_fields:
        if message.startswith(name) or f" {name} " in message:
            return f"params.{name}"
    return "params"


@router.post("", status_code=202, response_model=JobOut, responses=errors(401, 422), summary="Start a decomposition")
def create_job(response: Response, body: Annotated[JobCreate, Body()], who: Principal = Depends(principal),
               svc: Services = Depends(services)):
    """Answers 202 with the job and its ``Location``; poll it until ``succeeded``, ``failed`` or ``cancelled``."""
    dataset = get_dataset(svc, who, body.dataset_id)
    if dataset is None:
        raise ApiError.fields([field("dataset_id", f"no dataset {body.dataset_id}")])
    spec = job_spec(body, dataset)
    job = Job(id=new_id("job"), tenant_id=who.tenant_id, dataset_id=dataset.id, method=body.method, spec=spec, state="queued",
              progress_fraction=0.0, progress_stage="queued", attempt=0)
    with svc.db.session() as s:
        s.add(job)
        s.commit()
    with bind(job_id=job.id, tenant_id=who.tenant_id):
        log_event(log, "job_created", method=body.method, dataset_id=dataset.id)
        svc.runtime.dispatch(job.id)  # if the broker is down the job stays queued and the reaper publishes it later
    response.headers["Location"] = f"/v1/jobs/{job.id}"
    return job_out(job, svc)


@router.get("", response_model=JobList, responses=errors(401, 422), summary="List jobs")
def list_jobs(state: Optional[list[State]] = Query(None, description="only these states (repeatable)"),
              dataset_id: Optional[str] = Query(None), method: Optional[str] = Query(None),
              limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0),
              who: Principal = Depends(principal), svc: Services = Depends(services)):
    q = select(Job).where(Job.tenant_id == who.tenant_id)
    if state:
        q = q.where(Job.state.in_(state))
    if dataset_id:
        q = q.where(Job.dataset_id == dataset_id)
    if method:
        q = q.where(Job.method == method)
    with svc.db.session() as s:
        rows = s.execute(q.order_by(Job.created_at.desc(), Job.id).limit(limit + 1).offset(offset)).scalars().all()
    items, nxt = page(list(rows), limit, offset)
    return JobList(items=[job_out(j, svc) for j in items], next_offset=nxt)


@router.get("/{job_id}", response_model=JobOut, responses=errors(401, 404), summary="Get a job")
def read_job(job_id: str, who: Principal = Depends(principal), svc: Services = Depends(services)):
    return job_out(_get_job(svc, who, job_id), svc)


@router.post("/{job_id}/cancel", response_model=JobOut, responses=errors(401, 404, 409), summary="Cancel a job")
def cancel_job(job_id: str, who: Principal = Depends(principal), svc: Services = Depends(services)):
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
def delete_job(job_id: str, who: Principal = Depends(principal), svc: Services = Depends(services)):
    job = _get_job(svc, who, job_id)
    if job.state in ACTIVE_STATES:
        raise ApiError(409, f"job {job_id} is {job.state}; cancel it first")
    with svc.db.session() as s:
        s.execute(Job.__table__.delete().where(Job.id == job_id, Job.tenant_id == who.tenant_id))
        s.commit()
    svc.store.delete_job(job_id)
    return Response(status_code=204)


def _succeeded(svc: Services, who: Principal, job_id: str) -> Job:
    job = _get_job(svc, who, job_id)
    if job.state != "succeeded":
        detail = f"job {job_id} is {job.state}; artifacts exist once it has succeeded"
        raise ApiError(409, detail + (f" (error: {job.error})" if job.error else ""))
    return job


@router.get("/{job_id}/artifacts", response_model=ArtifactList, responses=errors(401, 404, 409), summary="List a job's artifacts")
def list_artifacts(job_id: str, who: Principal = Depends(principal), svc: Services = Depends(services)):
    job = _succeeded(svc, who, job_id)
    items = []
    for name in svc.store.artifact_names(job.artifacts_path):
        path = svc.store.artifact_file(job.artifacts_path, name)
        items.append(ArtifactOut(name=name, size_bytes=path.stat().st_size, media_type=_media_type(name),
                                 url=f"/v1/jobs/{job_id}/artifacts/{name}"))
    return ArtifactList(items=items)


def _media_type(name: str) -> str:
    return MEDIA_TYPES.get("." + name.rsplit(".", 1)[-1].lower(), "application/octet-stream")


@router.get("/{job_id}/artifacts/{name}", responses={**errors(401, 404, 409), 200: {"content": {
    "application/json": {}, "application/octet-stream": {}, "model/gltf-binary": {}}, "description": "the artifact"}},
    response_class=FileResponse, summary="Download an artifact")
def download_artifact(job_id: str, name: str, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """``result.json``, ``weights.npy``, ``basis.glb`` (when written): the files ``qshape decompose`` writes."""
    job = _succeeded(svc, who, job_id)
    path = svc.store.artifact_file(job.artifacts_path, name)
    if path is None:
        available = ", ".join(svc.store.artifact_names(job.artifacts_path))
        raise ApiError(404, f"job {job_id} has no artifact {name!r}; available: {available}")
    return FileResponse(path, media_type=_media_type(name), filename=name)


# ------------------------------------------------------------------------------------------------
# encode
# ------------------------------------------------------------------------------------------------


def _fitted_model(svc: Services, job: Job):
    """The job's model, fitted again on its dataset (deterministic: the same model the job fitted)."""
    with svc.models_lock:
        model = svc.models.get(job.id)
        if model is not None:
            svc.models.move_to_end(job.id)
            return model
    with svc.db.session() as s:
        dataset = s.get(Dataset, job.dataset_id)
        path = None if dataset is None else dataset.path
    if path is None:
        raise ApiError(409, f"the dataset of job {job.id} was deleted; its model cannot be rebuilt")
    from qcore.io import load_sequence

    seq = load_sequence(svc.store.path(path), svc.settings.limits())
    model = DecompositionSpec(**job.spec).estimator().fit(seq.vertices, seq.faces)
    model._qshape_faces = seq.faces
    with svc.models_lock:
        svc.models[job.id] = model
        while len(svc.models) > _MODEL_CACHE:
            svc.models.popitem(last=False)
    return model


@router.post("/{job_id}/encode", response_model=EncodeOut, responses=errors(401, 404, 409, 413, 415, 422),
             openapi_extra=UPLOAD_OPENAPI, summary="Weights and E_RMS of new frames of the same mesh")
async def encode(job_id: str, request: Request, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """Multipart field ``file`` with frames of the job's mesh (same vertices and faces), in any dataset format."""
    job = await run_in_threadpool(_succeeded, svc, who, job_id)
    upload = await receive_upload(request, svc.store, svc.settings.max_upload_bytes)
    try:
        frames = await read_sequence(upload, svc.settings.limits(), run=svc.heavy)
    finally:
        upload.remove()
    model = await svc.heavy(_fitted_model, svc, job)
    if frames.n_vertices != model.n_vertices_:
        raise ApiError.fields([field("file", f"the frames have {frames.n_vertices} vertices; the job's mesh has {model.n_vertices_}")])
    if frames.faces.shape != model._qshape_faces.shape or not np.array_equal(frames.faces, model._qshape_faces):
        raise ApiError.fields([field("file", "the frames' faces differ from the job's mesh (a different topology)")])

    def compute():
        v = np.asarray(frames.vertices, dtype=float)
        weights = model.transform(v)
        for rec in model.reconstructions_by_rank(v):  # the last one uses all K components
            pass
        masses = getattr(model, "masses_", None)
        per_frame = [float(e_rms(v[i:i + 1], rec[i:i + 1], masses)) for i in range(len(v))]
        return weights, per_frame, float(e_rms(v, rec, masses))

    weights, per_frame, total = await svc.heavy(compute)
    return EncodeOut(n_frames=int(frames.n_frames), n_components=int(model.n_components_), quaternion=job.method in QUATERNION_METHODS,
                     weights=np.asarray(weights).tolist(), e_rms=per_frame, e_rms_all=total)
