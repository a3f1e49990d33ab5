"""RRTPlanner: kinodynamic RRT with RK4 propagation of piecewise-constant controls (Hsu et al. style).

Each iteration samples a state (the goal region with probability ``goal_bias``, a point near the grid guide's
path with probability ``guide_bias``, else uniform), finds its nearest tree node under the weighted state metric
(``core.planners.neighbors``; position only for goal samples), propagates ``k`` candidate controls from it at once (one
batched RK4 rollout and one batched clearance query), keeps the longest valid prefix of each, and adds the
candidate ending closest to the sample. One candidate is a steering heuristic towards the sample; the others
are uniform in the control box. A candidate passing through the goal region ends the search (with an exact
braking segment when the goal bounds the final speed); so does an exact state-based connection into the goal
ball, tried from every node that comes closer to the goal (by the guide's cost-to-go) than any before it.
A search that has found nothing after ``guide_flight_after`` iterations (400) flies the guide path
stop-turn-go (``core.planners.flight``) and returns that flight when it is valid: the seed of a slot or a slalom
the sampling does not thread in time.

With ``steering = state`` the extension is an exact steered connection towards the sample (clipped to 2 m)
where one is admissible, and every new node is rewired RRT*-style: its parent, and its neighbours' parents, are
re-chosen through exact steering whenever that lowers their arrival time. The solution path is then rewired
through steering (``TreeOptions.shortcut``); with ``improve`` the search restarts until the termination and
the shortest seed is kept.

Moving obstacles (see ``core.planners.tree``): every extension is checked at its own times from the node's arrival time;
with probability ``wait_bias`` an iteration is a wait (brake to rest, hover) from the node nearest a sampled
state x time, sampled extensions pick their node in the state x time index, and a guided extension whose
candidates are all blocked or make no progress down the guide waits instead. RRT* rewiring (``steering =
state``) re-times whole subtrees, so it is **disabled** under moving obstacles (the steered extension itself
stays, checked at its times), as is the path shortcut.
"""

from __future__ import annotations

import math

import numpy as np

from kinopt.core.errors import NoSolutionFound
from kinopt.core.integrate import rollout_constant
from kinopt.core.planners.flight import GuideFlight
from kinopt.core.planners.options import RRTOptions, Steering
from kinopt.core.planners.tree import (
    Edge,
    NodeValues,
    Tree,
    TreePlanner,
    _Context,
    _finite,
    _Found,
    join,
    path_edge,
    weighted_index,
    wrap_angle,
)

__all__ = ["RRTOptions", "RRTPlanner", "wrap_angle"]


