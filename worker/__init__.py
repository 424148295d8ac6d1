"""The qshape worker: runs decompositions (the same code for `qshape decompose` and for jobs).

Its public entry points, the only names :mod:`service` imports from it (each module is loaded
when its name is first used, so that ``import worker`` costs nothing):

* :func:`make_celery` ``(settings)``: the Celery app of these settings, with the task
  ``qshape.run_job`` and its runtime (``app.qshape_runtime``): the API publishes jobs with it,
  ``qshape worker`` runs it.
* :func:`start_embedded` ``(celery_app, queue)``: embedded mode's worker, started inside the API
  process; ``.stop()`` hands its running job back to the queue, ``.alive()`` and ``.ready()``
  answer the health checks.
* :func:`decompose` and :func:`dataset_name`: what ``qshape decompose`` runs on a file.

What the worker and the API both need lives in :mod:`service`'s shared modules (settings,
records, store, job lifecycle, quotas, retention, callbacks, :mod:`service.jobspec`,
:mod:`service.views`), which never import :mod:`worker`.
"""

from __future__ import annotations

__all__ = ["make_celery", "start_embedded", "decompose", "dataset_name"]


def start_embedded(celery_app, queue: str):
    """Start the in-process worker of embedded mode (:class:`worker.embedded.EmbeddedWorker`) and return it."""
    from .embedded import EmbeddedWorker

    embedded = EmbeddedWorker(celery_app, queue)
    embedded.start()
    return embedded


def __getattr__(name):  # PEP 562: the entry points, imported on first use
    if name == "make_celery":
        from .celery_app import make_celery

        return make_celery
    if name in ("decompose", "dataset_name"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'worker' has no attribute {name!r}")
