"""DistanceField: the signed distance of a scene's meshes and clouds sampled on a grid, as the coefficients of a
cubic B-spline (Schoenberg's quasi-interpolant), with a proven bound on how far the spline can exceed the
true distance. The OCP constrains the body with it (``ocp.field``); built once per assets, pose and step and
cached (a lab is planned in many times).

The spline. Coefficient ``c_i`` sits at ``xi_i = origin + step * i`` (its Greville abscissa) and is a lower
bound of the true signed distance f there (exact within ``core.geometry.mesh.EXACT_BAND_M``, capped at
:data:`CAP_M`: both keep it a lower bound). The spline ``s(x) = sum_i B_i(x) c_i`` (uniform cubic B-splines,
a partition of unity that reproduces linear functions) then satisfies, with ``sum_i B_i |xi_i - x|^2 = step^2``
in 3-D:

* ``s(x) <= f(x) + step`` everywhere (f is 1-Lipschitz; Jensen on the weights);
* ``s(x) <= f(x) + step^2 / (2 f_min)`` where f >= f_min > 0 on the spline's support around x (a distance
  function is semiconcave there with constant 1 / f_min, and the linear part cancels).

:meth:`DistanceField.error_bound_m` combines them for a constraint ``s(x) >= required + e``: then f(x) >=
required, so a satisfied constraint is truly clear (``tests/core/test_sdf.py`` checks the bound and that the
constraint without it lets a point through that is not clear).
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.meshquery import closest_on_triangles, surface_samples
from kinopt.core.geometry.pointcloud import PointCloudObstacle
from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.memo import Memo
from kinopt.core.vehicle import Array

log = logging.getLogger(__name__)

DEFAULT_STEP_M = 0.05
CAP_M = 1.0  # coefficients are capped here: no constraint asks for more clearance than this
FIELD_SAMPLE_M = 0.01  # covering radius of the sampling of a mesh's small triangles
LARGE_TRIANGLE_M = 0.2  # triangles with a longer edge are measured exactly on the grid instead
EXACT_M = 0.6  # mesh coefficients are exact (large triangles) or within FIELD_SAMPLE_M (small) this close
_SPLAT_POINTS = 250_000  # grid points per vectorised block
PAD_CELLS = 3  # the grid reaches this far beyond the room (the spline is valid one cell inside its ends)
SUPPORT_REACH = 2.0 * math.sqrt(3.0)  # farthest coefficient that weighs on a point, in steps
CACHED_FIELDS = 8
MAX_FIELD_POINTS = 8_000_000
_CACHE: Memo[tuple[Any, ...], DistanceField] = Memo(CACHED_FIELDS)


def asset_obstacles(scene: Scene) -> tuple[MeshObstacle | PointCloudObstacle, ...]:
    """The scene's meshes and clouds (what the field holds; primitives keep their analytic constraints)."""
    return tuple(o for o in scene.obstacles if isinstance(o, MeshObstacle | PointCloudObstacle))


def error_bound_m(step_m: float, required_m: float) -> float:
    """The e for which ``s(x) >= required + e`` implies ``f(x) >= required`` (module docstring): the least of
    ``step`` and the root of ``e (required + e - (1 + 2 sqrt 3) step) = step^2 / 2`` (f_min from the
    Lipschitz bound over the support)."""
    h = step_m
    a = required_m - (1.0 + SUPPORT_REACH) * h
    semi = 0.5 * (-a + math.sqrt(a * a + 2.0 * h * h))
    return min(h, semi)


def cubic_weights(u: Array) -> tuple[NDArray[np.int64], Array]:
    """Indices (m, 4) of the four coefficients that weigh on positions u (m,) [in steps from the origin] and
    their uniform cubic B-spline weights (m, 4) (sum 1)."""
    i0 = np.floor(u).astype(np.int64) - 1
    idx = i0[:, None] + np.arange(4)
    t = np.abs(u[:, None] - idx)
    w = np.where(t < 1.0, 2.0 / 3.0 - t * t + 0.5 * t**3, np.where(t < 2.0, (2.0 - t) ** 3 / 6.0, 0.0))
    return idx, w


