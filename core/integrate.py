"""Classic RK4: the reference integrator of the sampler, the verifier and the tests.

Controls inside a step are given at its start, middle and end (``u0, um, u1``); a zero-order hold passes the
same control three times, a linear hold passes the interpolated values. Both are integrated exactly as held.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, IndexArray, Vehicle, derivative_terms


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


def rk4_step_scalar(
    vehicle: Vehicle,
    x: Sequence[float],
    u0: Sequence[float],
    um: Sequence[float],
    u1: Sequence[float],
    h: float,
    sign: int | None = None,
) -> tuple[float, ...]:
    """:func:`rk4_step` for one state on Python floats (the same ``derivative_terms``, with ``math``): about
    five times faster than NumPy on 6-vectors, for the verifier's long sequential re-flights."""
    s = vehicle._sign(sign)
    eps = vehicle.eps_psi(s)

    def f(y: Sequence[float], u: Sequence[float]) -> tuple[float, ...]:
        return derivative_terms(y, u, float(s), eps, math.cos, math.sin)

    k1 = f(x, u0)
    k2 = f([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], um)
    k3 = f([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], um)
    k4 = f([a + h * b for a, b in zip(x, k3, strict=True)], u1)
    return tuple(
        a + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
    )


def rollout_constant(
    vehicle: Vehicle, x0: Array, u: Array, h: float, steps: int, sign: int | None = None
) -> Array:
    """Propagate a batch of states under constant controls.

    x0: (..., 6), u: (..., 3) broadcastable, h: step [s]. Returns (steps + 1, ..., 6) including x0.
    """
    x = np.broadcast_to(
        np.asarray(x0, dtype=float), np.broadcast_shapes(np.shape(x0), np.shape(u)[:-1] + (6,))
    )
    out = np.empty((steps + 1,) + x.shape)
    out[0] = x
    for i in range(steps):
        x = rk4_step(vehicle, x, u, u, u, h, sign)
        out[i + 1] = x
    return out


def fine_steps(times: Array, step_s: float) -> list[int]:
    """RK4 steps per control interval of knot ``times`` (n,) [s]: each interval split evenly into steps of at
    most ``step_s`` [s], so that every step lies inside one interval (where the hold is smooth)."""
    return [max(1, math.ceil((times[k + 1] - times[k]) / step_s - 1e-9)) for k in range(len(times) - 1)]


def fly_hold(
    vehicle: Vehicle,
    traj: Trajectory,
    x0: Array,
    step_s: float,
    tick: Callable[[int], None] | None = None,
) -> tuple[Array, Array, Array, IndexArray]:
    """Re-integrate ``traj``'s controls from ``x0`` (6,) exactly as held (zero-order or linear), with RK4 steps of
    at most ``step_s`` [s] (:func:`fine_steps`), under ``traj.sign``'s dynamics: the verifier's flight.

    Returns times (m,) [s], states (m, 6), the controls (m, 3) applied at the end of each step (the first row:
    the first knot's), and the fine index (n,) of every knot. ``tick(m)`` is called after every step (the
    verifier looks at its termination there)."""
    x = tuple(float(v) for v in x0)
    t_knots, u_knots = traj.times, traj.controls
    n_steps = fine_steps(t_knots, step_s)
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
            if tick is not None:
                tick(m)
        knots.append(m - 1)
    return times, states, controls, np.asarray(knots)
