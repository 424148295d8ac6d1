"""Every error answer has one shape, ``{"detail": "...", "errors": [{"field", "message", "type"}]}``.

``ApiError`` is raised by the routes; FastAPI's validation errors are rewritten so that each
names its field as a dotted path (``params.solver``), never the internal union tag, and so that
an unknown method or parameter says which ones exist.  No input reaches the 500 handler except
through a bug, and even then the answer is JSON and the traceback goes to the log.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException

from .schemas import METHOD_PARAMS

__all__ = ["ApiError", "install_handlers", "field_errors", "envelope", "STATUS_TYPES"]

log = logging.getLogger("qshape.api")


class ApiError(Exception):
    def __init__(self, status: int, detail: str, errors: list[dict] | None = None, headers: dict | None = None):
        super().__init__(detail)
        self.status, self.detail, self.errors, self.headers = status, detail, errors or [], headers

    @classmethod
    def fields(cls, errors: list[dict], status: int = 422) -> "ApiError":
        return cls(status, "; ".join(f"{e['field']}: {e['message']}" for e in errors), errors)


def field(name: str, message: str, type_: str = "value_error") -> dict:
    return {"field": name, "message": message, "type": type_}


def _method_message(tag) -> str:
    return f"unknown method {tag!r}; choose one of {', '.join(METHOD_PARAMS)}"


_TYPE_TAGS = {"int", "float", "str", "bool", "none", "list", "dict", "tuple"}


def _is_union_member(part) -> bool:
    """pydantic puts the member of a union that failed in the location (``literal['auto']``, ``int``)."""
    return isinstance(part, str) and (part in _TYPE_TAGS or any(c in part for c in "[-'"))


def field_errors(exc: RequestValidationError) -> list[dict]:
    """One entry per field: its dotted name, and what is wrong (the alternatives of a union joined by 'or')."""
    merged: dict[str, dict] = {}
    for e in _raw_errors(exc):
        if e["field"] in merged:
            if e["message"] not in merged[e["field"]]["message"]:
                merged[e["field"]]["message"] += f", or {e['message'][0].lower()}{e['message'][1:]}"
        else:
            merged[e["field"]] = e
    return list(merged.values())


def _raw_errors(exc: RequestValidationError) -> list[dict]:
    out = []
    for err in exc.errors():
        loc = list(err.get("loc", ()))
        if loc and loc[0] in ("body", "query", "path", "header"):
            where = loc.pop(0)
        else:
            where = "body"
        kind = err.get("type", "value_error")
        if where == "body" and loc and loc[0] in METHOD_PARAMS and len(loc) > 1:
            loc.pop(0)  # the discriminator's tag, not a field of the request
        loc = [part for part in loc if not _is_union_member(part)]
        name = ".".join(str(p) for p in loc) or ("body" if where == "body" else where)
        message = err.get("msg", "invalid")
        if kind == "union_tag_invalid":
            name, message = "method", _method_message((err.get("ctx") or {}).get("tag", "").strip("'"))
        elif kind == "union_tag_not_found":
            name, message = "method", f"required; choose one of {', '.join(METHOD_PARAMS)}"
        elif kind == "extra_forbidden" and len(loc) >= 2 and loc[0] == "params":
            method = exc.body.get("method") if isinstance(exc.body, dict) else None
            model = METHOD_PARAMS.get(method)
            allowed = ", ".join(model.model_fields) if model else ""
            message = f"unknown parameter {loc[1]!r} for method {method}; allowed: {allowed}"
            if loc[1] in ("mass", "center"):
                message += f"; '{loc[1]}' is a top-level field of the request"
        elif kind == "extra_forbidden":
            message = f"unknown field {name!r}"
        elif kind == "json_invalid":  # its location is the character where parsing stopped, not a field
            at = f" (parsing stopped at character {loc[0]})" if loc and isinstance(loc[0], int) else ""
            name, message = "body", f"the body is not valid JSON{at}"
        elif kind in ("model_attributes_type", "dict_type") and not loc:
            name, message = "body", "the body must be a JSON object"
        out.append(field(name, message, kind))
    return out


#: the ``type`` of an answer's one entry when the route named no field: what kind of refusal it is
STATUS_TYPES = {400: "malformed_request", 401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed",
                408: "timeout", 409: "conflict", 413: "too_large", 415: "unsupported_media_type", 422: "value_error",
                429: "rate_limited", 500: "internal_error", 503: "unavailable", 507: "insufficient_storage"}


def envelope(status: int, detail: str, errors=None) -> dict:
    """The error answer's body.  Every answer names at least one entry: the routes' fields, or else
    the subject its detail starts with ("authorization: ...", "job job_...") and the kind of refusal."""
    if not errors:
        head = detail.split(":", 1)[0] if ":" in detail[:40] else detail.split(" ", 1)[0]
        named = head.replace("_", "").replace(".", "").replace("-", "").isalnum() and head.islower()
        subject = head if named and (":" in detail[:40] or head in ("job", "dataset")) else "request"
        errors = [field(subject, detail, STATUS_TYPES.get(status, "error"))]
    return {"detail": detail, "errors": errors}


def _response(status: int, detail: str, errors=None, headers=None) -> JSONResponse:
    return JSONResponse(envelope(status, detail, errors), status_code=status, headers=headers)


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        return _response(exc.status, exc.detail, exc.errors, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = field_errors(exc)
        return _response(422, "; ".join(f"{e['field']}: {e['message']}" for e in errors), errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return _response(exc.status_code, detail, None, getattr(exc, "headers", None))

    @app.exception_handler(DBAPIError)
    async def _database(request: Request, exc: DBAPIError):
        log.error("database error", exc_info=True, extra={"fields": {"path": request.url.path}})
        return _response(503, "the database is unavailable; retry later", None, {"Retry-After": "5"})

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.exception("unhandled error", extra={"fields": {"path": request.url.path}})
        return _response(500, "internal server error (logged)")
