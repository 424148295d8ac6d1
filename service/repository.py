"""Tenant-scoped reads of the records: every query that answers "this tenant's jobs or datasets".

The one place that writes ``tenant_id ==``, so that no route, quota or command can forget it (the
FastAPI full-stack template's ``crud`` module).  Each function opens its own session and returns
detached rows (the sessions do not expire on commit), or plain values.  Writes stay where their
rules live (:mod:`service.lifecycle` for job states, :mod:`service.retention` for deletion); a
write that must only touch one tenant's row uses :func:`owned` as its condition.

The scheduler (:func:`service.lifecycle.next_queued`) compares jobs of one tenant with each other
across all tenants: it is not a tenant's read and is written there.
"""

from __future__ import annotations

from datetime import datetime
from typing import Iterable, Optional

from sqlalchemy import func, select

from .db import ACTIVE_STATES, CallbackSecret, Database, Dataset, IdempotencyKey, Job, TenantQuota

__all__ = ["owned", "get_job", "job_state", "jobs_by_id", "list_jobs", "succeeded_jobs", "oldest_queued_job",
           "count_active_jobs", "active_job_counts", "keyed_job", "get_dataset", "dataset_by_sha256", "list_datasets",
           "dataset_upload_times", "count_datasets_since", "dataset_storage", "holdings", "tenant_quota", "callback_secret"]


def owned(model, tenant_id: str):
    """The condition "a row of ``tenant_id``" on ``model`` (:class:`~service.db.Job`, :class:`~service.db.Dataset`, ...)."""
    return model.tenant_id == tenant_id


# ------------------------------------------------------------------ jobs


def get_job(db: Database, tenant_id: str, job_id: str) -> Optional[Job]:
    """The tenant's job ``job_id``, or None (another tenant's job is not found either)."""
    with db.session() as s:
        return s.execute(select(Job).where(Job.id == job_id, owned(Job, tenant_id))).scalar_one_or_none()


def job_state(db: Database, tenant_id: str, job_id: str) -> Optional[str]:
    """The state of the tenant's job ``job_id``, or None when it has no such job."""
    with db.session() as s:
        return s.execute(select(Job.state).where(Job.id == job_id, owned(Job, tenant_id))).scalar_one_or_none()


def jobs_by_id(db: Database, tenant_id: str, job_ids: Iterable[str]) -> dict[str, Job]:
    """The tenant's jobs among ``job_ids``, by id (ids of no job of the tenant are left out)."""
    with db.session() as s:
        rows = s.execute(select(Job).where(Job.id.in_(list(job_ids)), owned(Job, tenant_id))).scalars().all()
    return {job.id: job for job in rows}


def list_jobs(db: Database, tenant_id: str, *, states: Optional[Iterable[str]] = None, dataset_id: Optional[str] = None,
              method: Optional[str] = None, limit: int, offset: int = 0) -> list[Job]:
    """At most ``limit`` of the tenant's jobs from ``offset``, newest first, optionally only those in
    ``states``, of ``dataset_id`` or of ``method``."""
    q = select(Job).where(owned(Job, tenant_id))
    if states:
        q = q.where(Job.state.in_(list(states)))
    if dataset_id:
        q = q.where(Job.dataset_id == dataset_id)
    if method:
        q = q.where(Job.method == method)
    with db.session() as s:
        return list(s.execute(q.order_by(Job.created_at.desc(), Job.id).limit(limit).offset(offset)).scalars().all())


def succeeded_jobs(db: Database, tenant_id: str, dataset_id: str, method: str) -> list[Job]:
    """The tenant's succeeded jobs of ``method`` on ``dataset_id``, newest first."""
    with db.session() as s:
        return list(s.execute(select(Job).where(owned(Job, tenant_id), Job.dataset_id == dataset_id, Job.method == method,
                                                Job.state == "succeeded")
                              .order_by(Job.created_at.desc())).scalars().all())


def oldest_queued_job(db: Database, tenant_id: str) -> Optional[str]:
    """The id of the tenant's oldest queued job, if any."""
    with db.session() as s:
        return s.execute(select(Job.id).where(owned(Job, tenant_id), Job.state == "queued")
                         .order_by(Job.created_at, Job.id).limit(1)).scalar_one_or_none()


