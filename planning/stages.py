"""The plain pipeline's stages: lower bound, escape motion, OCP from each warm start, seed search, escape check.

Each stage takes what it needs (problem, options, the shared verifier and termination, the progress sink),
emits its progress events and returns a small frozen record (``planning.records``); it makes no choice beyond
its own work. ``planning.decision.decide`` chooses between them, ``planning.pipeline`` runs them in order.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from kinopt.core.geometry.grid import OccupancyGrid, lower_bound, straight_lower_bound
from kinopt.core.geometry.sdf import asset_obstacles
from kinopt.core.planners.birrt import BiRRTPlanner
from kinopt.core.planners.escape import EscapeOptions, EscapePlanner
from kinopt.core.planners.est import ESTPlanner
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.planners.seed import SearchExhausted, SearchStopped, SeedPlanner, SeedResult
from kinopt.core.problem import PlanningProblem
from kinopt.core.progress import EventKind, ProgressSink, emit
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import FlownTrajectory, Verifier, gap_allowance_m
from kinopt.ocp.min_time import MinTimeOCP
from kinopt.ocp.options import OCPOptions
from kinopt.ocp.refine import Refinement, affordable, refine
from kinopt.planning.options import LowerBoundKind, PlannerKind, PlanOptions
from kinopt.planning.records import BoundRecord, Clock, EscapeCheck, EscapeRecord, GoalRecord, SeedRecord
from kinopt.planning.result import SeedStage

log = logging.getLogger(__name__)


SEED_LENGTH_FACTOR = 2.0  # seeds run up to about this many times the lower bound (1.3-1.6 x on the benchmark)


def seed_margin_m(problem: PlanningProblem, options: PlanOptions) -> float:
    """The clearance the tree planners demand at their samples (``step_s`` apart, controls held) [m]: their own
    margin, or more when the plan's ``clearance_margin_m`` plus what the body may lose between two samples
    (``core.verify.gap_allowance_m``) needs more, so that their seeds keep the margin the verifier asks for."""
    margin = options.ocp.clearance_margin_m
    need = margin + gap_allowance_m(problem.vehicle, options.rrt.step_s, margin, problem.vehicle.mode_sign)
    return max(options.rrt.clearance_margin_m, need)


def make_planner(
    kind: PlannerKind, options: PlanOptions, problem: PlanningProblem | None = None
) -> SeedPlanner:
    """The seed planner ``kind`` with the plan's tree options (and, given the problem, the seed margin of
    :func:`seed_margin_m`)."""
    tree = replace(options.rrt, steering=options.steering, improve=options.improve)
    if problem is not None:
        tree = replace(tree, clearance_margin_m=seed_margin_m(problem, options))
    if kind in (PlannerKind.RRT, PlannerKind.AUTO):
        return RRTPlanner(tree)
    if kind is PlannerKind.BIRRT:
        return BiRRTPlanner(tree)
    if kind is PlannerKind.EST:
        return ESTPlanner(tree)
    raise ValueError(f"unknown planner {kind}")


# The grid bound's cost is not bounded by a termination (one grid, one Dijkstra, then the taut pulling), so it
# runs only when its estimate leaves half the budget left to the rest: cells x (a base per cell + a part per
# obstacle), on the long side of the development machine's 12-440 ms for 56 000 cells and 0-20 obstacles, and
# then scaled by what this process's own grid bounds took (up at once, down slowly).
GRID_S_PER_CELL = 8e-6
GRID_S_PER_CELL_OBSTACLE = 5e-7
GRID_SHARE = 0.5
_GRID_SCALE = [1.0]


def grid_bound_cost_s(problem: PlanningProblem) -> float:
    """Estimated wall time [s] of the grid lower bound of ``problem`` (see ``GRID_S_PER_CELL``)."""
    size = problem.scene.room.hi_array - problem.scene.room.lo_array
    cells = min(float(np.prod(size)) / 0.05**3, 60_000.0)  # as OccupancyGrid sizes its cells
    n = len(problem.scene.obstacles)
    return _GRID_SCALE[0] * cells * (GRID_S_PER_CELL + GRID_S_PER_CELL_OBSTACLE * n)


def _learn_grid_cost(estimate_s: float, took_s: float) -> None:
    ratio = took_s / max(estimate_s, 1e-9) * _GRID_SCALE[0]
    old = _GRID_SCALE[0]
    _GRID_SCALE[0] = ratio if ratio > old else 0.8 * old + 0.2 * ratio


def bound_stage(
    problem: PlanningProblem,
    options: PlanOptions,
    progress: ProgressSink | None,
    clock: Clock | None = None,
    termination: Termination | None = None,
) -> BoundRecord:
    """The lower bound on the flight time: the occupancy-grid bound (also the ``guide`` start) or the
    straight-line bound: asked for, or when the grid's estimated cost (:func:`grid_bound_cost_s`) is more than
    ``GRID_SHARE`` of the time ``termination`` leaves (the grid cannot be stopped once started)."""
    clock = clock or Clock.start()
    started = clock.now()
    t0 = time.perf_counter()
    emit(progress, EventKind.STAGE_STARTED, "lower_bound")
    grid = options.lower_bound is LowerBoundKind.GRID
    estimate = grid_bound_cost_s(problem)
    if grid and termination is not None and estimate > GRID_SHARE * termination.remaining():
        log.info(
            "lower bound: the grid (about %.3f s) does not fit the budget; the straight-line bound", estimate
        )
        grid = False
    occupancy = OccupancyGrid.shared(problem.scene, problem.vehicle.body.inner_radius) if grid else None
    bound = lower_bound(problem, occupancy) if grid else straight_lower_bound(problem)
    lb_time = time.perf_counter() - t0
    if grid:
        _learn_grid_cost(estimate, lb_time)
    emit(progress, EventKind.STAGE_FINISHED, "lower_bound", time_s=lb_time, lower_bound_s=bound.time_s)
    return BoundRecord(bound, lb_time, started, clock.now(), occupancy)


def goal_stage(problem: PlanningProblem, verifier: Verifier, clock: Clock | None = None) -> GoalRecord | None:
    """When the start already meets the goal (ball, speed, yaw and pitch), the answer is to stay: zero controls
    held for one verifier step (a trajectory needs two knots), verified like any answer; None otherwise."""
    clock = clock or Clock.start()
    started = clock.now()
    start = problem.start_array
    if not bool(problem.goal.contains(start)):
        return None
    step = verifier.step_s
    zero = np.zeros((2, 3))
    shell = Trajectory(np.array([0.0, step]), np.vstack([start, start]), zero, ControlHold.ZERO_ORDER)
    flown = verifier.fly(shell)
    hold = Trajectory(shell.times, flown.states[flown.knot_index], zero, ControlHold.ZERO_ORDER)
    cert = verifier.verify(hold)
    return GoalRecord(hold, cert, started, clock.now())


def escape_stage(
    problem: PlanningProblem,
    options: PlanOptions,
    termination: Termination,
    progress: ProgressSink | None,
    clock: Clock | None = None,
) -> EscapeRecord:
    """Safe mode (Hsu et al. 7.2): the escape candidate (a few milliseconds, within ``escape_budget_fraction`` of
    the budget), so that a fallback exists whenever the search runs out of time; it is verified only if it is
    to be returned (:func:`escape_check_stage`)."""
    clock = clock or Clock.start()
    started = clock.now()
    t0 = time.perf_counter()
    emit(progress, EventKind.STAGE_STARTED, "escape")
    candidate, why_not = escape_candidate(
        problem,
        termination.sub(options.escape_budget_fraction * options.budget_s),
        np.random.default_rng([options.seed, 1]),
        options.escape_horizon_s,
        options.escape_hold_s,
        options.ocp.clearance_margin_m,
    )
    escape_time = time.perf_counter() - t0
    emit(progress, EventKind.STAGE_FINISHED, "escape", time_s=escape_time, found=candidate is not None)
    if candidate is None:
        log.info("no escape motion: %s", why_not)
    return EscapeRecord(candidate, escape_time, why_not, started, clock.now())


def ocp_stage(
    problem: PlanningProblem,
    starts: Sequence[tuple[str, Trajectory]],
    options: PlanOptions,
    verifier: Verifier,
    termination: Termination,
    progress: ProgressSink | None,
    clock: Clock | None = None,
) -> tuple[Refinement, ...]:
    """The OCP refined and verified from each named warm start in turn (``ocp.refine``), while the termination
    allows: one :class:`Refinement` per start tried (with when it ran, on ``clock``). A start is tried only when
    the time left pays for its first round (``ocp.refine.affordable``: an NLP build cannot be stopped, and its
    result must still be verified)."""
    clock = clock or Clock.start()
    on_iteration: Callable[[int, float], None] | None = None
    if progress is not None:

        def on_iteration(k: int, objective: float) -> None:
            emit(progress, EventKind.OCP_ITERATION, "ocp", iteration=k, objective=objective)

    tried: list[Refinement] = []
    if starts and asset_obstacles(problem.scene):
        # The meshes' and clouds' distance field, the first time a lab is planned in: seconds, so built here
        # where the termination can stop it (an NLP build cannot be), and cached for the starts and the
        # next requests.
        try:
            MinTimeOCP(problem, options.ocp).field(termination)
        except PlanningStopped:
            log.info("OCP: not started, the distance field's build was stopped")
            return ()
    for name, warm in starts:
        if termination.should_stop():
            break
        ocp_options = start_ocp_options(name, options.ocp)
        if not affordable(problem, warm, verifier, termination, ocp_options, options.refine_options):
            log.info("OCP from %s: not started, too little time left (%.3f s)", name, termination.remaining())
            continue
        emit(progress, EventKind.STAGE_STARTED, "ocp", start=name)
        ref = refine(
            problem,
            warm,
            name,
            verifier,
            termination,
            ocp_options,
            options.refine_options,
            on_iteration,
            clock.now,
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
    return tuple(tried)


def start_ocp_options(start: str, ocp: OCPOptions) -> OCPOptions:
    """The OCP options for the warm start named ``start``: the guide starts (the grid's paths, ``guide``,
    ``guide2`` ...) begin IPOPT's constraint multipliers at zero (``OCPOptions.zero_multipliers``): flown at full
    speed round corners no turn rate allows, they are far from feasible, and the least-squares estimate there
    made IPOPT crawl (the two windows 76 iterations against 31, the slalom 143 against 118; the dense clutter 35
    against 58 the other way, all twelve bench scenes 531 against 487). A seed, a replan's current plan or a
    given warm start flies its own dynamics, and keeps the estimate."""
    if is_guide_start(start):
        return replace(ocp, zero_multipliers=True)
    return ocp


def is_guide_start(start: str) -> bool:
    """Whether the warm start named ``start`` is one of the grid's paths (``guide``, ``guide2``, ...)."""
    return start.startswith("guide")


