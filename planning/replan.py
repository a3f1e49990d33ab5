"""Replanning on the fly (Hsu et al. section 7.4): a new plan from where the drone will be when it is ready.

The drone keeps flying the current plan while the planner works. A replan at time ``time_s`` (the plan clock:
t = 0 at the first plan's start) with the measured state and updated obstacle predictions:

1. **Commits a prefix**: the current plan's controls over ``[time_s, time_s + start_delay_s]``, flown from the
   measured state with RK4 at the verifier's step. Its end state is the new start, so the new plan is continuous
   with what the drone actually does during the delay. The prefix is verified against the updated predictions
   (the answer says if it collides: the drone is committed to it, nothing planned later can undo that).
2. **Plans** the new problem on a clock shifted by ``time_s + start_delay_s`` (the scene's moving obstacles
   shifted), within ``deadline_s`` (default: the start delay, so the plan is ready when the drone gets there):
   the escape motion first (cheap, so a fallback always exists), then the OCP warm-started from the rest of the
   current plan (NLP cached from the earlier plan of the same shape), then the seed search and its OCP only if
   that failed. Without a plan to the goal by the deadline the answer is the verified escape (``escape``).

If the current plan ends before ``time_s + start_delay_s`` the drone is assumed to hold its final state, which
is only possible when it ends at rest (an escape or a landing); otherwise the replan is refused.

A contingency plan (rope plane, ``options.contingency.mode`` not ``none``) keeps its branches: while the plane
is still ahead of the new start, the contingency OCP is solved again from the new plain plan, within what is
left of the deadline, its broken branches warm-started from the current ones; the answer is then the new
nominal trajectory with its verified branches. When they cannot be kept (no time left, or they do not verify)
the answer is the plain replan and its ``reason`` says why not (the failed attempt is in ``contingency``); once
the plane is behind the drone, no branches are needed.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.errors import ErrorCode, InvalidRequestError
from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.scene import Scene
from kinopt.core.problem import PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.termination import CancelFlag, Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import ContingencyOCP
from kinopt.ocp.min_time import MinTimeOCP
from kinopt.ocp.options import ContingencyMode
from kinopt.planning.contingency import staged_then_coupled
from kinopt.planning.options import LowerBoundKind, PlanOptions, WarmStart
from kinopt.planning.pipeline import plan_plain
from kinopt.planning.result import PlanResult

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CurrentPlan:
    """The plan being flown: its problem on the plan clock (start state at ``start_time_s``; the scene's moving
    obstacles on the plan clock), its trajectory (times from 0) and when that trajectory began [s]."""

    problem: PlanningProblem
    trajectory: Trajectory
    start_time_s: float = 0.0
    reaches_goal: bool = True  # False for an escape motion
    intervals: int | None = None  # the OCP intervals it was refined with (replans keep them: cached NLP)
    # A contingency plan's verified broken branches, by sign (times from 0 at its crossing): kept by replans.
    branches: tuple[tuple[int, Trajectory], ...] = ()

    @property
    def end_time_s(self) -> float:
        return self.start_time_s + self.trajectory.duration


@dataclass(frozen=True)
class ReplanRequest:
    """time_s: now, on the plan clock [s]; state: measured state (6,) now; moving: updated predictions of every
    moving obstacle on the plan clock (None keeps the current ones); start_delay_s: how far ahead the new plan
    starts [s]; deadline_s: planning budget [s] (None: the start delay)."""

    time_s: float
    state: tuple[float, float, float, float, float, float]
    moving: tuple[MovingObstacle, ...] | None = None
    start_delay_s: float = 0.4
    deadline_s: float | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.time_s):
            raise InvalidRequestError("must be finite", field="time_s")
        s = np.asarray(self.state, dtype=float).reshape(-1)
        if s.shape != (6,) or not np.all(np.isfinite(s)):
            raise InvalidRequestError("must be 6 finite numbers (px, py, pz, psi, theta, v)", field="state")
        object.__setattr__(self, "state", tuple(float(v) for v in s))
        if not (math.isfinite(self.start_delay_s) and 0.0 <= self.start_delay_s <= 10.0):
            raise InvalidRequestError("must be in [0, 10] s", field="start_delay_s")
        if self.deadline_s is not None and not (
            math.isfinite(self.deadline_s) and 0.0 < self.deadline_s <= 60
        ):
            raise InvalidRequestError("must be in (0, 60] s", field="deadline_s")
        if self.start_delay_s == 0.0 and self.deadline_s is None:
            raise InvalidRequestError(
                "0 leaves no time to plan: the deadline defaults to the start delay; give a start delay > 0 "
                "or a deadline_s",
                field="start_delay_s",
            )

    @property
    def budget_s(self) -> float:
        return self.start_delay_s if self.deadline_s is None else self.deadline_s


@dataclass(frozen=True)
class ReplanResult:
    """result: the new plan (its trajectory starts at ``start_time_s`` on the plan clock, times from 0);
    current: the new plan as the next replan's :class:`CurrentPlan` (None without a trajectory); prefix: the
    committed motion from ``time_s`` to ``start_time_s`` (times from 0) and its certificate against the updated
    predictions; latency_s: wall time of the whole replan [s]."""

    result: PlanResult
    current: CurrentPlan | None
    start_time_s: float
    prefix: Trajectory
    prefix_certificate: Certificate
    latency_s: float
    start_delay_s: float

    @property
    def on_time(self) -> bool:
        """Whether the plan was ready before the drone reached its start (latency <= start delay)."""
        return self.latency_s <= self.start_delay_s


def _state6(x: np.ndarray) -> tuple[float, float, float, float, float, float]:
    return (float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(x[4]), float(x[5]))


def control_window(traj: Trajectory, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot times (k,) from a to b [s, traj's clock] and the controls (k, 3) traj holds there, so that flying
    them reproduces traj's control schedule on [a, b]; past traj's end the controls are zero (a hover)."""
    t = traj.times
    inner = t[(t > a + 1e-9) & (t < b - 1e-9)]
    knots = np.concatenate([[a], inner, [b]])
    if traj.hold is ControlHold.ZERO_ORDER:
        # The control held over each window interval, taken inside it: a knot of traj dropped within 1e-9 of
        # a (a sliver interval, as a seed that starts by braking from rest has) must not lend the row before
        # it to the whole interval after it.
        mid = 0.5 * (knots[:-1] + knots[1:])
        held = traj.control_at(mid)
        held[mid >= t[-1] - 1e-9] = 0.0
        return knots, np.vstack([held, held[-1:]])  # convention: the last ZOH row repeats the previous one
    controls = traj.control_at(knots)
    controls[knots >= t[-1] - 1e-9] = 0.0
    return knots, controls


