"""ContingencyOCP: the switched-dynamics plan for a rope plane, so that a motor lost there never strands the drone.

Two ways to solve it (``ContingencyOptions.method``): staged (:meth:`ContingencyOCP.solve_staged`, the default:
the plain plan retimed to cross at the broken bound, then each broken branch on its own from that crossing,
kept from its warm start near its bound or solved with ``ocp.recovery``'s NLP from the crossing state), and the
coupled NLP of all phases at once (:meth:`ContingencyOCP.solve`), described below.

Phases (Hermite-Simpson collocation each, ``ocp.collocation``):

- phase 0, intact dynamics, from the start to a crossing state on the rope plane (its time free);
- from that shared crossing state, three branches to the goal, each with its own free duration: ``intact``
  (s = 0), ``plus`` (s = +1) and ``minus`` (s = -1). The broken branches fly with the speed bound
  ``kappa * v_max`` and the yaw drift ``s * eps_psi``; the bound holds from the strike on, so the crossing speed is
  at most ``kappa * v_max`` too. Nothing before the crossing depends on s. Every branch starts from the phase 0
  controls at the crossing (the intact branch and phase 0 form one nominal trajectory).

The plan crosses the plane exactly once: phase 0 stays on the start's side (at every knot and midpoint), the
branches on the goal's side. Objective, by mode (arrival times ``T0 + T_b``): ``nominal`` - the intact arrival,
with the broken branches only required to reach the goal (their durations weigh 10 %, so that they are
themselves near-minimum-time); ``worst_case`` - the largest arrival (an epigraph variable); ``expected`` -
``(1 - p) T_intact + p/2 (T_plus + T_minus)``. One NLP serves all three modes: the mode's weights are parameters.

Warm start: phase 0 and the intact branch from the plain minimum-time plan, slowed along its own path to cross
at the broken bound (braking to it and accelerating from it at ``accel_max``), split at its crossing; the
broken branches from that plan's path after the crossing flown at ``kappa * v_max`` with the yaw drift
cancelled (``plain``), from the lower bound's taut path from the crossing point at ``kappa * v_max``
(``guide``), or from trajectories the caller gives by sign (the pipeline's sampler seeds,
``planning.contingency``). The epigraph variable is fixed where its mode gives it no weight (free above, the
barrier would chase it to infinity). Every branch is verified under its own dynamics from the crossing state (RK4 at <= 10 ms, bounds with the
broken speed bound, FCL clearance, goal), and the nominal trajectory from the start.

Moving obstacles (``core.geometry.moving``): every phase is constrained against them at each knot and midpoint at its
own scene time (phase 0 from t = 0, every branch from the free crossing time ``T0``); their padded shape joins
the NLP cache key and their waypoints the parameters (last), as in ``ocp.min_time``. Branches are verified at
scene time ``crossing time + branch time`` (given branch warm starts are expected on the scene's clock shifted
to the warm start's crossing, :meth:`ContingencyOCP.branch_start`), and a re-solve from a measured state (``planning.recovery``, with
``ocp.recovery``) plans and verifies on the clock shifted to the strike time. The guide warm start ignores time.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.geometry.grid import OccupancyGrid, straight_lower_bound
from kinopt.core.geometry.scene import RopePlane
from kinopt.core.geometry.sdf import DistanceField
from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, Body
from kinopt.core.verify import FlownTrajectory, Verifier, gap_allowance_m
from kinopt.ocp.bounds import ProblemData, _body_speed, problem_data
from kinopt.ocp.cache import NLP_CACHE, KeyView, cached_nlp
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
from kinopt.ocp.options import (
    BranchWarmStart,
    ContingencyMethod,
    ContingencyMode,
    ContingencyOptions,
    OCPOptions,
)
from kinopt.ocp.recovery import RecoveryOCP
from kinopt.ocp.warm_start import guide_warm_start, retimed

log = logging.getLogger(__name__)

State6 = tuple[float, float, float, float, float, float]
BRANCHES: tuple[tuple[str, int], ...] = (("intact", 0), ("plus", 1), ("minus", -1))
# IPOPT's first barrier parameter. From the slowed plain plan the warm start is close; at the plain OCP's 1e-2
# the first steps left it (the objective up 20 %) and crawled back, up to 173 iterations on the pillars past
# the plane where 1e-3 takes 23 (docs/benchmarks.md, "Contingency benchmark").
CONTINGENCY_MU_INIT = 1e-3
# Retimings of the staged nominal, each aiming its crossing speed lower by what the last one's flight exceeded
# the broken bound by (one correction is the rule: the excess is the cap's rounded corner, about a * dt).
CROSSING_SPEED_ROUNDS = 3
# The staged nominal's retiming step [s]: the rounded corner, and so the crossing speed given up to it, scales
# with it (0.02 s: 8.6 mm/s, 13 ms of arrival on the open crossing; 0.005 s: 3 ms, for twice the stage's time).
STAGED_STEP_S = 0.02
CORNER_AIM = 0.6  # the first retiming aims this many (a * its step at the crossing) under the bound


@dataclass(frozen=True)
class Branch:
    """One branch from the crossing state: trajectory (times from 0 at the crossing), duration [s], arrival
    [s] (crossing time + duration), certificate under the branch's own dynamics."""

    name: str
    sign: int
    trajectory: Trajectory
    duration_s: float
    arrival_s: float
    certificate: Certificate


@dataclass(frozen=True)
class ContingencyPlan:
    """The answer of a contingency plan. ``nominal``: the intact trajectory from the start to the goal (phase 0
    then the intact branch); ``price_of_robustness_s``: nominal arrival minus the plain plan's duration."""

    mode: ContingencyMode
    strike_probability: float
    crossing_time_s: float
    crossing_state: tuple[float, ...]
    nominal: Trajectory
    nominal_certificate: Certificate
    branches: tuple[Branch, ...]
    crossings: int
    verified: bool
    reason: str
    solver_status: str
    iterations: int
    solve_time_s: float
    build_time_s: float
    plain_duration_s: float
    price_of_robustness_s: float
    method: ContingencyMethod = ContingencyMethod.COUPLED

    def branch(self, sign: int) -> Branch:
        return next(b for b in self.branches if b.sign == sign)


