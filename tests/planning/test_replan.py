"""Replanning on the fly, escape trajectories and the closed-loop simulation (``planning.replan``, ``planning.simulation``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinopt.core.errors import ErrorCode, InvalidRequestError
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.planners.options import TreeOptions
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.verify import Verifier
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.replan import ReplanRequest, current_plan, replan, warm_up
from kinopt.planning.simulation import Deviation, SimulationOptions, simulate
from tests.conftest import open_room_problem

ROOM = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))
START = (1.0, 3.0, 1.5, 0.0, 0.0, 0.0)
GOAL = GoalRegion((9.0, 3.0, 1.5), 0.3)


def open_problem(*moving: MovingObstacle, static: tuple[Box, ...] = ()) -> PlanningProblem:
    return PlanningProblem(Scene(ROOM, static, moving=moving), START, GOAL)


def far_sphere(name: str = "walker") -> MovingObstacle:
    """Walks along the far wall: harmless to the straight line until it deviates."""
    return MovingObstacle.constant_velocity((2.0, 5.5, 1.5), (0.5, 0.0, 0.0), ROOM, radius=0.3, name=name)


@pytest.fixture(scope="module")
def first() -> tuple[PlanningProblem, object]:
    problem = open_problem(far_sphere())
    result = plan(problem, PlanOptions(seed=0, budget_s=20.0))
    assert result.status is PlanStatus.OPTIMAL, result.reason
    return problem, result


def test_replan_is_continuous_with_the_committed_prefix(first: tuple[PlanningProblem, object]) -> None:
    problem, result = first
    cur = current_plan(problem, result)  # type: ignore[arg-type]
    warm_up(cur)
    planned = Verifier(problem).fly(cur.trajectory)
    i = int(np.argmin(np.abs(planned.times - 3.0)))
    t_now, x_now = float(planned.times[i]), planned.states[i]
    out = replan(cur, ReplanRequest(t_now, tuple(x_now), None, start_delay_s=0.4, deadline_s=5.0))  # type: ignore[arg-type]
    assert out.result.status is PlanStatus.OPTIMAL, out.result.reason
    assert out.start_time_s == pytest.approx(t_now + 0.4)
    # The prefix is the current plan over [t, t + 0.4], flown from the measured state: from a state on the
    # plan it reproduces the plan's own flight (interpolated between its 10 ms samples).
    at = np.array([np.interp(t_now + 0.4, planned.times, planned.states[:, j]) for j in range(6)])
    np.testing.assert_allclose(out.prefix.states[-1], at, atol=1e-4)
    # The new plan starts exactly where the prefix ends, and arrives no later than the old plan did.
    np.testing.assert_allclose(out.result.trajectory.states[0], out.prefix.states[-1], atol=1e-12)  # type: ignore[union-attr]
    assert out.start_time_s + out.result.duration_s <= cur.end_time_s + 0.05  # type: ignore[operator]
    assert out.prefix_certificate.collision_free
    assert out.current is not None and out.current.start_time_s == pytest.approx(t_now + 0.4)


def test_replan_avoids_an_updated_prediction(first: tuple[PlanningProblem, object]) -> None:
    problem, result = first
    cur = current_plan(problem, result)  # type: ignore[arg-type]
    # At t = 2 the walker turns and will stand on the straight line at x = 6 from t = 4 on.
    turned = MovingObstacle((2.0, 4.0), ((3.0, 5.5, 1.5), (6.0, 3.0, 1.5)), radius=0.4, name="walker")
    planned = Verifier(problem).fly(cur.trajectory)
    x_now = planned.states[np.argmin(np.abs(planned.times - 2.0))]
    updated = dataclasses.replace(problem, scene=dataclasses.replace(problem.scene, moving=(turned,)))
    # The old plan would hit it.
    old_cert = Verifier(updated).verify(cur.trajectory)
    assert not old_cert.collision_free
    out = replan(cur, ReplanRequest(2.0, tuple(x_now), (turned,), 0.4, deadline_s=10.0))  # type: ignore[arg-type]
    assert out.result.status in (PlanStatus.OPTIMAL, PlanStatus.SEED_ONLY), out.result.reason
    new = out.result.trajectory
    assert new is not None
    # Independent check on the plan clock: the prefix from the measured state, then the new plan.
    v = Verifier(updated)
    assert v.verify(out.prefix, np.asarray(x_now), t0=2.0, require_goal=False).collision_free
    cert = v.verify(new, new.states[0], t0=out.start_time_s)
    assert cert.passed, cert.reason


@pytest.mark.slow
def test_escape_when_the_goal_stays_blocked_past_the_deadline() -> None:
    # A box parked on the goal until t = 100 s: no plan to the goal exists. The OCP from the guide proves its
    # problem infeasible and the seed search exhausts its tree; neither depends on the wall clock, so the
    # generous budget leaves the escape check its time however loaded the machine is.
    parked = MovingObstacle(
        (0.0, 100.0), ((9.0, 3.0, 1.5), (9.0, 3.0, 1.5)), size=(1.2, 1.2, 1.2), name="cart"
    )
    crossing = MovingObstacle.constant_velocity(
        (3.0, 0.2, 1.5), (0.0, 0.6, 0.0), ROOM, radius=0.3, name="walker"
    )
    moving_start = (1.0, 3.0, 1.5, 0.0, 0.0, 0.8)
    problem = PlanningProblem(Scene(ROOM, moving=(parked, crossing)), moving_start, GOAL)
    options = PlanOptions(seed=3, budget_s=60.0, escape_horizon_s=2.5, rrt=TreeOptions(max_nodes=300))
    result = plan(problem, options)
    assert result.status is PlanStatus.ESCAPE, result.reason
    assert "no trajectory found with 300 nodes" in result.reason and "Infeasible" in result.reason
    traj = result.trajectory
    assert traj is not None and traj.duration >= 2.5 - 1e-9
    assert abs(traj.states[-1, 5]) <= 1e-6  # ends at rest
    cert = Verifier(problem).verify(traj, require_goal=False)
    assert cert.collision_free and cert.max_bound_violation <= 1e-6, cert.reason
    assert result.certificate is not None and result.certificate.passed
    assert "no plan to the goal" in result.reason


def test_replan_refuses_a_time_outside_the_plan(first: tuple[PlanningProblem, object]) -> None:
    problem, result = first
    cur = current_plan(problem, result)  # type: ignore[arg-type]
    with pytest.raises(InvalidRequestError) as err:
        replan(cur, ReplanRequest(cur.end_time_s + 5.0, START, None))
    assert err.value.field == "time_s"
    with pytest.raises(InvalidRequestError) as err:
        ReplanRequest(1.0, (0.0,) * 5, None)  # type: ignore[arg-type]
    assert err.value.field == "state"
    with pytest.raises(InvalidRequestError) as err:  # the deadline would be the delay: no time to plan
        ReplanRequest(1.0, START, None, start_delay_s=0.0)
    assert err.value.field == "start_delay_s" and "deadline_s" in err.value.message
    assert ReplanRequest(1.0, START, None, start_delay_s=0.0, deadline_s=0.5).budget_s == 0.5


@pytest.mark.slow
def test_simulation_replans_on_each_deviation_without_collisions() -> None:
    problem = open_problem(far_sphere("walker"), far_sphere("runner"))
    devs = (
        Deviation(2.0, "walker", velocity=(0.6, -0.6, 0.0)),
        Deviation(4.0, "runner", waypoints=((7.0, (6.5, 3.0, 1.5)),), after=AfterLast.HOLD),
    )
    res = simulate(problem, devs, PlanOptions(seed=1, budget_s=20.0), SimulationOptions(deadline_s=5.0))
    assert [r.cause for r in res.replans][:2] == ["deviation", "deviation"]
    assert all(r.adopted for r in res.replans if r.cause == "deviation")
    assert res.collisions == 0 and res.min_clearance_m >= 0.0
    assert res.max_bound_violation <= 1e-6
    assert res.arrival_s is not None
    # The truth really changed: the runner ends parked on the straight line, which the flight went around.
    runner = next(ob for ob in res.truth if ob.name == "runner")
    np.testing.assert_allclose(runner.center_at(20.0), (6.5, 3.0, 1.5))
    assert all(c.collision_free for c in res.certificates)


def test_warm_up_bounds_its_solve_by_a_short_deadline(monkeypatch) -> None:
    import kinopt.planning.replan as rp
    from kinopt.core.trajectory import ControlHold, Trajectory

    seen = []
    monkeypatch.setattr(rp, "replan", lambda current, request, options=None: seen.append(request))
    traj = Trajectory(np.array([0.0, 1.0]), np.zeros((2, 6)), np.zeros((2, 3)), ControlHold.LINEAR)
    costs = iter([0.3, 7.0])  # the replan NLP's estimated build [s]: cheap, then dearer than the deadline
    monkeypatch.setattr(rp.MinTimeOCP, "build_cost_s", lambda self, warm, intervals=None: next(costs))
    rp.warm_up(rp.CurrentPlan(open_room_problem(), traj), None)
    assert len(seen) == 1 and seen[0].deadline_s == pytest.approx(0.3 + rp.WARM_UP_SOLVE_S)
    rp.warm_up(rp.CurrentPlan(open_room_problem(), traj), None)
    assert seen[1].deadline_s == 5.0  # never past its own deadline


@pytest.fixture(scope="module")
def guarded():
    """A contingency plan across a rope plane (x = 5) and its CurrentPlan."""
    from kinopt.core.geometry.scene import RopePlane
    from kinopt.ocp.options import ContingencyMode, ContingencyOptions

    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (), RopePlane((5.0, 0.0), (5.0, 6.0)))
    pb = PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9.0, 3.0, 1.5), 0.3))
    options = PlanOptions(seed=0, budget_s=30, contingency=ContingencyOptions(ContingencyMode.NOMINAL))
    res = plan(pb, options)
    assert res.status is PlanStatus.OPTIMAL and res.contingency is not None and res.contingency.verified
    return pb, options, res, current_plan(pb, res, options)


@pytest.mark.slow
def test_a_replan_of_a_contingency_plan_keeps_its_branches(guarded) -> None:
    pb, options, res, cur = guarded
    assert sorted(s for s, _ in cur.branches) == [-1, 1]
    x = res.trajectory.state_at(np.array([1.0]))[0]
    # A generous deadline: this first replan also builds the NLPs of the replans' shape.
    out = replan(cur, ReplanRequest(1.0, tuple(x), None, 0.4, deadline_s=20.0), options)
    c = out.result.contingency
    assert out.result.status is PlanStatus.OPTIMAL and c is not None and c.verified, out.result.reason
    assert out.result.trajectory is c.nominal and out.result.reason == ""
    np.testing.assert_allclose(c.nominal.states[0], out.prefix.states[-1])
    assert sorted(b.sign for b in c.branches) == [-1, 0, 1] and all(b.certificate.passed for b in c.branches)
    # The crossing is the same place in time (plan clock) as the first plan's, within a few tenths of a second.
    assert out.start_time_s + c.crossing_time_s == pytest.approx(res.contingency.crossing_time_s, abs=0.3)
    assert out.current is not None and sorted(s for s, _ in out.current.branches) == [-1, 1]


@pytest.mark.slow
def test_a_replan_without_time_for_the_branches_says_why_not(guarded) -> None:
    """Past its deadline the replan keeps the plain plan (the drone still has one) and says why no branches."""
    import time

    from kinopt.planning.replan import _keep_branches

    pb, options, _, cur = guarded
    plain = plan(
        pb, dataclasses.replace(options, contingency=dataclasses.replace(options.contingency, mode="none"))
    )
    out = _keep_branches(cur, pb, options, plain, time.monotonic() - 1.0, None)
    assert out.status is PlanStatus.OPTIMAL and out.trajectory is plain.trajectory
    assert out.contingency is None
    assert (
        out.reason
        == "contingency branches not kept (no time left within the deadline): the plain replan, without branches"
    )


@pytest.mark.slow
def test_past_the_plane_a_replan_needs_no_branches(guarded) -> None:
    pb, options, res, cur = guarded
    t = res.contingency.crossing_time_s + 1.0
    x = res.trajectory.state_at(np.array([t]))[0]
    out = replan(cur, ReplanRequest(t, tuple(x), None, 0.4, deadline_s=5.0), options)
    assert out.result.status is PlanStatus.OPTIMAL and out.result.contingency is None
    assert "contingency" not in out.result.reason


@pytest.mark.parametrize("sliver", [1e-10, 5e-10])
def test_a_control_window_flies_a_sliver_interval_as_held(sliver: float) -> None:
    # A seed that starts by braking from rest to rest: a first interval of under 1e-9 s (full acceleration),
    # then a 2.5 s hover, then a climb. The window drops the sliver's knot; the hover must still be flown as a
    # hover (it was flown at full acceleration for 2.5 s: 1.25 m/s at its end, off into the walls).
    from kinopt.core.trajectory import ControlHold, Trajectory
    from kinopt.planning.replan import control_window

    times = np.array([0.0, sliver, 2.5, 3.5])
    controls = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.0], [0.0, 0.3, 0.5], [0.0, 0.3, 0.5]])
    traj = Trajectory(times, np.zeros((4, 6)), controls, ControlHold.ZERO_ORDER)
    verifier = Verifier(open_problem())
    start = np.array(START)
    whole = verifier.fly(traj, start)
    for a in (0.0, 1.0):
        knots, u = control_window(traj, a, 3.5)
        shell = Trajectory(knots - a, np.zeros((len(knots), 6)), u, ControlHold.ZERO_ORDER)
        flown = verifier.fly(shell, whole.states[np.argmin(np.abs(whole.times - a))])
        assert abs(flown.states[np.argmin(np.abs(flown.times - (2.5 - a))), 5]) < 1e-6  # at rest until 2.5 s
        assert np.allclose(flown.states[-1], whole.states[-1], atol=1e-6)
    # Past the plan's end the window hovers.
    knots, u = control_window(traj, 3.0, 4.5)
    assert np.allclose(u[knots >= 3.5 - 1e-9], 0.0) and np.allclose(u[0], controls[2])


def test_a_replans_faults_name_the_replans_own_fields(first: tuple[PlanningProblem, object]) -> None:
    # The plan starts where the committed prefix ends, so its "start" is the request's "state"; a collision
    # is with the updated predictions only when the request gives them.
    problem, result = first
    cur = current_plan(problem, result)  # type: ignore[arg-type]
    in_the_wall = (1.0, 0.05, 1.5, -1.5, 0.0, 0.0)  # 5 cm from the wall y = 0, the body's radius is larger
    with pytest.raises(InvalidRequestError) as err:
        replan(cur, ReplanRequest(1.0, in_the_wall, None))
    assert (err.value.field, err.value.code) == ("state", ErrorCode.START_IN_COLLISION)
    assert "collides with the scene" in err.value.message
    with pytest.raises(InvalidRequestError) as err:
        replan(cur, ReplanRequest(1.0, in_the_wall, (far_sphere(),)))
    assert err.value.field == "moving_obstacles"
    too_fast = (2.0, 3.0, 1.5, 0.0, 0.0, 2.0)
    with pytest.raises(InvalidRequestError) as err:
        replan(cur, ReplanRequest(1.0, too_fast, None))
    assert (err.value.field, err.value.code) == ("state.speed", ErrorCode.START_VIOLATES_BOUNDS)
