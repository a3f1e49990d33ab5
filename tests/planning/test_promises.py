"""The answer keeps its promises: the clearance margin, the budget, stage timings on one clock, the search
counters, and a start already in the goal."""

from __future__ import annotations

import dataclasses

import pytest

from kinopt.core.errors import ErrorCode, InvalidRequestError
from kinopt.core.geometry.scene import Cylinder, Room, Scene, Sphere
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.verify import Verifier
from kinopt.ocp.options import OCPOptions
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from tests.conftest import window_wall


def pillar_row() -> PlanningProblem:
    """Five pillars across the 10 x 6 x 3 room at x = 5, 0.75 m apart (gaps of 0.45 m for a 0.4 m body)."""
    pillars = tuple(Cylinder((5.0 + 0.3 * (i % 2), 0.75 + 1.125 * i), 0.15, 0.0, 3.0) for i in range(5))
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), pillars)
    return PlanningProblem(scene, (1.0, 2.4, 1.5, 0.0, 0.0, 0.0), GoalRegion((9.0, 3.6, 1.5), 0.3))


def narrow_window() -> PlanningProblem:
    """A wall at x = 5 with a 0.6 m window (0.1 m either side of the body), off the straight line."""
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), window_wall(0.6, 1.2, 1.8))
    return PlanningProblem(scene, (1.0, 1.5, 1.0, 0.0, 0.0, 0.0), GoalRegion((9.0, 4.5, 2.0), 0.3))


def hanging_lamps() -> PlanningProblem:
    """Three balls near the straight line: exact (unsmoothed) distances, so the OCP's points hug them closely
    and the margin between the points rests on the between-points allowance alone (without it the answer
    cuts below the margin and the refinement cannot repair it: seed_only)."""
    lamps = (Sphere((3.5, 2.9, 1.5), 0.1), Sphere((5.5, 3.25, 1.6), 0.25), Sphere((7.0, 2.8, 1.4), 0.15))
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), lamps)
    return PlanningProblem(scene, (1.0, 3.0, 1.5, 0.0, 0.0, 0.0), GoalRegion((9.0, 3.0, 1.5), 0.3))


@pytest.mark.slow
@pytest.mark.parametrize("margin", [0.01, 0.05])
@pytest.mark.parametrize(
    "make", [pillar_row, narrow_window, hanging_lamps], ids=["pillars", "window", "lamps"]
)
def test_answers_keep_the_clearance_margin(make, margin) -> None:
    pb = make()
    res = plan(pb, PlanOptions(seed=0, budget_s=20, ocp=OCPOptions(clearance_margin_m=margin)))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.certificate is not None and res.certificate.passed
    assert res.certificate.required_clearance_m == margin
    assert res.certificate.min_clearance_m >= margin - 1e-6
    # Independently: re-verified with the margin, and the seed keeps it too.
    assert res.trajectory is not None
    assert Verifier(pb, required_clearance_m=margin).verify(res.trajectory).passed
    assert res.seed_certificate is None or res.seed_certificate.min_clearance_m >= margin - 1e-6


def test_a_start_closer_than_the_margin_is_refused_naming_the_start() -> None:
    pb = pillar_row()
    near = PlanningProblem(pb.scene, (5.0, 0.75 - 0.15 - 0.2 - 0.03, 1.5, 0.0, 0.0, 0.0), pb.goal)
    with pytest.raises(InvalidRequestError) as err:
        plan(near, PlanOptions(budget_s=1, ocp=OCPOptions(clearance_margin_m=0.05)))
    assert err.value.field == "start.position" and err.value.code is ErrorCode.START_IN_COLLISION
    assert "clearance_margin_m" in err.value.message


def test_a_failed_seed_search_reports_the_nodes_and_iterations_it_used() -> None:
    from kinopt.core.planners.options import TreeOptions
    from tests.conftest import sealed_goal_problem

    res = plan(sealed_goal_problem(), PlanOptions(budget_s=30, refine=False, rrt=TreeOptions(max_nodes=80)))
    assert res.status is PlanStatus.NO_SOLUTION and "no trajectory found" in res.reason
    stage = res.seed_stage
    assert stage.attempts == 1 and stage.nodes >= 80 and stage.iterations >= 79
    assert stage.duration_s is None


