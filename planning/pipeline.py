"""The planning pipeline: validate -> lower bound -> seed -> verify -> refine (OCP) -> verify -> answer.

A trajectory is only ever returned after the independent verifier has passed it: the refined one with status
``optimal``; otherwise the verified seed with ``seed_only`` and the reason; ``no_solution`` when no seed was
found within the budget, ``cancelled`` when the cancel flag was raised.

The stages (``planning.stages``, ``planning.contingency``) each return a frozen record; the one decision
(``planning.decision.decide``) chooses the answer from them; this module runs the stages in order and assembles
the :class:`PlanResult` once.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np

from kinopt.core.errors import ErrorCode, InvalidRequestError, ResourceLimitError
from kinopt.core.geometry.collision import fcl_build_cost_s
from kinopt.core.geometry.grid import (
    GRID_STRETCH,
    ClassCut,
    OccupancyGrid,
    min_time_1d,
    straight_lower_bound,
)
from kinopt.core.geometry.homotopy import homotopic
from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.meshquery import build_cost_s
from kinopt.core.geometry.scene import Box, Cylinder, Sphere
from kinopt.core.problem import PlanningProblem
from kinopt.core.progress import EventKind, ProgressSink, emit
from kinopt.core.termination import CancelFlag, Termination
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import DEFAULT_COST_PER_SAMPLE_S, Verifier
from kinopt.ocp.options import ContingencyMode
from kinopt.ocp.refine import Refinement
from kinopt.ocp.warm_start import guide_warm_start, timed_guide_warm_start
from kinopt.planning.contingency import contingency_stage
from kinopt.planning.decision import decide, escape_wanted, first_feasible_s, timeline
from kinopt.planning.options import PlanOptions, WarmStart
from kinopt.planning.records import BoundRecord, Clock, GoalRecord, OCPRecord, Outcome, Records, SeedRecord
from kinopt.planning.resources import check_resources
from kinopt.planning.result import PlanResult
from kinopt.planning.stages import (
    GRID_SHARE,
    bound_stage,
    escape_candidate,
    escape_check_cost_s,
    escape_check_stage,
    escape_stage,
    goal_stage,
    grid_bound_cost_s,
    is_guide_start,
    make_planner,
    ocp_stage,
    seed_stage,
    seed_warm_start,
    skipped_seed,
    verify_escape,
)

__all__ = ["escape_candidate", "make_planner", "plan", "plan_plain", "verify_escape"]

log = logging.getLogger(__name__)


# What follows the last stage (the decision, the answer's assembly, logging and the final event) and a GC pause
# or two: kept back from every stage's deadline [s].
FINISH_RESERVE_S = 0.01


def plan(
    problem: PlanningProblem,
    options: PlanOptions | None = None,
    cancel: CancelFlag | None = None,
    progress: ProgressSink | None = None,
) -> PlanResult:
    """Run the whole pipeline. Raises ``InvalidRequestError`` for requests that cannot be planned as posed.

    Without a contingency mode (or rope plane) this is the plain plan of :func:`plan_plain`. With one, the plain
    plan is the warm start of the switched-dynamics OCP (``planning.contingency``); the answer is then
    ``optimal`` with the nominal trajectory and its branches when every branch verifies, else ``no_solution``
    with the reason (the failed attempt is kept in ``contingency``). The ``final`` progress event is sent once, last,
    with the answer's status. ``options.budget_s`` counts from this call (see :func:`plain_records`)."""
    clock = Clock.start()
    options = options or PlanOptions()
    termination = _termination(clock, options.budget_s, cancel)
    guarded = options.contingency.mode is not ContingencyMode.NONE and problem.scene.rope_plane is not None
    records = plain_records(problem, options, cancel, progress, termination=termination, clock=clock)
    outcome = decide(records)
    _log(records, outcome)
    if guarded and outcome.trajectory is not None:
        started = clock.now()
        contingency = contingency_stage(
            problem,
            _contingency_options(problem, options, outcome.trajectory),
            outcome.trajectory,
            time.perf_counter() - started,  # the call's start on perf_counter
            cancel,
            progress,
        )
        contingency = dataclasses.replace(contingency, started_s=started, finished_s=clock.now())
        records = dataclasses.replace(records, contingency=contingency)
        outcome = decide(records)
    # One final event per plan, the last one: the outcome the caller gets.
    _final(progress, outcome)
    return _result(records, outcome, clock)


