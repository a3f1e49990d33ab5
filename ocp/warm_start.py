"""Warm starts for the OCP that do not come from the sampler.

:func:`guide_warm_start` turns the lower bound's taut free path (``core.geometry.grid``) into a trajectory: the path
flown at the fastest speed profile the speed and acceleration bounds allow (accelerate, cruise, brake to the
goal's final-speed bound), heading and pitch along the path tangent (or flown backwards, heading against it,
when a start at rest faces away from the path: :func:`flight_direction`), controls by finite differences,
clipped to their bounds. It is not dynamically feasible at the corners; IPOPT makes it so. Because the path is the
shortest on the grid, the OCP started from it lands in the homotopy class of the global optimum far more often
than one started from a wandering sampler seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from kinopt.core.frames import wrap_angle
from kinopt.core.geometry.grid import min_time_1d, path_length
from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array
from kinopt.ocp.path_timing import time_path


def _speed_profile(length: float, v0: float, vf: float | None, vmax: float, amax: float, t: Array) -> Array:
    """Arc length s(t) [m] of the fastest 1-D profile over ``length`` (accelerate, cruise, brake)."""
    total = min_time_1d(length, v0, vf, vmax, amax)
    v_end = vmax if vf is None else vf
    # Numerically integrate the bang-cruise-bang speed: v(t) = min(v0 + a t, vmax, v_end + a (T - t)).
    v = np.minimum(np.minimum(v0 + amax * t, vmax), v_end + amax * (total - t) if vf is not None else np.inf)
    v = np.maximum(v, 0.0)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    return np.minimum(s * (length / max(s[-1], 1e-12)), length)


def _path_points(problem: PlanningProblem, path: Array) -> tuple[Array, float]:
    """The path's vertices (k, 3) from the start position, repeated vertices dropped, and the length [m] to fly
    along it: to just inside the goal ball rather than to its centre (where the path ends)."""
    pts = np.asarray(path, dtype=float).copy()
    pts[0] = problem.start_array[:3]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    pts = pts[np.concatenate([[True], seg > 1e-9])]
    length = path_length(pts)
    return pts, max(length - max(problem.goal.radius - 0.02, 0.0), 0.5 * length)


def guide_warm_start(problem: PlanningProblem, path: Array, step_s: float = 0.05) -> Trajectory:
    """A trajectory (linear hold) along ``path`` (k, 3) [m] from the problem's start state."""
    b = problem.vehicle.bounds
    start = problem.start_array
    pts, length = _path_points(problem, path)
    vf = problem.goal.speed_max
    total = min_time_1d(length, float(abs(start[5])), vf, b.speed_max, b.accel_max)
    if length <= 1e-6:
        # The start is at the goal's centre: no path to follow, only the speed, yaw and pitch to bring within
        # the goal's bounds (which is why it is planned at all).
        return _in_place(problem, max(total, _attitude_time(problem), 4 * step_s), step_s)
    n = max(int(np.ceil(total / step_s)), 4)
    t = np.linspace(0.0, total, n + 1)
    s = _speed_profile(length, float(abs(start[5])), vf, b.speed_max, b.accel_max, t)
    return _along(problem, pts, t, s, np.gradient(s, t))


def timed_guide_warm_start(
    problem: PlanningProblem,
    path: Array,
    radius_m: float,
    step_s: float = 0.05,
    settled_path: bool = False,
    termination: Termination | None = None,
) -> Trajectory | None:
    """The guide along ``path`` (k, 3) [m] at the fastest timing that keeps a body sphere of ``radius_m`` [m]
    off the problem's moving obstacles (``ocp.path_timing``: it waits where it must), or None when the path
    stays blocked (or ``termination`` stops the search). ``settled_path``: the path keeps off the obstacles that
    stop for good (``Scene.settled``)."""
    b = problem.vehicle.bounds
    pts, length = _path_points(problem, path)
    if length <= 1e-6:
        return None
    timing = time_path(
        pts,
        length,
        problem.scene.moving,
        radius_m,
        float(abs(problem.start_array[5])),
        problem.goal.speed_max,
        b.speed_max,
        b.accel_max,
        settled_path,
        termination,
    )
    if timing is None:
        return None
    t, s, v = timing.sample(step_s)
    return _along(problem, pts, t, s, v)


