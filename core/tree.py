"""Search trees and what the tree planners share: edges, validity, goal tests, assembly, shortcutting.

A :class:`Tree` stores states (n, 6) with, per node, its parent and the edge from the parent: a short list of
zero-order-hold pieces (controls (m, 3), durations (m,) [s], end states (m, 6)). A propagated edge is one
piece (one control held for a few RK4 steps); a steered edge (``core.steering``) has one piece per knot. A
backward tree (``reverse=True``) is grown in reverse time from goal states: the edge of node ``i`` leads, in
forward time, from ``i`` to its parent.

:class:`TreePlanner` holds the parts every planner uses: the sampler-side validity test (RK4 states every
``step_s`` with ``clearance_margin_m`` extra clearance, pitch and speed bounds), goal hits along batched
rollouts (with the exact braking segment when the goal bounds the final speed), exact steering to the goal
ball, rewiring of the solution path through steering (each shortcut replaces a stretch of the path by a
steered connection that arrives earlier at the same state), the result's trajectory, and the anytime loop of
``improve``.
"""

from __future__ import annotations

import abc
import logging
import math
import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from core.clearance import BatchedClearance
from core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from core.guide import Guide, GuideOptions, guide_for
from core.integrate import rollout_constant
from core.neighbors import NearestNeighbors, StateMetric
from core.problem import PlanningProblem
from core.seed import SeedResult
from core.steering import Segment, StateSteering, SteeringOptions
from core.termination import Termination
from core.trajectory import ControlHold, Trajectory
from core.vehicle import Array

log = logging.getLogger(__name__)


def wrap_angle(a: Array | float) -> Array:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class Steering(StrEnum):
    """``control``: extend by propagating sampled controls (best of k); ``state``: extend by exact
    state-based steering towards the sample where it is admissible, and rewire new nodes through it."""

    CONTROL = "control"
    STATE = "state"


@dataclass(frozen=True)
class Edge:
    """Zero-order-hold pieces from the parent: controls (m, 3), durations (m,) [s], end states (m, 6)."""

    controls: Array
    durations: Array
    states: Array

    @property
    def duration(self) -> float:
        return float(np.sum(self.durations))

    @classmethod
    def constant(cls, u: Array, duration: float, end: Array) -> Edge:
        return cls(np.asarray(u, dtype=float)[None], np.array([duration]), np.asarray(end, dtype=float)[None])

    @classmethod
    def of_segment(cls, seg: Segment) -> Edge:
        return cls(seg.controls, np.diff(seg.times), seg.states[1:])


_EMPTY = Edge(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 6)))


class Tree:
    """Growable tree with a KD-tree over the weighted state embedding and one over positions."""

    def __init__(self, metric: StateMetric, reverse: bool = False) -> None:
        self.metric = metric
        self.reverse = reverse
        self.states: list[Array] = []
        self.parent: list[int] = []
        self.edge: list[Edge] = []
        self.time: list[float] = []  # arrival time from the root [s] (time to go, for a backward tree)
        self.children: list[list[int]] = []
        self.nn_full = NearestNeighbors(7)
        self.nn_pos = NearestNeighbors(3)

    def __len__(self) -> int:
        return len(self.states)

    def add_root(self, state: Array) -> int:
        return self._append(np.asarray(state, dtype=float), -1, _EMPTY, 0.0)

    def add(self, state: Array, parent: int, edge: Edge) -> int:
        j = self._append(np.asarray(state, dtype=float), parent, edge, self.time[parent] + edge.duration)
        self.children[parent].append(j)
        return j

    def _append(self, state: Array, parent: int, edge: Edge, t: float) -> int:
        self.states.append(state)
        self.parent.append(parent)
        self.edge.append(edge)
        self.time.append(t)
        self.children.append([])
        self.nn_full.add(self.metric.embed(state))
        self.nn_pos.add(state[:3])
        return len(self.states) - 1

    def reparent(self, i: int, parent: int, edge: Edge) -> None:
        """Give node i a new parent and edge; shift the arrival times of its subtree."""
        old = self.parent[i]
        if old >= 0:
            self.children[old].remove(i)
        self.parent[i] = parent
        self.edge[i] = edge
        self.children[parent].append(i)
        delta = self.time[parent] + edge.duration - self.time[i]
        stack = [i]
        while stack:
            k = stack.pop()
            self.time[k] += delta
            stack.extend(self.children[k])

    def is_ancestor(self, a: int, i: int) -> bool:
        while i >= 0:
            if i == a:
                return True
            i = self.parent[i]
        return False

    def chain(self, i: int) -> list[int]:
        """Node indices root -> i."""
        out = [i]
        while self.parent[out[-1]] >= 0:
            out.append(self.parent[out[-1]])
        return out[::-1]


