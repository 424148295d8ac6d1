"""The job state machine: every change of a job's state goes through this module.

States: ``queued -> running -> succeeded | failed``, and ``queued | running -> cancelled``.

Exactly-once under redelivery (Celery acknowledges late, so a message can arrive twice):

* :func:`claim` starts an attempt only if the job is ``queued``, or ``running`` with a heartbeat
  older than the lease (its worker died).  It is a compare-and-set on ``(state, attempt)``, so of
  two deliveries racing for a job exactly one wins; the loser drops its message.

Fair scheduling between tenants: a message is a ticket for one run, not a pointer to one job.  A
delivery restarts the job it names if that job's worker died; otherwise it runs the queued job
that is due (:func:`next_queued`): of the tenant with the fewest running jobs, then the one served
least recently, its oldest.  Tenant A's forty queued jobs then delay tenant B's one by at most one
job per worker, not by forty.  Every job still gets a run: each job put in the queue publishes a
message, and each delivery takes at most one queued job.
* The running attempt renews its lease (:func:`heartbeat`, :func:`report_progress`); both are
  conditional on ``attempt`` and ``state = running``, so an attempt learns at once that it was
  cancelled or taken over and stops.
* :func:`finish` sets the final state by compare-and-set on the attempt: a superseded or
  cancelled attempt can never finish the job, and a job finishes once.
* :func:`reap` recovers what no message will: jobs whose publish failed, and running jobs whose
  worker died after its message was gone; it publishes them again (any duplicate is harmless).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Optional

from sqlalchemy import and_, func, or_, select, update
from sqlalchemy.orm import aliased

from . import repository
from .db import ACTIVE_STATES, Database, Job, TenantQuota, utcnow

__all__ = ["Claim", "claim", "next_queued", "queued_of", "heartbeat", "report_progress", "finish", "release", "cancel", "mark_dispatched", "reap", "state_of",
           "running_on"]


@dataclass(frozen=True)
class Claim:
    job_id: str
    attempt: int
    started_at: datetime
    spec: dict
    dataset_id: str
    tenant_id: str


def _cas(db: Database, job_id: str, where, values: dict) -> bool:
    with db.session() as s:
        res = s.execute(update(Job).where(Job.id == job_id, *where).values(**values).execution_options(synchronize_session=False))
        s.commit()
        return res.rowcount == 1


def state_of(db: Database, job_id: str) -> Optional[str]:
    with db.session() as s:
        return s.execute(select(Job.state).where(Job.id == job_id)).scalar_one_or_none()


def claim(db: Database, job_id: str, worker: str, lease_seconds: float, max_attempts: int,
          max_running: int = 0) -> tuple[Optional[Claim], str]:
    """Start an attempt for a delivery of ``job_id``'s message: (Claim, "claimed") or (None, why not).

    ``job_id`` itself when its worker died (running, lease expired); otherwise the queued job that
    is due by fairness (:func:`next_queued`), which may be ``job_id``.  Two deliveries racing for
    one job: the compare-and-set lets one win, the other takes the next due job.  ``max_running``
    (> 0): a tenant with that many running jobs has none due until one ends."""
    with db.session() as s:
        job = s.get(Job, job_id)
        named = None if job is None else (job.state, job.attempt, job.heartbeat_at)
    now = utcnow()
    if named is not None and named[0] == "running" and (named[2] is None or named[2] <= now - timedelta(seconds=lease_seconds)):
        if named[1] >= max_attempts:
            _fail_lost(db, job_id, named[1], now)
        else:
            taken = _start(db, job_id, "running", named[1], worker)
            if taken is not None:
                return taken, "claimed"
    for _ in range(8):  # each round loses only to a delivery that started a job
        due = next_queued(db, max_running)
        if due is None:
            return None, "no job is queued"
        taken = _start(db, due[0], "queued", due[1], worker)
        if taken is not None:
            return taken, "claimed"
    return None, "claimed by other deliveries"


def next_queued(db: Database, max_running: int = 0) -> Optional[tuple[str, int]]:
    """(id, attempt) of the queued job due next: the tenant with the fewest running jobs first,
    then the tenant whose last start is the oldest (never started first), then the oldest job;
    none of a tenant already running as many jobs as it may: its own ``running_jobs`` quota
    (:class:`service.db.TenantQuota`) where set, else ``max_running`` (0: no limit)."""
    other = aliased(Job)
    running = select(func.count()).where(other.tenant_id == Job.tenant_id, other.state == "running").scalar_subquery()
    last_start = select(func.max(other.started_at)).where(other.tenant_id == Job.tenant_id).scalar_subquery()
    own = select(TenantQuota.running_jobs).where(TenantQuota.tenant_id == Job.tenant_id).scalar_subquery()
    cap = func.coalesce(own, max_running)
    due = select(Job.id, Job.attempt).where(Job.state == "queued", or_(cap <= 0, running < cap))
    with db.session() as s:
        row = s.execute(due.order_by(running, last_start.asc().nulls_first(), Job.created_at, Job.id).limit(1)).first()
    return None if row is None else (row[0], row[1])


def queued_of(db: Database, tenant_id: str) -> Optional[str]:
    """The oldest queued job of a tenant, if any."""
    return repository.oldest_queued_job(db, tenant_id)


def _start(db: Database, job_id: str, state: str, attempt: int, worker: str) -> Optional[Claim]:
    """Compare-and-set ``job_id`` from (state, attempt) to a new running attempt of ``worker``."""
    now = utcnow()
    with db.session() as s:
        job = s.get(Job, job_id)
        if job is None or (job.state, job.attempt) != (state, attempt):
            return None
        created_at, queue_seconds = job.created_at, job.queue_seconds
        spec, dataset_id, tenant_id = job.spec, job.dataset_id, job.tenant_id
    values = {
        "state": "running",
        "attempt": attempt + 1,
        "worker": worker,
        "heartbeat_at": now,
        "started_at": now,
        "error": None,
        "progress_stage": "starting",
        "progress_iteration": None,
    }
    if queue_seconds is None:
        values["queue_seconds"] = (now - created_at).total_seconds()
    if not _cas(db, job_id, [Job.state == state, Job.attempt == attempt], values):
        return None
    return Claim(job_id, attempt + 1, now, spec, dataset_id, tenant_id)


def _fail_lost(db: Database, job_id: str, attempt: int, now: datetime) -> bool:
    return _cas(
        db,
        job_id,
        [Job.state == "running", Job.attempt == attempt],
        {
            "state": "failed",
            "finished_at": now,
            "error": f"the worker running this job was lost {attempt} times (killed or out of memory); giving up",
        },
    )


def running_on(db: Database, worker: str) -> list[Claim]:
    """The running attempts of the worker process ``worker`` (``host/pid``): one, or none."""
    with db.session() as s:
        jobs = s.execute(select(Job).where(Job.state == "running", Job.worker == worker)).scalars().all()
        return [Claim(j.id, j.attempt, j.started_at, j.spec, j.dataset_id, j.tenant_id) for j in jobs]


def _mine(c: Claim):
    return [Job.attempt == c.attempt, Job.state == "running"]


def heartbeat(db: Database, c: Claim) -> bool:
    """Renew the lease; False when the attempt is no longer the job's running attempt."""
    return _cas(db, c.job_id, _mine(c), {"heartbeat_at": utcnow()})


