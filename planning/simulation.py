"""Closed-loop simulation: fly a plan in a world whose obstacles deviate from their predictions, replanning on each
deviation, and check what was really flown against what really moved.

The world's **truth** starts as the predictions. A :class:`Deviation` at time t_e changes one obstacle's motion
from t_e on (continuously: it leaves its true position at t_e along new waypoints or at a new velocity); the
planner learns of it at t_e (the new motion, as observed then, becomes its prediction, grown from t_e by the
obstacle's growth rate) and replans from the drone's true state with :func:`planning.replan.replan`. The drone keeps
flying the current plan during the start delay; the new plan takes over at t_e + delay only if it was ready by
then (its latency within the delay): a late plan is discarded and the replan is repeated at once from where the
drone is. After an ``escape`` answer the planner tries again every ``retry_s`` until it has a plan to the goal.

The flown trajectory (one control schedule stitched from the plans' pieces, flown with RK4 from the start) is
verified against the true obstacles (no growth) at 10 ms: the collisions reported are those of that flight.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Room
from kinopt.core.problem import PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import Verifier
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.replan import (
    CurrentPlan,
    ReplanRequest,
    ReplanResult,
    control_window,
    current_plan,
    replan,
    warm_up,
)
from kinopt.planning.result import PlanResult

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Deviation:
    """At ``time_s`` the obstacle named ``obstacle`` leaves its prediction: it moves from where it truly is at
    velocity ``velocity`` [m/s] (until ``until_s``, then holds; without it, until it has left the room), or along
    ``waypoints`` ((t, (x, y, z)) with t > time_s, then ``after``)."""

    time_s: float
    obstacle: str
    velocity: tuple[float, float, float] | None = None
    until_s: float | None = None
    waypoints: tuple[tuple[float, tuple[float, float, float]], ...] = ()
    after: AfterLast = AfterLast.HOLD


@dataclass(frozen=True)
class SimulationOptions:
    """start_delay_s: how far ahead each replan starts [s]; deadline_s: replan budget (None: the delay);
    retry_s: after an escape, replan again this often [s]; max_replans: safety stop; step_s: flight and
    verification step [s]; warm_up: build the replans' NLP before the flight (``planning.replan.warm_up``), as a
    flight stack would, so that the first replan's latency is not an NLP build."""

    start_delay_s: float = 0.4
    deadline_s: float | None = None
    retry_s: float = 1.0
    max_replans: int = 50
    step_s: float = 0.01
    warm_up: bool = True


@dataclass(frozen=True)
class ReplanRecord:
    """One replan: when, why (``deviation`` or ``retry``), its status, latency [s], whether it was ready in
    time and adopted, and where the adopted plan starts [s]."""

    time_s: float
    cause: str
    status: str
    latency_s: float
    on_time: bool
    adopted: bool
    start_time_s: float
    reason: str = ""
    prefix_clear: bool = True  # the committed prefix was clear of the new predictions


@dataclass(frozen=True)
class SimulationResult:
    """times (m,) [s] and states (m, 6): the flight really flown (plan clock, RK4 at the step); certificates: one
    per flown piece, against the truth (moving obstacles without growth); truth_problem: the problem with the
    true obstacles; plans: (start time [s], trajectory, status) of every adopted plan, the first included;
    arrival_s: when the goal was reached (None: not reached); collisions: separate contacts with anything in the
    truth (must be 0), beginning at contact_times_s; min_clearance_m: over the flight [m]; max_bound_violation: over the flight."""

    times: np.ndarray
    states: np.ndarray
    certificates: list[Certificate]
    truth: tuple[MovingObstacle, ...]
    truth_problem: PlanningProblem
    first: PlanResult
    plans: tuple[tuple[float, Trajectory, str], ...]
    replans: tuple[ReplanRecord, ...]
    arrival_s: float | None
    collisions: int
    contact_times_s: tuple[float, ...]
    min_clearance_m: float
    max_bound_violation: float
    wall_time_s: float
    warm_up_s: float = 0.0

    @property
    def latencies_s(self) -> list[float]:
        return [r.latency_s for r in self.replans]


