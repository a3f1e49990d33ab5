"""The world: an axis-aligned room and static obstacles, with exact vectorised signed distances.

Obstacle types: :class:`Box` (axis-aligned, or rotated by roll-pitch-yaw), :class:`Sphere`, and
:class:`Cylinder` (vertical axis, finite height), whose signed distances are analytic; and triangle meshes
and point clouds (``core.geometry.mesh``, ``core.geometry.pointcloud``: exact distances from their own query
structures). All are vectorised over any number of points; the verifier uses FCL
(``core.geometry.collision``) independently of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from kinopt.core.errors import InvalidSceneError
from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.pointcloud import PointCloudObstacle
from kinopt.core.vehicle import Array

if TYPE_CHECKING:
    from kinopt.core.geometry.moving import MovingObstacle


def _vec(values: tuple[float, ...] | list[float] | Array, n: int, fieldname: str) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise InvalidSceneError(f"must be {n} finite numbers", field=fieldname)
    return tuple(float(v) for v in arr)


def rotation_rpy(roll: float, pitch: float, yaw: float) -> Array:
    """Rotation matrix (3, 3) ``Rz(yaw) Ry(pitch) Rx(roll)``: body-to-world, radians."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _box_sdf(q: Array) -> Array:
    """Signed distance to a box at the origin given q = |p| - half_extents, shape (..., k)."""
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return outside + inside


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec(self.center, 3, "center"))
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise InvalidSceneError("must be positive", field="radius")

    def signed_distance(self, p: Array) -> Array:
        """p: (..., 3) [m] -> (...) signed distance [m], negative inside."""
        return np.linalg.norm(p - np.asarray(self.center), axis=-1) - self.radius

    def aabb(self) -> tuple[Array, Array]:
        c = np.asarray(self.center)
        return c - self.radius, c + self.radius


@dataclass(frozen=True)
class Box:
    """A box with centre [m], full size [m] and orientation ``rpy`` (roll, pitch, yaw) [rad]; zeros = axis-aligned."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec(self.center, 3, "center"))
        object.__setattr__(self, "size", _vec(self.size, 3, "size"))
        object.__setattr__(self, "rpy", _vec(self.rpy, 3, "rpy"))
        if min(self.size) <= 0:
            raise InvalidSceneError("every side must be positive", field="size")

    @property
    def rotation(self) -> Array:
        """(3, 3) body-to-world rotation."""
        return rotation_rpy(*self.rpy)

    @property
    def half_extents(self) -> Array:
        return 0.5 * np.asarray(self.size)

    @property
    def axis_aligned(self) -> bool:
        return not any(self.rpy)

    def signed_distance(self, p: Array) -> Array:
        local = (np.asarray(p) - np.asarray(self.center)) @ self.rotation  # R^T (p - c), row vectors
        return _box_sdf(np.abs(local) - self.half_extents)

    def aabb(self) -> tuple[Array, Array]:
        ext = np.abs(self.rotation) @ self.half_extents
        c = np.asarray(self.center)
        return c - ext, c + ext


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder: axis through ``center_xy`` [m], ``radius`` [m], from ``z_min`` to ``z_max`` [m]."""

    center_xy: tuple[float, float]
    radius: float
    z_min: float
    z_max: float
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_xy", _vec(self.center_xy, 2, "center_xy"))
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise InvalidSceneError("must be positive", field="radius")
        if not (math.isfinite(self.z_min) and math.isfinite(self.z_max) and self.z_max > self.z_min):
            raise InvalidSceneError("z_max must exceed z_min", field="z_max")

    def signed_distance(self, p: Array) -> Array:
        p = np.asarray(p)
        dr = np.linalg.norm(p[..., :2] - np.asarray(self.center_xy), axis=-1) - self.radius
        zc, hz = 0.5 * (self.z_min + self.z_max), 0.5 * (self.z_max - self.z_min)
        dz = np.abs(p[..., 2] - zc) - hz
        return _box_sdf(np.stack([dr, dz], axis=-1))

    def aabb(self) -> tuple[Array, Array]:
        cx, cy = self.center_xy
        r = self.radius
        return np.array([cx - r, cy - r, self.z_min]), np.array([cx + r, cy + r, self.z_max])


Obstacle = Box | Sphere | Cylinder | MeshObstacle | PointCloudObstacle
"""A static obstacle: the analytic primitives, or an asset (``core.geometry.mesh``, ``core.geometry.pointcloud``)."""
PRIMITIVES = (Box, Sphere, Cylinder)