def committed_prefix(
    current: CurrentPlan, verifier: Verifier, now_s: float, state: np.ndarray, delay_s: float
) -> Trajectory:
    """The current plan's controls over [now, now + delay] flown from the measured ``state``; times from 0."""
    a = now_s - current.start_time_s
    b = a + delay_s
    traj = current.trajectory
    if a < -1e-9 or a > traj.duration + 1e-9:
        raise InvalidRequestError(
            f"must lie within the current plan ([{current.start_time_s:.3f}, {current.end_time_s:.3f}] s)",
            field="time_s",
        )
    if b > traj.duration + 1e-9 and abs(float(traj.states[-1, 5])) > 1e-6:
        raise InvalidRequestError(
            "the current plan ends before time_s + start_delay_s and does not end at rest; plan anew",
            field="start_delay_s",
            code=ErrorCode.VALIDATION_ERROR,
        )
    if delay_s <= 1e-9:
        b = a + 1e-6  # a zero delay still needs a (negligible) prefix to carry the state
    knots, controls = control_window(traj, a, b)
    shell = Trajectory(knots - a, np.zeros((len(knots), 6)), controls, traj.hold, traj.sign)
    flown = verifier.fly(shell, state)
    return Trajectory(knots - a, flown.states[flown.knot_index], controls, traj.hold, traj.sign)


def remainder(current: CurrentPlan, from_s: float, start: np.ndarray) -> Trajectory | None:
    """The rest of the current trajectory after ``from_s`` (plan clock), re-timed from 0 and beginning at
    ``start``: the warm start of the replan's OCP (None when less than 0.3 s is left)."""
    traj = current.trajectory
    a = from_s - current.start_time_s
    if traj.duration - a < 0.3:
        return None
    inner = traj.times[traj.times > a + 1e-6]
    times = np.concatenate([[a], inner])
    states = traj.state_at(times)
    states[0] = start
    return Trajectory(times - a, states, traj.control_at(times), traj.hold, traj.sign)


REPLAN_HEADROOM_S = 0.07  # verifying the OCP's last iterate and the escape after the deadline: 30-60 ms
REPLAN_MAX_INTERVALS = 20  # replans solve in 0.1-0.3 s at 20 (0.2-0.45 s at 30) with durations within 0.01 s


def replan_intervals(duration_s: float, options: PlanOptions | None = None) -> int:
    """The collocation intervals every replan of a flight uses (one NLP shape, cached): from the first plan's
    duration as usual (``OCPOptions.intervals_for``), capped at :data:`REPLAN_MAX_INTERVALS` so that a solve
    fits the start delay."""
    ocp = (options or PlanOptions()).ocp
    if ocp.intervals is not None:
        return ocp.intervals
    return min(ocp.intervals_for(duration_s), REPLAN_MAX_INTERVALS)