@dataclass(frozen=True, eq=False)
class DistanceField:
    """Coefficients (nx, ny, nz) [m] at ``origin + step_m * (i, j, k)``; ``digest`` names the field (assets,
    room, step); ``build_s`` [s] what sampling took; ``exact_points`` how many samples needed exact
    distances."""

    origin: Array
    step_m: float
    coefficients: Array
    digest: str
    build_s: float
    exact_points: int = 0

    @property
    def shape(self) -> tuple[int, int, int]:
        s = self.coefficients.shape
        return (int(s[0]), int(s[1]), int(s[2]))

    @property
    def nbytes(self) -> int:
        return int(self.coefficients.nbytes)

    def valid_box(self) -> tuple[Array, Array]:
        """Where the spline is a partition of unity (one cell inside the outer coefficients) [m]."""
        n = np.asarray(self.shape, dtype=float)
        return self.origin + self.step_m, self.origin + (n - 2.0) * self.step_m

    def error_bound_m(self, required_m: float) -> float:
        return error_bound_m(self.step_m, required_m)

    def evaluate(self, p: Array) -> Array:
        """The spline at points (..., 3) [m] inside :meth:`valid_box` -> (...) [m] (NumPy; the OCP evaluates
        the same spline in CasADi)."""
        pts = np.asarray(p, dtype=float)
        u = (pts.reshape(-1, 3) - self.origin) / self.step_m
        (ix, wx), (iy, wy), (iz, wz) = (cubic_weights(u[:, k]) for k in range(3))
        c = self.coefficients
        out = np.zeros(len(u))
        for a in range(4):
            for b in range(4):
                for d in range(4):
                    out += wx[:, a] * wy[:, b] * wz[:, d] * c[ix[:, a], iy[:, b], iz[:, d]]
        return out.reshape(pts.shape[:-1])


def _digest(assets: tuple[MeshObstacle | PointCloudObstacle, ...], room: Room, step_m: float) -> str:
    h = hashlib.sha256()
    for ob in assets:
        h.update(ob.digest.encode())
    h.update(np.asarray([*room.lo, *room.hi, step_m], dtype=float).tobytes())
    return h.hexdigest()[:32]


