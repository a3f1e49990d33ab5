"""The sampler: analytic cases, the verifier's own states at its fine steps, the model's acceleration, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinopt.core.errors import ErrorCode, InvalidRequestError
from kinopt.core.frames import Frame, FrameTransform
from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.setpoints import Setpoints, sample, sample_count
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Vehicle
from kinopt.core.verify import Verifier


def constant(u: tuple[float, float, float], duration: float, x0: tuple[float, ...]) -> Trajectory:
    """Two knots holding ``u`` (the states are not used by the sampler beyond the first)."""
    states = np.array([x0, x0], dtype=float)
    return Trajectory(np.array([0.0, duration]), states, np.array([u, u]), ControlHold.LINEAR)


def test_straight_acceleration_from_rest_is_analytic() -> None:
    traj = constant((0.0, 0.0, 0.5), 2.0, (1.0, 2.0, 1.5, 0.0, 0.0, 0.0))
    sp = sample(traj, 50.0)
    t = np.arange(101) / 50.0
    np.testing.assert_allclose(sp.times, t)
    np.testing.assert_allclose(sp.position[:, 0], 1.0 + 0.25 * t**2, atol=1e-12)
    np.testing.assert_allclose(sp.position[:, 1:], np.broadcast_to([2.0, 1.5], (101, 2)), atol=1e-12)
    np.testing.assert_allclose(sp.velocity[:, 0], 0.5 * t, atol=1e-12)
    np.testing.assert_allclose(sp.acceleration, np.broadcast_to([0.5, 0.0, 0.0], (101, 3)), atol=1e-12)
    np.testing.assert_allclose(sp.speed, 0.5 * t, atol=1e-12)


def test_level_turn_has_the_centripetal_acceleration() -> None:
    w, v = 0.4, 0.8
    traj = constant((w, 0.0, 0.0), 3.0, (0.0, 0.0, 1.0, 0.0, 0.0, v))
    sp = sample(traj, 20.0)
    t = sp.times
    r = v / w
    np.testing.assert_allclose(sp.position[:, 0], r * np.sin(w * t), atol=1e-8)
    np.testing.assert_allclose(sp.position[:, 1], r * (1 - np.cos(w * t)), atol=1e-8)
    np.testing.assert_allclose(sp.yaw, w * t, atol=1e-10)
    np.testing.assert_allclose(sp.yaw_rate, w)
    # the turn term alone: v * omega towards the centre (0, r)
    centre = np.array([0.0, r])
    inward = (centre - sp.position[:, :2]) / r
    np.testing.assert_allclose(sp.acceleration[:, :2], v * w * inward, atol=1e-8)
    np.testing.assert_allclose(sp.acceleration[:, 2], 0.0, atol=1e-12)


def test_acceleration_is_the_derivative_of_the_velocity() -> None:
    # turning, pitching and speeding up at once: every term of p''
    traj = constant((0.3, 0.2, 0.4), 2.0, (0.0, 0.0, 1.0, 0.5, -0.3, 0.2))
    sp = sample(traj, 1000.0)
    fd = np.gradient(sp.velocity, sp.times, axis=0)
    np.testing.assert_allclose(fd[2:-2], sp.acceleration[2:-2], atol=1e-6)
    fdp = np.gradient(sp.position, sp.times, axis=0)
    np.testing.assert_allclose(fdp[2:-2], sp.velocity[2:-2], atol=1e-6)
    assert np.max(np.abs(sp.acceleration)) > 0.1  # not trivially zero


def _random_trajectory(rng: np.random.Generator, hold: ControlHold, knots: int = 21) -> Trajectory:
    times = 0.1 * np.arange(knots)
    controls = rng.uniform(-1, 1, (knots, 3)) * [0.5, 0.5, 0.4]
    states = np.tile([1.0, 1.0, 1.5, 0.2, 0.0, 0.3], (knots, 1))
    return Trajectory(times, states, controls, hold)


@pytest.mark.parametrize("hold", list(ControlHold))
def test_samples_on_the_verifier_steps_are_its_states(hold: ControlHold, rng: np.random.Generator) -> None:
    traj = _random_trajectory(rng, hold)
    problem = PlanningProblem(
        Scene(Room((-20, -20, -20), (20, 20, 20))), tuple(traj.states[0]), GoalRegion((0, 0, 0), 1.0)
    )
    flown = Verifier(problem).fly(traj)  # 10 steps of 10 ms per 0.1 s interval
    sp = sample(traj, 100.0)
    np.testing.assert_allclose(sp.times, flown.times, atol=1e-12)
    np.testing.assert_allclose(sp.position, flown.states[:, :3], atol=1e-12)
    np.testing.assert_allclose(np.cos(sp.yaw - flown.states[:, 3]), 1.0, atol=1e-12)
    np.testing.assert_allclose(sp.pitch, flown.states[:, 4], atol=1e-12)
    np.testing.assert_allclose(sp.speed, flown.states[:, 5], atol=1e-12)
    # the controls as held: at a knot the zero-order hold's new row, the linear hold's value there
    np.testing.assert_allclose(sp.controls[::10][:-1], traj.controls[:-1], atol=1e-12)
    # between the verifier's steps (7 ms rate): still on the verified flight, to RK4's accuracy
    fine = sample(traj, 1000.0)
    assert len(fine) == 2001
    np.testing.assert_allclose(fine.position[::10], flown.states[:, :3], atol=1e-12)


def test_last_sample_is_the_end() -> None:
    traj = constant((0.0, 0.0, 0.5), 1.234, (0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    sp = sample(traj, 10.0, t0_s=5.0)
    assert len(sp) == sample_count(1.234, 10.0) == 14
    np.testing.assert_allclose(sp.times[-2:], [6.2, 6.234])
    np.testing.assert_allclose(sp.position[-1, 0], 0.25 * 1.234**2, atol=1e-12)


def test_broken_motor_yaw_drift_is_in_the_yaw_rate() -> None:
    vehicle = Vehicle()
    x0 = (0.0, 0.0, 1.0, 0.0, 0.0, 0.5)
    traj = Trajectory(np.array([0.0, 1.0]), np.array([x0, x0]), np.zeros((2, 3)), ControlHold.LINEAR, sign=-1)
    sp = sample(traj, 10.0, vehicle)
    np.testing.assert_allclose(sp.yaw_rate, -vehicle.broken.eps_psi)
    np.testing.assert_allclose(sp.yaw[-1], -vehicle.broken.eps_psi, atol=1e-12)
    assert sp.sign == -1


@pytest.mark.parametrize("rate", [0.0, -5.0, 1000.5, math.nan, math.inf])
def test_bad_rate_names_the_field(rate: float) -> None:
    traj = constant((0.0, 0.0, 0.5), 1.0, (0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    with pytest.raises(InvalidRequestError) as e:
        sample(traj, rate)
    assert e.value.field == "rate_hz"


def test_sample_limit_is_a_resource_limit() -> None:
    traj = constant((0.0, 0.0, 0.5), 10.0, (0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    assert len(sample(traj, 100.0, max_samples=1001)) == 1001
    with pytest.raises(InvalidRequestError) as e:
        sample(traj, 100.0, max_samples=1000)
    assert e.value.field == "rate_hz" and e.value.code is ErrorCode.RESOURCE_LIMIT


def test_frames_and_the_dict_round_trip(rng: np.random.Generator) -> None:
    sp = sample(_random_trajectory(rng, ControlHold.LINEAR), 50.0)
    t = FrameTransform(Frame.NED, (0.5, 0.2, 0.0), 0.3)
    ned = sp.in_frame(t)
    np.testing.assert_allclose(ned.position, t.position(sp.position))
    np.testing.assert_allclose(ned.acceleration, t.vector(sp.acceleration))
    np.testing.assert_allclose(ned.yaw_rate, -sp.yaw_rate)
    np.testing.assert_allclose(ned.lab_states(), sp.lab_states(), atol=1e-12)
    back = Setpoints.from_dict(ned.to_dict())
    assert back.transform == t and back.rate_hz == 50.0
    for name in ("times", "position", "velocity", "acceleration", "yaw", "controls"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ned, name))
