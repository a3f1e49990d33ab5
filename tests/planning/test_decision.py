"""The pipeline's decision (``planning.decision.decide``) over hand-built stage records: every branch, no solver."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from kinopt.core.certificate import Certificate
from kinopt.core.geometry.grid import LowerBound
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.ocp.contingency import ContingencyPlan
from kinopt.ocp.min_time import OCPResult
from kinopt.ocp.options import ContingencyMode, OCPSolver
from kinopt.ocp.refine import Refinement
from kinopt.planning.decision import (
    NO_TIME_TO_REFINE,
    SAME_SIDE_CROSSING,
    START_ON_PLANE,
    decide,
    escape_wanted,
    ocp_stage_report,
)
from kinopt.planning.records import (
    BoundRecord,
    ContingencyCase,
    ContingencyRecord,
    EscapeCheck,
    EscapeRecord,
    OCPRecord,
    Outcome,
    Records,
    SeedRecord,
)
from kinopt.planning.result import SeedStage


def trajectory(duration_s: float) -> Trajectory:
    return Trajectory(np.array([0.0, duration_s]), np.zeros((2, 6)), np.zeros((2, 3)), ControlHold.LINEAR)


def certificate(passed: bool = True, reason: str = "") -> Certificate:
    return Certificate(passed, passed, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 2, 0, reason)


def refinement(
    start: str,
    duration_s: float,
    success: bool = True,
    passed: bool = True,
    status: str = "Solve_Succeeded",
    solver: OCPSolver = OCPSolver.IPOPT,
) -> Refinement:
    result = OCPResult(
        trajectory(duration_s), success, status, 10, 0.0, 0.5, 0.1, False, 20, duration_s, solver
    )
    return Refinement(
        start, result, certificate(passed, "" if passed else "clearance -0.01 m"), 1, 0.5, 0.1, 10, 2
    )


SEED = trajectory(12.0)
SEED_CERT = certificate()
ESCAPE = trajectory(2.0)
ESCAPE_CERT = certificate()
GUIDE = refinement("guide", 10.0)
GUIDE_SLOW = refinement("guide", 13.0)
FROM_SEED = refinement("seed", 10.5)
DIVERGED = refinement("guide", 11.0, success=False, passed=False, status="Infeasible_Problem_Detected")
UNVERIFIED = refinement("seed", 11.5, passed=False)
STOPPED_FEASIBLE = refinement("guide", 11.0, success=False, status="Deadline_Reached")
NOMINAL = trajectory(10.8)
NOMINAL_CERT = certificate()


def contingency_plan(verified: bool = True) -> ContingencyPlan:
    return ContingencyPlan(
        ContingencyMode.NOMINAL,
        0.1,
        5.0,
        (5.0, 3.0, 1.5, 0.0, 0.0, 0.6),
        NOMINAL,
        NOMINAL_CERT,
        (),
        1,
        verified,
        "" if verified else "plus branch: clearance -0.02 m",
        "Solve_Succeeded",
        50,
        1.0,
        2.0,
        10.0,
        0.8,
    )


CPLAN = contingency_plan()
CPLAN_FAILED = contingency_plan(verified=False)


def records(
    seed: bool = True,
    tried: tuple[Refinement, ...] = (),
    *,
    enabled: bool = True,
    from_seed: bool = False,
    seed_cancelled: bool = False,
    ocp_cancelled: bool = False,
    planner_cancelled: bool = False,
    stop_reason: str = "",
    escape: bool = False,
    escape_check: EscapeCheck | None = None,
    contingency: ContingencyRecord | None = None,
) -> Records:
    stage = SeedStage("rrt", 1.0, 1, 100, 100, SEED.duration if seed else None)
    return Records(
        BoundRecord(LowerBound(9.0, 8.0, np.zeros((2, 3)), 0.2), 0.01),
        EscapeRecord(ESCAPE, 0.01) if escape else None,
        SeedRecord(
            SEED if seed else None,
            SEED_CERT if seed else None,
            None,
            stage,
            stop_reason,
            planner_cancelled,
            seed_cancelled,
        ),
        OCPRecord(tried, enabled, from_seed, ocp_cancelled),
        escape_check,
        contingency,
    )


@dataclass(frozen=True)
class Case:
    records: Records
    status: PlanStatus
    reason: str  # the reason exactly
    chosen: Trajectory | None
    certificate: Certificate | None
    stage_start: str | None  # the OCP stage reported (its start), None: no OCP stage
    contingency: ContingencyPlan | None = None


GUARDED = records(tried=(GUIDE,))  # the plain plan: optimal from the guide
NO_SEED_FAILURES = (
    "no seed found within the budget; OCP from guide: did not converge: Infeasible_Problem_Detected"
)

CASES: dict[str, Case] = {
    # 1. cancelled
    "cancelled during the seed search": Case(
        records(seed=False, tried=(DIVERGED, GUIDE), seed_cancelled=True),
        PlanStatus.CANCELLED,
        "cancelled",
        None,
        None,
        "guide",
    ),
    "cancelled before any OCP": Case(
        records(seed=False, seed_cancelled=True), PlanStatus.CANCELLED, "cancelled", None, None, None
    ),
    "cancelled during the OCP from the seed": Case(
        records(tried=(GUIDE, FROM_SEED), from_seed=True, ocp_cancelled=True),
        PlanStatus.CANCELLED,
        "cancelled during refinement",
        None,
        None,
        "seed",
    ),
    # 2. a verified refinement
    "the fastest verified refinement is optimal": Case(
        records(tried=(FROM_SEED, GUIDE, UNVERIFIED)),
        PlanStatus.OPTIMAL,
        "",
        GUIDE.result.trajectory,
        GUIDE.certificate,
        "guide",
    ),
    "a verified refinement without a seed is optimal": Case(
        records(seed=False, tried=(GUIDE,)),
        PlanStatus.OPTIMAL,
        "",
        GUIDE.result.trajectory,
        GUIDE.certificate,
        "guide",
    ),
    "a refinement slower than its seed gives the seed": Case(
        records(tried=(GUIDE_SLOW,)),
        PlanStatus.SEED_ONLY,
        "OCP result is slower than its seed",
        SEED,
        SEED_CERT,
        "guide",
    ),
    "a cancel flag after a skipped OCP from the seed does not cancel": Case(
        records(tried=(GUIDE,), ocp_cancelled=True),
        PlanStatus.OPTIMAL,
        "",
        GUIDE.result.trajectory,
        GUIDE.certificate,
        "guide",
    ),
    # 3. no seed
    "an unconverged iterate that verified": Case(
        records(seed=False, tried=(DIVERGED, STOPPED_FEASIBLE), escape=True),
        PlanStatus.SEED_ONLY,
        "OCP from guide stopped before converging (Deadline_Reached); its last iterate passed verification",
        STOPPED_FEASIBLE.result.trajectory,
        STOPPED_FEASIBLE.certificate,
        "guide",
    ),
    "the verified escape motion": Case(
        records(seed=False, tried=(DIVERGED,), escape=True, escape_check=EscapeCheck(ESCAPE_CERT)),
        PlanStatus.ESCAPE,
        f"no plan to the goal: {NO_SEED_FAILURES}",
        ESCAPE,
        ESCAPE_CERT,
        "guide",
    ),
    "an escape candidate that failed its check": Case(
        records(seed=False, tried=(DIVERGED,), escape=True, escape_check=EscapeCheck(None, "hit at rest")),
        PlanStatus.NO_SOLUTION,
        f"{NO_SEED_FAILURES}; no escape motion: hit at rest",
        None,
        None,
        "guide",
    ),
    "no seed, no OCP, no escape": Case(
        records(seed=False, stop_reason="no seed within 10.0 s"),
        PlanStatus.NO_SOLUTION,
        "no seed within 10.0 s",
        None,
        None,
        None,
    ),
    "no seed and the OCP failed": Case(
        records(seed=False, tried=(DIVERGED,)), PlanStatus.NO_SOLUTION, NO_SEED_FAILURES, None, None, "guide"
    ),
    "the planner stopped on the cancel flag (no escape then)": Case(
        records(seed=False, planner_cancelled=True, stop_reason="cancelled", escape=True),
        PlanStatus.CANCELLED,
        "cancelled",
        None,
        None,
        None,
    ),
    # 4. a seed, no verified refinement
    "refinement disabled": Case(
        records(enabled=False), PlanStatus.SEED_ONLY, "refinement disabled", SEED, SEED_CERT, None
    ),
    "cancelled before refinement": Case(
        records(ocp_cancelled=True),
        PlanStatus.SEED_ONLY,
        "cancelled before refinement",
        SEED,
        SEED_CERT,
        None,
    ),
    "no time left for refinement": Case(
        records(), PlanStatus.SEED_ONLY, NO_TIME_TO_REFINE, SEED, SEED_CERT, None
    ),
    "every start failed": Case(
        records(tried=(DIVERGED, UNVERIFIED), from_seed=True),
        PlanStatus.SEED_ONLY,
        "OCP from guide: did not converge: Infeasible_Problem_Detected; "
        "OCP from seed: result failed verification: clearance -0.01 m",
        SEED,
        SEED_CERT,
        "seed",
    ),
    # 5. the contingency stage
    "contingency not needed": Case(
        dataclasses.replace(GUARDED, contingency=ContingencyRecord(ContingencyCase.NOT_NEEDED)),
        PlanStatus.OPTIMAL,
        "",
        GUIDE.result.trajectory,
        GUIDE.certificate,
        "guide",
    ),
    "same side of the rope plane, but the plan crosses": Case(
        dataclasses.replace(GUARDED, contingency=ContingencyRecord(ContingencyCase.SAME_SIDE_CROSSING)),
        PlanStatus.NO_SOLUTION,
        SAME_SIDE_CROSSING,
        None,
        None,
        "guide",
    ),
    "the start on the rope plane": Case(
        dataclasses.replace(GUARDED, contingency=ContingencyRecord(ContingencyCase.START_ON_PLANE)),
        PlanStatus.NO_SOLUTION,
        START_ON_PLANE,
        None,
        None,
        "guide",
    ),
    "no budget left for the contingency plan": Case(
        dataclasses.replace(GUARDED, contingency=ContingencyRecord(ContingencyCase.NO_BUDGET)),
        PlanStatus.NO_SOLUTION,
        "budget exhausted before the contingency plan",
        None,
        None,
        "guide",
    ),
    "cancelled during the contingency plan": Case(
        dataclasses.replace(
            GUARDED, contingency=ContingencyRecord(ContingencyCase.SOLVED, CPLAN, 1, cancelled=True)
        ),
        PlanStatus.CANCELLED,
        "cancelled during the contingency plan",
        None,
        None,
        "guide",
        CPLAN,
    ),
    "a verified contingency plan": Case(
        dataclasses.replace(GUARDED, contingency=ContingencyRecord(ContingencyCase.SOLVED, CPLAN, 1)),
        PlanStatus.OPTIMAL,
        "",
        NOMINAL,
        NOMINAL_CERT,
        "guide",
        CPLAN,
    ),
    "a contingency plan that failed (after the retry)": Case(
        dataclasses.replace(GUARDED, contingency=ContingencyRecord(ContingencyCase.SOLVED, CPLAN_FAILED, 2)),
        PlanStatus.NO_SOLUTION,
        "no verified contingency plan: plus branch: clearance -0.02 m",
        None,
        None,
        "guide",
        CPLAN_FAILED,
    ),
}


@pytest.mark.parametrize("case", CASES.values(), ids=CASES.keys())
def test_decide(case: Case) -> None:
    out = decide(case.records)
    assert isinstance(out, Outcome)
    assert (out.status, out.reason) == (case.status, case.reason)
    assert out.trajectory is case.chosen and out.certificate is case.certificate
    assert (out.trajectory is None) == (not out.status.has_trajectory)
    assert (out.ocp_stage.start if out.ocp_stage else None) == case.stage_start
    assert out.contingency is case.contingency
    again = decide(case.records)  # pure: the same records, the same answer
    assert (again.status, again.reason) == (out.status, out.reason) and again.trajectory is out.trajectory


def test_the_escape_check_is_wanted_exactly_where_decide_reads_it() -> None:
    wanted = records(seed=False, tried=(DIVERGED,), escape=True)
    assert escape_wanted(wanted.seed, wanted.ocp, wanted.escape)
    with pytest.raises(ValueError, match="escape_check"):
        decide(wanted)
    for name in (
        "an unconverged iterate that verified",
        "the planner stopped on the cancel flag (no escape then)",
    ):
        r = CASES[name].records
        assert not escape_wanted(r.seed, r.ocp, r.escape)
    with_seed = records(escape=True)
    assert not escape_wanted(with_seed.seed, with_seed.ocp, with_seed.escape)


def test_a_solved_contingency_record_needs_its_plan() -> None:
    with pytest.raises(ValueError, match="plan"):
        decide(dataclasses.replace(GUARDED, contingency=ContingencyRecord(ContingencyCase.SOLVED)))


def test_the_ocp_stage_names_the_solver_that_answered_and_sums_the_starts() -> None:
    fatrop = refinement("guide", 10.0, solver=OCPSolver.FATROP)
    stage = ocp_stage_report(fatrop, (fatrop, FROM_SEED))
    assert stage.solver == "fatrop" and type(stage.solver) is str
    assert stage.start == "guide" and [s.start for s in stage.starts] == ["guide", "seed"]
    assert stage.solve_time_s == pytest.approx(1.0) and stage.build_time_s == pytest.approx(0.2)
    assert ocp_stage_report(FROM_SEED, (FROM_SEED,)).solver == "ipopt"


def test_a_start_that_meets_the_goal_is_optimal_when_its_hold_verifies() -> None:
    from kinopt.planning.records import GoalRecord

    hold = trajectory(0.01)
    verified = dataclasses.replace(records(seed=False), at_goal=GoalRecord(hold, certificate()))
    out = decide(verified)
    assert out.status is PlanStatus.OPTIMAL and out.trajectory is hold and out.ocp_stage is None
    failed = dataclasses.replace(records(), at_goal=GoalRecord(hold, certificate(False, "hit")))
    assert decide(failed).trajectory is SEED  # a hold that fails verification is planned like any start
