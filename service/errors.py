"""Error codes of the HTTP layer (the planner's own codes are ``core.errors.ErrorCode``) and the error envelope.

Every error answer is ``{"error": {"code", "message", "field"}}``; the SDK raises them as typed exceptions.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse


class ServiceErrorCode(StrEnum):
    UNAUTHORIZED = "unauthorized"  # 401
    NOT_FOUND = "not_found"  # 404
    METHOD_NOT_ALLOWED = "method_not_allowed"  # 405
    JOB_FINISHED = "job_finished"  # 409: cancelling a job that already succeeded or failed
    PAYLOAD_TOO_LARGE = "payload_too_large"  # 413
    TOO_MANY_OBSTACLES = "too_many_obstacles"  # 422
    OCP_RESOLUTION_TOO_LARGE = "ocp_resolution_too_large"  # 422
    QUEUE_FULL = "queue_full"  # 429
    WORKER_CRASHED = "worker_crashed"  # 503 (sync) / job failure reason
    SHUTTING_DOWN = "shutting_down"  # 503
    REQUEST_TIMEOUT = "request_timeout"  # 504
    INTERRUPTED = "interrupted"  # job failure: the server stopped while it ran, too many times
    INTERNAL = "internal_error"  # 500


class ServiceError(Exception):
    """An error answer: HTTP status, code, message, offending field, optional extra headers."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.field = status, str(code), message, field
        self.headers = headers or {}

    def response(self) -> JSONResponse:
        return error_response(self.status, self.code, self.message, self.field, headers=self.headers)


def error_response(
    status: int,
    code: str,
    message: str,
    field: str | None,
    detail: Any = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {"error": {"code": str(code), "message": message, "field": field}}
    if detail is not None:
        body["detail"] = detail
    return JSONResponse(status_code=status, content=jsonable_encoder(body), headers=headers)
