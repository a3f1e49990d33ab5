import math
import time

import numpy as np
import pytest

from kinopt.core.errors import PlanningStopped
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.integrate import rollout_constant
from kinopt.core.planners.birrt import BiRRTOptions, BiRRTPlanner
from kinopt.core.planners.est import ESTPlanner
from kinopt.core.planners.guide import guide_for
from kinopt.core.planners.options import Steering, TreeOptions
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold
from tests.conftest import assert_verified, cluttered_problem, open_room_problem, sealed_goal_problem

PLANNERS = [RRTPlanner, BiRRTPlanner, ESTPlanner]


def _wall_problem() -> PlanningProblem:
    """A wall across the room with a gap at one end: the straight line is blocked."""
    scene = Scene(Room((0, 0, 0), (10, 5, 3)), (Box((5.0, 1.75, 1.5), (0.3, 3.5, 3.0)),))
    return PlanningProblem(scene, (1.0, 1.0, 1.5, 0, 0, 0), GoalRegion((9.0, 1.0, 1.5), 0.3))


@pytest.mark.parametrize("cls", PLANNERS)
@pytest.mark.parametrize("make", [open_room_problem, cluttered_problem, _wall_problem])
def test_every_planner_passes_the_verifier(cls, make):
    pb = make()
    res = cls().solve(pb, Termination.after(20), np.random.default_rng(3))
    assert res.trajectory.hold is ControlHold.ZERO_ORDER
    assert res.planner == cls.name and res.nodes >= 2
    assert_verified(pb, res.trajectory)


@pytest.mark.parametrize("cls", PLANNERS)
def test_same_seed_same_result(cls):
    pb = cluttered_problem()
    a = cls().solve(pb, Termination.after(20), np.random.default_rng(7))
    b = cls().solve(pb, Termination.after(20), np.random.default_rng(7))
    np.testing.assert_array_equal(a.trajectory.states, b.trajectory.states)
    np.testing.assert_array_equal(a.trajectory.controls, b.trajectory.controls)
    assert a.nodes == b.nodes


@pytest.mark.parametrize("make, seed", [(cluttered_problem, 0), (_wall_problem, 2)])
def test_bidirectional_result_is_continuous_at_the_junction(make, seed):
    pb = make()
    bi = BiRRTPlanner(TreeOptions(), BiRRTOptions(forward_goal=False))  # only a bridge ends the search
    res = bi.solve(pb, Termination.after(30), np.random.default_rng(seed))
    assert bi.last_junction is not None and bi.last_junction.jump < 1e-6
    traj = res.trajectory
    # Every stored state follows from the previous one under its control (RK4 at the seed's 0.1 s step).
    for k in range(len(traj.times) - 1):
        dt = traj.times[k + 1] - traj.times[k]
        n = max(1, math.ceil(dt / 0.1 - 1e-9))
        x = rollout_constant(pb.vehicle, traj.states[k], traj.controls[k], dt / n, n)[-1]
        assert np.max(np.abs(x - traj.states[k + 1])) < 1e-6
    assert_verified(pb, traj)


def test_state_steering_with_rewiring_and_improve():
    pb = open_room_problem()
    rng_seed = 5
    first = RRTPlanner(TreeOptions(steering=Steering.STATE)).solve(
        pb, Termination.after(20), np.random.default_rng(rng_seed)
    )
    assert_verified(pb, first.trajectory)
    better = RRTPlanner(TreeOptions(steering=Steering.STATE, improve=True)).solve(
        pb, Termination.after(1.0), np.random.default_rng(rng_seed)
    )
    assert_verified(pb, better.trajectory)
    # The anytime loop starts with the same first search and keeps the shortest seed.
    assert better.trajectory.duration <= first.trajectory.duration + 1e-9


def test_guide_cost_to_go_is_cached_and_decreases_along_its_path():
    pb = _wall_problem()
    g = guide_for(pb)
    assert guide_for(pb) is g
    c = g.cost_to_go(g.path)
    assert c[-1] == pytest.approx(0.0, abs=g.grid.resolution)
    assert np.all(np.diff(c) <= g.grid.resolution)
    # Around the wall: longer than the straight line, not longer than the detour via the gap corner.
    assert 8.0 < g.path_length_m < 2 * math.hypot(4.0, 2.8) + 0.5


@pytest.mark.parametrize("cls", PLANNERS)
def test_a_planner_given_50_ms_returns_within_50_ms_after_it(cls):
    pb = sealed_goal_problem()
    guide_for(pb)  # the guide is per-scene preprocessing, cached; the deadline bounds the search
    t0 = time.monotonic()
    term = Termination.after(0.05)
    with pytest.raises(PlanningStopped):
        cls().solve(pb, term, np.random.default_rng(0))
    assert time.monotonic() - term.deadline < 0.05
    assert time.monotonic() - t0 < 0.1


@pytest.mark.parametrize("cls", PLANNERS)
def test_a_cancelled_planner_stops_with_the_cancel_code(cls):
    import threading

    from kinopt.core.errors import ErrorCode

    flag = threading.Event()
    flag.set()
    with pytest.raises(PlanningStopped) as err:
        cls().solve(cluttered_problem(), Termination.after(20, flag), np.random.default_rng(0))
    assert err.value.code is ErrorCode.CANCELLED
