"""EscapePlanner: a safe motion when no plan to the goal is found in time (Hsu et al. section 7.2, "safe mode").

An escape trajectory starts at the problem's start state at t = 0 (scene time ``t0``, 0 by default), is
collision-free against the static scene and the moving obstacles at its own times, keeps every state and
control bound, lasts at least ``horizon_s``, and ends at rest (v = 0) at a position that stays clear, hovering,
for ``EscapeOptions.hold_s`` more (time to compute the next one), or until the scene's horizon
(``Scene.horizon_s``: after it every moving obstacle holds still or has left, so the position is clear for ever;
see :func:`hover_clear`).

Candidates, all simulated at once (NumPy, vectorised over candidates) on a uniform grid of ``step_s``:
``brake now``, then hover; and random sequences of a few constant-control pieces (yaw rate, pitch rate and
acceleration uniform in the control box, the acceleration at full throttle either way half the time), each
followed by straight braking to rest and hovering. Pitch and speed stay within their bounds by clipping the
pitch rate and acceleration step by step (so a piece may saturate: the control then changes at that step).
Braking is ``a = -sign(v) a_max`` and, on the last step, exactly what brings v to 0. Every sample is checked
with extra clearance for the motion between samples (static: ``v_max * step / 2``; moving obstacles:
``core.planners.steering.moving_margin_m``); among the valid candidates the one with the largest minimum clearance is
returned. The first sample checked is one step after the start (the start itself is the caller's).

Same inputs and generator state give the same trajectory (a second batch is drawn only if the first has no
valid candidate and the termination allows it).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from kinopt.core.geometry.clearance import BatchedClearance
from kinopt.core.integrate import rk4_step
from kinopt.core.planners.steering import moving_margin_m
from kinopt.core.problem import PLANE_TOL_M, PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, IndexArray

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EscapeOptions:
    """candidates: random candidates per batch (plus brake-and-hover in the first); batches: most batches
    drawn; pieces_max: constant-control pieces per candidate (1..pieces_max); piece_s: range of a piece's
    duration [s]; step_s: simulation and check step [s]; clearance_margin_m: extra clearance on top of the
    between-sample allowances [m]; hold_s: how long the resting point must stay clear after the escape [s]
    (None: until the scene's horizon, for ever)."""

    candidates: int = 96
    batches: int = 3
    pieces_max: int = 3
    piece_s: tuple[float, float] = (0.3, 1.5)
    step_s: float = 0.1
    clearance_margin_m: float = 0.02
    hold_s: float | None = None


def _hover_slack(
    problem: PlanningProblem,
    positions: Array,
    t_from: Array,
    t_to: float,
    step_s: float,
    margin_m: float,
    clearance: BatchedClearance | None = None,
) -> Array:
    """Smallest clearance above the required one [m] of bodies hovering (v = 0) at states (k, 6) from
    t_from (k,) to t_to [s, scene clock]; >= 0 means clear. Required: margin_m against the static scene,
    margin_m + (obstacle speed + growth speed) * step_s / 2 against the moving obstacles."""
    clear = clearance or BatchedClearance(problem.scene)
    body = problem.vehicle.body
    slack = clear.body_clearance(problem, positions) - margin_m
    moving = problem.scene.moving
    if not moving or positions.shape[0] == 0:
        return slack
    req = margin_m + moving_margin_m(problem, step_s, drone_speed=0.0)
    lo = float(np.min(t_from))
    n = max(1, math.ceil((t_to - lo) / step_s - 1e-9))
    grid = np.append(lo + step_s * np.arange(n), t_to)  # (m,) both ends included
    centers = body.sphere_centers(positions)  # (k, s, 3)
    pts = np.broadcast_to(centers[:, None], (centers.shape[0], grid.size) + centers.shape[1:])
    d = problem.scene.moving_distance(pts, grid[None, :, None])  # (k, m, s)
    d = np.min(d - body.radii_array, axis=-1)
    d = np.where(grid[None, :] >= t_from[:, None] - 1e-12, d, np.inf)  # before its own start: not hovering
    # The grid starts at the earliest t_from; each state's own start is checked exactly too.
    own = np.min(problem.scene.moving_distance(centers, t_from[:, None]) - body.radii_array, axis=-1)
    return np.minimum(slack, np.minimum(np.min(d, axis=1), own) - req)


def hover_clear(
    problem: PlanningProblem,
    state: Array,
    t_from: float,
    t_to: float,
    step_s: float = 0.1,
    margin_m: float = 0.0,
) -> bool:
    """Whether the body hovering at ``state`` (6,) (v = 0: the position is fixed) stays clear of the static
    scene and of every moving obstacle from scene time t_from to t_to [s], checked every step_s with the
    allowance for the obstacles' motion between checks, plus margin_m [m]. With t_to >= ``Scene.horizon_s``
    the position is clear for ever."""
    x = np.asarray(state, dtype=float).reshape(1, 6)
    slack = _hover_slack(problem, x, np.array([float(t_from)]), float(max(t_to, t_from)), step_s, margin_m)
    return bool(slack[0] >= 0.0)


class EscapePlanner:
    """Safe-mode escape trajectories for one problem at a time (see the module docstring)."""

    name = "escape"

    def __init__(self, options: EscapeOptions | None = None) -> None:
        self.options = options or EscapeOptions()
        self._clearance: BatchedClearance | None = None

    def solve(
        self,
        problem: PlanningProblem,
        termination: Termination,
        rng: np.random.Generator,
        horizon_s: float,
        t0: float = 0.0,
        keep_goal_side: bool = False,
    ) -> Trajectory:
        """An escape trajectory from problem.start lasting >= horizon_s [s], its times from 0 (the scene time
        at its start is t0 [s]); raises NoSolutionFound when no candidate is valid, PlanningStopped when
        cancelled. ``keep_goal_side``: never back across the rope plane (``PlanningProblem.behind_plane_m``),
        as after a strike. The vehicle's ``mode_sign`` gives the dynamics; a broken one is held to
        ``Vehicle.speed_limit`` from the start's speed (full braking from above ``kappa v_max``)."""
        if termination.cancelled:
            raise PlanningStopped("escape cancelled", code=ErrorCode.CANCELLED)
        started = time.perf_counter()
        if self._clearance is None or self._clearance.scene is not problem.scene:
            self._clearance = BatchedClearance(problem.scene)
        opt = self.options
        for batch in range(opt.batches):
            if batch > 0 and termination.should_stop():
                break
            found = self._batch(problem, rng, horizon_s, t0, batch == 0, keep_goal_side)
            if found is not None:
                traj, clear, n_valid = found
                log.info(
                    "escape: %.2f s trajectory, min clearance %.3f m, %d valid candidates, batch %d, %.1f ms",
                    traj.duration,
                    clear,
                    n_valid,
                    batch,
                    1e3 * (time.perf_counter() - started),
                )
                return traj
        raise NoSolutionFound("no valid escape candidate", code=ErrorCode.NO_SOLUTION)

    # -- candidates -------------------------------------------------------------------------------------------
    def _pieces(
        self, problem: PlanningProblem, rng: np.random.Generator, k: int, steps_h: int
    ) -> tuple[Array, Array]:
        """Random piece controls (k, P, 3) and piece end steps (k, P) (cumulative, capped at steps_h)."""
        opt = self.options
        umax = problem.vehicle.bounds.control_max
        P = opt.pieces_max
        u = rng.uniform(-1.0, 1.0, size=(k, P, 3)) * umax
        full = rng.random((k, P)) < 0.5
        u[..., 2] = np.where(full, np.sign(u[..., 2]) * umax[2], u[..., 2])
        lo, hi = (max(1, round(s / opt.step_s)) for s in opt.piece_s)
        lengths = rng.integers(lo, hi + 1, size=(k, P))
        count = rng.integers(1, P + 1, size=k)
        lengths[np.arange(P)[None, :] >= count[:, None]] = 0
        return u, np.minimum(np.cumsum(lengths, axis=1), steps_h)

    def _batch(
        self,
        problem: PlanningProblem,
        rng: np.random.Generator,
        horizon_s: float,
        t0: float,
        include_brake: bool,
        keep_goal_side: bool = False,
    ) -> tuple[Trajectory, float, int] | None:
        opt = self.options
        veh = problem.vehicle
        b = veh.bounds
        h = opt.step_s
        amax = b.accel_max
        entry = float(problem.start[5])
        th_max = b.theta_max * (1 - 1e-9)
        steps_h = max(1, math.ceil(horizon_s / h - 1e-9))
        v_top = max(veh.speed_max(), min(abs(entry), b.speed_max))
        steps_total = steps_h + math.ceil(v_top / amax / h) + 1
        # The speed bound at the end of every step (Vehicle.speed_limit: constant unless braking from above a
        # broken motor's bound), backed off for round-off.
        step_ends: Array = h * np.arange(1, steps_total + 1, dtype=np.float64)
        limits = veh.speed_limit(step_ends, entry) * (1 - 1e-9)
        u_pc, ends = self._pieces(problem, rng, opt.candidates, steps_h)
        if include_brake:
            u_pc = np.concatenate([np.zeros((1,) + u_pc.shape[1:]), u_pc])
            ends = np.concatenate([np.zeros((1, ends.shape[1]), dtype=ends.dtype), ends])
        k = len(u_pc)
        if k == 0:
            return None
        x = np.broadcast_to(problem.start_array, (k, 6)).copy()
        states = np.empty((steps_total + 1, k, 6))
        controls = np.empty((steps_total, k, 3))
        states[0] = x
        rows = np.arange(k)
        for s in range(steps_total):
            piece = np.sum(s >= ends, axis=1)  # (k,) index of the active piece; P = braking / hovering
            flying = piece < ends.shape[1]
            u = np.zeros((k, 3))
            u[flying] = u_pc[rows[flying], piece[flying]]
            v, th = x[:, 5], x[:, 4]
            vmax = limits[s]
            # Keep pitch and speed inside their bounds at the end of the step (both are pure integrators).
            u[:, 1] = np.clip(u[:, 1], (-th_max - th) / h, (th_max - th) / h)
            a_fly = np.clip(u[:, 2], (-vmax - v) / h, (vmax - v) / h)
            a_brake = -np.sign(v) * np.minimum(amax, np.abs(v) / h)
            u[:, 2] = np.where(flying, a_fly, a_brake)
            u = np.clip(u, -b.control_max, b.control_max)
            x = rk4_step(veh, x, u, u, u, h)
            stopped = ~flying & (np.abs(v) <= amax * h)
            x[stopped, 5] = 0.0  # the last braking step lands on rest exactly
            states[s + 1] = x
            controls[s] = u
        valid, score, stop = self._check(problem, states, t0, steps_h, limits)
        if keep_goal_side:
            behind = problem.behind_plane_m(states[1:, :, :3], problem.start_array)  # (S, k)
            valid = valid & (np.max(behind, axis=0) <= 0.5 * PLANE_TOL_M)
        n_valid = int(np.count_nonzero(valid))
        if n_valid == 0:
            return None
        best = int(np.flatnonzero(valid)[np.argmax(score[valid])])
        n_end = max(steps_h, int(stop[best]))
        traj = _compress(h, states[: n_end + 1, best], controls[:n_end, best])
        return traj, float(score[best]), n_valid

    def _check(
        self, problem: PlanningProblem, states: Array, t0: float, steps_h: int, limits: Array
    ) -> tuple[NDArray[np.bool_], Array, IndexArray]:
        """(k,) valid, min clearance [m] and stop step of candidates states (S+1, k, 6); ``limits`` (S,):
        the speed bound at each step's end [m/s]."""
        opt = self.options
        veh = problem.vehicle
        h = opt.step_s
        assert self._clearance is not None
        traj = states[1:]
        steps = traj.shape[0]
        static = self._clearance.body_clearance(problem, traj)  # (S, k)
        # Between samples the body moves at most (fastest speed) * h / 2 from the nearer one.
        v_top = float(max(np.max(limits), abs(float(problem.start[5]))))
        valid = np.all(static >= opt.clearance_margin_m + v_top * h / 2, axis=0)
        valid &= np.all(veh.state_violation(traj, speed_max=limits[:, None] / (1 - 1e-9)) <= 1e-9, axis=0)
        score = np.min(static, axis=0)
        t = t0 + h * np.arange(1, steps + 1)
        if problem.scene.moving:
            body = veh.body
            centers = body.sphere_centers(traj)
            mov = problem.scene.moving_distance(centers, t[:, None, None]) - body.radii_array
            mov = np.min(mov, axis=-1)
            margin = opt.clearance_margin_m + moving_margin_m(problem, h, drone_speed=v_top)
            valid &= np.all(mov >= margin, axis=0)
            score = np.minimum(score, np.min(mov, axis=0))
        rest = states[:, :, 5] == 0.0
        # Stop step: the first step from which the candidate stays at rest (it must be at rest at the end).
        still = np.flip(np.cumprod(np.flip(rest, axis=0), axis=0), axis=0).astype(
            bool
        )  # at rest from here on
        valid &= still[-1]
        stop = np.argmax(still, axis=0)
        end_step = np.maximum(stop, steps_h)
        # After the simulated span the end position must stay clear: for hold_s more (time for the next
        # escape or plan, as Hsu et al. compute one long before the current one ends), or until the scene's
        # horizon (after which nothing moves) if that comes first, or with hold_s None until the horizon.
        t_sim_end = t0 + h * steps
        if opt.hold_s is None:
            t_to = max(problem.scene.horizon_s, t0 + h * end_step.max())
        else:
            t_to = max(min(problem.scene.horizon_s, t_sim_end + opt.hold_s), t0 + h * end_step.max())
        idx = np.flatnonzero(valid)
        if idx.size and t_to > t_sim_end:
            slack = _hover_slack(
                problem,
                states[-1, idx],
                np.full(idx.size, t_sim_end),
                t_to,
                h,
                opt.clearance_margin_m,
                self._clearance,
            )
            valid[idx[slack < 0]] = False
        return valid, score, stop


def _compress(h: float, states: Array, controls: Array) -> Trajectory:
    """A zero-order-hold trajectory from per-step states (n+1, 6) and controls (n, 3), merging runs of equal
    controls into one interval (the states at the kept knots are the per-step RK4 states)."""
    n = len(controls)
    change = np.ones(n, dtype=bool)
    change[1:] = np.any(controls[1:] != controls[:-1], axis=1)
    starts = np.flatnonzero(change)
    knots = np.append(starts, n)
    u = controls[starts]
    return Trajectory(h * knots.astype(float), states[knots], np.vstack([u, u[-1:]]), ControlHold.ZERO_ORDER)
