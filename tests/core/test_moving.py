"""MovingObstacle geometry in time, the scene's time-aware clearance and the verifier against moving obstacles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinopt.core.errors import InvalidSceneError
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Box, Room, Scene, Sphere
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier

ROOM = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))


def straight_line(speed: float = 1.0, duration: float = 8.0) -> Trajectory:
    """Constant speed along +x from (1, 3, 1.5): ZOH with zero controls, states exact."""
    t = np.linspace(0.0, duration, 81)
    x = np.zeros((t.size, 6))
    x[:, 0] = 1.0 + speed * t
    x[:, 1], x[:, 2], x[:, 5] = 3.0, 1.5, speed
    return Trajectory(t, x, np.zeros((t.size, 3)), ControlHold.ZERO_ORDER)


def problem_with(*moving: MovingObstacle, static: tuple[Box | Sphere, ...] = ()) -> PlanningProblem:
    return PlanningProblem(
        Scene(ROOM, static, moving=moving), (1.0, 3.0, 1.5, 0.0, 0.0, 1.0), GoalRegion((9.0, 3.0, 1.5), 0.3)
    )


def test_piecewise_linear_position_hold_before_and_after() -> None:
    ob = MovingObstacle((1.0, 3.0, 4.0), ((0, 0, 1), (2, 0, 1), (2, 3, 1)), radius=0.5)
    c = ob.center_at(np.array([0.0, 1.0, 2.0, 3.5, 4.0, 9.0]))
    np.testing.assert_allclose(c[:, 0], [0, 0, 1, 2, 2, 2])
    np.testing.assert_allclose(c[:, 1], [0, 0, 0, 1.5, 3, 3])
    assert ob.max_speed == pytest.approx(3.0)
    assert bool(ob.present(100.0))


def test_growth_is_rate_times_distance_covered() -> None:
    # Constant velocity 0.5 m/s from t0 = 2: growth xi * speed * (t - t0), frozen once it holds.
    ob = MovingObstacle.constant_velocity(
        (1, 1, 1), (0.5, 0, 0), ROOM, t0=2.0, until_s=6.0, radius=0.3, growth_rate=0.2
    )
    np.testing.assert_allclose(ob.growth_at(np.array([0.0, 2.0, 4.0, 6.0, 8.0])), [0, 0, 0.2, 0.4, 0.4])
    d = ob.signed_distance(np.array([[3.0, 3.0, 1.0]]), 6.0)  # centre (3, 1, 1) at t = 6
    assert float(d[0]) == pytest.approx(2.0 - 0.3 - 0.4)


def test_velocity_shorthand_leaves_the_room() -> None:
    ob = MovingObstacle.constant_velocity((5, 0.5, 1.5), (0, 1.0, 0), ROOM, radius=0.4)
    assert ob.after is AfterLast.LEAVE
    assert ob.end_time == pytest.approx(6.0 + 0.4 - 0.5)
    assert np.isinf(ob.signed_distance(np.array([[5.0, 5.0, 1.5]]), ob.end_time + 0.1)[0])
    # 0.1 s before it has gone its centre is at y = 6.3, 0.4 m from (5, 5.9, 1.5): touching.
    assert float(ob.signed_distance(np.array([[5.0, 5.9, 1.5]]), ob.end_time - 0.1)[0]) == pytest.approx(0.0)


def test_box_distance_and_shift() -> None:
    ob = MovingObstacle((0.0, 10.0), ((2, 3, 1.5), (8, 3, 1.5)), size=(1.0, 2.0, 2.0))
    p = np.array([[5.0, 3.0, 1.5]])
    assert float(ob.signed_distance(p, 5.0)[0]) == pytest.approx(-0.5)  # centre at x = 5
    assert float(ob.signed_distance(p, 0.0)[0]) == pytest.approx(2.5)
    assert float(ob.shifted(5.0).signed_distance(p, 0.0)[0]) == pytest.approx(-0.5)


def test_bad_waypoints_name_the_field() -> None:
    with pytest.raises(InvalidSceneError) as err:
        MovingObstacle((0.0, 0.0), ((0, 0, 0), (1, 0, 0)), radius=0.2)
    assert err.value.field == "waypoints"
    with pytest.raises(InvalidSceneError) as err:
        MovingObstacle((0.0,), ((0, 0, 0),), radius=0.2, size=(1, 1, 1))
    assert err.value.field == "shape"


def test_scene_clearance_static_versus_at_time() -> None:
    ob = MovingObstacle((0.0, 4.0), ((5, 0, 1.5), (5, 6, 1.5)), radius=0.5)
    scene = Scene(ROOM, moving=(ob,))
    p = np.array([[5.0, 3.0, 1.5]])
    assert float(scene.clearance(p)[0]) == pytest.approx(1.5)  # static only: the walls
    assert float(scene.clearance_at(p, 2.0)[0]) == pytest.approx(-0.5)
    assert scene.horizon_s == 4.0


def test_verifier_catches_a_crossing_obstacle_that_frozen_at_zero_is_harmless() -> None:
    # The drone passes x = 5 at t = 4; the obstacle crosses the line y = 3 at t = 4.
    crossing = MovingObstacle((0.0, 8.0), ((5, -1, 1.5), (5, 7, 1.5)), radius=0.4)
    traj = straight_line()
    moving = problem_with(crossing)
    cert = Verifier(moving).verify(traj, require_goal=False)
    assert not cert.collision_free
    assert cert.min_clearance_time_s == pytest.approx(4.0, abs=0.05)
    assert cert.min_clearance_m < -0.5
    frozen = problem_with(static=(crossing.snapshot(0.0),))  # type: ignore[arg-type]
    assert Verifier(frozen).verify(traj, require_goal=False).collision_free


def test_verifier_passes_an_obstacle_that_frozen_at_zero_blocks() -> None:
    # Sitting on the line at t = 0, it has moved away long before the drone arrives.
    leaving = MovingObstacle((0.0, 2.0), ((5, 3, 1.5), (5, 5.5, 1.5)), radius=0.4)
    traj = straight_line()
    cert = Verifier(problem_with(leaving)).verify(traj)
    assert cert.passed, cert.reason
    assert cert.min_clearance_m == pytest.approx(0.2 - 0.0, abs=0.05) or cert.min_clearance_m > 0.0
    frozen = problem_with(static=(leaving.snapshot(0.0),))  # type: ignore[arg-type]
    assert not Verifier(frozen).verify(traj).collision_free


def test_verifier_fcl_agrees_with_analytic_for_moving_box_and_growth() -> None:
    box = MovingObstacle((0.0, 8.0), ((5, 0.5, 1.5), (5, 0.5, 1.5)), size=(0.6, 0.6, 0.6), growth_rate=0.0)
    grown = MovingObstacle((0.0, 8.0), ((2, 1.5, 1.5), (9, 1.5, 1.5)), radius=0.3, growth_rate=0.1)
    problem = problem_with(box, grown)
    v = Verifier(problem)
    traj = straight_line()
    cert, flown = v.check(traj, require_goal=False)
    analytic = problem.body_clearance(flown.states, flown.times)
    assert cert.min_clearance_m == pytest.approx(float(analytic.min()), abs=1e-6)
    # Analytic minimum: the grown sphere, 1.5 m away laterally, radius 0.3 + 0.1 * 7 t / 8 ... at the end.
    t = flown.times
    expected = np.minimum(
        np.hypot(flown.states[:, 0] - (2 + 7 * t / 8), 1.5) - 0.3 - 0.1 * 7 * t / 8 - 0.2,
        np.abs(flown.states[:, 1] - 0.5) - 0.3 - 0.2,
    )
    np.testing.assert_allclose(analytic, np.minimum(expected, analytic), atol=1e-9)


def test_verifier_checks_at_an_offset_clock() -> None:
    crossing = MovingObstacle((0.0, 8.0), ((5, -1, 1.5), (5, 7, 1.5)), radius=0.4)
    p = problem_with(crossing)
    traj = straight_line()
    v = Verifier(p)
    assert not v.verify(traj, require_goal=False).collision_free
    # Starting 3 s later on the scene clock, the drone reaches x = 5 at t = 7 when the obstacle is at y = 6.
    assert v.verify(traj, require_goal=False, t0=3.0).collision_free
    shifted = dataclasses.replace(p, scene=p.scene.shifted(3.0))
    assert Verifier(shifted).verify(traj, require_goal=False).collision_free


def test_verifier_hover_clear_sees_a_later_visit() -> None:
    # The obstacle reaches (5, 3) at t = 4 and holds there; a drone hovering there is hit, one 1 m away is not.
    visitor = MovingObstacle((0.0, 4.0), ((5, 0.5, 1.5), (5, 3, 1.5)), radius=0.4)
    v = Verifier(problem_with(visitor))
    on_path = np.array([5.0, 3.0, 1.5, 0.0, 0.0, 0.0])
    assert v.hover_clear(on_path, 0.0, 2.0)  # not there yet
    assert not v.hover_clear(on_path, 0.0, 4.0)
    assert v.hover_clear(np.array([6.0, 3.0, 1.5, 0.0, 0.0, 0.0]), 0.0, 30.0)
    assert not v.hover_clear(np.array([5.0, 3.0, 0.1, 0.0, 0.0, 0.0]), 0.0, 0.0)  # in the floor
