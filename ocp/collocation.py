"""Hermite-Simpson collocation of one phase, as CasADi expressions shared by every OCP that needs it.

A phase has ``N`` intervals of lengths ``T * tau_k``, states ``X`` (6, N + 1) and controls ``U`` (3, N + 1)
held piecewise linear. :func:`hermite_simpson_phase` returns its defects (separated form, the midpoint
eliminated, or its position lifted as a variable of its own with three rows tying it to the interpolant), the
midpoint states, the pitch/speed rows at the midpoints, the obstacle-clearance rows at the
knots after the first and at the midpoints, and the control-rate regularisation.

Moving obstacles (``moving``, with their parameters ``moving_params``) are checked at the same points, each at
its own time ``t_offset + T * (sum of tau up to it)``, with the between-points allowance of
``ocp.obstacles.moving_constraint`` for its gap to the neighbouring checked points (half an interval).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.vehicle import Array, Body, dynamics
from kinopt.ocp.field import field_rows
from kinopt.ocp.model import body_sphere_centers, f_casadi
from kinopt.ocp.nlp_size import lifts_midpoints
from kinopt.ocp.obstacles import MovingShape, clearance_constraints, moving_constraints

MIDPOINT_ROWS = 3  # a lifted midpoint's rows (and variables): its position

__all__ = [
    "MIDPOINT_ROWS",
    "PhaseExpr",
    "hermite_midpoints",
    "hermite_simpson_phase",
    "lifted_midpoints",
    "lifts_midpoints",
    "midpoint_slack",
]


@dataclass
class PhaseExpr:
    defects: Any  # (6N, 1), = 0
    x_mid: Any  # (6, N)
    g_mid: Any  # (4N, 1): pitch at the midpoints +- its bulge, then speed +- its bulge (bound both like the state)
    g_obs: list[Any]  # blocks (M, 1), >= 0
    reg: Any  # scalar: sum |du / u_max|^2
    h: Any  # (1, N) interval lengths
    mid_defects: Any = None  # (3N, 1), = 0: the lifted midpoint positions' rows (None: not lifted)


def hermite_simpson_phase(
    X: Any,
    U: Any,
    T: Any,
    tau: Any,
    yaw_bias: Any,
    umax: Any,
    obs: Any,
    counts: tuple[int, int, int],
    body: Body,
    required: Any,
    moving: MovingShape | None = None,
    moving_params: Any = None,
    t_offset: Any = 0.0,
    field: Any = None,
    field_extra: Any = None,
    tau_next: Any = None,
    p_mid: Any = None,
) -> PhaseExpr:
    """The phase's expressions (module docstring). ``field``: the scene's distance-field function
    (``ocp.field``; None without meshes or clouds), ``field_extra`` (n_sph,) its error bound per sphere.
    ``tau_next``: the mesh fraction of the interval after the phase's last one (its last knot's gap to the
    next checked point is the longer half; None: the phase ends there), for a phase that is one interval of
    a longer one (``ocp.interval_nlp``). ``p_mid`` (3, N): the midpoint positions as variables of their own
    (``mid_defects`` ties them to the Hermite interpolant), so that the clearance rows at the midpoints depend
    on those three variables instead of both knots' states and the duration; None: eliminated."""
    N = int(X.shape[1]) - 1
    h = T * tau.T
    h6 = ca.repmat(h, 6, 1)
    xk, uk, bk = ca.SX.sym("xk", 6), ca.SX.sym("uk", 3), ca.SX.sym("bk")
    f = ca.Function("f", [xk, uk, bk], [f_casadi(xk, uk, bk)])
    F = f.map(N + 1)(X, U, yaw_bias)
    Umid = 0.5 * (U[:, :-1] + U[:, 1:])
    Xmid = 0.5 * (X[:, :-1] + X[:, 1:]) + (h6 / 8) * (F[:, :-1] - F[:, 1:])
    mid_defects = None
    if p_mid is not None:  # the dynamics do not depend on the position: Fmid is the same either way
        mid_defects = ca.vec(p_mid - Xmid[:MIDPOINT_ROWS, :])
        Xmid = ca.vertcat(p_mid, Xmid[MIDPOINT_ROWS:, :])
    Fmid = f.map(N)(Xmid, Umid, yaw_bias)
    defects = X[:, 1:] - X[:, :-1] - (h6 / 6) * (F[:, :-1] + 4 * Fmid + F[:, 1:])
    # With linear controls, pitch and speed are quadratic on each interval; their extreme value lies within
    # |du| h / 8 of the midpoint value (du the rate's change over the interval). Bounding midpoint +- that
    # bulge (smoothed |du|) keeps the whole interval within the bound, at no cost where the rate is constant.
    bulge_th = ca.sqrt((U[1, 1:] - U[1, :-1]) ** 2 + 1e-8) * h / 8
    bulge_v = ca.sqrt((U[2, 1:] - U[2, :-1]) ** 2 + 1e-8) * h / 8
    g_mid = ca.vertcat(
        ca.vec(Xmid[4, :] + bulge_th),
        ca.vec(Xmid[4, :] - bulge_th),
        ca.vec(Xmid[5, :] + bulge_v),
        ca.vec(Xmid[5, :] - bulge_v),
    )
    g_obs: list[Any] = []
    n_moving = moving.count if moving is not None else 0
    if sum(counts) or n_moving or field is not None:
        pts = ca.horzcat(X[:, 1:], Xmid)  # (6, 2N)
        n_sph = len(body.radii)
        centers_fn = ca.Function("centers", [xk], [ca.horzcat(*body_sphere_centers(body, xk))])
        centers = centers_fn.map(2 * N)(pts)  # (3, n_sph * 2N), sphere-major within each point
        if n_moving:
            assert moving is not None
            # Each point's own time, and its gap to the neighbouring checked points (half an interval; a knot
            # between two intervals takes the longer half).
            cum = ca.cumsum(tau)  # (N,): end of each interval as a fraction of T
            t_pts = t_offset + T * ca.horzcat(cum.T, (cum - 0.5 * tau).T)
            half = 0.5 * h
            last = half[:, -1] if tau_next is None else ca.fmax(half[:, -1], 0.5 * T * tau_next)
            knot_gap = ca.horzcat(ca.fmax(half[:, :-1], half[:, 1:]), last) if N > 1 else last
            gaps = ca.horzcat(knot_gap, half)
            knot_centers = centers_fn.map(N)(X[:, :-1])  # at each interval's first knot
            mid_slack = midpoint_slack(X, U, h, umax, yaw_bias, body)  # (n_sph, N)
        for j in range(n_sph):
            cj = centers[:, j::n_sph]
            if sum(counts):
                g_obs.extend(ca.vec(row.T) for row in clearance_constraints(cj, obs, counts, required[j]))
            if field is not None:
                g_obs.append(ca.vec(field_rows(field, cj, required[j] + field_extra[j]).T))
            if n_moving:
                assert moving is not None
                # At the midpoints, the chord's midpoint of the sphere centre at the two knots with the
                # interpolation error bound added to the clearance (midpoint_slack): cheap rows in the knots,
                # where the collocation midpoint would bring both knots' dynamics into every moving row.
                mids = 0.5 * (knot_centers[:, j::n_sph] + cj[:, :N])
                req = ca.horzcat(ca.repmat(required[j], 1, N), required[j] + mid_slack[j, :])
                rows = moving_constraints(
                    ca.horzcat(cj[:, :N], mids), t_pts, gaps, moving_params, moving, req
                )
                g_obs.extend(ca.vec(row.T) for row in rows)
    dU = (U[:, 1:] - U[:, :-1]) / ca.repmat(umax, 1, N)
    return PhaseExpr(ca.vec(defects), Xmid, g_mid, g_obs, ca.sumsqr(dU), h, mid_defects)