def count_active_jobs(db: Database, tenant_id: str) -> int:
    """How many of the tenant's jobs are queued or running."""
    with db.session() as s:
        return s.execute(select(func.count()).select_from(Job).where(
            owned(Job, tenant_id), Job.state.in_(ACTIVE_STATES))).scalar_one()


def active_job_counts(db: Database, tenant_id: str) -> dict[str, int]:
    """The tenant's queued and running jobs, counted by state (states with none left out)."""
    with db.session() as s:
        return dict(s.execute(select(Job.state, func.count()).where(owned(Job, tenant_id), Job.state.in_(ACTIVE_STATES))
                              .group_by(Job.state)).all())


def keyed_job(db: Database, tenant_id: str, key: str) -> tuple[Optional[IdempotencyKey], Optional[Job]]:
    """The tenant's Idempotency-Key ``key`` and the job it created (each None when missing)."""
    with db.session() as s:
        row = s.get(IdempotencyKey, (tenant_id, key))
        job = None if row is None else s.get(Job, row.job_id)
    return row, job


# ------------------------------------------------------------------ datasets


def get_dataset(db: Database, tenant_id: str, dataset_id: str) -> Optional[Dataset]:
    """The tenant's dataset ``dataset_id``, or None (another tenant's dataset is not found either)."""
    with db.session() as s:
        return s.execute(select(Dataset).where(Dataset.id == dataset_id, owned(Dataset, tenant_id))).scalar_one_or_none()


def dataset_by_sha256(db: Database, tenant_id: str, sha256: str) -> Optional[Dataset]:
    """The tenant's dataset uploaded from the bytes of digest ``sha256``, if any (the oldest)."""
    with db.session() as s:
        return s.execute(select(Dataset).where(owned(Dataset, tenant_id), Dataset.sha256 == sha256)
                         .order_by(Dataset.created_at, Dataset.id).limit(1)).scalar_one_or_none()


def list_datasets(db: Database, tenant_id: str, *, limit: int, offset: int = 0) -> list[Dataset]:
    """At most ``limit`` of the tenant's datasets from ``offset``, newest first."""
    with db.session() as s:
        return list(s.execute(select(Dataset).where(owned(Dataset, tenant_id))
                              .order_by(Dataset.created_at.desc(), Dataset.id).limit(limit).offset(offset)).scalars().all())


def dataset_upload_times(db: Database, tenant_id: str, since: datetime) -> list[datetime]:
    """When each of the tenant's datasets created at or after ``since`` was created, oldest first."""
    with db.session() as s:
        return list(s.execute(select(Dataset.created_at).where(owned(Dataset, tenant_id), Dataset.created_at >= since)
                              .order_by(Dataset.created_at)).scalars().all())


def count_datasets_since(db: Database, tenant_id: str, since: datetime) -> int:
    """How many datasets the tenant created at or after ``since``."""
    with db.session() as s:
        return s.execute(select(func.count()).select_from(Dataset).where(
            owned(Dataset, tenant_id), Dataset.created_at >= since)).scalar_one()


def dataset_storage(db: Database, tenant_id: str) -> tuple[int, int]:
    """(datasets, bytes of their uploads) the tenant stores."""
    with db.session() as s:
        count, stored = s.execute(select(func.count(), func.coalesce(func.sum(Dataset.size_bytes), 0))
                                  .where(owned(Dataset, tenant_id))).one()
    return int(count), int(stored)


def holdings(db: Database, tenant_id: Optional[str]) -> tuple[int, int]:
    """(datasets, jobs) of the tenant (0, 0 for None)."""
    with db.session() as s:
        return tuple(s.scalar(select(func.count()).select_from(t).where(owned(t, tenant_id))) for t in (Dataset, Job))


# ------------------------------------------------------------------ the tenant's own settings


def tenant_quota(db: Database, tenant_id: str) -> Optional[TenantQuota]:
    """The tenant's own limits (``qshape tenants quota``), or None where the settings' hold."""
    with db.session() as s:
        return s.get(TenantQuota, tenant_id)


def callback_secret(db: Database, tenant_id: str) -> Optional[CallbackSecret]:
    """The tenant's callback secret, or None before ``POST /v1/callbacks/secret``."""
    with db.session() as s:
        return s.get(CallbackSecret, tenant_id)
