"""MovingObstacle: a sphere or box following known piecewise-linear waypoints in time (Hsu et al. section 6).

Times are the scene's clock [s]: the plan starts at t = 0 (a replan shifts the obstacles so that its own start
is t = 0, see :meth:`MovingObstacle.shifted`). Before its first waypoint an obstacle waits at the first position;
between waypoints it moves linearly; after the last one it either **holds** there (``after = hold``) or
**leaves** the room and is no longer a threat (``after = leave``, as Hsu et al.'s obstacles do when they reach the
workspace boundary).

Uncertainty (Hsu et al. section 7.2): with ``growth_rate = xi`` the obstacle grows by ``xi * s(t)``, where s(t) is
the path length it has covered since its first waypoint; for the constant-velocity shorthand that is exactly
``xi * speed * t`` with t counted from the first waypoint. A box grows by rounding (its Minkowski sum with a ball),
so its signed distance is the box's minus the growth, as for a sphere. The growth stops when the obstacle holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import InvalidSceneError
from kinopt.core.geometry.scene import Box, Room, Sphere, _box_sdf, rotation_rpy
from kinopt.core.vehicle import Array


class AfterLast(StrEnum):
    HOLD = "hold"  # stays at its last waypoint for ever
    LEAVE = "leave"  # gone after its last waypoint


@dataclass(frozen=True)
class MovingObstacle:
    """A moving sphere (``radius``) or box (``size``, fixed orientation ``rpy``).

    times: (K,) strictly increasing waypoint times [s]; positions: (K, 3) centres at those times [m];
    growth_rate: xi >= 0 [m of radius per m travelled]; after: what happens after the last waypoint.
    """

    times: tuple[float, ...]
    positions: tuple[tuple[float, float, float], ...]
    radius: float | None = None
    size: tuple[float, float, float] | None = None
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    growth_rate: float = 0.0
    after: AfterLast = AfterLast.HOLD
    name: str = ""
    _cum: tuple[float, ...] = field(default=(), repr=False, compare=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=float).reshape(-1)
        p = np.asarray(self.positions, dtype=float)
        if t.size < 1 or not np.all(np.isfinite(t)):
            raise InvalidSceneError("needs at least one finite waypoint time", field="waypoints")
        if p.shape != (t.size, 3) or not np.all(np.isfinite(p)):
            raise InvalidSceneError("each waypoint needs a finite 3-D position", field="waypoints")
        if np.any(np.diff(t) <= 0):
            raise InvalidSceneError("waypoint times must be strictly increasing", field="waypoints")
        if (self.radius is None) == (self.size is None):
            raise InvalidSceneError("give exactly one of radius (sphere) or size (box)", field="shape")
        if self.radius is not None and not (math.isfinite(self.radius) and self.radius > 0):
            raise InvalidSceneError("must be positive", field="radius")
        if self.size is not None:
            s = np.asarray(self.size, dtype=float).reshape(-1)
            if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise InvalidSceneError("must be 3 positive numbers", field="size")
            object.__setattr__(self, "size", tuple(float(v) for v in s))
        if not (math.isfinite(self.growth_rate) and self.growth_rate >= 0):
            raise InvalidSceneError("must be finite and non-negative", field="growth_rate")
        object.__setattr__(self, "times", tuple(float(v) for v in t))
        object.__setattr__(self, "positions", tuple(tuple(float(v) for v in row) for row in p))
        object.__setattr__(self, "rpy", tuple(float(v) for v in self.rpy))
        object.__setattr__(self, "after", AfterLast(self.after))
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1) if t.size > 1 else np.zeros(0)
        object.__setattr__(self, "_cum", tuple(float(v) for v in np.concatenate([[0.0], np.cumsum(seg)])))

    # -- constructors -----------------------------------------------------------------------------------------
    @classmethod
    def constant_velocity(
        cls,
        position: Array | tuple[float, float, float],
        velocity: Array | tuple[float, float, float],
        room: Room,
        t0: float = 0.0,
        until_s: float | None = None,
        **shape: object,
    ) -> MovingObstacle:
        """The shorthand: at ``position`` at time t0, moving at ``velocity`` [m/s]. Without ``until_s`` it moves
        until its centre leaves the room (plus its own size) and then leaves (``after = leave``); with
        ``until_s`` it stops there and holds. A zero velocity holds at ``position``."""
        p0 = np.asarray(position, dtype=float)
        v = np.asarray(velocity, dtype=float)
        speed = float(np.linalg.norm(v))
        if until_s is not None:
            if not until_s > t0:
                raise InvalidSceneError("must be later than t0", field="until_s")
            t1 = float(until_s)
            after = AfterLast.HOLD
        elif speed < 1e-12:
            return cls((t0,), (tuple(p0),), after=AfterLast.HOLD, **shape)  # type: ignore[arg-type]
        else:
            # Time until the centre is outside the room by more than the shape's extent on every axis it moves.
            r_shape, s_shape = shape.get("radius"), shape.get("size")
            reach = float(r_shape or 0.0) if isinstance(r_shape, int | float) else 0.0
            if s_shape is not None:
                reach += 0.5 * float(np.linalg.norm(np.asarray(s_shape, dtype=float)))
            exits = []
            for k in range(3):
                if abs(v[k]) > 1e-12:
                    edge = (room.hi[k] + reach) if v[k] > 0 else (room.lo[k] - reach)
                    exits.append((edge - p0[k]) / v[k])
            t1 = t0 + max(min(exits), 1e-3)
            after = AfterLast.LEAVE
        p1 = p0 + v * (t1 - t0)
        return cls((t0, t1), (tuple(p0), tuple(p1)), after=after, **shape)  # type: ignore[arg-type]

    # -- geometry in time -------------------------------------------------------------------------------------
    @property
    def is_sphere(self) -> bool:
        return self.radius is not None

    @property
    def times_array(self) -> Array:
        return np.asarray(self.times)

    @property
    def positions_array(self) -> Array:
        return np.asarray(self.positions)

    @property
    def start_time(self) -> float:
        return self.times[0]

    @property
    def end_time(self) -> float:
        """Time of the last waypoint [s]: after it the obstacle holds or is gone."""
        return self.times[-1]

    @property
    def max_speed(self) -> float:
        """Largest segment speed [m/s] (0 for a single waypoint)."""
        if len(self.times) < 2:
            return 0.0
        return float(np.max(np.diff(self._cum) / np.diff(self.times)))

    @property
    def max_growth_speed(self) -> float:
        """Largest rate of growth of the radius [m/s]."""
        return self.growth_rate * self.max_speed

    @property
    def rotation(self) -> Array:
        return rotation_rpy(*self.rpy)

    @property
    def extent(self) -> float:
        """Radius of a ball around the centre that contains the (ungrown) shape [m]."""
        if self.radius is not None:
            return self.radius
        assert self.size is not None
        return 0.5 * float(np.linalg.norm(self.size))

    def center_at(self, t: Array | float) -> Array:
        """Centre [m] at times t (...) -> (..., 3); clamped to the first/last waypoint outside their span."""
        t = np.asarray(t, dtype=float)
        tt, pp = self.times_array, self.positions_array
        return np.stack([np.interp(t, tt, pp[:, k]) for k in range(3)], axis=-1)

    def growth_at(self, t: Array | float) -> Array:
        """Growth of the radius [m] at times t (...) -> (...)."""
        t = np.asarray(t, dtype=float)
        if self.growth_rate == 0.0:
            return np.zeros(t.shape)
        return self.growth_rate * np.interp(t, self.times_array, np.asarray(self._cum))

    def present(self, t: Array | float) -> NDArray[np.bool_]:
        """Whether the obstacle is in the room at times t (...) -> (...) bool."""
        t = np.asarray(t, dtype=float)
        if self.after is AfterLast.LEAVE:
            return t <= self.end_time
        return np.ones(t.shape, dtype=bool)

    def signed_distance(self, p: Array, t: Array | float) -> Array:
        """Signed distance [m] from points p (..., 3) at times t (broadcast to p's leading shape) -> (...);
        +inf where the obstacle has left."""
        p = np.asarray(p, dtype=float)
        t = np.broadcast_to(np.asarray(t, dtype=float), p.shape[:-1])
        rel = p - self.center_at(t)
        if self.radius is not None:
            d = np.linalg.norm(rel, axis=-1) - self.radius
        else:
            assert self.size is not None
            local = rel @ self.rotation
            d = _box_sdf(np.abs(local) - 0.5 * np.asarray(self.size))
        d = d - self.growth_at(t)
        return np.where(self.present(t), d, np.inf)

    def snapshot(self, t: float) -> Sphere | Box | None:
        """The obstacle frozen at time t, grown (a box's rounding drawn as a box grown on every side), or None
        once it has left."""
        if not bool(self.present(t)):
            return None
        c = tuple(float(v) for v in self.center_at(t))
        g = float(self.growth_at(t))
        if self.radius is not None:
            return Sphere(c, self.radius + g, self.name)  # type: ignore[arg-type]
        assert self.size is not None
        return Box(c, tuple(s + 2 * g for s in self.size), self.rpy, self.name)  # type: ignore[arg-type]

    def shifted(self, dt: float) -> MovingObstacle:
        """The same motion on a clock that starts dt [s] later (times - dt); the growth keeps its origin."""
        return replace(self, times=tuple(t - dt for t in self.times), positions=self.positions)


def moving_distance(obstacles: tuple[MovingObstacle, ...], p: Array, t: Array | float) -> Array:
    """Signed distance [m] from points p (..., 3) at times t (broadcast to (...)) to the nearest moving obstacle;
    +inf when there are none (or all have left)."""
    p = np.asarray(p, dtype=float)
    d = np.full(p.shape[:-1], np.inf)
    for ob in obstacles:
        d = np.minimum(d, ob.signed_distance(p, t))
    return d
