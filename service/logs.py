"""Structured logs: one JSON object per line on stderr, carrying the job id and request id in context.

``bind(job_id=...)`` puts fields into the context of the current thread or task (contextvars);
every record logged inside carries them.  ``logger.info("job_finished", extra={"fields": {...}})``
adds more.  ``configure`` is called once per process by ``qshape serve`` / ``qshape worker``.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import logging
import sys
import time
import traceback
from collections.abc import Mapping
from types import MappingProxyType

__all__ = ["configure", "bind", "JsonFormatter", "log_event", "current"]

_context: contextvars.ContextVar[Mapping] = contextvars.ContextVar("qshape_log_context", default=MappingProxyType({}))

_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime", "fields", "color_message"}


def current() -> dict:
    return dict(_context.get())


@contextlib.contextmanager
def bind(**fields):
    """Add ``fields`` (e.g. job_id, tenant_id, request_id) to every log record inside the block."""
    token = _context.set({**_context.get(), **{k: v for k, v in fields.items() if v is not None}})
    try:
        yield
    finally:
        _context.reset(token)


def log_event(logger: logging.Logger, event: str, level: int = logging.INFO, **fields) -> None:
    """Log ``event`` with structured ``fields``."""
    logger.log(level, event, extra={"fields": fields})


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        out.update(_context.get())
        for key, value in vars(record).items():
            if key not in _RESERVED and not key.startswith("_"):
                out.setdefault(key, value)
        out.update(getattr(record, "fields", None) or {})
        if record.exc_info:
            out["exception"] = "".join(traceback.format_exception(*record.exc_info)).rstrip()
        return json.dumps(out, default=str)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        extra = {**_context.get(), **(getattr(record, "fields", None) or {})}
        line = super().format(record)
        return line + ("" if not extra else " " + " ".join(f"{k}={v}" for k, v in extra.items()))


def configure(level: str = "INFO", fmt: str = "json") -> None:
    """Send every logger (ours, celery's, uvicorn's) to stderr in one format."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else _TextFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error", "celery", "kombu", "amqp"):
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.propagate = True
    logging.getLogger("uvicorn.access").disabled = True  # the app logs each request itself, with its fields
    for noisy in ("kombu", "amqp", "celery.bootsteps", "celery.worker.consumer", "python_multipart", "multipart"):
        logging.getLogger(noisy).setLevel(max(logging.getLevelName(level), logging.WARNING))