def _heading(d: Array) -> float | None:
    """The horizontal heading [rad] of the direction ``d`` (3,), or None when it is (nearly) vertical."""
    return None if math.hypot(d[0], d[1]) < 1e-6 else math.atan2(d[1], d[0])


def flight_direction(problem: PlanningProblem, pts: Array) -> float:
    """+1 to fly the path ``pts`` (k, 3) [m] forwards, -1 backwards. The model is symmetric under ``(psi, theta,
    v) -> (psi + pi, -theta, -v)``: a path flown backwards takes the same time, and from rest facing away from
    the path the turn onto it is the smaller one (a U around the start, open behind it: 39 degrees instead of 141,
    1.3 s of yaw rate instead of 4.7 s). With a goal yaw the turn off the path at its end counts too (the
    direction with the smaller sum of both turns). A moving start keeps its direction (reversing means stopping
    first)."""
    start = problem.start_array
    if abs(start[5]) > 1e-6:
        return float(np.sign(start[5]))
    if len(pts) < 2:
        return 1.0
    first = _heading(pts[1] - pts[0])  # repeated vertices are dropped: a direction of motion
    if first is None:
        return 1.0
    last = _heading(pts[-1] - pts[-2])
    goal_yaw = problem.goal.yaw

    def turns(offset: float) -> float:
        end = 0.0 if goal_yaw is None or last is None else abs(float(wrap_angle(goal_yaw - (last + offset))))
        return abs(float(wrap_angle(first + offset - start[3]))) + end

    return -1.0 if turns(math.pi) < turns(0.0) else 1.0


def _along(problem: PlanningProblem, pts: Array, t: Array, s: Array, v: Array) -> Trajectory:
    """The trajectory at arc lengths ``s`` (n,) [m] of the polyline ``pts`` at times ``t`` (n,) [s], speed
    ``v`` (n,) [m/s]: flown in :func:`flight_direction` (backwards: heading opposite the motion, pitch and speed
    negated), heading and pitch along the motion (held through a stop), controls by finite differences,
    clipped to their bounds."""
    b = problem.vehicle.bounds
    start = problem.start_array
    direction = flight_direction(problem, pts)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    pos = np.stack([np.interp(s, cum, pts[:, j]) for j in range(3)], axis=-1)
    d = np.gradient(pos, t, axis=0)
    horiz = np.hypot(d[:, 0], d[:, 1])
    moving = np.linalg.norm(d, axis=1) > 1e-6
    # While stopped the heading and pitch of the last motion are held (the first motion's before it).
    idx = np.where(moving, np.arange(len(t)), 0)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(moving)) if moving.any() else 0
    idx = np.where(np.cumsum(moving) == 0, first, idx)
    d, horiz = d[idx], horiz[idx]
    psi = np.unwrap(np.arctan2(d[:, 1], d[:, 0])) + (math.pi if direction < 0 else 0.0)
    theta = direction * np.clip(np.arctan2(d[:, 2], np.maximum(horiz, 1e-9)), -b.theta_max, b.theta_max)
    v = direction * np.clip(v, 0.0, b.speed_max)
    # Begin exactly at the start state; turn the path's first heading to the nearest equivalent of the start yaw.
    psi += 2 * np.pi * np.round((start[3] - psi[0]) / (2 * np.pi))
    psi[0], theta[0], v[0] = start[3], start[4], start[5]
    states = np.column_stack([pos, psi, theta, v])
    states[0, :3] = start[:3]
    umax = b.control_max
    controls = np.column_stack([np.gradient(psi, t), np.gradient(theta, t), np.gradient(v, t)])
    controls = np.clip(controls, -umax, umax)
    return Trajectory(t, states, controls, ControlHold.LINEAR)


