"""ShootingNLP: the minimum-time OCP as a stage-structured multiple-shooting NLP, for fatrop.

fatrop (shipped with CasADi) exploits the optimal-control structure with a Riccati-based linear solver, but
needs an NLP whose variables and constraints come stage by stage and whose dynamics are explicit gap-closing
constraints ``z_k+1 = Phi(z_k, r_k)``. Hermite-Simpson's implicit defects are not of that form, so this
transcription differs from ``ocp.min_time``'s while solving the same problem:

- stage state ``z_k = (x_k, u_k, T)``: the vehicle state, the control at the knot, and the final time (carried
  as a state with ``T_k+1 = T_k``, as fatrop has no global variables); stage control ``r_k``, the control's
  rate on interval k, so controls are piecewise linear exactly as the verifier integrates them;
- ``Phi``: two RK4 steps of ``h_k / 2`` with the linear control, the first one's end being the interval's
  midpoint;
- path constraints at each stage: pitch and speed at the midpoint, obstacle clearance at the knot and the
  midpoint (moving obstacles posed at each point's own time ``T * sum(tau)``, as in the collocation); the initial state as an equality on stage 0 (fatrop convention); the goal ball (and final yaw) on
  the last stage;
- objective ``T + w * sum |r_k h_k / u_max|^2`` (the same control-rate regularisation as the collocation).

Bounds, margins, parameters and warm start come from ``ocp.bounds`` like the collocation's, so both are
interchangeable behind ``MinTimeOCP``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.problem import Objective
from kinopt.core.vehicle import Array, IndexArray
from kinopt.ocp.bounds import ProblemData
from kinopt.ocp.model import body_sphere_centers, f_casadi
from kinopt.ocp.obstacles import (
    MovingShape,
    clearance_constraints,
    moving_constraints,
    obstacle_parameters_size,
)

NZ = 10  # x (6), u (3), T
NR = 3


@dataclass
class ShootingLayout:
    """Index maps of one built shooting NLP: where each stage's variables sit in w, and the constraint
    bounds template (``lbg``/``ubg``) with the indices of the per-solve pitch and speed limits."""

    n_w: int
    z_index: IndexArray  # (N + 1, 10)
    r_index: IndexArray  # (N, 3)
    lbg: Array
    ubg: Array
    theta_rows: IndexArray
    speed_rows: IndexArray


@dataclass(frozen=True)
class _Parameters:
    """The symbols of the shared parameter vector ``P`` (layout of ``ocp.bounds.problem_data``, then x0)."""

    P: Any
    goal_c: Any
    goal_r: Any
    required: Any
    yaw_bias: Any
    umax: Any
    w_rate: Any
    obs: Any
    tau: Any
    goal_yaw: Any
    mov: Any
    x0: Any


def _parameters(
    N: int, counts: tuple[int, int, int], n_sph: int, moving: MovingShape, n_params: int
) -> _Parameters:
    P = ca.SX.sym("p", n_params + 6)
    sizes = {
        "goal_c": 3,
        "goal_r": 1,
        "required": n_sph,
        "yaw_bias": 1,
        "umax": 3,
        "weights": 2,  # control-rate weight (used), energy offset b (collocation only)
        "obs": obstacle_parameters_size(counts),
        "tau": N,
        "goal_yaw": 2,
        "mov": moving.parameters_size,
    }
    parts: dict[str, Any] = {}
    o = 0
    for name, size in sizes.items():
        parts[name] = P[o] if name in ("goal_r", "yaw_bias") else P[o : o + size]
        o += size
    assert o == n_params, "parameter layout differs from ocp.bounds.problem_data"
    return _Parameters(
        P,
        parts["goal_c"],
        parts["goal_r"],
        parts["required"],
        parts["yaw_bias"],
        parts["umax"],
        parts["weights"][0],
        parts["obs"],
        parts["tau"],
        parts["goal_yaw"],
        parts["mov"],
        P[n_params : n_params + 6],
    )


def _step_function(par: _Parameters) -> Any:
    """step(z_k, r_k, h_k, P) -> (z_k+1, x_mid): two RK4 steps of h / 2 with the linear control."""
    zs = ca.SX.sym("z", NZ)
    rs = ca.SX.sym("r", NR)
    hs = ca.SX.sym("h")
    xa, ua, ba = ca.SX.sym("xa", 6), ca.SX.sym("ua", 3), ca.SX.sym("ba")
    fb = ca.Function("f", [xa, ua, ba], [f_casadi(xa, ua, ba)])

    def f(x: Any, u: Any) -> Any:
        return fb(x, u, par.yaw_bias)

    def rk4(x: Any, u0: Any, r: Any, h: Any) -> Any:
        k1 = f(x, u0)
        k2 = f(x + 0.5 * h * k1, u0 + 0.5 * h * r)
        k3 = f(x + 0.5 * h * k2, u0 + 0.5 * h * r)
        k4 = f(x + h * k3, u0 + h * r)
        return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)

    x, u, T = zs[0:6], zs[6:9], zs[9]
    x_mid = rk4(x, u, rs, hs / 2)
    x_end = rk4(x_mid, u + rs * hs / 2, rs, hs / 2)
    return ca.Function("step", [zs, rs, hs, par.P], [ca.vertcat(x_end, u + rs * hs, T), x_mid])


def _clearance_function(
    par: _Parameters, counts: tuple[int, int, int], body: Any, moving: MovingShape
) -> Any:
    """clear(x, t, half-gap, P): every body sphere's clearance rows at a point, its time and half-gap [s]."""
    xq, tq, gq = ca.SX.sym("xq", 6), ca.SX.sym("tq"), ca.SX.sym("gq")
    clear_parts = []
    for j, c in enumerate(body_sphere_centers(body, xq)):
        clear_parts.extend(clearance_constraints(c, par.obs, counts, par.required[j]))
        clear_parts.extend(moving_constraints(c, tq, gq, par.mov, moving, par.required[j]))
    clear_expr = ca.vertcat(*clear_parts) if clear_parts else ca.SX(0, 1)
    return ca.Function("clear", [xq, tq, gq, par.P], [clear_expr])


