"""Tree planners under moving obstacles: state x time checks, waits, fallbacks; static scenes unchanged."""

import numpy as np
import pytest

from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.planners.birrt import BiRRTOptions, BiRRTPlanner
from kinopt.core.planners.est import ESTPlanner
from kinopt.core.planners.guide import guide_for
from kinopt.core.planners.options import Steering, TreeOptions
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.planners.steering import StateSteering, SteeringOptions, moving_margin_m
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.verify import Verifier
from tests.conftest import assert_verified, cluttered_problem, open_room_problem, window_wall

ROOM = Room((0.0, 0.0, 0.0), (12.0, 4.0, 3.0))
START = (1.0, 2.0, 1.5, 0.0, 0.0, 0.0)


def _problem(*moving: MovingObstacle, static: tuple = ()) -> PlanningProblem:
    return PlanningProblem(Scene(ROOM, static, moving=moving), START, GoalRegion((9.0, 2.0, 1.5), 0.3))


def _leaving() -> MovingObstacle:
    """On the straight start-goal line at t = 0, gone sideways (and out of the room) long before the drone
    gets there."""
    return MovingObstacle.constant_velocity((5.0, 2.0, 1.5), (0.0, 0.8, 0.0), ROOM, radius=0.6)


def _arriving() -> MovingObstacle:
    """Off the line at t = 0 (outside the room), on it from t = 3 s for ever."""
    return MovingObstacle((0.0, 3.0), ((5.0, 5.0, 1.5), (5.0, 2.0, 1.5)), radius=0.7)


def _frozen(pb: PlanningProblem, t: float) -> PlanningProblem:
    """The same problem with the moving obstacles frozen at time t as static ones."""
    snaps = tuple(s for ob in pb.scene.moving if (s := ob.snapshot(t)) is not None)
    return PlanningProblem(Scene(pb.scene.room, pb.scene.obstacles + snaps), pb.start, pb.goal)


def _crossing_time(traj, x: float) -> float:
    k = int(np.argmax(traj.states[:, 0] >= x))
    assert traj.states[k, 0] >= x
    return float(traj.times[k])


def test_seed_passes_where_the_obstacle_was_at_t0():
    pb = _problem(_leaving())
    res = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(0))
    assert_verified(pb, res.trajectory)
    # The same seed against the obstacle frozen where it was at t = 0: a collision.
    cert = Verifier(_frozen(pb, 0.0)).verify(res.trajectory)
    assert not cert.collision_free and cert.min_clearance_m < -0.1


def test_seed_planned_without_time_collides_with_the_obstacle_moving():
    pb = _problem(_arriving())
    # Planned with the obstacle frozen at t = 0 (out of the room): straight through where it will be.
    naive = RRTPlanner().solve(_frozen(pb, 0.0), Termination.after(20), np.random.default_rng(0))
    cert = Verifier(pb).verify(naive.trajectory)
    assert not cert.collision_free and cert.min_clearance_m < -0.1
    # Planned in state x time: verified against the moving obstacle.
    res = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(0))
    cert = assert_verified(pb, res.trajectory)
    assert cert.min_clearance_m >= 0.0


def _window_problem() -> PlanningProblem:
    """Room 10 x 6 x 3, a wall at x = 5 with one 1 m window (y 2.5-3.5, z 1-2); a box fills the window until
    t = 6 s, then rises out of it (clear of it by t = 7 s) and leaves."""
    room = Room((0, 0, 0), (10, 6, 3))
    wall = window_wall(1.0)
    blocker = MovingObstacle(
        (0.0, 6.0, 7.0),
        ((5, 3, 1.5), (5, 3, 1.5), (5, 3, 2.8)),
        size=(0.4, 1.0, 1.0),
        after=AfterLast.LEAVE,
    )
    return PlanningProblem(
        Scene(room, wall, moving=(blocker,)), (1, 3, 1.5, 0, 0, 0), GoalRegion((9, 3, 1.5), 0.3)
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_rrt_waits_until_the_window_clears(seed):
    pb = _window_problem()
    res = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(seed))
    assert_verified(pb, res.trajectory)
    traj = res.trajectory
    assert _crossing_time(traj, 5.0) > 6.0
    # It waited: some interval holds zero controls at rest.
    rest = (np.abs(traj.states[:-1, 5]) == 0.0) & np.all(traj.controls[:-1] == 0.0, axis=1)
    assert rest.any()


