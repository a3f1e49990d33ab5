"""The planning problem (what to solve), separate from the method (planners, OCP) and the answer (trajectory)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import ErrorCode, InvalidRequestError
from kinopt.core.geometry.scene import Scene
from kinopt.core.vehicle import Array, Vehicle


class Objective(StrEnum):
    MIN_TIME = "min_time"
    TIME_ENERGY = "time_energy"


# How far back across the rope plane a trajectory that must keep to the goal's side may dip [m]: round-off, not
# room for a second strike (a rope hangs in the plane; the body's centre on it is what struck the first one).
PLANE_TOL_M = 1e-3


@dataclass(frozen=True)
class GoalRegion:
    """A ball of positions, with an optional bound on the final speed (``speed_max = 0`` means "land/hover")
    and optional final yaw and pitch within a tolerance.

    center: (3,) [m]; radius [m]; speed_max [m/s] or None for a free final speed; yaw [rad] (on the circle)
    and pitch [rad] or None for free, each within its tolerance [rad].
    """

    center: tuple[float, float, float]
    radius: float
    speed_max: float | None = None
    yaw: float | None = None
    yaw_tolerance: float = 0.1
    pitch: float | None = None
    pitch_tolerance: float = 0.1

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise InvalidRequestError("must be 3 finite numbers", field="goal.position")
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise InvalidRequestError("must be positive", field="goal.radius")
        if self.speed_max is not None and not (math.isfinite(self.speed_max) and self.speed_max >= 0):
            raise InvalidRequestError("must be >= 0", field="goal.speed_max")
        for name in ("yaw", "pitch"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise InvalidRequestError("must be finite", field=f"goal.{name}")
            tol = getattr(self, f"{name}_tolerance")
            if not (math.isfinite(tol) and 0 < tol <= math.pi):
                raise InvalidRequestError("must be in (0, pi]", field=f"goal.{name}_tolerance")

    @property
    def center_array(self) -> Array:
        return np.asarray(self.center)

    def position_error(self, states: Array) -> Array:
        """Distance outside the ball [m], 0 inside. states: (..., >=3) -> (...)."""
        d = np.linalg.norm(np.asarray(states)[..., :3] - self.center_array, axis=-1)
        return np.maximum(d - self.radius, 0.0)

    def speed_error(self, states: Array) -> Array:
        """Excess final speed [m/s], 0 when within the bound. states: (..., 6) -> (...)."""
        states = np.asarray(states)
        if self.speed_max is None:
            return np.zeros(states.shape[:-1])
        return np.maximum(np.abs(states[..., 5]) - self.speed_max, 0.0)

    def attitude_error(self, states: Array) -> Array:
        """Excess of the final yaw (wrapped) and pitch over their tolerances [rad], 0 when within. (..., 6) -> (...)."""
        states = np.asarray(states)
        err = np.zeros(states.shape[:-1])
        if self.yaw is not None:
            d = np.abs((states[..., 3] - self.yaw + np.pi) % (2 * np.pi) - np.pi)
            err = np.maximum(err, d - self.yaw_tolerance)
        if self.pitch is not None:
            err = np.maximum(err, np.abs(states[..., 4] - self.pitch) - self.pitch_tolerance)
        return np.maximum(err, 0.0)

    def contains(self, states: Array, tol: float = 0.0) -> NDArray[np.bool_]:
        """Boolean (...): inside the ball, within the speed bound and the attitude tolerances."""
        return (
            (self.position_error(states) <= tol)
            & (self.speed_error(states) <= tol)
            & (self.attitude_error(states) <= tol)
        )


@dataclass(frozen=True)
class PlanningProblem:
    """Scene, vehicle, start state (6,) and goal region; ``validate`` raises typed errors for bad requests."""

    scene: Scene
    start: tuple[float, float, float, float, float, float]
    goal: GoalRegion
    vehicle: Vehicle = field(default_factory=Vehicle)
    objective: Objective = Objective.MIN_TIME

    def __post_init__(self) -> None:
        s = np.asarray(self.start, dtype=float).reshape(-1)
        if s.shape != (6,) or not np.all(np.isfinite(s)):
            raise InvalidRequestError("must be 6 finite numbers (px, py, pz, psi, theta, v)", field="start")
        object.__setattr__(self, "start", tuple(float(v) for v in s))

    @property
    def start_array(self) -> Array:
        return np.asarray(self.start)

    def body_clearance(self, states: Array, times: Array | float | None = None) -> Array:
        """Signed clearance [m] of the body (all its spheres) to obstacles and walls. (..., 6) -> (...).

        With ``times`` (broadcast to (...), the scene's clock [s]) the moving obstacles count too; without,
        only the static scene."""
        body = self.vehicle.body
        centers = body.sphere_centers(states)  # (..., n, 3)
        if times is None or not self.scene.moving:
            d = self.scene.clearance(centers)
        else:
            t = np.broadcast_to(np.asarray(times, dtype=float), np.shape(states)[:-1])[..., None]
            d = self.scene.clearance_at(centers, t)
        return np.min(d - body.radii_array, axis=-1)

    def starting_at(self, state: Array) -> PlanningProblem:
        """This problem from another start state (6,) (a measured state, a branch's crossing)."""
        x = np.asarray(state, dtype=float).reshape(6)
        return dataclasses.replace(self, start=(x[0], x[1], x[2], x[3], x[4], x[5]))

    def knocked_back_m(self, start: Array) -> float:
        """How far [m] a drone struck at ``start`` (>= 2,) lies behind the rope plane (on the side away from the
        goal) when it was knocked back across it: farther than the body's bounding radius, the depth of the
        crossing it was struck in (its front meets a rope that far before its centre does); 0 otherwise, and
        without a plane."""
        plane = self.scene.rope_plane
        if plane is None:
            return 0.0
        goal_side = 1.0 if float(plane.side(self.goal.center_array)) >= 0.0 else -1.0
        behind = -goal_side * float(plane.side(np.asarray(start, dtype=float)))
        return behind if behind > max(PLANE_TOL_M, float(self.vehicle.body.bounding_radius)) else 0.0

    def behind_plane_m(self, states: Array, start: Array) -> Array:
        """How far [m] each position (..., >= 2) lies across the scene's rope plane from where a drone struck at
        ``start`` (>= 2,) must stay; 0 everywhere without a plane. From a start on the plane or on the goal's
        side, or not knocked back behind it (:meth:`knocked_back_m`: still in the crossing it was struck in): how
        far back across it (on the side away from the goal), beyond where the start lies. From a start knocked
        back farther: how far forward across it, towards the goal.
        After a strike, a trajectory whose values stay 0 never crosses the plane again, either way."""
        plane = self.scene.rope_plane
        pts = np.asarray(states, dtype=float)
        if plane is None:
            return np.zeros(pts.shape[:-1])
        goal_side = 1.0 if float(plane.side(self.goal.center_array)) >= 0.0 else -1.0
        if self.knocked_back_m(start) > 0.0:
            return np.maximum(goal_side * plane.side(pts), 0.0)
        floor = min(0.0, goal_side * float(plane.side(np.asarray(start, dtype=float))))
        return np.maximum(floor - goal_side * plane.side(pts), 0.0)

    def validate(self) -> None:
        """Reject requests that cannot be planned: start/goal outside the room or in collision, bad start state."""
        room = self.scene.room
        start = self.start_array
        if np.any(start[:3] < room.lo_array) or np.any(start[:3] > room.hi_array):
            raise InvalidRequestError(
                "start position is outside the room", "start.position", ErrorCode.START_OUT_OF_BOUNDS
            )
        if self.body_clearance(start, 0.0) < 0:
            raise InvalidRequestError(
                f"the body at the start overlaps an obstacle or wall (clearance "
                f"{float(self.body_clearance(start, 0.0)):.3f} m at t = 0)",
                "start.position",
                ErrorCode.START_IN_COLLISION,
            )
        b = self.vehicle.bounds
        if abs(start[4]) > b.theta_max:
            raise InvalidRequestError(
                f"|theta| exceeds theta_max = {b.theta_max:.4f}",
                "start.pitch",
                ErrorCode.START_VIOLATES_BOUNDS,
            )
        if abs(start[5]) > b.speed_max:
            raise InvalidRequestError(
                f"|v| exceeds speed_max = {b.speed_max:.4f}", "start.speed", ErrorCode.START_VIOLATES_BOUNDS
            )
        g = self.goal.center_array
        if np.any(g < room.lo_array) or np.any(g > room.hi_array):
            raise InvalidRequestError(
                "goal position is outside the room", "goal.position", ErrorCode.GOAL_OUT_OF_BOUNDS
            )
        # The goal is reachable only if some body position in the ball is free; test the centre, and
        # otherwise a ring of points inside the ball, so that a large ball around an obstacle is accepted.
        if not self._goal_has_free_point():
            raise InvalidRequestError(
                "no collision-free body position inside the goal ball",
                "goal.position",
                ErrorCode.GOAL_IN_COLLISION,
            )

    def _goal_has_free_point(self) -> bool:
        g, r = self.goal.center_array, self.goal.radius
        centre = np.zeros((1, 6))
        centre[0, :3] = g
        if self.body_clearance(centre)[0] >= 0:  # the usual case: no need for the 512 points
            return True
        rng = np.random.default_rng(0)
        d = rng.normal(size=(512, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts = np.vstack([g, g + d * r * rng.uniform(0, 1, size=(512, 1)) ** (1 / 3)])
        states = np.zeros((pts.shape[0], 6))
        states[:, :3] = pts
        return bool(np.any(self.body_clearance(states) >= 0))
