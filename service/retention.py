"""Deleting datasets and jobs, by request or when they expire: records and files together.

A dataset or a job may carry an expiry (``expires_in`` seconds when it is made, an
:class:`service.db.Expiry` row).  :func:`sweep`, run by the workers' reaper, deletes what expired:
a finished job with its artifacts, callback and idempotency records; a dataset with its file once
no queued or running job needs it (a job that is still active keeps what it reads until it ends).
The routes' DELETE uses the same two functions, so a deletion is the same whoever makes it.

:func:`sweep_unpublished` deletes what an object store holds that no record points at once it is
older than a grace period: the attempts of a worker killed while uploading them, a dataset whose
record was never written (the local store has no such pass; it cleans its ``tmp/`` at start-up).
"""

from __future__ import annotations

import logging
from datetime import timedelta
from typing import Optional

from sqlalchemy import delete, select

from .db import (
    ACTIVE_STATES, Callback, CallbackAttempt, Database, Dataset, Expiry, IdempotencyKey, Job, utcnow,
)
from .store import BaseStore as Store

__all__ = ["delete_job", "delete_dataset", "set_expiry", "expiry_of", "sweep", "sweep_unpublished", "MAX_EXPIRY_SECONDS"]

log = logging.getLogger("qshape.retention")

#: the longest expiry a dataset or job may ask for (ten years)
MAX_EXPIRY_SECONDS = 10 * 365 * 24 * 3600


def set_expiry(session, kind: str, object_id: str, tenant_id: str, seconds: Optional[int]) -> None:
    """Add (in the caller's transaction) the expiry of a dataset or job made now, if it asks for one."""
    if seconds is not None:
        session.add(Expiry(kind=kind, id=object_id, tenant_id=tenant_id, expires_at=utcnow() + timedelta(seconds=seconds)))


def expiry_of(db: Database, kind: str, object_id: str):
    with db.session() as s:
        row = s.get(Expiry, (kind, object_id))
        return None if row is None else row.expires_at


def delete_job(db: Database, store: Store, job_id: str) -> None:
    """A finished job's record, artifacts, callback and keys."""
    with db.session() as s:
        for table, column in ((Job, Job.id), (Callback, Callback.job_id), (CallbackAttempt, CallbackAttempt.job_id),
                              (IdempotencyKey, IdempotencyKey.job_id)):
            s.execute(delete(table).where(column == job_id))
        s.execute(delete(Expiry).where(Expiry.kind == "job", Expiry.id == job_id))
        s.commit()
    store.delete_job(job_id)


def active_jobs_of(db: Database, dataset_id: str) -> list[str]:
    with db.session() as s:
        return list(s.execute(select(Job.id).where(Job.dataset_id == dataset_id, Job.state.in_(tuple(ACTIVE_STATES)))
                              .limit(5)).scalars().all())


def delete_dataset(db: Database, store: Store, dataset_id: str) -> None:
    """A dataset's record and file (the caller made sure no active job reads it)."""
    with db.session() as s:
        s.execute(delete(Dataset).where(Dataset.id == dataset_id))
        s.execute(delete(Expiry).where(Expiry.kind == "dataset", Expiry.id == dataset_id))
        s.commit()
    store.delete_dataset(dataset_id)


def sweep(db: Database, store: Store, limit: int = 100) -> list[tuple[str, str]]:
    """Delete what has expired (at most ``limit`` of each kind): the (kind, id) pairs deleted."""
    now = utcnow()
    with db.session() as s:
        rows = s.execute(select(Expiry.kind, Expiry.id).where(Expiry.expires_at <= now)
                         .order_by(Expiry.expires_at).limit(2 * limit)).all()
    done = []
    for kind, object_id in rows:
        with db.session() as s:
            target = s.get(Job if kind == "job" else Dataset, object_id)
        if target is None:  # deleted already
            with db.session() as s:
                s.execute(delete(Expiry).where(Expiry.kind == kind, Expiry.id == object_id))
                s.commit()
            continue
        if kind == "job":
            if target.state in ACTIVE_STATES:
                continue  # it ends first
            delete_job(db, store, object_id)
        else:
            if active_jobs_of(db, object_id):
                continue  # a job still reads it
            delete_dataset(db, store, object_id)
        log.info("expired_deleted", extra={"fields": {"kind": kind, "id": object_id}})
        done.append((kind, object_id))
    return done


def sweep_unpublished(db: Database, store: Store, grace: float) -> list[str]:
    """Delete the store's groups of objects (:meth:`service.store.BaseStore.stored_groups`) that no
    record points at and that nothing wrote for ``grace`` seconds: a job attempt other than the one
    its record points at (never the attempt of a job still queued or running, which may be
    uploading), a dataset without a record, a leftover probe.  The relative names deleted."""
    import time

    limit = time.time() - grace
    done = []
    for kind, object_id, relative, mtime in store.stored_groups():
        if mtime > limit:
            continue
        if kind == "job":
            with db.session() as s:
                job = s.get(Job, object_id)
            if job is not None and (job.artifacts_path == relative
                                    or (job.state in ACTIVE_STATES and relative.endswith(f"/a{job.attempt}"))):
                continue
        elif kind == "dataset":
            with db.session() as s:
                if s.get(Dataset, object_id) is not None:
                    continue
        elif kind != "tmp":
            continue
        store.discard_group(relative)
        log.info("unpublished_deleted", extra={"fields": {"kind": kind, "path": relative}})
        done.append(relative)
    return done