def current_plan(
    problem: PlanningProblem, result: PlanResult, options: PlanOptions | None = None
) -> CurrentPlan:
    """A first plan as the :class:`CurrentPlan` to replan from."""
    if result.trajectory is None:
        raise ValueError(f"the plan has no trajectory ({result.status})")
    return CurrentPlan(
        problem,
        result.trajectory,
        0.0,
        reaches_goal=result.status is not PlanStatus.ESCAPE,
        intervals=replan_intervals(result.trajectory.duration, options),
        branches=verified_branches(result),
    )


def verified_branches(result: PlanResult) -> tuple[tuple[int, Trajectory], ...]:
    """The broken branches of a result's verified contingency plan, by sign (none without one)."""
    c = result.contingency
    if c is None or not c.verified:
        return ()
    return tuple((b.sign, b.trajectory) for b in c.branches if b.sign != 0)


def _keep_branches(
    current: CurrentPlan,
    problem: PlanningProblem,
    options: PlanOptions,
    result: PlanResult,
    deadline: float,
    cancel: CancelFlag | None,
) -> PlanResult:
    """The replan with its contingency branches re-solved (module docstring), or the plain replan saying why
    not. ``deadline``: a ``time.monotonic()`` instant."""
    plane = problem.scene.rope_plane
    if (
        options.contingency.mode is ContingencyMode.NONE
        or plane is None
        or not current.branches
        or result.trajectory is None
        or result.status is PlanStatus.ESCAPE
    ):
        return result
    goal_side = np.sign(plane.side(problem.goal.center_array))
    if np.sign(plane.side(problem.start_array)) == goal_side:
        return result  # the plane is behind: a strike there is over, no branches are needed
    termination = Termination(deadline) if cancel is None else Termination(deadline, cancel)
    why = "no time left within the deadline"
    cplan = None
    if not termination.should_stop():
        ocp = ContingencyOCP(problem, options.contingency, options.ocp)
        try:
            cplan = staged_then_coupled(ocp, result.trajectory, termination, dict(current.branches))[0]
        except ValueError as exc:  # the new plan does not cross the plane (it ends before it)
            why = str(exc)
        else:
            if cplan.verified:
                return dataclasses.replace(
                    result,
                    trajectory=cplan.nominal,
                    certificate=cplan.nominal_certificate,
                    contingency=cplan,
                    status=PlanStatus.OPTIMAL,
                )
            why = cplan.reason
    log.info("replan: contingency branches not kept: %s", why)
    note = f"contingency branches not kept ({why}): the plain replan, without branches"
    return dataclasses.replace(
        result, reason="; ".join(r for r in (result.reason, note) if r), contingency=cplan
    )


# What a warm-up's replan may spend beyond its NLP's build [s]: the build is what is wanted, and a replan that
# cannot find a plan from the current one (a blocked scene) would otherwise search for its whole deadline
# while the worker's next task waits.
WARM_UP_SOLVE_S = 1.0


def warm_up(
    current: CurrentPlan, options: PlanOptions | None = None, delay_s: float = 0.4, deadline_s: float = 5.0
) -> float:
    """Build (and cache, in this process) the NLP that replans of ``current`` will use, by replanning once at its
    start; returns the time it took [s]. A flight stack calls this right after the first plan, so that the first
    real replan meets its deadline. The NLP build itself cannot be interrupted (it is what is wanted); the
    replan stops at its estimated build time plus ``WARM_UP_SOLVE_S``, at most ``deadline_s`` [s], so a worker
    warming up is never held for long (an NLP that diverges, or a search in a blocked scene, would otherwise
    run for the whole deadline)."""
    t0 = time.perf_counter()
    options = options or PlanOptions()
    x = _state6(current.trajectory.states[0])
    probe = ReplanRequest(current.start_time_s, x, None, delay_s, deadline_s=deadline_s)
    ocp = replan_options(current, probe, options, 0.0).ocp
    build_s = MinTimeOCP(current.problem, ocp).build_cost_s(current.trajectory, ocp.intervals)
    bounded = min(deadline_s, build_s + WARM_UP_SOLVE_S)
    replan(current, ReplanRequest(current.start_time_s, x, None, delay_s, deadline_s=bounded), options)
    return time.perf_counter() - t0


