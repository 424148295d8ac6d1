"""All configuration of the service and its workers, in one place.

Every setting has a default, an environment variable ``QSHAPE_<NAME>`` and (for the few a user
changes by hand) a ``qshape serve`` / ``qshape worker`` flag; flags win over the environment, the
environment over the defaults.  :class:`Settings` is a pydantic-settings model whose environment
source reads an explicit mapping (:meth:`Settings.from_env`), so that ``Settings(...)`` is exactly
its arguments; :data:`ENV_VARS`, the whole list, is derived from its fields (the compose file test
checks against it).

Modes follow from two variables:

* ``QSHAPE_BROKER_URL`` unset: **embedded**.  The API runs an in-process Celery worker on a durable
  broker kept in ``DATA_DIR/broker.sqlite`` (kombu's SQLAlchemy transport), so ``qshape serve``
  alone is a working service.
* ``QSHAPE_BROKER_URL=redis://...``: the API only enqueues; ``qshape worker`` processes compute.

Records live in ``QSHAPE_DATABASE_URL`` (default SQLite in ``DATA_DIR/qshape.db``), artifacts
and datasets in ``QSHAPE_STORE_DIR`` (default ``DATA_DIR/store``), a folder every API and worker
process must share -- or, with ``QSHAPE_STORE_URL=s3://bucket/prefix``, in an S3-compatible object
store (``QSHAPE_S3_ENDPOINT_URL`` for MinIO and the like; credentials and region from boto3's own
chain: ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``, profiles, instance
roles), and each process keeps only a local scratch folder (``QSHAPE_SCRATCH_DIR``).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
from pathlib import Path
from typing import Annotated, Literal, Mapping, Optional

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, EnvSettingsSource, NoDecode, SettingsConfigDict
from pydantic_settings.sources.utils import parse_env_vars

__all__ = ["Settings", "SettingsError", "ENV_VARS", "default_data_dir", "is_loopback", "origin_key"]

MiB = 1024 * 1024


def default_data_dir() -> Path:
    """``$XDG_DATA_HOME/qshape``, else ``~/.local/share/qshape``."""
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "qshape"


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1); false for 0.0.0.0 and others."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def origin_key(origin: str) -> str | None:
    """``scheme://host[:port]`` of an ``Origin`` value (or a setting), lower case; None unless it is
    an http(s) origin without path, query or credentials."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(origin.strip())
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.username or parts.password or \
            parts.path not in ("", "/") or parts.query or parts.fragment:
        return None
    return f"{parts.scheme}://{parts.netloc.lower()}"