def report_progress(db: Database, c: Claim, fraction: float, stage: str, iteration: Optional[int]) -> bool:
    return _cas(
        db,
        c.job_id,
        _mine(c),
        {"heartbeat_at": utcnow(), "progress_fraction": float(fraction), "progress_stage": stage, "progress_iteration": iteration},
    )


def finish(db: Database, c: Claim, state: str, *, error: str | None = None, artifacts_path: str | None = None,
           n_components: int | None = None) -> bool:
    """Set the final state of the attempt ``c`` (succeeded or failed); False if it was superseded."""
    assert state in ("succeeded", "failed")
    now = utcnow()
    values = {
        "state": state,
        "finished_at": now,
        "run_seconds": (now - c.started_at).total_seconds(),
        "error": error,
        "heartbeat_at": now,
    }
    if state == "succeeded":
        values.update(artifacts_path=artifacts_path, n_components=n_components, progress_fraction=1.0, progress_stage="done")
    return _cas(db, c.job_id, _mine(c), values)


def release(db: Database, c: Claim) -> bool:
    """Give a running attempt back to the queue (worker shutting down); the next claim restarts it."""
    return _cas(db, c.job_id, _mine(c), {"state": "queued", "worker": None, "heartbeat_at": None, "dispatched_at": None,
                                         "progress_stage": "requeued"})


def cancel(db: Database, job_id: str, tenant_id: str) -> tuple[bool, Optional[str]]:
    """Cancel a queued or running job: (done, state before). A running attempt stops at its next progress call."""
    state = repository.job_state(db, tenant_id, job_id)
    if state is None:
        return False, None
    if state not in ACTIVE_STATES:
        return False, state
    ok = _cas(db, job_id, [repository.owned(Job, tenant_id), Job.state.in_(tuple(ACTIVE_STATES))],
              {"state": "cancelled", "finished_at": utcnow()})
    if ok:
        return True, state
    return False, state_of(db, job_id)


def mark_dispatched(db: Database, job_id: str) -> None:
    _cas(db, job_id, [], {"dispatched_at": utcnow()})


def reap(db: Database, lease_seconds: float, max_attempts: int, redispatch_seconds: float) -> list[str]:
    """Jobs that need a message again (each marked dispatched now); fails those lost too often.

    A queued job never marked as published is taken as unpublished one lease after its creation
    (the API marks it right after publishing); a queued one published ``redispatch_seconds`` ago
    and still queued is published again (its message may be lost); a running one whose lease
    expired is published again unless it was within the last lease.
    """
    now = utcnow()
    grace_seconds = lease_seconds
    stale = now - timedelta(seconds=lease_seconds)
    with db.session() as s:
        rows = s.execute(
            select(Job.id, Job.state, Job.attempt, Job.dispatched_at).where(
                or_(
                    and_(Job.state == "queued", Job.dispatched_at.is_(None), Job.created_at < now - timedelta(seconds=grace_seconds)),
                    and_(Job.state == "queued", Job.dispatched_at < now - timedelta(seconds=redispatch_seconds)),
                    and_(Job.state == "running", or_(Job.heartbeat_at.is_(None), Job.heartbeat_at < stale)),
                )
            )
        ).all()
    todo = []
    for job_id, state, attempt, dispatched_at in rows:
        if state == "running":
            if attempt >= max_attempts:
                _fail_lost(db, job_id, attempt, now)
                continue
            if dispatched_at is not None and dispatched_at > stale:
                continue  # published again recently; give that message time to arrive
        where = [Job.state == state, Job.attempt == attempt]
        where.append(Job.dispatched_at.is_(None) if dispatched_at is None else Job.dispatched_at == dispatched_at)
        if _cas(db, job_id, where, {"dispatched_at": now}):
            todo.append(job_id)
    return todo
