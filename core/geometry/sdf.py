"""DistanceField: the signed distance of a scene's meshes and clouds sampled on a grid, as the coefficients of a
quadratic B-spline (Schoenberg's quasi-interpolant), with a proven bound on how far the spline can exceed the
true distance. The OCP constrains the body with it (``ocp.field``); built once per assets, pose and step and
cached (a lab is planned in many times).

The spline. Coefficient ``c_i`` sits at ``xi_i = origin + step * i`` (its Greville abscissa) and is a lower
bound of the true signed distance f there, capped at the field's cap (:func:`cap_for`: what the body's
largest required clearance can read through the spline's support): exact below the cap outside a solid and
near its surface inside, a proven lower bound elsewhere (``_coarse_to_fine``). The spline
``s(x) = sum_i B_i(x) c_i`` (uniform quadratic B-splines on knots ``(j - 3/2) step``: C1, a partition of unity
that reproduces linear functions; by Marsden's identity ``sum_i B_i (xi_i - x)^2 = step^2 / 4`` per axis, so
``sum_i B_i |xi_i - x|^2 = 3 step^2 / 4`` in 3-D) then satisfies:

* ``s(x) <= f(x) + (sqrt 3 / 2) step`` everywhere (f is 1-Lipschitz; Jensen on the weights);
* ``s(x) <= f(x) + 3 step^2 / (8 f_min)`` where f >= f_min > 0 on the spline's support around x (a distance
  function is semiconcave there with constant 1 / f_min, and the linear part cancels).

Quadratic rather than cubic: the bounds are smaller (the cubic's are ``step`` and ``step^2 / (2 f_min)``), and
the OCP's Hessian of a point's spline, which CasADi evaluates through an MX call, costs two thirds (27
coefficients a point, not 64): the warm mesh-lab plan took about a fifth less, with the same IPOPT iterations.

:meth:`DistanceField.error_bound_m` combines them for a constraint ``s(x) >= required + e``: then f(x) >=
required, so a satisfied constraint is truly clear (``tests/core/test_sdf.py`` checks the bound and that the
constraint without it lets a point through that is not clear).
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import PlanningStopped
from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.pointcloud import PointCloudObstacle
from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.memo import Memo
from kinopt.core.vehicle import Array

log = logging.getLogger(__name__)

DEFAULT_STEP_M = 0.05
CAP_M = 1.0  # the default cap: constraints of up to about 0.75 m read exact coefficients
CAP_QUANTUM_M = 0.1  # caps are rounded up to this (a handful of fields serve every body)
COARSE_STRIDE = 2  # the first pass measures every other grid point along each axis
FIELD_THREADS = 2
_FIELD_CHUNK = 1 << 15  # grid points per query batch, at most
# The deadline is asked between batches, each sized to take about this long [s] at the last batch's cost per
# point (at most twice the last batch). A point's cost varies 30-fold across a room (near a large mesh or far
# from it), so the points are taken in a fixed random order of small blocks, every batch a sample of the whole
# grid: batches of 32 768 grid-ordered points next to a 327 680-triangle mesh took 1 - 3 s each, the plan's
# overrun.
_CHUNK_S = 0.05
_MIN_CHUNK = 1 << 10
_BLOCK = 128  # points kept together in the random order (neighbours share their BVH paths)


def _shuffled(n: int, seed: int) -> NDArray[np.int64]:
    """0 .. n - 1 in a fixed random order of blocks of :data:`_BLOCK` consecutive indices."""
    blocks = np.random.default_rng(seed).permutation((n + _BLOCK - 1) // _BLOCK)
    idx = (blocks[:, None] * _BLOCK + np.arange(_BLOCK)[None, :]).reshape(-1)
    return idx[idx < n]


def _next_batch(size: int, took_s: float) -> int:
    return int(np.clip(_CHUNK_S * size / max(took_s, 1e-9), _MIN_CHUNK, min(2 * size, _FIELD_CHUNK)))


PAD_CELLS = 3  # the grid reaches this far beyond the room (the spline is valid one cell inside its ends)
SUPPORT_REACH = 1.5 * math.sqrt(3.0)  # farthest coefficient that weighs on a point, in steps
LIPSCHITZ_SLACK = 0.5 * math.sqrt(3.0)  # the spline exceeds a 1-Lipschitz f by at most this, in steps
SPREAD = 0.75  # sum_i B_i |xi_i - x|^2, in steps^2 (module docstring)
CACHED_FIELDS = 8
MAX_FIELD_POINTS = 8_000_000
_CACHE: Memo[tuple[Any, ...], DistanceField] = Memo(CACHED_FIELDS)


def asset_obstacles(scene: Scene) -> tuple[MeshObstacle | PointCloudObstacle, ...]:
    """The scene's meshes and clouds (what the field holds; primitives keep their analytic constraints)."""
    return tuple(o for o in scene.obstacles if isinstance(o, MeshObstacle | PointCloudObstacle))


