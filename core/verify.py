"""Verifier: re-fly the returned controls and check everything, independently of how they were planned.

The controls are re-integrated from the start state with classic RK4 at a fine step (<= 10 ms, each control
interval split evenly so every step lies inside one interval), exactly as held (zero-order or linear). On every
fine sample: pitch and speed bounds, control bounds, clearance of every body sphere against every obstacle and
wall through FCL, and against every moving obstacle posed at that sample's time (analytic and FCL); at the end:
the goal region. The states the planner returned are compared with the re-flown
ones, so a trajectory whose states do not follow from its controls is caught too.

The clearance promised is ``required_clearance_m`` beyond the body (the plan's ``clearance_margin_m``): a
trajectory closer than that to anything fails, collision or not. What a planner that checks only some points
must demand at them for the body to keep that clearance in between is :func:`gap_allowance_m`.

A verification can be bounded by a termination (``check(..., termination=)``): it then stops with
``PlanningStopped`` instead of running past the deadline; :meth:`Verifier.cost_s` estimates its cost
beforehand (learned from this process's checks), so that a stage can stop early enough to verify.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinopt.core.certificate import Certificate
from kinopt.core.errors import ErrorCode, PlanningStopped
from kinopt.core.geometry.collision import CollisionWorld
from kinopt.core.integrate import fly_hold
from kinopt.core.problem import PLANE_TOL_M, GoalRegion, PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import Trajectory
from kinopt.core.vehicle import Array, IndexArray, Vehicle

# A first guess of the verifier's cost per fine sample and body sphere [s], before it has timed a check of its
# own: about 1.5 times what a check costs on the 2-core development machine (17-23 us per sample).
DEFAULT_COST_PER_SAMPLE_S = 3.5e-5
# What this process's checks took per fine sample and body sphere [s] (a list: updated in place by every
# verifier, so that a new plan's first estimate is already its machine's).
_COST_PER_SAMPLE_S = [DEFAULT_COST_PER_SAMPLE_S]
FCL_CERTIFIED_BEYOND_M = 0.1
"""FCL is not asked again at samples its previous answer proves (1-Lipschitz) this far beyond the required
clearance [m]: the analytic distance is reported there (both agree that the sample is clear)."""
_CHUNK = 256  # fine samples between two looks at the termination


def gap_allowance_m(
    vehicle: Vehicle,
    gap_s: float,
    clearance_m: float,
    sign: int = 0,
    rate_interval_s: float | None = None,
) -> float:
    """Extra clearance [m] to demand at checked points ``gap_s`` apart in time so that every body sphere keeps
    ``clearance_m`` beyond its radius in between, against any obstacle (sharp edges included).

    Between two checked points a sphere centre moves along a curve whose chord is at most ``L = V gap`` long
    and which strays from the chord by at most ``sag = A gap^2 / 8`` (the interpolation error of a curve whose
    acceleration is at most A). Every point of the chord is at least sqrt(R^2 - L^2/4) from any point that lies
    at least R from both of its ends; so ends at least ``sqrt((D + sag)^2 + L^2 / 4)`` from an obstacle (D =
    radius + clearance_m) keep the chord D + sag away, and the curve D. V is the speed bound plus the turn of
    the sphere's offset; A bounds ``|p''| <= sqrt(a^2 + v^2 |Omega|^2)`` (the heading turns at
    ``|Omega| = |(psi', theta')|``) plus the offset's ``(|Omega|^2 + |Omega'|) |offset|``, where the angular
    acceleration is the controls' rate: zero within a zero-order-hold piece (``rate_interval_s`` None: the
    controls are held constant between the checked points), ``2 u_max / h`` for controls linear over intervals
    of ``rate_interval_s = h``. ``sign``: the dynamics (broken motors turn faster by eps_psi and fly slower).
    The largest allowance over the body's spheres is returned."""
    b = vehicle.bounds
    v = vehicle.speed_max(sign)
    w_yaw = b.omega_max + vehicle.eps_psi(sign)
    omega = math.hypot(w_yaw, b.alpha_max)
    omega_dot = w_yaw * b.alpha_max
    if rate_interval_s is not None:
        omega_dot += 2.0 * (b.omega_max + b.alpha_max) / max(rate_interval_s, 1e-9)
    accel = math.hypot(b.accel_max, v * omega)
    out = 0.0
    body = vehicle.body
    for offset, r in zip(np.linalg.norm(body.offsets_array, axis=1), body.radii, strict=True):
        length = (v + float(offset) * omega) * gap_s
        sag = (accel + float(offset) * (omega * omega + omega_dot)) * gap_s * gap_s / 8.0
        d = float(r) + clearance_m
        out = max(out, math.sqrt((d + sag) ** 2 + 0.25 * length * length) - d)
    return out


