"""``/v1/datasets``: upload (streamed), list, get, delete."""

from __future__ import annotations

import logging
from typing import Optional

from fastapi import APIRouter, Depends, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from qcore.gltf_read import frames_from as gltf_frames_from
from qcore.io import input_format

from .. import quotas, repository, retention
from ..auth import Principal
from ..db import Dataset, new_id
from ..deps import Services, principal, services
from ..errors import ApiError
from ..jobspec import sequence_digest
from ..logs import log_event
from ..schemas import DatasetList, DatasetOut
from ..uploads import UPLOAD_OPENAPI, load_upload, receive_upload
from .common import DatasetId, Limit, Offset, aware, errors, page

router = APIRouter(prefix="/v1/datasets", tags=["datasets"], responses=errors(400, 401, 403, 408, 422, 429))

log = logging.getLogger("qshape.api")


def dataset_out(d: Dataset, svc: Services) -> DatasetOut:
    """The answer for a dataset; for glTF, whether its frames are an animation's keyframes or the
    base and one frame per morph target (:func:`qcore.gltf_read.frames_from`, from the stored names)."""
    frames_from = gltf_frames_from(svc.store.dataset_names(d.path)) if d.format in ("glb", "gltf") else None
    return DatasetOut(
        id=d.id, filename=d.filename, format=d.format, size_bytes=d.size_bytes, sha256=d.sha256, sequence_sha256=d.sequence_sha256,
        n_frames=d.n_frames, n_vertices=d.n_vertices, n_faces=d.n_faces, created_at=aware(d.created_at), frames_from=frames_from,
        expires_at=aware(retention.expiry_of(svc.db, "dataset", d.id)),
    )


def get_dataset(svc: Services, who: Principal, dataset_id: str) -> Dataset | None:
    return repository.get_dataset(svc.db, who.tenant_id, dataset_id)


def _not_found(dataset_id: str) -> ApiError:
    return ApiError(404, f"dataset {dataset_id} not found")


@router.post("", status_code=201, response_model=DatasetOut, responses={
    **errors(401, 413, 415, 422, 507),
    200: {"model": DatasetOut, "description": "these bytes were uploaded before: that dataset, stored once"}},
    openapi_extra=UPLOAD_OPENAPI, summary="Upload a mesh sequence")
async def create_dataset(request: Request, response: Response, who: Principal = Depends(principal),
                         svc: Services = Depends(services),
                         expires_in: Optional[int] = Query(None, ge=60, le=retention.MAX_EXPIRY_SECONDS,
                                                           description="delete the dataset this many seconds from now "
                                                                       "(once no active job reads it)")):
    """Multipart field ``file``: ``.npz``, a ``.zip`` of OBJ/PLY/OFF frames, or glTF/GLB with morph targets.

    The body is streamed to disk; limits answer 413, unreadable or inconsistent input 422, and
    nothing is kept in either case.  Bytes this tenant uploaded before answer 200 with that
    dataset (the same id, one stored copy): a pipeline may retry an upload safely.
    """
    limits = await run_in_threadpool(quotas.limits_of, svc.db, svc.settings, who.tenant_id)  # once per upload
    await run_in_threadpool(quotas.check_upload_rate, svc.db, svc.settings, who.tenant_id, limits)  # before the body
    await run_in_threadpool(quotas.check_storage, svc.db, svc.settings, who.tenant_id, 0, limits)
    upload = await receive_upload(request, svc.store, svc.settings.max_upload_bytes)
    earlier = await run_in_threadpool(repository.dataset_by_sha256, svc.db, who.tenant_id, upload.sha256)
    if earlier is not None:
        upload.remove()
        response.status_code = 200
        response.headers["Location"] = f"/v1/datasets/{earlier.id}"
        return dataset_out(earlier, svc)
    try:
        await run_in_threadpool(quotas.check_storage, svc.db, svc.settings, who.tenant_id, upload.size, limits)
    except ApiError:
        upload.remove()
        raise
    dataset_id = new_id("ds")

    def ingest() -> Dataset:
        """Read, hash and store the sequence under one admission ticket (``svc.heavy``): its arrays
        exist only in here, so at most ``upload_concurrency`` uploads hold arrays at once."""
        sequence = load_upload(upload, svc.settings.limits())
        digest = sequence_digest(sequence)
        try:
            path = svc.store.put_dataset(dataset_id, sequence)
        except OSError as exc:
            log.error("the store could not write dataset %s", dataset_id, exc_info=True)
            raise ApiError(507, f"the store could not write the dataset ({exc.strerror or exc})") from None
        return Dataset(
            id=dataset_id, tenant_id=who.tenant_id, filename=upload.filename, format=input_format(upload.path),
            size_bytes=upload.size, sha256=upload.sha256, sequence_sha256=digest, n_frames=int(sequence.n_frames),
            n_vertices=int(sequence.n_vertices), n_faces=int(sequence.n_faces), path=path,
        )

    try:
        row = await svc.heavy(ingest)

        def insert():
            with svc.db.session() as s:
                s.add(row)
                retention.set_expiry(s, "dataset", row.id, who.tenant_id, expires_in)
                s.commit()

        try:
            await run_in_threadpool(insert)
        except BaseException:
            svc.store.delete_dataset(dataset_id)
            raise
    finally:
        upload.remove()
    svc.metrics.upload_bytes.inc(upload.size)
    log_event(log, "dataset_created", dataset_id=dataset_id, tenant_id=who.tenant_id, size_bytes=upload.size,
              n_frames=row.n_frames, n_vertices=row.n_vertices)
    response.headers["Location"] = f"/v1/datasets/{dataset_id}"
    return dataset_out(row, svc)


