"""Refinement: solve the minimum-time OCP from one warm start until its result passes the verifier.

Round 0 solves with the obstacles near the warm start only (within ``active_radius_m`` of any of its
samples): far obstacles cannot become active without the trajectory moving a long way, and leaving them out
makes the NLP much smaller. After each round the verifier re-flies the result at <= 10 ms against the full
scene. If a bound is violated, or the clearance falls below the plan's margin (the verifier's
``required_clearance_m``; the NLP demands the margin plus a between-points allowance at its points, but that
allowance assumes the warm start's duration and a mesh that may be refined), the next round (warm-started from
the result) adds the obstacles near the result, concentrates mesh intervals around the times of the violations
(the mesh is an NLP parameter, so this reuses the cached solver), and, from the second refinement on, adds
intervals. A bounded number of rounds; the last verified result or the reason is returned.

Moving obstacles are always in the NLP: where they are matters at the time the trajectory gets there, which
nearness to the warm start says nothing about (and their padded shape keeps the NLP cached anyway).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.errors import PlanningStopped
from kinopt.core.geometry.scene import Obstacle, Scene, signed_distance_of
from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import Trajectory
from kinopt.core.vehicle import Array
from kinopt.core.verify import Verifier
from kinopt.ocp.min_time import MinTimeOCP, OCPResult
from kinopt.ocp.options import OCPOptions, RefineOptions

log = logging.getLogger(__name__)

MIN_SOLVE_S = 0.02  # a round is worth starting only with time for a couple of solver iterations [s]
VERIFY_LENGTH_FACTOR = 1.5  # a result may be this much longer than its warm start (the guide is at the bound)


@dataclass(frozen=True)
class Refinement:
    """The outcome for one warm start: the last OCP result, its certificate, the number of rounds, total solve
    and build time [s], the number of obstacles in the last NLP, and when it ran."""

    start: str
    result: OCPResult
    certificate: Certificate
    rounds: int
    solve_time_s: float
    build_time_s: float
    iterations: int
    active_obstacles: int
    # When it began and ended, and when its first verified result existed (None: none), on the clock the
    # caller gave (the plan's clock in the pipeline) [s].
    started_s: float = 0.0
    finished_s: float = 0.0
    feasible_s: float | None = None

    @property
    def verified(self) -> bool:
        return self.result.success and self.certificate.passed


def _near(obstacles: tuple[Obstacle, ...], points: Array, radius: float) -> set[int]:
    """The obstacles nearer than ``radius`` [m] to any of the points (a threshold test: meshes and clouds are
    asked only that far)."""
    cap = radius if math.isfinite(radius) else None
    return {
        i for i, ob in enumerate(obstacles) if float(np.min(signed_distance_of(ob, points, cap))) < radius
    }


def refined_mesh(times: Array, violation_times: tuple[float, ...], width_s: float, gain: float) -> Array:
    """Interval fractions (N,) for N = len(times) - 1, denser near the violation times. Each interval's
    length is proportional to 1 / (1 + gain * sum exp(-((t - t_v) / width)^2)), the density is smooth so that
    neighbouring intervals differ little."""
    t = np.asarray(times, dtype=float)
    T = t[-1]
    n = len(t) - 1
    fine = np.linspace(0.0, T, 20 * n + 1)
    density = np.ones_like(fine)
    for tv in violation_times:
        density += gain * np.exp(-(((fine - tv) / width_s) ** 2))
    # Equidistribute the density: knot k sits where the cumulative density reaches k / n of its total.
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(fine))])
    knots = np.interp(np.linspace(0.0, cum[-1], n + 1), cum, fine)
    tau = np.diff(knots) / T
    return np.maximum(tau, 1e-6)


def _sub_problem(problem: PlanningProblem, active: set[int]) -> PlanningProblem:
    """The problem with only the ``active`` static obstacles (moving ones all kept)."""
    statics = tuple(problem.scene.obstacles[i] for i in sorted(active))
    return dataclasses.replace(problem, scene=Scene(problem.scene.room, statics, moving=problem.scene.moving))


def round_cost_s(ocp: MinTimeOCP, warm: Trajectory, intervals: int, verifier: Verifier) -> float:
    """The least wall time [s] one round from ``warm`` needs: building its NLP (0 when cached; a build cannot
    be stopped), a couple of solver iterations, and verifying a result up to ``VERIFY_LENGTH_FACTOR`` times as
    long as the warm start (the verifier's cost is proportional to the duration)."""
    return (
        ocp.build_cost_s(warm, intervals)
        + MIN_SOLVE_S
        + verifier.cost_s(VERIFY_LENGTH_FACTOR * warm.duration)
    )


def affordable(
    problem: PlanningProblem,
    warm: Trajectory,
    verifier: Verifier,
    termination: Termination | None,
    ocp_options: OCPOptions,
    options: RefineOptions | None = None,
) -> bool:
    """Whether the time ``termination`` leaves pays for the first round from ``warm`` (:func:`round_cost_s`)."""
    if termination is None:
        return True
    options = options or RefineOptions()
    sub = _sub_problem(problem, _near(problem.scene.obstacles, warm.states[:, :3], options.active_radius_m))
    ocp = MinTimeOCP(sub, ocp_options)
    need = round_cost_s(ocp, warm, ocp_options.intervals_for(warm.duration), verifier)
    return termination.remaining() >= need and not termination.should_stop()


def _unverified(verifier: Verifier, reason: str) -> Certificate:
    """The certificate of a result that was not verified (``reason``): nothing established, not passed."""
    return Certificate(
        False,
        False,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        verifier.step_s,
        0,
        0,
        reason,
        (),
        verifier.required_clearance_m,
    )


def refine(
    problem: PlanningProblem,
    warm: Trajectory,
    start: str,
    verifier: Verifier,
    termination: Termination | None,
    ocp_options: OCPOptions,
    options: RefineOptions | None = None,
    on_iteration: Callable[[int, float], None] | None = None,
    now: Callable[[], float] = time.monotonic,
) -> Refinement:
    """Solve and verify from ``warm`` (see the module docstring).

    Within ``termination``: each solve stops early enough for its result's verification (reserved at the
    verifier's cost for a result ``VERIFY_LENGTH_FACTOR`` times as long as its warm start), the verification
    itself stops at the deadline (the result then counts as unverified), and a further round starts only when
    the time left pays for it (:func:`round_cost_s`). ``now``: the clock of the refinement's ``started_s``,
    ``finished_s`` and ``feasible_s`` (the pipeline passes the plan's)."""
    started = now()
    options = options or RefineOptions()
    obstacles = problem.scene.obstacles
    active = _near(obstacles, warm.states[:, :3], options.active_radius_m)
    n_intervals = ocp_options.intervals_for(warm.duration)
    mesh: Array | None = None
    solve_t = build_t = 0.0
    iterations = 0
    result: OCPResult | None = None
    cert: Certificate | None = None
    feasible: float | None = None
    rounds = 0
    for rnd in range(options.max_rounds):
        ocp = MinTimeOCP(_sub_problem(problem, active), ocp_options)
        if (
            rnd
            and termination is not None
            and termination.remaining() < round_cost_s(ocp, warm, n_intervals, verifier)
        ):
            log.info("refine[%s]: no time left for round %d", start, rnd + 1)
            break
        t0 = time.perf_counter()
        solve_term = (
            None
            if termination is None
            else Termination(
                termination.deadline - verifier.cost_s(VERIFY_LENGTH_FACTOR * warm.duration),
                termination.cancel,
            )
        )
        result = ocp.solve(warm, solve_term, intervals=n_intervals, on_iteration=on_iteration, mesh=mesh)
        rounds += 1
        solve_t += result.solve_time_s
        build_t += result.build_time_s
        iterations += max(result.iterations, 0)
        if result.iterations <= 0 and not result.success:
            cert = _unverified(
                verifier, f"the solver stopped before its first iteration ({result.solver_status})"
            )
            break
        try:
            cert, flown = verifier.check(result.trajectory, termination=termination)
        except PlanningStopped as exc:
            cert = _unverified(verifier, exc.message)
            break
        if cert.passed and feasible is None:
            feasible = now()
        log.info(
            "refine[%s] round %d: %s, %d obstacles, T = %.3f s, verified %s (%.3f s)",
            start,
            rnd,
            result.solver_status,
            len(active),
            result.trajectory.duration,
            cert.passed,
            time.perf_counter() - t0,
        )
        if not result.success or cert.passed:
            break
        if termination is not None and termination.should_stop():
            break
        # Refine: more obstacles, a denser mesh where it failed, more intervals after the first retry.
        # At least every obstacle the result came within reach of (the ones it may have hit).
        reach = max(options.active_radius_m, problem.vehicle.body.bounding_radius + 0.3)
        active |= _near(obstacles, flown.states[:, :3], reach)
        if rnd >= 1:
            n_intervals = min(ocp_options.max_intervals, n_intervals + 10)
        mesh = refined_mesh(
            np.linspace(0.0, result.trajectory.duration, n_intervals + 1),
            cert.violation_times_s,
            options.refine_width_s,
            options.refine_gain,
        )
        warm = result.trajectory
    assert result is not None and cert is not None
    return Refinement(
        start,
        result,
        cert,
        rounds,
        solve_t,
        build_t,
        iterations,
        len(active),
        started_s=started,
        finished_s=now(),
        feasible_s=feasible,
    )
