"""OCPOptions: how the minimum-time OCP is transcribed and solved."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class OCPOptions:
    """intervals: number of collocation intervals (None: from the seed duration, ``seconds_per_interval``);
    clearance_margin_m: clearance demanded beyond the body [m]; goal_margin_m: goal ball shrink [m];
    bound_backoff: relative tightening of pitch/speed bounds; control_rate_weight: regularisation weight;
    energy_offset_b: Hsu's b in the time_energy cost; max_iter, tol: solver settings; solver: ``ipopt``
    (Hermite-Simpson collocation, the default) or ``fatrop`` (stage-structured multiple shooting, falling back
    to IPOPT when it fails)."""

    intervals: int | None = None
    seconds_per_interval: float = 0.3
    min_intervals: int = 20
    max_intervals: int = 150
    clearance_margin_m: float = 0.01
    goal_margin_m: float = 0.01
    bound_backoff: float = 1e-3
    control_rate_weight: float = 1e-3
    energy_offset_b: float = 1.0
    attitude_margin_rad: float = 0.005
    max_iter: int = 1000
    tol: float = 1e-6
    solver: str = "ipopt"

    def __post_init__(self) -> None:
        if self.solver not in ("ipopt", "fatrop"):
            raise ValueError(f"unknown OCP solver {self.solver!r}")

    def intervals_for(self, duration_s: float) -> int:
        if self.intervals is not None:
            return self.intervals
        # Rounded up to a multiple of 10 so that similar requests share one cached NLP.
        n = 10 * math.ceil(duration_s / self.seconds_per_interval / 10)
        return int(min(self.max_intervals, max(self.min_intervals, n)))