def test_est_passes_the_window_after_it_clears():
    pb = _window_problem()
    res = ESTPlanner().solve(pb, Termination.after(20), np.random.default_rng(2))
    assert_verified(pb, res.trajectory)
    assert _crossing_time(res.trajectory, 5.0) > 6.0


@pytest.mark.parametrize("forward_goal", [True, False])
def test_birrt_falls_back_to_the_forward_tree(forward_goal, caplog):
    pb = _window_problem()
    planner = BiRRTPlanner(TreeOptions(), BiRRTOptions(forward_goal=forward_goal))
    with caplog.at_level("INFO", logger="kinopt.core.planners.birrt"):
        res = planner.solve(pb, Termination.after(20), np.random.default_rng(0))
    assert "falling back to the forward RRT" in caplog.text
    assert res.planner == "birrt"
    assert_verified(pb, res.trajectory)
    assert _crossing_time(res.trajectory, 5.0) > 6.0
    # The fallback is the forward RRT's search: the same seed as RRTPlanner's.
    rrt = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(0))
    np.testing.assert_array_equal(res.trajectory.states, rrt.trajectory.states)


def test_state_steering_with_moving_obstacles_skips_rewiring_and_is_verified():
    pb = _problem(_arriving())
    opts = TreeOptions(steering=Steering.STATE, shortcut=True)
    res = RRTPlanner(opts).solve(pb, Termination.after(20), np.random.default_rng(1))
    assert_verified(pb, res.trajectory)


# Values produced by the planners before the moving-obstacle changes (same seeds): static scenes unchanged.
@pytest.mark.parametrize(
    "cls, make, seed, opts, duration, nodes",
    [
        (RRTPlanner, cluttered_problem, 7, None, 8.789418275400747, 11),
        (BiRRTPlanner, cluttered_problem, 7, None, 9.789145245583132, 30),
        (ESTPlanner, cluttered_problem, 7, None, 17.18775916012835, 1295),
        (RRTPlanner, open_room_problem, 5, TreeOptions(steering=Steering.STATE), 24.011260350984642, 7),
        (RRTPlanner, cluttered_problem, 1, TreeOptions(steering=Steering.STATE), 9.865197507366581, 16),
    ],
)
def test_static_scenes_plan_exactly_as_before(cls, make, seed, opts, duration, nodes):
    res = cls(opts).solve(make(), Termination.after(20), np.random.default_rng(seed))
    assert res.trajectory.duration == pytest.approx(duration, abs=1e-9)
    assert res.nodes == nodes


def test_moving_margin():
    ob = MovingObstacle.constant_velocity(
        (5.0, 2.0, 1.5), (0.0, 0.8, 0.0), ROOM, radius=0.6, growth_rate=0.05
    )
    pb = _problem(ob)
    assert ob.max_speed == pytest.approx(0.8)
    assert moving_margin_m(pb, 0.1) == pytest.approx((1.0 + 0.8 + 0.05 * 0.8) * 0.1 / 2)
    assert moving_margin_m(pb, 0.1, drone_speed=0.0) == pytest.approx((0.8 + 0.04) * 0.05)
    assert moving_margin_m(open_room_problem(), 0.1) == 0.0


def test_steering_checks_the_knots_at_their_scene_times():
    # On the segment's line from t = 6 s on; before t = 5 s out of the room.
    ob = MovingObstacle((5.0, 6.0), ((2.0, 5.0, 1.5), (2.0, 2.0, 1.5)), radius=0.4)
    pb = _problem(ob)
    steer = StateSteering(pb, SteeringOptions())
    x0 = np.array(START)
    x1 = np.array([3.0, 2.0, 1.5, 0.0, 0.0, 0.0])
    early = steer.steer(x0, x1, t0=0.0)
    assert early is not None and early.duration < 5.0
    assert steer.steer(x0, x1, t0=10.0) is None
    # Without moving obstacles t0 changes nothing.
    static = StateSteering(open_room_problem())
    a, b = static.steer(x0, x1, t0=0.0), static.steer(x0, x1, t0=10.0)
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.controls, b.controls)


