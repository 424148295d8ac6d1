"""What a job runs: claim it, load its dataset, run the pipeline, publish artifacts, finish it.

The task body is :meth:`Runtime.execute`; ``worker.celery_app`` registers it as the Celery task
``qshape.run_job``.  It is idempotent and safe to redeliver (see :mod:`service.lifecycle`): a
delivery that finds no job to claim drops its message; an attempt that learns it was cancelled,
taken over or is being shut down stops at its next progress call; the final state is a
compare-and-set on the attempt, so a job ends exactly once.

``decompose`` (the same function ``qshape decompose`` runs) writes into a local staging folder
that is published as a whole (renamed into place, or uploaded to the object store under the
attempt's own prefix) only when complete, and the job record points at it only when it succeeded.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import contextmanager
from typing import Optional

from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy.exc import InterfaceError, OperationalError

from qcore.io import load_sequence
from service import lifecycle, quotas, retention
from service.callbacks import Deliverer
from service.db import Database, Dataset
from service.jobspec import DecompositionSpec
from service.logs import bind, log_event
from service.settings import Settings
from service.store import open_store
from service.views import job_out

from .pipeline import dataset_name, decompose

__all__ = ["Runtime", "TASK_NAME", "JobStopped", "JobCancelled", "LeaseLost", "WorkerShutdown", "JobTimedOut", "Reporter"]

TASK_NAME = "qshape.run_job"

log = logging.getLogger("qshape.worker")


class JobStopped(Exception):
    """The attempt must stop without finishing the job."""


class JobCancelled(JobStopped):
    pass


class LeaseLost(JobStopped):
    pass


class WorkerShutdown(JobStopped):
    pass


class JobTimedOut(Exception):
    """The attempt ran past ``QSHAPE_JOB_SOFT_TIME_LIMIT``: the job fails (run again, it would time out again)."""

    def __init__(self, seconds: float):
        super().__init__(f"exceeded the time limit of {seconds:g} s")


class Reporter:
    """The ``progress(stage, fraction, iteration)`` callback of one attempt.

    Writes progress (at most every ``interval`` seconds, and at every change of stage) and renews
    the lease; raises :class:`JobStopped` when the job was cancelled or taken over, or when the
    worker is shutting down, and :class:`JobTimedOut` once ``time_limit`` seconds have passed
    (in every pool, the embedded worker's too; Celery's own soft limit interrupts a prefork
    worker's stages that report nothing).  :meth:`heartbeating` renews the lease from a thread
    during long stages that report nothing.
    """

    def __init__(self, db: Database, claim: lifecycle.Claim, interval: float, shutdown: threading.Event | None = None,
                 time_limit: float | None = None):
        self.db, self.claim, self.interval, self.shutdown = db, claim, interval, shutdown
        self.time_limit = time_limit
        self._deadline = float("inf") if time_limit is None else time.monotonic() + time_limit
        self._stopped: Optional[type[JobStopped]] = None
        self._why = ""
        self._last = float("-inf")
        self._stage: Optional[str] = None
        self._fraction = 0.0

    def __call__(self, stage: str, fraction: float, iteration: Optional[int] = None) -> None:
        self.check()
        now = time.monotonic()
        if stage != self._stage or now - self._last >= self.interval:
            fraction = max(float(fraction), self._fraction)
            if not lifecycle.report_progress(self.db, self.claim, fraction, stage, iteration):
                self._lost()
            self._last, self._stage, self._fraction = now, stage, fraction

    def check(self) -> None:
        if self._stopped is not None:
            raise self._stopped(self._why)
        if self.shutdown is not None and self.shutdown.is_set():
            raise WorkerShutdown("worker shutting down")
        if time.monotonic() >= self._deadline:
            raise JobTimedOut(self.time_limit)

    def _lost(self) -> None:
        self._mark_lost()
        raise self._stopped(self._why)

    def _mark_lost(self) -> None:
        state = lifecycle.state_of(self.db, self.claim.job_id)
        if state == "cancelled":
            self._stopped, self._why = JobCancelled, "cancelled"
        else:
            self._stopped, self._why = LeaseLost, f"attempt {self.claim.attempt} superseded (job is {state})"

    @contextmanager
    def heartbeating(self, period: float):
        done = threading.Event()

        def beat():
            while not done.wait(period):
                try:
                    if not lifecycle.heartbeat(self.db, self.claim):
                        self._mark_lost()
                        return
                except Exception:  # a database hiccup: the lease is renewed at the next beat
                    log.warning("heartbeat failed", exc_info=True)

        thread = threading.Thread(target=beat, name=f"heartbeat-{self.claim.job_id}", daemon=True)
        thread.start()
        try:
            yield self
        finally:
            done.set()
            thread.join(timeout=5)


def describe_error(exc: BaseException) -> str:
    """The error message a user sees: qcore's ValueErrors and time limits as they are, anything else with its type."""
    if isinstance(exc, (ValueError, JobTimedOut)):
        return str(exc)
    if isinstance(exc, MemoryError):
        return "out of memory while computing this job"
    return f"internal error: {type(exc).__name__}: {exc}"


class Runtime:
    """The database, store and settings a worker process runs jobs with."""

    def __init__(self, settings: Settings, celery_app=None):
        self.settings = settings
        self.celery = celery_app
        self.db = Database(settings.resolved_database_url)
        self.store = open_store(settings)
        self._orphans_swept = float("-inf")  # monotonic time of the last sweep_unpublished
        if settings.store_url and not settings.embedded:
            # this process's own scratch folder (no other host shares it): what a process killed
            # here left (a staging folder, a downloaded dataset), before this one writes anything
            try:
                self.store.clean_tmp()
            except OSError:
                log.warning("cleaning the scratch folder failed", exc_info=True)
        self.shutdown = threading.Event()  # set by the embedded worker before it stops
        self.callbacks = Deliverer(self.db, settings, self._job_json)

    def _job_json(self, job) -> dict:
        """A job as GET /v1/jobs/{id} answers it: the body of its callback."""
        return job_out(job, self).model_dump(mode="json")

    # ------------------------------------------------------------------ publishing
    def dispatch(self, job_id: str) -> bool:
        """Publish a message for ``job_id``; False (and logged) when the broker is unreachable."""
        try:
            self.celery.send_task(
                TASK_NAME,
                args=[job_id],
                queue=self.settings.queue,
                retry=True,
                retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 1.0},
            )
        except Exception as exc:
            log_event(log, "dispatch_failed", logging.WARNING, job_id=job_id, error=str(exc))
            return False
        lifecycle.mark_dispatched(self.db, job_id)
        return True

    def queue_is_empty(self) -> bool:
        """Whether the broker holds no message at all in the job queue: none counted, or no such
        queue (a Redis restarted without persistence forgets the declaration too); False when it
        cannot say (unreachable)."""
        from amqp.exceptions import ChannelError

        try:
            with self.celery.connection_for_read() as conn:
                _, count, _ = conn.default_channel.queue_declare(queue=self.settings.queue, passive=True)
                return int(count) == 0
        except ChannelError as exc:
            return str(getattr(exc, "reply_code", "")) == "404"  # NOT_FOUND: no such queue
        except Exception:
            return False

    def reap_once(self) -> None:
        """One pass of the reaper (:func:`service.lifecycle.reap`).  A queued job is published again
        after ``redispatch_seconds``, or after one lease when the broker's queue holds no message
        at all: then queued jobs have none (a broker restarted without persistence, a purge), and
        waiting ten minutes would only idle them.  A duplicate message is harmless (the claim)."""
        s = self.settings
        try:
            window = s.lease_seconds if self.queue_is_empty() else s.redispatch_seconds
            for job_id in lifecycle.reap(self.db, s.lease_seconds, s.max_attempts, window):
                log_event(log, "job_redispatched", job_id=job_id)
                self.dispatch(job_id)
        except Exception:
            log.warning("reaper pass failed", exc_info=True)
        try:
            retention.sweep(self.db, self.store)  # what expired: records and files together
        except Exception:
            log.warning("retention sweep failed", exc_info=True)
        grace = s.s3_orphan_seconds
        if s.store_url and time.monotonic() - self._orphans_swept >= min(300.0, grace):
            self._orphans_swept = time.monotonic()  # a listing of the whole store: not every pass
            try:
                retention.sweep_unpublished(self.db, self.store, grace)
            except Exception:
                log.warning("sweep of unpublished objects failed", exc_info=True)
        self.callbacks.kick()  # POST the callbacks of jobs that ended (a thread of its own)

    # ------------------------------------------------------------------ the task body
    def execute(self, message_job_id: str, worker: str) -> str:
        """Run the job a delivery of ``message_job_id``'s message claims (:func:`service.lifecycle.claim`:
        that job if its worker died, else the queued job due by fairness between tenants)."""
        s = self.settings
        claim, why = lifecycle.claim(self.db, message_job_id, worker, s.lease_seconds, s.max_attempts, s.tenant_running_jobs)
        if claim is None:
            with bind(job_id=message_job_id):
                log_event(log, "job_skipped", reason=why, worker=worker)
            return "skipped"
        with bind(job_id=claim.job_id):
            return self._execute(claim, worker)

    def _execute(self, claim: lifecycle.Claim, worker: str) -> str:
        s, job_id = self.settings, claim.job_id
        with bind(attempt=claim.attempt, tenant_id=claim.tenant_id):
            log_event(log, "job_started", worker=worker, method=claim.spec.get("method"))
            reporter = Reporter(self.db, claim, s.progress_interval, self.shutdown, s.job_soft_time_limit)
            staging = self.store.staging_dir(job_id, claim.attempt)
            try:
                with reporter.heartbeating(period=max(s.lease_seconds / 4, 0.05)):
                    sequence, filename = self._load(claim)
                    reporter("loaded", 0.0, None)
                    result = decompose(sequence, DecompositionSpec(**claim.spec), staging, reporter,
                                       name=dataset_name(filename), figures=False)
                    reporter.check()
                    published = self.store.publish(staging, job_id, claim.attempt)
            except JobStopped as stop:
                self.store.discard(staging)
                if isinstance(stop, WorkerShutdown) and lifecycle.release(self.db, claim):
                    self.dispatch(job_id)
                    log_event(log, "job_requeued", reason=str(stop))
                    return "requeued"
                log_event(log, "job_stopped", reason=str(stop))
                return "stopped"
            except (OperationalError, InterfaceError):
                # the database went away mid-job: not the job's fault.  The task puts its message back
                # (worker.celery_app); the next delivery finds this attempt's lease and skips, and the
                # reaper publishes the job again once the lease has expired
                self.store.discard(staging)
                raise
            except Exception as exc:
                self.store.discard(staging)
                if isinstance(exc, SoftTimeLimitExceeded):  # Celery's soft limit (prefork), the same setting
                    exc = JobTimedOut(s.job_soft_time_limit)
                message = describe_error(exc)
                expected = isinstance(exc, (ValueError, JobTimedOut))
                log.log(logging.INFO if expected else logging.ERROR, "job_failed", exc_info=not expected,
                        extra={"fields": {"error": message}})
                if lifecycle.finish(self.db, claim, "failed", error=message):
                    log_event(log, "job_finished", state="failed")
                    self._after_finish(claim)
                    return "failed"
                return "superseded"
            if lifecycle.finish(self.db, claim, "succeeded", artifacts_path=published, n_components=int(result["n_components"])):
                log_event(log, "job_finished", state="succeeded", fit_seconds=result["timings"].get("fit_seconds"))
                self._after_finish(claim)
                return "succeeded"
            self.store.discard(published)
            log_event(log, "job_superseded")
            return "superseded"

    def fail_killed(self, worker: str) -> None:
        """Celery killed the process ``worker`` at the hard time limit (``QSHAPE_JOB_TIME_LIMIT``):
        fail the job it was running, so that the reaper does not run it again, and drop its staging."""
        for claim in lifecycle.running_on(self.db, worker):
            for partial in self.store.tmp.glob(f"job-{claim.job_id}-a{claim.attempt}~*"):  # its staging_dir
                self.store.discard(partial)
            with bind(job_id=claim.job_id, attempt=claim.attempt):
                if lifecycle.finish(self.db, claim, "failed", error=str(JobTimedOut(self.settings.resolved_job_time_limit))):
                    log_event(log, "job_finished", logging.WARNING, state="failed", reason="hard time limit")
                    self._after_finish(claim)

    def _after_finish(self, claim: lifecycle.Claim) -> None:
        """A job ended: POST its callback, and where the tenant's running jobs are capped
        (QSHAPE_TENANT_RUNNING_JOBS or its own quota) publish a message for a queued job of its
        tenant (a delivery that found only capped tenants' jobs dropped its message)."""
        self.callbacks.kick()
        if quotas.limits_of(self.db, self.settings, claim.tenant_id).running_jobs:
            waiting = lifecycle.queued_of(self.db, claim.tenant_id)
            if waiting is not None:
                self.dispatch(waiting)

    def _load(self, claim: lifecycle.Claim):
        """The job's mesh sequence and its dataset's uploaded file name."""
        with self.db.session() as session:
            dataset = session.get(Dataset, claim.dataset_id)
            path = None if dataset is None else dataset.path
            filename = None if dataset is None else dataset.filename
        if path is None:
            raise ValueError(f"dataset {claim.dataset_id} was deleted before the job ran")
        with self.store.local_copy(path) as local:
            return load_sequence(local, self.settings.limits()), filename
