"""Search trees and what the tree planners share: edges, validity, goal tests, assembly, shortcutting.

A :class:`Tree` stores states (n, 6) with, per node, its parent and the edge from the parent: a short list of
zero-order-hold pieces (controls (m, 3), durations (m,) [s], end states (m, 6)). A propagated edge is one
piece (one control held for a few RK4 steps); a steered edge (``core.planners.steering``) has one piece per knot. A
backward tree (``reverse=True``) is grown in reverse time from goal states: the edge of node ``i`` leads, in
forward time, from ``i`` to its parent.

:class:`TreePlanner` holds the parts every planner uses: the sampler-side validity test (RK4 states every
``step_s`` with ``clearance_margin_m`` extra clearance, pitch and speed bounds), goal hits along batched
rollouts (with the exact braking segment when the goal bounds the final speed), exact steering to the goal
ball, rewiring of the solution path through steering (each shortcut replaces a stretch of the path by a
steered connection that arrives earlier at the same state), the result's trajectory, and the anytime loop of
``improve``.

Moving obstacles (state x time, Hsu et al. section 6): every node carries its arrival time ``Tree.time`` on the
scene clock (the plan starts at t = 0), and every rollout, braking segment, steered connection and wait is
checked against the moving obstacles at its own propagated times (the node's arrival time plus the step
offsets), with :func:`core.planners.steering.moving_margin_m` extra clearance on top of ``clearance_margin_m`` (drone and
obstacles both move between the samples). The goal connection of a forward tree (a rollout through the goal
ball, its braking end, steering into the ball) is checked at the times it would be flown from the node's own
arrival time. A **wait** (``wait_edge``: brake straight to v = 0, then hover with zero controls for a random
time) puts a node at the same place later, so a passage blocked for a while can be passed once it clears;
a separate nearest-neighbour index over (state embedding, ``time_weight`` * arrival time) with sampled target
times lets late nodes be expanded. Shortcutting re-times the later pieces of a path, so it is **disabled** when
the scene has moving obstacles (the path is returned as searched). Without moving obstacles none of this runs:
no times are passed, no random numbers drawn, static scenes are planned exactly as before.
"""

from __future__ import annotations

import abc
import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from kinopt.core.geometry.clearance import BatchedClearance
from kinopt.core.integrate import rollout_constant
from kinopt.core.planners.guide import Guide, guide_cost_s, guide_for
from kinopt.core.planners.neighbors import NearestNeighbors
from kinopt.core.planners.options import StateMetric, TreeOptions
from kinopt.core.planners.seed import SearchExhausted, SearchStopped, SeedResult
from kinopt.core.planners.steering import Segment, StateSteering, SteeringOptions, moving_margin_m
from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, IndexArray

log = logging.getLogger(__name__)


def wrap_angle(a: Array | float) -> Array:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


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

# The shortest brake a wait flies [s]; from slower speeds it hovers as it is.
MIN_BRAKE_S = 1e-6


