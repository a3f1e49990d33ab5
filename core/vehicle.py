"""The vehicle: state, controls, bounds, body and the one definition of the dynamics.

State ``x = (px, py, pz, psi, theta, v)`` [m, m, m, rad, rad, m/s]; control ``u = (omega, alpha, a)``
[rad/s, rad/s, m/s^2]. ``f(x, u, s)`` with ``s = 0`` intact and ``s = +1 / -1`` after a motor is lost:

    px' = v cos(psi) cos(theta)      py' = v sin(psi) cos(theta)      pz' = v sin(theta)
    psi' = omega + s * eps_psi       theta' = alpha                   v' = a

(The mini-project prints ``py' = v sin(psi) sin(theta)``: a typo; ``|p'| = |v|`` only holds with cos(theta).)

:func:`derivative_terms` is written once against an abstract ``cos``/``sin`` so the same expression serves the
NumPy sampler and verifier (:func:`dynamics`, vectorised over leading axes) and the CasADi OCP (``ocp.model``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import InvalidBoundsError

STATE_DIM = 6
CONTROL_DIM = 3
STATE_NAMES = ("px", "py", "pz", "psi", "theta", "v")
CONTROL_NAMES = ("omega", "alpha", "a")

Array = NDArray[np.float64]
IndexArray = NDArray[np.intp]
"""Integer index arrays: positions into an ``Array`` (fancy indexing), never values."""


def derivative_terms(
    x: Sequence[Any],
    u: Sequence[Any],
    sign: Any,
    eps_psi: Any,
    cos: Callable[[Any], Any],
    sin: Callable[[Any], Any],
) -> tuple[Any, ...]:
    """The six components of ``f(x, u, s)``, for any algebra that has ``cos``, ``sin``, ``*`` and ``+``."""
    _px, _py, _pz, psi, theta, v = x[0], x[1], x[2], x[3], x[4], x[5]
    omega, alpha, a = u[0], u[1], u[2]
    ct = cos(theta)
    return (
        v * cos(psi) * ct,
        v * sin(psi) * ct,
        v * sin(theta),
        omega + sign * eps_psi,
        alpha,
        a,
    )


def dynamics(x: Array, u: Array, sign: float = 0.0, eps_psi: float = 0.0) -> Array:
    """``f(x, u, s)`` on NumPy arrays.

    x: (..., 6) states, u: (..., 3) controls (broadcast against x). Returns (..., 6) time derivatives.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    terms = derivative_terms(
        [x[..., i] for i in range(STATE_DIM)],
        [u[..., i] for i in range(CONTROL_DIM)],
        sign,
        eps_psi,
        np.cos,
        np.sin,
    )
    out = np.empty(np.broadcast_shapes(x.shape[:-1], u.shape[:-1]) + (STATE_DIM,))
    for i, t in enumerate(terms):
        out[..., i] = t  # assignment broadcasts; far cheaper than np.stack of broadcast views
    return out


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise InvalidBoundsError(f"must be a finite positive number, got {value!r}", field=f"vehicle.{name}")


@dataclass(frozen=True)
class Bounds:
    """Symmetric bounds: ``|omega| <= omega_max`` [rad/s], ``|alpha| <= alpha_max`` [rad/s],
    ``|a| <= accel_max`` [m/s^2], ``|theta| <= theta_max`` [rad], ``|v| <= speed_max`` [m/s]."""

    omega_max: float = math.pi / 6
    alpha_max: float = math.pi / 6
    accel_max: float = 0.5
    theta_max: float = math.pi / 3
    speed_max: float = 1.0

    def __post_init__(self) -> None:
        for name in ("omega_max", "alpha_max", "accel_max", "theta_max", "speed_max"):
            _check_positive(name, getattr(self, name))
        if self.theta_max >= math.pi / 2:
            # At |theta| = pi/2 the heading is undefined and cos(theta) changes sign: not this model.
            raise InvalidBoundsError("must be below pi/2", field="vehicle.theta_max")

    @property
    def control_max(self) -> Array:
        """(3,) control magnitudes (omega_max, alpha_max, accel_max)."""
        return np.array([self.omega_max, self.alpha_max, self.accel_max])