def _attitude_time(problem: PlanningProblem) -> float:
    """Least time [s] to turn the start's yaw and pitch into the goal's tolerances at the rate bounds."""
    b, g, x = problem.vehicle.bounds, problem.goal, problem.start_array
    t = 0.0
    if g.yaw is not None:
        off = abs((x[3] - g.yaw + np.pi) % (2 * np.pi) - np.pi)
        t = max(t, (off - g.yaw_tolerance) / b.omega_max)
    if g.pitch is not None:
        t = max(t, (abs(x[4] - g.pitch) - g.pitch_tolerance) / b.alpha_max)
    return max(t, 0.0)


def _in_place(problem: PlanningProblem, total: float, step_s: float) -> Trajectory:
    """A warm start that stays at the start position for ``total`` [s] while yaw, pitch and speed go linearly to
    the goal's targets (its yaw and pitch, the speed bound; the start's own where the goal has none)."""
    g, x = problem.goal, problem.start_array
    n = max(int(np.ceil(total / step_s)), 4)
    t = np.linspace(0.0, total, n + 1)
    psi_end = x[3] if g.yaw is None else x[3] + (g.yaw - x[3] + np.pi) % (2 * np.pi) - np.pi
    theta_end = x[4] if g.pitch is None else g.pitch
    v_end = x[5] if g.speed_max is None else float(np.clip(x[5], -g.speed_max, g.speed_max))
    frac = t / total
    states = np.tile(x, (n + 1, 1))
    states[:, 3] = x[3] + (psi_end - x[3]) * frac
    states[:, 4] = x[4] + (theta_end - x[4]) * frac
    states[:, 5] = x[5] + (v_end - x[5]) * frac
    rates = np.array([psi_end - x[3], theta_end - x[4], v_end - x[5]]) / total
    umax = problem.vehicle.bounds.control_max
    controls = np.tile(np.clip(rates, -umax, umax), (n + 1, 1))
    return Trajectory(t, states, controls, ControlHold.LINEAR)


def retimed(traj: Trajectory, cap: Callable[[Array, Array], Array], step_s: float = 0.02) -> Trajectory:
    """``traj`` along its own path no faster than ``cap(t, s)`` [m/s], given its own times ``t`` (n,) [s] and
    arc lengths ``s`` (n,) [m]: a time-scaling. Positions, heading and pitch are kept along the path and the
    speed becomes ``min(|v|, cap)``; the turn and pitch rates scale with the speed (their rates per metre are
    kept) and the acceleration follows the new speed. Where ``traj`` is dynamically consistent and the cap is
    positive, so is the result (a start faster than the cap starts at the cap instead); a cap whose slope in s
    is at most ``a / cap`` keeps the acceleration within ``a``."""
    n = max(int(np.ceil(traj.duration / step_s)), 4)
    t = np.linspace(traj.times[0], traj.times[-1], n + 1)
    x, u = traj.state_at(t), traj.control_at(t)
    v = np.abs(x[:, 5])
    ds = 0.5 * (v[1:] + v[:-1]) * np.diff(t)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    v_new = np.minimum(v, np.maximum(cap(t, s), 0.0))
    ratio = np.where(v > 1e-9, v_new / np.maximum(v, 1e-9), 1.0)
    mean_new = 0.5 * (v_new[1:] + v_new[:-1])
    # Stationary stretches (no arc to fly) keep their own duration.
    dtau = np.where(mean_new > 1e-9, ds / np.maximum(mean_new, 1e-9), np.diff(t))
    tau = traj.times[0] + np.concatenate([[0.0], np.cumsum(dtau)])
    states = x.copy()
    states[:, 5] = np.sign(x[:, 5]) * v_new
    controls = u.copy()
    controls[:, :2] *= ratio[:, None]
    controls[:, 2] = np.gradient(states[:, 5], tau)
    return Trajectory(tau, states, controls, ControlHold.LINEAR, sign=traj.sign)
