"""Trajectory: time stamps, states and controls, and how the controls are held between samples."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from kinopt.core.vehicle import Array


class ControlHold(StrEnum):
    """``zero_order``: controls[k] is held on [t_k, t_k+1) (sampler seeds).
    ``linear``: controls are linearly interpolated between samples (OCP results)."""

    ZERO_ORDER = "zero_order"
    LINEAR = "linear"


@dataclass(frozen=True, eq=False)
class Trajectory:
    """times: (n,) [s] from 0, increasing; states: (n, 6); controls: (n, 3); hold: see :class:`ControlHold`.

    With a zero-order hold the last control row is not applied (it repeats the previous one by convention).
    """

    times: Array
    states: Array
    controls: Array
    hold: ControlHold
    sign: int = 0  # dynamics switch the trajectory was planned under (0 intact, +-1 broken motor)

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=float)
        x = np.asarray(self.states, dtype=float)
        u = np.asarray(self.controls, dtype=float)
        n = t.shape[0]
        if t.ndim != 1 or n < 2 or x.shape != (n, 6) or u.shape != (n, 3):
            raise ValueError(f"inconsistent shapes times {t.shape}, states {x.shape}, controls {u.shape}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("times must be strictly increasing")
        for name, arr in (("times", t), ("states", x), ("controls", u)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def control_at(self, t: Array) -> Array:
        """Controls at times t (m,) -> (m, 3), as held."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.hold is ControlHold.LINEAR:
            return np.stack([np.interp(t, self.times, self.controls[:, j]) for j in range(3)], axis=-1)
        idx = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        return self.controls[idx]

    def state_at(self, t: Array) -> Array:
        """Linear interpolation of the stored states (for warm starts and plots; not the verified flight)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.stack([np.interp(t, self.times, self.states[:, j]) for j in range(6)], axis=-1)

    def to_dict(self) -> dict[str, object]:
        return {
            "times": self.times.tolist(),
            "states": self.states.tolist(),
            "controls": self.controls.tolist(),
            "control_hold": str(self.hold),
            "sign": self.sign,
        }
