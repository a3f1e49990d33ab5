"""EscapePlanner: safe-mode escape trajectories among moving obstacles."""

import numpy as np
import pytest

from kinopt.core.errors import NoSolutionFound
from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.planners.escape import EscapeOptions, EscapePlanner, hover_clear
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier

ROOM = Room((0, 0, 0), (10, 6, 3))
HORIZON = 4.0


def _three_moving() -> PlanningProblem:
    """Moving start (v = 0.8) among 3 moving obstacles (one growing); the goal is blocked for ever by a
    fourth that sits on it."""
    obs = (
        MovingObstacle.constant_velocity((6, 0.5, 1.5), (0, 0.6, 0), ROOM, radius=0.5),
        MovingObstacle.constant_velocity((9, 4, 1.5), (-0.7, 0, 0), ROOM, radius=0.4),
        MovingObstacle(
            (0.0, 5.0, 9.0), ((3, 5, 1), (3, 1, 2), (7, 1, 1)), size=(0.6, 0.6, 0.6), growth_rate=0.02
        ),
        MovingObstacle((0.0,), ((8, 3, 1.5),), radius=0.6),
    )
    return PlanningProblem(Scene(ROOM, moving=obs), (2, 3, 1.5, 0, 0, 0.8), GoalRegion((8, 3, 1.5), 0.3))


def _head_on() -> PlanningProblem:
    """Hovering start; a sphere comes straight at it along +x-axis at 0.8 m/s."""
    ob = MovingObstacle.constant_velocity((9, 3, 1.5), (-0.8, 0, 0), ROOM, radius=0.5)
    return PlanningProblem(Scene(ROOM, moving=(ob,)), (5, 3, 1.5, 0, 0, 0), GoalRegion((1, 3, 1.5), 0.3))


def _hovering_until(traj: Trajectory, t_end: float) -> Trajectory:
    """traj followed by hovering (zero controls) until t_end."""
    times = np.append(traj.times, t_end)
    states = np.vstack([traj.states, traj.states[-1:]])
    controls = np.vstack([traj.controls[:-1], np.zeros((2, 3))])
    return Trajectory(times, states, controls, ControlHold.ZERO_ORDER)


def _solve(pb: PlanningProblem, seed: int, options: EscapeOptions | None = None) -> Trajectory:
    return EscapePlanner(options).solve(pb, Termination.after(5), np.random.default_rng(seed), HORIZON)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_escape_among_moving_obstacles_is_safe_until_the_scene_horizon(seed):
    pb = _three_moving()
    traj = _solve(pb, seed)
    assert traj.hold is ControlHold.ZERO_ORDER
    assert traj.times[0] == 0.0 and traj.duration >= HORIZON - 1e-12
    np.testing.assert_array_equal(traj.states[0], pb.start_array)
    assert traj.states[-1, 5] == 0.0
    cert = Verifier(pb).verify(traj, goal=GoalRegion(tuple(traj.states[-1, :3]), 0.1))
    assert cert.collision_free and cert.min_clearance_m >= 0.0
    assert cert.max_bound_violation <= 1e-6
    assert cert.max_state_deviation_m < 1e-6
    horizon = pb.scene.horizon_s
    assert horizon > traj.duration  # the hover check matters here
    assert hover_clear(pb, traj.states[-1], traj.duration, horizon)
    # Independently: hovering on until after the horizon passes the verifier too.
    longer = _hovering_until(traj, horizon + 1.0)
    cert = Verifier(pb).verify(longer, goal=GoalRegion(tuple(traj.states[-1, :3]), 0.1))
    assert cert.collision_free and cert.max_bound_violation <= 1e-6


