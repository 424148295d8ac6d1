"""A job as the API answers it (``GET /v1/jobs/{id}``), and as its callback carries it.

Here rather than in :mod:`service.routes.jobs` because the worker sends the same body to a job's
callback URL (:class:`service.callbacks.Deliverer`) without importing a route.
"""

from __future__ import annotations

from typing import Optional

from . import callbacks, retention
from .db import Job
from .figures import artifact_names
from .routes.common import aware
from .schemas import CallbackAttemptOut, CallbackOut, JobOut, Progress, Timings

__all__ = ["job_out"]


def job_out(job: Job, svc) -> JobOut:
    """The answer for ``job``; ``svc`` is anything with the ``db`` and ``store`` the job lives in
    (the API's :class:`service.deps.Services`, the worker's :class:`worker.tasks.Runtime`)."""
    artifacts = []
    if job.state == "succeeded" and job.artifacts_path:  # the figures too, drawn or still to draw (service.figures)
        artifacts = artifact_names(svc.store, job)
    return JobOut(
        id=job.id, dataset_id=job.dataset_id, method=job.method, state=job.state,
        progress=Progress(fraction=min(max(job.progress_fraction or 0.0, 0.0), 1.0), stage=job.progress_stage,
                          iteration=job.progress_iteration),
        error=job.error,
        timings=Timings(created_at=aware(job.created_at), started_at=aware(job.started_at), finished_at=aware(job.finished_at),
                        queue_seconds=job.queue_seconds, run_seconds=job.run_seconds),
        attempts=job.attempt, spec=job.spec, n_components=job.n_components, artifacts=artifacts,
        callback=_callback_out(svc, job.id), expires_at=aware(retention.expiry_of(svc.db, "job", job.id)),
    )


def _callback_out(svc, job_id: str) -> Optional[CallbackOut]:
    callback, attempts = callbacks.attempts_of(svc.db, job_id)
    if callback is None:
        return None
    return CallbackOut(url=callback.url, state=callback.state, attempts=[
        CallbackAttemptOut(at=aware(a.at), status=a.status, error=a.error, seconds=a.seconds) for a in attempts])