def crossing_count(plane: RopePlane, points: Array, tol: float = 1e-6) -> int:
    """How many times a polyline of points (m, >= 2) passes from one side of the plane to the other."""
    s = plane.side(points)
    s = s[np.abs(s) > tol]
    return int(np.count_nonzero(np.diff(np.sign(s)) != 0))


def first_crossing_time(plane: RopePlane, times: Array, states: Array) -> float | None:
    """Time [s] of the first crossing of a densely sampled trajectory, linearly interpolated."""
    s = plane.side(states)
    idx = np.flatnonzero(np.sign(s[1:]) != np.sign(s[:-1]))
    if idx.size == 0:
        return None
    i = int(idx[0])
    frac = s[i] / (s[i] - s[i + 1]) if s[i] != s[i + 1] else 0.0
    return float(times[i] + frac * (times[i + 1] - times[i]))


@dataclass(frozen=True)
class _Key:
    n0: int
    nb: int
    counts: tuple[int, int, int]
    body: Body
    max_iter: int
    tol: float
    moving: MovingShape = MovingShape()  # padded; empty without moving obstacles (static keys unchanged)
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
    speed_rows_0: np.ndarray
    speed_rows_intact: np.ndarray
    speed_rows_broken: np.ndarray
    theta_rows_0: np.ndarray
    theta_rows_b: np.ndarray
    midpoint_rows: np.ndarray  # the lifted midpoint positions' rows (equalities), phase by phase
    build_time_s: float
    lock: threading.Lock
    callback: IterationCallback


# This module's entries of the process's bounded NLP cache (``ocp.cache``: least recently used first out).
_CACHE = KeyView(NLP_CACHE, _Key)


class _Rows:
    """The NLP's constraints as they are added: expressions, bounds and a tag per row (the rows whose limits
    are set per solve: ``speed_0``, ``speed_intact``, ``speed_broken``, ``theta_0``, ``theta_b``)."""

    def __init__(self) -> None:
        self.g: list[Any] = []
        self.lo: list[float] = []
        self.hi: list[float] = []
        self.tags: list[str] = []

    def add(self, expr: Any, a: float, b: float, tag: str = "") -> None:
        m = int(expr.shape[0])
        self.g.append(expr)
        self.lo.extend([a] * m)
        self.hi.extend([b] * m)
        self.tags.extend([tag] * m)

    def add_phase(self, ph: Any, speed_tag: str, theta_tag: str) -> None:
        """A phase's defects and lifted midpoints' rows, midpoint pitch and speed rows (tagged), and clearance
        blocks."""
        self.add(ph.defects, 0.0, 0.0)
        if ph.mid_defects is not None:
            self.add(ph.mid_defects, 0.0, 0.0, "midpoint")
        n = int(ph.x_mid.shape[1])
        self.add(ph.g_mid[: 2 * n], 0.0, 0.0, theta_tag)
        self.add(ph.g_mid[2 * n :], 0.0, 0.0, speed_tag)
        for blk in ph.g_obs:
            self.add(blk, 0.0, np.inf)

    def rows(self, tag: str) -> np.ndarray:
        return np.flatnonzero(np.asarray(self.tags) == tag)


def _side(plane_a: Any, plane_n: Any, points: Any) -> Any:
    """(6, M) -> (M, 1): signed distance of the points to the plane through ``plane_a`` with normal ``plane_n``."""
    return ca.vec(ca.mtimes(plane_n.T, points[0:2, :] - ca.repmat(plane_a, 1, int(points.shape[1]))).T)