class Tree:
    """Growable tree with a KD-tree over the weighted state embedding and one over positions; with
    ``time_weight`` (moving obstacles) a third over (embedding, time_weight * arrival time) [m, m/s * s]."""

    def __init__(self, metric: StateMetric, reverse: bool = False, time_weight: float | None = None) -> None:
        self.metric = metric
        self.reverse = reverse
        self.states: list[Array] = []
        self.parent: list[int] = []
        self.edge: list[Edge] = []
        self.time: list[float] = []  # arrival time from the root [s] (time to go, for a backward tree)
        self.children: list[list[int]] = []
        self.nn_full = NearestNeighbors(7)
        self.nn_pos = NearestNeighbors(3)
        self.time_weight = time_weight
        self.nn_time = NearestNeighbors(8) if time_weight is not None else None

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
        if self.nn_time is not None:
            assert self.time_weight is not None
            self.nn_time.add(np.append(self.metric.embed(state), self.time_weight * t))
        return len(self.states) - 1

    def nearest_timed(self, target: Array, t: float) -> int:
        """Nearest node to (target state, time t) in the state x time index (needs ``time_weight``)."""
        assert self.nn_time is not None and self.time_weight is not None
        return self.nn_time.nearest(np.append(self.metric.embed(target), self.time_weight * t))[0]

    def reparent(self, i: int, parent: int, edge: Edge) -> None:
        """Give node i a new parent and edge; shift the arrival times of its subtree (the state x time index
        is not updated: rewiring is off under moving obstacles)."""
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
        self._margin_key: tuple[int, float] | None = None
        self._margin = 0.0

    # -- the interface ----------------------------------------------------------------------------------------
    def solve(
        self, problem: PlanningProblem, termination: Termination, rng: np.random.Generator
    ) -> SeedResult:
        t0 = time.perf_counter()
        opt = self.options
        guide = None
        if opt.guide_bias > 0:
            cost = guide_cost_s(problem, opt.guide)
            # Half the time left at most: the guide's grid cannot be stopped once started.
            if cost <= 0.5 * termination.remaining():
                guide = guide_for(problem, opt.guide)
            else:
                log.info(
                    "%s: no guide (about %.3f s to build, %.3f s left)",
                    self.name,
                    cost,
                    termination.remaining(),
                )
        if guide is not None and not guide.reachable:
            guide = None  # the grid cuts the goal off: plain sampling (the grid may be too coarse)
        clearance = self.clearance_of(problem)
        steering = StateSteering(
            problem,
            SteeringOptions(step_s=opt.step_s, clearance_margin_m=opt.clearance_margin_m),
            clearance,
        )
        ctx = _Context(problem, termination, guide, steering)
        best = self._first(ctx, rng)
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
            raise SearchStopped("seed search cancelled", best.nodes, best.iterations, ErrorCode.CANCELLED)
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

    def _first(self, ctx: _Context, rng: np.random.Generator) -> _Found:
        """The first search; a stop or an exhausted search re-raised with the nodes and iterations it used."""
        try:
            return self._search(ctx, rng)
        except PlanningStopped as exc:
            raise SearchStopped(exc.message, ctx.nodes, ctx.iterations, exc.code) from exc
        except NoSolutionFound as exc:
            raise SearchExhausted(exc.message, ctx.nodes, ctx.iterations) from exc

    @abc.abstractmethod
    def _search(self, ctx: _Context, rng: np.random.Generator) -> _Found:
        """One search until the first solution (each planner's own expansion; it registers its trees and
        counts its iterations on ``ctx``, so that a failed search reports what it used)."""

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

    def moving_margin(self, problem: PlanningProblem) -> float:
        """Extra clearance against moving obstacles [m] for samples ``step_s`` apart (once per problem)."""
        key = (id(problem), self.options.step_s)
        if self._margin_key != key:
            self._margin_key = key
            self._margin = moving_margin_m(problem, self.options.step_s)
        return self._margin

    def moving_ok(self, problem: PlanningProblem, states: Array, times: Array | float) -> NDArray[np.bool_]:
        """Whether the body clears the moving obstacles by clearance_margin_m + the moving margin.
        states (..., 6), times broadcast to (...) [s, scene clock] -> (...) bool."""
        body = problem.vehicle.body
        centers = body.sphere_centers(states)
        t = np.broadcast_to(np.asarray(times, dtype=float), np.shape(states)[:-1])[..., None]
        d = np.min(problem.scene.moving_distance(centers, t) - body.radii_array, axis=-1)
        ok: NDArray[np.bool_] = d >= self.options.clearance_margin_m + self.moving_margin(problem)
        return ok

    def valid_prefix(
        self, problem: PlanningProblem, traj: Array, t0: Array | float | None = None, h: float | None = None
    ) -> IndexArray:
        """traj: (s+1, k, 6) rollouts -> (k,) number of valid steps from the start of each.

        t0: scene time [s] of the rollouts' start (scalar or (k,)) and h: their step [s]; with both and moving
        obstacles in the scene, step i is also checked against them at t0 + i * h (else static only)."""
        margin = self.options.clearance_margin_m
        ok = self.clearance_of(problem).body_clearance(problem, traj[1:], cap_m=margin) >= margin
        ok &= problem.vehicle.state_violation(traj[1:]) <= 0.0
        if t0 is not None and h is not None and problem.scene.moving:
            steps = traj.shape[0] - 1
            times = np.asarray(t0, dtype=float) + h * np.arange(1, steps + 1).reshape(
                (steps,) + (1,) * (traj.ndim - 2)
            )
            ok &= self.moving_ok(problem, traj[1:], times)
        return np.argmin(np.vstack([ok, np.zeros((1, ok.shape[1]), dtype=bool)]), axis=0)

    def wait_edge(
        self, problem: PlanningProblem, x: Array, t0: float, rng: np.random.Generator
    ) -> Edge | None:
        """A wait from x reached at scene time t0 [s]: brake straight to v = 0 (a = -sign(v) a_max), then hover
        with zero controls for a random time in [wait_s_min, wait_s_max] (at v = 0 the state is fixed whatever
        the pitch); every sample checked at its time. None if the brake or the hover collides."""
        opt = self.options
        amax = problem.vehicle.bounds.accel_max
        hold_s = float(rng.uniform(opt.wait_s_min, opt.wait_s_max))
        controls, durations, ends = [], [], []
        t = t0
        x = np.asarray(x, dtype=float)
        # A start all but at rest (round-off of a replan's measured state) hovers as it is: a brake of under a
        # microsecond would only add a sliver interval to the seed.
        if abs(x[5]) > MIN_BRAKE_S * amax:
            dt = abs(x[5]) / amax
            steps = max(1, math.ceil(dt / opt.step_s - 1e-9))
            u = np.array([0.0, 0.0, -math.copysign(amax, x[5])])
            traj = rollout_constant(problem.vehicle, x, u[None, :], dt / steps, steps)
            if self.valid_prefix(problem, traj, t0, dt / steps)[0] < steps:
                return None
            x = traj[-1, 0].copy()
            x[5] = 0.0  # remove round-off: the hover must be exact
            controls.append(u)
            durations.append(dt)
            ends.append(x)
            t += dt
        n = max(1, math.ceil(hold_s / opt.step_s - 1e-9))
        times: Array = t + hold_s / n * np.arange(1, n + 1, dtype=float)
        if not bool(np.all(self.moving_ok(problem, np.broadcast_to(x, (n, 6)), times))):
            return None
        controls.append(np.zeros(3))
        durations.append(hold_s)
        ends.append(x.copy())
        return Edge(np.asarray(controls), np.asarray(durations), np.asarray(ends))

    def sample_time(self, tree: Tree, rng: np.random.Generator) -> float:
        """A target arrival time [s] for the state x time index: uniform up to a wait past the latest node."""
        return float(rng.uniform(0.0, max(tree.time) + self.options.wait_s_max))

    def random_controls(self, problem: PlanningProblem, rng: np.random.Generator, k: int) -> Array:
        return rng.uniform(-1.0, 1.0, size=(k, 3)) * problem.vehicle.bounds.control_max

    def towards(self, problem: PlanningProblem, x: Array, target: Array, reverse: bool = False) -> Array:
        """(3,) steering heuristic control from x towards target's position (full throttle; in reverse time
        the heading is turned towards the direction the vehicle came from). The yaw rate cancels the broken
        motor's drift (``psi' = omega + bias``; in reverse time too, where both signs flip)."""
        umax = problem.vehicle.bounds.control_max
        bias = problem.vehicle.yaw_bias()
        d = (x[:3] - target[:3]) if reverse else (target[:3] - x[:3])
        horiz = math.hypot(d[0], d[1])
        psi_des = math.atan2(d[1], d[0])
        theta_des = math.atan2(d[2], max(horiz, 1e-9))
        sgn = -1.0 if reverse else 1.0
        return np.clip(
            [
                sgn * 2.0 * float(wrap_angle(psi_des - x[3])) - bias,
                sgn * 2.0 * (theta_des - x[4]),
                sgn * umax[2],
            ],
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
        # Where the body fits at the pitch drawn below; an axis on which it does not (a room lower than the
        # body pitched) is sampled at its middle: the edges towards the sample are checked sphere by sphere.
        reach = problem.vehicle.body.extent_m(0.5 * b.theta_max)
        lo, hi = room.lo_array + reach, room.hi_array - reach
        mid = 0.5 * (lo + hi)
        p = rng.uniform(np.minimum(lo, mid), np.maximum(hi, mid))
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

    def brake(self, problem: PlanningProblem, x: Array, t0: float | None = None) -> Edge | None:
        """Exact braking segment from x (reached at scene time t0 [s], None: static check only) to the goal's
        final-speed bound, or None if it leaves the goal or free space."""
        vf = problem.goal.speed_max
        if vf is None or abs(x[5]) <= vf:
            return None
        amax = problem.vehicle.bounds.accel_max
        dt = (abs(x[5]) - vf) / amax
        steps = max(1, math.ceil(dt / self.options.step_s))
        h = dt / steps
        u = np.array([0.0, 0.0, -math.copysign(amax, x[5])])
        traj = rollout_constant(problem.vehicle, x, u[None, :], h, steps)
        if self.valid_prefix(problem, traj, t0, h)[0] < steps:
            return None
        end = traj[-1, 0].copy()
        end[5] = math.copysign(vf, x[5])  # remove round-off so the bound holds exactly
        if not problem.goal.contains(end):
            return None
        return Edge.constant(u, dt, end)

    def goal_hit(
        self,
        problem: PlanningProblem,
        traj: Array,
        n_valid: IndexArray,
        controls: Array,
        h: float,
        t0: float | None = None,
    ) -> tuple[int, Edge] | None:
        """The first candidate of a rollout (steps+1, k, 6) that reaches the goal region within its valid
        prefix: (candidate, edge from the rollout's start, braking included). t0: scene time of the rollout's
        start [s] (the braking end is checked at its own times; None: static check only)."""
        steps = traj.shape[0] - 1
        in_ball = problem.goal.position_error(self.braking_end(problem, traj[1:])) <= 0.0
        in_ball &= np.arange(1, steps + 1)[:, None] <= n_valid[None, :]
        for c in np.flatnonzero(in_ball.any(axis=0)):
            for s in np.flatnonzero(in_ball[:, c]):
                end = traj[s + 1, c]
                first = Edge.constant(controls[c], (s + 1) * h, end.copy())
                if problem.goal.contains(end):
                    return int(c), first
                brake = self.brake(problem, end, None if t0 is None else t0 + (s + 1) * h)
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

    def steer_to_goal(
        self, ctx: _Context, x: Array, rng: np.random.Generator, t0: float = 0.0
    ) -> Edge | None:
        """An exact steered connection from x (reached at scene time t0 [s]) into the goal region, or None."""
        for target in self.goal_states(ctx.problem, x, rng):
            if ctx.termination.should_stop():
                return None
            if not ctx.problem.goal.contains(target):
                continue
            seg = ctx.steering.steer(x, target, t0)
            if seg is not None and bool(ctx.problem.goal.contains(seg.states[-1], tol=1e-9)):
                return Edge.of_segment(seg)
        return None

    def _shortcut(self, ctx: _Context, found: _Found, rng: np.random.Generator, t0: float) -> _Found:
        """Rewire the solution path through exact steering: from each knot, connect to the farthest later
        knot (tried from the far end) whose steered arrival is earlier than the path's; repeat until the budget
        or no improvement. Off under moving obstacles: a shortcut would shift every later piece in time."""
        if not self.options.shortcut:
            return found
        if ctx.problem.scene.moving:
            log.debug("%s: shortcutting skipped (moving obstacles)", self.name)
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


class NodeValues:
    """One number per tree node, appended as the nodes are (amortised doubling). ``values`` is a view of the
    live prefix (n,), so a draw weighted over every node costs no conversion from a list, only array
    arithmetic."""

    def __init__(self, first: float) -> None:
        self._buf = np.empty(256)
        self._buf[0] = first
        self._n = 1

    def append(self, value: float) -> None:
        if self._n == self._buf.size:
            self._buf = np.concatenate([self._buf, np.empty(self._buf.size)])
        self._buf[self._n] = value
        self._n += 1

    @property
    def values(self) -> Array:
        return self._buf[: self._n]

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> float:
        return float(self.values[i])

    def __setitem__(self, i: int, value: float) -> None:
        self.values[i] = value


def weighted_index(weights: Array, rng: np.random.Generator) -> int:
    """An index drawn with probability proportional to ``weights`` (n,), > 0 somewhere: the same draw as
    ``rng.choice(n, p=weights / weights.sum())``, one uniform number, without its checks of ``p``."""
    cdf = np.cumsum(weights / weights.sum())
    cdf /= cdf[-1]
    return int(cdf.searchsorted(rng.random(), side="right"))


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
    """What one search works with, and its counters: the trees it grows and the iterations so far."""

    problem: PlanningProblem
    termination: Termination
    guide: Guide | None
    steering: StateSteering
    trees: tuple[Tree, ...] = ()
    iterations: int = 0

    @property
    def nodes(self) -> int:
        return sum(len(t) for t in self.trees)
