"""Replanning over HTTP: ``POST /v1/plans/{id}/replan`` (the plan id is a job id, or an earlier replan's id).

The server sends the stored plan (its request, on the plan clock, and its result) with the replan body to a
planning worker (``service.worker``), which runs :func:`planning.replan.replan` on its warm NLP cache. The new plan is
stored as a finished job whose request is the original one with the updated obstacle predictions, so it can be
viewed, listed and replanned from in turn; its result carries ``start_time_s``, where it begins on the plan clock.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from kinopt.core.certificate import Certificate
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.planning.replan import CurrentPlan, ReplanRequest, replan
from kinopt.service.schemas import (
    MAX_MOVING,
    MovingObstacleModel,
    PlanRequestModel,
    PlanResponseModel,
    StartModel,
    TrajectoryModel,
    moving_model,
    response_model,
    to_moving,
    to_problem,
    trajectory_model,
)

REPLAN_TASK = "replan"


class ReplanRequestModel(BaseModel):
    """time_s: now on the plan clock (t = 0 at the first plan's start) [s]; state: the measured state now;
    moving_obstacles: the updated predictions of every moving obstacle on the plan clock (omit to keep the
    current ones); start_delay_s: the new plan starts from the state predicted this far ahead along the current
    plan, which the drone keeps flying meanwhile [s]; deadline_s: planning budget (default: the start delay) [s];
    seed: random seed of the search."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    time_s: float = Field(ge=0)
    state: StartModel
    moving_obstacles: list[MovingObstacleModel] | None = Field(default=None, max_length=MAX_MOVING)
    start_delay_s: float = Field(default=0.4, ge=0, le=10)
    deadline_s: float | None = Field(default=None, gt=0, le=60)
    seed: int = Field(default=0, ge=0, le=2**32 - 1)


class ReplanResponseModel(BaseModel):
    """plan_id: the new plan (replan from it next); start_time_s: where its trajectory begins on the plan clock;
    prefix: the committed motion from time_s to start_time_s (times from 0), flown from the measured state, and
    its certificate against the updated predictions; latency_s: planning wall time in the worker; on_time:
    latency within the start delay; plan: the new plan (its trajectory starts at the end of the prefix)."""

    plan_id: str
    parent_id: str
    time_s: float
    start_time_s: float
    start_delay_s: float
    latency_s: float
    on_time: bool
    prefix: TrajectoryModel
    prefix_certificate: Certificate
    plan: PlanResponseModel


def _trajectory(tm: dict[str, Any]) -> Trajectory:
    return Trajectory(
        np.asarray(tm["times"], dtype=float),
        np.asarray(tm["states"], dtype=float),
        np.asarray(tm["controls"], dtype=float),
        ControlHold(tm["control_hold"]),
        int(tm.get("sign", 0)),
    )


def current_plan(request: dict[str, Any], result: dict[str, Any]) -> CurrentPlan:
    """The stored plan (request on the plan clock, result) as the core's :class:`CurrentPlan`."""
    req = PlanRequestModel.model_validate(request)
    problem, _ = to_problem(req)
    status = PlanStatus(result["status"])
    return CurrentPlan(
        problem,
        _trajectory(result["trajectory"]),
        float(result.get("start_time_s") or 0.0),
        reaches_goal=status is not PlanStatus.ESCAPE,
    )


def run_replan(task: dict[str, Any]) -> dict[str, Any]:
    """Worker-process job. In: ``{task, plan_request, plan_result, replan}`` (JSON). Out: ``{status, replan,
    request}``: the plan status, the replan response without its ids, and the new plan's request (updated
    predictions, plan clock, starting where the prefix ends)."""
    req = PlanRequestModel.model_validate(task["plan_request"])
    body = ReplanRequestModel.model_validate(task["replan"])
    current = current_plan(task["plan_request"], task["plan_result"])
    _, options = to_problem(req)
    room = current.problem.scene.room
    moving = None
    if body.moving_obstacles is not None:
        moving = tuple(
            to_moving(m, room, f"moving_obstacles.{i}") for i, m in enumerate(body.moving_obstacles)
        )
    s = body.state
    rq = ReplanRequest(
        body.time_s,
        (*s.position, s.yaw, s.pitch, s.speed),
        moving,
        body.start_delay_s,
        body.deadline_s,
    )
    out = replan(current, rq, dataclasses.replace(options, seed=body.seed))
    new_request = req.model_copy(deep=True)
    if moving is not None:
        new_request.scene.moving_obstacles = [moving_model(m) for m in moving]
    x = out.prefix.states[-1]
    new_request.start = StartModel(
        position=(float(x[0]), float(x[1]), float(x[2])),
        yaw=float(x[3]),
        pitch=float(x[4]),
        speed=float(x[5]),
    )
    response = {
        "time_s": body.time_s,
        "start_time_s": out.start_time_s,
        "start_delay_s": out.start_delay_s,
        "latency_s": out.latency_s,
        "on_time": out.on_time,
        "prefix": trajectory_model(out.prefix).model_dump(mode="json"),  # type: ignore[union-attr]
        "prefix_certificate": out.prefix_certificate.to_dict(),
        "plan": response_model(out.result, out.start_time_s).model_dump(mode="json"),
    }
    return {
        "status": str(out.result.status),
        "replan": response,
        "request": new_request.model_dump(mode="json"),
    }