def _build(key: _Key) -> _Built:
    """Transcribe the multi-phase NLP of one shape (see the module docstring). It stays one function, longer
    than most, because the transcription reads best in one place: the parameter vector's layout, phase 0, then
    the three branches sharing its crossing state, each constraint next to the variables it binds."""
    t0 = time.perf_counter()
    N0, Nb, body, counts = key.n0, key.nb, key.body, key.counts
    n_sph = len(body.radii)
    goal_c, goal_r = ca.SX.sym("goal_c", 3), ca.SX.sym("goal_r")
    required, umax, w_rate = ca.SX.sym("required", n_sph), ca.SX.sym("umax", 3), ca.SX.sym("w_rate")
    eps = ca.SX.sym("eps")
    obs = ca.SX.sym("obs", obstacle_parameters_size(counts))
    tau0, taub = ca.SX.sym("tau0", N0), ca.SX.sym("taub", Nb)
    plane_a, plane_n, side0 = ca.SX.sym("plane_a", 2), ca.SX.sym("plane_n", 2), ca.SX.sym("side0")
    coef = ca.SX.sym("coef", 5)
    # Moving obstacles (ocp.obstacles.moving_parameters), last: once with the intact body speed bound (phase 0
    # and the intact branch), once with the broken one (the broken branches). Empty without moving obstacles.
    mshape = key.moving
    mov0 = ca.SX.sym("mov0", mshape.parameters_size)
    movb = ca.SX.sym("movb", mshape.parameters_size)
    field_fn, field_extra = field_symbols(key.field, n_sph)  # every phase holds the meshes and clouds
    P = ca.vertcat(
        goal_c,
        goal_r,
        required,
        umax,
        w_rate,
        eps,
        obs,
        tau0,
        taub,
        plane_a,
        plane_n,
        side0,
        coef,
        mov0,
        movb,
        field_extra,
    )

    T0 = ca.SX.sym("T0")
    X0 = ca.SX.sym("X0", 6, N0 + 1)
    U0 = ca.SX.sym("U0", 3, N0 + 1)
    z = ca.SX.sym("z")
    w: list[Any] = [T0, ca.vec(X0), ca.vec(U0)]
    rows = _Rows()

    # What every phase shares: the bounds, the static obstacles, the body, the field.
    phase = partial(
        hermite_simpson_phase,
        umax=umax,
        obs=obs,
        counts=counts,
        body=body,
        required=required,
        moving=mshape,
        field=field_fn,
        field_extra=field_extra,
    )
    # Each phase's midpoint positions are variables of their own (as in ocp.min_time: the midpoints'
    # clearance and plane rows then read three variables, not both knots and the duration), before z in w;
    # not without static obstacles or a field (key.lifted).
    mids = [ca.SX.sym("Pm0", 3, N0)] if key.lifted else []
    ph0 = phase(X0, U0, T0, tau0, 0.0, moving_params=mov0, t_offset=0.0, p_mid=mids[0] if mids else None)
    rows.add_phase(ph0, "speed_0", "theta_0")
    # Phase 0 stays on the start's side and ends on the plane.
    rows.add(side0 * _side(plane_a, plane_n, ca.horzcat(X0[:, 1:N0], ph0.x_mid)), 0.0, np.inf)
    rows.add(_side(plane_a, plane_n, X0[:, N0 : N0 + 1]), 0.0, 0.0)
    J = coef[4] * z + coef[0] * T0 + w_rate * ph0.reg
    for bi, (name, sign) in enumerate(BRANCHES):
        Tb = ca.SX.sym(f"T_{name}")
        Xr = ca.SX.sym(f"X_{name}", 6, Nb)
        Xb = ca.horzcat(X0[:, N0], Xr)
        # Every branch starts from the controls at the crossing (continuous through the strike: the broken
        # plan may steer away at once, but from where the controls were).
        Ur = ca.SX.sym(f"U_{name}", 3, Nb)
        Ub = ca.horzcat(U0[:, N0], Ur)
        w.extend([Tb, ca.vec(Xr), ca.vec(Ur)])
        # The branch starts at the crossing, scene time T0 (free): its moving obstacles are posed from there.
        mov = mov0 if sign == 0 else movb
        if key.lifted:
            mids.append(ca.SX.sym(f"Pm_{name}", 3, Nb))
        p_mid = mids[-1] if key.lifted else None
        ph = phase(Xb, Ub, Tb, taub, sign * eps, moving_params=mov, t_offset=T0, p_mid=p_mid)
        rows.add_phase(ph, "speed_intact" if sign == 0 else "speed_broken", "theta_b")
        rows.add(-side0 * _side(plane_a, plane_n, ca.horzcat(Xr, ph.x_mid)), 0.0, np.inf)
        dg = Xb[0:3, Nb] - goal_c
        rows.add(ca.dot(dg, dg) - goal_r**2, -np.inf, 0.0)
        rows.add(z - T0 - Tb, 0.0, np.inf)
        J += coef[1 + bi] * Tb + w_rate * ph.reg
    w.extend(ca.vec(m) for m in mids)
    w.append(z)
    nlp = {"x": ca.vertcat(*w), "p": P, "f": J, "g": ca.vertcat(*rows.g)}
    callback = IterationCallback(int(nlp["x"].shape[0]), int(nlp["g"].shape[0]), int(P.shape[0]))
    return _Built(
        ipopt_solver("contingency", nlp, callback, key.max_iter, key.tol, mu_init=CONTINGENCY_MU_INIT),
        int(nlp["x"].shape[0]),
        np.asarray(rows.lo),
        np.asarray(rows.hi),
        rows.rows("speed_0"),
        rows.rows("speed_intact"),
        rows.rows("speed_broken"),
        rows.rows("theta_0"),
        rows.rows("theta_b"),
        rows.rows("midpoint"),
        time.perf_counter() - t0,
        threading.Lock(),
        callback,
    )


def _shape(key: _Key) -> NLPShape:
    """The size model's view of a key (``ocp.nlp_size``): phase 0 and three branches, one collocation each."""
    return NLPShape.of(key.n0 + 3 * key.nb, key.counts, key.moving, key.body, phases=4, field=bool(key.field))


def _get(key: _Key) -> tuple[_Built, bool]:
    """The NLP of ``key`` and True when it was cached, else built now (``ocp.cache.cached_nlp``)."""
    return cached_nlp(key, _Built, _shape(key), "the contingency NLP", lambda: _build(key))


def _resample(traj: Trajectory, n: int) -> tuple[Array, Array]:
    t = np.linspace(traj.times[0], traj.times[-1], n + 1)
    return traj.state_at(t), traj.control_at(t)


@dataclass(frozen=True, eq=False)
class _WarmStart:
    """The NLP's warm start: the plain plan split at its crossing (time ``tc`` [s], state ``xc`` (6,)) into
    phase 0 (``x0``, ``u0`` at the ``n0 + 1`` knots ``t0``) and the intact branch (``xi``, ``ui``, ``nb + 1``
    knots); the broken branches' (states, controls, duration [s]) by sign; ``template``: the broken branches'
    bounds template (a trajectory from the crossing: the guide when a branch starts from it, else the longest
    broken warm start)."""

    tc: float
    xc: Array
    n0: int
    nb: int
    t0: Array
    x0: Array
    u0: Array
    xi: Array
    ui: Array
    template: Trajectory
    broken: dict[int, tuple[Array, Array, float]]
    intact_s: float


@dataclass(frozen=True, eq=False)
class _Limits:
    """The per-knot limits of ``ocp.bounds`` for phase 0 (``intact``), the intact branch (``intact_b``) and the
    broken branches (``broken``), and the OCP options they were posed with (``posed``: the clearance margin
    plus the between-points allowance of the phase that needs the most, ``core.verify.gap_allowance_m``)."""

    intact: ProblemData
    intact_b: ProblemData
    broken: ProblemData
    posed: OCPOptions


def _constraint_limits(built: _Built, limits: _Limits) -> tuple[Array, Array]:
    """lbg, ubg: pitch and speed limits between knots depend on each phase's interval length (the bulge
    back-off), so they are set per solve."""
    intact, intact_b, broken = limits.intact, limits.intact_b, limits.broken
    lbg, ubg = built.lbg.copy(), built.ubg.copy()
    lbg[built.theta_rows_0], ubg[built.theta_rows_0] = -intact.theta_max, intact.theta_max
    lbg[built.theta_rows_b], ubg[built.theta_rows_b] = -broken.theta_max, broken.theta_max
    lbg[built.speed_rows_0], ubg[built.speed_rows_0] = -intact.speed_max, intact.speed_max
    lbg[built.speed_rows_intact], ubg[built.speed_rows_intact] = -intact_b.speed_max, intact_b.speed_max
    lbg[built.speed_rows_broken], ubg[built.speed_rows_broken] = -broken.speed_max, broken.speed_max
    return lbg, ubg


