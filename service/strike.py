"""After a rope strike: the matching contingency branch of a stored plan, or a re-solve from a measured state.

``POST /v1/plans/{id}/strike`` (the plan id is the job id) with the motor sign answers with the stored branch at
once; given the measured state (and optionally the time of the strike on the nominal plan) it re-solves the
broken-motor minimum-time OCP from that state, warm-started from the branch, in a worker process, and verifies
the result under the broken dynamics.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from kinopt.core.certificate import Certificate
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.ocp.contingency import resolve_branch
from kinopt.service.schemas import PlanRequestModel, StartModel, TrajectoryModel, to_problem, trajectory_model


class StrikeRequest(BaseModel):
    """sign: which motor went off (+1 or -1); state: the measured state, if the drone is off the plan;
    time_s: when the strike happened on the nominal plan's clock [s] (default: the planned crossing)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    sign: Literal[1, -1]
    state: StartModel | None = None
    time_s: float | None = Field(default=None, ge=0)


class StrikeResponse(BaseModel):
    plan_id: str
    sign: int
    source: Literal["stored", "resolved"]
    trajectory: TrajectoryModel
    certificate: Certificate
    solver_status: str
    solve_time_s: float


class NoContingency(Exception):
    """The plan has no verified contingency branches to strike."""


def _branch(result: dict[str, Any], sign: int) -> dict[str, Any]:
    cont = result.get("contingency") if result else None
    if not cont or not cont.get("verified"):
        raise NoContingency("the plan has no verified contingency branches (plan with options.contingency)")
    for b in cont["branches"]:
        if int(b["sign"]) == sign:
            return dict(b)
    raise NoContingency(f"the plan has no branch for sign {sign}")


def stored_answer(plan_id: str, result: dict[str, Any], sign: int) -> StrikeResponse:
    """The stored branch for ``sign``, at once."""
    b = _branch(result, sign)
    return StrikeResponse(
        plan_id=plan_id,
        sign=sign,
        source="stored",
        trajectory=TrajectoryModel.model_validate(b["trajectory"]),
        certificate=Certificate(**b["certificate"]),
        solver_status="stored",
        solve_time_s=0.0,
    )


def resolve_answer(
    plan_id: str, request: dict[str, Any], result: dict[str, Any], strike: dict[str, Any]
) -> dict[str, Any]:
    """Worker-process job: re-solve from the measured state. Plain JSON in and out."""
    req = PlanRequestModel.model_validate(request)
    problem, options = to_problem(req)
    st = StrikeRequest.model_validate(strike)
    assert st.state is not None
    b = _branch(result, st.sign)
    tm = b["trajectory"]
    branch = Trajectory(
        np.asarray(tm["times"]),
        np.asarray(tm["states"]),
        np.asarray(tm["controls"]),
        ControlHold(tm["control_hold"]),
        sign=st.sign,
    )
    s = st.state
    x = np.array([*s.position, s.yaw, s.pitch, s.speed])
    rec = resolve_branch(
        problem,
        branch,
        float(result["contingency"]["crossing_time_s"]),
        st.sign,
        x,
        st.time_s,
        ocp=options.ocp,
    )
    resp = StrikeResponse(
        plan_id=plan_id,
        sign=st.sign,
        source="resolved",
        trajectory=trajectory_model(rec.trajectory),  # type: ignore[arg-type]
        certificate=rec.certificate,
        solver_status=rec.solver_status,
        solve_time_s=rec.solve_time_s,
    )
    return resp.model_dump(mode="json")
