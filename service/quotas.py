"""What one tenant may hold and do: ``QSHAPE_MAX_ACTIVE_JOBS``, ``QSHAPE_TENANT_*``, and a tenant's own.

Each limit has a value for every tenant (the setting) that an operator may replace for one tenant
(``qshape tenants quota``: a :class:`service.db.TenantQuota` row, null where the setting applies).
Usage is counted in the database, so that several API processes enforce a limit together.
Refusals name where the limit comes from: 429 with ``Retry-After`` for what ends by itself (active
jobs, uploads in the last minute), 413 for what only deleting frees (stored datasets and bytes).
How many of a tenant's jobs run at once is the scheduler's business
(:func:`service.lifecycle.next_queued`, which reads the same limit).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta
from typing import Optional

from . import repository
from .db import Database, TenantQuota, utcnow
from .errors import ApiError, field
from .limits import TENANT_LIMITS
from .settings import ENV_VARS, Settings

__all__ = ["Limits", "LIMIT_SETTINGS", "limits_of", "set_limits", "check_active_jobs", "check_upload_rate",
           "check_storage", "usage_of"]

#: each limit (a :class:`service.db.TenantQuota` column) and the setting that is its value for every tenant
LIMIT_SETTINGS = {name: setting for name, (setting, _) in TENANT_LIMITS.items()}
_VARIABLE = {name: var for var, name in ENV_VARS.items()}


@dataclass(frozen=True)
class Limits:
    """One tenant's limits (0: none) and, per limit, whether the tenant has its own."""

    active_jobs: int
    running_jobs: int
    datasets: int
    stored_bytes: int
    uploads_per_minute: int
    own: frozenset = frozenset()

    def source(self, name: str) -> str:
        """Where limit ``name`` comes from, for a refusal's message."""
        if name in self.own:
            return f"this tenant's quota {name}={getattr(self, name)} (qshape tenants quota)"
        setting = LIMIT_SETTINGS[name]
        return f"{_VARIABLE[setting]}={getattr(self, name)}"


def limits_of(db: Database, settings: Settings, tenant_id: str) -> Limits:
    """The limits that hold for ``tenant_id``: its own where set, else the settings'."""
    row = repository.tenant_quota(db, tenant_id)
    values, own = {}, set()
    for name, setting in LIMIT_SETTINGS.items():
        mine = None if row is None else getattr(row, name)
        values[name] = getattr(settings, setting) if mine is None else mine
        if mine is not None:
            own.add(name)
    return Limits(**values, own=frozenset(own))


def set_limits(db: Database, tenant_id: str, **values: Optional[int]) -> None:
    """Set the tenant's own limits: ``name=N`` (0: no limit), ``name=None`` back to the setting;
    limits not named keep what they were."""
    unknown = sorted(set(values) - set(LIMIT_SETTINGS))
    if unknown:
        raise ValueError(f"unknown limit(s) {', '.join(unknown)}; known: {', '.join(LIMIT_SETTINGS)}")
    for name, value in values.items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise ValueError(f"{name} must be a non-negative integer (0: no limit), got {value!r}")
    with db.session() as s:
        row = s.get(TenantQuota, tenant_id)
        if row is None:
            row = TenantQuota(tenant_id=tenant_id)
            s.add(row)
        for name, value in values.items():
            setattr(row, name, value)
        if all(getattr(row, f) is None for f in LIMIT_SETTINGS):
            s.delete(row)
        s.commit()


def check_active_jobs(db: Database, settings: Settings, tenant_id: str) -> None:
    """429 when the tenant already has as many jobs queued or running as it may: one tenant's burst
    cannot fill the queue ahead of everyone else's jobs without bound."""
    limits = limits_of(db, settings, tenant_id)
    cap = limits.active_jobs
    if not cap:
        return
    active = repository.count_active_jobs(db, tenant_id)
    if active >= cap:
        raise ApiError(429, f"jobs: this tenant has {active} jobs queued or running, the most it may have "
                            f"({limits.source('active_jobs')}); retry when one has ended",
                       [field("jobs", "too many active jobs", "rate_limited")], headers={"Retry-After": "10"})


def check_upload_rate(db: Database, settings: Settings, tenant_id: str, limits: Limits | None = None) -> None:
    """429 (before the body is read) when the tenant created as many datasets in the last minute as
    it may; ``Retry-After`` says when the oldest of them leaves the window.  ``limits``:
    :func:`limits_of`, when the caller has read them already (one upload checks several times)."""
    limits = limits or limits_of(db, settings, tenant_id)
    cap = limits.uploads_per_minute
    if not cap:
        return
    since = utcnow() - timedelta(seconds=60)
    recent = repository.dataset_upload_times(db, tenant_id, since)
    if len(recent) >= cap:
        wait = max(1, int((recent[0] - since).total_seconds()) + 1)
        raise ApiError(429, f"file: this tenant created {len(recent)} datasets in the last minute, the most it may "
                            f"({limits.source('uploads_per_minute')}); retry in {wait} s",
                       [field("file", "too many uploads", "rate_limited")], headers={"Retry-After": str(wait)})


def check_storage(db: Database, settings: Settings, tenant_id: str, incoming_bytes: int = 0,
                  limits: Limits | None = None) -> None:
    """413 when one more dataset (of ``incoming_bytes``) would pass the tenant's stored datasets or
    bytes; delete datasets to make room."""
    limits = limits or limits_of(db, settings, tenant_id)
    if not (limits.datasets or limits.stored_bytes):
        return
    count, stored = repository.dataset_storage(db, tenant_id)
    if limits.datasets and count + 1 > limits.datasets:
        raise ApiError(413, f"file: this tenant stores {count} datasets, the most it may ({limits.source('datasets')}); "
                            f"delete one first",
                       [field("file", "too many datasets", "quota_exceeded")])
    if limits.stored_bytes and stored + incoming_bytes > limits.stored_bytes:
        raise ApiError(413, f"file: this upload of {incoming_bytes} bytes would bring the tenant's datasets to "
                            f"{stored + incoming_bytes} bytes, beyond {limits.source('stored_bytes')}; delete datasets first",
                       [field("file", "storage quota exceeded", "quota_exceeded")])


def usage_of(db: Database, tenant_id: str) -> dict:
    """What the tenant holds and runs now, beside its limits (``qshape tenants list``)."""
    count, stored = repository.dataset_storage(db, tenant_id)
    states = repository.active_job_counts(db, tenant_id)
    recent = repository.count_datasets_since(db, tenant_id, utcnow() - timedelta(seconds=60))
    return {"active_jobs": sum(states.values()), "running_jobs": states.get("running", 0), "datasets": count,
            "stored_bytes": int(stored), "uploads_per_minute": recent}

