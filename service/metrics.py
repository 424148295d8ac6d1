"""Prometheus metrics of one API process (its own registry, served at ``/metrics``).

Job figures are read from the database at scrape time, so they are the same whichever API
replica is scraped and whichever worker ran the jobs:

* ``qshape_jobs{state}``: jobs by state;
* ``qshape_queue_depth``: jobs waiting for a worker (state ``queued``);
* ``qshape_job_duration_seconds{phase="queue"|"run", method}``: histogram of finished jobs' time
  in the queue and running;

and per request: ``qshape_http_requests_total{method, route, status}`` and
``qshape_http_request_duration_seconds{route}``.
"""

from __future__ import annotations

import logging

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from sqlalchemy import case, func, select

from .db import JOB_STATES, Database, Job

__all__ = ["Metrics", "DURATION_BUCKETS"]

log = logging.getLogger("qshape.api")

DURATION_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 900, 3600)


class _JobCollector:
    def __init__(self, db: Database):
        self.db = db

    def collect(self):
        try:
            with self.db.session() as s:
                counts = dict(s.execute(select(Job.state, func.count()).group_by(Job.state)).all())
                histos = {}
                for phase, column in (("queue", Job.queue_seconds), ("run", Job.run_seconds)):
                    cols = [func.sum(case((column <= b, 1), else_=0)) for b in DURATION_BUCKETS]
                    rows = s.execute(
                        select(Job.method, func.count(), func.sum(column), *cols)
                        .where(column.is_not(None), Job.finished_at.is_not(None))
                        .group_by(Job.method)
                    ).all()
                    histos[phase] = rows
        except Exception:
            log.warning("metrics: database unavailable", exc_info=True)
            return
        jobs = GaugeMetricFamily("qshape_jobs", "Jobs by state", labels=["state"])
        for state in JOB_STATES:
            jobs.add_metric([state], counts.get(state, 0))
        yield jobs
        yield GaugeMetricFamily("qshape_queue_depth", "Jobs waiting for a worker", value=counts.get("queued", 0))
        h = HistogramMetricFamily("qshape_job_duration_seconds", "Time finished jobs spent queued and running",
                                  labels=["phase", "method"])
        for phase, rows in histos.items():
            for method, count, total, *cum in rows:
                buckets = [(str(b), int(c or 0)) for b, c in zip(DURATION_BUCKETS, cum)] + [("+Inf", int(count))]
                h.add_metric([phase, method], buckets, float(total or 0.0))
        yield h


class Metrics:
    def __init__(self, db: Database):
        self.registry = CollectorRegistry()
        self.registry.register(_JobCollector(db))
        self.requests = Counter("qshape_http_requests", "HTTP requests", ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("qshape_http_request_duration_seconds", "HTTP request latency", ["route"], registry=self.registry,
                                 buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 10, 60))
        self.upload_bytes = Counter("qshape_upload_bytes", "Bytes of accepted dataset uploads", registry=self.registry)

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(route).observe(seconds)