def _lab_spot(speed: float = 0.0, yaw: float = 0.0, goal: GoalRegion | None = None) -> PlanningProblem:
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (Cylinder((5.0, 1.0), 0.3, 0.0, 3.0),))
    return PlanningProblem(scene, (3.0, 3.0, 1.5, yaw, 0.0, speed), goal or GoalRegion((3.0, 3.0, 1.5), 0.3))


def test_a_start_at_the_goal_centre_at_rest_is_the_one_step_hold() -> None:
    from kinopt.planning.format import dump_result

    pb = _lab_spot()
    res = plan(pb, PlanOptions(budget_s=5))
    assert res.status is PlanStatus.OPTIMAL and res.reason == ""
    traj = res.trajectory
    assert traj is not None and len(traj.times) == 2 and traj.duration == pytest.approx(0.01)
    assert not traj.controls.any() and res.certificate is not None and res.certificate.passed
    assert res.ocp_stage is None and res.seed is None and res.seed_stage.attempts == 0
    assert res.lower_bound.time_s == 0.0 and res.gap is None
    answer = dump_result(res)
    assert answer["status"] == "optimal" and answer["duration_s"] == pytest.approx(0.01)


def test_a_moving_start_inside_the_goal_without_a_speed_bound_holds_too() -> None:
    pb = _lab_spot(speed=0.4)
    res = plan(pb, PlanOptions(budget_s=5))
    assert res.status is PlanStatus.OPTIMAL and res.trajectory is not None
    assert res.trajectory.duration == pytest.approx(0.01)
    assert res.trajectory.states[-1, 0] == pytest.approx(3.004, abs=1e-6)  # flown on for 10 ms


@pytest.mark.slow
def test_a_start_in_the_goal_too_fast_for_its_speed_bound_brakes() -> None:
    goal = GoalRegion((3.0, 3.0, 1.5), 0.5, speed_max=0.1)
    pb = _lab_spot(speed=0.5, goal=goal)
    res = plan(pb, PlanOptions(budget_s=20))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    braking = (0.5 - 0.1) / pb.vehicle.bounds.accel_max  # 0.8 s, the lower bound too
    assert res.lower_bound.time_s == pytest.approx(braking)
    assert res.duration_s == pytest.approx(braking, rel=0.01)
    assert res.trajectory is not None and abs(res.trajectory.states[-1, 5]) <= 0.1 + 1e-6
    assert res.certificate is not None and res.certificate.passed


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["rrt", "birrt", "est"])
def test_a_start_in_the_goal_facing_the_wrong_way_turns(planner) -> None:
    import math

    from kinopt.core.planners.options import TreeOptions

    goal = GoalRegion((3.0, 3.0, 1.5), 0.3, yaw=math.pi / 2, yaw_tolerance=0.1)
    pb = _lab_spot(goal=goal)
    turn = (math.pi / 2 - 0.1) / pb.vehicle.bounds.omega_max  # 2.81 s turning in place at the rate bound
    res = plan(pb, PlanOptions(budget_s=20, planner=planner, rrt=TreeOptions(max_nodes=50_000)))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.lower_bound.time_s == 0.0 and res.gap is None
    assert turn - 1e-6 <= res.duration_s <= turn + 0.05
    assert (
        res.certificate is not None
        and res.certificate.passed
        and res.certificate.final_attitude_error_rad == 0
    )
    # The seed planners alone find a turn too (the guide has no path to follow: zero length).
    seeded = plan(
        pb, PlanOptions(budget_s=20, planner=planner, refine=False, rrt=TreeOptions(max_nodes=50_000))
    )
    assert (
        seeded.status is PlanStatus.SEED_ONLY and seeded.certificate is not None and seeded.certificate.passed
    )


