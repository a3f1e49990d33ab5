"""Warm starts that do not come from the sampler: the time-scaling ``retimed``."""

from __future__ import annotations

import numpy as np
import pytest

from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.ocp.warm_start import retimed


def _arc(speed: float = 1.0, omega: float = 0.2, duration: float = 5.0) -> Trajectory:
    """A level turn at constant speed [m/s] and turn rate [rad/s]: exact states at 0.01 s knots."""
    t = np.linspace(0.0, duration, 501)
    psi = omega * t
    r = speed / omega
    states = np.column_stack(
        [r * np.sin(psi), r * (1 - np.cos(psi)), np.ones_like(t), psi, 0 * t, 0 * t + speed]
    )
    controls = np.column_stack([0 * t + omega, 0 * t, 0 * t])
    return Trajectory(t, states, controls, ControlHold.LINEAR)


def test_a_cap_above_the_speed_changes_nothing() -> None:
    traj = _arc()
    out = retimed(traj, lambda t, _s: np.full_like(t, 2.0), step_s=0.01)
    assert out.duration == pytest.approx(traj.duration, rel=1e-9)
    np.testing.assert_allclose(out.state_at(traj.times), traj.states, atol=1e-9)
    np.testing.assert_allclose(out.control_at(traj.times), traj.controls, atol=1e-9)


def test_a_constant_cap_slows_the_same_path_and_scales_the_turn_rate() -> None:
    traj = _arc(speed=1.0, omega=0.2)
    out = retimed(traj, lambda t, _s: np.full_like(t, 0.6), step_s=0.01)
    assert out.duration == pytest.approx(traj.duration / 0.6, rel=1e-6)
    np.testing.assert_allclose(out.states[:, 5], 0.6)
    np.testing.assert_allclose(out.controls[:, 0], 0.2 * 0.6)  # the turn per metre is kept
    # The same points, each reached 1 / 0.6 times later.
    np.testing.assert_allclose(out.state_at(traj.times / 0.6)[:, :4], traj.states[:, :4], atol=1e-6)


def test_a_braking_cap_keeps_the_acceleration_within_its_slope() -> None:
    """cap(s) = sqrt(v_c^2 + 2 a |s - s_c|): the speed comes down to v_c at s_c and back, at most a."""
    traj = _arc(speed=1.0, omega=0.1, duration=8.0)
    a, v_c = 0.5, 0.3
    out = retimed(traj, lambda t, s: np.sqrt(v_c**2 + 2 * a * np.abs(s - 4.0)))
    assert np.min(out.states[:, 5]) == pytest.approx(v_c, abs=0.01)
    assert np.max(np.abs(out.controls[:, 2])) <= a * 1.01
    assert out.duration > traj.duration


def _room_problem(start_yaw: float, start_speed: float = 0.0):
    from kinopt.core.geometry.scene import Box, Room, Scene
    from kinopt.core.problem import GoalRegion, PlanningProblem

    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (Box((5.0, 3.0, 1.5), (0.2, 2.0, 3.0)),))
    start = (3.0, 3.0, 1.5, start_yaw, 0.0, start_speed)
    return PlanningProblem(scene, start, GoalRegion((8.0, 3.0, 2.0), 0.3))


@pytest.mark.parametrize(
    ("yaw", "expected"), [(0.0, 1.0), (np.pi, -1.0), (0.4 * np.pi, 1.0), (-0.6 * np.pi, -1.0)]
)
def test_from_rest_the_guide_takes_the_smaller_turn_onto_its_path(yaw: float, expected: float) -> None:
    """The model is symmetric under (psi, theta, v) -> (psi + pi, -theta, -v): facing away from the path, the
    guide flies it backwards, heading against the motion, pitch and speed negated."""
    from kinopt.core.geometry.grid import lower_bound
    from kinopt.core.verify import Verifier
    from kinopt.ocp.warm_start import flight_direction, guide_warm_start

    pb = _room_problem(yaw)
    path = lower_bound(pb).path
    assert flight_direction(pb, path) == expected
    g = guide_warm_start(pb, path)
    assert g.states[0, 3] == yaw and g.states[0, 5] == 0.0
    assert np.all(expected * g.states[1:, 5] >= 0.0) and np.max(np.abs(g.states[:, 5])) > 0.9
    # Heading against (or along) the motion, and the climb to the goal's height from the pitch's sign.
    d = np.diff(g.states[:, :3], axis=0)
    moving = np.linalg.norm(d[:, :2], axis=1) > 1e-4
    motion = np.arctan2(d[moving, 1], d[moving, 0])
    heading = g.states[1:][moving, 3] + (0.0 if expected > 0 else np.pi)
    assert np.max(np.abs((heading - motion + np.pi) % (2 * np.pi) - np.pi)) < 0.35
    climbing = d[:, 2] > 1e-3  # the goal is 0.5 m higher: pz' = v sin(theta) > 0 needs theta v > 0
    assert climbing.sum() > 10
    assert np.all(g.states[1:][climbing, 4] * g.states[1:][climbing, 5] > 0)
    # The first turn is the smaller one: at most a quarter turn.
    assert abs(g.states[1, 3] - yaw) <= 0.5 * np.pi + 0.3
    flown = Verifier(pb).fly(g)
    assert np.all(expected * flown.states[1:, 5] >= -1e-6)  # it flies the way it was built


def test_a_goal_yaw_counts_the_turn_off_the_path_too() -> None:
    """Facing 108 degrees away from the path at the start (backwards: a 72 degree turn) but with a goal yaw along
    the path's end (backwards it would end half a turn off): forwards is the smaller sum of both turns."""
    import dataclasses

    from kinopt.core.geometry.grid import lower_bound
    from kinopt.ocp.warm_start import flight_direction

    path = lower_bound(_room_problem(0.0)).path  # the grid path does not depend on the start yaw
    first = path[1] - path[0]
    pb = _room_problem(float(np.arctan2(first[1], first[0])) + 0.6 * np.pi)
    assert flight_direction(pb, path) == -1.0
    end = path[-1] - path[-2]
    aligned = dataclasses.replace(
        pb, goal=dataclasses.replace(pb.goal, yaw=float(np.arctan2(end[1], end[0])))
    )
    assert flight_direction(aligned, path) == 1.0


def test_a_moving_start_keeps_its_direction() -> None:
    from kinopt.core.geometry.grid import lower_bound
    from kinopt.ocp.warm_start import flight_direction

    for speed in (0.5, -0.5):
        pb = _room_problem(np.pi, speed)
        assert flight_direction(pb, lower_bound(pb).path) == np.sign(speed)