def _contingency_options(problem: PlanningProblem, options: PlanOptions, plain: Trajectory) -> PlanOptions:
    """The options the contingency stage gets: the budget less what verifying its plan costs after its solve
    (the nominal trajectory, then the three branches, each up to 1 / kappa slower, re-flown once more for the
    crossings; at the verifier's first-guess cost per sample) and :data:`FINISH_RESERVE_S`."""
    kappa = problem.vehicle.broken.kappa
    samples = (plain.duration + 3 * 1.5 * plain.duration / kappa) / options.verify_step_s
    verify_s = samples * DEFAULT_COST_PER_SAMPLE_S * len(problem.vehicle.body.radii)
    return dataclasses.replace(options, budget_s=max(options.budget_s - verify_s - FINISH_RESERVE_S, 0.0))


def check_mesh_preparation(problem: PlanningProblem, left_s: float) -> None:
    """Raise ``ResourceLimitError`` (naming ``options.budget_s``) when the distance structures of the scene's
    meshes (the exact distances' BVH and the verifier's FCL model), built on their first use in this process
    and not stoppable once started, cannot be paid for from the ``left_s`` [s] of the budget
    (``core.geometry.meshquery.build_cost_s``, ``core.geometry.collision.fcl_build_cost_s``): the plan would
    overrun it."""
    meshes = [o for o in problem.scene.obstacles if isinstance(o, MeshObstacle)]
    cost = build_cost_s(meshes) + fcl_build_cost_s(meshes)
    if cost > left_s:
        triangles = sum(len(m.faces) for m in meshes)
        raise ResourceLimitError(
            f"the scene's meshes ({triangles} triangles) need their distance structure built first, about "
            f"{cost:.1f} s in this process (once: it is cached), more than the {max(left_s, 0.0):.1f} s left "
            "of the budget: give a larger budget_s, or plan once with one to build it",
            field="options.budget_s",
        )


def _termination(clock: Clock, budget_s: float, cancel: CancelFlag | None) -> Termination:
    """The plan's one termination: ``budget_s`` [s] from the clock's start, and the cancel flag."""
    deadline = clock.deadline(budget_s)
    return Termination(deadline) if cancel is None else Termination(deadline, cancel)


def plan_plain(
    problem: PlanningProblem,
    options: PlanOptions | None = None,
    cancel: CancelFlag | None = None,
    progress: ProgressSink | None = None,
    final_event: bool = True,
    warm_starts: tuple[tuple[str, Trajectory], ...] = (),
) -> PlanResult:
    """The plain pipeline (no contingency plan), as :func:`plain_records` then the decision; ``final_event``:
    emit the ``final`` progress event. Raises ``InvalidRequestError`` for requests that cannot be planned as
    posed. ``options.budget_s`` counts from this call."""
    clock = Clock.start()
    options = options or PlanOptions()
    records = plain_records(problem, options, cancel, progress, warm_starts, clock=clock)
    outcome = decide(records)
    _log(records, outcome)
    if final_event:
        _final(progress, outcome)
    return _result(records, outcome, clock)


