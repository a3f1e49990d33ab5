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