@dataclass(frozen=True)
class TreeOptions:
    """Shared by the tree planners. goal_bias: probability of a goal sample; guide_bias: probability of a
    sample near the guide path (0 disables the guide); greedy_bias: probability of a guided extension
    (cost-to-go-weighted node, headed down the guide, see ``RRTPlanner._greedy``); greedy_lambda_m: its
    weight's length scale [m]; k_controls: candidate controls per extension; step_s:
    RK4 step [s]; steps_min/steps_max: extension duration in steps; clearance_margin_m: extra clearance of the
    seed over the body [m] (covers the gaps between checked samples; the verifier checks every 10 ms);
    goal_steer_radius_m: nodes this close to the goal (cost-to-go) try exact steering into the goal ball;
    shortcut: rewire the solution path through exact steering (always on with ``improve``; off by default:
    on the benchmark it shortened seeds by under 2 % for 40-60 % more time); shortcut_budget: fraction of the
    search time spent on it (at least 50 ms); steering: ``control`` or ``state`` (see :class:`Steering`); rewire_k:
    neighbours re-chosen through steering per new node with ``state`` steering; improve: after the first seed,
    keep searching (restarts pruned by the best arrival time) for ``improve_fraction`` of the time left and
    return the shortest seed; max_nodes: per tree."""

    goal_bias: float = 0.1
    guide_bias: float = 0.3
    greedy_bias: float = 0.7
    greedy_lambda_m: float = 0.5
    k_controls: int = 16
    step_s: float = 0.1
    steps_min: int = 3
    steps_max: int = 10
    clearance_margin_m: float = 0.03
    goal_steer_radius_m: float = 3.0
    shortcut: bool = False
    shortcut_budget: float = 0.5
    steering: Steering = Steering.CONTROL
    rewire_k: int = 6
    improve: bool = False
    improve_fraction: float = 0.5
    max_nodes: int = 200_000
    metric: StateMetric = field(default_factory=StateMetric)
    guide: GuideOptions = field(default_factory=GuideOptions)


@dataclass
class _Found:
    """A complete solution: forward pieces root -> goal, as one Edge, and search statistics."""

    edge: Edge
    nodes: int
    iterations: int