@router.get("", response_model=DatasetList, responses=errors(401, 422), summary="List datasets")
def list_datasets(limit: Limit = 100, offset: Offset = 0,
                  who: Principal = Depends(principal), svc: Services = Depends(services)):
    rows = repository.list_datasets(svc.db, who.tenant_id, limit=limit + 1, offset=offset)
    items, nxt = page(rows, limit, offset)
    return DatasetList(items=[dataset_out(d, svc) for d in items], next_offset=nxt)


@router.get("/{dataset_id}", response_model=DatasetOut, responses=errors(401, 404), summary="Get a dataset")
def read_dataset(dataset_id: DatasetId, who: Principal = Depends(principal), svc: Services = Depends(services)):
    d = get_dataset(svc, who, dataset_id)
    if d is None:
        raise _not_found(dataset_id)
    return dataset_out(d, svc)


@router.delete("/{dataset_id}", status_code=204, responses=errors(401, 404, 409), summary="Delete a dataset")
def delete_dataset(dataset_id: DatasetId, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """Refused (409) while a job on it is queued or running; finished jobs keep their artifacts."""
    if get_dataset(svc, who, dataset_id) is None:
        raise _not_found(dataset_id)
    active = retention.active_jobs_of(svc.db, dataset_id)
    if active:
        raise ApiError(409, f"dataset {dataset_id} has queued or running jobs ({', '.join(active)}); cancel them first")
    retention.delete_dataset(svc.db, svc.store, dataset_id)
    log_event(log, "dataset_deleted", dataset_id=dataset_id, tenant_id=who.tenant_id)
    return Response(status_code=204)


@router.get("/{dataset_id}/frames", response_class=Response, responses={**errors(401, 404), 200: {
    "content": {"application/octet-stream": {}}, "description": "the frames (float32) then the faces (uint32)",
    "headers": {h: {"schema": {"type": "integer"}} for h in ("X-QShape-Frames", "X-QShape-Vertices", "X-QShape-Faces")}}},
    summary="The dataset's frames, raw")
async def dataset_frames(dataset_id: DatasetId, who: Principal = Depends(principal), svc: Services = Depends(services)):
    """The stored sequence as the viewer reads it: ``frames x n x 3`` little-endian float32, then
    ``faces x 3`` little-endian uint32, with the three counts in ``X-QShape-Frames``,
    ``X-QShape-Vertices`` and ``X-QShape-Faces``.  (A dataset is bounded by the upload limits.)"""
    import numpy as np

    from qcore.io import load_sequence

    d = await run_in_threadpool(get_dataset, svc, who, dataset_id)
    if d is None:
        raise _not_found(dataset_id)

    def raw() -> bytes:
        with svc.store.local_copy(d.path) as local:
            sequence = load_sequence(local, svc.settings.limits())
        return (np.ascontiguousarray(sequence.vertices, dtype="<f4").tobytes()
                + np.ascontiguousarray(sequence.faces, dtype="<u4").tobytes())

    data = await svc.heavy(raw)
    return Response(data, media_type="application/octet-stream", headers={
        "X-QShape-Frames": str(d.n_frames), "X-QShape-Vertices": str(d.n_vertices), "X-QShape-Faces": str(d.n_faces),
        "Cache-Control": "private, max-age=3600"})
