"""The planning pipeline: validate -> lower bound -> seed -> verify -> refine (OCP) -> verify -> answer.

A trajectory is only ever returned after the independent verifier has passed it: the refined one with status
``optimal``; otherwise the verified seed with ``seed_only`` and the reason; ``no_solution`` when no seed was
found within the budget, ``cancelled`` when the cancel flag was raised.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import replace

import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from kinopt.core.geometry.grid import lower_bound, straight_lower_bound
from kinopt.core.planners.birrt import BiRRTPlanner
from kinopt.core.planners.escape import EscapeOptions, EscapePlanner
from kinopt.core.planners.est import ESTPlanner
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.planners.seed import SeedPlanner, SeedResult
from kinopt.core.problem import PlanningProblem
from kinopt.core.progress import EventKind, ProgressSink, emit
from kinopt.core.status import PlanStatus
from kinopt.core.termination import CancelFlag, Termination
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import ContingencyOCP, crossing_count
from kinopt.ocp.options import BranchWarmStart, ContingencyMode
from kinopt.ocp.refine import Refinement, refine
from kinopt.ocp.warm_start import guide_warm_start
from kinopt.planning.options import LowerBoundKind, PlannerKind, PlanOptions, WarmStart
from kinopt.planning.result import OCPStage, PlanResult, SeedStage, StartReport

log = logging.getLogger(__name__)


def make_planner(kind: PlannerKind, options: PlanOptions) -> SeedPlanner:
    tree = replace(options.rrt, steering=options.steering, improve=options.improve)
    if kind in (PlannerKind.RRT, PlannerKind.AUTO):
        return RRTPlanner(tree)
    if kind is PlannerKind.BIRRT:
        return BiRRTPlanner(tree)
    if kind is PlannerKind.EST:
        return ESTPlanner(tree)
    raise ValueError(f"unknown planner {kind}")


def _dense(traj: Trajectory, times: np.ndarray, states: np.ndarray) -> Trajectory:
    """The re-flown trajectory on its fine time grid, controls as ``traj`` holds them (OCP warm start)."""
    return Trajectory(times, states, traj.control_at(times), traj.hold)


def _report(r: Refinement) -> StartReport:
    return StartReport(
        r.start,
        r.verified,
        r.result.solver_status,
        r.result.trajectory.duration,
        r.solve_time_s,
        r.build_time_s,
        r.iterations,
        r.rounds,
    )


def _stage(best: Refinement, tried: list[Refinement]) -> OCPStage:
    res = best.result
    return OCPStage(
        solver="ipopt",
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
        starts=tuple(_report(r) for r in tried),
    )


def plan(
    problem: PlanningProblem,
    options: PlanOptions | None = None,
    cancel: CancelFlag | None = None,
    progress: ProgressSink | None = None,
) -> PlanResult:
    """Run the whole pipeline. Raises ``InvalidRequestError`` for requests that cannot be planned as posed.

    Without a contingency mode (or rope plane) this is the plain plan of :func:`plan_plain`. With one, the plain
    plan is the warm start of the switched-dynamics OCP (``ocp.contingency``); the answer is then ``optimal``
    with the nominal trajectory and its branches when every branch verifies, else ``no_solution`` with the
    reason (the failed attempt is kept in ``contingency``)."""
    options = options or PlanOptions()
    t_start = time.perf_counter()
    guarded = options.contingency.mode is not ContingencyMode.NONE and problem.scene.rope_plane is not None
    plain = plan_plain(problem, options, cancel, progress, final_event=not guarded)
    copts = options.contingency
    plane = problem.scene.rope_plane
    if copts.mode is ContingencyMode.NONE or plane is None or plain.trajectory is None:
        return plain
    if np.sign(plane.side(problem.start_array)) == np.sign(plane.side(problem.goal.center_array)):
        flown = Verifier(problem).fly(plain.trajectory)
        if crossing_count(plane, flown.states) == 0:
            return plain  # start and goal on the same side and the plan never crosses: nothing to guard
        return dataclasses.replace(
            plain,
            status=PlanStatus.NO_SOLUTION,
            trajectory=None,
            certificate=None,
            reason="start and goal lie on the same side of the rope plane but the plan crosses it; "
            "contingency plans handle one crossing from the start's side to the goal's",
        )
    remaining = options.budget_s - (time.perf_counter() - t_start)
    termination = Termination.after(max(remaining, 0.0), cancel)
    if termination.should_stop():
        return dataclasses.replace(
            plain,
            status=PlanStatus.NO_SOLUTION,
            trajectory=None,
            certificate=None,
            reason="budget exhausted before the contingency plan",
        )
    emit(progress, EventKind.STAGE_STARTED, "contingency", mode=str(copts.mode))
    cplan = ContingencyOCP(problem, copts).solve(plain.trajectory, termination)
    if (
        not cplan.verified
        and copts.branch_warm_start is BranchWarmStart.GUIDE
        and not termination.should_stop()
    ):
        # Second try: warm-start the broken branches from sampler seeds flown with the broken dynamics.
        log.info("contingency from the guide failed (%s); retrying from sampler seeds", cplan.reason)
        retry = dataclasses.replace(copts, branch_warm_start=BranchWarmStart.SAMPLER, seed=options.seed)
        cplan = ContingencyOCP(problem, retry).solve(plain.trajectory, termination)
    emit(
        progress,
        EventKind.STAGE_FINISHED,
        "contingency",
        time_s=cplan.solve_time_s,
        verified=cplan.verified,
        price_of_robustness_s=cplan.price_of_robustness_s,
    )
    total = time.perf_counter() - t_start
    if termination.cancelled:
        return dataclasses.replace(
            plain,
            status=PlanStatus.CANCELLED,
            trajectory=None,
            certificate=None,
            reason="cancelled during the contingency plan",
            contingency=cplan,
            total_time_s=total,
        )
    if cplan.verified:
        result = dataclasses.replace(
            plain,
            status=PlanStatus.OPTIMAL,
            reason="",
            trajectory=cplan.nominal,
            certificate=cplan.nominal_certificate,
            contingency=cplan,
            total_time_s=total,
        )
    else:
        result = dataclasses.replace(
            plain,
            status=PlanStatus.NO_SOLUTION,
            trajectory=None,
            certificate=None,
            reason=f"no verified contingency plan: {cplan.reason}",
            contingency=cplan,
            total_time_s=total,
        )
    emit(
        progress,
        EventKind.FINAL,
        "plan",
        status=str(result.status),
        reason=result.reason,
        duration_s=result.duration_s,
    )
    return result


def plan_plain(
    problem: PlanningProblem,
    options: PlanOptions | None = None,
    cancel: CancelFlag | None = None,
    progress: ProgressSink | None = None,
    final_event: bool = True,
    warm_starts: tuple[tuple[str, Trajectory], ...] = (),
) -> PlanResult:
    """Run the whole pipeline. Raises ``InvalidRequestError`` for requests that cannot be planned as posed.

    Stages: lower bound (its taut path is also the ``guide`` warm start); the escape motion when enabled; OCP
    from each given warm start (a replan passes the rest of the current plan), then from the guide; seed
    search (given a shorter budget once a verified OCP answer exists); OCP from the seed; the fastest verified
    refinement wins. Without a verified refinement the verified seed is returned as ``seed_only``; without a
    seed, the verified escape motion as ``escape``."""
    options = options or PlanOptions()
    t_start = time.perf_counter()
    problem.validate()
    termination = Termination.after(options.budget_s, cancel)
    rng = np.random.default_rng(options.seed)

    t0 = time.perf_counter()
    emit(progress, EventKind.STAGE_STARTED, "lower_bound")
    bound = (
        straight_lower_bound(problem)
        if options.lower_bound is LowerBoundKind.STRAIGHT
        else lower_bound(problem)
    )
    lb_time = time.perf_counter() - t0
    emit(progress, EventKind.STAGE_FINISHED, "lower_bound", time_s=lb_time, lower_bound_s=bound.time_s)

    verifier = Verifier(problem, step_s=options.verify_step_s)
    planner = make_planner(options.planner, options)
    tried: list[Refinement] = []

    # Safe mode (Hsu et al. 7.2): an escape motion first, cheap, so that a fallback exists whenever the search
    # below runs out of time.
    # Safe mode (Hsu et al. 7.2): the escape candidate first (a few milliseconds), so that a fallback exists
    # whenever the search below runs out of time; it is verified only if it is to be returned.
    escape: Trajectory | None = None
    escape_time: float | None = None
    if options.escape_enabled(problem):
        t0 = time.perf_counter()
        emit(progress, EventKind.STAGE_STARTED, "escape")
        escape, why_not = escape_candidate(
            problem,
            termination.sub(options.escape_budget_fraction * options.budget_s),
            np.random.default_rng([options.seed, 1]),
            options.escape_horizon_s,
            options.escape_hold_s,
        )
        escape_time = time.perf_counter() - t0
        emit(progress, EventKind.STAGE_FINISHED, "escape", time_s=escape_time, found=escape is not None)
        if escape is None:
            log.info("no escape motion: %s", why_not)

    def on_iteration(k: int, objective: float) -> None:
        emit(progress, EventKind.OCP_ITERATION, "ocp", iteration=k, objective=objective)

    def run_ocp(name: str, warm: Trajectory) -> None:
        emit(progress, EventKind.STAGE_STARTED, "ocp", start=name)
        ref = refine(
            problem,
            warm,
            name,
            verifier,
            termination,
            options.ocp,
            options.refine_options,
            on_iteration if progress is not None else None,
        )
        tried.append(ref)
        emit(
            progress,
            EventKind.STAGE_FINISHED,
            "ocp",
            start=name,
            time_s=ref.solve_time_s,
            status=ref.result.solver_status,
            verified=ref.verified,
            duration_s=ref.result.trajectory.duration,
        )

    for name, warm in warm_starts:
        if options.refine and not termination.should_stop():
            run_ocp(name, warm)

    # The guide needs a free grid path; without one (the grid separates start and goal) it would only lead the
    # OCP through walls.
    if (
        options.refine
        and WarmStart.GUIDE in options.starts
        and bound.connected
        and not termination.should_stop()
    ):
        run_ocp("guide", guide_warm_start(problem, bound.path))

    # Seed: sample until a seed passes the verifier (the sampler checks coarser than the verifier). Once a
    # verified refinement exists the seed only serves as a second start, so it gets a shorter budget.
    seed_term = termination
    if any(r.verified for r in tried):
        seed_term = termination.sub(options.seed_budget_after_ocp_s)
    seed_res: SeedResult | None = None
    seed_cert: Certificate | None = None
    flown = None
    attempts, nodes, iterations = 0, 0, 0
    t0 = time.perf_counter()
    stop_reason = ""
    stopped_status = PlanStatus.NO_SOLUTION
    emit(progress, EventKind.STAGE_STARTED, "seed", planner=planner.name)
    while not seed_term.should_stop():
        attempts += 1
        try:
            res = planner.solve(problem, seed_term, rng)
        except PlanningStopped as exc:
            stop_reason = exc.message
            if exc.code is ErrorCode.CANCELLED:
                stopped_status = PlanStatus.CANCELLED
            break
        except NoSolutionFound as exc:
            stop_reason = exc.message
            break
        nodes += res.nodes
        iterations += res.iterations
        cert, fl = verifier.check(res.trajectory)
        if cert.passed:
            seed_res, seed_cert, flown = res, cert, fl
            emit(progress, EventKind.SEED_FOUND, "seed", duration_s=res.trajectory.duration, nodes=res.nodes)
            break
        log.warning("seed attempt %d failed verification: %s", attempts, cert.reason)
        stop_reason = f"seeds failed verification: {cert.reason}"
    seed_time = time.perf_counter() - t0
    emit(progress, EventKind.STAGE_FINISHED, "seed", time_s=seed_time, found=seed_res is not None)
    seed_stage = SeedStage(
        planner.name,
        seed_time,
        attempts,
        nodes,
        iterations,
        seed_res.trajectory.duration if seed_res else None,
    )

    def finish(
        status: PlanStatus,
        reason: str,
        traj: Trajectory | None,
        cert: Certificate | None,
        ocp_stage: OCPStage | None,
    ) -> PlanResult:
        result = PlanResult(
            status,
            reason,
            traj,
            cert,
            seed_res.trajectory if seed_res else None,
            seed_cert,
            bound,
            seed_stage,
            ocp_stage,
            lb_time,
            time.perf_counter() - t_start,
            escape_time_s=escape_time,
        )
        log.info(
            "plan: %s (%s) duration %s, bound %.3f s", status, reason or "ok", result.duration_s, bound.time_s
        )
        emit(
            progress, EventKind.FINAL, "plan", status=str(status), reason=reason, duration_s=result.duration_s
        )
        return result

    if termination.cancelled:
        return finish(
            PlanStatus.CANCELLED, "cancelled", None, None, _stage(tried[0], tried) if tried else None
        )

    if (
        options.refine
        and WarmStart.SEED in options.starts
        and seed_res is not None
        and flown is not None
        and not termination.should_stop()
    ):
        run_ocp("seed", _dense(seed_res.trajectory, flown.times, flown.states))
        if termination.cancelled:
            return finish(
                PlanStatus.CANCELLED, "cancelled during refinement", None, None, _stage(tried[-1], tried)
            )

    verified = [r for r in tried if r.verified]
    if verified:
        best = min(verified, key=lambda r: r.result.trajectory.duration)
        stage = _stage(best, tried)
        if seed_res is not None and best.result.trajectory.duration > seed_res.trajectory.duration:
            return finish(
                PlanStatus.SEED_ONLY,
                "OCP result is slower than its seed",
                seed_res.trajectory,
                seed_cert,
                stage,
            )
        return finish(PlanStatus.OPTIMAL, "", best.result.trajectory, best.certificate, stage)

    last = _stage(tried[-1], tried) if tried else None
    feasible = [r for r in tried if r.certificate.passed]
    if seed_res is None and feasible:
        # Stopped (deadline) before converging, but its last iterate verified: a feasible trajectory to the
        # goal, better than none (the seed_only contract: verified, not optimal).
        best = min(feasible, key=lambda r: r.result.trajectory.duration)
        return finish(
            PlanStatus.SEED_ONLY,
            f"OCP from {best.start} stopped before converging ({best.result.solver_status}); its last iterate "
            "passed verification",
            best.result.trajectory,
            best.certificate,
            _stage(best, tried),
        )
    if seed_res is None:
        why = stop_reason or "no seed found within the budget"
        if tried:
            why += "; " + "; ".join(f"OCP from {r.start}: {_failure(r)}" for r in tried)
        if escape is not None and stopped_status is not PlanStatus.CANCELLED:
            escape_cert, why_not = verify_escape(
                problem, verifier, escape, options.escape_horizon_s, options.escape_hold_s
            )
            if escape_cert is not None:
                return finish(PlanStatus.ESCAPE, f"no plan to the goal: {why}", escape, escape_cert, last)
            why += f"; no escape motion: {why_not}"
        return finish(stopped_status, why, None, None, last)
    if not options.refine:
        return finish(PlanStatus.SEED_ONLY, "refinement disabled", seed_res.trajectory, seed_cert, None)
    if not tried:
        why = "cancelled before refinement" if termination.cancelled else "budget exhausted before refinement"
        return finish(PlanStatus.SEED_ONLY, why, seed_res.trajectory, seed_cert, None)
    why = "; ".join(f"OCP from {r.start}: {_failure(r)}" for r in tried)
    return finish(PlanStatus.SEED_ONLY, why, seed_res.trajectory, seed_cert, last)


def escape_candidate(
    problem: PlanningProblem,
    termination: Termination,
    rng: np.random.Generator,
    horizon_s: float,
    hold_s: float,
) -> tuple[Trajectory | None, str]:
    """The escape planner's candidate (not yet verified), or None and why not."""
    try:
        return EscapePlanner(EscapeOptions(hold_s=hold_s)).solve(problem, termination, rng, horizon_s), ""
    except (NoSolutionFound, PlanningStopped) as exc:
        return None, exc.message


def verify_escape(
    problem: PlanningProblem, verifier: Verifier, traj: Trajectory, horizon_s: float, hold_s: float
) -> tuple[Certificate | None, str]:
    """Accept an escape candidate only after two independent checks: the verifier (everything but the goal),
    and the hover that follows it: the body held still at the final position must stay clear of every obstacle
    at every verifier step for ``hold_s`` after the end (or until ``scene.horizon_s``, after which nothing
    moves any more, if that comes first)."""
    cert = verifier.verify(traj, require_goal=False)
    if not cert.passed:
        return None, f"escape candidate failed verification: {cert.reason}"
    final = traj.states[-1]
    if abs(final[5]) > 1e-6 or traj.duration < horizon_s - 1e-9:
        return None, "escape candidate does not stop or is shorter than the horizon"
    until = max(traj.duration, min(problem.scene.horizon_s, traj.duration + hold_s))
    if not verifier.hover_clear(final, traj.duration, until):
        return None, f"the escape's resting point is hit by a moving obstacle within {hold_s:.1f} s"
    return cert, ""


def _failure(r: Refinement) -> str:
    if not r.result.success:
        return f"did not converge: {r.result.solver_status}"
    return f"result failed verification: {r.certificate.reason}"
