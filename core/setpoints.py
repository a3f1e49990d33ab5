"""Setpoints: a verified trajectory sampled at a fixed rate, as a flight stack consumes it.

:func:`sample` re-integrates the trajectory's controls exactly as held, with the verifier's RK4 at its step
(:func:`~kinopt.core.integrate.fly_hold`: the states at the fine steps are the verified ones, bit for bit), and
reaches each sample time by one more RK4 step from the fine state before it: no knot is interpolated. At every
sample the model gives the rest: the velocity and the rates are ``f(x, u, s)`` (the one definition of the
dynamics), the acceleration is the derivative of the velocity vector ``v d(psi, theta)``, turn terms included:

    p'' = v' d + v (psi' d_psi + theta' d_theta),   d = (cos psi cos theta, sin psi cos theta, sin theta)

Samples are at ``t0_s + k / rate_hz`` and, when the duration is not a whole number of periods, at its end too, so
a stream ends where the trajectory ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from kinopt.core.errors import ErrorCode, InvalidRequestError
from kinopt.core.frames import Frame, FrameTransform, wrap_angle
from kinopt.core.integrate import fly_hold, rk4_step
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array, Vehicle

MAX_RATE_HZ = 1000.0
DEFAULT_RATE_HZ = 50.0
DEFAULT_MAX_SAMPLES = 2_000_000  # 33 min at 1 kHz: about 300 MB of arrays
ARRAY_FIELDS = (
    "times",
    "position",
    "velocity",
    "acceleration",
    "yaw",
    "yaw_rate",
    "pitch",
    "speed",
    "controls",
)


@dataclass(frozen=True, eq=False)
class Setpoints:
    """m samples of a trajectory, in ``transform``'s frame.

    times (m,) [s] on the plan clock; position (m, 3) [m]; velocity (m, 3) [m/s]; acceleration (m, 3) [m/s^2];
    yaw (m,) [rad] in [-pi, pi); yaw_rate (m,) [rad/s]; pitch (m,) [rad] (nose up positive, as the model's
    theta, in every frame); speed (m,) [m/s] along the heading; controls (m, 3) the model's (omega [rad/s], alpha
    [rad/s], a [m/s^2]) as held at each sample (lab terms in every frame). ``rate_hz``: the sampling rate;
    ``sign``: the dynamics (0 intact, +-1 a broken motor); ``hold``: how the trajectory held its controls."""

    times: Array
    position: Array
    velocity: Array
    acceleration: Array
    yaw: Array
    yaw_rate: Array
    pitch: Array
    speed: Array
    controls: Array
    rate_hz: float
    transform: FrameTransform = field(default_factory=FrameTransform)
    sign: int = 0
    hold: ControlHold = ControlHold.LINEAR

    def __post_init__(self) -> None:
        m = np.asarray(self.times).shape[0]
        for name in ARRAY_FIELDS:
            arr = np.array(getattr(self, name), dtype=float)  # a copy: the caller's arrays stay theirs
            want = (m, 3) if name in ("position", "velocity", "acceleration", "controls") else (m,)
            if arr.shape != want:
                raise ValueError(f"{name} has shape {arr.shape}, expected {want}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @property
    def frame(self) -> Frame:
        return self.transform.frame

    def in_frame(self, transform: FrameTransform) -> Setpoints:
        """The same samples in another frame."""
        if transform == self.transform:
            return self
        lab = self._to_lab()
        if transform.is_identity:
            return replace(lab, transform=transform)
        return replace(
            lab,
            position=transform.position(lab.position),
            velocity=transform.vector(lab.velocity),
            acceleration=transform.vector(lab.acceleration),
            yaw=transform.yaw(lab.yaw),
            yaw_rate=transform.yaw_rate(lab.yaw_rate),
            transform=transform,
        )

    def _to_lab(self) -> Setpoints:
        t = self.transform
        if t.is_identity:
            return self
        return replace(
            self,
            position=t.position_to_lab(self.position),
            velocity=t.vector_to_lab(self.velocity),
            acceleration=t.vector_to_lab(self.acceleration),
            yaw=t.yaw_to_lab(self.yaw),
            yaw_rate=t.yaw_rate_to_lab(self.yaw_rate),
            transform=FrameTransform(),
        )

    def lab_states(self) -> Array:
        """The model's states (m, 6) (px, py, pz, psi, theta, v) in the lab frame."""
        lab = self._to_lab()
        return np.column_stack([lab.position, lab.yaw, lab.pitch, lab.speed])

    def to_dict(self) -> dict[str, object]:
        """JSON-ready columns (what ``GET /v1/jobs/{id}/setpoints?format=json`` answers): :meth:`header_dict`,
        then the arrays (:data:`ARRAY_FIELDS`)."""
        out = self.header_dict()
        out.update({name: getattr(self, name).tolist() for name in ARRAY_FIELDS})
        return out

    def header_dict(self) -> dict[str, object]:
        """The scalars of :meth:`to_dict` (frame, origin, rotation, rate, sign, control hold)."""
        t = self.transform
        return {
            "frame": str(t.frame),
            "origin_m": list(t.origin_m),
            "rotation_rad": t.rotation_rad,
            "rate_hz": self.rate_hz,
            "sign": self.sign,
            "control_hold": str(self.hold),
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> Setpoints:
        """The setpoints of :meth:`to_dict`'s form."""
        origin = np.asarray(data["origin_m"], dtype=float)
        transform = FrameTransform(
            Frame(str(data["frame"])),
            (float(origin[0]), float(origin[1]), float(origin[2])),
            float(data["rotation_rad"]),  # type: ignore[arg-type]
        )
        arrays = {name: np.asarray(data[name], dtype=float) for name in ARRAY_FIELDS}
        m = arrays["times"].shape[0]
        for name in ("position", "velocity", "acceleration", "controls"):
            arrays[name] = arrays[name].reshape(m, 3)
        return cls(
            **arrays,
            rate_hz=float(data["rate_hz"]),  # type: ignore[arg-type]
            transform=transform,
            sign=int(data.get("sign", 0)),  # type: ignore[call-overload]
            hold=ControlHold(str(data.get("control_hold", ControlHold.LINEAR))),
        )


def check_rate(rate_hz: float) -> float:
    """``rate_hz`` as a float in (0, :data:`MAX_RATE_HZ`], else ``InvalidRequestError`` naming it."""
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and 0.0 < rate_hz <= MAX_RATE_HZ):
        raise InvalidRequestError(f"must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}", field="rate_hz")
    return float(rate_hz)