def skipped_seed(options: PlanOptions, clock: Clock, reason: str) -> SeedRecord:
    """The record of a seed search that did not run (``reason`` says why), stamped now on ``clock``."""
    now = clock.now()
    stage = SeedStage(make_planner(options.planner, options).name, 0.0, 0, 0, 0, None, now, now, reason)
    return SeedRecord(None, None, None, stage, stop_reason=reason)


def seed_stage(
    problem: PlanningProblem,
    options: PlanOptions,
    verifier: Verifier,
    termination: Termination,
    progress: ProgressSink | None,
    after_ocp: bool = False,
    clock: Clock | None = None,
    expected_s: float = 10.0,
) -> SeedRecord:
    """Sample until a seed passes the verifier (the sampler checks coarser than the verifier). ``after_ocp``:
    a verified refinement exists, so the seed only serves as a second start and gets
    ``seed_budget_after_ocp_s``.

    The search stops early enough for its seed's verification: the verifier's cost for a seed
    ``SEED_LENGTH_FACTOR`` times ``expected_s`` (the lower bound [s]) is kept back; the verification itself
    stops at ``termination`` (a seed it could not finish is not returned)."""
    clock = clock or Clock.start()
    started = clock.now()
    seed_term = termination.sub(options.seed_budget_after_ocp_s) if after_ocp else termination
    reserve = verifier.cost_s(SEED_LENGTH_FACTOR * max(expected_s, 1.0))
    seed_term = Termination(seed_term.deadline - reserve, seed_term.cancel)
    # With a verified refinement the seed is wanted for another class of paths than the guide's, which the
    # guide's own flight (``TreeOptions.guide_flight_after``) is not: only the search then.
    if after_ocp:
        options = replace(options, rrt=replace(options.rrt, guide_flight_after=-1))
    planner = make_planner(options.planner, options, problem)
    rng = np.random.default_rng(options.seed)
    found: tuple[SeedResult, Certificate, FlownTrajectory] | None = None
    attempts, nodes, iterations = 0, 0, 0
    stop_reason = ""
    planner_cancelled = False
    t0 = time.perf_counter()
    emit(progress, EventKind.STAGE_STARTED, "seed", planner=planner.name)
    while not seed_term.should_stop():
        attempts += 1
        try:
            res = planner.solve(problem, seed_term, rng)
        except PlanningStopped as exc:
            nodes, iterations = nodes + _nodes(exc), iterations + _iterations(exc)
            stop_reason = exc.message
            planner_cancelled = exc.code is ErrorCode.CANCELLED
            break
        except NoSolutionFound as exc:
            nodes, iterations = nodes + _nodes(exc), iterations + _iterations(exc)
            stop_reason = exc.message
            break
        nodes += res.nodes
        iterations += res.iterations
        try:
            cert, fl = verifier.check(res.trajectory, termination=termination)
        except PlanningStopped as exc:
            stop_reason = f"a seed was found but its {exc.message}"
            break
        if cert.passed:
            if found is None or res.trajectory.duration < found[0].trajectory.duration:
                found = (res, cert, fl)
                emit(
                    progress,
                    EventKind.SEED_FOUND,
                    "seed",
                    duration_s=res.trajectory.duration,
                    nodes=res.nodes,
                )
            if not _worth_another_seed(problem, options, found[0].trajectory.duration, expected_s, attempts):
                break
            # A seed far longer than the bound wanders (a wait in the wrong place, a loop), and the OCP from it
            # takes three to five times the iterations: one more search with at most the nodes this one grew (a
            # node cap, not a time cap, so that the same request and seed give the same seed).
            retry = replace(options, rrt=replace(options.rrt, max_nodes=max(res.nodes, 2)))
            planner = make_planner(options.planner, retry, problem)
            continue
        log.warning("seed attempt %d failed verification: %s", attempts, cert.reason)
        stop_reason = f"seeds failed verification: {cert.reason}"
    seed_time = time.perf_counter() - t0
    emit(progress, EventKind.STAGE_FINISHED, "seed", time_s=seed_time, found=found is not None)
    duration = found[0].trajectory.duration if found else None
    stage = SeedStage(planner.name, seed_time, attempts, nodes, iterations, duration, started, clock.now())
    return SeedRecord(
        found[0].trajectory if found else None,
        found[1] if found else None,
        found[2] if found else None,
        stage,
        stop_reason,
        planner_cancelled,
        termination.cancelled,
    )


