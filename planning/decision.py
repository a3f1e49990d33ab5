"""The pipeline's one decision: status, reason and answer from the stage records (``planning.records``).

:func:`decide` is pure: it reads the records and nothing else (no solver, no verifier, no clock, no cancel
flag; whatever the stages observed is in their records). The order of its rules:

0. the start already meets the goal and holding it for one verifier step verified -> ``optimal`` (nothing is
   faster; no OCP ran);
1. cancelled (during the seed search, or during the OCP from the seed) -> ``cancelled``;
2. the fastest verified refinement -> ``optimal``, unless the verified seed is faster (``seed_only``);
3. no seed: the fastest refinement whose last iterate verified although the solver had not converged ->
   ``seed_only``; else the verified escape motion -> ``escape``; else ``no_solution`` (``cancelled`` when the
   planner stopped on the cancel flag) with why;
4. a seed but no verified refinement -> ``seed_only`` with why (refinement disabled, no time left for it, or
   each start's failure);
5. with a contingency record, the plain outcome above is the contingency stage's warm start, and its case
   decides: ``not_needed`` keeps the plain outcome; ``same_side_crossing`` and ``no_budget`` give
   ``no_solution``; ``solved`` gives ``cancelled``, ``optimal`` (the nominal trajectory, every branch verified)
   or ``no_solution`` with the contingency plan's reason.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from kinopt.core.status import PlanStatus
from kinopt.planning.records import (
    ContingencyCase,
    ContingencyRecord,
    EscapeRecord,
    OCPRecord,
    Outcome,
    Records,
    SeedRecord,
)
from kinopt.planning.result import OCPStage, StageTiming, StartReport

if TYPE_CHECKING:
    from kinopt.ocp.refine import Refinement

SAME_SIDE_CROSSING = (
    "start and goal lie on the same side of the rope plane but the plan crosses it; "
    "contingency plans handle one crossing from the start's side to the goal's"
)

# Also when time was left, but less than a refinement costs (ocp.refine.round_cost_s: an NLP build, a few
# iterations, the verification; the first NLP on a mesh's distance field also derives its spline).
NO_TIME_TO_REFINE = "the budget left did not cover a refinement (its NLP build, a solve and the verification)"

START_ON_PLANE = (
    "the start lies on the rope plane: a strike may come at once, so there is no flight before it to plan; "
    "plan from a start off the plane, or without contingency"
)


def decide(records: Records) -> Outcome:
    """The outcome of a plan from its stage records (see the module docstring)."""
    plain = _plain(records)
    if records.contingency is None:
        return plain
    return _guarded(plain, records.contingency)


def escape_wanted(seed: SeedRecord, ocp: OCPRecord, escape: EscapeRecord | None) -> bool:
    """Whether :func:`decide` will consider the escape motion (so ``Records.escape_check`` must be given): no
    seed, no refinement whose iterate verified, a candidate, and no cancel."""
    return (
        seed.trajectory is None
        and not seed.cancelled
        and not seed.planner_cancelled
        and not any(r.certificate.passed for r in ocp.refinements)
        and escape is not None
        and escape.candidate is not None
    )


def timeline(records: Records) -> tuple[StageTiming, ...]:
    """Every stage that ran, in the order it started, on the plan's clock."""
    out: list[StageTiming] = []
    if records.at_goal is not None:
        out.append(StageTiming("at_goal", records.at_goal.started_s, records.at_goal.finished_s))
    if records.at_goal is None or not records.at_goal.certificate.passed:
        out.append(StageTiming("lower_bound", records.bound.started_s, records.bound.finished_s))
    if records.escape is not None:
        out.append(StageTiming("escape", records.escape.started_s, records.escape.finished_s))
    out += [StageTiming("ocp", r.started_s, r.finished_s, r.start) for r in records.ocp.refinements]
    if records.ocp.classes is not None:
        out.append(StageTiming("guide_classes", *records.ocp.classes))
    stage = records.seed.stage
    if stage.attempts:
        out.append(StageTiming("seed", stage.started_s, stage.finished_s))
    if records.escape_check is not None:
        check = records.escape_check
        out.append(StageTiming("escape_check", check.started_s, check.finished_s))
    if records.contingency is not None:
        c = records.contingency
        out.append(StageTiming("contingency", c.started_s, c.finished_s))
    return tuple(sorted(out, key=lambda t: t.started_s))