@dataclass(frozen=True)
class BrokenMotor:
    """A motor lost to a rope strike: speed bound scaled by ``kappa``, yaw drift ``sign * eps_psi`` [rad/s]."""

    kappa: float = 0.6
    eps_psi: float = 0.2

    def __post_init__(self) -> None:
        if not (0.0 < self.kappa <= 1.0):
            raise InvalidBoundsError("must be in (0, 1]", field="vehicle.broken.kappa")
        if not (math.isfinite(self.eps_psi) and self.eps_psi >= 0.0):
            raise InvalidBoundsError("must be finite and >= 0", field="vehicle.broken.eps_psi")


@dataclass(frozen=True)
class Body:
    """The body as a union of spheres (CHOMP-style).

    offsets: (n, 3) sphere centres in the body frame [m] (x forward along the heading, z up);
    radii: (n,) [m]. The default is one sphere of radius 0.2 m at the origin.
    """

    offsets: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)
    radii: tuple[float, ...] = (0.2,)

    def __post_init__(self) -> None:
        if len(self.offsets) != len(self.radii) or not self.radii:
            raise InvalidBoundsError(
                "offsets and radii must be non-empty and of equal length", field="vehicle.body"
            )
        for i, r in enumerate(self.radii):
            if not (math.isfinite(r) and r > 0):
                raise InvalidBoundsError("must be positive", field=f"vehicle.body.radii.{i}")

    @property
    def offsets_array(self) -> Array:
        return np.asarray(self.offsets, dtype=float).reshape(-1, 3)

    @property
    def radii_array(self) -> Array:
        return np.asarray(self.radii, dtype=float)

    @property
    def bounding_radius(self) -> float:
        """Radius of a sphere about the origin that contains the whole body [m]."""
        return float(np.max(np.linalg.norm(self.offsets_array, axis=1) + self.radii_array))

    def extent_m(self, theta_max: float) -> Array:
        """(3,) how far the body reaches from its reference point along the world x, y and z axes [m], over
        every heading and every pitch ``|theta| <= theta_max`` [rad]. Horizontally a sphere reaches its offset's
        length plus its radius (the heading is free); vertically ``max |o_x sin(theta) + o_z cos(theta)| + r``
        (the body's left axis stays horizontal, ``sphere_centers``), at the interval's ends or where the offset
        points straight up or down."""
        off, r = self.offsets_array, self.radii_array
        horizontal = float(np.max(np.linalg.norm(off, axis=1) + r))
        # o_x sin(theta) + o_z cos(theta) = R sin(theta + phi): extreme at theta = pi/2 - phi + k pi.
        phi = np.arctan2(off[:, 2], off[:, 0])
        k = np.arange(-2, 3)
        crit = np.pi / 2 - phi[:, None] + k[None, :] * np.pi
        th = np.concatenate([np.tile([-theta_max, theta_max], (len(r), 1)), crit], axis=1)
        inside = np.abs(th) <= theta_max
        reach = np.abs(off[:, 0, None] * np.sin(th) + off[:, 2, None] * np.cos(th))
        vertical = float(np.max(np.max(np.where(inside, reach, 0.0), axis=1) + r))
        return np.array([horizontal, horizontal, vertical])

    @property
    def inner_radius(self) -> float:
        """Radius of the largest ball about the origin that the body always contains [m] (0 if none):
        whatever the attitude, obstacles must stay at least this far from the body's centre."""
        return float(max(0.0, np.max(self.radii_array - np.linalg.norm(self.offsets_array, axis=1))))

    @property
    def is_single_centered_sphere(self) -> bool:
        return len(self.radii) == 1 and not np.any(self.offsets_array)

    def sphere_centers(self, states: Array) -> Array:
        """World centres of the body spheres. states: (..., 6) -> (..., n, 3) [m]."""
        states = np.asarray(states, dtype=float)
        pos = states[..., None, 0:3]
        if self.is_single_centered_sphere:
            return pos
        psi, theta = states[..., 3], states[..., 4]
        cp, sp, ct, st = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta)
        # Body axes in the world: forward (heading and pitch), left (horizontal), up.
        fwd = np.stack([cp * ct, sp * ct, st], axis=-1)
        left = np.stack([-sp, cp, np.zeros_like(cp)], axis=-1)
        up = np.cross(fwd, left)
        off = self.offsets_array
        return (
            pos
            + off[:, 0, None] * fwd[..., None, :]
            + off[:, 1, None] * left[..., None, :]
            + off[:, 2, None] * up[..., None, :]
        )