def _solve_nlp(
    built: _Built,
    arrays: tuple[Array, Array, Array, Array, Array, Array],
    termination: Termination | None,
) -> tuple[Array, dict[str, Any], float]:
    """One solve of a cached NLP from (w0, lbx, ubx, lbg, ubg, p): the solution vector, the solver's stats (a
    stop on ``termination`` reported as ``Cancelled`` or ``Deadline_Reached``) and the solve time [s]."""
    w0, lbx, ubx, lbg, ubg, p = arrays
    with built.lock:
        built.callback.begin(termination, None)
        t_solve = time.perf_counter()
        sol = built.solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=p)
        solve_time = time.perf_counter() - t_solve
        stats = dict(built.solver.stats())
        if built.callback.stopped:
            stats["success"] = False
            stats["return_status"] = (
                "Cancelled" if termination and termination.cancelled else "Deadline_Reached"
            )
        built.callback.termination = None
    return np.asarray(sol["x"]).reshape(-1), stats, solve_time


def _after(traj: Trajectory, t: float, x: Array) -> Trajectory:
    """``traj`` from time ``t`` [s] on, times from 0, its first state ``x`` (6,) (``traj``'s state there):
    with a linear hold the controls after ``t`` are exactly ``traj``'s."""
    later = traj.times[traj.times > t + 1e-9]
    times = np.concatenate([[t], later])
    states = traj.state_at(times)
    states[0] = x
    return Trajectory(times - t, states, traj.control_at(times), ControlHold.LINEAR, sign=traj.sign)


