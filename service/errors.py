"""Error codes of the HTTP layer (the planner's own codes are ``core.errors.ErrorCode``) and the error envelope.

Every error answer is ``{"error": {"code", "message", "field"}}`` (the one error type,
:class:`~kinopt.core.errors.ErrorDetail`), built by :func:`error_response` only; the SDK raises them as typed
exceptions.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse

from kinopt.core.errors import ErrorDetail
from kinopt.service.tasks import TaskOutcome


class ServiceErrorCode(StrEnum):
    UNAUTHORIZED = "unauthorized"  # 401
    NOT_FOUND = "not_found"  # 404
    METHOD_NOT_ALLOWED = "method_not_allowed"  # 405
    JOB_FINISHED = "job_finished"  # 409: cancelling a job that already succeeded or failed
    JOB_NOT_FINISHED = "job_not_finished"  # 409: deleting a job that is still queued or running
    NO_CONTINGENCY = "no_contingency"  # 409: a strike on a plan without verified contingency branches
    NO_TRAJECTORY = "no_trajectory"  # 409: a replan from a plan without a trajectory
    ASSET_IN_USE = "asset_in_use"  # 409: deleting an asset that a queued or running job references
    PAYLOAD_TOO_LARGE = "payload_too_large"  # 413
    TOO_MANY_OBSTACLES = "too_many_obstacles"  # 422
    OCP_RESOLUTION_TOO_LARGE = "ocp_resolution_too_large"  # 422
    INVALID_SWEEP = "invalid_sweep"  # 422: a request a batch's sweep grid made is invalid
    QUEUE_FULL = "queue_full"  # 429
    WORKER_CRASHED = "worker_crashed"  # 503 (sync) / job failure reason
    SHUTTING_DOWN = "shutting_down"  # 503
    STORE_UNAVAILABLE = "store_unavailable"  # 503: the job store is locked, damaged or unreadable
    REQUEST_TIMEOUT = "request_timeout"  # 504
    INTERRUPTED = "interrupted"  # job failure: the server stopped while it ran, too many times
    INTERNAL = "internal_error"  # 500


class ServiceError(Exception):
    """An error answer: HTTP status, the error, optional extra headers (e.g. Retry-After)."""

    def __init__(self, status: int, error: ErrorDetail, headers: dict[str, str] | None = None) -> None:
        super().__init__(error.message)
        self.status, self.error = status, error
        self.headers = headers or {}

    def response(self) -> JSONResponse:
        return error_response(self.status, self.error, headers=self.headers)


def error_response(
    status: int,
    error: ErrorDetail,
    detail: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """The error envelope ``{"error": {code, message, field}, "detail"?: [...]}`` (``ErrorResponse``)."""
    body: dict[str, Any] = {"error": error.to_dict()}
    if detail is not None:
        body["detail"] = detail
    return JSONResponse(status_code=status, content=jsonable_encoder(body), headers=headers)


def internal_error(reference: str) -> ErrorDetail:
    """What a client is told of a bug: nothing of the exception (its type and text may reveal internals or be
    huge), only a reference that the server's log line carries with the details."""
    return ErrorDetail(
        ServiceErrorCode.INTERNAL,
        f"internal error (reference {reference}); the details are in the server log",
    )


# What a failed task's status may be answered as; anything else (a cancel, 499) means the server gave up on
# it, which a client should retry like a crash.
_OUTCOME_STATUSES = (422, 500, 503, 504)
_NO_ANSWER = ErrorDetail(ServiceErrorCode.INTERNAL, "no answer")


def outcome_response(outcome: TaskOutcome) -> JSONResponse:
    """A task's answer as is, or its error (503 with Retry-After when retrying may help)."""
    if outcome.response is not None:
        return JSONResponse(outcome.response)
    status = outcome.http_status if outcome.http_status in _OUTCOME_STATUSES else 503
    headers = {"Retry-After": "5"} if status == 503 else None
    return error_response(status, outcome.error or _NO_ANSWER, headers=headers)