def error_bound_m(step_m: float, required_m: float) -> float:
    """The e for which ``s(x) >= required + e`` implies ``f(x) >= required`` (module docstring): the least of
    the Lipschitz bound ``(sqrt 3 / 2) step`` and the root of ``e f_min = 3 step^2 / 8`` with
    ``f_min = required + e - (sqrt 3 / 2 + 3 sqrt 3 / 2) step`` (f at x is at least ``s(x)`` less the Lipschitz
    bound, and the support reaches ``(3 sqrt 3 / 2) step`` from x)."""
    h = step_m
    lipschitz = LIPSCHITZ_SLACK * h
    a = required_m - (LIPSCHITZ_SLACK + SUPPORT_REACH) * h
    semi = 0.5 * (-a + math.sqrt(a * a + 2.0 * SPREAD * h * h))
    return min(lipschitz, semi)


def spline_weights(u: Array) -> tuple[NDArray[np.int64], Array]:
    """Indices (m, 3) of the three coefficients that weigh on positions u (m,) [in steps from the origin] and
    their uniform quadratic B-spline weights (m, 3) (sum 1)."""
    i0 = np.floor(u + 0.5).astype(np.int64) - 1
    idx = i0[:, None] + np.arange(3)
    t = np.abs(u[:, None] - idx)
    w = np.where(t < 0.5, 0.75 - t * t, np.where(t < 1.5, 0.5 * (1.5 - t) ** 2, 0.0))
    return idx, w


@dataclass(frozen=True, eq=False)
class DistanceField:
    """Coefficients (nx, ny, nz) [m] at ``origin + step_m * (i, j, k)``, at most ``cap_m``; ``digest`` names
    the field (assets, room, step, cap); ``build_s`` [s] what sampling took; ``exact_points`` how many grid points were measured
    exactly (the rest were bounded from a coarser pass)."""

    origin: Array
    step_m: float
    coefficients: Array
    digest: str
    build_s: float
    exact_points: int = 0
    cap_m: float = CAP_M

    @property
    def shape(self) -> tuple[int, int, int]:
        s = self.coefficients.shape
        return (int(s[0]), int(s[1]), int(s[2]))

    @property
    def nbytes(self) -> int:
        return int(self.coefficients.nbytes)

    def valid_box(self) -> tuple[Array, Array]:
        """Where the spline is a partition of unity (half a cell inside the outer coefficients) [m]."""
        n = np.asarray(self.shape, dtype=float)
        return self.origin + 0.5 * self.step_m, self.origin + (n - 1.5) * self.step_m

    def error_bound_m(self, required_m: float) -> float:
        return error_bound_m(self.step_m, required_m)

    def lower_bound(self, p: Array) -> Array:
        """A lower bound (m,) [m] of the assets' signed distance at points p (m, 3), from the nearest
        coefficient (a lower bound itself) minus the distance to it (1-Lipschitz); -inf off the grid. O(1) a
        point: it lets a threshold test skip the exact query wherever it already proves the threshold."""
        pts = np.asarray(p, dtype=float).reshape(-1, 3)
        idx = np.rint((pts - self.origin) / self.step_m).astype(np.int64)
        n = np.asarray(self.shape)
        ok = np.all((idx >= 0) & (idx < n), axis=1)
        out = np.full(len(pts), -np.inf)
        i = idx[ok]
        node = self.origin + self.step_m * i
        out[ok] = self.coefficients[i[:, 0], i[:, 1], i[:, 2]] - np.linalg.norm(pts[ok] - node, axis=1)
        return out

    def evaluate(self, p: Array) -> Array:
        """The spline at points (..., 3) [m] inside :meth:`valid_box` -> (...) [m] (NumPy; the OCP evaluates
        the same spline in CasADi)."""
        pts = np.asarray(p, dtype=float)
        u = (pts.reshape(-1, 3) - self.origin) / self.step_m
        (ix, wx), (iy, wy), (iz, wz) = (spline_weights(u[:, k]) for k in range(3))
        c = self.coefficients
        out = np.zeros(len(u))
        for a in range(3):
            for b in range(3):
                for d in range(3):
                    out += wx[:, a] * wy[:, b] * wz[:, d] * c[ix[:, a], iy[:, b], iz[:, d]]
        return out.reshape(pts.shape[:-1])


