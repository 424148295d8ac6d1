"""Helpers shared by the routes: error documentation, timestamps, paging."""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Annotated

from fastapi import Path, Query

from ..schemas import ID_PATTERN, ErrorResponse

__all__ = ["ERRORS", "aware", "page", "JobId", "DatasetId", "Limit", "Offset", "MAX_OFFSET"]

#: the largest page offset a list accepts (databases take 64-bit offsets; no tenant has this many rows)
MAX_OFFSET = 10**9

JobId = Annotated[str, Path(pattern=ID_PATTERN["job"], description="a job id, job_ and 24 hex digits")]
DatasetId = Annotated[str, Path(pattern=ID_PATTERN["ds"], description="a dataset id, ds_ and 24 hex digits")]
Limit = Annotated[int, Query(ge=1, le=1000, description="items per page")]
Offset = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="items to skip")]


def _doc(description: str) -> dict:
    return {"model": ErrorResponse, "description": description}


ERRORS = {
    400: _doc("a malformed request: multipart or JSON body, a Host this server does not answer"),
    401: _doc("missing, unknown or revoked API key"),
    403: _doc("a cross-origin request that would change something"),
    404: _doc("no such resource for this tenant"),
    408: _doc("the body paused longer than QSHAPE_BODY_TIMEOUT"),
    409: _doc("the resource is in a state that does not allow this"),
    413: _doc("the input is larger than a limit"),
    415: _doc("the body is not multipart/form-data"),
    422: _doc("a field is invalid; `errors` names it"),
    429: _doc("too many requests: see `Retry-After`"),
    507: _doc("the artifact store could not write"),
}


def errors(*codes: int) -> dict:
    return {c: ERRORS[c] for c in codes}


def aware(dt: datetime | None) -> datetime | None:
    """Stored timestamps are naive UTC; answers carry the zone."""
    return None if dt is None else dt.replace(tzinfo=timezone.utc)


def page(items: list, limit: int, offset: int) -> tuple[list, int | None]:
    """``items`` fetched with ``limit + 1``: the page and the next offset (None at the end)."""
    if len(items) > limit:
        return items[:limit], offset + limit
    return items, None