def _with_path(
    ob: MovingObstacle, times: list[float], positions: list[np.ndarray], growth_rate: float, after: AfterLast
) -> MovingObstacle:
    return MovingObstacle(
        tuple(times),
        tuple((float(p[0]), float(p[1]), float(p[2])) for p in positions),
        ob.radius,
        ob.size,
        ob.rpy,
        growth_rate,
        after,
        ob.name,
    )


def deviate(ob: MovingObstacle, dev: Deviation, room: Room) -> MovingObstacle:
    """The obstacle's true motion after ``dev``: its old waypoints before t_e, its true position at t_e, then
    the new motion (no growth: this is what really happens)."""
    te = dev.time_s
    times = [t for t in ob.times if t < te - 1e-9]
    positions = [np.asarray(p) for t, p in zip(ob.times, ob.positions, strict=True) if t < te - 1e-9]
    p_e = ob.center_at(te)
    if dev.velocity is not None:
        tail = MovingObstacle.constant_velocity(p_e, dev.velocity, room, te, dev.until_s, radius=1.0)
        times += list(tail.times)
        positions += [np.asarray(p) for p in tail.positions]
        after = tail.after
    else:
        if not dev.waypoints or dev.waypoints[0][0] <= te:
            raise ValueError(f"deviation of {ob.name!r} at {te} s needs waypoints after that time")
        times += [te, *(float(t) for t, _ in dev.waypoints)]
        positions += [p_e, *(np.asarray(p, dtype=float) for _, p in dev.waypoints)]
        after = dev.after
    return _with_path(ob, times, positions, 0.0, after)


def prediction_from(truth: MovingObstacle, now_s: float, growth_rate: float) -> MovingObstacle:
    """What the planner is told at ``now_s``: the true motion from now on, grown from now."""
    p_now = truth.center_at(now_s)
    if now_s >= truth.end_time:
        # Holding (or, for a leaver, already gone: a single waypoint in the past, after which it is absent).
        t = now_s - 1e-3 if truth.after is AfterLast.LEAVE else now_s
        return _with_path(truth, [t], [p_now], growth_rate, truth.after)
    later = [i for i, t in enumerate(truth.times) if t > now_s + 1e-9]
    times = [now_s, *(truth.times[i] for i in later)]
    positions = [p_now, *(np.asarray(truth.positions[i]) for i in later)]
    return _with_path(truth, times, positions, growth_rate, truth.after)


def _piece(cur: CurrentPlan, a: float, b: float) -> Trajectory:
    """The controls the drone applies from plan-clock time a to b while following ``cur`` (times from 0; the
    states are zeros: only the controls are flown, and the flight gives the states)."""
    k, u = control_window(cur.trajectory, a - cur.start_time_s, b - cur.start_time_s)
    return Trajectory(k - k[0], np.zeros((len(k), 6)), u, cur.trajectory.hold, cur.trajectory.sign)


class _Flight:
    """The drone flying through the simulation: the plan it follows, the plan clock, its true state (RK4 from
    the start), and the pieces flown so far ((from, to, plan) on the plan clock)."""

    def __init__(self, problem: PlanningProblem, current: CurrentPlan, step_s: float) -> None:
        self.current = current
        self.t_now = 0.0
        self.state = problem.start_array.copy()
        self.pieces: list[tuple[float, float, CurrentPlan]] = []
        self._verifier = Verifier(problem, step_s=step_s)

    def advance(self, to_s: float) -> None:
        """Fly the current plan from t_now to to_s (the true state follows by RK4). A plan to the goal ends
        there; an escape ends at rest and is held (hovering) past its end."""
        current = self.current
        if current.reaches_goal:
            to_s = min(to_s, current.end_time_s)
        if to_s <= self.t_now + 1e-9:
            return
        self.state = self._verifier.fly(_piece(current, self.t_now, to_s), self.state).states[-1].copy()
        self.pieces.append((self.t_now, to_s, current))
        self.t_now = to_s


