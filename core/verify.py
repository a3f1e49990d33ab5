"""Verifier: re-fly the returned controls and check everything, independently of how they were planned.

The controls are re-integrated from the start state with classic RK4 at a fine step (<= 10 ms, each control
interval split evenly so every step lies inside one interval), exactly as held (zero-order or linear). On every
fine sample: pitch and speed bounds, control bounds, clearance of every body sphere against every obstacle and
wall through FCL, and against every moving obstacle posed at that sample's time (analytic and FCL); at the end:
the goal region. The states the planner returned are compared with the re-flown
ones, so a trajectory whose states do not follow from its controls is caught too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinopt.core.certificate import Certificate
from kinopt.core.geometry.collision import CollisionWorld
from kinopt.core.integrate import rk4_step_scalar
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array


@dataclass(frozen=True)
class FlownTrajectory:
    """The re-integration: times (m,) [s], states (m, 6), controls (m, 3) as applied, knot_index (n,)."""

    times: Array
    states: Array
    controls: Array
    knot_index: Array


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
    ) -> None:
        if not (0 < step_s <= 0.01):
            raise ValueError("the verification step must be in (0, 0.01] s")
        self.problem = problem
        self.step_s = step_s
        self.bound_tol = bound_tol
        self.goal_tol = goal_tol
        self.deviation_tol_m = deviation_tol_m
        self.world = world if world is not None else CollisionWorld(problem.scene)

    def fly(self, traj: Trajectory, start: Array | None = None) -> FlownTrajectory:
        """Re-integrate traj's controls from ``start`` (default: the problem's start) at <= step_s."""
        vehicle = self.problem.vehicle
        x0 = np.asarray(self.problem.start if start is None else start, dtype=float)
        x = tuple(float(v) for v in x0)
        t_knots, u_knots = traj.times, traj.controls
        n_steps = [
            max(1, math.ceil((t_knots[k + 1] - t_knots[k]) / self.step_s - 1e-9))
            for k in range(len(t_knots) - 1)
        ]
        total = sum(n_steps) + 1
        times = np.empty(total)
        states = np.empty((total, 6))
        controls = np.empty((total, 3))
        knots = [0]
        times[0], states[0], controls[0] = t_knots[0], x0, u_knots[0]
        linear = traj.hold is ControlHold.LINEAR
        m = 1
        for k, n in enumerate(n_steps):
            dt = t_knots[k + 1] - t_knots[k]
            h = dt / n
            ua, ub = u_knots[k], (u_knots[k + 1] if linear else u_knots[k])
            for i in range(n):
                if linear:
                    s0, s1 = i / n, (i + 1) / n
                    u0 = ua + (ub - ua) * s0
                    um = ua + (ub - ua) * (0.5 * (s0 + s1))
                    u1 = ua + (ub - ua) * s1
                    x = rk4_step_scalar(vehicle, x, u0.tolist(), um.tolist(), u1.tolist(), h, traj.sign)
                    controls[m] = u1
                else:
                    uz = ua.tolist()
                    x = rk4_step_scalar(vehicle, x, uz, uz, uz, h, traj.sign)
                    controls[m] = ua
                times[m] = t_knots[k] + (i + 1) * h
                states[m] = x
                m += 1
            knots.append(m - 1)
        return FlownTrajectory(times, states, controls, np.asarray(knots))

    def hover_clear(self, state: Array, t_from: float, t_to: float) -> bool:
        """Whether the body held still in ``state`` (6,) (v = 0: the position is fixed) is clear of everything
        at every step from scene time t_from to t_to [s] (at least at t_from): the static scene and the walls
        once (FCL and analytic), the moving obstacles at every step (analytic, and FCL within 0.5 m)."""
        n = max(1, math.ceil(max(t_to - t_from, 0.0) / self.step_s - 1e-9) + 1)
        times = t_from + self.step_s * np.arange(n, dtype=float)
        x = np.asarray(state, dtype=float)
        body = self.problem.vehicle.body
        centers = body.sphere_centers(x)  # (s, 3)
        for j, r in enumerate(body.radii):
            d, hit = self.world.sphere_clearance(centers[j : j + 1], r)
            if hit[0] or d[0] < 0.0:
                return False
        states = np.broadcast_to(x, (n, 6))
        if np.any(self.problem.body_clearance(states, times) < 0.0):
            return False
        if self.problem.scene.moving:
            pts = np.broadcast_to(centers, (n,) + centers.shape)
            near = (
                np.min(self.problem.scene.moving_distance(pts, times[:, None]) - body.radii_array, axis=1)
                < 0.5
            )
            for j, r in enumerate(body.radii):
                d, hit = self.world.moving_sphere_clearance(pts[:, j, :], r, times, near)
                if hit.any() or np.any(d < 0.0):
                    return False
        return True

    def verify(
        self,
        traj: Trajectory,
        start: Array | None = None,
        goal: GoalRegion | None = None,
        t0: float = 0.0,
        require_goal: bool = True,
    ) -> Certificate:
        """Re-fly and check traj; ``start``/``goal`` override the problem's (for contingency branches); ``t0``
        is the scene time [s] at which traj begins (moving obstacles are checked at t0 + its times);
        ``require_goal=False`` checks everything but the goal (escape trajectories)."""
        return self.check(traj, start, goal, t0, require_goal)[0]

    def check(
        self,
        traj: Trajectory,
        start: Array | None = None,
        goal: GoalRegion | None = None,
        t0: float = 0.0,
        require_goal: bool = True,
    ) -> tuple[Certificate, FlownTrajectory]:
        """Like :meth:`verify`, also returning the re-flown trajectory."""
        problem, vehicle = self.problem, self.problem.vehicle
        goal = problem.goal if goal is None else goal
        start_arr = problem.start_array if start is None else np.asarray(start, dtype=float)
        flown = self.fly(traj, start_arr)
        sign = traj.sign

        state_viol = float(
            max(
                np.max(vehicle.state_violation(flown.states, sign)),
                np.max(vehicle.state_violation(traj.states, sign)),
            )
        )
        control_viol = float(np.max(vehicle.control_violation(traj.controls)))
        max_viol = max(state_viol, control_viol)

        clear, hit = self._clearance(flown, t0)
        i_min = int(np.argmin(clear))
        min_clear = float(clear[i_min])
        collision_free = not bool(hit.any()) and min_clear >= 0.0

        bad = hit | (clear < 0.0) | (vehicle.state_violation(flown.states, sign) > self.bound_tol)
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
        if max_viol > self.bound_tol:
            reasons.append(f"bound violated by {max_viol:.3g}")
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
        )
        return cert, flown

    def _clearance(self, flown: FlownTrajectory, t0: float) -> tuple[Array, NDArray[np.bool_]]:
        """Clearance (m,) [m] and contact flags (m,) of the body on every fine sample, ``t0`` the scene time [s]
        of the first. Two independent answers must agree that the body is clear: FCL (collide + distance)
        and the analytic signed distances. The clearance reported is the more pessimistic of the two (at
        most 0 where FCL reports contact)."""
        problem = self.problem
        body = problem.vehicle.body
        centers = body.sphere_centers(flown.states)  # (m, n, 3)
        clear = np.full(len(flown.times), np.inf)
        hit = np.zeros(len(flown.times), dtype=bool)
        for j, r in enumerate(body.radii):
            d, h = self.world.sphere_clearance(centers[:, j, :], r)
            clear = np.minimum(clear, d)
            hit |= h
        scene_times = t0 + flown.times
        analytic = problem.body_clearance(flown.states, scene_times)
        if problem.scene.moving:
            # Moving obstacles posed at every fine sample's own time. FCL is asked where the analytic distance
            # is within 0.5 m (farther samples cannot be in contact; the analytic value stands for them).
            moving = problem.scene.moving_distance(centers, scene_times[:, None]) - body.radii_array
            near = np.min(moving, axis=1) < 0.5
            for j, r in enumerate(body.radii):
                d, h = self.world.moving_sphere_clearance(centers[:, j, :], r, scene_times, near)
                clear = np.minimum(clear, d)
                hit |= h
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
