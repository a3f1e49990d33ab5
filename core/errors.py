"""Typed exceptions and machine-readable error codes.

Every failure a caller can act on carries a code (stable, for machines), a message (for people) and the
offending field as a dotted path into the request (``start.position``, ``scene.obstacles.2.radius``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Any


class ErrorCode(StrEnum):
    VALIDATION_ERROR = "validation_error"
    INVALID_BOUNDS = "invalid_bounds"
    INVALID_SCENE = "invalid_scene"
    START_IN_COLLISION = "start_in_collision"
    GOAL_IN_COLLISION = "goal_in_collision"
    START_OUT_OF_BOUNDS = "start_out_of_bounds"
    GOAL_OUT_OF_BOUNDS = "goal_out_of_bounds"
    START_VIOLATES_BOUNDS = "start_violates_bounds"
    BUDGET_TOO_LARGE = "budget_too_large"
    RESOURCE_LIMIT = "resource_limit"  # the request would allocate or run more than the limits allow
    UNSUPPORTED_FRAME = "unsupported_frame"  # a setpoint format asked in a frame it is not defined in
    INVALID_ASSET = (
        "invalid_asset"  # a mesh, cloud or OctoMap the planner cannot use (unreadable, open solid, units)
    )
    ASSET_NOT_FOUND = "asset_not_found"  # no uploaded asset of that id, or no such file
    FILE_NOT_ALLOWED = "file_not_allowed"  # a server reads no request-named files from its disk
    NO_SOLUTION = "no_solution"
    CANCELLED = "cancelled"
    TIMEOUT = "timeout"
    INTERNAL = "internal_error"


@dataclass(frozen=True)
class ErrorDetail:
    """One error, as every layer reports it: the planner's exceptions (:attr:`KinoptError.detail`), the outcome
    of a task that failed, a failed job in the store, and the HTTP envelope ``{"error": {code, message,
    field}}``. code: stable machine code; message: for people; field: dotted path into the request, or None."""

    code: str
    message: str
    field: str | None = None

    def to_dict(self) -> dict[str, str | None]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ErrorDetail:
        field = data.get("field")
        return cls(str(data["code"]), str(data["message"]), None if field is None else str(field))


class KinoptError(Exception):
    """Base class of every error kinopt raises on purpose."""

    code: ErrorCode = ErrorCode.INTERNAL

    def __init__(self, message: str, field: str | None = None, code: ErrorCode | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field
        if code is not None:
            self.code = code

    @property
    def detail(self) -> ErrorDetail:
        return ErrorDetail(str(self.code), self.message, self.field)

    def to_dict(self) -> dict[str, str | None]:
        return self.detail.to_dict()

    def __str__(self) -> str:
        where = f" ({self.field})" if self.field else ""
        return f"{self.code}: {self.message}{where}"


class InvalidRequestError(KinoptError):
    """The request cannot be planned as posed (maps to HTTP 422 and status ``invalid_request``)."""

    code = ErrorCode.VALIDATION_ERROR


class InvalidBoundsError(InvalidRequestError):
    code = ErrorCode.INVALID_BOUNDS


class InvalidSceneError(InvalidRequestError):
    code = ErrorCode.INVALID_SCENE


class InvalidAssetError(InvalidSceneError):
    """A mesh, point cloud or OctoMap's content cannot be planned with (its topology, units, emptiness or file
    format: what no request schema can tell)."""

    code = ErrorCode.INVALID_ASSET


class ResourceLimitError(InvalidRequestError):
    """The request would need more memory or work than the resource limits allow (``planning.resources``), or a
    physical quantity is outside the range a plan can cover; ``field`` names what drives it."""

    code = ErrorCode.RESOURCE_LIMIT


class PlanningStopped(KinoptError):
    """A stage was stopped by its termination object (deadline or cancel) before it finished."""

    code = ErrorCode.TIMEOUT


class NoSolutionFound(KinoptError):
    """The sampler found no feasible trajectory within its budget ("not found", not "infeasible")."""

    code = ErrorCode.NO_SOLUTION
