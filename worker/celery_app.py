"""The Celery app: one per :class:`~service.settings.Settings`, the same for API, workers and embedded mode.

``make_celery(settings)`` configures delivery for retry-safe tasks (Celery's guidance for
idempotent tasks): messages are acknowledged after the task ran (``acks_late``), requeued when
the worker process dies (``reject_on_worker_lost``), prefetched one at a time, and on Redis
redelivered after a short, configurable visibility timeout.  The job lease in the database
(:mod:`service.lifecycle`) makes the resulting duplicates harmless.  A worker bootstep runs the
reaper (:func:`service.lifecycle.reap`) every half lease.

Time limits (:class:`JobTask`): past ``QSHAPE_JOB_SOFT_TIME_LIMIT`` an attempt fails its job with
"exceeded the time limit of N s" (the job's progress calls check the deadline in every pool,
Celery's soft limit interrupts a prefork process between them); a prefork process still running
at ``QSHAPE_JOB_TIME_LIMIT`` is killed, its job failed by :class:`JobRequest`.  Either way the
message is acknowledged, so a job that times out is not delivered again.

``celery -A worker.celery_app worker`` works too: the module attribute ``app`` is built lazily
from the environment (``QSHAPE_*``), as ``qshape worker`` does.
"""

from __future__ import annotations

import logging
import os
import socket
import time

from celery import Celery, Task, bootsteps
from celery.exceptions import Reject
from celery.signals import setup_logging
from celery.worker.request import Request
from sqlalchemy.exc import InterfaceError, OperationalError

from service.settings import Settings

from .tasks import TASK_NAME, Runtime

__all__ = ["make_celery", "worker_name", "JobTask", "JobRequest", "RETRY_MAX_SECONDS"]

#: the longest wait between two tries of a job whose database was unreachable: a job starts at
#: most this long after the database is back (one query every few seconds costs an outage nothing)
RETRY_MAX_SECONDS = 8
#: consecutive database failures after which a worker stops putting messages back (about 3 minutes;
#: the reaper publishes the jobs again once the database answers)
MAX_REQUEUES = 25

_outage = {"failures": 0}  # consecutive database failures of this worker process

log = logging.getLogger("qshape.worker")


@setup_logging.connect(weak=False)
def _keep_our_logging(**_kwargs):
    """Connected so that Celery leaves logging alone: ``service.logs.configure`` set it up."""


class Reaper(bootsteps.StartStopStep):
    """Re-publishes jobs whose message was lost and fails jobs that keep killing their worker."""

    requires = {"celery.worker.components:Timer"}

    def __init__(self, worker, **kwargs):
        super().__init__(worker, **kwargs)
        self.tref = None

    def start(self, worker):
        runtime: Runtime = worker.app.qshape_runtime
        runtime.reap_once()
        self.tref = worker.timer.call_repeatedly(max(runtime.settings.lease_seconds / 2, 0.5), runtime.reap_once)

    def stop(self, worker):
        if self.tref is not None:
            self.tref.cancel()
            self.tref = None


def worker_name(hostname: str | None, pid: int | None = None) -> str:
    """``host/pid`` of the process running a job (this one by default): the job row's ``worker``."""
    return f"{hostname or socket.gethostname()}/{pid or os.getpid()}"


class JobRequest(Request):
    """A delivery of the job task as the worker's main process sees it: when the pool kills the
    process running it at the hard time limit, the job that process claimed is failed here."""

    def on_timeout(self, soft, timeout):
        super().on_timeout(soft, timeout)
        if not soft and self.worker_pid:
            try:
                self.task.app.qshape_runtime.fail_killed(worker_name(self.hostname, self.worker_pid))
            except Exception:  # the database is away: the lease expires and the reaper takes the job
                log.warning("could not fail the job of a process killed at the time limit", exc_info=True)


class JobTask(Task):
    """The job task: acknowledged late, requeued when its worker is lost, acknowledged at a time
    limit (the job has failed then); :func:`make_celery` sets the limits from the settings."""

    Request = JobRequest
    acks_late = True
    reject_on_worker_lost = True
    acks_on_timeout = True


def make_celery(settings: Settings) -> Celery:
    app = Celery("qshape", broker=settings.resolved_broker_url, set_as_current=False)
    conf = {
        "task_acks_late": True,
        # a prefork child loads the compiled kernels before it reports alive (qshape worker, qcore.warmup)
        "worker_proc_alive_timeout": 60.0,
        "task_reject_on_worker_lost": True,
        "task_acks_on_failure_or_timeout": True,
        "worker_prefetch_multiplier": 1,
        "task_ignore_result": True,
        "task_default_queue": settings.queue,
        "task_serializer": "json",
        "accept_content": ["json"],
        "broker_connection_retry_on_startup": True,
        "broker_connection_timeout": 5,
        "worker_hijack_root_logger": False,
        "worker_redirect_stdouts": False,
        "worker_send_task_events": False,
        "worker_cancel_long_running_tasks_on_connection_loss": False,
        "worker_enable_remote_control": not settings.embedded,
    }
    if settings.embedded:
        from . import embedded  # noqa: F401  (registers the broker URL scheme)
    else:
        vt = settings.visibility_timeout
        conf["broker_transport_options"] = {
            "visibility_timeout": vt,
            "unacked_restore_interval": max(1, int(min(10.0, vt / 2))),
            "unacked_restore_throttle": 1,
        }
        if settings.broker_key_prefix:
            conf["broker_transport_options"]["global_keyprefix"] = settings.broker_key_prefix
    app.conf.update(conf)
    runtime = Runtime(settings, app)
    app.qshape_runtime = runtime

    @app.task(name=TASK_NAME, bind=True, base=JobTask, shared=False,
              soft_time_limit=settings.job_soft_time_limit, time_limit=settings.resolved_job_time_limit)
    def run_job(self, job_id: str) -> str:
        try:
            result = runtime.execute(job_id, worker=worker_name(self.request.hostname))
        except (OperationalError, InterfaceError) as exc:
            # the database is unreachable (an outage, a restart): the job must not be lost with this
            # message.  Wait (1, 2, 4, 8, 8 ... s over consecutive failures; nothing else could run
            # meanwhile) and put the message back in the queue, to be claimed again; the claim's
            # compare-and-set keeps a redelivery harmless
            _outage["failures"] += 1
            if _outage["failures"] > MAX_REQUEUES:  # not an outage any more (a broken database?): let it fail;
                raise                              # the job's record is untouched, the reaper publishes it again
            time.sleep(min(RETRY_MAX_SECONDS, 2 ** (_outage["failures"] - 1)))
            raise Reject(exc, requeue=True) from None
        _outage["failures"] = 0
        return result

    app.steps["worker"].add(Reaper)
    return app


_lazy = None


def __getattr__(name):  # PEP 562: `celery -A worker.celery_app` looks up `app`
    global _lazy
    if name in ("app", "celery"):
        if _lazy is None:
            from service import logs

            settings = Settings.from_env()
            logs.configure(settings.log_level, settings.log_format)
            _lazy = make_celery(settings)
        return _lazy
    raise AttributeError(name)