def first_feasible_s(records: Records) -> float | None:
    """When the first verified trajectory to the goal existed [s, plan clock]: the start's hold in the goal, a
    refinement's first verified result (converged or not), or the verified seed (at the end of its stage,
    right after its verification); None when none did."""
    times: list[float] = []
    if records.at_goal is not None and records.at_goal.certificate.passed:
        times.append(records.at_goal.finished_s)
    times += [r.feasible_s for r in records.ocp.refinements if r.feasible_s is not None]
    if records.seed.trajectory is not None:
        times.append(records.seed.stage.finished_s)
    return min(times) if times else None


def ocp_stage_report(best: Refinement, tried: tuple[Refinement, ...]) -> OCPStage:
    """The OCP stage of the answer: the refinement that produced it (its solver, as it answered), with every
    start tried, their summed build and solve times, and when the first began and the last ended."""
    res = best.result
    return OCPStage(
        solver=str(res.solver),
        start=best.start,
        status=res.solver_status,
        success=res.success,
        iterations=best.iterations,
        rounds=best.rounds,
        constraint_violation=res.constraint_violation,
        build_time_s=sum(r.build_time_s for r in tried),
        solve_time_s=sum(r.solve_time_s for r in tried),
        cached=res.cached,
        intervals=res.intervals,
        active_obstacles=best.active_obstacles,
        duration_s=res.trajectory.duration,
        verified=best.certificate.passed,
        starts=tuple(_start_report(r) for r in tried),
        started_s=min(r.started_s for r in tried),
        finished_s=max(r.finished_s for r in tried),
    )


def _start_report(r: Refinement) -> StartReport:
    return StartReport(
        r.start,
        r.verified,
        r.result.solver_status,
        r.result.trajectory.duration,
        r.solve_time_s,
        r.build_time_s,
        r.iterations,
        r.rounds,
        r.started_s,
        r.finished_s,
        r.feasible_s,
    )


def _failure(r: Refinement) -> str:
    if not r.result.success:
        return f"did not converge: {r.result.solver_status}"
    return f"result failed verification: {r.certificate.reason}"


def _failures(tried: tuple[Refinement, ...]) -> str:
    return "; ".join(f"OCP from {r.start}: {_failure(r)}" for r in tried)


def _plain(records: Records) -> Outcome:
    """Rules 0-4 of the module docstring."""
    seed, ocp = records.seed, records.ocp
    tried = ocp.refinements
    if records.at_goal is not None and records.at_goal.certificate.passed:
        return Outcome(PlanStatus.OPTIMAL, "", records.at_goal.trajectory, records.at_goal.certificate, None)
    if seed.cancelled:
        return Outcome(
            PlanStatus.CANCELLED,
            "cancelled",
            None,
            None,
            ocp_stage_report(tried[0], tried) if tried else None,
        )
    if ocp.from_seed and ocp.cancelled:
        return Outcome(
            PlanStatus.CANCELLED,
            "cancelled during refinement",
            None,
            None,
            ocp_stage_report(tried[-1], tried),
        )
    verified = [r for r in tried if r.verified]
    if verified:
        best = min(verified, key=lambda r: r.result.trajectory.duration)
        stage = ocp_stage_report(best, tried)
        if seed.trajectory is not None and best.result.trajectory.duration > seed.trajectory.duration:
            return Outcome(
                PlanStatus.SEED_ONLY,
                "OCP result is slower than its seed",
                seed.trajectory,
                seed.certificate,
                stage,
            )
        return Outcome(PlanStatus.OPTIMAL, "", best.result.trajectory, best.certificate, stage)
    if seed.trajectory is None:
        return _without_seed(records)
    if not ocp.enabled:
        return Outcome(PlanStatus.SEED_ONLY, "refinement disabled", seed.trajectory, seed.certificate, None)
    if not tried:
        why = "cancelled before refinement" if ocp.cancelled else NO_TIME_TO_REFINE
        return Outcome(PlanStatus.SEED_ONLY, why, seed.trajectory, seed.certificate, None)
    last = ocp_stage_report(tried[-1], tried)
    return Outcome(PlanStatus.SEED_ONLY, _failures(tried), seed.trajectory, seed.certificate, last)


