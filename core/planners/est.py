"""ESTPlanner: expansive-space tree with density-weighted milestone selection (Hsu et al., section 6.2).

Milestones are binned over position (``bin_m`` cubes) and heading (``yaw_bins`` sectors). Each expansion draws
a milestone with probability proportional to ``1 / (bin count)`` (inversely proportional to the local density
of the tree), times ``exp(-cost_to_go / lambda)`` when the grid guide is on, propagates ``k`` random controls
(with the guide on, one of them headed at the guide's look-ahead point), each with a random duration (one batched RK4 rollout and one batched clearance query), and adds the valid end
of every candidate as a new milestone. A candidate passing through the goal region ends the search; so does
an exact steered connection into the goal ball from a milestone closer to the goal than any before it.

Moving obstacles (see ``core.planners.tree``): the bins gain a time axis (``time_bin_s``, as Hsu et al. bin
configuration x time), every expansion is checked at its times from the milestone's arrival time, and with
probability ``wait_bias`` an expansion is a wait (brake to rest, hover) from the drawn milestone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinopt.core.errors import NoSolutionFound
from kinopt.core.integrate import rollout_constant
from kinopt.core.planners.options import TreeOptions
from kinopt.core.planners.tree import Edge, Tree, TreePlanner, _Context, _finite, _Found, join, path_edge


@dataclass(frozen=True)
class ESTOptions:
    """bin_m: position bin [m]; yaw_bins: heading sectors; lambda_m: cost-to-go length scale of the
    selection weight [m]; k: controls per expansion; time_bin_s: time bin under moving obstacles [s]."""

    bin_m: float = 0.5
    yaw_bins: int = 8
    lambda_m: float = 0.5
    k: int = 8
    time_bin_s: float = 1.0


class ESTPlanner(TreePlanner):
    name = "est"

    def __init__(self, options: TreeOptions | None = None, est: ESTOptions | None = None) -> None:
        super().__init__(options)
        self.est = est or ESTOptions()

    def _bin(self, x: np.ndarray, t: float | None = None) -> tuple[int, ...]:
        """Position x heading bin, and time bin when t is given (moving obstacles)."""
        b = self.est.bin_m
        sector = int(math.floor(((x[3] + math.pi) % (2 * math.pi)) / (2 * math.pi) * self.est.yaw_bins))
        key = (int(x[0] // b), int(x[1] // b), int(x[2] // b), sector)
        return key if t is None else (*key, int(t // self.est.time_bin_s))

    def _search(self, ctx: _Context, rng: np.random.Generator) -> _Found:
        opt, eo = self.options, self.est
        problem = ctx.problem
        tree = Tree(opt.metric)
        tree.add_root(problem.start_array)
        ctx.trees, ctx.iterations = (tree,), 0
        timed = bool(problem.scene.moving)
        counts: dict[tuple[int, ...], int] = {}
        bins: list[tuple[int, ...]] = []
        ctgs: list[float] = []
        h = opt.step_s
        best_ctg = math.inf

        def add_bin(x: np.ndarray, t: float) -> None:
            key = self._bin(x, t if timed else None)
            counts[key] = counts.get(key, 0) + 1
            bins.append(key)
            ctgs.append(
                float(ctx.guide.cost_to_go(x[:3]))
                if ctx.guide is not None
                else float(np.linalg.norm(x[:3] - problem.goal.center_array))
            )

        add_bin(problem.start_array, 0.0)
        iterations = 0
        while len(tree) < opt.max_nodes:
            self.check_stop(ctx.termination)
            iterations += 1
            ctx.iterations = iterations
            density = np.array([counts[k] for k in bins], dtype=float)
            c = _finite(np.asarray(ctgs))
            w = np.exp(-(c - c.min()) / eo.lambda_m) / density
            i = int(rng.choice(len(w), p=w / w.sum()))
            x = tree.states[i]
            t0 = tree.time[i] if timed else None
            if timed and rng.random() < opt.wait_bias:
                wait = self.wait_edge(problem, x, tree.time[i], rng)
                if wait is not None:
                    tree.add(wait.states[-1].copy(), i, wait)
                    add_bin(wait.states[-1], tree.time[-1])
                continue
            controls = self.random_controls(problem, rng, eo.k)
            if ctx.guide is not None:
                controls[0] = self.towards(problem, x, ctx.guide.lookahead(x[:3]))
            steps = int(rng.integers(opt.steps_min, opt.steps_max + 1))
            traj = rollout_constant(problem.vehicle, x, controls, h, steps)
            n_valid = self.valid_prefix(problem, traj, t0, h)
            # A random duration per control: cut each candidate at a random step of its valid prefix.
            cut = np.minimum(n_valid, rng.integers(opt.steps_min, steps + 1, size=eo.k))
            usable = np.flatnonzero(cut > 0)
            if usable.size == 0:
                continue
            hit = self.goal_hit(problem, traj, cut, controls, h, t0)
            if hit is not None:
                return _Found(join(path_edge(tree, i), hit[1]), len(tree) + 1, iterations)
            for cc in usable:
                end = traj[cut[cc], cc].copy()
                j = tree.add(end, i, Edge.constant(controls[cc], float(cut[cc]) * h, end))
                add_bin(end, tree.time[j])
                if ctgs[-1] < opt.goal_steer_radius_m and ctgs[-1] < best_ctg - 0.1:
                    best_ctg = ctgs[-1]
                    e = self.steer_to_goal(ctx, end, rng, tree.time[j])
                    if e is not None:
                        return _Found(join(path_edge(tree, j), e), len(tree), iterations)
        raise NoSolutionFound(f"no trajectory found with {len(tree)} nodes")
