"""Embedded mode: the Celery worker runs inside the API process, on a broker kept on disk.

Choice: the in-process worker is Celery's own ``WorkController`` with the solo pool in a thread,
consuming the same ``qshape.run_job`` task as ``qshape worker`` does, so embedded and distributed
jobs run the same code.  Its broker is kombu's SQLAlchemy transport on a SQLite file
(``DATA_DIR/broker.sqlite``, separate from the records so that polling never contends with the
API's writes): queued messages survive a restart of the server, publishing is a transaction,
and nothing but the standard library's sqlite3 is needed on a fresh machine.  kombu's
in-memory transport would lose queued messages with the process, and its filesystem transport
moves message files without locking them.  What this broker cannot keep -- a message taken by
a worker killed before it finished -- is recovered by the job lease and the reaper
(:mod:`service.lifecycle`), as for Redis.

On a graceful stop the running attempt is interrupted at its next progress call and its job put
back in the queue, so ``Ctrl-C`` does not wait for a long job.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

from celery.worker import WorkController
from kombu.transport import TRANSPORT_ALIASES
from kombu.transport.sqlalchemy import Transport as _SQLATransport

from qcore.warmup import kernels_warm, warm_kernels

__all__ = ["Transport", "EmbeddedWorker", "SCHEME"]

#: broker URLs ``qshape-sqla+sqlite:///...`` use :class:`Transport`
SCHEME = "qshape-sqla"

log = logging.getLogger("qshape.worker")


class Transport(_SQLATransport):
    """kombu's SQLAlchemy transport, polled every 50 ms instead of every second."""

    polling_interval = 0.05


TRANSPORT_ALIASES.setdefault(SCHEME, f"{__name__}:Transport")


class EmbeddedWorker:
    def __init__(self, celery_app, queue: str):
        self.app = celery_app
        self.queue = queue
        self._controller: WorkController | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def start(self) -> None:
        self._controller = WorkController(
            app=self.app,
            hostname=f"embedded@{socket.gethostname()}",
            pool_cls="solo",
            concurrency=1,
            queues=[self.queue],
            without_mingle=True,
            without_gossip=True,
            without_heartbeat=True,
            loglevel=logging.getLogger().level or logging.INFO,
        )
        self._thread = threading.Thread(target=self._run, name="qshape-embedded-worker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        # Celery traces a task with the thread's current app; in this thread that is ours, even
        # when other apps live in the same process (tests)
        self.app.set_current()
        try:
            seconds = warm_kernels()  # before the first task: no job pays for compiling (readiness waits)
            log.info("compiled kernels ready in %.1f s", seconds)
            self._controller.start()
        except BaseException as exc:  # pragma: no cover - reported by alive() and readiness
            self._error = exc
            log.exception("embedded worker stopped")

    def ready(self) -> bool:
        """Alive, and the compiled kernels are warm (:mod:`qcore.warmup`), so that it takes tasks."""
        return self.alive() and kernels_warm()

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _wait_until_consuming(self, timeout: float) -> None:
        """Until the controller's consumer runs (or the thread ended): Celery's WorkController
        ignores a stop that arrives while it is still starting its parts, and then consumes forever."""
        from celery import bootsteps

        deadline = time.monotonic() + timeout
        while self._thread is not None and self._thread.is_alive() and time.monotonic() < deadline:
            consumer = getattr(self._controller, "consumer", None)
            blueprint = getattr(consumer, "blueprint", None)
            if blueprint is not None and blueprint.state == bootsteps.RUN and getattr(consumer, "task_consumer", None):
                return
            time.sleep(0.02)

    def stop(self, timeout: float = 15.0) -> None:
        if self._controller is None:
            return
        self.app.qshape_runtime.shutdown.set()
        self._wait_until_consuming(min(timeout, 5.0))  # a stop before then is lost on Celery's start
        self._controller.stop(in_sighandler=False)
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("embedded worker still busy after %.0fs; its job resumes after a restart", timeout)
        self._controller = None