def replan_options(
    current: CurrentPlan, request: ReplanRequest, options: PlanOptions, spent_s: float
) -> PlanOptions:
    """The plan options of a replan that has already spent ``spent_s`` [s]: the current plan's NLP shape, the
    budget left (minus the headroom), the straight-line bound, the OCP from the rest of the current plan and
    then from the seed, and the escape motion."""
    # One NLP shape for every replan of a flight (the cache answers in microseconds, a build takes seconds):
    # the current plan's intervals, and every static obstacle active (their count no longer depends on
    # where the warm start runs).
    ocp = dataclasses.replace(
        options.ocp,
        intervals=current.intervals
        if current.intervals is not None
        else replan_intervals(current.trajectory.duration, options),
    )
    return dataclasses.replace(
        options,
        ocp=ocp,
        refine_options=dataclasses.replace(options.refine_options, active_radius_m=math.inf),
        # Headroom for what follows the planner's own deadline (the last verification, the answer).
        budget_s=max(request.budget_s - spent_s - REPLAN_HEADROOM_S, 1e-3),
        lower_bound=LowerBoundKind.STRAIGHT,
        starts=(WarmStart.SEED,),
        escape=True,
        # Once the rest of the current plan refines to a verified plan, answer at once: latency matters more
        # than the few per cent a second start might win.
        seed_budget_after_ocp_s=0.0,
    )


def _plan_from(
    problem: PlanningProblem,
    options: PlanOptions,
    cancel: CancelFlag | None,
    warm: Trajectory | None,
    t_start: float,
    moving_given: bool,
) -> PlanResult:
    """The plain plan of the shifted problem, from the rest of the current plan (``warm``) first. Its start is
    the state predicted at the end of the committed prefix, so the request's faults are the replan's fields:
    a start in collision is the prefix running into the updated predictions (``moving_obstacles``, when the
    request gives them) or into the scene (``state``), and ``start.*`` is ``state.*``."""
    try:
        return plan_plain(
            problem, options, cancel, warm_starts=(("previous", warm),) if warm is not None else ()
        )
    except InvalidRequestError as exc:
        if exc.code is ErrorCode.START_IN_COLLISION:
            into = "the updated predictions" if moving_given else "the scene"
            raise InvalidRequestError(
                f"the state predicted at t = {t_start:.3f} s (end of the committed prefix) collides with "
                f"{into}: {exc.message}",
                field="moving_obstacles" if moving_given else "state",
                code=ErrorCode.START_IN_COLLISION,
            ) from exc
        if exc.field is not None and (exc.field == "start" or exc.field.startswith("start.")):
            raise InvalidRequestError(
                f"the state predicted at t = {t_start:.3f} s (end of the committed prefix): {exc.message}",
                field="state" + exc.field[len("start") :],
                code=exc.code,
            ) from exc
        raise


def replan(
    current: CurrentPlan,
    request: ReplanRequest,
    options: PlanOptions | None = None,
    cancel: CancelFlag | None = None,
) -> ReplanResult:
    """Plan anew from the state predicted ``start_delay_s`` ahead (see the module docstring). Raises
    ``InvalidRequestError`` (naming the field) for requests that cannot be served."""
    t_wall = time.perf_counter()
    options = options or PlanOptions()
    base = current.problem
    scene: Scene = (
        base.scene if request.moving is None else dataclasses.replace(base.scene, moving=request.moving)
    )
    updated = dataclasses.replace(base, scene=scene, start=request.state)
    verifier = Verifier(updated, step_s=options.verify_step_s)
    state = np.asarray(request.state, dtype=float)
    prefix = committed_prefix(current, verifier, request.time_s, state, request.start_delay_s)
    prefix_cert = verifier.verify(prefix, state, t0=request.time_s, require_goal=False)
    if not prefix_cert.collision_free:
        log.warning("the committed prefix collides with the updated predictions: %s", prefix_cert.reason)

    t_start = request.time_s + prefix.duration
    x_start = prefix.states[-1].copy()
    problem = dataclasses.replace(base, scene=scene.shifted(t_start), start=_state6(x_start))
    warm = remainder(current, t_start, x_start) if current.reaches_goal else None
    plan_options = replan_options(current, request, options, time.perf_counter() - t_wall)
    result = _plan_from(problem, plan_options, cancel, warm, t_start, request.moving is not None)
    deadline = time.monotonic() + request.budget_s - (time.perf_counter() - t_wall) - REPLAN_HEADROOM_S
    result = _keep_branches(current, problem, plan_options, result, deadline, cancel)
    latency = time.perf_counter() - t_wall
    nxt = None
    if result.trajectory is not None:
        nxt = CurrentPlan(
            dataclasses.replace(updated, start=problem.start),
            result.trajectory,
            t_start,
            reaches_goal=result.status is not PlanStatus.ESCAPE,
            intervals=plan_options.ocp.intervals,
            branches=verified_branches(result) or current.branches,
        )
    log.info(
        "replan at %.3f s: %s, new plan from %.3f s, latency %.3f s (delay %.3f s)",
        request.time_s,
        result.status,
        t_start,
        latency,
        request.start_delay_s,
    )
    return ReplanResult(result, nxt, t_start, prefix, prefix_cert, latency, request.start_delay_s)
