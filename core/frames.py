"""Frames of the exported setpoints: the lab frame as it is, and an autopilot's local frame (ENU or NED).

The **lab frame** is right-handed with z up; yaw is measured from +x, counter-clockwise seen from above (the
model's ``psi``). An autopilot flies in its own **local frame**, whose origin and heading may differ from the
lab's: :class:`FrameTransform` maps lab coordinates to it,

    q = Rz(rotation) (p - origin)            (ENU: x east, y north, z up; yaw_enu = yaw + rotation)
    NED = (q_y, q_x, -q_z)                   (x north, y east, z down; yaw_ned = pi/2 - yaw_enu)

``origin_m`` is where the local origin lies in lab coordinates [m], ``rotation_rad`` the angle from the local
east axis to the lab's x axis, counter-clockwise seen from above [rad]. With neither (the defaults) the lab frame
is taken as ENU and NED is the standard ROS-to-PX4 conversion: NED = (y, x, -z), yaw_ned = pi/2 - yaw. Free
vectors (velocity, acceleration) are rotated, not shifted; a yaw rate changes sign in NED (yaw is clockwise
there). Every map has its inverse (``*_to_lab``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from kinopt.core.errors import InvalidRequestError
from kinopt.core.vehicle import Array


class Frame(StrEnum):
    """``lab``: the lab's own axes (about the transform's origin, default the lab's); ``enu``: the same axes
    named as ROS does (x east, y north, z up); ``ned``: PX4's and MAVLink's local frame (x north, y east, z
    down)."""

    LAB = "lab"
    ENU = "enu"
    NED = "ned"


def wrap_angle(a: Array | float) -> Array:
    """Angles [rad] wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class FrameTransform:
    """Lab -> local frame (see the module docstring): ``frame`` the axes the results are in, ``origin_m`` (3,)
    the local origin in lab coordinates [m], ``rotation_rad`` local east axis -> lab x axis, counter-clockwise
    [rad]."""

    frame: Frame = Frame.LAB
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", Frame(self.frame))
        origin = np.asarray(self.origin_m, dtype=float).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise InvalidRequestError("must be 3 finite numbers (x, y, z) [m]", field="origin_m")
        object.__setattr__(self, "origin_m", (float(origin[0]), float(origin[1]), float(origin[2])))
        if not math.isfinite(self.rotation_rad):
            raise InvalidRequestError("must be finite", field="rotation_rad")

    @property
    def is_identity(self) -> bool:
        return self.frame is not Frame.NED and not any(self.origin_m) and self.rotation_rad == 0.0

    def _rotation(self, sign: float) -> Array:
        c, s = math.cos(sign * self.rotation_rad), math.sin(sign * self.rotation_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def _axes(self, q: Array) -> Array:
        """Local ENU-like vectors (..., 3) in the transform's axes (NED swaps x and y and flips z; an
        involution, so it is its own inverse)."""
        if self.frame is Frame.NED:
            return np.stack([q[..., 1], q[..., 0], -q[..., 2]], axis=-1)
        return q

    # --- lab -> local ----------------------------------------------------------------------------------------
    def vector(self, v: Array) -> Array:
        """Free vectors (..., 3) (velocity [m/s], acceleration [m/s^2]) in the local frame."""
        return self._axes(np.asarray(v, dtype=float) @ self._rotation(1.0).T)

    def position(self, p: Array) -> Array:
        """Positions (..., 3) [m] in the local frame."""
        return self.vector(np.asarray(p, dtype=float) - np.asarray(self.origin_m))

    def yaw(self, psi: Array) -> Array:
        """Yaw angles (...) [rad] in the local frame, wrapped to [-pi, pi)."""
        local = np.asarray(psi, dtype=float) + self.rotation_rad
        return wrap_angle(0.5 * np.pi - local if self.frame is Frame.NED else local)

    def yaw_rate(self, rate: Array) -> Array:
        """Yaw rates (...) [rad/s] in the local frame (clockwise positive in NED)."""
        r = np.asarray(rate, dtype=float)
        return -r if self.frame is Frame.NED else r.copy()

    # --- local -> lab ----------------------------------------------------------------------------------------
    def vector_to_lab(self, v: Array) -> Array:
        return self._axes(np.asarray(v, dtype=float)) @ self._rotation(-1.0).T

    def position_to_lab(self, p: Array) -> Array:
        return self.vector_to_lab(p) + np.asarray(self.origin_m)

    def yaw_to_lab(self, psi: Array) -> Array:
        local = np.asarray(psi, dtype=float)
        enu = 0.5 * np.pi - local if self.frame is Frame.NED else local
        return wrap_angle(enu - self.rotation_rad)

    def yaw_rate_to_lab(self, rate: Array) -> Array:
        return self.yaw_rate(rate)  # the sign flip is its own inverse