def test_wait_edge_brakes_to_rest_and_hovers_checked_at_its_times():
    planner = RRTPlanner()
    free = _problem(_leaving())
    x = np.array([2.0, 2.0, 1.5, 0.3, 0.2, 0.8])
    e = planner.wait_edge(free, x, 0.0, np.random.default_rng(0))
    assert e is not None
    brake_s = 0.8 / 0.5
    assert e.durations[0] == pytest.approx(brake_s)
    assert 0.5 <= e.durations[1] <= 3.0
    assert np.all(e.controls[1] == 0.0) and e.controls[0, 2] == -0.5
    assert e.states[-1, 5] == 0.0
    np.testing.assert_array_equal(e.states[0], e.states[1])  # the hover holds the place
    # braking distance v^2 / (2 a) along the heading
    d = np.linalg.norm(e.states[-1, :3] - x[:3])
    assert d == pytest.approx(0.8**2 / (2 * 0.5), abs=1e-9)
    # An obstacle arriving at the hover position during the hover: no wait.
    end = e.states[-1, :3]
    late = MovingObstacle((brake_s + 0.2, brake_s + 0.3), ((end[0], 5.0, end[2]), tuple(end)), radius=0.3)
    assert planner.wait_edge(_problem(late), x, 0.0, np.random.default_rng(0)) is None
    # The same wait flown 10 s earlier on the scene clock ends long before the obstacle arrives.
    short = RRTPlanner(TreeOptions(wait_s_min=0.05, wait_s_max=0.1))
    assert short.wait_edge(_problem(late), x, -10.0, np.random.default_rng(0)) is not None


def test_a_wait_from_all_but_rest_hovers_without_a_sliver_brake() -> None:
    # A replan's measured state at rest up to round-off: no brake of 2e-10 s (a sliver interval), one hover.
    planner = RRTPlanner()
    x = np.array([2.0, 2.0, 1.5, 0.3, 0.2, -1e-10])
    e = planner.wait_edge(_problem(_leaving()), x, 0.0, np.random.default_rng(0))
    assert e is not None and len(e.durations) == 1 and np.all(e.controls[0] == 0.0)
    assert e.durations[0] >= 0.5


def test_guide_routes_around_an_obstacle_that_parks_for_good() -> None:
    # A partition slides in across the corridor and parks on it at t = 3 s; a cart passing through does not
    # count (it leaves).
    room = Room((0, 0, 0), (10, 6, 3))
    partition = MovingObstacle((0.0, 3.0), ((5, -1.5, 1.5), (5, 3, 1.5)), size=(0.4, 2.6, 3.0))
    passing = MovingObstacle(
        (0.0, 4.0), ((7, -1, 1.5), (7, 7, 1.5)), size=(0.4, 2.6, 3.0), after=AfterLast.LEAVE
    )
    pb = PlanningProblem(
        Scene(room, moving=(partition, passing)), (1, 3, 1.5, 0, 0, 0), GoalRegion((9, 3, 1.5), 0.3)
    )
    guide = guide_for(pb)
    assert guide.reachable
    at_partition = guide.path[np.argmin(np.abs(guide.path[:, 0] - 5.0))]
    assert abs(at_partition[1] - 3.0) > 1.3 + 0.2  # around its end, not through where it parks
    assert guide.path_length_m > 8.0 + 0.5  # a detour, longer than the straight 8 m
    # The leaving cart is not in the guide: the static scene without the partition has the straight path.
    straight = guide_for(PlanningProblem(Scene(room, moving=(passing,)), pb.start, pb.goal))
    assert straight.path_length_m == pytest.approx(8.0, abs=0.3)
    # And the seed, searched in state x time with that guide, verifies.
    res = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(0))
    assert_verified(pb, res.trajectory)