def plain_records(
    problem: PlanningProblem,
    options: PlanOptions,
    cancel: CancelFlag | None = None,
    progress: ProgressSink | None = None,
    warm_starts: tuple[tuple[str, Trajectory], ...] = (),
    termination: Termination | None = None,
    clock: Clock | None = None,
) -> Records:
    """Run the plain pipeline's stages and return their records.

    Stages: lower bound (its taut path is also the ``guide`` warm start); the escape motion when enabled; OCP
    from each given warm start (a replan passes the rest of the current plan), then from the guide and from the
    grid's paths of other homotopy classes (``guide2`` ..., :meth:`_Stages.other_classes`); seed
    search (given a shorter budget once a verified OCP answer exists); OCP from the seed; the escape check
    when the decision will need it.

    The budget is a hard limit: one termination (``termination``, default ``options.budget_s`` from ``clock``'s
    start, default now) bounds every stage. The stages whose work cannot be stopped (the grid bound, an NLP
    build) start only when their estimated cost fits; every search and solve stops early enough for the
    verification of what it found (estimated from the verifier's cost per sample and the trajectory's
    duration), every verification stops at the deadline, and the escape check and :data:`FINISH_RESERVE_S`
    are kept back from the stages before them."""
    clock = clock or Clock.start()
    check_mesh_preparation(problem, options.budget_s - clock.now())
    problem.validate()
    check_resources(problem, options)  # every allocation bounded before any work (planning.resources)
    margin = options.ocp.clearance_margin_m
    check_start_clearance(problem, margin)
    if termination is None:
        termination = _termination(clock, options.budget_s, cancel)
    verifier = Verifier(problem, step_s=options.verify_step_s, required_clearance_m=margin)
    at_goal = goal_stage(problem, verifier, clock)
    if at_goal is not None and at_goal.certificate.passed:
        return _at_goal_records(problem, options, at_goal, clock)
    work = _until(termination, FINISH_RESERVE_S)
    bound = bound_stage(problem, options, progress, clock, work)
    escape = (
        escape_stage(problem, options, work, progress, clock) if options.escape_enabled(problem) else None
    )
    if escape is not None:  # keep back the escape check, which the decision may need at the end
        work = _until(work, escape_check_cost_s(verifier, escape, options))
    refinements = ocp_stage(
        problem, warm_starts if options.refine else (), options, verifier, work, progress, clock
    )
    seed: SeedRecord | None = None
    from_seed = False
    classes: tuple[float, float] | None = None
    cuts: tuple[tuple[str, ClassCut], ...] = ()  # the other classes' starts, each with the cut it avoids
    # The guide needs a free grid path; without one (the grid separates start and goal) it would only lead the
    # OCP through walls.
    connected = options.refine and bound.bound.connected
    guide = guide_warm_start(problem, bound.bound.path) if connected else None
    held_up = guide is not None and _guide_held_up(problem, guide)
    if held_up and not _answer_now(problem, options, refinements):  # a replan's own warm start may answer
        timed = _timed_guide(problem, options, work)
        if timed is not None:  # it waits for what held the guide up
            guide, held_up = timed, False
    stages = _Stages(problem, options, verifier, work, progress, clock, bound)
    order = options.starts_for(problem, held_up)
    # The seed search always runs (its verified seed is the fallback answer, seed_only), last when the starts
    # leave it out; the OCP from its seed only when they name it.
    for kind in order if WarmStart.SEED in order else (*order, WarmStart.SEED):
        if kind is WarmStart.GUIDE:
            # A guide held up by a moving obstacle is only a last resort (see PlanOptions.starts_for).
            last_resort = held_up and any(r.verified for r in refinements)
            if guide is not None and not last_resort and not _answer_now(problem, options, refinements):
                refinements += stages.guide(guide, refinements)
                others, classes, cuts = stages.other_classes(refinements)
                refinements += others
            continue
        if _answer_now(problem, options, refinements) and not stages.near_the_bound(refinements):
            why = "among moving obstacles the first verified refinement answers (options.moving_first_answer)"
            seed = skipped_seed(options, clock, why)
            continue
        seed = stages.seed(refinements, cuts)
        warm = seed_warm_start(seed)
        if not seed.cancelled and options.refine and WarmStart.SEED in order and warm is not None:
            same = (
                ""
                if options.refine_homotopic_seed
                else _refined_class(problem, bound, seed, refinements, work)
            )
            if same:
                seed = dataclasses.replace(seed, stage=dataclasses.replace(seed.stage, not_refined=same))
                continue
            refinements += ocp_stage(problem, (("seed", warm),), options, verifier, work, progress, clock)
            from_seed = True
    assert seed is not None  # the loop always searches for a seed
    ocp = OCPRecord(refinements, options.refine, from_seed, termination.cancelled, classes)
    records = Records(bound, escape, seed, ocp)
    if escape_wanted(seed, ocp, escape):
        assert escape is not None
        check = escape_check_stage(
            problem, verifier, escape, options, clock, _until(termination, FINISH_RESERVE_S)
        )
        records = dataclasses.replace(records, escape_check=check)
    return records