class ContingencyOCP:
    """Plans the contingency for ``problem`` (which must have a rope plane with start and goal on opposite
    sides) from a plain minimum-time trajectory (verified, intact), posed by ``options`` and transcribed with
    ``ocp`` (the plan's OCP options: intervals, margins, tolerances)."""

    def __init__(self, problem: PlanningProblem, options: ContingencyOptions, ocp: OCPOptions) -> None:
        if problem.scene.rope_plane is None:
            raise ValueError("the scene has no rope plane")
        self.problem = problem
        self.options = options
        self.ocp = ocp
        self.plane = problem.scene.rope_plane

    def branch_start(self, plain: Trajectory) -> tuple[float, Array]:
        """Where the branches start on the warm start from ``plain`` (:meth:`_slowed_to_cross`): its crossing
        time [s] and the state (6,) there, the speed within the broken bound (the start of the broken branches'
        given warm starts, on the scene's clock from that time)."""
        tc, xc = self._slowed_crossing(plain, Verifier(self.problem))[1:]
        return tc, self._broken_start(xc)

    def _slowed_crossing(self, plain: Trajectory, verifier: Verifier) -> tuple[Trajectory, float, Array]:
        """``plain`` slowed to cross at the broken bound, its crossing time [s] and state (6,) there."""
        nominal, tc = self._slowed_to_cross(plain, self._crossing(plain, verifier)[0])
        return nominal, tc, nominal.state_at(np.array([tc]))[0]

    def _crossing(self, plain: Trajectory, verifier: Verifier) -> tuple[float, Array]:
        tc = self._flown_crossing(plain, verifier)[0]
        return tc, plain.state_at(np.array([tc]))[0]

    def _flown_crossing(self, plain: Trajectory, verifier: Verifier) -> tuple[float, FlownTrajectory]:
        """``plain``'s first crossing time [s] on its re-flight, and the re-flight; raises ``ValueError`` when it
        does not cross."""
        flown = verifier.fly(plain)
        tc = first_crossing_time(self.plane, flown.times, flown.states)
        if tc is None:
            raise ValueError("the plain trajectory does not cross the rope plane")
        return tc, flown

    def _broken_start(self, xc: Array) -> Array:
        v_max = self.problem.vehicle.speed_max(1)
        start_b = xc.copy()
        start_b[5] = float(np.clip(start_b[5], -v_max, v_max))
        return start_b

    def solve(
        self,
        plain: Trajectory,
        termination: Termination | None = None,
        branch_warm_starts: Mapping[int, Trajectory] | None = None,
    ) -> ContingencyPlan:
        """Solve warm-started from ``plain``; the broken branch of sign s from ``branch_warm_starts[s]`` when
        given (a trajectory from :meth:`branch_start`'s state, times from 0), else from the guide."""
        problem, opt = self.problem, self.ocp
        verifier = Verifier(problem, required_clearance_m=opt.clearance_margin_m)
        warm = self._warm_start(plain, verifier, branch_warm_starts or {})
        mshape = moving_shape(problem.scene)
        limits = self._limits(warm)
        # The plain plan's field, as a rule (the cap's rounding absorbs the posed margin's extra).
        field = scene_field(problem, opt.field_step_m, limits.posed.clearance_margin_m)
        key = _Key(
            warm.n0,
            warm.nb,
            obstacle_counts(problem.scene),
            problem.vehicle.body,
            opt.max_iter,
            opt.tol,
            mshape,
            "" if field is None else field.digest,
        )
        built, cached = _get(key)
        lbx, ubx, w0 = self._variables(warm, limits, key.lifted)
        assert lbx.shape == (built.n_w,)
        lbg, ubg = _constraint_limits(built, limits)
        p = self._parameters(warm, limits, mshape, field)
        wv, stats, solve_time = _solve_nlp(built, (w0, lbx, ubx, lbg, ubg, p), termination)
        return self._assemble(
            wv, stats, warm.n0, warm.nb, solve_time, 0.0 if cached else built.build_time_s, plain, verifier
        )

    def solve_staged(self, plain: Trajectory, termination: Termination | None = None) -> ContingencyPlan:
        """The staged solve (docs/design.md, "Staged solve"): the nominal is ``plain`` retimed to cross at the
        broken bound (:meth:`_slowed_to_cross`), each broken branch is solved from that crossing on its own
        (:meth:`_staged_branch`). Verified like the coupled plan; the caller falls back to :meth:`solve` when it
        is not."""
        t_begin = time.perf_counter()
        problem, opt = self.problem, self.ocp
        verifier = Verifier(problem, required_clearance_m=opt.clearance_margin_m)
        # Retimed from the plain plan's own flight (10 ms steps), not from its knots: a linear interpolant of
        # knots 0.3 s apart is off the flown yaw and pitch in turns by more than the verifier's tolerance.
        tc0, flown_plain = self._flown_crossing(plain, verifier)
        fine = Trajectory(
            flown_plain.times, flown_plain.states, plain.control_at(flown_plain.times), ControlHold.LINEAR
        )
        v_b, v_max, a = (
            problem.vehicle.speed_max(1),
            problem.vehicle.bounds.speed_max,
            problem.vehicle.bounds.accel_max,
        )
        # The corner's rounding: the acceleration's central difference over a retimed step of about
        # STAGED_STEP_S * v_max / v_b costs a flown crossing about half of that times a faster than the knots say
        # (measured 8.6 mm/s at the defaults); aimed lower by 0.6 of it, one retiming is the rule.
        target = v_b - CORNER_AIM * a * STAGED_STEP_S * v_max / v_b
        for _ in range(CROSSING_SPEED_ROUNDS):
            nominal, tc = self._slowed_to_cross(fine, tc0, target, STAGED_STEP_S)
            flown = verifier.fly(nominal)
            # The crossing as flown (not the retimed knots' interpolation): the branches' re-flights then continue
            # the nominal's own. Flown, the retimed speed dips less than the knots say (the acceleration's
            # central difference rounds the cap's corner at the crossing by about a * dt): aim lower by that.
            crossing = first_crossing_time(self.plane, flown.times, flown.states)
            tc = tc if crossing is None else crossing
            xc = np.array([np.interp(tc, flown.times, flown.states[:, i]) for i in range(6)])
            excess = abs(float(xc[5])) - v_b
            if excess <= 0.0:
                break
            target -= excess + 1e-4
        # The answer is the nominal as flown (its 10 ms states with its controls, and a knot at the crossing):
        # its states are what its controls fly (the retimed knots' own are up to 5 mm off). The crossing state is
        # the re-flight's at that knot, so that the intact branch's re-flight from it is the nominal's own to the
        # end (from a state interpolated between samples, a landing's final speed came out 1e-4 m/s over).
        times = np.union1d(flown.times, [tc])
        states = np.column_stack([np.interp(times, flown.times, flown.states[:, i]) for i in range(6)])
        flown_nominal = Trajectory(times, states, nominal.control_at(times), ControlHold.LINEAR)
        nominal_cert, flown = verifier.check(flown_nominal, t0=0.0)
        crossings = crossing_count(self.plane, flown.states)
        xc = flown.states[flown.knot_index[int(np.searchsorted(times, tc))]].copy()
        excess = abs(float(xc[5])) - v_b
        intact = _after(flown_nominal, tc, xc)
        intact_cert = verifier.verify(intact, start=xc, t0=tc, keep_goal_side=True)
        branches = [Branch("intact", 0, intact, intact.duration, tc + intact.duration, intact_cert)]
        notes, iterations, build_s = ["intact: the plain plan retimed to cross at the broken bound"], 0, 0.0
        xb = self._broken_start(xc)
        for name, sign in BRANCHES[1:]:
            stop = termination is not None and termination.should_stop()
            traj, cert, note, its, built_s = self._staged_branch(
                flown_nominal, tc, xb, sign, verifier, termination, stop
            )
            branches.append(Branch(name, sign, traj, traj.duration, tc + traj.duration, cert))
            notes.append(f"{name}: {note}")
            iterations, build_s = iterations + its, build_s + built_s
        above = (
            [f"the nominal crosses at {abs(xc[5]):.4f} m/s, above the broken bound {v_b:.4f} m/s"]
            if excess > 0.0
            else []
        )
        return self._answer(
            plain,
            (tc, xc, flown_nominal, nominal_cert, crossings, tuple(branches)),
            ([], above),
            ("staged: " + "; ".join(notes), iterations, time.perf_counter() - t_begin - build_s, build_s),
            ContingencyMethod.STAGED,
        )

    def _staged_branch(
        self,
        nominal: Trajectory,
        tc: float,
        xb: Array,
        sign: int,
        verifier: Verifier,
        termination: Termination | None,
        stop: bool,
    ) -> tuple[Trajectory, Certificate, str, int, float]:
        """The broken branch of ``sign`` from the crossing state ``xb`` (6,) at scene time ``tc`` [s]: its warm
        start (``nominal``'s path after the crossing at the broken bound, :meth:`_slowed_remainder`) when that
        verifies within ``branch_skip_gap`` of the straight-line bound from ``xb``, else the broken-motor NLP
        from ``xb`` (``ocp.recovery``, warm-started from it; the faster verified of the two). ``stop``: no NLP
        (out of time). Returns the branch, its certificate, a note for ``solver_status``, the NLP's iterations
        and its build time [s]."""
        problem, opt = self.problem, self.ocp
        vehicle = problem.vehicle
        # Capped a hair under the bound (the NLPs' round-off back-off): reached while accelerating, the cap's
        # corner is flown a few um/s over it.
        warm = self._slowed_remainder(nominal, tc, sign, opt.bound_backoff)
        states = warm.states.copy()
        states[0] = xb
        warm = dataclasses.replace(warm, states=states)
        warm_cert = verifier.verify(warm, start=xb, t0=tc, keep_goal_side=True)
        slow = dataclasses.replace(
            vehicle, bounds=dataclasses.replace(vehicle.bounds, speed_max=vehicle.speed_max(sign))
        )
        bound = straight_lower_bound(dataclasses.replace(problem.starting_at(xb), vehicle=slow)).time_s
        gap = warm.duration / bound - 1.0 if bound > 0.0 else math.inf
        if warm_cert.passed and gap <= self.options.branch_skip_gap:
            return warm, warm_cert, f"warm start kept ({100 * gap:.1f} % above its bound)", 0, 0.0
        if stop:
            return warm, warm_cert, "warm start (no time left for its NLP)", 0, 0.0
        sub = problem.starting_at(xb)
        if problem.scene.moving:
            sub = dataclasses.replace(sub, scene=problem.scene.shifted(tc))
        rocp = RecoveryOCP(sub, sign, opt, opt.clearance_margin_m)
        brake = rocp.brake_warm_start()
        t = np.linspace(min(brake.duration, 0.9 * warm.duration), warm.duration, max(len(warm.times), 8))
        states = warm.state_at(t)
        states[0] = brake.states[-1]
        rest = Trajectory(t - t[0], states, warm.control_at(t), ControlHold.LINEAR, sign=sign)
        res = rocp.solve(brake, rest, termination)
        cert = verifier.verify(res.trajectory, start=xb, t0=tc, keep_goal_side=True)
        note = f"NLP {res.solver_status}, {res.iterations} iterations"
        if not warm_cert.passed:
            note += f" (its warm start: {warm_cert.reason})"
        elif gap > self.options.branch_skip_gap:
            note += f" (its warm start {100 * gap:.1f} % above its bound)"
        if cert.passed and (not warm_cert.passed or res.trajectory.duration < warm.duration):
            return res.trajectory, cert, note, res.iterations, res.build_time_s
        if warm_cert.passed:
            return warm, warm_cert, f"warm start kept ({note}, not faster)", res.iterations, res.build_time_s
        return res.trajectory, cert, note, res.iterations, res.build_time_s

    def _warm_start(
        self, plain: Trajectory, verifier: Verifier, branch_warm_starts: Mapping[int, Trajectory]
    ) -> _WarmStart:
        """Phase 0 and the intact branch from the plain plan slowed to cross at the broken bound
        (:meth:`_slowed_to_cross`); the broken branches as configured (``options.branch_warm_start``) unless
        given."""
        problem, opt = self.problem, self.ocp
        vehicle = problem.vehicle
        nominal, tc, xc = self._slowed_crossing(plain, verifier)
        n0 = opt.intervals_for(tc)
        nb = opt.intervals_for(max(nominal.duration - tc, 1.0))
        t0s = np.linspace(0.0, tc, n0 + 1)
        tis = np.linspace(tc, nominal.duration, nb + 1)
        v_b = vehicle.speed_max(1)
        broken_vehicle = dataclasses.replace(
            vehicle, bounds=dataclasses.replace(vehicle.bounds, speed_max=v_b)
        )
        crossing_problem = dataclasses.replace(
            problem, start=tuple(np.clip(xc, -1e9, 1e9)), vehicle=broken_vehicle
        )
        start_b = self._broken_start(xc)
        guide: Trajectory | None = None
        broken: dict[int, tuple[Array, Array, float]] = {}
        sources: list[Trajectory] = []
        for s in (1, -1):
            src = branch_warm_starts.get(s)
            if src is None and self.options.branch_warm_start is BranchWarmStart.PLAIN:
                src = self._slowed_remainder(nominal, tc, s)
            elif src is None:
                # The grid's taut path from the crossing (a Dijkstra and its smoothing: 50 - 80 ms in clutter),
                # only for a branch that starts from it.
                guide = guide or self._guide(crossing_problem, xc, start_b)
                src = guide
            xw_s, uw_s = _resample(src, nb)
            broken[s] = (xw_s, uw_s, src.duration)
            sources.append(src)
        return _WarmStart(
            tc,
            xc,
            n0,
            nb,
            t0s,
            nominal.state_at(t0s),
            nominal.control_at(t0s),
            nominal.state_at(tis),
            nominal.control_at(tis),
            guide or max(sources, key=lambda t: t.duration),
            broken,
            nominal.duration - tc,
        )

    def _guide(self, crossing_problem: PlanningProblem, xc: Array, start_b: Array) -> Trajectory:
        """The guide warm start from the crossing (position of ``xc`` (6,), state ``start_b``) at the broken
        bound (``crossing_problem``'s vehicle): the grid's taut path to the goal, flown as ``ocp.warm_start``
        flies it."""
        problem = self.problem
        grid = OccupancyGrid.shared(problem.scene, problem.vehicle.body.inner_radius)
        path = grid.shortest_path(xc[:3], problem.goal.center_array)
        if path is None:
            path = np.stack([xc[:3], problem.goal.center_array])
        return guide_warm_start(dataclasses.replace(crossing_problem, start=tuple(start_b)), path)

    def _slowed_to_cross(
        self,
        plain: Trajectory,
        tc: float,
        v_cross: float | None = None,
        step_s: float = 0.02,
    ) -> tuple[Trajectory, float]:
        """``plain`` along its own path, no faster than the broken bound at its crossing (time ``tc`` [s]) and
        than braking to it and accelerating from it at ``accel_max`` allow (``ocp.warm_start.retimed``), and
        its crossing time [s]. The plain plan crosses at up to ``v_max``, which the NLP's crossing bound
        forbids: split as it is, its warm start starts infeasible at the crossing (by ``(1 - kappa) v_max``;
        slowed, by the NLP's 0.1 % round-off back-off). ``v_cross``: the crossing speed aimed at [m/s] (default
        the broken bound); ``step_s``: the retiming's sample step [s]."""
        vehicle = self.problem.vehicle
        # At the broken bound itself: the NLP's is backed off from it by 0.1 % (round-off), and a warm start a hair
        # under it was measured no better (the iterations within 2 %).
        v_b, a = vehicle.speed_max(1) if v_cross is None else v_cross, vehicle.bounds.accel_max

        def cap(t: Array, s: Array) -> Array:
            return np.sqrt(v_b**2 + 2.0 * a * np.abs(s - float(np.interp(tc, t, s))))

        nominal = retimed(plain, cap, step_s)
        crossing = first_crossing_time(self.plane, nominal.times, nominal.states)
        if crossing is None:  # not seen on the slowed knots: the plain plan as it is, on its own clock
            return plain, tc
        return nominal, crossing

    def _slowed_remainder(
        self, nominal: Trajectory, tc: float, sign: int, backoff: float = 0.0
    ) -> Trajectory:
        """The broken branch of ``sign``'s warm start: ``nominal`` after its crossing (time ``tc`` [s]) flown at
        most at the broken bound, its turn rate less the yaw drift. A time-scaling of a flyable path: where the
        slowed turn rate leaves room for the drift it is dynamically consistent under the broken dynamics, which
        no taut path is (with the default bounds a turn flown at v_max and slowed to kappa v_max always does:
        ``kappa * omega_max <= omega_max - eps_psi``; a tight turn already slower than that may not, and its
        turn rate is clipped to the bound). ``backoff``: the speed cap's fraction under the broken bound."""
        vehicle = self.problem.vehicle
        v_b = vehicle.speed_max(1) * (1.0 - backoff)
        ts = np.linspace(tc, nominal.duration, max(int(np.ceil((nominal.duration - tc) / 0.02)), 4) + 1)
        rest = Trajectory(ts - tc, nominal.state_at(ts), nominal.control_at(ts), ControlHold.LINEAR)
        slow = retimed(rest, lambda t, _s: np.full_like(t, v_b))
        controls = slow.controls.copy()
        controls[:, 0] -= sign * vehicle.broken.eps_psi
        return Trajectory(slow.times, slow.states, controls, ControlHold.LINEAR, sign=sign)

    def _limits(self, warm: _WarmStart) -> _Limits:
        """The shared per-knot limits of ocp.bounds, once for the intact and once for the broken vehicle."""
        problem = self.problem
        opt = self._posed(warm)
        phase0 = Trajectory(warm.t0, warm.x0, warm.u0, ControlHold.LINEAR)
        return _Limits(
            intact=problem_data(problem, opt, 0, phase0, warm.n0, None),
            intact_b=problem_data(problem, opt, 0, warm.template, warm.nb, None),
            broken=problem_data(problem, opt, 1, warm.template, warm.nb, None),
            posed=opt,
        )

    def _posed(self, warm: _WarmStart) -> OCPOptions:
        """The plan's OCP options with the clearance the NLP demands at its points: the margin plus the largest
        between-points allowance of the phases (one ``required`` parameter serves them all), each phase's
        duration from its warm start."""
        problem, opt = self.problem, self.ocp
        vehicle = problem.vehicle
        broken_s = max(w[2] for w in warm.broken.values())
        # Uniform meshes: the allowance of a phase's (equal) intervals, half an interval between checked points.
        extra = max(
            gap_allowance_m(vehicle, 0.5 * d / n, opt.clearance_margin_m, sign, rate_interval_s=d / n)
            for sign, d, n in (
                (0, warm.tc, warm.n0),
                (0, warm.intact_s, warm.nb),
                (1, broken_s, warm.nb),
            )
        )
        return dataclasses.replace(opt, clearance_margin_m=opt.clearance_margin_m + extra)

    def _variables(self, warm: _WarmStart, limits: _Limits, lifted: bool) -> tuple[Array, Array, Array]:
        """lbx, ubx and w0 for w = [T0, X0, U0, (T_b, X_b, U_b) per branch, P_mid of phase 0 and of each
        branch when ``lifted``, z]. The midpoints start on the warm start's Hermite interpolant, bounded as
        their knots' positions (``ocp.min_time._hs_layout``)."""
        intact, broken, intact_b = limits.intact, limits.broken, limits.intact_b
        n0, tc = warm.n0, warm.tc
        x_lo0, x_hi0 = intact.x_lo.copy(), intact.x_hi.copy()
        x_lo0[n0, 5], x_hi0[n0, 5] = -broken.speed_max, broken.speed_max  # the crossing: broken bound
        lbx: list[Array] = [np.array([1e-3]), x_lo0.reshape(-1), intact.u_lo.reshape(-1)]
        ubx: list[Array] = [np.array([intact.t_max]), x_hi0.reshape(-1), intact.u_hi.reshape(-1)]
        u0w = np.clip(warm.u0, intact.u_lo, intact.u_hi)
        w0: list[Array] = [np.array([tc]), warm.x0.reshape(-1), u0w.reshape(-1)]
        t_max_b = max(10.0 * max(warm.template.duration, *(w[2] for w in warm.broken.values())), 1.0)
        mid_phases = [(x_lo0, x_hi0, warm.x0, u0w, tc, 0.0)]
        eps = self.problem.vehicle.broken.eps_psi
        for _name, sign in BRANCHES:
            d = intact_b if sign == 0 else broken
            xl, xh = d.x_lo[1:], d.x_hi[1:]
            ul, uh = d.u_lo[1:], d.u_hi[1:]
            xw = warm.xi[1:] if sign == 0 else warm.broken[sign][0][1:]
            uw = warm.ui[1:] if sign == 0 else warm.broken[sign][1][1:]
            dur = warm.intact_s if sign == 0 else warm.broken[sign][2]
            lbx += [np.array([1e-3]), xl.reshape(-1), ul.reshape(-1)]
            ubx += [np.array([t_max_b]), xh.reshape(-1), uh.reshape(-1)]
            w0 += [np.array([dur]), xw.reshape(-1), np.clip(uw, ul, uh).reshape(-1)]
            xb, ub = np.vstack([warm.x0[n0], xw]), np.vstack([u0w[n0], np.clip(uw, ul, uh)])
            lo_b, hi_b = np.vstack([x_lo0[n0], xl]), np.vstack([x_hi0[n0], xh])
            mid_phases.append((lo_b, hi_b, xb, ub, dur, sign * eps))
        for lo, hi, x, u, dur, bias in mid_phases if lifted else []:
            m_lo, m_hi, m0 = lifted_midpoints(lo, hi, x, u, np.full(len(x) - 1, dur / (len(x) - 1)), bias)
            lbx.append(m_lo)
            ubx.append(m_hi)
            w0.append(m0)
        if self.options.weights()[4] > 0.0:
            lbx.append(np.array([0.0]))
            ubx.append(np.array([np.inf]))
            # The latest of the warm start's arrivals: the epigraph starts on its constraints.
            w0.append(np.array([tc + max(warm.intact_s, *(w[2] for w in warm.broken.values()))]))
        else:
            # No cost on the epigraph variable: free above, the barrier would chase it to infinity (IPOPT's
            # steps grew to 1e4 for ten iterations). Fixed at the largest arrival the bounds allow, its rows
            # never bind and IPOPT takes it out of the problem.
            z_cap = float(intact.t_max) + t_max_b
            lbx.append(np.array([z_cap]))
            ubx.append(np.array([z_cap]))
            w0.append(np.array([z_cap]))
        return np.concatenate(lbx), np.concatenate(ubx), np.concatenate(w0)

    def _parameters(
        self, warm: _WarmStart, limits: _Limits, mshape: MovingShape, field: DistanceField | None
    ) -> Array:
        """The parameter vector (layout of ``_build``)."""
        problem, opt, plane = self.problem, limits.posed, self.plane
        vehicle, goal = problem.vehicle, problem.goal
        n0, nb = warm.n0, warm.nb
        side0 = float(np.sign(plane.side(problem.start_array)))
        umax = vehicle.bounds.control_max
        required = vehicle.body.radii_array + opt.clearance_margin_m
        return np.concatenate(
            [
                goal.center_array,
                [max(goal.radius - opt.goal_margin_m, 0.5 * goal.radius)],
                required,
                umax,
                [opt.control_rate_weight, vehicle.broken.eps_psi],
                obstacle_parameters(problem.scene),
                np.full(n0, 1.0 / n0),
                np.full(nb, 1.0 / nb),
                plane.a,
                plane.normal,
                [side0],
                self.options.weights(),
                # As ocp.bounds.problem_data: the fastest a body sphere moves, intact and broken.
                moving_parameters(
                    problem.scene, mshape, _body_speed(vehicle.body, limits.intact.speed_max, umax)
                ),
                moving_parameters(
                    problem.scene, mshape, _body_speed(vehicle.body, limits.broken.speed_max, umax)
                ),
                field_parameters(field, required),
            ]
        )

    def _assemble(
        self,
        wv: Array,
        stats: dict[str, Any],
        n0: int,
        nb: int,
        solve_time: float,
        build_time: float,
        plain: Trajectory,
        verifier: Verifier,
    ) -> ContingencyPlan:
        plane = self.plane
        o = 0
        T0 = float(wv[o])
        o += 1
        X0 = wv[o : o + 6 * (n0 + 1)].reshape(n0 + 1, 6)
        o += 6 * (n0 + 1)
        U0 = wv[o : o + 3 * (n0 + 1)].reshape(n0 + 1, 3)
        o += 3 * (n0 + 1)
        t0 = np.linspace(0.0, T0, n0 + 1)
        xc = X0[n0]
        branches: list[Branch] = []
        nominal: Trajectory | None = None
        for name, sign in BRANCHES:
            Tb = float(wv[o])
            o += 1
            Xr = wv[o : o + 6 * nb].reshape(nb, 6)
            o += 6 * nb
            Ur = wv[o : o + 3 * nb].reshape(nb, 3)
            o += 3 * nb
            Xb = np.vstack([xc, Xr])
            Ub = np.vstack([U0[n0], Ur])
            tb = np.linspace(0.0, Tb, nb + 1)
            traj = Trajectory(tb, Xb, Ub, ControlHold.LINEAR, sign=sign)
            # Moving obstacles at crossing time + branch time; no branch may cross back over the plane.
            cert = verifier.verify(traj, start=xc, t0=T0, keep_goal_side=True)
            if sign == 0:
                nominal = Trajectory(
                    np.concatenate([t0, T0 + tb[1:]]),
                    np.vstack([X0, Xr]),
                    np.vstack([U0, Ur]),
                    ControlHold.LINEAR,
                )
            branches.append(Branch(name, sign, traj, Tb, T0 + Tb, cert))
        assert nominal is not None
        nominal_cert, flown = verifier.check(nominal, t0=0.0)
        crossings = crossing_count(plane, flown.states)
        unconverged = (
            []
            if stats.get("success", False)
            else [f"contingency OCP did not converge: {stats.get('return_status')}"]
        )
        status = str(stats.get("return_status", "unknown"))
        return self._answer(
            plain,
            (T0, xc, nominal, nominal_cert, crossings, tuple(branches)),
            (unconverged, []),
            (status, int(stats.get("iter_count", -1)), solve_time, build_time),
            ContingencyMethod.COUPLED,
        )

    def _answer(
        self,
        plain: Trajectory,
        plan: tuple[float, Array, Trajectory, Certificate, int, tuple[Branch, ...]],
        extra_reasons: tuple[list[str], list[str]],
        solver: tuple[str, int, float, float],
        method: ContingencyMethod,
    ) -> ContingencyPlan:
        """The answer of either method from ``plan`` = (crossing time [s], crossing state (6,), nominal, its
        certificate, its crossings, the branches intact first), verified unless a reason is found: the
        method's own (``extra_reasons``: before the common ones, after the crossings), the nominal's, the
        crossings', each branch's; ``solver`` = (status, iterations, solve and build time [s])."""
        tc, xc, nominal, nominal_cert, crossings, branches = plan
        before, after = extra_reasons
        reasons = list(before)
        if not nominal_cert.passed:
            reasons.append(f"nominal: {nominal_cert.reason}")
        if crossings != 1:
            reasons.append(f"the nominal trajectory crosses the rope plane {crossings} times")
        reasons += after
        reasons += [f"{b.name} branch: {b.certificate.reason}" for b in branches if not b.certificate.passed]
        status, iterations, solve_time, build_time = solver
        return ContingencyPlan(
            mode=self.options.mode,
            strike_probability=self.options.strike_probability,
            crossing_time_s=tc,
            crossing_state=tuple(float(v) for v in xc),
            nominal=nominal,
            nominal_certificate=nominal_cert,
            branches=branches,
            crossings=crossings,
            verified=not reasons,
            reason="; ".join(reasons),
            solver_status=status,
            iterations=iterations,
            solve_time_s=solve_time,
            build_time_s=build_time,
            plain_duration_s=plain.duration,
            price_of_robustness_s=branches[0].arrival_s - plain.duration,
            method=method,
        )
