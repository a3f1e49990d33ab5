"""BiRRTPlanner: a forward tree from the start and a backward tree from the goal region, bridged exactly.

The forward tree grows like :class:`core.planners.rrt.RRTPlanner` (guided and sampled extensions). The backward tree
grows from states in the goal region (Hsu et al.'s endgame region: goal-ball positions, headings along the
guide's approach, speeds within the goal's bound) by RK4 integration in reverse time (step ``-step_s``): its
edges, flown forward, lead from each node to its parent and on into the goal. After every extension the new
node is paired with the nearest node of the other tree (weighted state metric, KD-tree); within
``connect_radius`` the gap is bridged by exact state-based steering (``core.planners.steering``), which lands on the
backward node to 1e-9. The backward tree's controls are then re-flown forward from the bridge's end (same RK4
step) and re-checked, so the result is one continuous trajectory whose states follow from its controls; the
state jump at the junction is the steering's end error.

Moving obstacles: a backward tree cannot know when its nodes will be reached (its times are times to go, not
scene times), so its edges cannot be checked against moving obstacles. When the scene has any, the search
**falls back to the forward RRT** (:class:`core.planners.rrt.RRTPlanner`'s search, with the forward goal connection on
whatever ``forward_goal`` says; logged at INFO); the result is still reported as ``birrt``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinopt.core.errors import NoSolutionFound
from kinopt.core.integrate import rollout_constant
from kinopt.core.planners.options import TreeOptions
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.planners.tree import Edge, NodeValues, Tree, _Context, _Found, join, path_edge

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BiRRTOptions:
    """connect_radius: metric distance within which a bridge is tried; root_every: a new backward root every
    this many iterations (the goal region is a set); forward_goal: the forward tree may also end the search by
    itself (a rollout through the goal ball, or steering into it); without it only a bridge does."""

    connect_radius: float = 2.0
    root_every: int = 50
    forward_goal: bool = True


@dataclass(frozen=True)
class Junction:
    """Where the last bridge landed: forward node, backward node, steering end error (state jump)."""

    forward: int
    backward: int
    jump: float


class BiRRTPlanner(RRTPlanner):
    name = "birrt"

    def __init__(self, options: TreeOptions | None = None, bi: BiRRTOptions | None = None) -> None:
        super().__init__(options)
        self.bi = bi or BiRRTOptions()
        self.last_junction: Junction | None = None

    def goal_hit(self, problem: Any, *args: Any, **kwargs: Any) -> Any:
        # The forward-RRT fallback (moving obstacles) can only end through the forward goal connection.
        use = self.bi.forward_goal or bool(problem.scene.moving)
        return super().goal_hit(problem, *args, **kwargs) if use else None

    def steer_to_goal(self, ctx: _Context, *args: Any, **kwargs: Any) -> Any:
        use = self.bi.forward_goal or bool(ctx.problem.scene.moving)
        return super().steer_to_goal(ctx, *args, **kwargs) if use else None

    def _root(self, ctx: _Context, bwd: Tree, rng: np.random.Generator) -> None:
        """A goal-region state as a new backward root: approach direction from the guide (else from the
        start), jittered."""
        problem = ctx.problem
        src = problem.start_array.copy()
        if ctx.guide is not None and len(ctx.guide.path) >= 2:
            src[:3] = ctx.guide.path[-2]
        for x in self.goal_states(problem, src, rng, k=3)[rng.permutation(3)]:
            x[3] += rng.normal(scale=0.3) if problem.goal.yaw is None else 0.0
            if (
                problem.goal.contains(x)
                and float(problem.body_clearance(x)) >= self.options.clearance_margin_m
            ):
                bwd.add_root(x)
                return

    def _extend_backward(self, ctx: _Context, bwd: Tree, rng: np.random.Generator) -> int:
        opt = self.options
        problem = ctx.problem
        if ctx.guide is not None and rng.random() < 0.7:
            target = ctx.guide.sample(rng, problem.vehicle.speed_max() * rng.uniform(0.6, 1.0))
        else:
            target, _ = self.sample_state(problem, rng, None)
        i, _ = bwd.nn_full.nearest(opt.metric.embed(target))
        x = bwd.states[i]
        controls = self.random_controls(problem, rng, opt.k_controls)
        controls[0] = self.towards(problem, x, target, reverse=True)
        h = opt.step_s
        steps = int(rng.integers(opt.steps_min, opt.steps_max + 1))
        traj = rollout_constant(problem.vehicle, x, controls, -h, steps)
        n_valid = self.valid_prefix(problem, traj)
        # Negative speeds would make the flat steering fail; keep the backward tree moving forwards.
        usable = np.flatnonzero(n_valid > 0)
        if usable.size == 0:
            return -1
        ends = traj[n_valid[usable], usable]
        d = opt.metric.distance(ends, target[None, :])
        best = int(np.argmin(d))
        c = usable[best]
        end = ends[best].copy()
        # In forward time the edge leads from the new node to its parent x.
        return bwd.add(end, i, Edge.constant(controls[c], float(n_valid[c]) * h, x.copy()))

    def _bridge(self, ctx: _Context, fwd: Tree, f: int, bwd: Tree, b: int) -> _Found | None:
        xf, xb = fwd.states[f], bwd.states[b]
        dp = xb[:3] - xf[:3]
        dist = float(np.linalg.norm(dp))
        if dist > 0.3:
            u = dp / dist
            hf = np.array(
                [math.cos(xf[3]) * math.cos(xf[4]), math.sin(xf[3]) * math.cos(xf[4]), math.sin(xf[4])]
            )
            hb = np.array(
                [math.cos(xb[3]) * math.cos(xb[4]), math.sin(xb[3]) * math.cos(xb[4]), math.sin(xb[4])]
            )
            if (xf[5] > 0.05 and hf @ u < 0.3) or (xb[5] > 0.05 and hb @ u < 0.3):
                return None
        seg = ctx.steering.steer(xf, xb)
        if seg is None:
            return None
        replay = self._replay(ctx, seg.states[-1], bwd, b)
        if replay is None:
            return None
        self.last_junction = Junction(f, b, seg.end_error)
        return _Found(join(path_edge(fwd, f), Edge.of_segment(seg), replay), len(fwd) + len(bwd), 0)

    def _replay(self, ctx: _Context, x: np.ndarray, bwd: Tree, b: int) -> Edge | None:
        """Fly the backward chain b -> root forward from x; None if it leaves free space or misses the goal."""
        problem = ctx.problem
        h = self.options.step_s
        us, dts, ends = [], [], []
        k = b
        while bwd.parent[k] >= 0:
            e = bwd.edge[k]
            u, dt = e.controls[0], float(e.durations[0])
            n = max(1, math.ceil(dt / h - 1e-9))
            traj = rollout_constant(problem.vehicle, x, u[None, :], dt / n, n)
            if self.valid_prefix(problem, traj)[0] < n:
                return None
            x = traj[-1, 0].copy()
            us.append(u)
            dts.append(dt)
            ends.append(x)
            k = bwd.parent[k]
        if not bool(problem.goal.contains(x, tol=1e-9)):
            return None
        if not us:
            return Edge(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 6)))
        return Edge(np.asarray(us), np.asarray(dts), np.asarray(ends))

    def _search(self, ctx: _Context, rng: np.random.Generator) -> _Found:
        opt = self.options
        problem = ctx.problem
        if problem.scene.moving:
            log.info("birrt: %d moving obstacles, falling back to the forward RRT", len(problem.scene.moving))
            return super()._search(ctx, rng)
        fwd = Tree(opt.metric)
        fwd.add_root(problem.start_array)
        bwd = Tree(opt.metric, reverse=True)
        ctx.trees, ctx.iterations = (fwd, bwd), 0
        self._root(ctx, bwd, rng)
        self._ctgs = NodeValues(self.cost_to_go(ctx, problem.start_array))
        self._visits = NodeValues(0.0)
        self._best_ctg = math.inf
        iterations = 0
        r = self.bi.connect_radius
        while len(fwd) + len(bwd) < opt.max_nodes:
            self.check_stop(ctx.termination)
            iterations += 1
            ctx.iterations = iterations
            if len(bwd) == 0 or iterations % self.bi.root_every == 0:
                self._root(ctx, bwd, rng)
            # Forward extension (guided or sampled).
            if ctx.guide is not None and rng.random() < opt.greedy_bias:
                j = self._greedy(ctx, fwd, rng, self._visits)
            else:
                j = self._extend_forward(ctx, fwd, rng)
            if isinstance(j, _Found):
                j.nodes += len(bwd)
                j.iterations = iterations
                return j
            if j >= 0:
                xj = fwd.states[j]
                if len(bwd):
                    b, gap = bwd.nn_full.nearest(opt.metric.embed(xj))
                    if gap < r:
                        found = self._bridge(ctx, fwd, j, bwd, b)
                        if found is not None:
                            found.iterations = iterations
                            return found
                if self._closer_to_goal(self._ctgs[j]):
                    e = self.steer_to_goal(ctx, xj, rng)
                    if e is not None:
                        return _Found(join(path_edge(fwd, j), e), len(fwd) + len(bwd), iterations)
            # Backward extension, then a bridge from the nearest forward node.
            if len(bwd):
                m = self._extend_backward(ctx, bwd, rng)
                if m >= 0:
                    f, gap = fwd.nn_full.nearest(opt.metric.embed(bwd.states[m]))
                    if gap < r:
                        found = self._bridge(ctx, fwd, f, bwd, m)
                        if found is not None:
                            found.iterations = iterations
                            return found
        raise NoSolutionFound(f"no trajectory found with {len(fwd) + len(bwd)} nodes")

    def _extend_forward(self, ctx: _Context, fwd: Tree, rng: np.random.Generator) -> int | _Found:
        """Sampled forward extension: like the RRT's propagation, without steering or pruning (the weighted
        state metric picks the candidate for goal samples too). Returns the new node (-1: none) or a solution
        through the goal (its ``nodes`` counting the forward tree only)."""
        opt = self.options
        problem = ctx.problem
        h = opt.step_s
        target, kind = self.sample_state(problem, rng, ctx.guide)
        i = (
            fwd.nn_pos.nearest(target[:3])
            if kind == "goal"
            else fwd.nn_full.nearest(opt.metric.embed(target))
        )[0]
        x = fwd.states[i]
        controls = self.random_controls(problem, rng, opt.k_controls)
        controls[0] = self.towards(problem, x, target)
        steps = int(rng.integers(opt.steps_min, opt.steps_max + 1))
        traj = rollout_constant(problem.vehicle, x, controls, h, steps)
        n_valid = self.valid_prefix(problem, traj)
        usable = np.flatnonzero(n_valid > 0)
        if usable.size == 0:
            return -1
        hit = self.goal_hit(problem, traj, n_valid, controls, h)
        if hit is not None:
            return _Found(join(path_edge(fwd, i), hit[1]), len(fwd), 0)
        ends = traj[n_valid[usable], usable]
        d = opt.metric.distance(ends, target[None, :])
        c = usable[int(np.argmin(d))]
        end = ends[int(np.argmin(d))].copy()
        j = fwd.add(end, i, Edge.constant(controls[c], float(n_valid[c]) * h, end))
        self._visits.append(0)
        self._ctgs.append(self.cost_to_go(ctx, end))
        return j
