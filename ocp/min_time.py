"""MinTimeOCP: free-final-time Hermite-Simpson direct collocation, solved with IPOPT.

Transcription. ``N`` intervals of lengths ``h_k = T * tau_k`` (the mesh ``tau`` is a parameter summing to 1:
uniform by default, denser where a previous solution failed verification); states ``x_k`` and controls ``u_k`` at the
``N + 1`` knots; controls are **piecewise linear** between knots (``u_mid = (u_k + u_k+1) / 2``), which is the
hold the verifier re-integrates. Hermite-Simpson defects, the midpoint's position a variable ``p_mid`` of
its own and the rest of its state eliminated::

    x_mid = (x_k + x_k+1) / 2 + h / 8 (f_k - f_k+1),    p_mid - x_mid[0:3] = 0
    x_k+1 - x_k - h / 6 (f_k + 4 f(x_mid, u_mid) + f_k+1) = 0

(``f`` does not depend on the position, so ``f(x_mid, u_mid)`` is the same whichever is used; the clearance
rows at the midpoint use ``p_mid``, which keeps their second derivatives small: ``_build``.)

Constraints: start state fixed; positions inside the room shrunk by the body's bounding radius; pitch and
speed bounds at knots and midpoints (backed off by ``bound_backoff`` relative, because the quadratic state
between them may bulge slightly); control bounds at knots (linear interpolation keeps them in between);
clearance of every body sphere to every obstacle at every knot and midpoint (``ocp.obstacles``): the body's
radius plus ``clearance_margin_m`` plus :func:`clearance_allowance_m`, what the points must keep for the body to
keep the margin between them (the verifier samples every 10 ms, the checked points are half an interval apart);
clearance to every moving obstacle at every knot and midpoint, posed at that
point's own time ``T * sum(tau)`` (a function of the free final time) and with an allowance for the relative
motion between the points (``ocp.obstacles.moving_constraint``); final position in the goal ball shrunk by ``goal_margin_m``; optional final
speed bound.

Objective: ``T`` (``min_time``) or ``sum (|u|/u_max + b) h`` (``time_energy``, Hsu et al.), plus
``control_rate_weight * sum |(u_k+1 - u_k) / u_max|^2``, a small regularisation that stops controls from
chattering on singular arcs (it shifts T by well under 1 ms per control switch).

The NLP is built once per shape (intervals, obstacle counts, padded moving-obstacle shape, body, objective) and
cached; scene data (moving obstacles' waypoints too), goal, margins, bounds and the yaw bias enter as parameters
or variable bounds.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.geometry.scene import Box, Cylinder, Sphere
from kinopt.core.geometry.sdf import DistanceField
from kinopt.core.problem import Objective, PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, Body, IndexArray
from kinopt.core.verify import gap_allowance_m
from kinopt.ocp.bounds import ProblemData, problem_data
from kinopt.ocp.cache import NLP_CACHE, KeyView, cached_nlp
from kinopt.ocp.collocation import MIDPOINT_ROWS, hermite_simpson_phase, lifted_midpoints, lifts_midpoints
from kinopt.ocp.field import derive_cost_s, field_symbols, note_built, scene_field
from kinopt.ocp.interval_nlp import Stage, interval_nlp
from kinopt.ocp.nlp_size import NLPShape
from kinopt.ocp.obstacles import MovingShape, moving_shape, obstacle_counts, obstacle_parameters_size
from kinopt.ocp.options import OCPOptions, OCPSolver
from kinopt.ocp.shooting import ShootingLayout, build_shooting, shooting_arrays, shooting_solution

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OCPResult:
    """trajectory: the solver's last iterate (linear control hold), success: IPOPT reported convergence;
    constraint_violation: max violation of the NLP constraints and bounds at that iterate."""

    trajectory: Trajectory
    success: bool
    solver_status: str
    iterations: int
    constraint_violation: float
    solve_time_s: float
    build_time_s: float
    cached: bool
    intervals: int
    objective: float
    solver: OCPSolver = OCPSolver.IPOPT  # the solver that produced this result (after a fallback: IPOPT)


@dataclass(frozen=True)
class _ShapeKey:
    intervals: int
    counts: tuple[int, int, int]
    body: Body
    objective: Objective
    max_iter: int
    tol: float
    final_yaw: bool = False
    solver: OCPSolver = OCPSolver.IPOPT
    moving: MovingShape = MovingShape()  # padded, so that replans with new predictions share the NLP
    field: str = ""  # digest of the meshes' and clouds' distance field (core.geometry.sdf), "" without
    zero_multipliers: bool = False  # IPOPT's initial constraint multipliers at zero (OCPOptions)

    @property
    def lifted(self) -> bool:
        """Whether the collocation NLP lifts its midpoint positions (``ocp.collocation.lifts_midpoints``)."""
        return lifts_midpoints(self.counts, bool(self.field))


class IterationCallback(ca.Callback):
    """IPOPT's per-iteration callback: counts iterations and stops the solve when the current termination
    object (deadline or cancel) says so, or when the next iteration would end past its deadline (predicted by
    the longest iteration of this solve so far). ``termination`` is swapped in for each solve.

    ``first_s``: how long the last solve of this NLP took to its first iteration (the solver's set-up and one
    iteration), the least a new solve needs; a solve with less time left is not started (``_solve``).
    ``iteration_s``: the longest iteration (set-up excluded) of the last solve that had two, the prediction
    until the current solve has measured one of its own."""

    def __init__(self, nx: int, ng: int, npar: int) -> None:
        ca.Callback.__init__(self)
        self._shapes = {
            "x": (nx, 1),
            "f": (1, 1),
            "g": (ng, 1),
            "lam_x": (nx, 1),
            "lam_g": (ng, 1),
            "lam_p": (npar, 1),
        }
        self.termination: Termination | None = None
        self.on_iteration: Callable[[int, float], None] | None = None
        self.iterations = 0
        self.stopped = False
        self.first_s = 0.0
        self.iteration_s = 0.0
        self._started = 0.0  # time.monotonic() when this solve began
        self._last = 0.0  # time.monotonic() at the previous iteration
        self._longest_s = 0.0  # this solve's longest iteration so far [s]
        self.construct("kinopt_stop", {})

    def begin(
        self, termination: Termination | None, on_iteration: Callable[[int, float], None] | None
    ) -> None:
        """Prepare for one solve."""
        self.termination, self.on_iteration = termination, on_iteration
        self.iterations, self.stopped = 0, False
        self._started = self._last = time.monotonic()
        self._longest_s = 0.0

    def get_n_in(self) -> int:
        return int(ca.nlpsol_n_out())

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return str(ca.nlpsol_out(i))

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> Any:
        return ca.Sparsity.dense(*self._shapes[str(ca.nlpsol_out(i))])

    def eval(self, args: Any) -> list[int]:
        now = time.monotonic()
        if self.iterations == 0:
            self.first_s = now - self._started
            # The last solve's iterations, else this one's set-up and first iteration (on the long side).
            self._longest_s = self.iteration_s if self.iteration_s > 0.0 else self.first_s
        else:
            step = now - self._last
            self._longest_s = step if self.iterations == 1 else max(self._longest_s, step)
            self.iteration_s = self._longest_s
        self._last = now
        self.iterations += 1
        if self.on_iteration is not None:
            self.on_iteration(self.iterations, float(args[1]))
        term = self.termination
        if term is not None and (term.should_stop() or term.deadline - now < 1.5 * self._longest_s):
            self.stopped = True
            return [1]  # non-zero asks IPOPT to stop
        return [0]


@dataclass
class _Built:
    solver: Any
    callback: IterationCallback
    obs_rows: int  # clearance rows per interval (IPOPT's collocation; 0 for fatrop's shooting)
    n_p: int
    build_time_s: float
    lock: threading.Lock
    layout: ShootingLayout | None = None
    lifted: bool = False  # w ends with the midpoint positions (``_hs_layout``)


# This module's entries of the process's bounded NLP cache (``ocp.cache``: least recently used first out).
_CACHE = KeyView(NLP_CACHE, _ShapeKey)


def clear_cache() -> None:
    """Forget this module's built NLPs (benchmarks and tests charge a build to a run this way)."""
    NLP_CACHE.discard(lambda k: isinstance(k, _ShapeKey))


