"""Guide: a wavefront (Dijkstra) over the occupancy grid from the goal: cost-to-go, guide path, sampling bias.

The grid is :class:`core.geometry.grid.OccupancyGrid` with the body's bounding radius (plus the seed's clearance margin)
as the free test at each cell centre, so a free cell is one where the body's centre may be. The wavefront
runs once from every free cell inside the goal ball over the 26-connected graph and gives, for every cell, the
length [m] of the shortest grid path to the goal; :meth:`Guide.cost_to_go` reads it at any point (nearest free
cell, plus the distance to it). The guide path from the start descends that field and is pulled taut.

Those cells are conservative: a passage only a few centimetres wider than the body, off the cells' centres (a
slot), has no free cell in it, and the grid then separates start and goal. The guide then takes cells with
the lower bound's test instead, at its own resolution (``Guide.permissive``): blocked only when wholly inside an
obstacle grown by the body's inner radius, so no passage the body fits through is missed, at the price of gaps
that look open and are not (a bias can afford that; the search checks every extension).

Guides are cached per (scene, body radius, margin, goal ball, resolution): a scene served many times pays once.
Moving obstacles that end up parked (``after = hold``) are in the guide's grid at their final place (grown as
they are then): the drone will meet them there unless it passes before they arrive, and a guide straight
through a cart parked for good would lead the search into a wall. The others are not (the guide is a bias for
the time-aware search, not a check; the lower bound never sees moving obstacles).
:meth:`Guide.sample` draws positions near the guide path (uniform in arc length, Gaussian jitter) with the
path's direction as heading; planners mix these into their samples and rank nodes by cost-to-go.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np
from scipy.sparse.csgraph import dijkstra

from kinopt.core.geometry.grid import OccupancyGrid, path_length
from kinopt.core.memo import Memo
from kinopt.core.planners.options import GuideOptions
from kinopt.core.problem import PlanningProblem
from kinopt.core.vehicle import Array

log = logging.getLogger(__name__)


class Guide:
    """Cost-to-go field and guide path for one scene, body and goal ball (built by :func:`guide_for`);
    ``permissive``: on cells with the lower bound's test, the conservative ones separating start and goal."""

    def __init__(self, problem: PlanningProblem, options: GuideOptions) -> None:
        t0 = time.perf_counter()
        res = options.resolution_m
        self.options = options
        self.goal_center = problem.goal.center_array
        radius = problem.vehicle.body.bounding_radius + options.margin_m
        # OccupancyGrid frees a cell when clearance >= inflate - half_diag: choose inflate so that the test is
        # "clearance at the centre >= radius".
        conservative = OccupancyGrid.shared(
            problem.scene, radius + 0.5 * math.sqrt(3) * res, resolution_m=res
        )
        self.grid, self.cost, ids = conservative, *_wavefront(conservative, problem)
        self.permissive = not _reaches(conservative, self.cost, problem.start_array[:3])
        if self.permissive:
            # The conservative cells miss a passage narrower than a cell plus the body (a slot a few cm wider
            # than the body, off the cells' centres): cells blocked only when wholly inside an obstacle grown by
            # the inner radius (the lower bound's test, at the guide's resolution: no dearer) cannot miss one.
            self.grid = OccupancyGrid.shared(
                problem.scene, problem.vehicle.body.inner_radius, resolution_m=res
            )
            self.cost, ids = _wavefront(self.grid, problem)
        g = self.grid
        free = g.free.reshape(-1)
        self._ids = ids
        self._free_idx = np.flatnonzero(free & np.isfinite(self.cost.reshape(-1)))
        self._next = self._next_hops()
        self.path = self._descend(problem.start_array[:3], problem.goal.center_array)
        self.path_length_m = path_length(self.path)
        seg = np.diff(self.path, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.build_time_s = time.perf_counter() - t0
        log.debug("guide: %s cells, path %.2f m, %.3f s", g.shape, self.path_length_m, self.build_time_s)

    @property
    def reachable(self) -> bool:
        return bool(self._free_idx.size)

    def cost_to_go(self, points: Array) -> Array:
        """Grid distance to the goal [m] from points (..., 3): nearest cell's cost plus the distance to it
        (inf where that cell is blocked or cut off from the goal)."""
        p = np.asarray(points, dtype=float)
        g = self.grid
        ijk = np.rint((p - g.origin) / g.resolution).astype(int)
        ijk = np.clip(ijk, 0, np.array(g.shape) - 1)
        c = self.cost[ijk[..., 0], ijk[..., 1], ijk[..., 2]]
        centre = g.origin + ijk * g.resolution
        return c + np.linalg.norm(p - centre, axis=-1)

    def _next_hops(self) -> np.ndarray:
        """(cells,) flat index of each cell's lowest-cost neighbour (itself at the goal or where cut off)."""
        g = self.grid
        cost = self.cost
        best = cost.copy()
        nxt = np.arange(cost.size).reshape(g.shape)
        pad = np.pad(cost, 1, constant_values=np.inf)
        ids = np.pad(nxt, 1, constant_values=-1)
        nx, ny, nz = g.shape
        for a in (-1, 0, 1):
            for b in (-1, 0, 1):
                for c in (-1, 0, 1):
                    if (a, b, c) == (0, 0, 0):
                        continue
                    sl = (slice(1 + a, 1 + a + nx), slice(1 + b, 1 + b + ny), slice(1 + c, 1 + c + nz))
                    cand = pad[sl]
                    better = cand < best
                    best = np.where(better, cand, best)
                    nxt = np.where(better, ids[sl], nxt)
        return nxt.reshape(-1)

    def lookahead(self, points: Array, cells: int = 6) -> Array:
        """Points (..., 3) -> (..., 3): ``cells`` steps down the cost field from each point's cell (the goal
        centre once the goal ball is reached): where a guided extension heads."""
        g = self.grid
        p = np.asarray(points, dtype=float)
        ijk = np.clip(np.rint((p - g.origin) / g.resolution).astype(int), 0, np.array(g.shape) - 1)
        flat = np.ravel_multi_index(tuple(np.moveaxis(ijk, -1, 0)), g.shape)
        for _ in range(cells):
            flat = self._next[flat]
        out = g.centers.reshape(-1, 3)[flat]
        at_goal = self.cost.reshape(-1)[flat] <= 0.0
        return np.where(at_goal[..., None], self.goal_center, out)

    def _descend(self, start: Array, goal: Array) -> Array:
        """Guide path start -> goal centre: steepest descent of the cost over the 26 neighbours, pulled taut."""
        g = self.grid
        if not self.reachable:
            return np.stack([start, goal])
        i = g.index_of(start)
        if not np.isfinite(self.cost[i]):
            flat = self.grid.centers.reshape(-1, 3)[self._free_idx]
            k = int(np.argmin(np.linalg.norm(flat - start, axis=1)))
            i = tuple(int(v) for v in np.unravel_index(self._free_idx[k], g.shape))  # type: ignore[assignment]
        pts = [start, g.centers[i]]
        offs = np.array(
            [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)]
        )
        steps = np.linalg.norm(offs, axis=1) * g.resolution
        cur = np.array(i)
        for _ in range(int(np.prod(g.shape))):
            if self.cost[tuple(cur)] <= 0.0:
                break
            nb = cur + offs
            ok = np.all((nb >= 0) & (nb < np.array(g.shape)), axis=1)
            nb, st = nb[ok], steps[ok]
            c = self.cost[nb[:, 0], nb[:, 1], nb[:, 2]]
            j = int(np.argmin(c + 1e-9 * st))
            if not c[j] < self.cost[tuple(cur)]:
                break
            cur = nb[j]
            pts.append(g.centers[tuple(cur)])
        pts.append(goal)
        path = np.asarray(pts)
        return g._pull_taut(path)

    def sample(self, rng: np.random.Generator, speed: float) -> Array:
        """A state (6,) near the guide path: position jittered about a point uniform in arc length, heading
        along the path there, level, at ``speed``."""
        s = rng.uniform(0.0, self._cum[-1]) if self._cum[-1] > 0 else 0.0
        k = int(np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._seg_len) - 1))
        seg = self.path[k + 1] - self.path[k]
        frac = (s - self._cum[k]) / max(self._seg_len[k], 1e-12)
        p = self.path[k] + frac * seg + rng.normal(scale=self.options.jitter_m, size=3)
        psi = math.atan2(seg[1], seg[0])
        theta = math.atan2(seg[2], max(math.hypot(seg[0], seg[1]), 1e-9))
        return np.array([*p, psi, theta, speed])


