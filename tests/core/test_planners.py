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
from kinopt.core.planners.tree import NodeValues, weighted_index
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


def _slot_problem(extra_m: float) -> PlanningProblem:
    """A full-height wall at x = 5 whose only passage is a vertical slot ``extra_m`` wider than the 0.2 m body
    on each side, centred at y = 3.05: between two of the guide's cell centres (0.2 m apart)."""
    lo, hi = 3.05 - (0.2 + extra_m), 3.05 + (0.2 + extra_m)
    walls = (Box((5.0, lo / 2, 1.5), (0.2, lo, 3.0)), Box((5.0, (hi + 6.0) / 2, 1.5), (0.2, 6.0 - hi, 3.0)))
    return PlanningProblem(
        Scene(Room((0, 0, 0), (10, 6, 3)), walls), (1.0, 1.0, 1.5, 0, 0, 0), GoalRegion((9.0, 5.0, 1.5), 0.3)
    )


def test_the_guide_finds_a_slot_its_conservative_cells_miss():
    # 4 cm each side: no conservative cell centre lies in the 2 cm band where the body with its margin fits.
    pb = _slot_problem(0.04)
    g = guide_for(pb)
    assert g.permissive and np.isfinite(g.cost_to_go(pb.start_array[:3]))
    k = int(np.flatnonzero(np.diff(np.sign(g.path[:, 0] - 5.0)))[0])  # the segment crossing the wall's plane
    a, b = g.path[k], g.path[k + 1]
    y = a[1] + (b[1] - a[1]) * (5.0 - a[0]) / (b[0] - a[0])
    assert abs(y - 3.05) < 0.1  # through the slot
    assert g.path_length_m < 9.0  # start -> slot -> goal, no detour


def test_a_wide_passage_keeps_the_conservative_guide():
    g = guide_for(_slot_problem(0.4))
    assert not g.permissive and np.isfinite(g.cost_to_go(np.array([1.0, 1.0, 1.5])))
    assert g.grid.inflate_m > 0.4  # the conservative grid: bounding radius, margin and half a cell diagonal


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


def test_node_values_grow_past_their_buffer_and_keep_every_value() -> None:
    vals = NodeValues(0.5)
    for k in range(1, 1000):
        vals.append(float(k))
    vals[3] += 2.0
    assert len(vals) == 1000 and vals.values.shape == (1000,)
    assert vals[0] == 0.5 and vals[3] == 5.0 and vals[999] == 999.0
    assert np.array_equal(vals.values[4:], np.arange(4.0, 1000.0))


def test_weighted_index_is_the_draw_of_rng_choice() -> None:
    # The guided RRT's node draw: the same index as rng.choice(p=...) from the same stream, so a seed's tree
    # is the one it was.
    gen = np.random.default_rng(3)
    for trial in range(300):
        n = int(gen.integers(1, 2000))
        w = np.exp(-gen.random(n) * 30.0) / (1.0 + gen.integers(0, 6, n)) ** 2
        a, b = np.random.default_rng(trial), np.random.default_rng(trial)
        assert weighted_index(w, a) == int(b.choice(n, p=w / w.sum()))
        assert a.random() == b.random()  # one uniform number each