def test_an_obstacle_heading_at_a_hovering_start_forces_a_manoeuvre():
    pb = _head_on()
    # Brake-and-hover alone (no random candidates) is hit.
    with pytest.raises(NoSolutionFound):
        _solve(pb, 0, EscapeOptions(candidates=0))
    assert not hover_clear(pb, pb.start_array, 0.0, pb.scene.horizon_s)
    traj = _solve(pb, 0)
    moved = float(np.linalg.norm(traj.states[-1, :3] - traj.states[0, :3]))
    assert moved > 0.3
    cert = Verifier(pb).verify(traj)
    assert cert.collision_free and cert.max_bound_violation <= 1e-6
    assert traj.states[-1, 5] == 0.0
    assert hover_clear(pb, traj.states[-1], traj.duration, pb.scene.horizon_s)


def test_brake_and_hover_is_a_candidate():
    # Nothing moves towards the start: braking from 0.8 m/s in 1.6 s and hovering is valid on its own.
    ob = MovingObstacle.constant_velocity((8, 1, 1.5), (0, 0.5, 0), ROOM, radius=0.3)
    pb = PlanningProblem(Scene(ROOM, moving=(ob,)), (2, 3, 1.5, 0, 0, 0.8), GoalRegion((8, 3, 1.5), 0.3))
    traj = _solve(pb, 0, EscapeOptions(candidates=0))
    assert traj.duration == pytest.approx(HORIZON)
    assert traj.states[-1, 5] == 0.0
    np.testing.assert_allclose(traj.states[-1, :3], [2 + 0.8**2 / (2 * 0.5), 3, 1.5], atol=1e-9)
    cert = Verifier(pb).verify(traj)
    assert cert.collision_free and cert.max_bound_violation <= 1e-6


def test_same_seed_same_escape():
    pb = _three_moving()
    a, b = _solve(pb, 7), _solve(pb, 7)
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.controls, b.controls)
    c = _solve(pb, 8)
    assert a.states.shape != c.states.shape or not np.array_equal(a.states, c.states)


def test_eight_moving_obstacles_and_a_pillar():
    r = np.random.default_rng(1)
    obs = tuple(
        MovingObstacle.constant_velocity(
            tuple(r.uniform((1, 1, 0.5), (9, 5, 2.5))),
            tuple(r.uniform(-0.7, 0.7, 3)),
            ROOM,
            radius=float(r.uniform(0.3, 0.6)),
            growth_rate=0.02,
        )
        for _ in range(8)
    )
    pb = PlanningProblem(
        Scene(ROOM, (Box((5, 3, 1.5), (0.5, 0.5, 3)),), moving=obs),
        (2, 3, 1.5, 0, 0, 0.8),
        GoalRegion((8, 3, 1.5), 0.3),
    )
    for seed in range(3):
        traj = _solve(pb, seed)
        cert = Verifier(pb).verify(traj)
        assert cert.collision_free and cert.max_bound_violation <= 1e-6
        assert traj.duration >= HORIZON and traj.states[-1, 5] == 0.0
        assert hover_clear(pb, traj.states[-1], traj.duration, pb.scene.horizon_s)


def test_no_escape_raises():
    # A sphere that swallows the whole room within a second.
    ob = MovingObstacle((0.0, 1.0), ((5, 3, -20.0), (5, 3, 1.5)), radius=15.0)
    pb = PlanningProblem(Scene(ROOM, moving=(ob,)), (5, 3, 1.5, 0, 0, 0), GoalRegion((1, 3, 1.5), 0.3))
    with pytest.raises(NoSolutionFound):
        EscapePlanner(EscapeOptions(batches=1)).solve(
            pb, Termination.after(5), np.random.default_rng(0), HORIZON
        )


def test_hover_clear_windows():
    pb = _head_on()
    x = pb.start_array
    # The sphere (radius 0.5, from x = 9 at 0.8 m/s) reaches the body (radius 0.2) at x = 5.7 at t = 4.125 s.
    assert hover_clear(pb, x, 0.0, 3.9)
    assert not hover_clear(pb, x, 0.0, 4.3)
    # Once it has passed and left the room, the start is clear again.
    assert hover_clear(pb, x, 7.0, 20.0)
