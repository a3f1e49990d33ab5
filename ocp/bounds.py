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
    r_body = vehicle.body.bounding_radius + opt.clearance_margin_m
    lo_p, hi_p = room.lo_array + r_body, room.hi_array - r_body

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
            raise InvalidRequestError("the goal pitch is outside the pitch bound", field="goal.pitch")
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
    )
