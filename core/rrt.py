"""RRTPlanner: kinodynamic RRT with RK4 propagation of piecewise-constant controls (Hsu et al. style).

Each iteration samples a state (the goal region with probability ``goal_bias``), finds its nearest tree node
under the weighted state metric (``core.neighbors``; position only for goal samples), propagates ``k`` candidate
controls from it at once (one batched RK4 rollout and one batched clearance query), keeps the longest valid
prefix of each, and adds the candidate ending closest to the sample. One of the candidates is a steering
heuristic towards the sample; the others are uniform in the control box. Any candidate passing through the
goal region ends the search; when the goal bounds the final speed, an exact braking segment is appended.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from core.integrate import rollout_constant
from core.neighbors import NearestNeighbors, StateMetric
from core.problem import PlanningProblem
from core.seed import SeedResult
from core.termination import Termination
from core.trajectory import ControlHold, Trajectory
from core.vehicle import Array

log = logging.getLogger(__name__)


def wrap_angle(a: Array | float) -> Array:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class RRTOptions:
    """goal_bias: probability of sampling the goal; k_controls: candidates per extension; step_s: RK4 step [s];
    steps_min/steps_max: extension duration in steps; clearance_margin_m: extra clearance demanded of the seed
    on top of the body radius [m] (covers the gaps between checked samples); metric: nearest-neighbour metric."""

    goal_bias: float = 0.1
    k_controls: int = 16
    step_s: float = 0.1
    steps_min: int = 3
    steps_max: int = 10
    clearance_margin_m: float = 0.03
    max_nodes: int = 200_000
    metric: StateMetric = field(default_factory=StateMetric)


class _Tree:
    """Growable node arrays: states (n, 6), parent, edge control (3,), edge steps, arrival time [s]."""

    def __init__(self, root: Array, metric: StateMetric) -> None:
        self.states = [np.asarray(root, dtype=float)]
        self.parent = [-1]
        self.control = [np.zeros(3)]
        self.steps = [0]
        self.time = [0.0]
        self.metric = metric
        self.nn_full = NearestNeighbors(7)
        self.nn_pos = NearestNeighbors(3)
        self.nn_full.add(metric.embed(root))
        self.nn_pos.add(root[:3])

    def __len__(self) -> int:
        return len(self.states)

    def add(self, state: Array, parent: int, u: Array, steps: int, dt: float) -> int:
        self.states.append(state)
        self.parent.append(parent)
        self.control.append(u)
        self.steps.append(steps)
        self.time.append(self.time[parent] + dt)
        self.nn_full.add(self.metric.embed(state))
        self.nn_pos.add(state[:3])
        return len(self.states) - 1

    def chain(self, i: int) -> list[int]:
        out = [i]
        while self.parent[out[-1]] >= 0:
            out.append(self.parent[out[-1]])
        return out[::-1]


class RRTPlanner:
    name = "rrt"

    def __init__(self, options: RRTOptions | None = None) -> None:
        self.options = options or RRTOptions()

    # -- sampling -------------------------------------------------------------------------------------------
    def _sample(self, problem: PlanningProblem, rng: np.random.Generator) -> tuple[Array, bool]:
        b = problem.vehicle.bounds
        if rng.random() < self.options.goal_bias:
            g = problem.goal
            d = rng.normal(size=3)
            p = g.center_array + d / np.linalg.norm(d) * g.radius * rng.random() ** (1 / 3)
            return np.array([*p, 0.0, 0.0, 0.0]), True
        room = problem.scene.room
        r = problem.vehicle.body.bounding_radius
        p = rng.uniform(room.lo_array + r, room.hi_array - r)
        psi = rng.uniform(-np.pi, np.pi)
        theta = rng.uniform(-0.5, 0.5) * b.theta_max
        v = rng.uniform(0.0, b.speed_max)
        return np.array([*p, psi, theta, v]), False

    def _candidates(
        self, problem: PlanningProblem, x: Array, target: Array, rng: np.random.Generator
    ) -> Array:
        """(k, 3) controls: one steering heuristic towards target, the rest uniform in the control box."""
        umax = problem.vehicle.bounds.control_max
        k = self.options.k_controls
        u = rng.uniform(-1.0, 1.0, size=(k, 3)) * umax
        d = target[:3] - x[:3]
        horiz = math.hypot(d[0], d[1])
        psi_des = math.atan2(d[1], d[0])
        theta_des = math.atan2(d[2], max(horiz, 1e-9))
        u[0] = np.clip(
            [2.0 * float(wrap_angle(psi_des - x[3])), 2.0 * (theta_des - x[4]), umax[2]], -umax, umax
        )
        return u

    # -- validity -------------------------------------------------------------------------------------------
    def _valid_prefix(self, problem: PlanningProblem, traj: Array) -> Array:
        """traj: (s+1, k, 6) rollouts -> (k,) number of valid steps from the start of each."""
        ok = problem.body_clearance(traj[1:]) >= self.options.clearance_margin_m
        ok &= problem.vehicle.state_violation(traj[1:]) <= 0.0
        # Leading run of True along the step axis.
        return np.argmin(np.vstack([ok, np.zeros((1, ok.shape[1]), dtype=bool)]), axis=0)

    @staticmethod
    def _braking_end(problem: PlanningProblem, states: Array) -> Array:
        """Where straight braking to the goal's final-speed bound would end. (..., 6) -> (..., 3) [m]."""
        pos = states[..., :3]
        vf = problem.goal.speed_max
        if vf is None:
            return pos
        v = states[..., 5]
        dist = np.maximum(v * v - vf * vf, 0.0) / (2 * problem.vehicle.bounds.accel_max)
        psi, th = states[..., 3], states[..., 4]
        heading = np.stack([np.cos(psi) * np.cos(th), np.sin(psi) * np.cos(th), np.sin(th)], axis=-1)
        return pos + (np.sign(v) * dist)[..., None] * heading

    def _brake(self, problem: PlanningProblem, x: Array) -> tuple[Array, Array, int, float] | None:
        """Exact braking segment from x to the goal's final-speed bound, or None if it leaves the goal/free space.
        Returns (end state, control, steps, step length)."""
        vf = problem.goal.speed_max
        if vf is None or abs(x[5]) <= vf:
            return None
        amax = problem.vehicle.bounds.accel_max
        dt = (abs(x[5]) - vf) / amax
        steps = max(1, math.ceil(dt / self.options.step_s))
        h = dt / steps
        u = np.array([0.0, 0.0, -math.copysign(amax, x[5])])
        traj = rollout_constant(problem.vehicle, x, u[None, :], h, steps)
        if self._valid_prefix(problem, traj)[0] < steps:
            return None
        end = traj[-1, 0].copy()
        end[5] = math.copysign(vf, x[5])  # remove round-off so the bound holds exactly
        if not problem.goal.contains(end):
            return None
        return end, u, steps, h

    # -- search ---------------------------------------------------------------------------------------------
    def solve(
        self, problem: PlanningProblem, termination: Termination, rng: np.random.Generator
    ) -> SeedResult:
        t0 = time.perf_counter()
        opt = self.options
        tree = _Tree(problem.start_array, opt.metric)
        h = opt.step_s
        iterations = 0
        while len(tree) < opt.max_nodes:
            if termination.should_stop():
                if termination.cancelled:
                    raise PlanningStopped("seed search cancelled", code=ErrorCode.CANCELLED)
                raise PlanningStopped("seed search ran out of time", code=ErrorCode.TIMEOUT)
            iterations += 1
            target, goal_mode = self._sample(problem, rng)
            if goal_mode:
                i, _ = tree.nn_pos.nearest(target[:3])
            else:
                i, _ = tree.nn_full.nearest(opt.metric.embed(target))
            x = tree.states[i]
            controls = self._candidates(problem, x, target, rng)
            steps = int(rng.integers(opt.steps_min, opt.steps_max + 1))
            traj = rollout_constant(problem.vehicle, x, controls, h, steps)  # (steps+1, k, 6)
            n_valid = self._valid_prefix(problem, traj)
            usable = np.flatnonzero(n_valid > 0)
            if usable.size == 0:
                continue
            # Goal: the first valid state of any candidate inside the goal ball, or, with a final-speed bound,
            # from which a straight braking segment ends inside it.
            in_ball = problem.goal.position_error(self._braking_end(problem, traj[1:])) <= 0.0
            step_idx = np.arange(1, steps + 1)[:, None]
            in_ball &= step_idx <= n_valid[None, :]
            for c in usable:
                hits = np.flatnonzero(in_ball[:, c])
                for s in hits:
                    end = traj[s + 1, c]
                    if problem.goal.contains(end):
                        j = tree.add(end.copy(), i, controls[c], int(s + 1), (s + 1) * h)
                        return self._result(problem, tree, j, [], iterations, t0)
                    brake = self._brake(problem, end)
                    if brake is not None:
                        j = tree.add(end.copy(), i, controls[c], int(s + 1), (s + 1) * h)
                        return self._result(problem, tree, j, [brake], iterations, t0)
            ends = traj[n_valid[usable], usable]
            if goal_mode:
                d = np.linalg.norm(ends[:, :3] - target[:3], axis=1)
            else:
                d = opt.metric.distance(ends, target[None, :])
            best = int(np.argmin(d))
            c = usable[best]
            tree.add(ends[best].copy(), i, controls[c], int(n_valid[c]), float(n_valid[c]) * h)
        raise NoSolutionFound(f"no trajectory found with {len(tree)} nodes")

    def _result(
        self,
        problem: PlanningProblem,
        tree: _Tree,
        leaf: int,
        tail: list[tuple[Array, Array, int, float]],
        iterations: int,
        t0: float,
    ) -> SeedResult:
        """Zero-order-hold trajectory along the chain root -> leaf, plus optional tail segments."""
        chain = tree.chain(leaf)
        h = self.options.step_s
        times = [0.0]
        states = [tree.states[chain[0]]]
        controls = []
        for node in chain[1:]:
            times.append(times[-1] + tree.steps[node] * h)
            states.append(tree.states[node])
            controls.append(tree.control[node])
        for end, u, steps, hh in tail:
            times.append(times[-1] + steps * hh)
            states.append(end)
            controls.append(u)
        controls.append(controls[-1])
        traj = Trajectory(np.asarray(times), np.asarray(states), np.asarray(controls), ControlHold.ZERO_ORDER)
        elapsed = time.perf_counter() - t0
        log.info(
            "rrt: seed of %.2f s after %d iterations, %d nodes, %.3f s",
            traj.duration,
            iterations,
            len(tree),
            elapsed,
        )
        return SeedResult(traj, self.name, len(tree), iterations, elapsed)
