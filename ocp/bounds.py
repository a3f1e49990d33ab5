"""ProblemData: the numbers one OCP solve needs, whatever the transcription.

Variable bounds per knot (states and controls), constraint limits for pitch and speed between knots, the
parameter vector shared by the transcriptions, and the warm start sampled at the mesh's knots. Shapes: N
intervals, N + 1 knots; ``x_*``: (N + 1, 6), ``u_*``: (N + 1, 3).

Bounds are tightened slightly (``bound_backoff``, relative; the bulge of speed and pitch between knots is
bounded by the transcriptions themselves); the goal ball is shrunk by ``goal_margin_m`` and the attitude
tolerances by ``attitude_margin_rad``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinopt.core.errors import InvalidRequestError
from kinopt.core.geometry.sdf import DistanceField
from kinopt.core.problem import PlanningProblem
from kinopt.core.trajectory import Trajectory
from kinopt.core.vehicle import Array, Body
from kinopt.ocp.field import field_parameters
from kinopt.ocp.obstacles import moving_parameters, moving_shape, obstacle_parameters
from kinopt.ocp.options import OCPOptions


@dataclass(frozen=True, eq=False)
class ProblemData:
    intervals: int
    tau: Array  # (N,) mesh fractions, sum 1
    x_lo: Array
    x_hi: Array
    u_lo: Array
    u_hi: Array
    t_max: float  # [s]
    theta_max: float  # tightened pitch bound between knots [rad]
    speed_max: float  # tightened speed bound [m/s]
    parameters: Array  # see ``ocp.min_time._build`` for the layout (moving obstacles last)
    start: Array  # (6,)
    warm_duration: float
    warm_x: Array  # (N + 1, 6)
    warm_u: Array  # (N + 1, 3)
    yaw_bias: float = 0.0  # the broken motor's yaw drift in this solve's dynamics [rad/s] (0 intact)
    unfit: str = ""  # why the walls leave the body's centre no room on some axis ("" when they do)


def fitted_pitch_rad(body: Body, height_m: float, theta_max: float) -> float:
    """The largest pitch bound in [0, ``theta_max``] [rad] at which the body reaches at most half of
    ``height_m`` [m] up and down (``Body.extent_m``, non-decreasing in the bound: bisection); 0 when it does
    not fit even level."""
    lo, hi = 0.0, theta_max
    if float(body.extent_m(0.0)[2]) > 0.5 * height_m:
        return 0.0
    for _ in range(40):
        m = 0.5 * (lo + hi)
        lo, hi = (m, hi) if float(body.extent_m(m)[2]) <= 0.5 * height_m else (lo, m)
    return lo


def _body_speed(body: Body, v_max: float, umax: Array) -> float:
    """Fastest any body sphere centre can move [m/s]: the speed bound plus the turn of the farthest offset
    (angular rate at most |(omega, alpha)|)."""
    reach = float(np.max(np.linalg.norm(body.offsets_array, axis=1)))
    return v_max + reach * float(np.hypot(umax[0], umax[1]))


def problem_data(
    problem: PlanningProblem,
    opt: OCPOptions,
    sign: int,
    warm: Trajectory,
    N: int,
    mesh: Array | None,
    field: DistanceField | None = None,
) -> ProblemData:
    """The numbers of one solve; ``field``: the scene's distance field, whose error bound per body sphere is
    the parameters' tail (``ocp.field``)."""
    vehicle, goal, b = problem.vehicle, problem.goal, problem.vehicle.bounds
    tau = np.full(N, 1.0 / N) if mesh is None else np.asarray(mesh, dtype=float) / float(np.sum(mesh))
    if tau.shape != (N,) or np.any(tau <= 0):
        raise ValueError(f"mesh must hold {N} positive fractions")
    # Between knots the collocation bounds the quadratic bulge exactly (ocp.collocation); a small relative
    # back-off leaves room for the re-integration's round-off.
    v_lim = vehicle.speed_max(sign)
    vmax = v_lim * (1 - opt.bound_backoff)
    thmax = b.theta_max * (1 - opt.bound_backoff)
    umax = b.control_max
    room = problem.scene.room
    body, margin = vehicle.body, opt.clearance_margin_m
    # The room's walls bound the reference point by the body's reach along each axis at the pitch bound. A room
    # lower than the body pitched that far (an offset sphere tips up and down) is flown with a smaller pitch
    # bound, at which the body fits; an axis too narrow even then is pinned to its middle (and the solve fails).
    height = float(room.hi_array[2] - room.lo_array[2]) - 2.0 * margin
    pitch_limited = float(body.extent_m(thmax)[2]) > 0.5 * height
    if pitch_limited:
        thmax = fitted_pitch_rad(body, height, thmax)
    reach = body.extent_m(thmax) + margin
    lo_p, hi_p = room.lo_array + reach, room.hi_array - reach
    unfit = "; ".join(
        f"the body reaches {reach[i]:.3f} m along {axis} with its clearance (margin and between-knots allowance), more than half the room's "
        f"{room.hi_array[i] - room.lo_array[i]:.3f} m"
        for i, axis in enumerate("xyz")
        if lo_p[i] > hi_p[i]
    )
    mid = 0.5 * (lo_p + hi_p)
    lo_p, hi_p = np.minimum(lo_p, mid), np.maximum(hi_p, mid)

    x_lo = np.tile(np.array([*lo_p, -np.inf, -thmax, -vmax]), (N + 1, 1))
    x_hi = np.tile(np.array([*hi_p, np.inf, thmax, vmax]), (N + 1, 1))
    start = np.asarray(warm.states[0], dtype=float)
    x_lo[0] = x_hi[0] = start
    if goal.speed_max is not None:
        vf = min(goal.speed_max, vmax)
        x_lo[N, 5], x_hi[N, 5] = -vf, vf
    if goal.pitch is not None:
        half = max(goal.pitch_tolerance - opt.attitude_margin_rad, 1e-3)
        x_lo[N, 4] = max(x_lo[N, 4], goal.pitch - half)
        x_hi[N, 4] = min(x_hi[N, 4], goal.pitch + half)
        if x_lo[N, 4] > x_hi[N, 4]:
            if not pitch_limited:
                raise InvalidRequestError("the goal pitch is outside the pitch bound", field="goal.pitch")
            # Outside only the room's smaller pitch bound: the nearest pitch it allows (the verifier judges).
            x_lo[N, 4] = x_hi[N, 4] = float(np.clip(goal.pitch, -thmax, thmax))
    u_lo = np.tile(-umax, (N + 1, 1))
    u_hi = np.tile(umax, (N + 1, 1))

    goal_r = max(goal.radius - opt.goal_margin_m, 0.5 * goal.radius)
    required = vehicle.body.radii_array + opt.clearance_margin_m
    params = np.concatenate(
        [
            goal.center_array,
            [goal_r],
            required,
            [sign * vehicle.eps_psi(sign)],  # ProblemData.yaw_bias
            umax,
            [opt.control_rate_weight, opt.energy_offset_b],
            obstacle_parameters(problem.scene),
            tau,
            [goal.yaw or 0.0, math.cos(max(goal.yaw_tolerance - opt.attitude_margin_rad, 1e-3))],
            moving_parameters(
                problem.scene, moving_shape(problem.scene), _body_speed(vehicle.body, vmax, umax)
            ),
            field_parameters(field, required),
        ]
    )
    tk = warm.duration * np.concatenate([[0.0], np.cumsum(tau)])
    tk[-1] = warm.duration
    wx = warm.state_at(tk)
    wx[:, 0:3] = np.clip(wx[:, 0:3], lo_p, hi_p)
    wu = np.clip(warm.control_at(tk), -umax, umax)
    return ProblemData(
        N,
        tau,
        x_lo,
        x_hi,
        u_lo,
        u_hi,
        max(10.0 * warm.duration, 1.0),
        thmax,
        vmax,
        params,
        start,
        warm.duration,
        wx,
        wu,
        sign * vehicle.eps_psi(sign),
        unfit,
    )