class RRTPlanner(TreePlanner):
    name = "rrt"

    def _search(self, ctx: _Context, rng: np.random.Generator) -> _Found:
        opt = self.options
        problem = ctx.problem
        timed = bool(problem.scene.moving)
        tree = Tree(opt.metric, time_weight=opt.time_weight if timed else None)
        tree.add_root(problem.start_array)
        ctx.trees, ctx.iterations = (tree,), 0
        iterations = 0
        self._best_ctg = math.inf
        fly_at = (
            opt.guide_flight_after if ctx.guide is not None and not timed and math.isinf(self._bound) else -1
        )
        self._ctgs = NodeValues(self.cost_to_go(ctx, problem.start_array))
        self._visits = NodeValues(0.0)
        while len(tree) < opt.max_nodes:
            self.check_stop(ctx.termination)
            if iterations == fly_at:
                edge = self._guide_flight(ctx)
                if edge is not None:
                    return _Found(edge, len(tree), iterations)
            iterations += 1
            ctx.iterations = iterations
            if timed and rng.random() < opt.wait_bias:
                target, _ = self.sample_state(problem, rng, ctx.guide)
                self._wait(ctx, tree, tree.nearest_timed(target, self.sample_time(tree, rng)), rng)
                continue
            if ctx.guide is not None and rng.random() < opt.greedy_bias:
                j = self._greedy(ctx, tree, rng, self._visits)
            else:
                j = self._sampled(ctx, tree, rng)
            if isinstance(j, _Found):
                j.iterations = iterations
                return j
            if j < 0:
                continue
            ctg = self.cost_to_go(ctx, tree.states[j])
            if self._closer_to_goal(ctg):
                e = self.steer_to_goal(ctx, tree.states[j], rng, tree.time[j])
                if e is not None:
                    return _Found(join(path_edge(tree, j), e), len(tree), iterations)
        raise NoSolutionFound(f"no trajectory found with {len(tree)} nodes")

    def _guide_flight(self, ctx: _Context) -> Edge | None:
        """The guide path flown stop-turn-go from the start (``core.planners.flight``), or None where a piece
        of it is invalid: exact, and valid wherever the guide's cells keep the body clear, so that a search
        which finds nothing in a slot or a slalom still returns a seed. Its stops make it slower than what the
        search finds where the search finds something, hence only after ``guide_flight_after`` iterations."""
        problem, opt = ctx.problem, self.options
        assert ctx.guide is not None
        flight = GuideFlight(
            problem,
            lambda traj: self.valid_prefix(problem, traj),
            self.clearance_of(problem),
            opt.step_s,
            opt.clearance_margin_m,
        )
        return flight.along(ctx.guide.path)

    def _closer_to_goal(self, ctg_m: float) -> bool:
        """Whether a new node at cost-to-go ctg_m is worth an exact connection into the goal: within
        ``goal_steer_radius_m`` and 0.1 m closer than every node tried before (it becomes the one to beat)."""
        if ctg_m < self.options.goal_steer_radius_m and ctg_m < self._best_ctg - 0.1:
            self._best_ctg = ctg_m
            return True
        return False

    def _sampled(self, ctx: _Context, tree: Tree, rng: np.random.Generator) -> int | _Found:
        """Sampled extension: a sampled state, its nearest node (by position for goal samples, in state x time
        under moving obstacles), then a steered extension (``steering = state``) or else the best of the
        propagated candidates. Returns the new node (-1: none) or a solution."""
        opt = self.options
        target, kind = self.sample_state(ctx.problem, rng, ctx.guide)
        if kind == "goal":
            i, _ = tree.nn_pos.nearest(target[:3])
        elif ctx.problem.scene.moving:
            i = tree.nearest_timed(target, self.sample_time(tree, rng))
        else:
            i, _ = tree.nn_full.nearest(opt.metric.embed(target))
        if opt.steering is Steering.STATE and kind != "goal":
            j = self._steer_extend(ctx, tree, i, target)
            if j >= 0:
                return j
        return self._propagate(ctx, tree, i, target, kind, rng)

    def _propagate(
        self, ctx: _Context, tree: Tree, i: int, target: np.ndarray, kind: str, rng: np.random.Generator
    ) -> int | _Found:
        """``k_controls`` candidates from node i (one steering heuristic towards target, the others uniform)
        rolled out at once; the valid candidate ending closest to target is added (and rewired with ``steering =
        state``), unless pruned. Returns the new node (-1: none) or a solution through the goal."""
        opt = self.options
        problem = ctx.problem
        h = opt.step_s
        x = tree.states[i]
        t0 = tree.time[i] if problem.scene.moving else None
        controls = self.random_controls(problem, rng, opt.k_controls)
        controls[0] = self.towards(problem, x, target)
        steps = int(rng.integers(opt.steps_min, opt.steps_max + 1))
        traj = rollout_constant(problem.vehicle, x, controls, h, steps)  # (steps+1, k, 6)
        n_valid = self.valid_prefix(problem, traj, t0, h)
        usable = np.flatnonzero(n_valid > 0)
        if usable.size == 0:
            return -1
        hit = self.goal_hit(problem, traj, n_valid, controls, h, t0)
        if hit is not None:
            return _Found(join(path_edge(tree, i), hit[1]), len(tree) + 1, 0)
        ends = traj[n_valid[usable], usable]
        if kind == "goal":
            d = np.linalg.norm(ends[:, :3] - target[:3], axis=1)
        else:
            d = opt.metric.distance(ends, target[None, :])
        best = int(np.argmin(d))
        c = usable[best]
        end = ends[best].copy()
        if self._pruned(ctx, tree.time[i] + float(n_valid[c]) * h, self.cost_to_go(ctx, end)):
            return -1
        j = tree.add(end, i, Edge.constant(controls[c], float(n_valid[c]) * h, end))
        self._visits.append(0)
        self._ctgs.append(self.cost_to_go(ctx, end))
        if opt.steering is Steering.STATE:
            self._rewire(ctx, tree, j)
        return j

    def _greedy(
        self, ctx: _Context, tree: Tree, rng: np.random.Generator, visits: NodeValues
    ) -> int | _Found:
        """Guided extension: a node drawn with weight exp(-cost_to_go / lambda) / (1 + visits)^2, candidates
        headed at the guide's look-ahead point (full, no and reverse throttle) plus random ones; the candidate
        ending lowest on the cost-to-go is added. Under moving obstacles a wait from the node is the fallback
        candidate: taken when every candidate is cut short (not from a node reached by a wait). Returns the
        new node (-1: none) or a solution."""
        opt = self.options
        problem = ctx.problem
        assert ctx.guide is not None
        c = _finite(self._ctgs.values)
        w = np.exp(-(c - c.min()) / opt.greedy_lambda_m) / (1.0 + visits.values) ** 2
        i = weighted_index(w, rng)
        visits[i] += 1
        x = tree.states[i]
        look = ctx.guide.lookahead(x[:3])
        controls = self.random_controls(problem, rng, opt.k_controls)
        base = self.towards(problem, x, look)
        amax = problem.vehicle.bounds.accel_max
        for m, a in enumerate((amax, 0.0, -amax)):
            controls[m] = base
            controls[m, 2] = a
        h = opt.step_s
        steps = int(rng.integers(opt.steps_min, opt.steps_max + 1))
        traj = rollout_constant(problem.vehicle, x, controls, h, steps)
        timed = bool(problem.scene.moving)
        t0 = tree.time[i] if timed else None
        n_valid = self.valid_prefix(problem, traj, t0, h)
        usable = np.flatnonzero(n_valid > 0)
        if usable.size == 0:
            visits[i] += 2
            return self._wait(ctx, tree, i, rng) if timed and not self._waited(tree, i) else -1
        hit = self.goal_hit(problem, traj, n_valid, controls, h, t0)
        if hit is not None:
            return _Found(join(path_edge(tree, i), hit[1]), len(tree) + 1, 0)
        ends = traj[n_valid[usable], usable]
        ctg = ctx.guide.cost_to_go(ends[:, :3])
        best = int(np.argmin(ctg))
        # Blocked: every candidate cut short (by a collision or a bound); wait instead, unless it just waited.
        if timed and bool(np.all(n_valid < steps)) and not self._waited(tree, i):
            j = self._wait(ctx, tree, i, rng)
            if j >= 0:
                return j
        cc = usable[best]
        if self._pruned(ctx, tree.time[i] + float(n_valid[cc]) * h, float(ctg[best])):
            visits[i] += 1
            return -1
        end = ends[best].copy()
        j = tree.add(end, i, Edge.constant(controls[cc], float(n_valid[cc]) * h, end))
        visits.append(0)
        self._ctgs.append(float(ctg[best]))
        return j

    @staticmethod
    def _waited(tree: Tree, i: int) -> bool:
        """Whether node i was reached by a wait (guided waits are not chained: a passage still blocked after
        one wait is more likely blocked for good, e.g. by an obstacle that has stopped there)."""
        e = tree.edge[i]
        return len(e.durations) > 0 and not e.controls[-1].any() and e.states[-1, 5] == 0.0

    def _wait(self, ctx: _Context, tree: Tree, i: int, rng: np.random.Generator) -> int:
        """Add a wait (``TreePlanner.wait_edge``) from node i; the new node (-1: none, or pruned)."""
        e = self.wait_edge(ctx.problem, tree.states[i], tree.time[i], rng)
        if e is None:
            return -1
        end = e.states[-1].copy()
        ctg = self.cost_to_go(ctx, end)
        if self._pruned(ctx, tree.time[i] + e.duration, ctg):
            return -1
        j = tree.add(end, i, e)
        self._visits.append(0)
        self._ctgs.append(ctg)
        return j

    def _pruned(self, ctx: _Context, arrival_s: float, ctg_m: float) -> bool:
        """Whether a node reached at arrival_s with cost-to-go ctg_m cannot beat the bound (improve). Without a
        bound nothing is pruned (a node the guide's grid cuts off, cost-to-go inf, may still lead somewhere)."""
        if not math.isfinite(self._bound):
            return False
        return arrival_s + ctg_m / ctx.problem.vehicle.speed_max() >= self._bound

    @staticmethod
    def cost_to_go(ctx: _Context, x: np.ndarray) -> float:
        if ctx.guide is not None:
            return float(ctx.guide.cost_to_go(x[:3]))
        return float(ctx.problem.goal.position_error(x))

    def _steer_extend(self, ctx: _Context, tree: Tree, i: int, target: np.ndarray) -> int:
        """Exact steered extension from node i towards target (clipped to 2 m); -1 when not admissible."""
        x = tree.states[i]
        t = target.copy()
        d = t[:3] - x[:3]
        dist = float(np.linalg.norm(d))
        if dist < 1e-6:
            return -1
        if dist > 2.0:
            t[:3] = x[:3] + d * (2.0 / dist)
        seg = ctx.steering.steer(x, t, tree.time[i])
        if seg is None:
            return -1
        j = tree.add(seg.states[-1].copy(), i, Edge.of_segment(seg))
        self._visits.append(0)
        self._ctgs.append(self.cost_to_go(ctx, tree.states[j]))
        self._rewire(ctx, tree, j)
        return j

    def _rewire(self, ctx: _Context, tree: Tree, j: int) -> None:
        """RRT*-style: re-choose j's parent, then its neighbours' parents, through exact steering whenever
        that lowers the arrival time (neighbours: the ``rewire_k`` nearest within 2 m). Off under moving
        obstacles: reparenting shifts a whole subtree in time, and its edges were checked at the old times."""
        if ctx.problem.scene.moving:
            return
        opt = self.options
        vmax = ctx.problem.vehicle.speed_max()
        xj = tree.states[j]
        near = tree.nn_full.within(opt.metric.embed(xj), 2.0)
        near = near[near != j]
        if near.size == 0:
            return
        dist = np.linalg.norm(np.asarray([tree.states[k][:3] for k in near]) - xj[:3], axis=1)
        near = near[np.argsort(dist)][: opt.rewire_k]
        for k in near:
            k = int(k)
            if ctx.termination.should_stop():
                return
            gap = float(np.linalg.norm(tree.states[k][:3] - xj[:3])) / vmax
            if k == tree.parent[j] or tree.time[k] + gap >= tree.time[j] - 1e-6 or tree.is_ancestor(j, k):
                continue
            seg = ctx.steering.steer(tree.states[k], xj)
            if seg is not None and tree.time[k] + seg.duration < tree.time[j] - 1e-6:
                tree.reparent(j, k, Edge.of_segment(seg))
        for k in near:
            k = int(k)
            if ctx.termination.should_stop():
                return
            gap = float(np.linalg.norm(tree.states[k][:3] - xj[:3])) / vmax
            if tree.parent[k] < 0 or tree.time[j] + gap >= tree.time[k] - 1e-6 or tree.is_ancestor(k, j):
                continue
            seg = ctx.steering.steer(xj, tree.states[k])
            if seg is not None and tree.time[j] + seg.duration < tree.time[k] - 1e-6:
                tree.reparent(k, j, Edge.of_segment(seg))
