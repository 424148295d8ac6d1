"""The records: tenants, API keys, datasets and jobs (SQLAlchemy 2.0; SQLite or PostgreSQL).

The database holds the truth about datasets and jobs (DESIGN.md, "Service").  Every timestamp is
naive UTC.  The job state machine (who may move a job from which state to which) is in
:mod:`service.lifecycle`; this module only declares the tables and opens the database.

The tables are made and changed by migrations (:mod:`service.migrations`, Alembic): every start
upgrades the database to the newest revision (:meth:`Database.upgrade`).  A change to a table here
needs a revision (``python -m service.migrations revision "what changed"``).
"""

from __future__ import annotations

import os
import re
import secrets
import threading
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional

from sqlalchemy import JSON, BigInteger, DateTime, Float, ForeignKey, Index, Integer, String, Text, create_engine, event, text
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

__all__ = ["Base", "Tenant", "ApiKey", "Dataset", "Job", "IdempotencyKey", "CallbackSecret", "Callback", "CallbackAttempt", "Expiry", "TenantQuota", "Database", "utcnow", "new_id", "redact_url", "JOB_STATES", "ACTIVE_STATES", "TERMINAL_STATES"]

from .states import ACTIVE_STATES, JOB_STATES, TERMINAL_STATES  # noqa: E402  (re-exported)


def redact_url(url: str) -> str:
    """``url`` with its password (``//user:password@``) replaced by ``***``, fit to print or log."""
    return re.sub(r"//([^:/@]+):[^@]+@", r"//\1:***@", url)


def utcnow() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def new_id(prefix: str) -> str:
    """A random public id such as ``job_3f9c0d1e2b4a5c6d7e8f9a0b``."""
    return f"{prefix}_{secrets.token_hex(12)}"


class Base(DeclarativeBase):
    pass


