"""BatchedClearance: the scene's analytic signed distances with all obstacles of a type in one broadcast.

``core.geometry.scene.Scene.clearance`` loops over obstacles (a few NumPy calls each); the samplers query thousands of
points per second against tens of obstacles, where that loop dominates. This evaluates the same formulas
(boxes: ``|R^T (p - c)| - half``, cylinders: radial and axial distance, spheres, walls) for every obstacle of
a type at once; a test checks it against ``Scene.clearance`` to 1e-12.
"""

from __future__ import annotations

import numpy as np

from kinopt.core.geometry.scene import Box, Cylinder, Scene, Sphere
from kinopt.core.geometry.sdf import cached_bound
from kinopt.core.problem import PlanningProblem
from kinopt.core.vehicle import Array


def _sdf(q: Array) -> Array:
    """Box-style signed distance from the per-axis excess q (..., m, k) -> (..., m)."""
    out = np.maximum(q, 0.0)
    return np.sqrt(np.sum(out * out, axis=-1)) + np.minimum(np.max(q, axis=-1), 0.0)


class BatchedClearance:
    """Signed clearance [m] of points to a scene's obstacles and walls, vectorised over obstacles."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.room = scene.room
        spheres = [o for o in scene.obstacles if isinstance(o, Sphere)]
        cyls = [o for o in scene.obstacles if isinstance(o, Cylinder)]
        boxes = [o for o in scene.obstacles if isinstance(o, Box)]
        self._sc = np.array([s.center for s in spheres]).reshape(-1, 3)
        self._sr = np.array([s.radius for s in spheres])
        self._cxy = np.array([c.center_xy for c in cyls]).reshape(-1, 2)
        self._cr = np.array([c.radius for c in cyls])
        self._cz = np.array([0.5 * (c.z_min + c.z_max) for c in cyls])
        self._ch = np.array([0.5 * (c.z_max - c.z_min) for c in cyls])
        self._bc = np.array([b.center for b in boxes]).reshape(-1, 3)
        self._br = np.array([b.rotation for b in boxes]).reshape(-1, 3, 3)
        self._bh = np.array([b.half_extents for b in boxes]).reshape(-1, 3)
        # Meshes and clouds answer through their own (cached) query structures.
        self._assets = [o for o in scene.obstacles if not isinstance(o, Box | Cylinder | Sphere)]

    def __call__(self, points: Array, cap_m: float | None = None) -> Array:
        """points (..., 3) -> (...) signed distance to the nearest obstacle or wall [m]; ``cap_m`` as in
        ``Scene.clearance`` (for the meshes and clouds)."""
        p = np.asarray(points, dtype=float)
        d = self.room.wall_distance(p)
        if len(self._sr):
            r = p[..., None, :] - self._sc
            ds = np.sqrt(np.sum(r * r, axis=-1)) - self._sr
            d = np.minimum(d, ds.min(axis=-1))
        if len(self._cr):
            r2 = p[..., None, :2] - self._cxy
            dr = np.sqrt(np.sum(r2 * r2, axis=-1)) - self._cr
            dz = np.abs(p[..., None, 2] - self._cz) - self._ch
            d = np.minimum(d, _sdf(np.stack([dr, dz], axis=-1)).min(axis=-1))
        if len(self._bh):
            rel = p[..., None, :] - self._bc  # (..., m, 3)
            local = (
                rel[..., 0:1] * self._br[:, 0, :]
                + rel[..., 1:2] * self._br[:, 1, :]
                + rel[..., 2:3] * self._br[:, 2, :]
            )
            d = np.minimum(d, _sdf(np.abs(local) - self._bh).min(axis=-1))
        if self._assets:
            d = np.minimum(d, self._asset_distance(p, cap_m))
        return d

    def _asset_distance(self, p: Array, cap_m: float | None) -> Array:
        """The meshes' and clouds' least signed distance at points p (..., 3), ``cap_m`` as in
        ``Scene.clearance``. With a cap and a distance field of these assets already built (the OCP's, in a
        lab planned in before), the points the field's lower bound already proves at least the cap skip the
        exact queries and keep that bound (at least the cap, never above the truth)."""
        field = None if cap_m is None else cached_bound(self.scene)
        flat = p.reshape(-1, 3)
        out = np.full(len(flat), np.inf)
        todo = np.arange(len(flat))
        if field is not None and cap_m is not None:
            bound = field.lower_bound(flat)
            proved = bound >= cap_m
            out[proved] = bound[proved]
            todo = np.flatnonzero(~proved)
        if todo.size:
            q = flat[todo]
            d = np.full(len(todo), np.inf)
            for ob in self._assets:
                d = np.minimum(d, ob.signed_distance(q, cap_m))
            out[todo] = d
        return out.reshape(p.shape[:-1])

    def body_clearance(
        self,
        problem: PlanningProblem,
        states: Array,
        times: Array | float | None = None,
        cap_m: float | None = None,
    ) -> Array:
        """Like ``PlanningProblem.body_clearance``: (..., 6) -> (...) [m]; with ``times`` (broadcast to (...),
        the scene's clock [s]) the moving obstacles count too (one loop over them, vectorised over points).
        ``cap_m``: the caller compares with a threshold at most this (``Scene.clearance``)."""
        body = problem.vehicle.body
        centers = body.sphere_centers(states)
        cap = None if cap_m is None else cap_m + float(np.max(body.radii_array))
        d = self(centers, cap)
        if times is not None and self.scene.moving:
            t = np.broadcast_to(np.asarray(times, dtype=float), np.shape(states)[:-1])[..., None]
            d = np.minimum(d, self.scene.moving_distance(centers, t))
        return np.min(d - body.radii_array, axis=-1)
