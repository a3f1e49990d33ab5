"""Classic RK4: the reference integrator of the sampler, the verifier and the tests.

Controls inside a step are given at its start, middle and end (``u0, um, u1``); a zero-order hold passes the
same control three times, a linear hold passes the interpolated values. Both are integrated exactly as held.
"""

from __future__ import annotations

import math

import numpy as np

from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, IndexArray, Vehicle


def rk4_step(
    vehicle: Vehicle, x: Array, u0: Array, um: Array, u1: Array, h: float | Array, sign: int | None = None
) -> Array:
    """One RK4 step of length h [s]. x: (..., 6); controls (..., 3); returns (..., 6)."""
    h = np.asarray(h, dtype=float)[..., None] if np.ndim(h) else h
    k1 = vehicle.f(x, u0, sign)
    k2 = vehicle.f(x + 0.5 * h * k1, um, sign)
    k3 = vehicle.f(x + 0.5 * h * k2, um, sign)
    k4 = vehicle.f(x + h * k3, u1, sign)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout_constant(
    vehicle: Vehicle, x0: Array, u: Array, h: float, steps: int, sign: int | None = None
) -> Array:
    """Propagate a batch of states under constant controls (:func:`fly_steps`: RK4 steps of h [s]).

    x0: (..., 6), u: (..., 3) broadcastable, h: step [s]. Returns (steps + 1, ..., 6) including x0.
    """
    x0 = np.asarray(x0, dtype=float)
    u = np.asarray(u, dtype=float)
    batch = np.broadcast_shapes(x0.shape[:-1], u.shape[:-1])
    x = np.broadcast_to(x0, batch + (6,))
    held = np.broadcast_to(u, (steps,) + batch + (3,))
    return fly_steps(vehicle, x, held, held, held, np.full(steps, float(h)), sign)


def fine_steps(times: Array, step_s: float) -> list[int]:
    """RK4 steps per control interval of knot ``times`` (n,) [s]: each interval split evenly into steps of at
    most ``step_s`` [s], so that every step lies inside one interval (where the hold is smooth)."""
    return [max(1, math.ceil((times[k + 1] - times[k]) / step_s - 1e-9)) for k in range(len(times) - 1)]


def fly_steps(
    vehicle: Vehicle, x0: Array, u0: Array, um: Array, u1: Array, h: Array, sign: int | None = None
) -> Array:
    """:func:`rk4_step` after :func:`rk4_step` from ``x0`` (..., 6): step k of length ``h[k]`` [s] (h: (m,)) with
    the controls ``u0[k], um[k], u1[k]`` (each (m, ..., 3)) at its start, middle and end. Returns the states
    (m + 1, ..., 6): a batch of flights at once when x0 and the controls carry batch dimensions.

    Every step, in order, and not a shortcut: vectorised over the steps instead of looped, which the model's
    structure allows. ``f`` does not depend on the position, and its attitude and speed rows (psi, theta, v)
    on the controls only (``tests/core/test_integrate.py`` checks both). So the attitude and speed at every step
    start are a running sum of increments known from the controls alone; with them, every step's four stages
    are evaluated at once, and the states are the running sum of the steps' increments from ``x0``: the same
    additions in the same order as a loop (a test compares the two to 1e-12)."""
    x0 = np.asarray(x0, dtype=float)
    m = len(h)
    hc = np.asarray(h, dtype=float).reshape((m,) + (1,) * x0.ndim)

    def increments(x: Array) -> Array:
        """Every step's RK4 increment from its start states x (m, 6), as in :func:`rk4_step`."""
        k1 = vehicle.f(x, u0, sign)
        k2 = vehicle.f(x + 0.5 * hc * k1, um, sign)
        k3 = vehicle.f(x + 0.5 * hc * k2, um, sign)
        k4 = vehicle.f(x + hc * k3, u1, sign)
        return (hc / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    # Pass 1: the attitude and speed rows' increments do not depend on the state (zeros stand in for it), so
    # each distinct control needs one evaluation (k2 and k3 share um; a zero-order hold passes one array).
    shape = (m,) + x0.shape
    rows = (..., slice(3, 6))
    zeros = np.zeros(shape)
    f0 = vehicle.f(zeros, u0, sign)[rows]
    fm = f0 if um is u0 else vehicle.f(zeros, um, sign)[rows]
    f1 = f0 if u1 is u0 else vehicle.f(zeros, u1, sign)[rows]
    step = (hc / 6.0) * (f0 + 2.0 * fm + 2.0 * fm + f1)
    attitude = np.concatenate((x0[None][rows], step))
    np.cumsum(attitude, axis=0, out=attitude)
    # Pass 2: every step from its true attitude and speed (the position does not enter f).
    starts = zeros
    starts[rows] = attitude[:-1]
    states = np.concatenate((x0[None], increments(starts)))
    np.cumsum(states, axis=0, out=states)
    return states


def fly_hold(
    vehicle: Vehicle,
    traj: Trajectory,
    x0: Array,
    step_s: float,
) -> tuple[Array, Array, Array, IndexArray]:
    """Re-integrate ``traj``'s controls from ``x0`` (6,) exactly as held (zero-order or linear), with RK4 steps of
    at most ``step_s`` [s] (:func:`fine_steps`), under ``traj.sign``'s dynamics: the verifier's flight.

    Returns times (m,) [s], states (m, 6), the controls (m, 3) applied at the end of each step (the first row:
    the first knot's), and the fine index (n,) of every knot.

    The steps are :func:`fly_steps`' (vectorised over the steps)."""
    x0 = np.asarray(x0, dtype=float)
    t_knots, u_knots = traj.times, traj.controls
    n_steps = np.asarray(fine_steps(t_knots, step_s), dtype=np.intp)
    total = int(n_steps.sum()) + 1
    k = np.repeat(np.arange(len(n_steps)), n_steps)  # (m - 1,) the interval of every step
    first = np.concatenate(([0], np.cumsum(n_steps)[:-1]))
    i = np.arange(total - 1) - first[k]  # the step's place in its interval
    n = n_steps[k].astype(float)
    h = (t_knots[k + 1] - t_knots[k]) / n
    ua = u_knots[k]
    if traj.hold is ControlHold.LINEAR:
        du = u_knots[k + 1] - ua
        s0, s1 = i / n, (i + 1) / n
        u0 = ua + du * s0[:, None]
        um = ua + du * (0.5 * (s0 + s1))[:, None]
        u1 = ua + du * s1[:, None]
    else:
        u0 = um = u1 = ua
    states = fly_steps(vehicle, x0, u0, um, u1, h, traj.sign)
    times = np.empty(total)
    times[0], times[1:] = t_knots[0], t_knots[k] + (i + 1) * h
    controls = np.empty((total, 3))
    controls[0], controls[1:] = u_knots[0], u1
    return times, states, controls, np.concatenate(([0], np.cumsum(n_steps))).astype(np.intp)