# An obstacle that moves less than STANDING_M over the HELD_UP_S after the guide meets it is standing on the
# guide's path (parked, or waiting), not crossing it [m, s].
HELD_UP_S = 1.0
STANDING_M = 0.05


def _guide_held_up(problem: PlanningProblem, guide: Trajectory) -> bool:
    """Whether, flown at its own (fastest) timing, the guide meets a moving obstacle standing on its path: the
    body's bounding sphere at each of the guide's samples against each moving obstacle posed at the sample's
    time, which then moves less than ``STANDING_M`` in ``HELD_UP_S``. A crossing obstacle does not count: the
    guide's OCP clears it by slowing down a little; it cannot find the wait a parked one needs."""
    pos, times, r = guide.states[:, :3], guide.times, problem.vehicle.body.bounding_radius
    for ob in problem.scene.moving:
        met = ob.signed_distance(pos, times) < r
        if not met.any():
            continue
        moved = np.linalg.norm(ob.center_at(times[met] + HELD_UP_S) - ob.center_at(times[met]), axis=-1)
        if np.any(moved < STANDING_M):
            return True
    return False


def _timed_guide(problem: PlanningProblem, options: PlanOptions, work: Termination) -> Trajectory | None:
    """The guide for a scene whose moving obstacles hold the plain guide up: the taut grid path around the
    static obstacles and those moving ones that stop for good (``Scene.settled``: the guide must not end in a
    parked cart), flown at the fastest timing that keeps the body's bounding sphere, plus the clearance margin,
    off every moving obstacle at its time (``ocp.warm_start.timed_guide_warm_start``). None when that grid does
    not fit the time left, separates start and goal, or the path stays blocked."""
    settled = dataclasses.replace(problem, scene=problem.scene.settled())
    if grid_bound_cost_s(settled) > GRID_SHARE * work.remaining():
        return None
    grid = OccupancyGrid.shared(settled.scene, problem.vehicle.body.inner_radius)
    path = grid.shortest_path(problem.start_array[:3], problem.goal.center_array)
    if path is None:
        return None
    radius = problem.vehicle.body.bounding_radius + options.ocp.clearance_margin_m
    timed = timed_guide_warm_start(problem, path, radius, settled_path=True, termination=work)
    log.info("timed guide: %s", "none" if timed is None else f"{timed.duration:.2f} s")
    return timed


def _refined_class(
    problem: PlanningProblem,
    bound: BoundRecord,
    seed: SeedRecord,
    refinements: tuple[Refinement, ...],
    work: Termination,
) -> str:
    """Why the OCP from ``seed`` would refine a class of paths already refined: its path (as the verifier flew
    it) is homotopic to that of a verified refinement no slower than the seed, in the lower bound's grid
    (``core.geometry.homotopy``); or "" (not in a static scene, not with the grid bound, no time left for the
    test, or in a class of its own). The OCP stays in its warm start's class, so a second start in one class
    costs a whole solve for a few tenths of a per cent; a seed faster than the refinement shows that the
    refinement is not its class's best, and is refined."""
    grid = bound.occupancy
    if seed.trajectory is None or grid is None or problem.scene.moving or work.should_stop():
        return ""
    path = (seed.flight.states if seed.flight is not None else seed.trajectory.states)[:, :3]
    for r in refinements:
        if not r.verified or r.result.trajectory.duration > seed.trajectory.duration:
            continue
        if homotopic(path, r.result.trajectory.states[:, :3], grid.free_at, grid.resolution):
            return (
                f"its path is homotopic to the verified {r.start} refinement's: the OCP would refine the same "
                "class (options.refine_homotopic_seed)"
            )
    return ""