def ipopt_solver(
    name: str,
    nlp: dict[str, Any],
    callback: IterationCallback,
    max_iter: int,
    tol: float,
    derivatives: dict[str, Any] | None = None,
    mu_init: float = 1e-2,
    zero_multipliers: bool = False,
) -> Any:
    """IPOPT on ``nlp`` as every OCP of this package runs it: exact Hessian, MUMPS, quiet, the iteration
    callback (progress, deadline and cancel), and a monotone barrier from a small mu (``mu_init``): the warm
    start is close; measured on the benchmark scenes it halves the iterations of the adaptive strategy in
    clutter. ``derivatives``: the assembled ``grad_f``, ``jac_g`` and ``hess_lag`` of an ``ocp.interval_nlp``
    NLP (CasADi derives them from ``nlp`` otherwise)."""
    return ca.nlpsol(
        name,
        "ipopt",
        nlp,
        {
            **(derivatives or {}),
            "print_time": False,
            "iteration_callback": callback,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "hessian_approximation": "exact",
                "mu_strategy": "monotone",
                "mu_init": mu_init,
                "linear_solver": "mumps",
                "max_iter": max_iter,
                "tol": tol,
                # 0: every least-squares estimate is discarded, the multipliers start at zero (OCPOptions).
                **({"constr_mult_init_max": 0.0} if zero_multipliers else {}),
            },
        },
    )