class _Constraints:
    """The constraint rows as they are added, with fatrop's equality flags."""

    def __init__(self) -> None:
        self.g: list[Any] = []
        self.lbg: list[float] = []
        self.ubg: list[float] = []
        self.eq: list[bool] = []

    def add(self, expr: Any, lo: float, hi: float, equality: bool) -> int:
        """Append rows; returns the index of the first."""
        self.g.append(expr)
        m = int(expr.shape[0])
        self.lbg.extend([lo] * m)
        self.ubg.extend([hi] * m)
        self.eq.extend([equality] * m)
        return len(self.lbg) - m


def _stage_variables(N: int) -> tuple[list[Any], list[Any], list[Any], IndexArray, IndexArray]:
    """Z_k (N + 1) and R_k (N), w in stage order (z0, r0, z1, r1, ..., zN) and their index maps."""
    z_index = np.zeros((N + 1, NZ), dtype=int)
    r_index = np.zeros((N, NR), dtype=int)
    Z = [ca.SX.sym(f"z{k}", NZ) for k in range(N + 1)]
    R = [ca.SX.sym(f"r{k}", NR) for k in range(N)]
    w: list[Any] = []
    n = 0
    for k in range(N + 1):
        w.append(Z[k])
        z_index[k] = np.arange(n, n + NZ)
        n += NZ
        if k < N:
            w.append(R[k])
            r_index[k] = np.arange(n, n + NR)
            n += NR
    return Z, R, w, z_index, r_index


