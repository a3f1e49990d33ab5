"""Certificate: what the independent verifier (``core.verify``) established about one trajectory.

Its own module so that the answer format (and the SDK) can carry certificates without loading FCL.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Certificate:
    """What the verifier established about one trajectory.

    min_clearance_m: smallest signed distance body-to-scene over the fine samples (FCL and analytic) [m];
    required_clearance_m: the clearance the answer promised beyond the body (the plan's
    ``clearance_margin_m``) [m]; ``passed`` is False when ``min_clearance_m`` is below it;
    max_bound_violation: largest excess over any state or control bound, in that bound's unit;
    goal_error_m: distance of the final position outside the goal ball [m];
    final_speed_error: excess of the final speed over the goal's bound [m/s];
    final_attitude_error_rad: excess of the final yaw/pitch over the goal's tolerances [rad];
    max_state_deviation_m: largest distance between returned and re-flown positions at the knots [m]
    (yaw, pitch and speed are compared too, in rad and m/s, with the same tolerance).
    """

    passed: bool
    collision_free: bool
    min_clearance_m: float
    min_clearance_time_s: float
    max_bound_violation: float
    goal_error_m: float
    final_speed_error: float
    final_attitude_error_rad: float
    max_state_deviation_m: float
    step_s: float
    samples: int
    sign: int
    reason: str
    violation_times_s: tuple[
        float, ...
    ] = ()  # fine-sample times of clearance (below the required) or state-bound violations (<= 50)
    required_clearance_m: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return asdict(self)