def _interval_index(N: int, lifted: bool) -> IndexArray:
    """Global indices (22, N) of interval k's local variables [T, x_k, x_k+1, u_k, u_k+1, p_mid_k] in
    w = [T, vec(X), vec(U), vec(P_mid)] (knot-major, then interval-major; ``P_mid`` (N, 3) the lifted
    midpoint positions); (19, N) without ``p_mid_k`` when not ``lifted``."""
    k = np.arange(N, dtype=np.intp)
    x0, u0, m0 = 1, 1 + 6 * (N + 1), 1 + 9 * (N + 1)
    six, three = np.arange(6, dtype=np.intp)[:, None], np.arange(3, dtype=np.intp)[:, None]
    blocks = [
        np.zeros((1, N), dtype=np.intp),
        x0 + 6 * k + six,
        x0 + 6 * (k + 1) + six,
        u0 + 3 * k + three,
        u0 + 3 * (k + 1) + three,
    ]
    return np.vstack([*blocks, m0 + 3 * k + three] if lifted else blocks)


def _build(key: _ShapeKey) -> _Built:
    """The NLP of ``key`` as one interval's SX function mapped over the mesh, plus the final point's rows
    (``ocp.interval_nlp``): its build costs one interval's derivatives, not the whole unrolled NLP's."""
    t0 = time.perf_counter()
    N, body = key.intervals, key.body
    n_sph = len(body.radii)
    goal_c = ca.SX.sym("goal_c", 3)
    goal_r = ca.SX.sym("goal_r")
    required = ca.SX.sym("required", n_sph)  # body sphere radius + margin, per sphere
    yaw_bias = ca.SX.sym("yaw_bias")
    umax = ca.SX.sym("umax", 3)
    weights = ca.SX.sym("weights", 2)  # control-rate weight, energy offset b
    obs = ca.SX.sym("obs", obstacle_parameters_size(key.counts))
    tau = ca.SX.sym("tau", N)  # mesh: interval k lasts T * tau_k, sum(tau) = 1
    goal_yaw = ca.SX.sym("goal_yaw", 2)  # target yaw [rad], cos(tolerance)
    mov = ca.SX.sym("mov", key.moving.parameters_size)  # moving obstacles (ocp.obstacles.moving_parameters)
    field_fn, field_extra = field_symbols(key.field, n_sph)  # the spline and its error bound per sphere
    P = ca.vertcat(goal_c, goal_r, required, yaw_bias, umax, weights, obs, tau, goal_yaw, mov, field_extra)
    before_tau = (goal_c, goal_r, required, yaw_bias, umax, weights, obs)
    tau_at = sum(int(s.shape[0]) for s in before_tau)  # where tau starts in P

    # One interval: v = [T, x_k, x_k+1, u_k, u_k+1, p_mid_k], q = [tau_k, its start as a fraction of T,
    # tau_k+1]. The midpoint's position is a variable of its own, tied to the Hermite interpolant by three
    # rows (``MIDPOINT_ROWS``): a midpoint clearance row then depends on those three variables (and a body
    # sphere off the centre on the attitude), not on both knots and T, so its Hessian is a 3 x 3 block instead
    # of a dense one over 13 variables per obstacle. Measured (bench.ocp, the twelve scenes' guide OCPs): 18 %
    # less solve time in sum, the maze 37 %; lifting the whole midpoint state was slower. Not without such
    # rows (key.lifted).
    lifted = key.lifted
    v, q = ca.SX.sym("v", 22 if lifted else 19), ca.SX.sym("q", 3)
    T = v[0]
    X = ca.horzcat(v[1:7], v[7:13])
    U = ca.horzcat(v[13:16], v[16:19])
    phase = hermite_simpson_phase(
        X,
        U,
        T,
        q[0],
        yaw_bias,
        umax,
        obs,
        key.counts,
        body,
        required,
        key.moving,
        mov,
        t_offset=T * q[1],
        field=field_fn,
        field_extra=field_extra,
        tau_next=q[2],
        p_mid=v[19:22] if lifted else None,
    )
    term = weights[0] * phase.reg
    if key.objective is Objective.TIME_ENERGY:
        un = U / ca.repmat(umax, 1, 2)
        # Smoothed |u| (a kink at u = 0 stalls IPOPT); the offset keeps it 0 at rest.
        mag = ca.sqrt(ca.sum1(un * un) + 1e-3) - math.sqrt(1e-3) + weights[1]  # (1, 2)
        term += phase.h * 0.5 * (mag[0] + mag[1])  # trapezoid over the interval
    mid_rows = [phase.mid_defects] if lifted else []
    g_interval = ca.vertcat(phase.defects, *mid_rows, phase.g_mid, *phase.g_obs)
    interval = ca.Function("interval", [v, q, P], [g_interval, term])

    def interval_parameters(p: Any) -> Any:
        tau_mx = p[tau_at : tau_at + N]
        start = ca.cumsum(tau_mx) - tau_mx
        following = ca.vertcat(tau_mx[1:], tau_mx[N - 1]) if N > 1 else tau_mx
        return ca.horzcat(tau_mx, start, following).T

    # The final point: v = [T, x_N]; the goal ball (and the yaw), and T itself for the minimum-time objective.
    vf = ca.SX.sym("vf", 7)
    dg = vf[1:4] - goal_c
    g_final = [ca.dot(dg, dg) - goal_r**2]
    if key.final_yaw:  # cos(psi_N - yaw_goal) >= cos(tolerance): the yaw on the circle, smooth
        g_final.append(ca.cos(vf[4] - goal_yaw[0]) - goal_yaw[1])
    final_term = vf[0] if key.objective is Objective.MIN_TIME else ca.SX(0)
    final = ca.Function("final", [vf, ca.SX.sym("qf", 0), P], [ca.vertcat(*g_final), final_term])
    final_index = np.concatenate([[0], 1 + 6 * N + np.arange(6)]).astype(np.intp)[:, None]

    n_w = 1 + 9 * (N + 1) + (MIDPOINT_ROWS * N if lifted else 0)
    assembled = interval_nlp(
        n_w,
        int(P.shape[0]),
        [Stage(interval, _interval_index(N, lifted), interval_parameters), Stage(final, final_index)],
    )
    callback = IterationCallback(n_w, assembled.n_g, int(P.shape[0]))
    solver = ipopt_solver(
        "min_time",
        assembled.nlp,
        callback,
        key.max_iter,
        key.tol,
        derivatives=assembled.options,
        zero_multipliers=key.zero_multipliers,
    )
    built = _Built(
        solver,
        callback,
        sum(int(e.shape[0]) for e in phase.g_obs),
        int(P.shape[0]),
        time.perf_counter() - t0,
        threading.Lock(),
        lifted=lifted,
    )
    log.info(
        "built min-time NLP: N=%d, %d vars, %d constraints in %.3f s",
        N,
        n_w,
        assembled.n_g,
        built.build_time_s,
    )
    return built


