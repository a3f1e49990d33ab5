"""Replanning over HTTP: ``POST /v1/plans/{id}/replan`` (the plan id is a job id, or an earlier replan's id).

The server sends the stored plan (its request, on the plan clock, and its result) with the replan body to a
planning worker (``service.worker``), which runs :func:`planning.replan.replan` on its warm NLP cache. The new plan is
stored as a finished job whose request is the original one with the updated obstacle predictions, so it can be
viewed, listed and replanned from in turn; its result carries ``start_time_s``, where it begins on the plan clock.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from kinopt.core.status import PlanStatus
from kinopt.planning.format import (
    PlanRequestModel,
    dump_result,
    moving_model,
    state_model,
    to_moving,
    to_problem,
    to_state,
    to_trajectory,
    trajectory_model,
)
from kinopt.planning.replan import CurrentPlan, ReplanRequest, replan
from kinopt.planning.resources import ResourceLimits, within_limits
from kinopt.service.models import ReplanRequestModel
from kinopt.service.tasks import ReplanTask


def current_plan(request: dict[str, Any], result: dict[str, Any]) -> CurrentPlan:
    """The stored plan (request on the plan clock, result) as the core's :class:`CurrentPlan`."""
    req = PlanRequestModel.model_validate(request)
    problem, _ = to_problem(req)
    status = PlanStatus(result["status"])
    cont = result.get("contingency") or {}
    branches = tuple(
        (int(b["sign"]), dataclasses.replace(to_trajectory(b["trajectory"]), sign=int(b["sign"])))
        for b in (cont.get("branches") or [])
        if cont.get("verified") and int(b["sign"]) != 0
    )
    return CurrentPlan(
        problem,
        to_trajectory(result["trajectory"]),
        float(result.get("start_time_s") or 0.0),
        reaches_goal=status is not PlanStatus.ESCAPE,
        branches=branches,
    )


def run_replan(task: ReplanTask, limits: ResourceLimits | None = None) -> dict[str, Any]:
    """Worker-process job. Out (JSON): ``{status, replan, request}``: the plan status, the replan response
    without its ids, and the new plan's request (updated predictions, plan clock, starting where the prefix
    ends). ``limits``: the server's resource limits (None: the library's)."""
    req = PlanRequestModel.model_validate(task.plan_request)
    body = ReplanRequestModel.model_validate(task.replan)
    current = current_plan(task.plan_request, task.plan_result)
    _, options = to_problem(req)
    room = current.problem.scene.room
    moving = None
    if body.moving_obstacles is not None:
        moving = tuple(
            to_moving(m, room, f"moving_obstacles.{i}") for i, m in enumerate(body.moving_obstacles)
        )
    rq = ReplanRequest(
        body.time_s,
        to_state(body.state),
        moving,
        body.start_delay_s,
        body.deadline_s,
    )
    options = dataclasses.replace(options, seed=body.seed, resources=limits or options.resources)
    options = within_limits(options, options.resources)
    out = replan(current, rq, options)
    new_request = req.model_copy(deep=True)
    if moving is not None:
        new_request.scene.moving_obstacles = [moving_model(m) for m in moving]
    new_request.start = state_model(out.prefix.states[-1])
    response = {
        "time_s": body.time_s,
        "start_time_s": out.start_time_s,
        "start_delay_s": out.start_delay_s,
        "latency_s": out.latency_s,
        "on_time": out.on_time,
        "prefix": trajectory_model(out.prefix).model_dump(mode="json"),
        "prefix_certificate": out.prefix_certificate.to_dict(),
        "plan": dump_result(out.result, out.start_time_s),
    }
    return {
        "status": str(out.result.status),
        "replan": response,
        "request": new_request.model_dump(mode="json"),
    }
