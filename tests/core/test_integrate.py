"""The verifier's flight (``fly_hold``): vectorised over the steps, the same RK4 steps as a loop of ``rk4_step``."""

import numpy as np
import pytest

from kinopt.core.integrate import fine_steps, fly_hold, fly_steps, rk4_step, rollout_constant
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import BrokenMotor, Vehicle

VEHICLE = Vehicle(broken=BrokenMotor(kappa=0.6, eps_psi=0.2))


def _loop(vehicle: Vehicle, traj: Trajectory, x0: np.ndarray, step_s: float) -> np.ndarray:
    """The reference: ``rk4_step`` on the full state, one step after another (no use of the model's structure)."""
    x = np.asarray(x0, dtype=float)
    out = [x]
    linear = traj.hold is ControlHold.LINEAR
    for k, n in enumerate(fine_steps(traj.times, step_s)):
        h = (traj.times[k + 1] - traj.times[k]) / n
        ua = traj.controls[k]
        ub = traj.controls[k + 1] if linear else ua
        for i in range(n):
            s0, s1 = i / n, (i + 1) / n
            u0, um, u1 = ua + (ub - ua) * s0, ua + (ub - ua) * 0.5 * (s0 + s1), ua + (ub - ua) * s1
            x = rk4_step(vehicle, x, u0, um, u1, h, traj.sign)
            out.append(x)
    return np.asarray(out)


def _random_trajectory(rng: np.random.Generator, hold: ControlHold, sign: int) -> Trajectory:
    n = 40
    times = np.concatenate(([0.0], np.cumsum(rng.uniform(0.01, 0.3, n - 1))))
    controls = rng.uniform(-1.0, 1.0, (n, 3)) * np.array([0.8, 0.5, 1.0])
    return Trajectory(times, np.zeros((n, 6)), controls, hold, sign=sign)


def test_f_does_not_depend_on_the_position_and_its_attitude_rows_not_on_the_state(rng):
    # fly_hold's vectorisation rests on these two facts of the model: a model that breaks them fails here.
    x = rng.uniform(-3, 3, (200, 6))
    u = rng.uniform(-1, 1, (200, 3))
    for sign in (0, 1, -1):
        f = VEHICLE.f(x, u, sign)
        moved = x.copy()
        moved[:, :3] = rng.uniform(-50, 50, (200, 3))
        np.testing.assert_array_equal(VEHICLE.f(moved, u, sign), f)
        other = rng.uniform(-3, 3, (200, 6))
        np.testing.assert_array_equal(VEHICLE.f(other, u, sign)[:, 3:], f[:, 3:])


@pytest.mark.parametrize("hold", [ControlHold.ZERO_ORDER, ControlHold.LINEAR])
@pytest.mark.parametrize("sign", [0, 1, -1])
def test_flight_equals_the_step_by_step_loop(rng, hold, sign):
    traj = _random_trajectory(rng, hold, sign)
    x0 = np.array([1.0, -2.0, 0.5, 0.3, -0.1, 0.4])
    times, states, controls, knots = fly_hold(VEHICLE, traj, x0, 0.01)
    ref = _loop(VEHICLE, traj, x0, 0.01)
    assert states.shape == ref.shape
    np.testing.assert_allclose(states, ref, rtol=0, atol=1e-12)
    assert len(knots) == len(traj.times)
    np.testing.assert_allclose(times[knots], traj.times, rtol=0, atol=1e-12)
    assert np.all(np.diff(times) > 0) and np.max(np.diff(times)) <= 0.01 + 1e-12
    # The controls applied at the end of every step, as held: the interval's own under a zero-order hold.
    if hold is ControlHold.LINEAR:
        np.testing.assert_allclose(controls, traj.control_at(times), rtol=0, atol=1e-12)
    else:
        interval = np.repeat(np.arange(len(traj.times) - 1), fine_steps(traj.times, 0.01))
        np.testing.assert_array_equal(controls[1:], traj.controls[interval])


def test_flight_of_a_turn_matches_the_closed_form():
    # Constant yaw rate, level, constant speed: a circle of radius v / omega (RK4 at 10 ms is far inside 1e-9 m).
    v, omega, T = 0.8, 0.5, 6.0
    times = np.linspace(0.0, T, 13)
    controls = np.tile([omega, 0.0, 0.0], (13, 1))
    traj = Trajectory(times, np.zeros((13, 6)), controls, ControlHold.ZERO_ORDER)
    t, x, _, _ = fly_hold(VEHICLE, traj, np.array([0, 0, 0, 0, 0, v]), 0.01)
    r = v / omega
    np.testing.assert_allclose(x[:, 0], r * np.sin(omega * t), atol=1e-9)
    np.testing.assert_allclose(x[:, 1], r * (1 - np.cos(omega * t)), atol=1e-9)
    np.testing.assert_allclose(x[:, 3], omega * t, atol=1e-12)


def test_steps_of_their_own_lengths_equal_the_loop(rng):
    # The steering's use: zero-order held controls, one step per knot; here with uneven steps, broken dynamics.
    h = rng.uniform(0.001, 0.05, 300)
    u = rng.uniform(-1, 1, (300, 3))
    x0 = np.array([0.0, 1.0, 2.0, -0.4, 0.2, 0.7])
    broken = Vehicle(broken=BrokenMotor(kappa=0.6, eps_psi=0.2), mode_sign=-1)
    ref = [x0]
    for k in range(300):
        ref.append(rk4_step(broken, ref[-1], u[k], u[k], u[k], h[k]))
    np.testing.assert_allclose(fly_steps(broken, x0, u, u, u, h), np.asarray(ref), rtol=0, atol=1e-12)


def test_batched_constant_rollouts_equal_the_loop(rng):
    # The samplers' propagation: a batch of states (4, 5) under constant controls, broken dynamics.
    x0 = rng.uniform(-1, 1, (4, 1, 6))
    u = rng.uniform(-1, 1, (1, 5, 3))
    out = rollout_constant(VEHICLE, x0, u, 0.05, 12, sign=1)
    assert out.shape == (13, 4, 5, 6)
    x = np.broadcast_to(x0, (4, 5, 6))
    for k in range(12):
        x = rk4_step(VEHICLE, x, u, u, u, 0.05, 1)
        np.testing.assert_allclose(out[k + 1], x, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[0], np.broadcast_to(x0, (4, 5, 6)))