def _build_fatrop(key: _ShapeKey, n_params: int) -> _Built:
    t0 = time.perf_counter()
    nlp, equality, layout = build_shooting(
        key.intervals, key.counts, key.body, key.objective, key.final_yaw, n_params, key.moving
    )
    callback = IterationCallback(int(nlp["x"].shape[0]), int(nlp["g"].shape[0]), int(nlp["p"].shape[0]))
    solver = ca.nlpsol(
        "min_time_fatrop",
        "fatrop",
        nlp,
        {
            "print_time": False,
            "structure_detection": "auto",
            "equality": equality,
            "iteration_callback": callback,
            "fatrop": {"print_level": 0, "max_iter": key.max_iter, "tol": key.tol, "mu_init": 1e-2},
        },
    )
    return _Built(
        solver, callback, 0, int(nlp["p"].shape[0]), time.perf_counter() - t0, threading.Lock(), layout
    )


def _shape(key: _ShapeKey) -> NLPShape:
    """The size model's view of a key (``ocp.nlp_size``)."""
    fatrop = key.solver is OCPSolver.FATROP
    return NLPShape.of(
        key.intervals,
        key.counts,
        key.moving,
        key.body,
        fatrop=fatrop,
        field=bool(key.field),
        structured=not fatrop,
    )