class TreePlanner(abc.ABC):
    """Base of the tree planners: subclasses implement :meth:`_search`."""

    name = "tree"

    def __init__(self, options: TreeOptions | None = None) -> None:
        self.options = options or TreeOptions()
        self._clearance: BatchedClearance | None = None
        self._bound = math.inf  # arrival time no node may exceed (the best seed so far, with improve) [s]

    # -- the interface ----------------------------------------------------------------------------------------
    def solve(
        self, problem: PlanningProblem, termination: Termination, rng: np.random.Generator
    ) -> SeedResult:
        t0 = time.perf_counter()
        opt = self.options
        guide = guide_for(problem, opt.guide) if opt.guide_bias > 0 else None
        if guide is not None and not guide.reachable:
            guide = None  # the grid cuts the goal off: plain sampling (the grid may be too coarse)
        clearance = self.clearance_of(problem)
        steering = StateSteering(
            problem,
            SteeringOptions(step_s=opt.step_s, clearance_margin_m=opt.clearance_margin_m),
            clearance,
        )
        ctx = _Context(problem, termination, guide, steering)
        best = self._search(ctx, rng)
        found_at = time.perf_counter() - t0
        if opt.shortcut or opt.improve:
            best = self._shortcut(ctx, best, rng, t0)
        solutions = 1
        if opt.improve:
            # Keep searching for a share of what is left (the rest is the OCP's), pruning every node that
            # cannot beat the best seed so far (arrival time + cost-to-go / v_max).
            share = opt.improve_fraction * max(termination.remaining(), 0.0)
            ctx = _Context(problem, termination.sub(share), guide, steering)
            while not ctx.termination.should_stop():
                self._bound = best.edge.duration
                try:
                    cand = self._search(ctx, rng)
                except (PlanningStopped, NoSolutionFound):
                    break
                finally:
                    self._bound = math.inf
                cand = self._shortcut(ctx, cand, rng, t0)
                solutions += 1
                best.nodes += cand.nodes
                best.iterations += cand.iterations
                if cand.edge.duration < best.edge.duration:
                    best = _Found(cand.edge, best.nodes, best.iterations)
        if termination.cancelled:
            raise PlanningStopped("seed search cancelled", code=ErrorCode.CANCELLED)
        traj = self._trajectory(problem, best.edge)
        elapsed = time.perf_counter() - t0
        log.info(
            "%s: seed of %.2f s (first after %.3f s), %d solutions, %d nodes, %d iterations, %d steerings, %.3f s",
            self.name,
            traj.duration,
            found_at,
            solutions,
            best.nodes,
            best.iterations,
            steering.calls,
            elapsed,
        )
        return SeedResult(traj, self.name, best.nodes, best.iterations, elapsed)

    @abc.abstractmethod
    def _search(self, ctx: _Context, rng: np.random.Generator) -> _Found:
        """One search until the first solution (each planner's own expansion)."""

    # -- shared pieces ----------------------------------------------------------------------------------------
    @staticmethod
    def check_stop(termination: Termination) -> None:
        if termination.should_stop():
            if termination.cancelled:
                raise PlanningStopped("seed search cancelled", code=ErrorCode.CANCELLED)
            raise PlanningStopped("seed search ran out of time", code=ErrorCode.TIMEOUT)

    def clearance_of(self, problem: PlanningProblem) -> BatchedClearance:
        """The batched clearance of problem's scene (built once per scene)."""
        if self._clearance is None or self._clearance.scene is not problem.scene:
            self._clearance = BatchedClearance(problem.scene)
        return self._clearance

    def valid_prefix(self, problem: PlanningProblem, traj: Array) -> Array:
        """traj: (s+1, k, 6) rollouts -> (k,) number of valid steps from the start of each."""
        ok = self.clearance_of(problem).body_clearance(problem, traj[1:]) >= self.options.clearance_margin_m
        ok &= problem.vehicle.state_violation(traj[1:]) <= 0.0
        return np.argmin(np.vstack([ok, np.zeros((1, ok.shape[1]), dtype=bool)]), axis=0)

    def random_controls(self, problem: PlanningProblem, rng: np.random.Generator, k: int) -> Array:
        return rng.uniform(-1.0, 1.0, size=(k, 3)) * problem.vehicle.bounds.control_max

    def towards(self, problem: PlanningProblem, x: Array, target: Array, reverse: bool = False) -> Array:
        """(3,) steering heuristic control from x towards target's position (full throttle; in reverse time
        the heading is turned towards the direction the vehicle came from)."""
        umax = problem.vehicle.bounds.control_max
        d = (x[:3] - target[:3]) if reverse else (target[:3] - x[:3])
        horiz = math.hypot(d[0], d[1])
        psi_des = math.atan2(d[1], d[0])
        theta_des = math.atan2(d[2], max(horiz, 1e-9))
        sgn = -1.0 if reverse else 1.0
        return np.clip(
            [sgn * 2.0 * float(wrap_angle(psi_des - x[3])), sgn * 2.0 * (theta_des - x[4]), sgn * umax[2]],
            -umax,
            umax,
        )

    def sample_state(
        self, problem: PlanningProblem, rng: np.random.Generator, guide: Guide | None
    ) -> tuple[Array, str]:
        """A target state and its kind: ``goal``, ``guide`` or ``uniform``."""
        b = problem.vehicle.bounds
        opt = self.options
        r = rng.random()
        if r < opt.goal_bias:
            g = problem.goal
            d = rng.normal(size=3)
            p = g.center_array + d / np.linalg.norm(d) * g.radius * rng.random() ** (1 / 3)
            return np.array([*p, 0.0, 0.0, 0.0]), "goal"
        if guide is not None and r < opt.goal_bias + opt.guide_bias:
            return guide.sample(rng, b.speed_max * rng.uniform(0.6, 1.0)), "guide"
        room = problem.scene.room
        rad = problem.vehicle.body.bounding_radius
        p = rng.uniform(room.lo_array + rad, room.hi_array - rad)
        psi = rng.uniform(-np.pi, np.pi)
        theta = rng.uniform(-0.5, 0.5) * b.theta_max
        v = rng.uniform(0.0, b.speed_max)
        return np.array([*p, psi, theta, v]), "uniform"

    def braking_end(self, problem: PlanningProblem, states: Array) -> Array:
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

    def brake(self, problem: PlanningProblem, x: Array) -> Edge | None:
        """Exact braking segment from x to the goal's final-speed bound, or None if it leaves the goal or
        free space."""
        vf = problem.goal.speed_max
        if vf is None or abs(x[5]) <= vf:
            return None
        amax = problem.vehicle.bounds.accel_max
        dt = (abs(x[5]) - vf) / amax
        steps = max(1, math.ceil(dt / self.options.step_s))
        h = dt / steps
        u = np.array([0.0, 0.0, -math.copysign(amax, x[5])])
        traj = rollout_constant(problem.vehicle, x, u[None, :], h, steps)
        if self.valid_prefix(problem, traj)[0] < steps:
            return None
        end = traj[-1, 0].copy()
        end[5] = math.copysign(vf, x[5])  # remove round-off so the bound holds exactly
        if not problem.goal.contains(end):
            return None
        return Edge.constant(u, dt, end)

    def goal_hit(
        self, problem: PlanningProblem, traj: Array, n_valid: Array, controls: Array, h: float
    ) -> tuple[int, Edge] | None:
        """The first candidate of a rollout (steps+1, k, 6) that reaches the goal region within its valid
        prefix: (candidate, edge from the rollout's start, braking included)."""
        steps = traj.shape[0] - 1
        in_ball = problem.goal.position_error(self.braking_end(problem, traj[1:])) <= 0.0
        in_ball &= np.arange(1, steps + 1)[:, None] <= n_valid[None, :]
        for c in np.flatnonzero(in_ball.any(axis=0)):
            for s in np.flatnonzero(in_ball[:, c]):
                end = traj[s + 1, c]
                first = Edge.constant(controls[c], (s + 1) * h, end.copy())
                if problem.goal.contains(end):
                    return int(c), first
                brake = self.brake(problem, end)
                if brake is not None:
                    return int(c), join(first, brake)
        return None

    def goal_states(self, problem: PlanningProblem, x: Array, rng: np.random.Generator, k: int = 3) -> Array:
        """(k, 6) states in the goal region to steer x to: ball centre-ward points, heading along the approach,
        speeds within the goal's bound (or full and reduced speed), the goal's yaw/pitch when it fixes them."""
        g = problem.goal
        vmax = problem.vehicle.speed_max()
        vf = vmax if g.speed_max is None else min(vmax, g.speed_max)
        out = []
        for j in range(k):
            p = g.center_array + (rng.normal(size=3) * 0.3 * g.radius if j else 0.0)
            d = p - x[:3]
            psi = math.atan2(d[1], d[0]) if g.yaw is None else g.yaw
            theta = math.atan2(d[2], max(math.hypot(d[0], d[1]), 1e-9))
            theta = float(np.clip(theta, -0.9, 0.9) if g.pitch is None else g.pitch)
            v = vf * (1.0, 0.6, 0.3)[j % 3]
            out.append([*p, psi, theta, v])
        return np.asarray(out)

    def steer_to_goal(self, ctx: _Context, x: Array, rng: np.random.Generator) -> Edge | None:
        for target in self.goal_states(ctx.problem, x, rng):
            if ctx.termination.should_stop():
                return None
            if not ctx.problem.goal.contains(target):
                continue
            seg = ctx.steering.steer(x, target)
            if seg is not None and bool(ctx.problem.goal.contains(seg.states[-1], tol=1e-9)):
                return Edge.of_segment(seg)
        return None

    def _shortcut(self, ctx: _Context, found: _Found, rng: np.random.Generator, t0: float) -> _Found:
        """Rewire the solution path through exact steering: from each knot, connect to the farthest later
        knot (tried from the far end) whose steered arrival is earlier than the path's; repeat until the budget
        or no improvement."""
        if not self.options.shortcut:
            return found
        budget = max(0.05, self.options.shortcut_budget * (time.perf_counter() - t0))
        term = ctx.termination.sub(budget)
        e = found.edge
        # Path knots: start + end of each piece, with arrival times.
        states = np.vstack([ctx.problem.start_array[None], e.states])
        times = np.concatenate([[0.0], np.cumsum(e.durations)])
        pieces = [
            (e.controls[i : i + 1], e.durations[i : i + 1], e.states[i : i + 1])
            for i in range(len(e.durations))
        ]
        i = 0
        while i < len(states) - 2 and not term.should_stop():
            n = len(states)
            # Candidates j > i + 1: geometric spacing from the far end.
            js = sorted({n - 1 - int(round(v)) for v in np.geomspace(1, n - i - 1, 12) - 1}, reverse=False)
            js = [j for j in js if j > i + 1]
            done = False
            for j in js:
                if term.should_stop():
                    break
                if ctx.steering.options.max_duration_s < times[j] - times[i]:
                    continue
                target = states[j]
                seg = ctx.steering.steer(states[i], target)
                if seg is None or seg.duration >= times[j] - times[i] - 1e-6:
                    continue
                if j == n - 1 and not bool(ctx.problem.goal.contains(seg.states[-1], tol=1e-9)):
                    continue
                new_e = Edge.of_segment(seg)
                seg_pieces = [
                    (new_e.controls[k : k + 1], new_e.durations[k : k + 1], new_e.states[k : k + 1])
                    for k in range(len(new_e.durations))
                ]
                # Pieces are indexed by their end knot - 1.
                pieces = pieces[:i] + seg_pieces + pieces[j:]
                states = np.vstack([ctx.problem.start_array[None], np.vstack([p[2] for p in pieces])])
                times = np.concatenate([[0.0], np.cumsum(np.concatenate([p[1] for p in pieces]))])
                i = i + len(seg_pieces)
                done = True
                break
            if not done:
                i += 1
        edge = Edge(
            np.vstack([p[0] for p in pieces]),
            np.concatenate([p[1] for p in pieces]),
            np.vstack([p[2] for p in pieces]),
        )
        return _Found(edge, found.nodes, found.iterations)

    def _trajectory(self, problem: PlanningProblem, edge: Edge) -> Trajectory:
        """The zero-order-hold trajectory of a root-to-goal edge. Its states are the sampler's own RK4 flight
        of each piece (every piece was integrated from the previous piece's end state, bridges and replayed
        backward chains included), so they follow from the controls; braking ends carry the exact final
        speed."""
        times = np.concatenate([[0.0], np.cumsum(edge.durations)])
        states = np.vstack([problem.start_array[None], edge.states])
        controls = np.vstack([edge.controls, edge.controls[-1:]])
        return Trajectory(times, states, controls, ControlHold.ZERO_ORDER)


def _finite(cost: Array) -> Array:
    """Cost-to-go with the unreachable (inf) replaced by 1 km more than the largest finite value."""
    ok = np.isfinite(cost)
    top = float(cost[ok].max()) if ok.any() else 0.0
    return np.where(ok, cost, top + 1e3)


def join(*edges: Edge) -> Edge:
    return Edge(
        np.vstack([e.controls for e in edges]),
        np.concatenate([e.durations for e in edges]),
        np.vstack([e.states for e in edges]),
    )


def path_edge(tree: Tree, leaf: int) -> Edge:
    """The forward pieces root -> leaf of a forward tree."""
    chain = tree.chain(leaf)
    return join(*(tree.edge[k] for k in chain[1:])) if len(chain) > 1 else _EMPTY


@dataclass
class _Context:
    problem: PlanningProblem
    termination: Termination
    guide: Guide | None
    steering: StateSteering