def host_name(host: str) -> str:
    """The name in a ``Host`` value, lower case, without its port or IPv6 brackets."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class SettingsError(ValueError):
    """A configuration value is invalid; the message names the variable."""


#: the prefix of every setting's environment variable
ENV_PREFIX = "QSHAPE_"


class _Environment(EnvSettingsSource):
    """The ``QSHAPE_*`` variables of ``environ`` (empty ones ignored; ``read_limits`` has variables of
    its own, one per field of :class:`qcore.io.ReadLimits`, read by :meth:`Settings.from_env`)."""

    def __init__(self, settings_cls, environ: Mapping[str, str]):
        self._environ = environ
        super().__init__(settings_cls, env_prefix=ENV_PREFIX, case_sensitive=False, env_ignore_empty=True)

    def _load_env_vars(self):
        ours = {k: v for k, v in self._environ.items() if k.isupper() and k.startswith(ENV_PREFIX)
                and k != f"{ENV_PREFIX}READ_LIMITS"}  # QSHAPE_PORT, not qshape_port
        return parse_env_vars(ours, False, self.env_ignore_empty, self.env_parse_none_str)


class Settings(BaseSettings):
    """The configuration of one API or worker process (immutable)."""

    model_config = SettingsConfigDict(frozen=True, extra="forbid", env_prefix=ENV_PREFIX)

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        """Only the arguments: the environment comes in through :meth:`from_env`, explicitly."""
        return (init_settings,)

    data_dir: Path = Field(default_factory=default_data_dir, description="embedded database, broker and default store")
    database_url: Optional[str] = Field(None, description="SQLAlchemy URL; default sqlite:///DATA_DIR/qshape.db")
    broker_url: Optional[str] = Field(None, description="Celery broker (redis://...); unset: embedded worker")
    store_dir: Optional[Path] = Field(None, description="artifact and dataset folder; default DATA_DIR/store")
    store_url: Optional[str] = Field(None, description="s3://bucket/prefix: datasets and artifacts in an S3-compatible "
                                                 "object store instead of QSHAPE_STORE_DIR")
    scratch_dir: Optional[Path] = Field(None, description="with QSHAPE_STORE_URL: this process's local scratch "
                                                          "folder; default DATA_DIR/scratch")
    s3_endpoint_url: Optional[str] = Field(None, pattern=r"^https?://", description="the object store's endpoint "
                                                                                    "(MinIO, moto...); unset: AWS")
    s3_region: Optional[str] = Field(None, max_length=64, description="the bucket's region; unset: boto3's "
                                                                      "(AWS_DEFAULT_REGION, the profile)")
    s3_addressing_style: Literal["auto", "path", "virtual"] = Field(
        "auto", description="bucket in the path or in the host name; auto: path with QSHAPE_S3_ENDPOINT_URL")
    s3_orphan_seconds: float = Field(3600.0, gt=0, description="objects of the store that no record points at "
                                                               "(an attempt killed mid-upload) are deleted after this")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    queue: str = Field("qshape", pattern=r"^[A-Za-z0-9._-]+$", description="Celery queue name")
    broker_key_prefix: str = Field("", max_length=100, description="Redis: prefix of every broker key (to share one Redis)")

    auth_cache_seconds: float = Field(2.0, ge=0, description="how long an API key check is remembered")

    # limits on inputs
    max_upload_bytes: int = Field(1024 * MiB, ge=1, description="largest upload body (413 beyond, counted while streaming)")
    read_limits: dict = Field(default_factory=dict, description="overrides of qcore.io.ReadLimits fields")
    upload_concurrency: int = Field(2, ge=1, description="uploads read and validated at once (each holds its arrays in memory)")
    max_json_bytes: int = Field(256 * 1024, ge=1024, description="largest request body other than a multipart upload (413 beyond)")
    allowed_hosts: Annotated[tuple[str, ...], NoDecode] = Field((), description="Host names a loopback-bound server answers besides loopback ones")
    allowed_origins: Annotated[tuple[str, ...], NoDecode] = Field((), description=(
        "origins (scheme://host[:port]) whose POST, PUT, PATCH and DELETE are accepted besides the request's own "
        "Host: the public origin of a reverse proxy that rewrites Host"))
    max_active_jobs: int = Field(50, ge=1, description="jobs one tenant may have queued or running at once (429 beyond)")
    tenant_running_jobs: int = Field(0, ge=0, description="jobs of one tenant the workers run at once; its others wait "
                                                          "(0: no limit beyond fairness)")
    tenant_datasets: int = Field(0, ge=0, description="datasets one tenant may store (413 beyond; 0: no limit)")
    tenant_stored_bytes: int = Field(0, ge=0, description="bytes of uploads one tenant may store (413 beyond; 0: no limit)")
    tenant_uploads_per_minute: int = Field(0, ge=0, description="datasets one tenant may create in a minute (429 beyond; "
                                                                "0: no limit)")
    auth_failures_per_minute: int = Field(30, ge=1, description="failed authentications per client address and minute (429 beyond)")
    max_decode_bytes: int = Field(256 * MiB, ge=1, description="float32 frames one decode request may produce (413 beyond); written to scratch and streamed")
    max_header_bytes: int = Field(64 * 1024, ge=4096, description="request line and headers of one request (400 beyond)")
    body_timeout: float = Field(30.0, gt=0, description="seconds a request body may pause between two chunks (408 beyond)")
    min_body_rate: int = Field(16 * 1024, ge=0, description="bytes per second a request body must average once it has "
                                                             "taken body_timeout seconds (408 below; 0: no floor)")
    header_timeout: float = Field(10.0, gt=0, description="seconds a connection has to send a request's line and headers")
    max_connections: int = Field(200, ge=1, description="connections served at once (503 beyond)")
    callback_allow_hosts: Annotated[tuple[str, ...], NoDecode] = Field((), description="hosts (names or addresses) a job's callback_url may "
                                                                   "name although they are loopback or private")
    callback_timeout: float = Field(10.0, gt=0, le=120, description="seconds one callback POST may take")
    callback_attempts: int = Field(8, ge=1, le=30, description="POSTs of a callback before it is given up "
                                                               "(backoff 2 s, 4 s, ... at most 10 min apart)")
    metrics_token: Optional[str] = Field(None, min_length=16, max_length=200, repr=False,
                                         description="bearer token that opens /metrics to other than loopback clients")

    # delivery and leases
    lease_seconds: float = Field(30.0, gt=0, description="a running job whose heartbeat is older is taken over")
    visibility_timeout: float = Field(60.0, gt=0, description="Redis: unacknowledged messages are redelivered after this")
    max_attempts: int = Field(3, ge=1, description="a job whose worker is lost this many times fails")
    redispatch_seconds: float = Field(600.0, gt=0, description="a queued job is published again after this long")
    progress_interval: float = Field(0.25, ge=0, description="least seconds between two progress writes of a job")
    worker_concurrency: int = Field(1, ge=1, description="jobs one `qshape worker` runs at once")
    job_soft_time_limit: float = Field(3600.0, gt=0, description="seconds one attempt of a job may run; beyond it the job "
                                                                 "fails ('exceeded the time limit of N s'), not retried")
    job_time_limit: Optional[float] = Field(None, gt=0, description="seconds after which Celery kills a worker process "
                                                                    "still running a job, which then fails; default the "
                                                                    "soft limit + 60")

    # logs
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    log_format: Literal["json", "text"] = "json"

    # ------------------------------------------------------------------ derived values
    @property
    def embedded(self) -> bool:
        """No external broker: the API runs the worker in-process."""
        return not self.broker_url

    @property
    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'qshape.db').absolute()}"

    @property
    def resolved_broker_url(self) -> str:
        return self.broker_url or f"qshape-sqla+sqlite:///{(self.data_dir / 'broker.sqlite').absolute()}"

    @property
    def resolved_store_dir(self) -> Path:
        return (self.store_dir or self.data_dir / "store").absolute()

    @property
    def resolved_scratch_dir(self) -> Path:
        return (self.scratch_dir or self.data_dir / "scratch").absolute()

    @property
    def resolved_job_time_limit(self) -> float:
        return self.job_time_limit or self.job_soft_time_limit + 60.0

    @property
    def loopback_only(self) -> bool:
        return is_loopback(self.host)

    def limits(self):
        """The :class:`qcore.io.ReadLimits` of uploads: qcore's defaults with :attr:`read_limits` applied."""
        from qcore.io import ReadLimits

        return ReadLimits(**self.read_limits)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides) -> "Settings":
        """Settings from ``environ`` (default ``os.environ``), then ``overrides`` (None values ignored)."""
        env = os.environ if environ is None else environ
        values: dict = dict(_Environment(cls, env)())
        limits = {}
        for name in _read_limit_fields():
            var = f"{ENV_PREFIX}{name.upper()}"
            if env.get(var, "") != "":
                limits[name] = _number(var, env[var])
        if limits:
            values["read_limits"] = limits
        values.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls(**values)
        except ValidationError as exc:
            names = {name: var for var, name in ENV_VARS.items()}
            messages = []
            for err in exc.errors():
                field = str(err["loc"][0]) if err["loc"] else "settings"
                messages.append(f"{names.get(field, field)}: {err['msg']}")
            raise SettingsError("invalid configuration: " + "; ".join(messages)) from None

    @field_validator("allowed_hosts", "callback_allow_hosts", mode="before")
    @classmethod
    def _host_list(cls, value):
        """``QSHAPE_ALLOWED_HOSTS=a.example,b.example``: names, compared without case or port."""
        if isinstance(value, str):
            value = value.split(",")
        return tuple(host_name(str(v)) for v in value if str(v).strip())

    @field_validator("allowed_origins", mode="before")
    @classmethod
    def _origin_list(cls, value):
        """``QSHAPE_ALLOWED_ORIGINS=https://qshape.example.com,http://127.0.0.1:8080``: compared as
        :func:`origin_key` makes them (lower case, no path)."""
        if isinstance(value, str):
            value = value.split(",")
        out = []
        for v in value:
            if not str(v).strip():
                continue
            key = origin_key(str(v))
            if key is None:
                raise ValueError(f"expected an origin such as https://qshape.example.com (a scheme and a host, no "
                                 f"path), got {str(v).strip()!r}")
            out.append(key)
        return tuple(out)

    @field_validator("store_url")
    @classmethod
    def _store_url(cls, value):
        """``s3://bucket`` or ``s3://bucket/prefix`` (a bucket name as S3 allows it)."""
        import re

        if value is not None and not re.fullmatch(r"s3://[a-z0-9][a-z0-9.-]{1,61}[a-z0-9](/[^\s]*)?", value):
            raise ValueError(f"expected s3://bucket/prefix (a bucket of 3 to 63 lower-case letters, digits, dots and "
                             f"hyphens), got {value!r}")
        return value

    @model_validator(mode="after")
    def _hard_limit_after_soft(self):
        if self.job_time_limit is not None and self.job_time_limit <= self.job_soft_time_limit:
            raise ValueError(f"QSHAPE_JOB_TIME_LIMIT ({self.job_time_limit:g}) must exceed QSHAPE_JOB_SOFT_TIME_LIMIT "
                             f"({self.job_soft_time_limit:g}): the soft limit fails the job cleanly, the hard one kills")
        return self

    @field_validator("read_limits")
    @classmethod
    def _known_read_limits(cls, value: dict) -> dict:
        unknown = sorted(set(value) - set(_read_limit_fields()))
        if unknown:
            raise ValueError(f"unknown read limit(s) {', '.join(unknown)}; known: {', '.join(_read_limit_fields())}")
        return value


#: environment variable -> Settings field: ``QSHAPE_<FIELD>`` for each but ``read_limits``, whose
#: fields have variables of their own (:func:`read_limit_env_vars`)
ENV_VARS: dict[str, str] = {f"{ENV_PREFIX}{name.upper()}": name for name in Settings.model_fields if name != "read_limits"}


def _read_limit_fields() -> tuple:
    """Field names of :class:`qcore.io.ReadLimits` (each also read from ``QSHAPE_<NAME>``)."""
    from qcore.io import ReadLimits

    return tuple(f.name for f in dataclasses.fields(ReadLimits))


def read_limit_env_vars() -> tuple:
    return tuple(f"{ENV_PREFIX}{name.upper()}" for name in _read_limit_fields())


def _number(var: str, text: str):
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            raise SettingsError(f"invalid configuration: {var}: expected a number, got {text!r}") from None