@dataclass
class _Truth:
    """The world's true motions by obstacle name (no growth; updated as deviations happen), and the growth
    rate each prediction carries."""

    motions: dict[str, MovingObstacle]
    growth: dict[str, float]


def _truth(problem: PlanningProblem, deviations: tuple[Deviation, ...]) -> _Truth:
    """The truth is where the obstacles really are: the predicted paths without the planner's growth (the
    uncertainty the planner allows for, not a property of the world)."""
    motions = {
        ob.name or f"#{i}": dataclasses.replace(ob, growth_rate=0.0)
        for i, ob in enumerate(problem.scene.moving)
    }
    growth = {ob.name or f"#{i}": ob.growth_rate for i, ob in enumerate(problem.scene.moving)}
    for dev in deviations:
        if dev.obstacle not in motions:
            raise ValueError(f"deviation names an unknown obstacle {dev.obstacle!r}")
    return _Truth(motions, growth)


def _try_replan(
    flight: _Flight, truth: _Truth, cause: str, options: PlanOptions, sim: SimulationOptions
) -> tuple[ReplanResult | None, ReplanRecord]:
    """Replan from the drone's true state with the predictions as observed now, and its record."""
    t_now, state = flight.t_now, flight.state
    predictions = tuple(prediction_from(ob, t_now, truth.growth[name]) for name, ob in truth.motions.items())
    x = (
        float(state[0]),
        float(state[1]),
        float(state[2]),
        float(state[3]),
        float(state[4]),
        float(state[5]),
    )
    req = ReplanRequest(t_now, x, predictions, sim.start_delay_s, sim.deadline_s)
    try:
        rr = replan(flight.current, req, options)
    except Exception as exc:  # a refused replan (e.g. the predicted start collides): keep flying, report
        log.warning("replan at %.2f s refused: %s", t_now, exc)
        # (a predicted start in collision means the committed prefix runs into the new prediction)
        return None, ReplanRecord(t_now, cause, "refused", 0.0, False, False, t_now, str(exc), False)
    record = ReplanRecord(
        t_now,
        cause,
        str(rr.result.status),
        rr.latency_s,
        rr.on_time,
        rr.on_time and rr.current is not None,
        rr.start_time_s,
        rr.result.reason,
        rr.prefix_certificate.collision_free,
    )
    return rr, record


def _fly(
    problem: PlanningProblem,
    deviations: tuple[Deviation, ...],
    first: PlanResult,
    truth: _Truth,
    options: PlanOptions,
    sim: SimulationOptions,
) -> tuple[_Flight, list[tuple[float, Trajectory, str]], list[ReplanRecord], float]:
    """Fly the first plan through the deviations, replanning on each (see the module docstring): the flight,
    the adopted plans, the replan records and the warm-up time [s]. Updates ``truth`` as the world deviates."""
    assert first.trajectory is not None
    current = current_plan(problem, first, options)
    warm_up_s = warm_up(current, options, sim.start_delay_s) if sim.warm_up and deviations else 0.0
    flight = _Flight(problem, current, sim.step_s)
    plans: list[tuple[float, Trajectory, str]] = [(0.0, first.trajectory, str(first.status))]
    records: list[ReplanRecord] = []
    room = problem.scene.room
    queue: list[tuple[float, str, Deviation | None]] = [(d.time_s, "deviation", d) for d in deviations]
    while queue and len(records) < sim.max_replans:
        queue.sort(key=lambda e: e[0])
        t_e, cause, deviation = queue.pop(0)
        if flight.current.reaches_goal and t_e + sim.start_delay_s >= flight.current.end_time_s - 1e-9:
            break  # arrived (or committed to the last start delay of the plan) before it happened
        flight.advance(t_e)
        if deviation is not None:
            name = deviation.obstacle
            truth.motions[name] = deviate(truth.motions[name], deviation, room)
        rr, record = _try_replan(flight, truth, cause, options, sim)
        records.append(record)
        if rr is None:
            continue
        if not rr.on_time:
            queue.append((flight.t_now + rr.latency_s, "late", None))
            continue
        if rr.current is None:
            queue.append((flight.t_now + sim.retry_s, "retry", None))
            continue
        flight.advance(rr.start_time_s)  # the committed prefix, on the old plan
        flight.current = rr.current
        plans.append((rr.start_time_s, rr.current.trajectory, record.status))
        if rr.result.status is PlanStatus.ESCAPE:
            queue.append((flight.t_now + sim.retry_s, "retry", None))
    # Fly the last plan to its end.
    flight.advance(flight.current.end_time_s)
    return flight, plans, records, warm_up_s