def _splat_triangles(tri: Array, axes: list[Array], step_m: float, reach_m: float) -> Array:
    """Exact unsigned distance to triangles (k, 3, 3) on the grid ``axes`` where it is below ``reach_m``;
    ``reach_m`` elsewhere (a lower bound there). Each triangle updates the grid block around it (vectorised
    over the block): cheap for few large triangles, where a sampled surface would need very many samples."""
    shape = tuple(len(a) for a in axes)
    out = np.full(shape, reach_m)
    origin = np.array([a[0] for a in axes])
    n = np.array(shape)
    for t in tri:
        i0 = np.clip(np.floor((t.min(axis=0) - reach_m - origin) / step_m).astype(int), 0, n - 1)
        i1 = np.clip(np.ceil((t.max(axis=0) + reach_m - origin) / step_m).astype(int), 0, n - 1) + 1
        ys, zs = axes[1][i0[1] : i1[1]], axes[2][i0[2] : i1[2]]
        per_x = max(1, _SPLAT_POINTS // max(len(ys) * len(zs), 1))
        for x0 in range(i0[0], i1[0], per_x):
            xs = axes[0][x0 : min(x0 + per_x, i1[0])]
            pts = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
            m = len(pts)
            q, _ = closest_on_triangles(
                pts,
                np.broadcast_to(t[0], (m, 3)),
                np.broadcast_to(t[1], (m, 3)),
                np.broadcast_to(t[2], (m, 3)),
            )
            d = np.sqrt(np.sum((pts - q) ** 2, axis=1)).reshape(len(xs), len(ys), len(zs))
            view = out[x0 : x0 + len(xs), i0[1] : i1[1], i0[2] : i1[2]]
            np.minimum(view, d, out=view)
    return out


def _mesh_coefficients(mesh: MeshObstacle, axes: list[Array], step_m: float) -> Array:
    """Lower bounds of a mesh's signed distance (capped at CAP_M) on the grid ``axes``.

    Unsigned: large triangles (longest edge over :data:`LARGE_TRIANGLE_M`) exactly, block by block
    (:func:`_splat_triangles`, within :data:`EXACT_M`); small ones from a fine sampling of them (covering
    radius eps: every point of them within eps of a sample), the nearest sample minus eps. Side of a solid:
    grid points farther than half a step from the surface (by that lower bound) are joined face to face into
    components that lie on one side each (two neighbours half a step clear cannot have the surface between
    them); each component's side is read at its clearest point (from the mesh query's inside grid, or its
    exact signed distance when that point is near the surface). Inside, the coefficient is minus an upper bound
    of the depth (the nearest coarse sample); within half a step of the surface it is the exact signed distance
    (``core.geometry.meshquery``)."""
    q = mesh.query()
    tri = mesh.triangles
    longest = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    big = longest > LARGE_TRIANGLE_M
    lower = _splat_triangles(tri[big], axes, step_m, EXACT_M)
    shape = lower.shape
    if (~big).any():
        samples, _, eps = surface_samples(tri[~big], FIELD_SAMPLE_M)
        tree = cKDTree(samples)
        for ix in range(shape[0]):
            slab = np.stack(np.meshgrid([axes[0][ix]], axes[1], axes[2], indexing="ij"), axis=-1)[0]
            d_s, _ = tree.query(slab.reshape(-1, 3), distance_upper_bound=EXACT_M + eps)
            lower[ix] = np.minimum(lower[ix], np.minimum(d_s - eps, EXACT_M).reshape(shape[1:]))
    if not mesh.solid:
        return lower
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    free = lower > 0.5 * step_m
    labels, n = ndimage.label(free)
    out = lower.copy()
    if n:
        reps = np.asarray(ndimage.maximum_position(lower, labels, np.arange(1, n + 1)), dtype=np.int64)
        reps = reps.reshape(n, 3)
        pts = grid[reps[:, 0], reps[:, 1], reps[:, 2]]
        far = lower[reps[:, 0], reps[:, 1], reps[:, 2]] > q.sign_reach_m
        inside = np.zeros(n, dtype=bool)
        if far.any():
            inside[far] = q.far_inside(pts[far])
        if (~far).any():
            inside[~far] = q.signed_distance(pts[~far]) < 0.0
        in_mask = np.zeros(n + 1, dtype=bool)
        in_mask[1:] = inside
        deep = in_mask[labels]
        if deep.any():
            depth_upper, _ = q.coarse_nearest(grid[deep])
            out[deep] = -depth_upper
    near = ~free
    if near.any():
        out[near] = np.minimum(q.signed_distance(grid[near]), CAP_M)
    return out


def build_field(scene: Scene, step_m: float = DEFAULT_STEP_M) -> DistanceField | None:
    """The field of the scene's meshes and clouds over its room (None without any); see the module
    docstring."""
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
        return build_field(scene, step_m * float(factor) * 1.01)
    axes = [origin[k] + step_m * np.arange(shape[k]) for k in range(3)]
    coeff = np.full(tuple(int(s) for s in shape), CAP_M)
    for ob in assets:
        if isinstance(ob, MeshObstacle):
            coeff = np.minimum(coeff, _mesh_coefficients(ob, axes, step_m))
            continue
        for ix in range(int(shape[0])):  # a slab at a time: bounded memory
            slab = np.stack(np.meshgrid([axes[0][ix]], axes[1], axes[2], indexing="ij"), axis=-1)[0]
            if ob.voxels:
                coeff[ix] = np.minimum(coeff[ix], ob.signed_distance(slab))
            else:
                coeff[ix] = np.minimum(coeff[ix], ob.query().signed_distance(slab, CAP_M))
    coeff.setflags(write=False)
    field = DistanceField(origin, step_m, coeff, _digest(assets, room, step_m), time.perf_counter() - t0)
    log.info(
        "distance field: %s points at %.3f m in %.2f s (%.1f MB)",
        "x".join(map(str, field.shape)),
        step_m,
        field.build_s,
        field.nbytes / 1e6,
    )
    return field


def distance_field(scene: Scene, step_m: float = DEFAULT_STEP_M) -> DistanceField | None:
    """The process's cached field of ``scene``'s assets (by their digests, the room and the step)."""
    assets = asset_obstacles(scene)
    if not assets:
        return None
    key = (tuple(o.digest for o in assets), scene.room, step_m)
    field = _CACHE.get_or_build(key, lambda: _built(scene, step_m))
    return field


def _built(scene: Scene, step_m: float) -> DistanceField:
    field = build_field(scene, step_m)
    assert field is not None
    return field


def cached_field(digest: str) -> DistanceField | None:
    """A cached field by its digest (the OCP's NLP cache names fields this way)."""
    return next((f for f in _CACHE.values() if f.digest == digest), None)


def clear_cache() -> None:
    _CACHE.clear()