def _answer_now(problem: PlanningProblem, options: PlanOptions, refinements: tuple[Refinement, ...]) -> bool:
    """Whether a verified refinement among moving obstacles ends the search (``options.moving_first_answer``)."""
    return options.moving_first_answer and bool(problem.scene.moving) and any(r.verified for r in refinements)


@dataclasses.dataclass(frozen=True)
class _Stages:
    """What the guide's OCP and the seed search share within one plain plan (``work``: their termination)."""

    problem: PlanningProblem
    options: PlanOptions
    verifier: Verifier
    work: Termination
    progress: ProgressSink | None
    clock: Clock
    bound: BoundRecord

    def near_the_bound(self, refinements: tuple[Refinement, ...]) -> bool:
        return _near_the_bound(refinements, self.bound.bound.time_s, self.options.seed_skip_gap)

    def guide(self, guide: Trajectory, before: tuple[Refinement, ...]) -> tuple[Refinement, ...]:
        """The OCP from the guide, unless refinement is off, the time is up, or a verified refinement is
        already near the bound (``seed_skip_gap``)."""
        if not self.options.refine or self.work.should_stop() or self.near_the_bound(before):
            return ()
        starts = (("guide", guide),)
        return ocp_stage(
            self.problem, starts, self.options, self.verifier, self.work, self.progress, self.clock
        )

    def other_classes(
        self, before: tuple[Refinement, ...]
    ) -> tuple[tuple[Refinement, ...], tuple[float, float] | None, tuple[tuple[str, ClassCut], ...]]:
        """The OCP from the shortest grid path of each other homotopy class (``options.guide_classes``; starts
        ``guide2``, ``guide3``, ...): in a static scene with the grid bound whose free space has a loop around
        an obstacle, once a refinement is verified (before that, the time is the fallback seed search's) and
        while none is near the bound. A class that cannot beat the verified answer in hand is not refined: its
        grid path over :data:`~kinopt.core.geometry.grid.GRID_STRETCH` (no shorter than the class's shortest
        path, up to the cells), flown at full speed, takes longer. The paths' search stops with ``work``
        between its steps (each at most one shortest-path search on the grid). Also returns when the search
        ran (start, end) [s, plan clock], or None, and each start with the cut its path avoids."""
        o, problem, grid = self.options, self.problem, self.bound.occupancy
        if o.guide_classes < 2 or not o.refine or grid is None or problem.scene.moving:
            return (), None, ()
        if not self.bound.bound.connected or self.work.should_stop() or self.near_the_bound(before):
            return (), None, ()
        start = problem.start_array[:3]
        if not any(r.verified for r in before) or grid.betti_numbers(start)[0] < 1:
            return (), None, ()
        began = self.clock.now()
        found = grid.other_class_paths(start, problem.goal.center_array, o.guide_classes - 1, self.work)
        searched = (began, self.clock.now())
        out: tuple[Refinement, ...] = ()
        cuts: tuple[tuple[str, ClassCut], ...] = ()
        for k, other in enumerate(found, start=2):
            best = min(
                (r.result.trajectory.duration for r in (*before, *out) if r.verified), default=math.inf
            )
            if (
                _length_time_bound(problem, other.grid_length_m / GRID_STRETCH) >= best
                or self.work.should_stop()
            ):
                continue
            name = f"guide{k}"
            out += ocp_stage(
                problem,
                ((name, guide_warm_start(problem, other.path)),),
                self.options,
                self.verifier,
                self.work,
                self.progress,
                self.clock,
            )
            cuts += ((name, other.cut),)
        return out, searched, cuts

    def seed(self, before: tuple[Refinement, ...], cuts: tuple[tuple[str, ClassCut], ...] = ()) -> SeedRecord:
        """The seed search, skipped when a verified refinement is already near the bound (``seed_skip_gap``)
        or every class of paths that could answer is refined (:meth:`_classes_refined`), and given
        ``seed_budget_after_ocp_s`` when a verified one exists at all."""
        if self.near_the_bound(before):
            within = f"a verified refinement is within {self.options.seed_skip_gap:.1%} of the lower bound"
            return skipped_seed(self.options, self.clock, within)
        why = self._classes_refined(before, cuts)
        if why:
            return skipped_seed(self.options, self.clock, why)
        return seed_stage(
            self.problem,
            self.options,
            self.verifier,
            self.work,
            self.progress,
            after_ocp=any(r.verified for r in before),
            clock=self.clock,
            expected_s=self.bound.bound.time_s,
        )

    def _classes_refined(
        self, before: tuple[Refinement, ...], cuts: tuple[tuple[str, ClassCut], ...] = ()
    ) -> str:
        """Why every seed would be in a class already refined, or "": the lower bound's grid, around the start,
        has no cavity (b2 = 0: over or under a floating obstacle are one class but two optima for the OCP) and
        has lost no obstacle (:func:`_every_obstacle_in`), and either it has no loop (b1 = 0: one class of
        paths) and a refinement is verified, or one loop (b1 = 1) and two verified refinements of the guide
        starts go either way round it: one crosses an odd number of times, the other an even number, the cut
        that another class's path avoids (``cuts``: each other class's start with its cut; a disc with its rim on
        obstacles, which every contracting loop crosses an even number of times: a proof that the two differ,
        as far as the grid's cells and the quarter-cell sampling see). Any other path winds once more round the
        loop. Static scenes with the grid bound only, and never when the options ask for a seed
        (``seed_skip_gap`` None) or for homotopic seeds."""
        o, problem, grid = self.options, self.problem, self.bound.occupancy
        if o.seed_skip_gap is None or o.refine_homotopic_seed or problem.scene.moving or grid is None:
            return ""
        verified = {r.start: r for r in before if r.verified}
        if not verified:
            return ""
        loops, cavities = grid.betti_numbers(problem.start_array[:3])
        if cavities != 0 or loops > 1 or not _every_obstacle_in(problem, grid):
            return ""
        if loops == 0:
            return (
                "the free space has no loop around an obstacle and none floating in it: every seed would be "
                "homotopic to the verified refinement (options.refine_homotopic_seed)"
            )
        guides = [r for name, r in verified.items() if is_guide_start(name)]
        for name, cut in cuts:
            other = verified.get(name)
            if other is None:
                continue
            parity = grid.crossings(cut, other.result.trajectory.states[:, :3]) % 2
            for r in guides:
                if r is not other and grid.crossings(cut, r.result.trajectory.states[:, :3]) % 2 != parity:
                    return (
                        "the free space has one loop around an obstacle and none floating in it, and the "
                        f"verified {r.start} and {name} refinements go either way around it: every other seed "
                        "would wind once more around the loop (options.refine_homotopic_seed, "
                        "options.guide_classes)"
                    )
        return ""


