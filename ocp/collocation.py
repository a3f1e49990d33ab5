"""Hermite-Simpson collocation of one phase, as CasADi expressions shared by every OCP that needs it.

A phase has ``N`` intervals of lengths ``T * tau_k``, states ``X`` (6, N + 1) and controls ``U`` (3, N + 1)
held piecewise linear. :func:`hermite_simpson_phase` returns its defects (separated form, midpoint
eliminated), the midpoint states, the pitch/speed rows at the midpoints, the obstacle-clearance rows at the
knots after the first and at the midpoints, and the control-rate regularisation.

Moving obstacles (``moving``, with their parameters ``moving_params``) are checked at the same points, each at
its own time ``t_offset + T * (sum of tau up to it)``, with the between-points allowance of
``ocp.obstacles.moving_constraint`` for its gap to the neighbouring checked points (half an interval).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca

from kinopt.core.vehicle import Body
from kinopt.ocp.field import field_rows
from kinopt.ocp.model import body_sphere_centers, f_casadi
from kinopt.ocp.obstacles import MovingShape, clearance_constraints, moving_constraints


@dataclass
class PhaseExpr:
    defects: Any  # (6N, 1), = 0
    x_mid: Any  # (6, N)
    g_mid: Any  # (4N, 1): pitch at the midpoints +- its bulge, then speed +- its bulge (bound both like the state)
    g_obs: list[Any]  # blocks (M, 1), >= 0
    reg: Any  # scalar: sum |du / u_max|^2
    h: Any  # (1, N) interval lengths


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
) -> PhaseExpr:
    """The phase's expressions (module docstring). ``field``: the scene's distance-field function
    (``ocp.field``; None without meshes or clouds), ``field_extra`` (n_sph,) its error bound per sphere.
    ``tau_next``: the mesh fraction of the interval after the phase's last one (its last knot's gap to the
    next checked point is the longer half; None: the phase ends there), for a phase that is one interval of
    a longer one (``ocp.interval_nlp``)."""
    N = int(X.shape[1]) - 1
    h = T * tau.T
    h6 = ca.repmat(h, 6, 1)
    xk, uk, bk = ca.SX.sym("xk", 6), ca.SX.sym("uk", 3), ca.SX.sym("bk")
    f = ca.Function("f", [xk, uk, bk], [f_casadi(xk, uk, bk)])
    F = f.map(N + 1)(X, U, yaw_bias)
    Umid = 0.5 * (U[:, :-1] + U[:, 1:])
    Xmid = 0.5 * (X[:, :-1] + X[:, 1:]) + (h6 / 8) * (F[:, :-1] - F[:, 1:])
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
        centers_fn = ca.Function("centers", [xk], [ca.horzcat(*body_sphere_centers(body, xk))]).map(2 * N)
        centers = centers_fn(pts)  # (3, n_sph * 2N), sphere-major within each point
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
        for j in range(n_sph):
            cj = centers[:, j::n_sph]
            if sum(counts):
                g_obs.extend(ca.vec(row.T) for row in clearance_constraints(cj, obs, counts, required[j]))
            if field is not None:
                g_obs.append(ca.vec(field_rows(field, cj, required[j] + field_extra[j]).T))
            if n_moving:
                assert moving is not None
                rows = moving_constraints(cj, t_pts, gaps, moving_params, moving, required[j])
                g_obs.extend(ca.vec(row.T) for row in rows)
    dU = (U[:, 1:] - U[:, :-1]) / ca.repmat(umax, 1, N)
    return PhaseExpr(ca.vec(defects), Xmid, g_mid, g_obs, ca.sumsqr(dU), h)