@dataclass(frozen=True)
class Room:
    """The flight volume, an axis-aligned box from ``lo`` to ``hi`` [m]."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", _vec(self.lo, 3, "scene.room.min"))
        object.__setattr__(self, "hi", _vec(self.hi, 3, "scene.room.max"))
        if any(h <= lo for lo, h in zip(self.lo, self.hi, strict=True)):
            raise InvalidSceneError("every component of max must exceed min", field="scene.room.max")

    @property
    def lo_array(self) -> Array:
        return np.asarray(self.lo)

    @property
    def hi_array(self) -> Array:
        return np.asarray(self.hi)

    @property
    def size(self) -> Array:
        return self.hi_array - self.lo_array

    def wall_distance(self, p: Array) -> Array:
        """Signed distance to the walls, positive inside the room. p: (..., 3) -> (...)."""
        p = np.asarray(p)
        return np.minimum(np.min(p - self.lo_array, axis=-1), np.min(self.hi_array - p, axis=-1))


@dataclass(frozen=True)
class RopePlane:
    """The vertical plane through the line from ``a`` to ``b`` (x-y points [m]), spanning the room's height and,
    along the line, its whole extent: ropes hang somewhere on it. Not an obstacle: a switching surface."""

    a: tuple[float, float]
    b: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", _vec(self.a, 2, "scene.rope_plane.a"))
        object.__setattr__(self, "b", _vec(self.b, 2, "scene.rope_plane.b"))
        if math.dist(self.a, self.b) < 1e-6:
            raise InvalidSceneError("the two points must differ", field="scene.rope_plane.b")

    @property
    def normal(self) -> Array:
        """(2,) unit normal of the plane in x-y (left of a -> b)."""
        d = np.asarray(self.b) - np.asarray(self.a)
        return np.array([-d[1], d[0]]) / float(np.linalg.norm(d))

    def side(self, p: Array) -> Array:
        """Signed distance [m] of points (..., >= 2) to the plane; positive on the normal's side."""
        return (np.asarray(p)[..., :2] - np.asarray(self.a)) @ self.normal


def signed_distance_of(ob: Obstacle, p: Array, cap_m: float | None = None) -> Array:
    """One static obstacle's signed distance at points p (..., 3) [m]; ``cap_m`` as in :meth:`Scene.clearance`
    (the meshes and clouds use it, the primitives are exact and cheap anyway)."""
    if isinstance(ob, MeshObstacle | PointCloudObstacle):
        return ob.signed_distance(p, cap_m)
    return ob.signed_distance(p)


@dataclass(frozen=True)
class Scene:
    """Room, static obstacles, moving obstacles (``core.geometry.moving``; their times are this scene's clock, where the
    plan starts at t = 0) and an optional rope plane.

    ``clearance`` and ``obstacle_distance`` are the static scene only (what the grid, the lower bound and the
    guide use: leaving moving obstacles out keeps a lower bound valid); ``clearance_at`` adds the moving
    obstacles at given times, and is what every collision check of a trajectory uses."""

    room: Room
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)
    rope_plane: RopePlane | None = None
    moving: tuple[MovingObstacle, ...] = field(default_factory=tuple)

    def obstacle_distance(self, p: Array, cap_m: float | None = None) -> Array:
        """Signed distance from points to the nearest static obstacle (+inf when there are none).
        (..., 3) -> (...). ``cap_m``: see :meth:`clearance`."""
        p = np.asarray(p, dtype=float)
        d = np.full(p.shape[:-1], np.inf)
        for ob in self.obstacles:
            d = np.minimum(d, signed_distance_of(ob, p, cap_m))
        return d

    def clearance(self, p: Array, cap_m: float | None = None) -> Array:
        """Signed distance to the nearest static obstacle or wall [m]. (..., 3) -> (...).

        With ``cap_m`` [m], for a caller that compares with a threshold at most the cap: meshes and clouds are
        then exact only below it (and never above the truth), so ``clearance(p, c) >= t`` exactly when the true
        clearance is, for every ``t <= c``; far points cost much less."""
        return np.minimum(self.obstacle_distance(p, cap_m), self.room.wall_distance(p))

    def moving_distance(self, p: Array, t: Array | float) -> Array:
        """Signed distance [m] from points (..., 3) at times t (broadcast to (...)) to the nearest moving
        obstacle; +inf when there are none."""
        p = np.asarray(p, dtype=float)
        d = np.full(p.shape[:-1], np.inf)
        for ob in self.moving:
            d = np.minimum(d, ob.signed_distance(p, t))
        return d

    def clearance_at(self, p: Array, t: Array | float) -> Array:
        """Signed distance [m] to everything (static, walls, moving at times t). (..., 3), (...) -> (...)."""
        return np.minimum(self.clearance(p), self.moving_distance(p, t))

    def settled(self) -> Scene:
        """The static scene as it stays once every moving obstacle has stopped: those that hold at their last
        waypoint (``AfterLast.HOLD``) join the static obstacles there, grown as then; no moving obstacles."""
        from kinopt.core.geometry.moving import AfterLast  # moving builds on this module

        held = (ob.snapshot(ob.end_time) for ob in self.moving if ob.after is AfterLast.HOLD)
        return replace(self, obstacles=self.obstacles + tuple(o for o in held if o is not None), moving=())

    @property
    def horizon_s(self) -> float:
        """Time [s] after which no moving obstacle moves any more (0 without moving obstacles)."""
        return max((ob.end_time for ob in self.moving), default=0.0)

    def shifted(self, dt: float) -> Scene:
        """This scene on a clock that starts dt [s] later: the moving obstacles' times minus dt."""
        return replace(self, moving=tuple(ob.shifted(dt) for ob in self.moving))