def _get(key: _ShapeKey, n_params: int = 0) -> tuple[_Built, bool]:
    """The NLP of ``key`` and True when it was cached, else built now (``ocp.cache.cached_nlp``)."""

    def build() -> _Built:
        return _build_fatrop(key, n_params) if key.solver is OCPSolver.FATROP else _build(key)

    return cached_nlp(key, _Built, _shape(key), "the minimum-time NLP", build)


# Building an NLP costs a fixed part plus its instructions (``ocp.nlp_size``) times a rate: on the 2-core
# development machine 0.14-0.6 s for 35 000-140 000 instructions, 1.0-1.7 us each above 200 000 (4.3 s for
# 2.9 million). The rate starts on the long side of that and follows this process's own builds (up at once
# when one was slower, down slowly). One rate per kind of NLP, with and without a distance field: the size
# model counts a field's spline as a fixed number of instructions, and one slow field build must not price
# every box-only NLP after it out of a replan's budget.
BUILD_OVERHEAD_S = 0.1
_BUILD_RATE = {False: 5e-6, True: 5e-6}  # s per instruction, by NLPShape.field (updated in place)


def _learn_build_rate(build_time_s: float, shape: NLPShape) -> None:
    instructions = shape.instructions
    if instructions <= 0 or build_time_s <= 0.0:
        return
    rate = max(build_time_s - BUILD_OVERHEAD_S, 0.0) / instructions
    old = _BUILD_RATE[shape.field]
    _BUILD_RATE[shape.field] = rate if rate > old else 0.8 * old + 0.2 * rate


def _hs_layout(data: ProblemData, lifted: bool) -> tuple[Array, Array, Array]:
    """Variable bounds and warm start for w = [T, vec(X), vec(U), vec(P_mid)] (knot-major, then
    interval-major; ``P_mid`` only when ``lifted``). A midpoint position takes the looser of its two knots'
    bounds (the room shrunk by the body; the fixed start is no bound on the first midpoint), and starts on the
    warm start's Hermite interpolant (its rows hold there, as they did when the midpoint was eliminated)."""
    N = data.intervals
    lo = [np.array([1e-3]), data.x_lo.reshape(-1), data.u_lo.reshape(-1)]
    hi = [np.array([data.t_max]), data.x_hi.reshape(-1), data.u_hi.reshape(-1)]
    w0 = [np.array([data.warm_duration]), data.warm_x.reshape(-1), data.warm_u.reshape(-1)]
    if lifted:
        h = data.warm_duration * data.tau
        m_lo, m_hi, m0 = lifted_midpoints(data.x_lo, data.x_hi, data.warm_x, data.warm_u, h, data.yaw_bias)
        lo.append(m_lo)
        hi.append(m_hi)
        w0.append(m0)
    lbx, ubx, w = np.concatenate(lo), np.concatenate(hi), np.concatenate(w0)
    assert lbx.shape == (1 + 9 * (N + 1) + (MIDPOINT_ROWS * N if lifted else 0),)
    return lbx, ubx, w


_Arrays = tuple[Array, Array, Array, Array, Array, Array]  # lbx, ubx, w0, lbg, ubg, p


@dataclass(frozen=True, eq=False)
class _Solved:
    """What one call of a cached solver returned: its solution (None when the solver raised, ``error`` then
    says why), stats, whether the termination stopped it, the callback's iteration count, solve time [s]."""

    solution: dict[str, Any] | None
    error: str
    stats: dict[str, Any]
    stopped: bool
    iterations: int
    solve_time_s: float