def _nodes(exc: Exception) -> int:
    """The tree nodes a failed search used (the tree planners' errors carry them; others count none)."""
    return exc.nodes if isinstance(exc, SearchStopped | SearchExhausted) else 0


def _iterations(exc: Exception) -> int:
    return exc.iterations if isinstance(exc, SearchStopped | SearchExhausted) else 0


def _worth_another_seed(
    problem: PlanningProblem, options: PlanOptions, duration_s: float, expected_s: float, attempts: int
) -> bool:
    """Whether a verified seed of ``duration_s`` [s] is long enough against the lower bound ``expected_s`` [s]
    (``options.seed_retry_factor``) for one more search: among moving obstacles, after the first attempt only.
    In a static scene the second search doubled the seed stage on the bench's maze, two windows and trap and
    the OCP from the shorter seed took as long: a long static seed is a detour the OCP straightens, a long
    moving one a wait in the wrong place that it does not."""
    factor = options.seed_retry_factor
    if factor is None or attempts != 1 or not problem.scene.moving:
        return False
    return duration_s > factor * max(expected_s, 1e-9)


def seed_warm_start(seed: SeedRecord) -> Trajectory | None:
    """The OCP warm start from the seed: the re-flown seed on its fine time grid, controls as the seed holds
    them (None without a seed)."""
    if seed.trajectory is None or seed.flight is None:
        return None
    times = seed.flight.times
    return Trajectory(times, seed.flight.states, seed.trajectory.control_at(times), seed.trajectory.hold)