@dataclass(frozen=True)
class Vehicle:
    """Bounds, body and broken-motor parameters: everything the planners need about the drone."""

    bounds: Bounds = field(default_factory=Bounds)
    body: Body = field(default_factory=Body)
    broken: BrokenMotor = field(default_factory=BrokenMotor)
    # The dynamics used when a call names no sign: 0 intact; +-1 a vehicle that has lost a motor (the
    # samplers plan broken-motor branches with such a vehicle, unchanged).
    mode_sign: int = 0

    def _sign(self, sign: int | None) -> int:
        return self.mode_sign if sign is None else sign

    def speed_max(self, sign: int | None = None) -> float:
        """Speed bound [m/s] for the intact (sign 0) or broken (sign +-1) vehicle."""
        return self.bounds.speed_max * (self.broken.kappa if self._sign(sign) else 1.0)

    def eps_psi(self, sign: int | None = None) -> float:
        return self.broken.eps_psi if self._sign(sign) else 0.0

    def yaw_bias(self, sign: int | None = None) -> float:
        """``s * eps_psi`` [rad/s]: what the dynamics add to the commanded yaw rate (``psi' = omega + bias``)."""
        s = self._sign(sign)
        return s * self.eps_psi(s)

    def f(self, x: Array, u: Array, sign: int | None = None) -> Array:
        """NumPy ``f(x, u, s)``: (..., 6), (..., 3) -> (..., 6)."""
        s = self._sign(sign)
        return dynamics(x, u, float(s), self.eps_psi(s))

    def speed_limit(self, t: Array, entry_speed: float, sign: int | None = None) -> Array:
        """Speed bound [m/s] at times ``t`` (...) [s] after the start of a trajectory that begins at speed
        ``entry_speed`` [m/s].

        Intact: ``v_max``. Broken: ``kappa v_max``, except that a drone faster than that when its motor goes
        (a strike at speed) cannot shed the excess at once: the bound starts at its speed (at most ``v_max``) and
        comes down at the full deceleration, ``max(kappa v_max, min(|entry|, v_max) - accel_max t)``. Since
        ``v' = a`` with ``|a| <= accel_max``, that is the fastest any control can slow it: the only feasible
        speed profile above ``kappa v_max`` is full braking. From at or below ``kappa v_max`` (every planned
        branch) the bound is ``kappa v_max`` throughout. The OCP (``ocp.recovery``), the escape planner and the
        verifier all use this rule."""
        t = np.asarray(t, dtype=float)
        v_sustained = self.speed_max(sign)
        if not self._sign(sign):
            return np.full(t.shape, v_sustained)
        entry = min(abs(float(entry_speed)), self.bounds.speed_max)
        return np.maximum(v_sustained, entry - self.bounds.accel_max * np.maximum(t, 0.0))

    def state_violation(
        self, states: Array, sign: int | None = None, speed_max: Array | float | None = None
    ) -> Array:
        """How far each state exceeds the pitch and speed bounds (0 when inside). (..., 6) -> (...).
        ``speed_max``: the speed bound per state (broadcast; default :meth:`speed_max` of the sign), for the
        time-varying bound of :meth:`speed_limit`."""
        sign = self._sign(sign)
        states = np.asarray(states, dtype=float)
        th = np.abs(states[..., 4]) - self.bounds.theta_max
        limit = self.speed_max(sign) if speed_max is None else speed_max
        sp = np.abs(states[..., 5]) - limit
        return np.maximum(np.maximum(th, sp), 0.0)

    def control_violation(self, controls: Array) -> Array:
        """How far each control exceeds its bound (0 when inside). (..., 3) -> (...)."""
        over = np.abs(np.asarray(controls, dtype=float)) - self.bounds.control_max
        return np.maximum(np.max(over, axis=-1), 0.0)