def sample_count(duration_s: float, rate_hz: float) -> int:
    """How many samples :func:`sample` takes of a trajectory of ``duration_s`` [s] at ``rate_hz``."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    return n + (1 if (n - 1) / rate_hz < duration_s - 1e-9 else 0)


def sample_times(duration_s: float, rate_hz: float) -> Array:
    """Sample times (m,) [s] from 0: every period, and the end (see :func:`sample_count`)."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    t = np.arange(n, dtype=float) / rate_hz
    t = t[t <= duration_s]
    return np.append(t, duration_s) if t[-1] < duration_s - 1e-9 else t


def _direction_terms(psi: Array, theta: Array) -> tuple[Array, Array, Array]:
    """The heading d (m, 3) and its derivatives by psi and by theta (m, 3 each)."""
    cp, sp, ct, st = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta)
    zero = np.zeros_like(psi)
    d = np.column_stack([cp * ct, sp * ct, st])
    d_psi = np.column_stack([-sp * ct, cp * ct, zero])
    d_theta = np.column_stack([-cp * st, -sp * st, ct])
    return d, d_psi, d_theta


def sample(
    traj: Trajectory,
    rate_hz: float = DEFAULT_RATE_HZ,
    vehicle: Vehicle | None = None,
    start: Array | None = None,
    t0_s: float = 0.0,
    step_s: float = 0.01,
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> Setpoints:
    """``traj`` sampled at ``rate_hz`` (see the module docstring), in the lab frame.

    ``vehicle``: the dynamics' parameters (a broken motor's yaw drift; default :class:`Vehicle`); ``start``
    (6,): the state the flight begins in (default the trajectory's first); ``t0_s``: where the trajectory's t = 0
    lies on the plan clock [s] (a branch's crossing, a replan's start); ``step_s``: the verifier's RK4 step [s].
    Raises ``InvalidRequestError`` for a rate outside (0, 1000] Hz (field ``rate_hz``) or more than
    ``max_samples`` samples (code ``resource_limit``)."""
    rate = check_rate(rate_hz)
    duration = traj.duration
    count = sample_count(duration, rate)
    if count > max_samples:
        raise InvalidRequestError(
            f"{duration:.3f} s at {rate:g} Hz is {count} samples, above the limit of {max_samples}",
            field="rate_hz",
            code=ErrorCode.RESOURCE_LIMIT,
        )
    vehicle = vehicle or Vehicle()
    x0 = np.asarray(traj.states[0] if start is None else start, dtype=float)
    fine_t, fine_x, _, knots = fly_hold(vehicle, traj, x0, step_s)

    t = traj.times[0] + sample_times(duration, rate)
    # The fine step each sample lies in (a sample within 1 ns of a step's start: that step, so that a sample on
    # a knot takes the next interval's controls whatever the rounding), and the control interval of that step.
    i = np.clip(np.searchsorted(fine_t, t + 1e-9, side="right") - 1, 0, len(fine_t) - 2)
    k = np.clip(np.searchsorted(knots, i, side="right") - 1, 0, len(traj.times) - 2)
    h = t - fine_t[i]
    u_lo = traj.controls[k]
    if traj.hold is ControlHold.LINEAR:
        t_k, span = traj.times[k], traj.times[k + 1] - traj.times[k]
        slope = (traj.controls[k + 1] - u_lo) / span[:, None]

        def held(at: Array) -> Array:
            return u_lo + slope * (at - t_k)[:, None]

        u0, um, u1 = held(fine_t[i]), held(fine_t[i] + 0.5 * h), held(t)
    else:
        u0 = um = u1 = u_lo
    x = rk4_step(vehicle, fine_x[i], u0, um, u1, h, traj.sign)
    x[:, 3] = wrap_angle(x[:, 3])

    xdot = vehicle.f(x, u1, traj.sign)
    d, d_psi, d_theta = _direction_terms(x[:, 3], x[:, 4])
    v = x[:, 5:6]
    accel = xdot[:, 5:6] * d + v * (xdot[:, 3:4] * d_psi + xdot[:, 4:5] * d_theta)
    return Setpoints(
        times=t0_s + (t - traj.times[0]),
        position=x[:, :3],
        velocity=xdot[:, :3],
        acceleration=accel,
        yaw=x[:, 3],
        yaw_rate=xdot[:, 3],
        pitch=x[:, 4],
        speed=x[:, 5],
        controls=u1,
        rate_hz=rate,
        sign=traj.sign,
        hold=traj.hold,
    )
