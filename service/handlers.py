"""Exception handlers: every error leaves the app as the envelope of ``service.errors`` (``ErrorResponse``).

Nothing internal reaches a client: a store fault is a 503 naming what is wrong in general terms, a bug a 500
naming only the request id (the log line with the same id has the exception)."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match

from kinopt.core.errors import ErrorCode, ErrorDetail
from kinopt.planning.format import field_path
from kinopt.service.errors import ServiceError, ServiceErrorCode, error_response, internal_error
from kinopt.service.logs import request_id_var
from kinopt.service.store import StoreUnavailable

log = logging.getLogger(__name__)

# The tags of request bodies that are one of several kinds (``POST /v1/batches``: listed or swept).
BODY_UNION_TAGS = frozenset({"listed", "swept"})
_HTTP_CODES = {404: ServiceErrorCode.NOT_FOUND, 405: ServiceErrorCode.METHOD_NOT_ALLOWED}


async def service_error(_: Request, exc: ServiceError) -> JSONResponse:
    return exc.response()


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 naming the first offending field (dotted, without the ``body``/``query`` prefix), all of them in
    ``detail``; a JSON body sent under another content type names the ``Content-Type`` header."""
    # Only loc/msg/type go back: the offending input may be NaN or huge, which JSON cannot carry.
    errors: list[dict[str, Any]] = [
        {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
        for e in exc.errors()
    ]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request", "type": ""}
    loc = list(first["loc"])
    if loc and loc[0] in ("body", "query", "path", "header"):  # FastAPI's prefix only: "body" is also a field
        loc = loc[1:]
    if loc and loc[0] in BODY_UNION_TAGS:  # a body that is one of several kinds: the kind is no field
        loc = loc[1:]
    field = None if first["type"] == "json_invalid" else (field_path(loc) or None)
    content_type = request.headers.get("content-type", "")
    if list(first["loc"]) == ["body"] and content_type and not _is_json(content_type):
        # FastAPI reads a body as JSON only under a JSON media type; any other leaves it unparsed, and
        # "Input should be a valid dictionary" would hide why.
        message = f"the body must be JSON sent as Content-Type: application/json, not {content_type!r}"
        return error_response(422, ErrorDetail(ErrorCode.VALIDATION_ERROR, message, "Content-Type"), errors)
    return error_response(422, ErrorDetail(ErrorCode.VALIDATION_ERROR, str(first["msg"]), field), errors)


def _is_json(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    if exc.status_code == 400:  # an undecodable body: bad input like any other
        return error_response(422, ErrorDetail(ErrorCode.VALIDATION_ERROR, str(exc.detail), "body"))
    code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
    headers = dict(exc.headers or {})  # kept: e.g. a 405's Allow (RFC 9110 15.5.6)
    if exc.status_code == 405:
        headers["Allow"] = ", ".join(_allowed_methods(request)) or headers.get("Allow", "")
    return error_response(exc.status_code, ErrorDetail(code, str(exc.detail)), headers=headers or None)


def _allowed_methods(request: Request) -> list[str]:
    """Every method the path has: Starlette's Allow names only the methods of the first route matching the
    path, and a resource is often several routes (GET and DELETE /v1/jobs/{id})."""
    routes = [r for r in request.app.router.routes if isinstance(r, BaseRoute)]
    return [
        method
        for method in _METHODS
        if any(r.matches({**request.scope, "method": method})[0] is Match.FULL for r in routes)
    ]


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def store_retry_after_s(busy_timeout_s: float) -> int:
    """Retry-After of a 503 ``store_unavailable``: a lock is waited out for the busy timeout, so trying again
    sooner than that cannot do better."""
    return max(1, math.ceil(busy_timeout_s))


async def store_unavailable(request: Request, exc: StoreUnavailable) -> JSONResponse:
    log.warning("job store unavailable: %s (%s)", exc.reason, exc.__cause__)
    retry = store_retry_after_s(request.app.state.settings.store_busy_timeout_s)
    error = ErrorDetail(ServiceErrorCode.STORE_UNAVAILABLE, f"{exc.reason}; retry in {retry} s")
    return error_response(503, error, headers={"Retry-After": str(retry)})


def internal_error_response(exc: BaseException) -> JSONResponse:
    """The 500 of a bug: logged with the traceback under the request id, which is all the client is told."""
    reference = request_id_var.get() or "unknown"
    log.error("unhandled error (reference %s)", reference, exc_info=exc, extra={"error_ref": reference})
    return error_response(500, internal_error(reference))


async def unhandled_error(_: Request, exc: Exception) -> JSONResponse:
    return internal_error_response(exc)


EXCEPTION_HANDLERS: dict[int | type[Exception], Callable[[Request, Any], Coroutine[Any, Any, Response]]] = {
    ServiceError: service_error,
    RequestValidationError: validation_error,
    StarletteHTTPException: http_error,
    StoreUnavailable: store_unavailable,
    Exception: unhandled_error,
}