def _wavefront(grid: OccupancyGrid, problem: PlanningProblem) -> tuple[Array, np.ndarray]:
    """The grid's cost-to-go field (its shape) [m]: Dijkstra from every free cell in the goal ball (or the free
    cell nearest its centre), and the cell ids."""
    graph, ids = grid._graph()
    centers = grid.centers.reshape(-1, 3)
    free = grid.free.reshape(-1)
    goal = problem.goal
    in_goal = free & (np.linalg.norm(centers - goal.center_array, axis=1) <= goal.radius)
    sources = np.flatnonzero(in_goal)
    if sources.size == 0:  # ball smaller than a cell: the free cell nearest the centre
        d = np.where(free, np.linalg.norm(centers - goal.center_array, axis=1), np.inf)
        sources = np.array([int(np.argmin(d))]) if np.isfinite(d).any() else np.array([], dtype=int)
    if sources.size:
        cost = dijkstra(graph, directed=False, indices=sources, min_only=True)
    else:
        cost = np.full(free.size, np.inf)
    return np.asarray(cost).reshape(grid.shape), ids


def _reaches(grid: OccupancyGrid, cost: Array, start: Array) -> bool:
    """Whether the start's cell or one of its 26 neighbours is connected to the goal on ``grid``."""
    i = np.array(grid.index_of(start))
    lo, hi = np.maximum(i - 1, 0), np.minimum(i + 2, np.array(grid.shape))
    return bool(np.isfinite(cost[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]).any())