# -- the budget: a hard limit --------------------------------------------------------------------------------
# The bound: the answer within budget + 50 ms of wall clock from the call. Every stage takes its
# deadline from the one termination made at the call's start and keeps back its estimate of what must still
# follow (verifying what it found, the escape check, the answer's assembly); what cannot be stopped (the grid
# bound, an NLP build) starts only when its estimate fits. The 50 ms cover what no estimate sees: the last
# solver iteration or search step in flight, a verifier chunk, scheduling on a loaded 2-core machine.
BUDGET_SLACK_S = 0.05


def walled_lab() -> tuple[PlanningProblem, PlanOptions]:
    """The lab with a wall across the whole room between start and goal: no seed exists, so the search runs
    for the whole budget (as ``tests/service/conftest.walled_request``)."""
    from kinopt.planning.format import load_request
    from tests.conftest import lab_request

    body = lab_request()
    body["scene"]["obstacles"].append(
        {"type": "box", "name": "wall", "center": [4.3, 3.0, 1.5], "size": [0.2, 6.0, 3.0]}
    )
    return load_request(body)


@pytest.mark.slow
@pytest.mark.parametrize("budget", [0.5, 1.0, 2.0])
def test_a_search_that_finds_nothing_answers_within_its_budget(budget) -> None:
    import time

    pb, options = walled_lab()
    t0 = time.monotonic()
    res = plan(pb, dataclasses.replace(options, budget_s=budget))
    elapsed = time.monotonic() - t0
    assert res.status is PlanStatus.NO_SOLUTION, res.reason
    assert elapsed <= budget + BUDGET_SLACK_S, elapsed
    assert res.total_time_s <= budget + BUDGET_SLACK_S
    # It searched (the nodes and iterations it used are reported), and stopped on the budget's clock.
    assert res.seed_stage.iterations > 0 and res.seed_stage.nodes > 1
    assert res.seed_stage.finished_s <= budget


@pytest.mark.slow
def test_a_plan_whose_ocp_the_deadline_stops_answers_within_its_budget() -> None:
    """A replan-like plan (``plan_plain`` from a given warm start, the straight-line bound): its OCP has 400
    intervals, a solve of 1.3-2.5 s here, so the deadline stops it at the shorter budgets."""
    import time

    from kinopt.core.geometry.grid import lower_bound
    from kinopt.ocp.warm_start import guide_warm_start
    from kinopt.planning.options import LowerBoundKind
    from kinopt.planning.pipeline import plan_plain
    from tests.conftest import cluttered_problem

    pb = cluttered_problem()
    previous = (("previous", guide_warm_start(pb, lower_bound(pb).path)),)
    options = PlanOptions(
        seed=0, ocp=OCPOptions(intervals=400), starts=(), lower_bound=LowerBoundKind.STRAIGHT
    )
    # Build (and cache) the NLP first: a build that does not fit the budget is not started, and this test is
    # about a solve that the deadline stops.
    warm_up = dataclasses.replace(options, budget_s=60, seed_budget_after_ocp_s=0.0)
    plan_plain(pb, warm_up, warm_starts=previous)
    stopped = 0
    for budget in (0.5, 1.0, 2.0):
        t0 = time.monotonic()
        res = plan_plain(pb, dataclasses.replace(options, budget_s=budget), warm_starts=previous)
        elapsed = time.monotonic() - t0
        assert elapsed <= budget + BUDGET_SLACK_S, (budget, elapsed)
        assert res.ocp_stage is not None and res.ocp_stage.starts[0].start == "previous"
        stopped += res.ocp_stage.starts[0].status == "Deadline_Reached"
    # The solve takes 1.3-2.5 s here (36 iterations): the deadline cuts it short at 0.5 s at least (at 1 s too
    # unless the machine is twice as fast).
    assert stopped >= 1