class Tenant(Base):
    __tablename__ = "tenants"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class ApiKey(Base):
    """A bearer key ``qsk_<id>_<secret>``: the id is public, only sha256(secret) is stored."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    secret_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    revoked_at: Mapped[Optional[datetime]] = mapped_column(DateTime, nullable=True)


class Dataset(Base):
    __tablename__ = "datasets"
    __table_args__ = (Index("ix_datasets_tenant_sha256", "tenant_id", "sha256"),)  # an upload of the same bytes

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    filename: Mapped[str] = mapped_column(String(255))
    format: Mapped[str] = mapped_column(String(16))
    size_bytes: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))  # of the uploaded file
    sequence_sha256: Mapped[str] = mapped_column(String(64))  # of the arrays (result.json's input_sha256)
    n_frames: Mapped[int] = mapped_column(Integer)
    n_vertices: Mapped[int] = mapped_column(Integer)
    n_faces: Mapped[int] = mapped_column(Integer)
    path: Mapped[str] = mapped_column(String(500))  # relative to the store
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Job(Base):
    """One decomposition.  ``spec`` holds the fields of ``service.jobspec.DecompositionSpec``.

    Delivery bookkeeping: ``attempt`` counts claims, ``worker`` and ``heartbeat_at`` are the lease
    of the current attempt, ``dispatched_at`` is when a message for the job was last published.
    """

    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_tenant_created", "tenant_id", "created_at"),)

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    dataset_id: Mapped[str] = mapped_column(String(40), index=True)  # no FK: jobs outlive deleted datasets
    method: Mapped[str] = mapped_column(String(40))
    spec: Mapped[dict] = mapped_column(JSON)
    state: Mapped[str] = mapped_column(String(16), index=True, default="queued")
    progress_fraction: Mapped[float] = mapped_column(Float, default=0.0)
    progress_stage: Mapped[Optional[str]] = mapped_column(String(40), nullable=True)
    progress_iteration: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    error: Mapped[Optional[str]] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    started_at: Mapped[Optional[datetime]] = mapped_column(DateTime, nullable=True)
    finished_at: Mapped[Optional[datetime]] = mapped_column(DateTime, nullable=True)
    queue_seconds: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    run_seconds: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    worker: Mapped[Optional[str]] = mapped_column(String(200), nullable=True)
    heartbeat_at: Mapped[Optional[datetime]] = mapped_column(DateTime, nullable=True)
    dispatched_at: Mapped[Optional[datetime]] = mapped_column(DateTime, nullable=True)
    artifacts_path: Mapped[Optional[str]] = mapped_column(String(500), nullable=True)
    n_components: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)


class IdempotencyKey(Base):
    """An ``Idempotency-Key`` a tenant sent with ``POST /v1/jobs``: the job it created and the
    digest of the request's body, so that a retry returns that job and another body is refused."""

    __tablename__ = "idempotency_keys"

    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), primary_key=True)
    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    body_sha256: Mapped[str] = mapped_column(String(64))
    job_id: Mapped[str] = mapped_column(String(40))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class CallbackSecret(Base):
    """A tenant's secret for signing job callbacks (``service.callbacks``): shown once, when made."""

    __tablename__ = "callback_secrets"

    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), primary_key=True)
    secret: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Callback(Base):
    """The delivery of one job's callback: ``pending`` until the job ends and a POST is answered 2xx
    (``delivered``) or the attempts run out (``failed``); ``next_at`` is when it may be tried next
    (also the lease of the worker trying it)."""

    __tablename__ = "callbacks"

    job_id: Mapped[str] = mapped_column(String(40), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    url: Mapped[str] = mapped_column(String(2000))
    state: Mapped[str] = mapped_column(String(16), default="pending", index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_at: Mapped[Optional[datetime]] = mapped_column(DateTime, nullable=True)


class CallbackAttempt(Base):
    """One POST of a callback: when, the answer's status (or the error), how long it took."""

    __tablename__ = "callback_attempts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(String(40), index=True)
    at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    status: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    error: Mapped[Optional[str]] = mapped_column(String(500), nullable=True)
    seconds: Mapped[float] = mapped_column(Float, default=0.0)


class Expiry(Base):
    """When a dataset or a job may be deleted by the retention sweep (:mod:`service.retention`)."""

    __tablename__ = "expiries"

    kind: Mapped[str] = mapped_column(String(8), primary_key=True)  # "dataset" or "job"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), index=True)
    expires_at: Mapped[datetime] = mapped_column(DateTime, index=True)


class TenantQuota(Base):
    """One tenant's own limits, where an operator set them (``qshape tenants quota``); a null column
    is the setting's value for every tenant (:mod:`service.quotas`)."""

    __tablename__ = "tenant_quotas"

    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id"), primary_key=True)
    active_jobs: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    running_jobs: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    datasets: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    stored_bytes: Mapped[Optional[int]] = mapped_column(BigInteger, nullable=True)
    uploads_per_minute: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    updated_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow)


def _sqlite_pragmas(dbapi_connection, _record):
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


class Database:
    """An engine and a session factory for one URL, re-created after a fork (prefork workers)."""

    def __init__(self, url: str):
        self.url = url
        self._lock = threading.Lock()
        self._pid = None
        self._engine: Engine | None = None
        self._sessions = None

    @property
    def is_sqlite(self) -> bool:
        return make_url(self.url).get_backend_name() == "sqlite"

    def _make_engine(self) -> Engine:
        url = make_url(self.url)
        if url.get_backend_name() == "sqlite":
            if url.database and url.database != ":memory:":
                Path(url.database).parent.mkdir(parents=True, exist_ok=True)
            engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})
            event.listen(engine, "connect", _sqlite_pragmas)
            return engine
        return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)

    @property
    def engine(self) -> Engine:
        pid = os.getpid()
        if self._engine is None or self._pid != pid:
            with self._lock:
                if self._engine is None or self._pid != pid:
                    if self._engine is not None:
                        self._engine.dispose(close=False)  # the parent's connections stay the parent's
                    self._engine = self._make_engine()
                    self._sessions = sessionmaker(self._engine, expire_on_commit=False)
                    self._pid = pid
        return self._engine

    def session(self) -> Session:
        self.engine  # noqa: B018 (creates the factory in this process)
        return self._sessions()

    def upgrade(self) -> str:
        """Migrate the database to the newest revision, under a lock (:func:`service.migrations.upgrade`);
        returns that revision."""
        from .migrations import upgrade

        return upgrade(self.engine)

    def check(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    def dispose(self) -> None:
        if self._engine is not None:
            self._engine.dispose()
            self._engine = None
