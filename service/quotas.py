"""What one tenant may hold and do: the limits of ``QSHAPE_MAX_ACTIVE_JOBS`` and ``QSHAPE_TENANT_*``.

Every limit is the same for each tenant and counted in the database, so that several API
processes enforce it together.  Refusals name the setting: 429 with ``Retry-After`` for what ends
by itself (active jobs, uploads in the last minute), 413 for what only deleting frees (stored
datasets and bytes).  How many of a tenant's jobs run at once is the scheduler's business
(:func:`service.lifecycle.next_queued`).
"""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import func, select

from .db import ACTIVE_STATES, Database, Dataset, Job, utcnow
from .errors import ApiError, field
from .settings import Settings

__all__ = ["check_active_jobs", "check_upload_rate", "check_storage"]


def check_active_jobs(db: Database, settings: Settings, tenant_id: str) -> None:
    """429 when the tenant already has ``max_active_jobs`` jobs queued or running: one tenant's
    burst cannot fill the queue ahead of everyone else's jobs without bound."""
    cap = settings.max_active_jobs
    with db.session() as s:
        active = s.execute(select(func.count()).select_from(Job).where(
            Job.tenant_id == tenant_id, Job.state.in_(ACTIVE_STATES))).scalar_one()
    if active >= cap:
        raise ApiError(429, f"jobs: this tenant has {active} jobs queued or running, the most it may have "
                            f"(QSHAPE_MAX_ACTIVE_JOBS={cap}); retry when one has ended",
                       [field("jobs", "too many active jobs", "rate_limited")], headers={"Retry-After": "10"})


def check_upload_rate(db: Database, settings: Settings, tenant_id: str) -> None:
    """429 (before the body is read) when the tenant created ``tenant_uploads_per_minute`` datasets
    in the last minute; ``Retry-After`` says when the oldest of them leaves the window."""
    cap = settings.tenant_uploads_per_minute
    if not cap:
        return
    since = utcnow() - timedelta(seconds=60)
    with db.session() as s:
        recent = s.execute(select(Dataset.created_at).where(Dataset.tenant_id == tenant_id, Dataset.created_at >= since)
                           .order_by(Dataset.created_at)).scalars().all()
    if len(recent) >= cap:
        wait = max(1, int((recent[0] - since).total_seconds()) + 1)
        raise ApiError(429, f"file: this tenant created {len(recent)} datasets in the last minute, the most it may "
                            f"(QSHAPE_TENANT_UPLOADS_PER_MINUTE={cap}); retry in {wait} s",
                       [field("file", "too many uploads", "rate_limited")], headers={"Retry-After": str(wait)})


def check_storage(db: Database, settings: Settings, tenant_id: str, incoming_bytes: int = 0) -> None:
    """413 when one more dataset (of ``incoming_bytes``) would pass the tenant's stored datasets
    or bytes (``tenant_datasets``, ``tenant_stored_bytes``); delete datasets to make room."""
    if not (settings.tenant_datasets or settings.tenant_stored_bytes):
        return
    with db.session() as s:
        count, stored = s.execute(select(func.count(), func.coalesce(func.sum(Dataset.size_bytes), 0))
                                  .where(Dataset.tenant_id == tenant_id)).one()
    if settings.tenant_datasets and count + 1 > settings.tenant_datasets:
        raise ApiError(413, f"file: this tenant stores {count} datasets, the most it may (QSHAPE_TENANT_DATASETS="
                            f"{settings.tenant_datasets}); delete one first",
                       [field("file", "too many datasets", "quota_exceeded")])
    if settings.tenant_stored_bytes and stored + incoming_bytes > settings.tenant_stored_bytes:
        raise ApiError(413, f"file: this upload of {incoming_bytes} bytes would bring the tenant's datasets to "
                            f"{stored + incoming_bytes} bytes, beyond QSHAPE_TENANT_STORED_BYTES="
                            f"{settings.tenant_stored_bytes}; delete datasets first",
                       [field("file", "storage quota exceeded", "quota_exceeded")])