_CACHE_SIZE = 16
_CACHE: Memo[tuple[object, ...], Guide] = Memo(_CACHE_SIZE)


def _with_parked(problem: PlanningProblem) -> PlanningProblem:
    """The problem in its settled scene (``Scene.settled``: parked moving obstacles as static ones at their
    final place, and no moving ones)."""
    if not problem.scene.moving:
        return problem
    return dataclasses.replace(problem, scene=problem.scene.settled())


def _key(problem: PlanningProblem, options: GuideOptions) -> tuple[object, ...]:
    g = problem.goal
    return (problem.scene, problem.vehicle.body, g.center, g.radius, tuple(problem.start[:3]), options)


# A guide costs about its cells times (a base + a part per obstacle): 33-104 ms for 22 500 cells and 0-20
# obstacles on the 2-core development machine; these are on the long side of that. It cannot be stopped once
# started, so a search with less time left goes without (``guide_affordable``).
GUIDE_S_PER_CELL = 3e-6
GUIDE_S_PER_CELL_OBSTACLE = 3e-7


def guide_cost_s(problem: PlanningProblem, options: GuideOptions | None = None) -> float:
    """Estimated wall time [s] to build ``problem``'s guide, at worst: its conservative grid and wavefront, and the
    permissive ones where those separate start and goal (as many cells again); 0 when it is cached."""
    options = options or GuideOptions()
    problem = _with_parked(problem)
    if _key(problem, options) in _CACHE:
        return 0.0
    size = problem.scene.room.hi_array - problem.scene.room.lo_array
    cells = float(np.prod(np.maximum(np.floor(size / options.resolution_m), 1.0)))
    return 2.0 * cells * (GUIDE_S_PER_CELL + GUIDE_S_PER_CELL_OBSTACLE * len(problem.scene.obstacles))


def guide_for(problem: PlanningProblem, options: GuideOptions | None = None) -> Guide:
    """The cached guide of ``problem``'s scene, body, goal ball and start (built on first use)."""
    options = options or GuideOptions()
    problem = _with_parked(problem)
    return _CACHE.get_or_build(_key(problem, options), lambda: Guide(problem, options))


def clear_cache() -> None:
    """Forget every cached guide (benchmarks charge the build to each run this way)."""
    _CACHE.clear()