def _without_seed(records: Records) -> Outcome:
    """No seed and no verified refinement: an iterate that verified, the escape motion, or nothing."""
    seed, tried = records.seed, records.ocp.refinements
    last = ocp_stage_report(tried[-1], tried) if tried else None
    feasible = [r for r in tried if r.certificate.passed]
    if feasible:
        # Stopped (deadline) before converging, but its last iterate verified: a feasible trajectory to the
        # goal, better than none (the seed_only contract: verified, not optimal).
        best = min(feasible, key=lambda r: r.result.trajectory.duration)
        return Outcome(
            PlanStatus.SEED_ONLY,
            f"OCP from {best.start} stopped before converging ({best.result.solver_status}); its last iterate "
            "passed verification",
            best.result.trajectory,
            best.certificate,
            ocp_stage_report(best, tried),
        )
    why = seed.stop_reason or "no seed found within the budget"
    if tried:
        why += "; " + _failures(tried)
    escape, check = records.escape, records.escape_check
    if escape is not None and escape_wanted(seed, records.ocp, escape):
        if check is None:
            raise ValueError("the escape motion is wanted but was not checked (Records.escape_check)")
        if check.certificate is not None:
            why = f"no plan to the goal: {why}"
            return Outcome(PlanStatus.ESCAPE, why, escape.candidate, check.certificate, last)
        why += f"; no escape motion: {check.why_not}"
    status = PlanStatus.CANCELLED if seed.planner_cancelled else PlanStatus.NO_SOLUTION
    return Outcome(status, why, None, None, last)


def _guarded(plain: Outcome, record: ContingencyRecord) -> Outcome:
    """Rule 5 of the module docstring."""
    case = record.case
    if case is ContingencyCase.NOT_NEEDED:
        return plain
    if case is ContingencyCase.SAME_SIDE_CROSSING:
        return Outcome(PlanStatus.NO_SOLUTION, SAME_SIDE_CROSSING, None, None, plain.ocp_stage)
    if case is ContingencyCase.START_ON_PLANE:
        return Outcome(PlanStatus.NO_SOLUTION, START_ON_PLANE, None, None, plain.ocp_stage)
    if case is ContingencyCase.NO_BUDGET:
        return Outcome(
            PlanStatus.NO_SOLUTION,
            "budget exhausted before the contingency plan",
            None,
            None,
            plain.ocp_stage,
        )
    cplan = record.plan
    if cplan is None:
        raise ValueError("a solved contingency record carries its plan")
    if record.cancelled:
        return Outcome(
            PlanStatus.CANCELLED,
            "cancelled during the contingency plan",
            None,
            None,
            plain.ocp_stage,
            cplan,
        )
    if cplan.verified:
        return Outcome(
            PlanStatus.OPTIMAL, "", cplan.nominal, cplan.nominal_certificate, plain.ocp_stage, cplan
        )
    return Outcome(
        PlanStatus.NO_SOLUTION,
        f"no verified contingency plan: {cplan.reason}",
        None,
        None,
        plain.ocp_stage,
        cplan,
    )
