"""What this server plans at most (``Settings``), checked on the event loop before a plan is queued.

Besides the caps of the HTTP layer (budget, obstacles, OCP intervals), every plan, replan and strike re-solve is
run through the resource model (``kinopt.planning.resources``) with the server's limits
(``Settings.resource_limits``): arithmetic on the request, well under a millisecond, so a request that would
exhaust a worker is a 422 ``resource_limit`` naming the field before any planning starts. What the library
chooses by itself is kept within them (``within_limits``: the OCP's most intervals), as the workers plan it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from kinopt.core.errors import ErrorCode, ErrorDetail, KinoptError
from kinopt.core.problem import PlanningProblem
from kinopt.ocp.options import ContingencyMode
from kinopt.planning.format import PlanRequestModel, to_moving, to_problem, to_state
from kinopt.planning.options import PlanOptions
from kinopt.planning.resources import check_resources, within_limits
from kinopt.service.errors import ServiceError, ServiceErrorCode
from kinopt.service.models import ReplanRequestModel, StrikeRequest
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
    for i, ob in enumerate(req.scene.obstacles):
        if getattr(ob, "file", None) is not None:
            message = (
                "a server reads no files from its disk: upload the asset (POST /v1/assets), give asset_id"
            )
            raise ServiceError(
                422, ErrorDetail(ErrorCode.FILE_NOT_ALLOWED, message, f"scene.obstacles.{i}.file")
            )
    n = req.options.ocp_intervals
    if n is not None and n > settings.max_ocp_intervals:
        message = f"{n} OCP intervals; this server solves with at most {settings.max_ocp_intervals}"
        error = ErrorDetail(ServiceErrorCode.OCP_RESOLUTION_TOO_LARGE, message, "options.ocp_intervals")
        raise ServiceError(422, error)
    problem, options = _converted(req)
    _check(problem, options, settings)


def check_replan_limits(
    plan_request: dict[str, Any], plan_result: dict[str, Any], body: ReplanRequestModel, settings: Settings
) -> None:
    """The resource model on what a replan will plan (``planning.replan``): the stored plan's problem with the
    updated predictions (named ``moving_obstacles.*`` as in the replan body) and the replans' options."""
    # Imported here: planning.replan loads the pipeline (casadi), which only a replan needs.
    from kinopt.planning.replan import ReplanRequest, replan_options
    from kinopt.service.replanning import current_plan

    try:
        current = current_plan(plan_request, plan_result)
        _, options = to_problem(PlanRequestModel.model_validate(plan_request))
        scene = current.problem.scene
        moving = scene.moving
        if body.moving_obstacles is not None:
            moving = tuple(
                to_moving(m, scene.room, f"moving_obstacles.{i}") for i, m in enumerate(body.moving_obstacles)
            )
        rq = ReplanRequest(body.time_s, to_state(body.state), moving, body.start_delay_s, body.deadline_s)
        posed = replan_options(current, rq, options, 0.0)
        problem = dataclasses.replace(
            current.problem, scene=dataclasses.replace(scene, moving=moving), start=rq.state
        )
    except KinoptError as exc:
        raise ServiceError(422, exc.detail) from None
    _check(problem, posed, settings, moving_field="moving_obstacles")


def check_strike_limits(plan_request: dict[str, Any], body: StrikeRequest, settings: Settings) -> None:
    """The resource model on a strike re-solve (``planning.recovery.resolve_branch``): the broken-motor
    minimum-time OCP from the measured state, every static obstacle in its NLP, no escape, no contingency."""
    if body.state is None:
        return
    problem, options = _converted(PlanRequestModel.model_validate(plan_request))
    try:
        broken = dataclasses.replace(problem.vehicle, mode_sign=body.sign)
        problem = dataclasses.replace(problem, start=to_state(body.state), vehicle=broken)
    except KinoptError as exc:
        raise ServiceError(422, _as_state(exc.detail)) from None
    options = dataclasses.replace(
        options,
        escape=False,
        contingency=dataclasses.replace(options.contingency, mode=ContingencyMode.NONE),
        refine_options=dataclasses.replace(options.refine_options, active_radius_m=float("inf")),
    )
    limits = settings.resource_limits()
    try:
        check_resources(problem, within_limits(options, limits), limits)
    except KinoptError as exc:
        raise ServiceError(422, _as_state(exc.detail)) from None


def validate_problem(req: PlanRequestModel) -> None:
    """The planner's own checks (start and goal in the room, clear, within the bounds: about 1 ms): 422 with the
    planner's code and field."""
    try:
        problem, _ = to_problem(req)
        problem.validate()
    except KinoptError as exc:
        raise ServiceError(422, exc.detail) from None


def _converted(req: PlanRequestModel) -> tuple[PlanningProblem, PlanOptions]:
    try:
        return to_problem(req)
    except KinoptError as exc:
        raise ServiceError(422, exc.detail) from None


def _check(
    problem: PlanningProblem,
    options: PlanOptions,
    settings: Settings,
    moving_field: str = "scene.moving_obstacles",
) -> None:
    limits = settings.resource_limits()
    try:
        check_resources(problem, within_limits(options, limits), limits, moving_field)
    except KinoptError as exc:
        raise ServiceError(422, exc.detail) from None


def _as_state(detail: ErrorDetail) -> ErrorDetail:
    """A strike's measured state is the re-solve's start: name it as the strike body does (``state...``)."""
    if detail.field is not None and detail.field.split(".")[0] == "start":
        return dataclasses.replace(detail, field="state" + detail.field[len("start") :])
    return detail