def _every_obstacle_in(problem: PlanningProblem, grid: OccupancyGrid) -> bool:
    """Whether the grid has kept every obstacle: its cells are blocked only when wholly inside an obstacle grown
    by the body's inner radius, so a pole thinner than a cell can vanish from it, and with it the loop around it.
    Kept: the cell at each box's, sphere's and cylinder's centre is blocked (an asset, a mesh or a cloud, is not
    checked this way: then False)."""
    centres = []
    for ob in problem.scene.obstacles:
        if isinstance(ob, Box | Sphere):
            centres.append(ob.center)
        elif isinstance(ob, Cylinder):
            centres.append((*ob.center_xy, 0.5 * (ob.z_min + ob.z_max)))
        else:
            return False
    return not bool(grid.free_at(np.asarray(centres, dtype=float).reshape(-1, 3)).any())


def _length_time_bound(problem: PlanningProblem, length_m: float) -> float:
    """The least time [s] to fly ``length_m`` [m] less the goal ball's radius at full speed from the start's
    speed, as the lower bound flies its own path (``core.geometry.grid.min_time_1d``)."""
    b, goal = problem.vehicle.bounds, problem.goal
    length = max(0.0, length_m - goal.radius)
    return min_time_1d(length, float(problem.start_array[5]), goal.speed_max, b.speed_max, b.accel_max)