def _digest(
    assets: tuple[MeshObstacle | PointCloudObstacle, ...], room: Room, step_m: float, cap_m: float
) -> str:
    h = hashlib.sha256()
    for ob in assets:
        h.update(ob.digest.encode())
    h.update(np.asarray([*room.lo, *room.hi, step_m, cap_m], dtype=float).tobytes())
    return h.hexdigest()[:32]


def cap_for(required_m: float, step_m: float) -> float:
    """The cap [m] a field needs for constraints ``s(x) >= required + e`` to read exact coefficients: the
    required clearance, its error bound, and the reach of the spline's support plus a step, rounded up to
    :data:`CAP_QUANTUM_M` (coefficients past the cap only need to be lower bounds: nothing there is near
    active)."""
    need = required_m + error_bound_m(step_m, required_m) + (SUPPORT_REACH + 1.0) * step_m
    return round(math.ceil(need / CAP_QUANTUM_M - 1e-9) * CAP_QUANTUM_M, 9)


def _coarse_to_fine(
    sdf: Callable[[Array, float], Array],
    axes: list[Array],
    step_m: float,
    cap: float,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[Array, int]:
    """Lower bounds of a signed distance ``sdf(points, cap)`` (exact where ``|f| < cap``, a value on the
    right side never above f elsewhere) on the grid ``axes``, capped at ``cap``, and how many points were
    measured on the fine grid.

    First every :data:`COARSE_STRIDE`-th point; a fine point is within ``delta`` (half the coarse cell's
    diagonal) of its nearest coarse point y, so f(x) >= f(y) - delta (1-Lipschitz). Where that proves
    ``f(x) >= cap`` the coefficient is the cap; every other point is measured (the coarse values below the
    surface are only lower bounds, which prove nothing about their neighbours)."""
    shape = tuple(len(a) for a in axes)
    stride = COARSE_STRIDE
    # Coarse indices along each axis (the last one included: no fine point is more than stride / 2 steps
    # from one), and each fine index's nearest.
    picks = [np.unique(np.r_[np.arange(0, n, stride), n - 1]) for n in shape]
    near_idx = []
    for n, ci in zip(shape, picks, strict=True):
        i = np.arange(n)
        hi = np.clip(np.searchsorted(ci, i), 0, len(ci) - 1)
        lo = np.clip(hi - 1, 0, len(ci) - 1)
        near_idx.append(np.where(np.abs(ci[lo] - i) <= np.abs(ci[hi] - i), lo, hi))
    delta = 0.5 * stride * step_m * math.sqrt(3.0)
    coarse = np.stack(
        np.meshgrid(*[a[ci] for a, ci in zip(axes, picks, strict=True)], indexing="ij"), axis=-1
    )
    flat = coarse.reshape(-1, 3)
    coarse_d = np.empty(len(flat))

    def stop_if_asked() -> None:
        if should_stop is not None and should_stop():
            raise PlanningStopped("the distance field's build was stopped (deadline or cancel)")

    order = _shuffled(len(flat), 0)
    start, size = 0, _MIN_CHUNK
    while start < len(flat):
        stop_if_asked()
        idx = order[start : start + size]
        t0 = time.perf_counter()
        coarse_d[idx] = sdf(flat[idx], cap + delta)
        start, size = start + size, _next_batch(size, time.perf_counter() - t0)
    y = coarse_d.reshape(coarse.shape[:-1])[np.ix_(*near_idx)]
    out = np.full(shape, cap)
    todo = np.flatnonzero(y - delta < cap)
    measured = int(todo.size)
    todo = todo[_shuffled(len(todo), 1)]

    def measure(chunk: NDArray[np.int64]) -> None:
        i, j, k = np.unravel_index(chunk, shape)
        pts = np.stack([axes[0][i], axes[1][j], axes[2][k]], axis=-1)
        out.reshape(-1)[chunk] = np.minimum(sdf(pts, cap), cap)

    # In rounds of one batch a thread (bounded memory), on two threads: the queries are NumPy work on large
    # arrays, which releases the GIL for most of its time, and a cold build is what a first plan waits for.
    pos, size = 0, _MIN_CHUNK
    with ThreadPoolExecutor(max_workers=FIELD_THREADS) as pool:
        while pos < len(todo):
            stop_if_asked()
            batches = [todo[pos + t * size : pos + (t + 1) * size] for t in range(FIELD_THREADS)]
            t0 = time.perf_counter()
            list(pool.map(measure, [c for c in batches if c.size]))
            pos, size = pos + FIELD_THREADS * size, _next_batch(size, time.perf_counter() - t0)
    return out, measured


def build_field(
    scene: Scene,
    step_m: float = DEFAULT_STEP_M,
    cap_m: float = CAP_M,
    should_stop: Callable[[], bool] | None = None,
) -> DistanceField | None:
    """The field of the scene's meshes and clouds over its room, coefficients capped at ``cap_m`` [m] (None
    without any assets); see the module docstring. ``should_stop`` is asked between batches of points: when
    it says so, ``PlanningStopped`` is raised and nothing is kept."""
    assets = asset_obstacles(scene)
    if not assets:
        return None
    t0 = time.perf_counter()
    room = scene.room
    origin = room.lo_array - PAD_CELLS * step_m
    shape = np.ceil((room.hi_array - origin) / step_m).astype(int) + PAD_CELLS + 1
    if int(np.prod(shape)) > MAX_FIELD_POINTS:
        # A coarser step for a large room: the bound grows with it, the NLP stays bounded.
        factor = (np.prod(shape) / MAX_FIELD_POINTS) ** (1 / 3)
        return build_field(scene, step_m * float(factor) * 1.01, cap_m, should_stop)
    axes = [origin[k] + step_m * np.arange(shape[k]) for k in range(3)]
    coeff = np.full(tuple(int(s) for s in shape), cap_m)
    measured = 0
    for ob in assets:
        part, n = _coarse_to_fine(ob.query().signed_distance, axes, step_m, cap_m, should_stop)
        coeff = np.minimum(coeff, part)
        measured += n
    coeff.setflags(write=False)
    field = DistanceField(
        origin,
        step_m,
        coeff,
        _digest(assets, room, step_m, cap_m),
        time.perf_counter() - t0,
        measured,
        cap_m,
    )
    log.info(
        "distance field: %s points at %.3f m, cap %.2f m, in %.2f s (%.1f MB, %d measured)",
        "x".join(map(str, field.shape)),
        step_m,
        cap_m,
        field.build_s,
        field.nbytes / 1e6,
        measured,
    )
    return field


def distance_field(
    scene: Scene,
    step_m: float = DEFAULT_STEP_M,
    cap_m: float = CAP_M,
    should_stop: Callable[[], bool] | None = None,
) -> DistanceField | None:
    """The process's cached field of ``scene``'s assets (by their digests, the room, the step and the cap);
    a build stopped by ``should_stop`` raises ``PlanningStopped`` and caches nothing."""
    assets = asset_obstacles(scene)
    if not assets:
        return None
    key = (tuple(o.digest for o in assets), scene.room, step_m, cap_m)
    field = _CACHE.get_or_build(key, lambda: _built(scene, step_m, cap_m, should_stop))
    return field


def _built(
    scene: Scene, step_m: float, cap_m: float, should_stop: Callable[[], bool] | None
) -> DistanceField:
    field = build_field(scene, step_m, cap_m, should_stop)
    assert field is not None
    return field


def cached_bound(scene: Scene) -> DistanceField | None:
    """Any field of this scene's assets and room already built in this process (any step or cap: each is a
    lower bound of their distance), or None; never builds one."""
    assets = tuple(o.digest for o in asset_obstacles(scene))
    if not assets:
        return None
    for key, field in _CACHE.items():
        if key[0] == assets and key[1] == scene.room:
            return field
    return None


def cached_field(digest: str) -> DistanceField | None:
    """A cached field by its digest (the OCP's NLP cache names fields this way)."""
    return next((f for f in _CACHE.values() if f.digest == digest), None)


def clear_cache() -> None:
    _CACHE.clear()
