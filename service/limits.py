"""What this server plans at most (``Settings``), checked on the event loop before a plan is queued."""

from __future__ import annotations

from kinopt.core.errors import ErrorCode, ErrorDetail, KinoptError
from kinopt.planning.format import PlanRequestModel, to_problem
from kinopt.service.errors import ServiceError, ServiceErrorCode
from kinopt.service.settings import Settings


def check_limits(req: PlanRequestModel, settings: Settings, budget_cap_s: float, what: str) -> None:
    """422 naming the field when a request is larger than this server plans."""
    if req.options.budget_s > budget_cap_s:
        message = f"{what} are capped at {budget_cap_s} s"
        raise ServiceError(422, ErrorDetail(ErrorCode.BUDGET_TOO_LARGE, message, "options.budget_s"))
    if len(req.scene.obstacles) > settings.max_obstacles:
        message = (
            f"{len(req.scene.obstacles)} obstacles; this server plans with at most {settings.max_obstacles}"
        )
        raise ServiceError(422, ErrorDetail(ServiceErrorCode.TOO_MANY_OBSTACLES, message, "scene.obstacles"))
    n = req.options.ocp_intervals
    if n is not None and n > settings.max_ocp_intervals:
        message = f"{n} OCP intervals; this server solves with at most {settings.max_ocp_intervals}"
        error = ErrorDetail(ServiceErrorCode.OCP_RESOLUTION_TOO_LARGE, message, "options.ocp_intervals")
        raise ServiceError(422, error)


def validate_problem(req: PlanRequestModel) -> None:
    """The planner's own checks (start and goal in the room, clear, within the bounds: about 1 ms): 422 with the
    planner's code and field."""
    try:
        problem, _ = to_problem(req)
        problem.validate()
    except KinoptError as exc:
        raise ServiceError(422, exc.detail) from None