# -- stage timings on one clock ------------------------------------------------------------------------------
@pytest.mark.slow
def test_every_stage_reports_when_it_ran_on_the_plans_clock_and_the_first_feasible_time() -> None:
    from kinopt.planning.format import PlanResponseModel, dump_result
    from kinopt.planning.options import WarmStart
    from tests.conftest import cluttered_problem

    pb = cluttered_problem()
    # The seed search always (no skip near the bound) and its seed refined even in the guide's class, and the
    # other class's guide (the clutter has loops): the timeline has every stage.
    options = PlanOptions(
        seed=0,
        budget_s=30,
        starts=(WarmStart.GUIDE, WarmStart.SEED),
        seed_skip_gap=None,
        refine_homotopic_seed=True,
    )
    res = plan(pb, options)
    assert res.status is PlanStatus.OPTIMAL, res.reason
    names = [t.stage for t in res.timeline]
    assert names[0] == "lower_bound" and "seed" in names and names.count("ocp") == 3
    assert names.index("guide_classes") < names.index("seed")  # the other class's guide before the seed
    previous_end = 0.0
    for t in res.timeline:  # in order, one after the other, within the call
        assert previous_end - 1e-9 <= t.started_s <= t.finished_s <= res.total_time_s
        previous_end = t.finished_s
    seed = res.seed_stage
    assert next(t for t in res.timeline if t.stage == "seed") == type(res.timeline[0])(
        "seed", seed.started_s, seed.finished_s
    )
    assert res.ocp_stage is not None
    starts = {s.start: s for s in res.ocp_stage.starts}
    guide = starts["guide"]
    assert guide.verified and guide.feasible_s is not None
    assert guide.started_s < guide.feasible_s <= guide.finished_s <= seed.started_s
    # The guide's verified result existed before the seed: that is the first feasible trajectory.
    assert res.first_feasible_s == guide.feasible_s
    assert res.ocp_stage.started_s == guide.started_s
    assert res.ocp_stage.finished_s == starts["seed"].finished_s
    # In the answer, and back through the format.
    answer = dump_result(res)
    assert answer["first_feasible_s"] == res.first_feasible_s
    assert answer["stages"]["lower_bound"]["started_s"] == res.timeline[0].started_s
    assert [t["stage"] for t in answer["stages"]["timeline"]] == names
    parsed = PlanResponseModel.model_validate(answer)
    assert parsed.first_feasible_s == res.first_feasible_s and parsed.stages.seed.started_s == seed.started_s


def test_without_the_guide_the_first_feasible_time_is_the_seeds() -> None:
    pb = pillar_row()
    res = plan(pb, PlanOptions(seed=0, budget_s=30, refine=False))
    assert res.status is PlanStatus.SEED_ONLY
    assert res.first_feasible_s == res.seed_stage.finished_s
    assert [t.stage for t in res.timeline] == ["lower_bound", "seed"]


def test_without_time_for_the_grid_the_bound_is_the_straight_lines_and_an_ocp_is_not_started() -> None:
    """What cannot be stopped once started is started only when it fits: the grid bound (its estimate over half
    the time left gives the straight-line bound), and a refinement's first round (``ocp.refine.affordable``)."""
    import time

    from kinopt.core.termination import Termination
    from kinopt.ocp.refine import affordable
    from kinopt.ocp.warm_start import guide_warm_start
    from kinopt.planning.stages import bound_stage, grid_bound_cost_s

    pb = pillar_row()
    opts = PlanOptions()
    cost = grid_bound_cost_s(pb)
    assert cost > 0.0
    tight = Termination(time.monotonic() + 0.5 * cost)
    rec = bound_stage(pb, opts, None, termination=tight)
    assert not rec.grid and rec.bound.resolution_m == 0.0 and not rec.bound.connected
    roomy = bound_stage(pb, opts, None, termination=Termination())
    assert roomy.grid and roomy.bound.connected
    warm = guide_warm_start(pb, roomy.bound.path)
    verifier = Verifier(pb)
    assert affordable(pb, warm, verifier, Termination(), opts.ocp)
    assert not affordable(pb, warm, verifier, Termination(time.monotonic() + 1e-3), opts.ocp)