def escape_check_stage(
    problem: PlanningProblem,
    verifier: Verifier,
    escape: EscapeRecord,
    options: PlanOptions,
    clock: Clock | None = None,
    termination: Termination | None = None,
) -> EscapeCheck:
    """Verify the escape candidate (see :func:`verify_escape`), within ``termination``."""
    clock = clock or Clock.start()
    started = clock.now()
    if escape.candidate is None:
        return EscapeCheck(None, escape.why_not, started, started)
    try:
        cert, why_not = verify_escape(
            problem, verifier, escape.candidate, options.escape_horizon_s, options.escape_hold_s, termination
        )
    except PlanningStopped as exc:
        cert, why_not = None, f"escape candidate: {exc.message}"
    return EscapeCheck(cert, why_not, started, clock.now())


def escape_check_cost_s(verifier: Verifier, escape: EscapeRecord, options: PlanOptions) -> float:
    """Estimated wall time [s] of :func:`escape_check_stage`: the candidate's verification and its hover check
    (about one fine sample per step of the hold), 0 without a candidate."""
    if escape.candidate is None:
        return 0.0
    return verifier.cost_s(escape.candidate.duration + options.escape_hold_s)


def escape_candidate(
    problem: PlanningProblem,
    termination: Termination,
    rng: np.random.Generator,
    horizon_s: float,
    hold_s: float,
    clearance_m: float = 0.0,
) -> tuple[Trajectory | None, str]:
    """The escape planner's candidate (not yet verified), or None and why not. ``clearance_m``: the clearance
    the verifier will demand [m]; the escape planner's own margin is raised to cover it between its samples
    (it already adds ``v_max * step / 2`` for them)."""
    base = EscapeOptions(hold_s=hold_s)
    h = base.step_s
    need = (
        clearance_m + gap_allowance_m(problem.vehicle, h, clearance_m) - problem.vehicle.speed_max() * h / 2
    )
    opts = replace(base, clearance_margin_m=max(base.clearance_margin_m, need))
    try:
        return EscapePlanner(opts).solve(problem, termination, rng, horizon_s), ""
    except (NoSolutionFound, PlanningStopped) as exc:
        return None, exc.message


def verify_escape(
    problem: PlanningProblem,
    verifier: Verifier,
    traj: Trajectory,
    horizon_s: float,
    hold_s: float,
    termination: Termination | None = None,
) -> tuple[Certificate | None, str]:
    """Accept an escape candidate only after two independent checks: the verifier (everything but the goal),
    and the hover that follows it: the body held still at the final position must stay clear of every obstacle
    at every verifier step for ``hold_s`` after the end (or until ``scene.horizon_s``, after which nothing
    moves any more, if that comes first). The verification stops at ``termination`` (``PlanningStopped``)."""
    cert = verifier.verify(traj, require_goal=False, termination=termination)
    if not cert.passed:
        return None, f"escape candidate failed verification: {cert.reason}"
    final = traj.states[-1]
    if abs(final[5]) > 1e-6 or traj.duration < horizon_s - 1e-9:
        return None, "escape candidate does not stop or is shorter than the horizon"
    until = max(traj.duration, min(problem.scene.horizon_s, traj.duration + hold_s))
    if not verifier.hover_clear(final, traj.duration, until):
        return None, f"the escape's resting point is hit by a moving obstacle within {hold_s:.1f} s"
    return cert, ""
