"""OccupancyGrid: the room on a voxel grid, shortest paths for the inflated body, and the time lower bound.

Occupancy is conservative: a voxel is blocked only if the whole voxel lies inside the body-inflated obstacles
(clearance at its centre below ``R - half_diagonal``). The grid path (Dijkstra, 26-connected) is then pulled
taut by shortcutting against the same conservative test sampled along each segment, which removes the grid's
metric bias. Its length is an estimate from below of the shortest path the body's centre can fly; dividing by
the speed bound and adding the time lost accelerating (and braking) gives :func:`min_time_1d`'s bound.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from itertools import product
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from kinopt.core.errors import InvalidSceneError, ResourceLimitError
from kinopt.core.geometry.clearance import BatchedClearance
from kinopt.core.geometry.homotopy import betti_numbers, homotopic, resample_by_arc_length
from kinopt.core.geometry.lattice import HARD_CELL_LIMIT, LOWER_BOUND_CELLS, auto_resolution, lattice_shape
from kinopt.core.geometry.scene import Scene
from kinopt.core.memo import Memo
from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.vehicle import Array, IndexArray

_OFFSETS = np.array([o for o in product((-1, 0, 1), repeat=3) if o > (0, 0, 0)])  # 13 of the 26 neighbours
_SEGMENT_POINTS = 1 << 18  # most points one free test samples at once (6 MB per coordinate)
_COARSE = 8  # every 8th sample of a free test first (segment_free)
_DIRECT_POINTS = 4096  # a free test of at most this many samples evaluates them all at once
_LIPSCHITZ_SLACK_M = 1e-9  # what a proof by the clearance's Lipschitz bound leaves for round-off [m]
# Grids of the static scenes planned in lately (OccupancyGrid.shared): a known lab is planned in many times.
SHARED_GRIDS = 8
_SHARED: Memo[tuple[Any, ...], OccupancyGrid] = Memo(SHARED_GRIDS)
PATHS_PER_GRID = 64  # shortest paths kept per grid (a few KB each)
# The other classes' paths (OccupancyGrid.other_class_paths): cuts across the shortest grid path every
# CUT_SPACING_M of it, at most MAX_CUTS of them (2 - 4 ms each at 60 000 cells), and at most OTHER_CLASS_SEARCHES
# shortest-path searches (30 - 40 ms each) per call.
CUT_SPACING_M = 0.5
MAX_CUTS = 24
OTHER_CLASS_SEARCHES = 6
# The 26-connected grid metric's largest stretch of a Euclidean length: (a - b) + sqrt(2) (b - c) + sqrt(3) c
# over |(a, b, c)| for a >= b >= c >= 0, at most 1.1281 (a grid path is at most this much longer than the
# straight path it follows).
GRID_STRETCH = 1.1281
_SEARCH_S_PER_CELL = 1e-6  # a shortest-path search's time per cell before one is measured [s] (0.6 us here)


def _checked_shape(size: list[float], resolution_m: float) -> tuple[int, int, int]:
    """The lattice shape, or a typed error naming the room: a non-finite room or step (a room of 1e308 m
    overflows to infinity and NaN, which crashed NumPy's grid code), or more cells than ``HARD_CELL_LIMIT`` (the
    resource model, ``planning.resources``, refuses such requests before planning; this is the last guard for
    callers that bypass it)."""
    try:
        shape = lattice_shape(size, resolution_m)
    except ValueError as exc:
        raise InvalidSceneError(f"cannot lay a grid over the room: {exc}", field="scene.room") from None
    cells = math.prod(shape)
    if cells > HARD_CELL_LIMIT:
        raise ResourceLimitError(
            f"a {resolution_m:.3g} m grid over the room has {cells:.3g} cells, more than {HARD_CELL_LIMIT}",
            field="scene.room",
        )
    return shape


def min_time_1d(length_m: float, v0: float, v_final_max: float | None, v_max: float, a_max: float) -> float:
    """Least time [s] to cover ``length_m`` along a path with |speed| <= v_max, |dspeed/dt| <= a_max, starting
    at speed |v0| (best case: already heading along the path) and ending at speed <= v_final_max (None: free).
    Exact for a straight line flown at full acceleration."""
    L, a = max(length_m, 0.0), a_max
    v0 = min(abs(v0), v_max)

    def free_final(L: float) -> float:
        vp = min(v_max, math.sqrt(v0 * v0 + 2 * a * L))
        return (vp - v0) / a + (L - (vp * vp - v0 * v0) / (2 * a)) / v_max

    if v_final_max is None or v_final_max >= v_max or math.sqrt(v0 * v0 + 2 * a * L) <= v_final_max:
        return free_final(L)
    vf = v_final_max
    if v0 > vf and (v0 * v0 - vf * vf) / (2 * a) > L:
        return (v0 - vf) / a  # cannot brake within L: at least the braking time
    vp = math.sqrt((2 * a * L + v0 * v0 + vf * vf) / 2)
    if vp >= v_max:
        cruise = L - (2 * v_max * v_max - v0 * v0 - vf * vf) / (2 * a)
        return (v_max - v0) / a + (v_max - vf) / a + cruise / v_max
    return (vp - v0) / a + (vp - vf) / a


@dataclass(frozen=True)
class ClassCut:
    """A cut across a grid path (:meth:`OccupancyGrid.other_class_paths`): ``cells`` (k,) the flat ids of its
    free cells, ``point`` (3,) [m] and unit ``normal`` (3,) the plane of its slab."""

    cells: IndexArray
    point: Array
    normal: Array


@dataclass(frozen=True)
class OtherClass:
    """A path (k, 3) [m] in another homotopy class than the shortest (:meth:`OccupancyGrid.other_class_paths`):
    shortcut in its class; ``grid_length_m`` the length of the grid path it came from [m] (at most
    :data:`GRID_STRETCH` times the class's shortest length, up to the cells); ``cut`` the cut it avoids, which the
    shortest path crosses once."""

    path: Array
    grid_length_m: float
    cut: ClassCut


@dataclass(frozen=True)
class LowerBound:
    """time_s: lower bound on the flight time [s]; path_length_m: taut free path length used [m];
    path: (k, 3) its vertices [m]; resolution_m: grid step."""

    time_s: float
    path_length_m: float
    path: Array
    resolution_m: float
    connected: bool = True  # False: the grid separates start and goal (path is then the straight segment)


class OccupancyGrid:
    """Voxel grid over the room with free/blocked cells for a body of radius ``inflate_m``.

    Cell (i, j, k) has centre ``origin + (i, j, k) * resolution``; ``free``: (nx, ny, nz) bool.
    """

    def __init__(
        self,
        scene: Scene,
        inflate_m: float,
        resolution_m: float | None = None,
        max_cells: int = LOWER_BOUND_CELLS,
    ):
        size = scene.room.size
        if resolution_m is None:
            resolution_m = auto_resolution(size.tolist(), max_cells)
        self.scene = scene
        self.inflate_m = inflate_m
        self.resolution = resolution_m
        self.shape = _checked_shape(size.tolist(), resolution_m)
        # Centre the lattice in the room.
        self.origin = scene.room.lo_array + 0.5 * (size - (np.array(self.shape) - 1) * resolution_m)
        self.half_diag = 0.5 * math.sqrt(3) * resolution_m
        axes = [self.origin[d] + resolution_m * np.arange(self.shape[d]) for d in range(3)]
        centers = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        self.centers = centers
        # One broadcast over each obstacle type; meshes and clouds capped at the threshold, and skipped where a
        # distance field of them already proves it.
        self._clearance = BatchedClearance(scene)
        self.free = self._clearance(centers, self.threshold) >= self.threshold
        self._paths: Memo[tuple[bytes, bytes], tuple[Array | None]] = Memo(PATHS_PER_GRID)
        self._other_paths: Memo[tuple[bytes, bytes, int], tuple[OtherClass, ...]] = Memo(PATHS_PER_GRID)
        # The shortest grid paths' cells and lengths by (start cell, goal cell) (a few KB each).
        self._chains: Memo[tuple[int, int], tuple[list[int], float]] = Memo(PATHS_PER_GRID)

    @classmethod
    def shared(
        cls,
        scene: Scene,
        inflate_m: float,
        resolution_m: float | None = None,
        max_cells: int = LOWER_BOUND_CELLS,
    ) -> OccupancyGrid:
        """The grid of ``scene``'s static part (room and obstacles: a grid never sees moving obstacles or the rope
        plane), built once per process and reused by every request in the same lab, whatever its start, goal or
        moving obstacles; the :data:`SHARED_GRIDS` used last are kept. Treat it as read-only."""
        key = (scene.room, scene.obstacles, float(inflate_m), resolution_m, max_cells)
        return _SHARED.get_or_build(key, lambda: cls(scene, inflate_m, resolution_m, max_cells))

    @property
    def threshold(self) -> float:
        """Clearance below which a point is blocked for the conservative test [m]."""
        return self.inflate_m - self.half_diag

    def _nearest(self, points: Array) -> IndexArray:
        """Index (..., 3) of the cell nearest each point (..., 3) [m], unclipped."""
        return np.rint((np.asarray(points, dtype=float) - self.origin) / self.resolution).astype(np.intp)

    def index_of(self, p: Array) -> tuple[int, int, int]:
        ijk = np.clip(self._nearest(p), 0, np.array(self.shape) - 1)
        return int(ijk[0]), int(ijk[1]), int(ijk[2])

    def betti_numbers(self, point: Array) -> tuple[int, int]:
        """(loops, cavities) of the free cells' component around ``point`` [m] (``core.geometry.homotopy``;
        (-1, -1) in a blocked cell), kept per component for the grid's life."""
        cell = self.index_of(point)
        if not self.free[cell]:
            return -1, -1
        labels: Array | None = self.__dict__.get("_labels")
        if labels is None:  # 26-connected: closed cubes sharing a corner touch
            labels, _ = ndimage.label(self.free, structure=np.ones((3, 3, 3), dtype=bool))
            self._labels = labels
        cache: dict[int, tuple[int, int]] = self.__dict__.setdefault("_betti", {})
        label = int(labels[cell])
        if label not in cache:
            cache[label] = betti_numbers(labels == label)
        return cache[label]

    def free_at(self, points: Array) -> Array:
        """Whether the cell nearest each point (n, 3) [m] is free: (n,) bool (False outside the room). A lookup,
        no distance: as permissive as the cells (see the module docstring)."""
        p = np.asarray(points, dtype=float)
        ijk = self._nearest(p)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.shape)), axis=-1)
        inside &= np.all((p >= self.scene.room.lo_array) & (p <= self.scene.room.hi_array), axis=-1)
        ijk = np.clip(ijk, 0, np.array(self.shape) - 1)
        out: Array = self.free[ijk[..., 0], ijk[..., 1], ijk[..., 2]] & inside
        return out

    def segment_free(self, a: Array, b: Array) -> Array:
        """Conservative free test of segments a -> b. a, b: (m, 3) -> (m,) bool: every sample at most a quarter
        cell apart along the segment keeps the grid's threshold.

        The answer is that of evaluating every sample, for less: the clearance is 1-Lipschitz (a signed
        distance, or a lower bound of one), so every :data:`_COARSE`-th sample decides first. One below the
        threshold rejects its segment; between two that keep it, with excesses ``c1`` and ``c2``, every sample
        is proven when the two reach across the gap (``c1 + c2 >= gap``), and only the gaps they do not span
        are sampled finely (on a long segment in open space, none)."""
        a, b = np.atleast_2d(a), np.atleast_2d(b)
        lengths = np.linalg.norm(b - a, axis=1)
        length = lengths.max(initial=0.0)
        n = max(2, int(math.ceil(length / (0.25 * self.resolution))) + 1)
        s = np.linspace(0.0, 1.0, n)
        thr = self.threshold
        # A small test: every sample at once costs less than the proof's steps.
        if len(a) * n <= _DIRECT_POINTS:
            pts = a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]
            direct: Array = np.all(self._clearance(pts, thr) >= thr, axis=1)
            return direct
        coarse = np.unique(np.concatenate([np.arange(0, n, _COARSE), [n - 1]]))
        gaps = np.diff(coarse)  # samples from one coarse sample to the next
        inner = np.arange(1, _COARSE)  # a gap's interior samples, as offsets from its left end
        # In chunks of segments: m long segments at a fine step would otherwise sample m * n points at once
        # (gigabytes in a long room), while the answer needs only one row at a time.
        rows = max(1, _SEGMENT_POINTS // len(coarse))
        out = np.empty(len(a), dtype=bool)
        for i in range(0, len(a), rows):
            aa, bb = a[i : i + rows], b[i : i + rows]
            d = bb - aa
            c = self._clearance(aa[:, None, :] + s[coarse][None, :, None] * d[:, None, :], thr)
            ok = np.all(c >= thr, axis=1)
            if len(gaps):
                step = lengths[i : i + rows, None] / (n - 1)  # [m] between samples
                excess = c - thr - _LIPSCHITZ_SLACK_M
                spanned = excess[:, :-1] + excess[:, 1:] >= gaps * step
                r, j = np.nonzero(~spanned & ok[:, None])
                if len(r):
                    k = coarse[j][:, None] + inner  # (gaps, _COARSE - 1) sample indices
                    keep = inner < gaps[j][:, None]
                    rr, kk = np.broadcast_to(r[:, None], k.shape)[keep], k[keep]
                    for lo in range(0, len(rr), _SEGMENT_POINTS):
                        r1, k1 = rr[lo : lo + _SEGMENT_POINTS], kk[lo : lo + _SEGMENT_POINTS]
                        ok[r1[self._clearance(aa[r1] + s[k1, None] * d[r1], thr) < thr]] = False
            out[i : i + rows] = ok
        return out

    def _graph(self) -> tuple[coo_matrix, np.ndarray]:
        """The free cells' neighbour graph (built once per grid) and the cell ids."""
        cached: tuple[coo_matrix, np.ndarray] | None = getattr(self, "_graph_cache", None)
        if cached is None:
            cached = self._build_graph()
            self._graph_cache = cached
        return cached

    def _build_graph(self) -> tuple[coo_matrix, np.ndarray]:
        flat_free = self.free.reshape(-1)
        ids = np.arange(flat_free.size).reshape(self.shape)
        rows, cols, w = [], [], []
        nx, ny, nz = self.shape
        for off in _OFFSETS:
            src = [slice(max(0, -o), n - max(0, o)) for o, n in zip(off, self.shape, strict=True)]
            dst = [slice(max(0, o), n - max(0, -o)) for o, n in zip(off, self.shape, strict=True)]
            both = self.free[tuple(src)] & self.free[tuple(dst)]
            rows.append(ids[tuple(src)][both])
            cols.append(ids[tuple(dst)][both])
            w.append(np.full(int(both.sum()), self.resolution * float(np.linalg.norm(off))))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        g = coo_matrix((ww, (r, c)), shape=(flat_free.size, flat_free.size))
        return g, ids

    def shortest_path(self, start: Array, goal: Array) -> Array | None:
        """Taut free path (k, 3) from start to goal position, or None when the grid disconnects them. Kept per
        (start, goal) for the grid's life (the :data:`PATHS_PER_GRID` asked last): in a known lab the same
        request comes again, and the path's smoothing costs 0.1 - 0.4 s of exact segment checks."""
        start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
        key = (start.tobytes(), goal.tobytes())
        (path,) = self._paths.get_or_build(key, lambda: (self._shortest_path(start, goal),))
        return None if path is None else path.copy()

    def _shortest_path(self, start: Array, goal: Array) -> Array | None:
        if bool(self.segment_free(start[None], goal[None])[0]):
            return np.stack([start, goal])
        g, ids = self._graph()
        s_id, g_id = ids[self.index_of(start)], ids[self.index_of(goal)]
        flat_free = self.free.reshape(-1)
        if not (flat_free[s_id] and flat_free[g_id]):
            return None
        found = self._chain(g, int(s_id), int(g_id))
        if found is None:
            return None
        self._chains.get_or_build((int(s_id), int(g_id)), lambda: found)  # for other_class_paths
        flat_centers = self.centers.reshape(-1, 3)
        return self._taut(np.vstack([start, flat_centers[found[0]], goal]))

    def _taut(self, pts: Array) -> Array:
        """The grid path ``pts`` (k, 3) [m] shortcut and relaxed against the conservative segment test."""
        pts = self._pull_taut(pts)
        for _ in range(4):
            pts = self._pull_taut(self._relax(self._subdivide(pts, 2.0 * self.resolution)))
        return pts

    def other_class_paths(
        self, start: Array, goal: Array, count: int, termination: Termination | None = None
    ) -> tuple[OtherClass, ...]:
        """Up to ``count`` paths from start to goal, each in a homotopy class of the free cells other than the
        shortest grid path's and than each other's, in the order found; () when there is none within reach or
        ``termination`` stopped the search (checked between its steps, each at most one shortest-path search).
        A complete answer is kept per (start, goal, count) like :meth:`shortest_path`.

        A cut across the shortest grid path, at one of its cells: the free cells of a plane slab normal to the
        path that are connected to that cell within the slab (the passage's cross-section, up to the obstacles
        and walls around it). The slab is the standard digital plane (|(c - p) . n| <= (|n_x| + |n_y| + |n_z|)
        * resolution / 2: the cells whose cubes the plane meets), which no 26-connected path crosses without a
        cell of it. The shortest grid path that avoids the cut is in another class: the loop it closes with the
        shortest path, which crosses the cut once (one run of its cells, entered from one side of the plane and
        left on the other), crosses a disc with its rim on obstacles once, and a loop that contracts crosses such
        a disc an even number of times. Cuts every :data:`CUT_SPACING_M` along the path (at most
        :data:`MAX_CUTS`, none at its ends), a cut whose rim touches no obstacle cell (it spans the room between
        walls and separates start and goal) skipped, are tried smallest first for their thickness, at most
        :data:`OTHER_CLASS_SEARCHES` searches. A path found is kept unless the coupling test (``core.geometry.
        homotopy``, on the union of the free cells' cubes, in which grid paths lie) finds it homotopic to one kept
        before. It is then shortcut only across stretches its vertices' fans of free segments sweep, so as not to
        jump past an obstacle into another class; its vertices lie in free cells, and a step of it can still pass
        diagonally between two blocked cells, as a grid path does (a warm start, not a proof of clearance)."""
        start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
        key = (start.tobytes(), goal.tobytes(), int(count))
        kept = self._other_paths.get(key)
        if kept is None:
            found = self._other_class_paths(start, goal, int(count), termination)
            if found is None:
                return ()  # stopped: not kept
            kept = self._other_paths.get_or_build(key, lambda: found)
        return tuple(dataclasses.replace(o, path=o.path.copy()) for o in kept)

    def _chain(self, graph: coo_matrix, s_id: int, g_id: int) -> tuple[list[int], float] | None:
        """The shortest grid path's cells (flat ids, start to goal) in ``graph`` and its length [m]; None when
        the graph disconnects them."""
        dist, pred = dijkstra(graph, directed=False, indices=s_id, return_predecessors=True)
        if not np.isfinite(dist[g_id]):
            return None
        chain = [g_id]
        while chain[-1] != s_id:
            chain.append(int(pred[chain[-1]]))
        return chain[::-1], float(dist[g_id])

    def _other_class_paths(
        self, start: Array, goal: Array, count: int, termination: Termination | None
    ) -> tuple[OtherClass, ...] | None:
        took: list[float] = []  # each shortest-path search's time [s]

        def stopped() -> bool:  # before a step that cannot be stopped: when it would not end in time
            step = max(took) if took else _SEARCH_S_PER_CELL * self.free.size
            return termination is not None and (termination.should_stop() or termination.remaining() < step)

        def search(graph: coo_matrix) -> tuple[list[int], float] | None:
            t0 = time.perf_counter()
            found = self._chain(graph, s_id, g_id)
            took.append(time.perf_counter() - t0)
            return found

        g, ids = self._graph()
        s_id, g_id = int(ids[self.index_of(start)]), int(ids[self.index_of(goal)])
        flat_free = self.free.reshape(-1)
        if count < 1 or s_id == g_id or not (flat_free[s_id] and flat_free[g_id]):
            return ()
        shortest = self._chains.get((s_id, g_id))  # the bound's own search, when it ran one
        if shortest is None:
            if stopped():
                return None
            shortest = search(g)
            if shortest is None:
                return ()
        chain = np.asarray(shortest[0], dtype=np.intp)
        centers = self.centers.reshape(-1, 3)
        stride = max(1, round(CUT_SPACING_M / self.resolution))
        at = np.arange(stride, len(chain) - stride, stride)
        if len(at) > MAX_CUTS:
            at = np.unique(np.linspace(stride, len(chain) - 1 - stride, MAX_CUTS).round().astype(np.intp))
        # The cells an obstacle blocks (not only the room's walls): a cut whose rim touches none spans the room.
        room = self.scene.room
        wall = np.minimum(self.centers - room.lo_array, room.hi_array - self.centers).min(axis=-1)
        blocked = ~self.free & (wall >= self.threshold)
        cuts: list[tuple[float, np.ndarray, Array, Array]] = []  # (thickness-normalised size, mask, point, n)
        w = max(1, stride // 2)
        for k in at.tolist():
            if stopped():
                return None
            point = centers[chain[k]]
            n = centers[chain[min(k + w, len(chain) - 1)]] - centers[chain[max(k - w, 0)]]
            n = n / max(float(np.linalg.norm(n)), 1e-12)
            mask = self._cut(point, n)
            if mask is None or mask[s_id] or mask[g_id]:
                continue
            hits = np.flatnonzero(mask[chain])
            if (
                len(hits) == 0
                or hits[-1] - hits[0] + 1 != len(hits)
                or hits[0] == 0
                or hits[-1] == len(chain) - 1
            ):
                continue  # the path must cross the cut in one run, with cells before and after it
            before = float((centers[chain[hits[0] - 1]] - point) @ n)
            after = float((centers[chain[hits[-1] + 1]] - point) @ n)
            if not before < 0.0 < after:
                continue  # entered and left on one side: no crossing
            cuts.append((float(mask.sum()) / float(np.abs(n).sum()), mask, point, n))
        cuts.sort(key=lambda c: c[0])
        kept: list[tuple[Array, OtherClass]] = []
        searches = 0
        for _, out, point, n in cuts:
            if searches == OTHER_CLASS_SEARCHES:
                break
            if stopped():
                return None
            grown = ndimage.binary_dilation(out.reshape(self.shape), structure=np.ones((3, 3, 3), dtype=bool))
            if not (grown & blocked).any():
                continue  # from wall to wall: it separates start and goal
            searches += 1
            keep = ~out[g.row] & ~out[g.col]
            sub = coo_matrix((g.data[keep], (g.row[keep], g.col[keep])), shape=g.shape)
            found = search(sub)
            if found is None:
                continue
            path = np.vstack([start, centers[found[0]], goal])
            if any(homotopic(path, other, self._free_cubes, self.resolution) for other, _ in kept):
                continue
            cut = ClassCut(np.flatnonzero(out), point, n)
            kept.append((path, OtherClass(self._pull_taut(path, in_class=True), found[1], cut)))
            if len(kept) == count:
                break
        return tuple(o for _, o in kept)

    def crossings(self, cut: ClassCut, path: Array) -> int:
        """How many times ``path`` (k, 3) [m], through free space, crosses ``cut``: where it passes from one side
        of the cut's plane to the other in a cell of the cut (the cell whose cube holds the crossing point; the
        cut's slab holds every cell whose cube the plane meets). Sampled every quarter cell."""
        points, _ = resample_by_arc_length(path, 0.25 * self.resolution, 1 << 20)
        side = (points - cut.point) @ cut.normal
        i = np.flatnonzero(np.sign(side[:-1]) * np.sign(side[1:]) < 0)
        if len(i) == 0:
            return 0
        f = side[i] / (side[i] - side[i + 1])
        x = points[i] + f[:, None] * (points[i + 1] - points[i])
        ijk = np.clip(self._nearest(x), 0, np.array(self.shape) - 1)
        cells = np.ravel_multi_index(tuple(ijk.T), self.shape)
        return int(np.isin(cells, cut.cells).sum())

    def _cut(self, point: Array, normal: Array) -> np.ndarray | None:
        """The flat (cells,) bool mask of the cut at ``point`` [m] across the unit ``normal`` (3,): the free cells
        of the slab |(c - point) . n| <= (|n_x| + |n_y| + |n_z|) * resolution / 2 connected within it to the cell
        at ``point``; None when that cell is blocked."""
        n = np.asarray(normal, dtype=float)
        half = 0.5 * self.resolution * float(np.abs(n).sum()) * (1.0 + 1e-9)
        slab = self.free & (np.abs((self.centers - point) @ n) <= half)
        cell = self.index_of(point)
        if not slab[cell]:
            return None
        labels, _ = ndimage.label(slab, structure=np.ones((3, 3, 3), dtype=bool))
        out: np.ndarray = (labels == labels[cell]).reshape(-1)
        return out

    def _free_cubes(self, points: Array) -> Array:
        """Whether each point (n, 3) [m] lies within a quarter cell of a free cell's cube: (n,) bool (False
        outside the room). The cubes' union holds every grid path, diagonal steps past blocked corners included."""
        x = (np.asarray(points, dtype=float) - self.origin) / self.resolution
        hi = np.array(self.shape) - 1
        out = np.zeros(len(x), dtype=bool)
        for corner in product((-0.25, 0.25), repeat=3):
            ijk = np.rint(x + np.asarray(corner)).astype(np.intp)
            inside = np.all((ijk >= 0) & (ijk <= hi), axis=1)
            ijk = np.clip(ijk, 0, hi)
            out |= inside & self.free[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        return out

    @staticmethod
    def _subdivide(pts: Array, max_len: float) -> Array:
        out = [pts[0]]
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            n = max(1, math.ceil(float(np.linalg.norm(b - a)) / max_len))
            out.extend(a + (b - a) * (i / n) for i in range(1, n + 1))
        return np.asarray(out)

    def _relax(self, pts: Array, sweeps: int = 40) -> Array:
        """Elastic-band relaxation: move interior vertices towards their neighbours' midpoint (red-black
        sweeps) while both adjacent segments stay free. Only shortens; the ends stay fixed."""
        pts = pts.copy()
        for _ in range(sweeps):
            before = path_length(pts)
            for parity in (1, 2):
                idx = np.arange(parity, len(pts) - 1, 2)
                if idx.size == 0:
                    continue
                target = 0.5 * (pts[idx - 1] + pts[idx + 1])
                cur = pts[idx].copy()
                done = np.zeros(idx.size, dtype=bool)
                for frac in (1.0, 0.5, 0.25, 0.125):
                    cand = cur + frac * (target - cur)
                    ok = ~done & self.segment_free(pts[idx - 1], cand) & self.segment_free(cand, pts[idx + 1])
                    pts[idx[ok]] = cand[ok]
                    done |= ok
            if before - path_length(pts) < 1e-5:
                break
        return pts

    def _pull_taut(self, pts: Array, in_class: bool = False) -> Array:
        """Greedy shortcutting: from each vertex jump to the farthest later vertex in sight; ``in_class``: to the
        last of the run of later vertices all in sight, so that the fan of free segments from the vertex sweeps
        the stretch it cuts off (a jump to a farther vertex seen past an obstacle could change the class)."""
        out = [pts[0]]
        i, n = 0, len(pts)
        while i < n - 1:
            later = pts[i + 1 :]
            ok = self.segment_free(np.repeat(pts[i][None], len(later), axis=0), later)
            if in_class:
                ok = np.logical_and.accumulate(ok)
            # The next grid vertex is always reachable on the grid; fall back to it.
            j = i + 1 + (int(np.flatnonzero(ok)[-1]) if ok.any() else 0)
            out.append(pts[j])
            i = j
        return np.asarray(out)


def clear_shared_grids() -> None:
    """Forget every shared grid (benchmarks charge the grids' builds to each run this way)."""
    _SHARED.clear()


def path_length(path: Array) -> float:
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def lower_bound(problem: PlanningProblem, grid: OccupancyGrid | None = None) -> LowerBound:
    """Lower bound on the minimum flight time of ``problem`` (see the module docstring)."""
    vehicle, goal = problem.vehicle, problem.goal
    if grid is None:
        # The inner radius, not the bounding one: an elongated body fits where its bounding sphere does not.
        grid = OccupancyGrid.shared(problem.scene, vehicle.body.inner_radius)
    start = problem.start_array
    straight = max(0.0, float(np.linalg.norm(goal.center_array - start[:3])) - goal.radius)
    path = grid.shortest_path(start[:3], goal.center_array)
    connected = path is not None
    if path is None:
        length, path = straight, np.stack([start[:3], goal.center_array])
    elif float(problem.scene.clearance(goal.center_array)) >= goal.radius + grid.inflate_m:
        # Subtracting the radius is valid because every segment inside the ball is free for the body.
        length = max(straight, path_length(path) - goal.radius)
    else:
        # The ball reaches into an obstacle: a path may enter it from any side; only the straight line is sure.
        length = straight
    b = vehicle.bounds
    t = min_time_1d(length, float(start[5]), goal.speed_max, b.speed_max, b.accel_max)
    return LowerBound(
        time_s=t, path_length_m=length, path=path, resolution_m=grid.resolution, connected=connected
    )


def straight_lower_bound(problem: PlanningProblem) -> LowerBound:
    """The straight-line bound: ``min_time_1d`` over the distance to the goal ball, ignoring obstacles.

    Weaker than :func:`lower_bound` but free (no grid), for replans that must answer within a few hundred
    milliseconds. ``connected`` is False: there is no free path to guide the OCP."""
    vehicle, goal = problem.vehicle, problem.goal
    start = problem.start_array
    length = max(0.0, float(np.linalg.norm(goal.center_array - start[:3])) - goal.radius)
    b = vehicle.bounds
    t = min_time_1d(length, float(start[5]), goal.speed_max, b.speed_max, b.accel_max)
    return LowerBound(
        time_s=t,
        path_length_m=length,
        path=np.stack([start[:3], goal.center_array]),
        resolution_m=0.0,
        connected=False,
    )
