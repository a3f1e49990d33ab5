"""Warm starts (ocp.warm_start): the plain plan slowed through a point keeps its path and caps its speed there."""

from __future__ import annotations

import numpy as np
import pytest

from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.ocp.warm_start import slowed_through


def straight_at_speed() -> Trajectory:
    """10 m along x: 2 s accelerating from rest at 0.5 m/s^2 to 1 m/s, then 1 m/s to the end."""
    t = np.linspace(0.0, 11.0, 221)
    v = np.minimum(0.5 * t, 1.0)
    x = np.where(t < 2.0, 0.25 * t**2, 1.0 + (t - 2.0))
    states = np.zeros((t.size, 6))
    states[:, 0], states[:, 5] = x, v
    controls = np.zeros((t.size, 3))
    controls[:, 2] = np.where(t < 2.0, 0.5, 0.0)
    return Trajectory(t, states, controls, ControlHold.LINEAR)


def test_the_speed_is_capped_at_the_point_and_the_path_is_kept():
    traj = straight_at_speed()
    slow = slowed_through(traj, 6.0, 0.6, 0.5)  # the point x = 5 m, passed at 1 m/s
    x_slow = float(np.interp(6.0, traj.times, traj.states[:, 0]))
    assert x_slow == pytest.approx(5.0)
    v_there = float(np.interp(x_slow, slow.states[:, 0], slow.states[:, 5]))
    assert v_there == pytest.approx(0.6, abs=1e-9)
    # The envelope: braking at 0.5 m/s^2 down to 0.6 m/s reaches 1 m/s 0.64 m before the point.
    v_before = float(np.interp(x_slow - 0.64, slow.states[:, 0], slow.states[:, 5]))
    assert v_before == pytest.approx(1.0, abs=0.02)
    grid = np.unique(np.append(np.linspace(0, 11, 401), 6.0))
    np.testing.assert_allclose(slow.states[:, 1:5], traj.state_at(grid)[:, 1:5], atol=1e-12)
    assert slow.states[-1, 0] == pytest.approx(traj.states[-1, 0])
    # Slower over about 1.3 m: about (2 * 0.64 / 0.8 - 1.28 / 1.0) = 0.32 s longer.
    assert slow.duration - traj.duration == pytest.approx(0.32, abs=0.02)
    # Where the cap does not bind the timing is unchanged: the first 2 s (accelerating) are the same.
    np.testing.assert_allclose(slow.times[slow.times <= 2.0], grid[slow.times <= 2.0])


def test_a_pass_already_slow_enough_is_unchanged():
    traj = straight_at_speed()
    slow = slowed_through(traj, 6.0, 1.5, 0.5)
    np.testing.assert_allclose(slow.times, np.unique(np.append(np.linspace(0.0, 11.0, 401), 6.0)))
    np.testing.assert_allclose(slow.states, traj.state_at(slow.times), atol=1e-12)
