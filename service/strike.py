"""After a rope strike: the matching contingency branch of a stored plan, or a re-solve from a measured state.

``POST /v1/plans/{id}/strike`` (the plan id is the job id) with the motor sign answers with the stored branch at
once; given the measured state (and optionally the time of the strike on the nominal plan) it re-solves the
broken-motor minimum-time OCP from that state in a worker process (``planning.recovery``: any speed, the plane
kept, an escape to hover when no recovery verifies), and the answer's ``status`` follows the certificate.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.errors import KinoptError
from kinopt.core.status import PlanStatus
from kinopt.planning.format import (
    PlanRequestModel,
    TrajectoryModel,
    to_problem,
    to_state,
    to_trajectory,
    trajectory_model,
)
from kinopt.planning.recovery import resolve_branch
from kinopt.service.models import StrikeRequest, StrikeResponse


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
    cert = Certificate(**b["certificate"])
    return StrikeResponse(
        plan_id=plan_id,
        sign=sign,
        source="stored",
        status=PlanStatus.OPTIMAL if cert.passed else PlanStatus.NO_SOLUTION,
        reason=cert.reason,
        trajectory=TrajectoryModel.model_validate(b["trajectory"]),
        certificate=cert,
        solver_status="stored",
        solve_time_s=0.0,
        required_clearance_m=cert.required_clearance_m,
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
    branch = dataclasses.replace(to_trajectory(b["trajectory"]), sign=st.sign)
    x = np.array(to_state(st.state))
    try:
        rec = resolve_branch(
            problem,
            branch,
            float(result["contingency"]["crossing_time_s"]),
            st.sign,
            x,
            st.time_s,
            ocp=options.ocp,
        )
    except KinoptError as exc:
        # The measured state is the re-solve's start: name it as the strike body does (``state...``).
        if exc.field is not None and exc.field.split(".")[0] == "start":
            exc.field = "state" + exc.field[len("start") :]
        raise
    resp = StrikeResponse(
        plan_id=plan_id,
        sign=st.sign,
        source=rec.source,
        status=rec.status,
        reason=rec.reason,
        trajectory=None if rec.trajectory is None else trajectory_model(rec.trajectory),
        certificate=rec.certificate,
        solver_status=rec.solver_status,
        solve_time_s=rec.solve_time_s,
        iterations=rec.iterations,
        brake_s=rec.brake_s,
        required_clearance_m=rec.required_clearance_m,
    )
    return resp.model_dump(mode="json")