def build_shooting(
    N: int,
    counts: tuple[int, int, int],
    body: Any,
    objective: Objective,
    final_yaw: bool,
    n_params: int,
    moving: MovingShape | None = None,
) -> tuple[dict[str, Any], list[bool], ShootingLayout]:
    """The NLP dict (x, p, f, g), fatrop's equality flags and the layout. ``n_params`` is the length of the
    shared parameter vector (``ocp.bounds``); x0 (6) is appended to it."""
    if objective is Objective.TIME_ENERGY:
        raise ValueError("the shooting transcription serves min_time only")
    moving = moving or MovingShape()
    n_obs = sum(counts) + moving.count
    par = _parameters(N, counts, len(body.radii), moving, n_params)
    P, tau = par.P, par.tau
    step = _step_function(par)
    clear = _clearance_function(par, counts, body, moving)
    cum = ca.vertcat(0, ca.cumsum(tau))  # (N + 1,): knot times as fractions of T
    Z, R, w, z_index, r_index = _stage_variables(N)
    rows = _Constraints()
    theta_rows: list[int] = []
    speed_rows: list[int] = []
    J: Any = 0
    for k in range(N):
        h = Z[k][9] * tau[k]
        z_next, xm = step(Z[k], R[k], h, P)
        rows.add(Z[k + 1] - z_next, 0.0, 0.0, True)
        if k == 0:
            rows.add(Z[0][0:6] - par.x0, 0.0, 0.0, True)
        # Midpoint pitch and speed +- their bulge (see ocp.collocation): du = r h over the interval.
        b_th = ca.sqrt((R[k][1] * h) ** 2 + 1e-8) * h / 8
        b_v = ca.sqrt((R[k][2] * h) ** 2 + 1e-8) * h / 8
        for expr in (xm[4] + b_th, xm[4] - b_th):
            theta_rows.append(rows.add(expr, 0.0, 0.0, False))
        for expr in (xm[5] + b_v, xm[5] - b_v):
            speed_rows.append(rows.add(expr, 0.0, 0.0, False))
        if n_obs:
            Tk = Z[k][9]
            rows.add(clear(xm, Tk * (cum[k] + 0.5 * tau[k]), 0.5 * h, P), 0.0, np.inf, False)
            if k > 0:
                gap = 0.5 * Tk * ca.fmax(tau[k - 1], tau[k])
                rows.add(clear(Z[k][0:6], Tk * cum[k], gap, P), 0.0, np.inf, False)
        J += par.w_rate * ca.sumsqr(R[k] * h / par.umax)
    # The last stage: clearance at the final knot, the goal ball (and final yaw).
    if n_obs:
        rows.add(clear(Z[N][0:6], Z[N][9], 0.5 * Z[N][9] * tau[N - 1], P), 0.0, np.inf, False)
    dg = Z[N][0:3] - par.goal_c
    rows.add(ca.dot(dg, dg) - par.goal_r**2, -np.inf, 0.0, False)
    if final_yaw:
        rows.add(ca.cos(Z[N][3] - par.goal_yaw[0]) - par.goal_yaw[1], 0.0, np.inf, False)
    J += Z[0][9]
    nlp = {"x": ca.vertcat(*w), "p": P, "f": J, "g": ca.vertcat(*rows.g)}
    n_w = int(z_index.size + r_index.size)
    layout = ShootingLayout(
        n_w,
        z_index,
        r_index,
        np.asarray(rows.lbg),
        np.asarray(rows.ubg),
        np.asarray(theta_rows),
        np.asarray(speed_rows),
    )
    return nlp, rows.eq, layout


def shooting_arrays(
    data: ProblemData, layout: ShootingLayout
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """lbx, ubx, w0, lbg, ubg and the parameter vector for one solve."""
    N = data.intervals
    lbx = np.full(layout.n_w, -np.inf)
    ubx = np.full(layout.n_w, np.inf)
    w0 = np.zeros(layout.n_w)
    zi, ri = layout.z_index, layout.r_index
    # The initial state is an equality constraint (fatrop convention): free it in the bounds.
    x_lo, x_hi = data.x_lo.copy(), data.x_hi.copy()
    x_lo[0, :], x_hi[0, :] = -np.inf, np.inf
    lbx[zi[:, 0:6]] = x_lo
    ubx[zi[:, 0:6]] = x_hi
    lbx[zi[:, 6:9]] = data.u_lo
    ubx[zi[:, 6:9]] = data.u_hi
    lbx[zi[:, 9]] = 1e-3
    ubx[zi[:, 9]] = data.t_max
    w0[zi[:, 0:6]] = data.warm_x
    w0[zi[:, 6:9]] = data.warm_u
    w0[zi[:, 9]] = data.warm_duration
    h = data.warm_duration * data.tau
    w0[ri] = (data.warm_u[1:] - data.warm_u[:-1]) / h[:, None]
    lbg, ubg = layout.lbg.copy(), layout.ubg.copy()
    lbg[layout.theta_rows], ubg[layout.theta_rows] = -data.theta_max, data.theta_max
    lbg[layout.speed_rows], ubg[layout.speed_rows] = -data.speed_max, data.speed_max
    p = np.concatenate([data.parameters, data.start])
    assert len(ri) == N
    return lbx, ubx, w0, lbg, ubg, p


def shooting_solution(w: Array, layout: ShootingLayout) -> tuple[float, Array, Array]:
    """(T, X (N + 1, 6), U (N + 1, 3)) from a solution vector."""
    z = w[layout.z_index]
    return float(z[0, 9]), z[:, 0:6], z[:, 6:9]