def _near_the_bound(refinements: tuple[Refinement, ...], bound_s: float, gap: float | None) -> bool:
    """Whether a verified refinement's duration is within ``gap`` of the lower bound ``bound_s`` [s]: the
    optimum lies between them, so no seed start could shorten it by more than ``gap``."""
    if gap is None or bound_s <= 0.0:
        return False
    best = min((r.result.trajectory.duration for r in refinements if r.verified), default=math.inf)
    return best <= (1.0 + gap) * bound_s


def _until(termination: Termination, reserve_s: float) -> Termination:
    """``termination`` ending ``reserve_s`` [s] earlier (the same cancel flag)."""
    return Termination(termination.deadline - reserve_s, termination.cancel)


def _at_goal_records(
    problem: PlanningProblem, options: PlanOptions, at_goal: GoalRecord, clock: Clock
) -> Records:
    """The records of a plan whose start already meets the goal: the free straight-line bound (0 unless the
    goal bounds the speed), no search, no OCP."""
    now = clock.now()
    bound = BoundRecord(straight_lower_bound(problem), 0.0, now, now)
    seed = skipped_seed(options, clock, "the start is in the goal")
    return Records(bound, None, seed, OCPRecord((), options.refine), at_goal=at_goal)


def check_start_clearance(problem: PlanningProblem, margin_m: float) -> None:
    """Refuse a start closer to an obstacle or wall than the clearance every answer must keep (a trajectory from
    there could only fail verification at t = 0)."""
    clear = float(problem.body_clearance(problem.start_array, 0.0))
    if clear < margin_m:
        raise InvalidRequestError(
            f"the body at the start is {clear:.4f} m from an obstacle or wall, closer than the clearance every "
            f"answer keeps (options.clearance_margin_m = {margin_m:.4f} m)",
            "start.position",
            ErrorCode.START_IN_COLLISION,
        )


def _log(records: Records, outcome: Outcome) -> None:
    log.info(
        "plan: %s (%s) duration %s, bound %.3f s",
        outcome.status,
        outcome.reason or "ok",
        outcome.trajectory.duration if outcome.trajectory is not None else None,
        records.bound.bound.time_s,
    )


def _final(progress: ProgressSink | None, outcome: Outcome) -> None:
    duration = outcome.trajectory.duration if outcome.trajectory is not None else None
    emit(
        progress,
        EventKind.FINAL,
        "plan",
        status=str(outcome.status),
        reason=outcome.reason,
        duration_s=duration,
    )


def _result(records: Records, outcome: Outcome, clock: Clock) -> PlanResult:
    """The answer, assembled once from the records and the outcome."""
    return PlanResult(
        outcome.status,
        outcome.reason,
        outcome.trajectory,
        outcome.certificate,
        records.seed.trajectory,
        records.seed.certificate,
        records.bound.bound,
        records.seed.stage,
        outcome.ocp_stage,
        records.bound.time_s,
        clock.now(),
        contingency=outcome.contingency,
        escape_time_s=records.escape.time_s if records.escape is not None else None,
        timeline=timeline(records),
        first_feasible_s=first_feasible_s(records),
    )