def midpoint_slack(X: Any, U: Any, h: Any, umax: Any, yaw_bias: Any, body: Body) -> Any:
    """(n_sph, N): a bound on how far each body sphere's centre at an interval's midpoint time lies from the
    midpoint of its two knot positions [m].

    Linear interpolation misses a C2 curve by at most h^2 / 8 max|c''| at the midpoint. The centre c = p + R o:
    |p''| <= |v'| + |v| w <= a_max + v_hi w, with w = sqrt((omega_max + |yaw bias|)^2 + theta_rate_max^2) the
    attitude rate and v_hi = (|v_k| + |v_k+1|) / 2 + a_max h / 2 the fastest speed on the interval (|v'| <=
    a_max from either end); |(R o)''| <= |o| (w^2 + |w'|), the rates linear in time on the interval, so |w'| is
    the change of the yaw and pitch rates over h."""
    a_max = umax[2]
    w = ca.sqrt((umax[0] + ca.fabs(yaw_bias)) ** 2 + umax[1] ** 2)
    speed = ca.sqrt(X[5, :] ** 2 + 1e-12)
    v_hi = 0.5 * (speed[:, :-1] + speed[:, 1:]) + 0.5 * a_max * h
    p_slack = h * h / 8 * (a_max + v_hi * w)
    d_rate = ca.sqrt((U[0, 1:] - U[0, :-1]) ** 2 + (U[1, 1:] - U[1, :-1]) ** 2 + 1e-12)
    rows = []
    for o in np.asarray(body.offsets, dtype=float):
        r = float(np.linalg.norm(o))
        rows.append(p_slack + r * (h * h / 8 * w * w + h / 8 * d_rate) if r > 0 else p_slack)
    return ca.vertcat(*rows)


def hermite_midpoints(X: Array, U: Array, h: Array, yaw_bias: float) -> Array:
    """(N, 6): the Hermite-Simpson midpoint states of knots ``X`` (N + 1, 6) and controls ``U`` (N + 1, 3)
    over intervals of lengths ``h`` (N,) [s], the lifted midpoints' warm start (their rows then hold)."""
    F = dynamics(X, U, 1.0, yaw_bias)
    return np.asarray(0.5 * (X[:-1] + X[1:]) + (h[:, None] / 8) * (F[:-1] - F[1:]), dtype=float)


def lifted_midpoints(
    x_lo: Array, x_hi: Array, X: Array, U: Array, h: Array, yaw_bias: float
) -> tuple[Array, Array, Array]:
    """One phase's lifted midpoint positions, flat (3N,) as in ``vec(P_mid)``: their bounds, the looser of
    their two knots' position bounds ``x_lo``, ``x_hi`` (N + 1, 6) (a fixed start is no bound on the first),
    and their warm start on the Hermite interpolant of knots ``X`` (N + 1, 6), controls ``U`` (N + 1, 3) and
    interval lengths ``h`` (N,) [s] (their rows hold there)."""
    k = MIDPOINT_ROWS
    lo = np.minimum(x_lo[:-1, :k], x_lo[1:, :k]).reshape(-1)
    hi = np.maximum(x_hi[:-1, :k], x_hi[1:, :k]).reshape(-1)
    return lo, hi, hermite_midpoints(X, U, h, yaw_bias)[:, :k].reshape(-1)
