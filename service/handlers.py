"""Exception handlers: every error leaves the app as the envelope of ``service.errors`` (``ErrorResponse``)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from kinopt.core.errors import ErrorCode, ErrorDetail
from kinopt.service.errors import ServiceError, ServiceErrorCode, error_response

log = logging.getLogger(__name__)

_HTTP_CODES = {404: ServiceErrorCode.NOT_FOUND, 405: ServiceErrorCode.METHOD_NOT_ALLOWED}


async def service_error(_: Request, exc: ServiceError) -> JSONResponse:
    return exc.response()


async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
    """422 naming the first offending field (dotted, without the ``body``/``query`` prefix), all of them in
    ``detail``."""
    # Only loc/msg/type go back: the offending input may be NaN or huge, which JSON cannot carry.
    errors: list[dict[str, Any]] = [
        {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
        for e in exc.errors()
    ]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request", "type": ""}
    loc = [str(p) for p in first["loc"] if p not in ("body", "query", "path", "header")]
    field = None if first["type"] == "json_invalid" else (".".join(loc) or None)
    return error_response(422, ErrorDetail(ErrorCode.VALIDATION_ERROR, str(first["msg"]), field), errors)


async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
    if exc.status_code == 400:  # an undecodable body: bad input like any other
        return error_response(422, ErrorDetail(ErrorCode.VALIDATION_ERROR, str(exc.detail), "body"))
    code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
    return error_response(exc.status_code, ErrorDetail(code, str(exc.detail)))


async def unhandled_error(_: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error")
    return error_response(500, ErrorDetail(ServiceErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}"))


EXCEPTION_HANDLERS: dict[int | type[Exception], Callable[[Request, Any], Coroutine[Any, Any, Response]]] = {
    ServiceError: service_error,
    RequestValidationError: validation_error,
    StarletteHTTPException: http_error,
    Exception: unhandled_error,
}
