import dataclasses

import numpy as np
import pytest

from kinopt.core.integrate import rollout_constant
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.planners.steering import StateSteering, heading
from kinopt.core.problem import GoalRegion
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier
from tests.conftest import open_room_problem


def _as_trajectory(seg):
    return Trajectory(
        seg.times, seg.states, np.vstack([seg.controls, seg.controls[-1:]]), ControlHold.ZERO_ORDER
    )


def _check_segment(pb, seg, x0, x1):
    b = pb.vehicle.bounds
    assert np.all(np.abs(seg.controls) <= b.control_max)
    assert np.all(np.abs(seg.states[:, 4]) <= b.theta_max) and np.all(np.abs(seg.states[:, 5]) <= b.speed_max)
    assert seg.end_error < 1e-6
    np.testing.assert_array_equal(seg.states[0], x0)
    # The verifier re-flies the zero-order-hold controls at 10 ms from x0 and lands on x1.
    goal = GoalRegion(tuple(x1[:3]), 1e-3)
    cert = Verifier(pb).verify(_as_trajectory(seg), start=x0, goal=goal)
    assert cert.passed, cert.reason


def test_steering_respects_every_bound_or_reports_failure(rng):
    pb = open_room_problem()
    st = StateSteering(pb)
    umax = pb.vehicle.bounds.control_max
    found = 0
    for k in range(40):
        x0 = np.array(
            [*rng.uniform([2, 1, 0.8], [6, 3, 2.2]), rng.uniform(-np.pi, np.pi), 0.0, rng.uniform(0, 1)]
        )
        if k % 4 == 0:
            x0[5] = 0.0
        # The end state of an admissible flight from x0 (so a connection exists) or a random state.
        u = rng.uniform(-0.8, 0.8, size=3) * umax
        x1 = rollout_constant(pb.vehicle, x0, u, 0.1, int(rng.integers(5, 25)))[-1]
        if k % 2:
            x1 = np.array([*rng.uniform([2, 1, 0.8], [9, 3, 2.2]), rng.uniform(-np.pi, np.pi), 0.2, 0.5])
        if pb.body_clearance(x1) < 0.05 or abs(x1[4]) > 1.0 or not (0 <= x1[5] <= 1):
            continue
        seg = st.steer(x0, x1)
        if seg is not None:
            found += 1
            _check_segment(pb, seg, x0, x1)
    assert found >= 8


def test_steering_rejects_what_the_bounds_forbid():
    pb = open_room_problem()
    st = StateSteering(pb)
    x0 = np.array([3.0, 2.0, 1.5, 0.0, 0.0, 1.0])
    # A U-turn within 0.5 m at full speed needs |omega| far above pi/6.
    assert st.steer(x0, np.array([3.5, 2.0, 1.5, np.pi, 0.0, 1.0])) is None
    # A speed above the bound, and a negative speed, are refused outright.
    assert st.steer(x0, np.array([5.0, 2.0, 1.5, 0.0, 0.0, 1.5])) is None
    assert st.steer(x0, np.array([5.0, 2.0, 1.5, 0.0, 0.0, -0.5])) is None
    # Into the wall.
    assert st.steer(x0, np.array([11.9, 2.0, 1.5, 0.0, 0.0, 1.0])) is None


def test_rest_to_rest_matches_the_start_heading_and_lands():
    pb = open_room_problem()
    st = StateSteering(pb)
    x0 = np.array([1.0, 2.0, 1.5, 0.3, 0.0, 0.0])
    x1 = np.array([4.0, 2.8, 1.8, 0.3, 0.0, 0.0])
    seg = st.steer(x0, x1)
    assert seg is not None
    _check_segment(pb, seg, x0, x1)
    # Straight rest-to-rest over 3.2 m takes at least 2 sqrt(L / a) s.
    assert seg.duration >= 2 * np.sqrt(np.linalg.norm(x1[:3] - x0[:3]) / 0.5) - 1e-9


@pytest.mark.parametrize("v0", [0.4, 0.7])
def test_interpolation_is_locally_bounded_and_acceleration_compliant(v0):
    """Caron et al.: for states drawn ever closer along an admissible trajectory (controls strictly inside the
    bounds), steering succeeds, its controls stay within the bounds, its excursion shrinks with the gap, and
    its controls approach the trajectory's."""
    pb = open_room_problem()
    st = StateSteering(pb)
    u_ref = np.array([0.25, 0.05, 0.05])
    x0 = np.array([2.0, 2.0, 1.2, 0.1, 0.0, v0])
    ref = rollout_constant(pb.vehicle, x0, u_ref, 0.01, 300)  # 3 s, 10 ms samples
    excursions, control_err = [], []
    for gap_s in (2.0, 1.0, 0.5, 0.25):
        x1 = ref[int(round(gap_s / 0.01))]
        seg = st.steer(x0, x1)
        assert seg is not None, gap_s
        _check_segment(pb, seg, x0, x1)
        excursions.append(float(np.max(np.linalg.norm(seg.states[:, :3] - x0[:3], axis=1))))
        control_err.append(float(np.max(np.abs(seg.controls - u_ref))))
        d = heading(x0[3], x0[4])
        assert np.all(seg.states[:, :3] @ d - x0[:3] @ d >= -1e-9)  # never flies backwards
    assert all(a > b for a, b in zip(excursions, excursions[1:], strict=False))
    assert excursions[-1] <= 1.05 * 0.25 * pb.vehicle.bounds.speed_max + 1e-9
    assert control_err[-1] <= control_err[0] + 1e-9
    assert control_err[-1] < 0.5 * float(np.min(pb.vehicle.bounds.control_max))


@pytest.mark.parametrize("sign", [1, -1])
def test_under_a_broken_motor_the_commands_cancel_its_yaw_drift(sign):
    # psi' = omega + s eps_psi: a straight flight must command omega = -s eps_psi, or RK4 drifts off the path
    # and the end correction cannot land (the sampler then searched 20 - 30 s for a 4 m broken-motor seed).
    pb0 = open_room_problem()
    pb = dataclasses.replace(pb0, vehicle=dataclasses.replace(pb0.vehicle, mode_sign=sign))
    bias = sign * pb.vehicle.broken.eps_psi
    assert bias != 0 and pb.vehicle.yaw_bias() == bias
    x0 = np.array([2.0, 2.0, 1.5, 0.0, 0.0, 0.6])
    x1 = np.array([5.0, 2.0, 1.5, 0.0, 0.0, 0.6])
    seg = StateSteering(pb).steer(x0, x1)
    assert seg is not None and seg.end_error < 1e-6
    np.testing.assert_allclose(seg.controls[:, 0], -bias, atol=1e-9)
    traj = Trajectory(
        seg.times, seg.states, np.vstack([seg.controls, seg.controls[-1:]]), ControlHold.ZERO_ORDER, sign=sign
    )
    cert = Verifier(pb).verify(traj, start=x0, goal=GoalRegion(tuple(x1[:3]), 1e-3))
    assert cert.passed, cert.reason
    # The tree planners' heading heuristic: aligned with the target, only the drift is cancelled.
    u = RRTPlanner().towards(pb, x0, x1)
    assert u[0] == pytest.approx(-bias)
    assert RRTPlanner().towards(pb, x0, np.array([0.0, 2.0, 1.5]), reverse=True)[0] == pytest.approx(-bias)
