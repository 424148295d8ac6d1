"""The job state machine: every change of a job's state goes through this module.

States: ``queued -> running -> succeeded | failed``, and ``queued | running -> cancelled``.

Exactly-once under redelivery (Celery acknowledges late, so a message can arrive twice):

* :func:`claim` starts an attempt only if the job is ``queued``, or ``running`` with a heartbeat
  older than the lease (its worker died).  It is a compare-and-set on ``(state, attempt)``, so of
  two deliveries racing for a job exactly one wins; the loser drops its message.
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

from sqlalchemy import and_, or_, select, update

from .db import ACTIVE_STATES, TERMINAL_STATES, Database, Job, utcnow

__all__ = ["Claim", "claim", "heartbeat", "report_progress", "finish", "release", "cancel", "mark_dispatched", "reap", "state_of"]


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


def claim(db: Database, job_id: str, worker: str, lease_seconds: float, max_attempts: int) -> tuple[Optional[Claim], str]:
    """Start a new attempt of ``job_id`` for ``worker``: (Claim, "claimed") or (None, why not)."""
    with db.session() as s:
        job = s.get(Job, job_id)
        if job is None:
            return None, "no such job"
        state, attempt, heartbeat_at = job.state, job.attempt, job.heartbeat_at
        created_at, queue_seconds = job.created_at, job.queue_seconds
        spec, dataset_id, tenant_id = job.spec, job.dataset_id, job.tenant_id
    now = utcnow()
    if state in TERMINAL_STATES:
        return None, f"already {state}"
    if state == "running":
        if heartbeat_at is not None and heartbeat_at > now - timedelta(seconds=lease_seconds):
            return None, "running elsewhere with a live lease"
        if attempt >= max_attempts:
            _fail_lost(db, job_id, attempt, now)
            return None, "failed: worker lost too often"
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
        return None, "claimed by another delivery"
    return Claim(job_id, attempt + 1, now, spec, dataset_id, tenant_id), "claimed"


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
    with db.session() as s:
        state = s.execute(select(Job.state).where(Job.id == job_id, Job.tenant_id == tenant_id)).scalar_one_or_none()
    if state is None:
        return False, None
    if state not in ACTIVE_STATES:
        return False, state
    ok = _cas(db, job_id, [Job.tenant_id == tenant_id, Job.state.in_(tuple(ACTIVE_STATES))],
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