@dataclass(frozen=True)
class FlownTrajectory:
    """The re-integration: times (m,) [s], states (m, 6), controls (m, 3) as applied, knot_index (n,)."""

    times: Array
    states: Array
    controls: Array
    knot_index: IndexArray


class Verifier:
    """Checks trajectories of one problem. Tolerances are absolute, in the unit of each quantity."""

    def __init__(
        self,
        problem: PlanningProblem,
        step_s: float = 0.01,
        bound_tol: float = 1e-6,
        goal_tol: float = 1e-6,
        deviation_tol_m: float = 0.02,
        world: CollisionWorld | None = None,
        required_clearance_m: float = 0.0,
    ) -> None:
        """``required_clearance_m``: the clearance beyond the body below which a trajectory fails [m]."""
        if not (0 < step_s <= 0.01):
            raise ValueError("the verification step must be in (0, 0.01] s")
        if not (math.isfinite(required_clearance_m) and required_clearance_m >= 0.0):
            raise ValueError("the required clearance must be finite and >= 0 m")
        self.problem = problem
        self.step_s = step_s
        self.bound_tol = bound_tol
        self.goal_tol = goal_tol
        self.deviation_tol_m = deviation_tol_m
        self.required_clearance_m = required_clearance_m
        self.world = world if world is not None else CollisionWorld(problem.scene)
        self._spheres = len(problem.vehicle.body.radii)

    def samples(self, duration_s: float) -> int:
        """About how many fine samples a trajectory of ``duration_s`` [s] is checked at."""
        return int(math.ceil(max(duration_s, 0.0) / self.step_s)) + 2

    def cost_s(self, duration_s: float) -> float:
        """Estimated wall time [s] of :meth:`check` on a trajectory of ``duration_s`` [s]: proportional to its
        fine samples and body spheres, at the rate this process's checks took (a first guess before any)."""
        return self.samples(duration_s) * self._spheres * _COST_PER_SAMPLE_S[0]

    def _learn_cost(self, samples: int, elapsed_s: float) -> None:
        """Track the cost per sample and sphere: up at once when a check was slower, down slowly when it was
        faster (a budget reserve that errs on the long side)."""
        if samples < 100:
            return
        rate = elapsed_s / (samples * self._spheres)
        old = _COST_PER_SAMPLE_S[0]
        _COST_PER_SAMPLE_S[0] = rate if rate > old else 0.8 * old + 0.2 * rate

    def fly(
        self, traj: Trajectory, start: Array | None = None, termination: Termination | None = None
    ) -> FlownTrajectory:
        """Re-integrate traj's controls from ``start`` (default: the problem's start) at <= step_s; raises
        ``PlanningStopped`` when ``termination`` already says stop (a flight itself takes milliseconds)."""
        x0 = np.asarray(self.problem.start if start is None else start, dtype=float)
        if termination is not None:
            _check(termination)
        times, states, controls, knots = fly_hold(self.problem.vehicle, traj, x0, self.step_s)
        return FlownTrajectory(times, states, controls, knots)

    def hover_clear(self, state: Array, t_from: float, t_to: float) -> bool:
        """Whether the body held still in ``state`` (6,) (v = 0: the position is fixed) keeps the required
        clearance from everything at every step from scene time t_from to t_to [s] (at least at t_from): the
        static scene and the walls once (FCL and analytic), the moving obstacles at every step (analytic, and
        FCL within 0.5 m)."""
        need = self.required_clearance_m
        n = max(1, math.ceil(max(t_to - t_from, 0.0) / self.step_s - 1e-9) + 1)
        times = t_from + self.step_s * np.arange(n, dtype=float)
        x = np.asarray(state, dtype=float)
        body = self.problem.vehicle.body
        centers = body.sphere_centers(x)  # (s, 3)
        for j, r in enumerate(body.radii):
            d, hit = self.world.sphere_clearance(centers[j : j + 1], r)
            if hit[0] or d[0] < need:
                return False
        states = np.broadcast_to(x, (n, 6))
        if np.any(self.problem.body_clearance(states, times) < need):
            return False
        if self.problem.scene.moving:
            pts = np.broadcast_to(centers, (n,) + centers.shape)
            near = (
                np.min(self.problem.scene.moving_distance(pts, times[:, None]) - body.radii_array, axis=1)
                < 0.5 + need
            )
            for j, r in enumerate(body.radii):
                d, hit = self.world.moving_sphere_clearance(pts[:, j, :], r, times, near)
                if hit.any() or np.any(d < need):
                    return False
        return True

    def verify(
        self,
        traj: Trajectory,
        start: Array | None = None,
        goal: GoalRegion | None = None,
        t0: float = 0.0,
        require_goal: bool = True,
        termination: Termination | None = None,
        keep_goal_side: bool = False,
    ) -> Certificate:
        """Re-fly and check traj; ``start``/``goal`` override the problem's (for contingency branches); ``t0``
        is the scene time [s] at which traj begins (moving obstacles are checked at t0 + its times);
        ``require_goal=False`` checks everything but the goal (escape trajectories); ``termination``: stop
        with ``PlanningStopped`` rather than run past it; ``keep_goal_side``: the trajectory must not cross the
        scene's rope plane back towards the start (:data:`PLANE_TOL_M`), as after a strike.

        A broken-motor trajectory (``traj.sign`` != 0) is held to ``Vehicle.speed_limit`` from its start
        speed: ``kappa v_max``, or full braking down to it from a faster start."""
        return self.check(traj, start, goal, t0, require_goal, termination, keep_goal_side)[0]

    def check(
        self,
        traj: Trajectory,
        start: Array | None = None,
        goal: GoalRegion | None = None,
        t0: float = 0.0,
        require_goal: bool = True,
        termination: Termination | None = None,
        keep_goal_side: bool = False,
    ) -> tuple[Certificate, FlownTrajectory]:
        """Like :meth:`verify`, also returning the re-flown trajectory."""
        t_begin = time.perf_counter()
        problem, vehicle = self.problem, self.problem.vehicle
        goal = problem.goal if goal is None else goal
        start_arr = problem.start_array if start is None else np.asarray(start, dtype=float)
        flown = self.fly(traj, start_arr, termination)
        sign = traj.sign
        entry = float(start_arr[5])
        t_first = float(traj.times[0])
        flown_limit = vehicle.speed_limit(flown.times - t_first, entry, sign)
        flown_viol = vehicle.state_violation(flown.states, sign, flown_limit)
        knot_limit = vehicle.speed_limit(traj.times - t_first, entry, sign)

        state_viol = float(
            max(
                np.max(flown_viol),
                np.max(vehicle.state_violation(traj.states, sign, knot_limit)),
            )
        )
        control_viol = float(np.max(vehicle.control_violation(traj.controls)))
        max_viol = max(state_viol, control_viol)

        clear, hit = self._clearance(flown, t0, termination)
        i_min = int(np.argmin(clear))
        min_clear = float(clear[i_min])
        collision_free = not bool(hit.any()) and min_clear >= 0.0
        required = self.required_clearance_m

        bad = hit | (clear < required) | (flown_viol > self.bound_tol)
        back_m = float(np.max(problem.behind_plane_m(flown.states, start_arr))) if keep_goal_side else 0.0
        bad_times = flown.times[bad]
        if bad_times.size > 50:
            bad_times = bad_times[np.linspace(0, bad_times.size - 1, 50).astype(int)]

        final = flown.states[-1]
        goal_err = float(goal.position_error(final))
        speed_err = float(goal.speed_error(final))
        attitude_err = float(goal.attitude_error(final))
        deviation, deviation_other = self._deviation(traj, flown)

        reasons = []
        if not collision_free:
            reasons.append(f"collision at t = {flown.times[i_min]:.3f} s (clearance {min_clear:.4f} m)")
        elif min_clear < required:
            reasons.append(
                f"clearance {min_clear:.4f} m at t = {flown.times[i_min]:.3f} s is below the required "
                f"{required:.4f} m"
            )
        if max_viol > self.bound_tol:
            reasons.append(f"bound violated by {max_viol:.3g}")
        if back_m > PLANE_TOL_M:
            reasons.append(f"crosses the rope plane again, by {back_m:.4f} m")
        if require_goal and goal_err > self.goal_tol:
            reasons.append(f"final position {goal_err:.4f} m outside the goal ball")
        if require_goal and speed_err > self.goal_tol:
            reasons.append(f"final speed exceeds the goal bound by {speed_err:.4f} m/s")
        if require_goal and attitude_err > self.goal_tol:
            reasons.append(f"final yaw/pitch outside the goal tolerance by {attitude_err:.4f} rad")
        if deviation > self.deviation_tol_m:
            reasons.append(f"returned positions deviate {deviation:.4f} m from the re-flown controls")
        if deviation_other > self.deviation_tol_m:
            reasons.append(
                f"returned yaw/pitch/speed deviate {deviation_other:.4f} from the re-flown controls"
            )
        first = traj.states[0] - start_arr
        first[3] = (first[3] + np.pi) % (2 * np.pi) - np.pi
        if np.linalg.norm(first) > 1e-9:
            reasons.append("trajectory does not begin at the start state")
        cert = Certificate(
            passed=not reasons,
            collision_free=collision_free,
            min_clearance_m=min_clear,
            min_clearance_time_s=float(flown.times[i_min]),
            max_bound_violation=max_viol,
            goal_error_m=goal_err,
            final_speed_error=speed_err,
            final_attitude_error_rad=attitude_err,
            max_state_deviation_m=deviation,
            step_s=self.step_s,
            samples=len(flown.times),
            sign=sign,
            reason="; ".join(reasons),
            violation_times_s=tuple(float(t) for t in bad_times),
            required_clearance_m=required,
        )
        self._learn_cost(len(flown.times), time.perf_counter() - t_begin)
        return cert, flown

    def _clearance(
        self, flown: FlownTrajectory, t0: float, termination: Termination | None = None
    ) -> tuple[Array, NDArray[np.bool_]]:
        """Clearance (m,) [m] and contact flags (m,) of the body on every fine sample, ``t0`` the scene time [s]
        of the first. Two independent answers must agree that the body is clear: FCL (collide + distance)
        and the analytic signed distances (for meshes and clouds: FCL's BVH of the triangles or its spheres and
        boxes, against the exact distances of ``core.geometry.meshquery``/``cloudquery``, which also see a
        body wholly inside a solid mesh). The clearance reported is the more pessimistic of the two (at
        most 0 where FCL reports contact). FCL is asked in chunks, the termination looked at between them, and
        not at samples its own earlier answer proves at least :data:`FCL_CERTIFIED_BEYOND_M` beyond the required
        clearance (``CollisionWorld.sphere_clearance_along``: the distance is 1-Lipschitz in the sphere's centre);
        there the analytic value is reported."""
        problem = self.problem
        body = problem.vehicle.body
        centers = body.sphere_centers(flown.states)  # (m, n, 3)
        m = len(flown.times)
        clear = np.full(m, np.inf)
        hit = np.zeros(m, dtype=bool)
        scene_times = t0 + flown.times
        analytic = problem.body_clearance(flown.states, scene_times)
        near = None
        if problem.scene.moving:
            # Moving obstacles posed at every fine sample's own time. FCL is asked where the analytic distance
            # is within 0.5 m (farther samples cannot be in contact; the analytic value stands for them).
            moving = problem.scene.moving_distance(centers, scene_times[:, None]) - body.radii_array
            near = np.min(moving, axis=1) < 0.5
        enough = self.required_clearance_m + FCL_CERTIFIED_BEYOND_M
        for lo in range(0, m, _CHUNK):
            if termination is not None:
                _check(termination)
            sl = slice(lo, min(lo + _CHUNK, m))
            for j, r in enumerate(body.radii):
                d, h, measured = self.world.sphere_clearance_along(centers[sl, j, :], r, enough)
                # Where FCL's bound proves `enough` it agrees the sample is clear: the analytic value is reported.
                clear[sl] = np.minimum(clear[sl], np.where(measured, d, np.inf))
                hit[sl] |= h
                if near is not None:
                    d, h = self.world.moving_sphere_clearance(centers[sl, j, :], r, scene_times[sl], near[sl])
                    clear[sl] = np.minimum(clear[sl], d)
                    hit[sl] |= h
        clear = np.where(hit, np.minimum(analytic, 0.0), np.minimum(clear, analytic))
        return clear, hit

    @staticmethod
    def _deviation(traj: Trajectory, flown: FlownTrajectory) -> tuple[float, float]:
        """How far the returned states lie from the re-flown ones at the knots: the largest position distance
        [m], and the largest yaw (on the circle), pitch [rad] or speed [m/s] difference."""
        at_knots = flown.states[flown.knot_index]
        deviation = float(np.max(np.linalg.norm(at_knots[:, :3] - traj.states[:, :3], axis=1)))
        d_yaw = np.abs((at_knots[:, 3] - traj.states[:, 3] + np.pi) % (2 * np.pi) - np.pi)
        d_rest = np.abs(at_knots[:, 4:] - traj.states[:, 4:])
        return deviation, float(max(np.max(d_yaw), np.max(d_rest)))


def _check(termination: Termination) -> None:
    if termination.should_stop():
        code = ErrorCode.CANCELLED if termination.cancelled else ErrorCode.TIMEOUT
        what = "cancelled" if termination.cancelled else "stopped at the deadline"
        raise PlanningStopped(f"verification {what}", code=code)
