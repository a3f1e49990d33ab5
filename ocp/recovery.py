"""RecoveryOCP: the broken-motor minimum-time plan from a measured state after a rope strike.

The strike may come at any speed. A drone faster than the broken bound ``kappa v_max`` cannot shed the excess at
once: its speed bound starts at the measured speed and comes down at the full deceleration
(``Vehicle.speed_limit``), and since ``v' = a`` with ``|a| <= accel_max`` the only feasible speed profile above
``kappa v_max`` is full braking. So the NLP has two phases (Hermite-Simpson each, ``ocp.collocation``):

- phase D, braking: fixed duration ``t_d = (|v0| - kappa v_max) / accel_max`` with ``a = -sign(v0) accel_max``
  at every knot (a bound, not a constraint row); yaw and pitch rates free, so the drone steers while it
  sheds speed. From at or below the broken bound, phase D lasts ``MIN_FREE_S`` with every control free and the
  speed bounded by ``kappa v_max``;
- phase R, recovery: free duration, ``|v| <= kappa v_max``, to the goal ball.

Both phases fly the broken dynamics (yaw drift ``s eps_psi``), keep clear of every obstacle and moving obstacle
(posed on the strike's clock), and keep to the goal's side of the rope plane (every knot and midpoint on it, or
no further back than a measured state just behind the plane: ``PlanningProblem.behind_plane_m``; a drone knocked
back across it is not posed here, ``planning.recovery`` escapes), with an allowance for
the path's sag between the checked points. The result is verified as one broken-motor trajectory from the
measured state: the speed rule, the plane, clearance and goal (``core.verify``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.geometry.sdf import DistanceField
from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, Body
from kinopt.core.verify import gap_allowance_m
from kinopt.ocp.bounds import _body_speed, problem_data
from kinopt.ocp.cache import cached_nlp
from kinopt.ocp.collocation import hermite_simpson_phase, lifted_midpoints, lifts_midpoints
from kinopt.ocp.field import field_parameters, field_symbols, scene_field
from kinopt.ocp.min_time import IterationCallback, ipopt_solver
from kinopt.ocp.nlp_size import NLPShape
from kinopt.ocp.obstacles import (
    MovingShape,
    moving_parameters,
    moving_shape,
    obstacle_counts,
    obstacle_parameters,
    obstacle_parameters_size,
)
from kinopt.ocp.options import OCPOptions

log = logging.getLogger(__name__)

BRAKE_INTERVALS = 5  # phase D: short (at most v_max / accel_max = 2 s by default) and smooth
MIN_FREE_S = 0.2  # phase D's length from at or below the broken bound [s] (then an ordinary first piece)


@dataclass(frozen=True)
class _Key:
    nd: int
    nr: int
    counts: tuple[int, int, int]
    body: Body
    max_iter: int
    tol: float
    moving: MovingShape = MovingShape()
    field: str = ""  # digest of the meshes' and clouds' distance field (ocp.field), "" without

    @property
    def lifted(self) -> bool:
        """Whether the NLP lifts its midpoint positions (``ocp.collocation.lifts_midpoints``)."""
        return lifts_midpoints(self.counts, bool(self.field))


@dataclass
class _Built:
    solver: Any
    n_w: int
    lbg: Array
    ubg: Array
    speed_d: np.ndarray  # rows of phase D's midpoint speed (limits per solve)
    speed_r: np.ndarray
    theta: np.ndarray
    build_time_s: float
    lock: threading.Lock
    callback: IterationCallback


@dataclass(frozen=True)
class RecoveryResult:
    """The re-solve: ``trajectory`` from the measured state (times from 0 at the strike, broken sign, linear
    hold), phase D's length ``brake_s`` [s] (0 when the strike came at or below the broken bound), the solver's
    own status and whether it converged (``success``), iterations, solve and build time [s]."""

    trajectory: Trajectory
    brake_s: float
    success: bool
    solver_status: str
    iterations: int
    solve_time_s: float
    build_time_s: float


def brake_time_s(problem: PlanningProblem, speed: float) -> float:
    """How long [s] a broken drone at ``speed`` [m/s] brakes at full deceleration to the broken bound."""
    vehicle = problem.vehicle
    excess = min(abs(speed), vehicle.bounds.speed_max) - vehicle.speed_max(1)
    return max(excess, 0.0) / vehicle.bounds.accel_max


def _side(plane_a: Any, plane_n: Any, points: Any) -> Any:
    """(6, M) -> (M, 1): signed distance of the points to the vertical plane (x-y) through a with normal n."""
    return ca.vec(ca.mtimes(plane_n.T, points[0:2, :] - ca.repmat(plane_a, 1, int(points.shape[1]))).T)


def _build(key: _Key) -> _Built:
    """Transcribe the two-phase NLP of one shape (module docstring); parameters:
    goal(3), goal_r, required(n_sph), umax(3), w_rate, yaw_bias, obs, tau_d, tau_r, plane a(2), n(2),
    goal_side, floor [m], plane_margin [m], moving obstacles for phase D then phase R."""
    t0 = time.perf_counter()
    nd, nr, body, counts, mshape = key.nd, key.nr, key.body, key.counts, key.moving
    goal_c, goal_r = ca.SX.sym("goal_c", 3), ca.SX.sym("goal_r")
    required, umax = ca.SX.sym("required", len(body.radii)), ca.SX.sym("umax", 3)
    w_rate, yaw_bias = ca.SX.sym("w_rate"), ca.SX.sym("yaw_bias")
    obs = ca.SX.sym("obs", obstacle_parameters_size(counts))
    tau_d, tau_r = ca.SX.sym("tau_d", nd), ca.SX.sym("tau_r", nr)
    plane_a, plane_n = ca.SX.sym("plane_a", 2), ca.SX.sym("plane_n", 2)
    goal_side, floor, plane_margin = ca.SX.sym("goal_side"), ca.SX.sym("floor"), ca.SX.sym("plane_margin")
    mov_d, mov_r = ca.SX.sym("mov_d", mshape.parameters_size), ca.SX.sym("mov_r", mshape.parameters_size)
    field_fn, field_extra = field_symbols(key.field, len(body.radii))
    P = ca.vertcat(
        goal_c, goal_r, required, umax, w_rate, yaw_bias, obs, tau_d, tau_r,
        plane_a, plane_n, goal_side, floor, plane_margin, mov_d, mov_r, field_extra,
    )  # fmt: skip

    Td, Tr = ca.SX.sym("Td"), ca.SX.sym("Tr")
    XD, UD = ca.SX.sym("XD", 6, nd + 1), ca.SX.sym("UD", 3, nd + 1)
    XRr, URr = ca.SX.sym("XR", 6, nr), ca.SX.sym("UR", 3, nr)
    XR, UR = ca.horzcat(XD[:, nd], XRr), ca.horzcat(UD[:, nd], URr)
    # The midpoint positions as variables of their own after the knots (as in ocp.contingency: each midpoint's
    # clearance and plane rows then read three variables, not both knots and the duration; the Hessian of a
    # wall's rows was 0.67 ms an evaluation without), not without static obstacles or a field.
    mids = (ca.SX.sym("Pm_d", 3, nd), ca.SX.sym("Pm_r", 3, nr)) if key.lifted else (None, None)
    w = ca.vertcat(
        Td, ca.vec(XD), ca.vec(UD), Tr, ca.vec(XRr), ca.vec(URr), *(ca.vec(m) for m in mids if m is not None)
    )

    g: list[Any] = []
    lo: list[float] = []
    hi: list[float] = []
    tags: list[str] = []

    def add(expr: Any, a: float, b: float, tag: str = "") -> None:
        m = int(expr.shape[0])
        g.append(expr)
        lo.extend([a] * m)
        hi.extend([b] * m)
        tags.extend([tag] * m)

    reg = 0
    for name, X, U, T, tau, mov, t_off, p_mid in (
        ("d", XD, UD, Td, tau_d, mov_d, 0.0, mids[0]),
        ("r", XR, UR, Tr, tau_r, mov_r, Td, mids[1]),
    ):
        ph = hermite_simpson_phase(
            X,
            U,
            T,
            tau,
            yaw_bias,
            umax,
            obs,
            counts,
            body,
            required,
            mshape,
            mov,
            t_off,
            field_fn,
            field_extra,
            p_mid=p_mid,
        )
        n = int(ph.x_mid.shape[1])
        add(ph.defects, 0.0, 0.0)
        if ph.mid_defects is not None:
            add(ph.mid_defects, 0.0, 0.0)
        add(ph.g_mid[: 2 * n], 0.0, 0.0, "theta")
        add(ph.g_mid[2 * n :], 0.0, 0.0, f"speed_{name}")
        for blk in ph.g_obs:
            add(blk, 0.0, np.inf)
        # On the goal's side: never further back than the measured state (less the sag between points).
        pts = ca.horzcat(X[:, 1:], ph.x_mid)
        add(goal_side * _side(plane_a, plane_n, pts) - floor - plane_margin, 0.0, np.inf)
        reg = reg + ph.reg
    dg = XR[0:3, nr] - goal_c
    add(ca.dot(dg, dg) - goal_r**2, -np.inf, 0.0)
    nlp = {"x": w, "p": P, "f": Td + Tr + w_rate * reg, "g": ca.vertcat(*g)}
    callback = IterationCallback(int(w.shape[0]), int(nlp["g"].shape[0]), int(P.shape[0]))
    solver = ipopt_solver("recovery", nlp, callback, key.max_iter, key.tol)
    tag_arr = np.asarray(tags)
    return _Built(
        solver,
        int(w.shape[0]),
        np.asarray(lo),
        np.asarray(hi),
        np.flatnonzero(tag_arr == "speed_d"),
        np.flatnonzero(tag_arr == "speed_r"),
        np.flatnonzero(tag_arr == "theta"),
        time.perf_counter() - t0,
        threading.Lock(),
        callback,
    )


def _shape(key: _Key) -> NLPShape:
    return NLPShape.of(key.nd + key.nr, key.counts, key.moving, key.body, phases=2, field=bool(key.field))


def _get(key: _Key) -> tuple[_Built, bool]:
    return cached_nlp(key, _Built, _shape(key), "the recovery NLP", lambda: _build(key))


class RecoveryOCP:
    """Broken-motor minimum-time plans with motor sign ``sign`` (+1 or -1) for ``problem``, whose start is the
    measured state and whose scene is on the strike's clock (``Scene.shifted``); ``options``: the plan's OCP
    options; ``clearance_m``: the clearance the result must keep (the plan's margin, or less when the measured
    state is already closer to something)."""

    def __init__(self, problem: PlanningProblem, sign: int, options: OCPOptions, clearance_m: float) -> None:
        if sign not in (1, -1):
            raise ValueError("sign must be +1 or -1")
        self.problem = problem
        self.sign = sign
        self.options = options
        self.clearance_m = clearance_m
        self.brake_s = brake_time_s(problem, problem.start[5])

    def brake_warm_start(self) -> Trajectory:
        """Phase D's warm start: full braking (or nothing, from below the bound) with the yaw drift cancelled
        and the pitch levelled, integrated with RK4 (the model's own dynamics)."""
        problem, s = self.problem, self.sign
        vehicle = problem.vehicle
        b = vehicle.bounds
        x0 = problem.start_array
        dur = self.brake_s if self.brake_s > 0.0 else MIN_FREE_S
        n = BRAKE_INTERVALS
        h = dur / n
        accel = -math.copysign(b.accel_max, x0[5]) if self.brake_s > 0.0 else 0.0
        omega = float(np.clip(-vehicle.yaw_bias(s), -b.omega_max, b.omega_max))
        alpha = float(np.clip(-x0[4] / dur, -b.alpha_max, b.alpha_max))
        u = np.array([omega, alpha, accel])
        xs = [x0]
        for _ in range(n):
            x = xs[-1]
            k1 = vehicle.f(x, u, s)
            k2 = vehicle.f(x + 0.5 * h * k1, u, s)
            k3 = vehicle.f(x + 0.5 * h * k2, u, s)
            k4 = vehicle.f(x + h * k3, u, s)
            xs.append(x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4))
        t = np.linspace(0.0, dur, n + 1)
        return Trajectory(t, np.asarray(xs), np.tile(u, (n + 1, 1)), ControlHold.LINEAR, sign=s)

    def solve(
        self, brake: Trajectory, rest: Trajectory, termination: Termination | None = None
    ) -> RecoveryResult:
        """Solve warm-started from phase D ``brake`` (from :meth:`brake_warm_start`) and phase R ``rest`` (a
        broken-motor trajectory from the end of ``brake``, times from 0)."""
        problem, opt, s = self.problem, self.options, self.sign
        vehicle = problem.vehicle
        nd, nr = BRAKE_INTERVALS, opt.intervals_for(rest.duration)
        mshape = moving_shape(problem.scene)
        posed, plane_margin = self._posed(brake.duration, rest.duration, nr)
        field = scene_field(problem, opt.field_step_m, posed.clearance_margin_m)  # the plan's, as a rule
        digest = "" if field is None else field.digest
        key = _Key(
            nd, nr, obstacle_counts(problem.scene), vehicle.body, opt.max_iter, opt.tol, mshape, digest
        )
        built, cached = _get(key)
        d_data = problem_data(problem, posed, s, brake, nd, None)
        rest_problem = problem.starting_at(rest.states[0])
        r_data = problem_data(rest_problem, posed, s, rest, nr, None)
        entry = abs(float(problem.start[5]))
        braking = self.brake_s > 0.0
        v_d = max(entry, d_data.speed_max) if braking else d_data.speed_max
        kb = vehicle.speed_max(s)

        # Variables: [Td, XD, UD, Tr, XR (after the junction), UR (after the junction)].
        xd_lo, xd_hi = d_data.x_lo.copy(), d_data.x_hi.copy()
        xd_lo[1:, 5], xd_hi[1:, 5] = -v_d, v_d
        if braking:
            xd_lo[nd, 5], xd_hi[nd, 5] = -kb, kb  # the junction: braked down to the bound exactly
        xd_lo[0], xd_hi[0] = problem.start_array, problem.start_array
        ud_lo, ud_hi = d_data.u_lo.copy(), d_data.u_hi.copy()
        if braking:
            a_brake = -math.copysign(vehicle.bounds.accel_max, problem.start[5])
            ud_lo[:, 2] = ud_hi[:, 2] = a_brake
        t_max = max(10.0 * rest.duration, 1.0)
        lbx = np.concatenate(
            [
                [brake.duration],
                xd_lo.ravel(),
                ud_lo.ravel(),
                [1e-3],
                r_data.x_lo[1:].ravel(),
                r_data.u_lo[1:].ravel(),
            ]
        )
        ubx = np.concatenate(
            [
                [brake.duration],
                xd_hi.ravel(),
                ud_hi.ravel(),
                [t_max],
                r_data.x_hi[1:].ravel(),
                r_data.u_hi[1:].ravel(),
            ]
        )
        w0 = np.concatenate(
            [
                [brake.duration],
                d_data.warm_x.ravel(),
                d_data.warm_u.ravel(),
                [rest.duration],
                r_data.warm_x[1:].ravel(),
                r_data.warm_u[1:].ravel(),
            ]
        )
        if key.lifted:
            bias = vehicle.yaw_bias(s)
            r_lo, r_hi = r_data.x_lo.copy(), r_data.x_hi.copy()
            r_lo[0], r_hi[0] = xd_lo[nd], xd_hi[nd]
            mid_d = lifted_midpoints(
                xd_lo, xd_hi, d_data.warm_x, d_data.warm_u, np.full(nd, brake.duration / nd), bias
            )
            mid_r = lifted_midpoints(
                r_lo, r_hi, r_data.warm_x, r_data.warm_u, np.full(nr, rest.duration / nr), bias
            )
            lbx = np.concatenate([lbx, mid_d[0], mid_r[0]])
            ubx = np.concatenate([ubx, mid_d[1], mid_r[1]])
            w0 = np.concatenate([w0, mid_d[2], mid_r[2]])
        w0 = np.clip(w0, lbx, ubx)
        assert lbx.shape == (built.n_w,)
        lbg, ubg = built.lbg.copy(), built.ubg.copy()
        lbg[built.theta], ubg[built.theta] = -d_data.theta_max, d_data.theta_max
        lbg[built.speed_d], ubg[built.speed_d] = -v_d, v_d
        lbg[built.speed_r], ubg[built.speed_r] = -r_data.speed_max, r_data.speed_max
        p = self._parameters(posed, nd, nr, mshape, v_d, r_data.speed_max, plane_margin, field)

        with built.lock:
            built.callback.begin(termination, None)
            t_solve = time.perf_counter()
            sol = built.solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=p)
            solve_time = time.perf_counter() - t_solve
            stats = dict(built.solver.stats())
            stopped = built.callback.stopped
            built.callback.termination = None
        status = str(stats.get("return_status", "unknown"))
        if stopped:
            status = "Cancelled" if termination is not None and termination.cancelled else "Deadline_Reached"
        traj = self._trajectory(np.asarray(sol["x"]).reshape(-1), nd, nr)
        return RecoveryResult(
            traj,
            self.brake_s,
            bool(stats.get("success", False)) and not stopped,
            status,
            int(stats.get("iter_count", -1)),
            solve_time,
            0.0 if cached else built.build_time_s,
        )

    def _posed(self, brake_s: float, rest_s: float, nr: int) -> tuple[OCPOptions, float]:
        """The OCP options with the clearance demanded at the checked points (the required clearance plus the
        between-points allowance of the phase that needs most), and the plane's sag allowance [m]."""
        problem, s = self.problem, self.sign
        vehicle = problem.vehicle
        b = vehicle.bounds
        # Phase D flies faster than the broken bound: its allowance with the bound raised to the entry speed.
        entry = min(abs(float(problem.start[5])), b.speed_max)
        fast = dataclasses.replace(
            vehicle,
            broken=dataclasses.replace(vehicle.broken, kappa=max(vehicle.broken.kappa, entry / b.speed_max)),
        )
        hd, hr = brake_s / BRAKE_INTERVALS, max(rest_s, 1e-3) / nr
        margin = self.clearance_m
        extra = max(
            gap_allowance_m(fast, 0.5 * hd, margin, s, rate_interval_s=hd),
            gap_allowance_m(vehicle, 0.5 * hr, margin, s, rate_interval_s=hr),
        )
        # The body's centre strays from the chord between checked points by at most A gap^2 / 8.
        omega = math.hypot(b.omega_max + vehicle.eps_psi(s), b.alpha_max)
        accel = math.hypot(b.accel_max, max(entry, vehicle.speed_max(s)) * omega)
        gap = 0.5 * max(hd, hr)
        sag = accel * gap * gap / 8.0
        return dataclasses.replace(self.options, clearance_margin_m=margin + extra), sag

    def _parameters(
        self,
        posed: OCPOptions,
        nd: int,
        nr: int,
        mshape: MovingShape,
        v_d: float,
        v_r: float,
        plane_margin: float,
        field: DistanceField | None,
    ) -> Array:
        problem, s = self.problem, self.sign
        vehicle, goal = problem.vehicle, problem.goal
        plane = problem.scene.rope_plane
        umax = vehicle.bounds.control_max
        if plane is None:  # no plane to keep to: a row that always holds
            a, n, goal_side, floor = np.zeros(2), np.array([1.0, 0.0]), 0.0, -1.0
        else:
            a, n = np.asarray(plane.a, dtype=float), plane.normal
            goal_side = 1.0 if float(plane.side(goal.center_array)) >= 0.0 else -1.0
            floor = min(0.0, goal_side * float(plane.side(problem.start_array)))
        return np.concatenate(
            [
                goal.center_array,
                [max(goal.radius - posed.goal_margin_m, 0.5 * goal.radius)],
                vehicle.body.radii_array + posed.clearance_margin_m,
                umax,
                [posed.control_rate_weight, vehicle.yaw_bias(s)],
                obstacle_parameters(problem.scene),
                np.full(nd, 1.0 / nd),
                np.full(nr, 1.0 / nr),
                a,
                n,
                [goal_side, floor, plane_margin if plane is not None else 0.0],
                moving_parameters(problem.scene, mshape, _body_speed(vehicle.body, v_d, umax)),
                moving_parameters(problem.scene, mshape, _body_speed(vehicle.body, v_r, umax)),
                field_parameters(field, vehicle.body.radii_array + posed.clearance_margin_m),
            ]
        )

    def _trajectory(self, wv: Array, nd: int, nr: int) -> Trajectory:
        o = 0
        Td = float(wv[o])
        o += 1
        XD = wv[o : o + 6 * (nd + 1)].reshape(nd + 1, 6)
        o += 6 * (nd + 1)
        UD = wv[o : o + 3 * (nd + 1)].reshape(nd + 1, 3)
        o += 3 * (nd + 1)
        Tr = max(float(wv[o]), 1e-3)
        o += 1
        XR = wv[o : o + 6 * nr].reshape(nr, 6)
        o += 6 * nr
        UR = wv[o : o + 3 * nr].reshape(nr, 3)
        times = np.concatenate([np.linspace(0.0, Td, nd + 1), Td + np.linspace(0.0, Tr, nr + 1)[1:]])
        states = np.vstack([XD, XR])
        states[0] = self.problem.start_array
        return Trajectory(times, states, np.vstack([UD, UR]), ControlHold.LINEAR, sign=self.sign)