def _arrays(built: _Built, data: ProblemData, final_yaw: bool) -> _Arrays:
    """lbx, ubx, w0, lbg, ubg and p for one solve of ``built`` (either transcription)."""
    if built.layout is not None:
        return shooting_arrays(data, built.layout)
    N = data.intervals
    lbx, ubx, w0 = _hs_layout(data, built.lifted)
    # Rows interval by interval (``_build``): defects, the lifted midpoint's rows, pitch +- bulge, speed +-
    # bulge, clearances; then the goal ball and the final yaw.
    th, sp, n_obs = data.theta_max, data.speed_max, built.obs_rows
    eq = np.zeros(6 + (MIDPOINT_ROWS if built.lifted else 0))
    lo = np.concatenate([eq, [-th, -th, -sp, -sp], np.zeros(n_obs)])
    hi = np.concatenate([eq, [th, th, sp, sp], np.full(n_obs, np.inf)])
    lbg = np.concatenate([np.tile(lo, N), [-np.inf], [0.0] if final_yaw else []])
    ubg = np.concatenate([np.tile(hi, N), [0.0], [np.inf] if final_yaw else []])
    return lbx, ubx, w0, lbg, ubg, data.parameters


def _solve(
    built: _Built,
    arrays: _Arrays,
    termination: Termination | None,
    on_iteration: Callable[[int, float], None] | None,
) -> _Solved:
    """One solve at a time per cached solver (its callback carries this solve's termination and sink)."""
    lbx, ubx, w0, lbg, ubg, p = arrays
    with built.lock:
        if termination is not None and (
            termination.should_stop() or termination.remaining() < built.callback.first_s
        ):
            # Less time than this NLP took to its first iteration last time: it would only end past the
            # deadline. Not started (the warm start stands as the iterate, "stopped").
            return _Solved(None, "", {}, True, 0, 0.0)
        built.callback.begin(termination, on_iteration)
        t0 = time.perf_counter()
        sol: dict[str, Any] | None
        try:
            sol = built.solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=p)
            error = ""
        except RuntimeError as exc:  # fatrop raises on some failures instead of returning a status
            sol, error = None, str(exc).splitlines()[-1][:200]
        solve_time = time.perf_counter() - t0
        stats = built.solver.stats()
        stopped = built.callback.stopped
        iterations = built.callback.iterations
        built.callback.termination = None
        built.callback.on_iteration = None
    return _Solved(sol, error, stats, stopped, iterations, solve_time)


def clearance_allowance_m(
    problem: PlanningProblem, options: OCPOptions, sign: int, warm: Trajectory, tau: Array
) -> float:
    """The clearance the OCP adds to ``clearance_margin_m`` at its checked points (every knot and midpoint) [m]:
    ``core.verify.gap_allowance_m`` for checked points half an interval apart, controls linear over it, for
    the longest interval that needs it.

    The intervals are ``T * tau`` with T free; the warm start's duration stands for T (the refinement
    re-estimates it from each result: a solution much longer than its warm start may dip below the margin
    between points, the verifier then fails it and the next round plans from it). On a uniform mesh every
    interval is alike. A refined mesh (denser where the last result failed) has long intervals too: one counts
    only if the warm start (then the last result) comes within the margin plus the longest interval's allowance
    of an obstacle or wall on it; far from everything a long interval needs none, and should the solution
    still dip there, the verifier fails it and the next mesh is dense there too."""
    T = max(warm.duration, 1e-3)
    h = T * np.asarray(tau, dtype=float)
    margin = options.clearance_margin_m
    need = np.array(
        [gap_allowance_m(problem.vehicle, 0.5 * hk, margin, sign, rate_interval_s=hk) for hk in h]
    )
    if float(np.ptp(h)) <= 1e-9 * T:
        return float(need.max())
    knots = np.concatenate([[0.0], np.cumsum(h)])
    knots[-1] = warm.duration
    times = np.sort(np.concatenate([knots, 0.5 * (knots[1:] + knots[:-1])]))
    clear = problem.body_clearance(warm.state_at(times), times)  # knot, mid, knot, mid, ...
    per_interval = np.minimum(np.minimum(clear[0:-1:2], clear[1::2]), clear[2::2])
    near = per_interval < margin + float(need.max())
    return float(need[near].max()) if near.any() else 0.0