def _check(
    problem: PlanningProblem, truth_problem: PlanningProblem, flight: _Flight, step_s: float
) -> tuple[np.ndarray, np.ndarray, list[Certificate], np.ndarray]:
    """Re-fly every piece from the start and verify it against the truth (the final truth holds every
    deviation; each changes the motion only after its own time): times, states, certificates, clearances."""
    checker = Verifier(truth_problem, step_s=step_s)
    x0 = problem.start_array.copy()
    times, states = [np.zeros(1)], [x0[None, :]]
    certs: list[Certificate] = []
    for a, b, cur in flight.pieces:
        shell = _piece(cur, a, b)
        fl = checker.fly(shell, x0)
        piece = dataclasses.replace(shell, states=fl.states[fl.knot_index])
        certs.append(checker.verify(piece, x0, t0=a, require_goal=False))
        times.append(a + fl.times[1:])
        states.append(fl.states[1:])
        x0 = fl.states[-1].copy()
    t_all, x_all = np.concatenate(times), np.vstack(states)
    return t_all, x_all, certs, truth_problem.body_clearance(x_all, t_all)


def _contacts(t_all: np.ndarray, clear: np.ndarray, certs: list[Certificate]) -> tuple[float, ...]:
    """The times at which separate contacts begin (clearance below 0, or FCL's verdict)."""
    contact = clear < 0.0
    for c in certs:  # FCL's verdict counts too
        if not c.collision_free and not contact.any():
            contact[np.argmin(np.abs(t_all - c.min_clearance_time_s))] = True
    starts = np.flatnonzero(np.concatenate([contact[:1], contact[1:] & ~contact[:-1]]))
    return tuple(float(t) for t in t_all[starts])


def simulate(
    problem: PlanningProblem,
    deviations: tuple[Deviation, ...],
    options: PlanOptions | None = None,
    sim: SimulationOptions | None = None,
    first: PlanResult | None = None,
) -> SimulationResult:
    """Plan (unless ``first``, the plan of ``problem``, is given), then fly and replan through ``deviations``
    (see the module docstring)."""
    t_wall = time.perf_counter()
    options = options or PlanOptions()
    sim = sim or SimulationOptions()
    if first is None:
        first = plan(problem, options)
    if first.trajectory is None:
        raise RuntimeError(f"the initial plan failed: {first.status}: {first.reason}")
    truth = _truth(problem, deviations)
    flight, plans, records, warm_up_s = _fly(problem, deviations, first, truth, options, sim)
    truth_scene = dataclasses.replace(problem.scene, moving=tuple(truth.motions.values()))
    truth_problem = dataclasses.replace(problem, scene=truth_scene)
    t_all, x_all, certs, clear = _check(problem, truth_problem, flight, sim.step_s)
    contacts = _contacts(t_all, clear, certs)
    arrived = flight.current.reaches_goal and bool(problem.goal.contains(x_all[-1]))
    return SimulationResult(
        t_all,
        x_all,
        certs,
        tuple(truth.motions.values()),
        truth_problem,
        first,
        tuple(plans),
        tuple(records),
        float(t_all[-1]) if arrived else None,
        len(contacts),
        contacts,
        float(np.min(clear)),
        max((c.max_bound_violation for c in certs), default=0.0),
        time.perf_counter() - t_wall,
        warm_up_s,
    )