def planning_options(
    problem: PlanningProblem, options: OCPOptions, sign: int, warm: Trajectory, tau: Array
) -> OCPOptions:
    """``options`` with the clearance the NLP demands at its points: the margin plus the between-points
    allowance (:func:`clearance_allowance_m`)."""
    extra = clearance_allowance_m(problem, options, sign, warm, tau)
    return dataclasses.replace(options, clearance_margin_m=options.clearance_margin_m + extra)


class MinTimeOCP:
    """Refines a feasible trajectory of ``problem`` to (locally) minimum time. ``sign`` selects the dynamics
    (0 intact, +-1 broken motor with its speed bound and yaw bias)."""

    def __init__(self, problem: PlanningProblem, options: OCPOptions | None = None, sign: int = 0) -> None:
        self.problem = problem
        self.options = options or OCPOptions()
        self.sign = sign

    def solve(
        self,
        warm: Trajectory,
        termination: Termination | None = None,
        intervals: int | None = None,
        on_iteration: Callable[[int, float], None] | None = None,
        mesh: Array | None = None,
    ) -> OCPResult:
        """Solve warm-started from ``warm`` (any hold; sampled at the knots). ``warm.states[0]`` is the start.
        ``on_iteration(k, objective)`` is called after each solver iteration. With ``solver = fatrop`` a
        failed fatrop solve falls back to IPOPT; the result's ``solver`` says which one answered."""
        opt, problem = self.options, self.problem
        N = intervals if intervals is not None else opt.intervals_for(warm.duration)
        tau = np.full(N, 1.0 / N) if mesh is None else np.asarray(mesh, dtype=float) / float(np.sum(mesh))
        posed = planning_options(problem, opt, self.sign, warm, tau)
        field = self.field()
        data = problem_data(problem, posed, self.sign, warm, N, mesh, field)
        if data.unfit:  # nothing to solve: say why, before any build
            return OCPResult(
                warm, False, f"not posed: {data.unfit}", 0, math.inf, 0.0, 0.0, True, N, math.inf
            )
        # fatrop's shooting transcription holds no distance field: scenes with meshes or clouds use IPOPT.
        fatrop = field is None
        if fatrop and opt.solver is OCPSolver.FATROP and problem.objective is Objective.MIN_TIME:
            first = self._run(OCPSolver.FATROP, data, termination, on_iteration)
            stopped = termination is not None and termination.should_stop()
            if first.success or stopped:
                return first
            log.info("fatrop failed (%s); falling back to IPOPT", first.solver_status)
            second = self._run(OCPSolver.IPOPT, data, termination, on_iteration)
            return dataclasses.replace(
                second,
                solver_status=f"fatrop {first.solver_status}; ipopt {second.solver_status}",
                solve_time_s=first.solve_time_s + second.solve_time_s,
                build_time_s=first.build_time_s + second.build_time_s,
                iterations=first.iterations + second.iterations,
            )
        return self._run(OCPSolver.IPOPT, data, termination, on_iteration)

    def field(self, termination: Termination | None = None) -> DistanceField | None:
        """The distance field of the scene's meshes and clouds (built once per assets, pose, step and cap;
        the cap from the body's largest required clearance). A build that ``termination`` stops raises
        ``PlanningStopped`` (``planning.stages.ocp_stage`` builds it so, before any NLP)."""
        return scene_field(
            self.problem, self.options.field_step_m, self.options.clearance_margin_m, termination
        )

    def _key(self, solver_name: OCPSolver, intervals: int) -> _ShapeKey:
        """The cache key of this problem's NLP with ``intervals`` for ``solver_name``."""
        problem = self.problem
        field = self.field()
        return _ShapeKey(
            intervals,
            obstacle_counts(problem.scene),
            problem.vehicle.body,
            problem.objective,
            self.options.max_iter,
            self.options.tol,
            problem.goal.yaw is not None,
            solver_name,
            moving_shape(problem.scene),
            "" if field is None else field.digest,
            self.options.zero_multipliers,
        )

    def build_cost_s(self, warm: Trajectory, intervals: int | None = None) -> float:
        """Estimated wall time [s] to build the NLPs a solve from ``warm`` would need (0 when they are cached):
        the NLP's predicted instructions (``ocp.nlp_size``) at this process's build rate (fatrop: its NLP and
        the IPOPT fallback's). A build cannot be stopped, so a stage with less time left does not start it."""
        opt = self.options
        N = intervals if intervals is not None else opt.intervals_for(warm.duration)
        solvers = [OCPSolver.IPOPT]
        fatrop = not any(not isinstance(o, Box | Cylinder | Sphere) for o in self.problem.scene.obstacles)
        if fatrop and opt.solver is OCPSolver.FATROP and self.problem.objective is Objective.MIN_TIME:
            solvers.insert(0, OCPSolver.FATROP)
        total = 0.0
        for name in solvers:
            key = self._key(name, N)
            if key not in _CACHE:
                shape = _shape(key)
                total += BUILD_OVERHEAD_S + _BUILD_RATE[shape.field] * shape.instructions
                total += derive_cost_s(key.field)
        return total

    def _run(
        self,
        solver_name: OCPSolver,
        data: ProblemData,
        termination: Termination | None,
        on_iteration: Callable[[int, float], None] | None,
    ) -> OCPResult:
        """One solve with ``solver_name`` (its NLP built once per shape and cached)."""
        key = self._key(solver_name, data.intervals)
        derive_s = 0.0 if key in _CACHE else derive_cost_s(key.field)
        built, cached = _get(key, len(data.parameters))
        if not cached:
            # The spline's one-time derivation (the first NLP on a field) is not the NLP's own rate.
            shape = _shape(key)
            own_s = BUILD_OVERHEAD_S + _BUILD_RATE[shape.field] * shape.instructions
            if derive_s > 0.0:
                note_built(key.field, max(built.build_time_s - own_s, 0.0))
            else:
                note_built(key.field, 0.0)
                _learn_build_rate(built.build_time_s, shape)
        arrays = _arrays(built, data, key.final_yaw)
        solved = _solve(built, arrays, termination, on_iteration)
        return self._result(solved, arrays, built, data, termination, solver_name, cached)

    def _result(
        self,
        solved: _Solved,
        arrays: _Arrays,
        built: _Built,
        data: ProblemData,
        termination: Termination | None,
        solver_name: OCPSolver,
        cached: bool,
    ) -> OCPResult:
        """The OCPResult of one solve: its iterate as a trajectory, the status and the constraint violation."""
        N = data.intervals
        lbx, ubx, w0, lbg, ubg, _ = arrays
        sol, stats = solved.solution, solved.stats
        if sol is None:
            w = w0
            g = np.full(len(lbg), np.nan)
            objective = float("nan")
        else:
            w = np.asarray(sol["x"]).reshape(-1)
            g = np.asarray(sol["g"]).reshape(-1)
            objective = float(sol["f"])
        viol = float(
            max(
                np.nanmax(np.maximum(lbg - g, 0), initial=0),
                np.nanmax(np.maximum(g - ubg, 0), initial=0),
                np.max(np.maximum(lbx - w, 0)),
                np.max(np.maximum(w - ubx, 0)),
            )
        )
        if built.layout is not None:
            T, X, U = shooting_solution(w, built.layout)
        else:
            T = float(w[0])
            X = w[1 : 1 + 6 * (N + 1)].reshape(N + 1, 6)
            U = w[1 + 6 * (N + 1) : 1 + 9 * (N + 1)].reshape(N + 1, 3)
        T = max(T, 1e-3)
        times = T * np.concatenate([[0.0], np.cumsum(data.tau)])
        times[-1] = T
        traj = Trajectory(times, X, U, ControlHold.LINEAR, sign=self.sign)
        success = bool(stats.get("success", False)) and not solved.error
        # fatrop reports a numeric code; name success the same way for both solvers.
        status = solved.error or (
            "Solve_Succeeded" if success else str(stats.get("return_status", "unknown"))
        )
        if solved.stopped:
            status = "Cancelled" if termination is not None and termination.cancelled else "Deadline_Reached"
        success = success and not solved.stopped
        iters = int(stats.get("iter_count", solved.iterations))
        log.info(
            "ocp[%s]: %s after %d iterations, T = %.3f s, violation %.2e, %.3f s",
            solver_name,
            status,
            iters,
            T,
            viol,
            solved.solve_time_s,
        )
        return OCPResult(
            trajectory=traj,
            success=success,
            solver_status=status,
            iterations=iters,
            constraint_violation=viol,
            solve_time_s=solved.solve_time_s,
            build_time_s=0.0 if cached else built.build_time_s,
            cached=cached,
            intervals=N,
            objective=objective,
            solver=solver_name,
        )
