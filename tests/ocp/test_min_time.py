import numpy as np
import pytest

from kinopt.core.geometry.scene import Cylinder, Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.ocp import min_time
from kinopt.ocp.min_time import MinTimeOCP
from kinopt.ocp.options import OCPOptions
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from tests.conftest import assert_verified, cluttered_problem, open_room_problem


@pytest.mark.parametrize("speed_max, extra", [(None, 1.0), (0.0, 2.0)])
def test_straight_line_closed_form(speed_max, extra):
    """From rest, facing the goal at its height: T* = (d - r) + 1 s free, (d - r) + 2 s when stopping."""
    d, r = 6.0, 0.3
    pb = open_room_problem(distance=d, radius=r, speed_max=speed_max)
    res = plan(pb, PlanOptions(seed=1, budget_s=30))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    expected = (d - r) + extra
    # The OCP aims at the ball shrunk by its 1 cm goal margin, so allow that too.
    assert res.duration_s == pytest.approx(expected, rel=0.005, abs=0.011)
    assert res.duration_s >= res.lower_bound.time_s - 1e-6
    assert res.lower_bound.time_s == pytest.approx(expected, rel=1e-9)
    assert_verified(pb, res.trajectory)
    if speed_max == 0.0:
        assert abs(res.trajectory.states[-1, 5]) <= 1e-9


@pytest.mark.slow
def test_refined_trajectory_beats_its_seed_and_verifies():
    pb = cluttered_problem()
    for seed in range(3):
        # A full seed budget, so that every run has a seed to compare with.
        res = plan(pb, PlanOptions(seed=seed, budget_s=30, seed_budget_after_ocp_s=30, seed_skip_gap=None))
        assert res.status is PlanStatus.OPTIMAL, res.reason
        assert res.seed is not None and res.duration_s <= res.seed.duration
        assert res.duration_s >= res.lower_bound.time_s
        assert_verified(pb, res.trajectory)
        assert_verified(pb, res.seed)
        assert res.ocp_stage is not None and res.ocp_stage.verified


@pytest.mark.slow
def test_cached_solver_gives_the_cold_answer():
    pb = cluttered_problem()
    first = plan(pb, PlanOptions(seed=4, budget_s=30, seed_budget_after_ocp_s=30, seed_skip_gap=None))
    warm = first.seed
    from kinopt.core.verify import Verifier

    flown = Verifier(pb).fly(warm)
    from kinopt.core.trajectory import Trajectory

    dense = Trajectory(flown.times, flown.states, warm.control_at(flown.times), warm.hold)
    min_time.clear_cache()
    cold = MinTimeOCP(pb).solve(dense)
    cached = MinTimeOCP(pb).solve(dense)
    assert not cold.cached and cold.build_time_s > 0
    assert cached.cached and cached.build_time_s == 0.0
    np.testing.assert_allclose(cached.trajectory.states, cold.trajectory.states, atol=1e-9)
    assert cached.trajectory.duration == pytest.approx(cold.trajectory.duration, abs=1e-9)


@pytest.mark.slow
def test_time_energy_objective_is_slower_but_gentler():
    pb = cluttered_problem()
    fast = plan(pb, PlanOptions(seed=0, budget_s=30))
    from dataclasses import replace

    from kinopt.core.problem import Objective

    gentle = plan(replace(pb, objective=Objective.TIME_ENERGY), PlanOptions(seed=0, budget_s=30))
    assert gentle.status is PlanStatus.OPTIMAL, gentle.reason
    assert gentle.duration_s >= fast.duration_s - 1e-6
    energy = lambda t: float(np.sum(np.abs(t.controls[:, 2])))  # noqa: E731
    assert energy(gentle.trajectory) <= energy(fast.trajectory) + 1e-6


def test_ocp_failure_falls_back_to_the_verified_seed():
    pb = cluttered_problem()
    res = plan(pb, PlanOptions(seed=0, budget_s=30, ocp=OCPOptions(max_iter=2)))
    assert res.status is PlanStatus.SEED_ONLY
    assert "did not converge" in res.reason
    assert res.trajectory is res.seed
    assert_verified(pb, res.trajectory)


def test_thin_pillar_at_a_bend_is_not_cut():
    """The verifier at 5 ms finds no clearance violation between collocation points."""
    scene = Scene(Room((0, 0, 0), (8, 6, 3)), (Cylinder((4.0, 3.0), 0.05, 0.0, 3.0),))
    pb = PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((7.0, 3.0, 1.5), 0.3))
    res = plan(pb, PlanOptions(seed=2, budget_s=30))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    cert = assert_verified(pb, res.trajectory, step_s=0.005)
    assert cert.min_clearance_m > 0.0


def test_ocp_stops_at_its_deadline():
    from kinopt.core.termination import Termination
    from kinopt.core.trajectory import Trajectory
    from kinopt.core.verify import Verifier

    pb = cluttered_problem()
    seed = plan(pb, PlanOptions(seed=0, budget_s=30, refine=False)).seed
    flown = Verifier(pb).fly(seed)
    dense = Trajectory(flown.times, flown.states, seed.control_at(flown.times), seed.hold)
    res = MinTimeOCP(pb, OCPOptions(tol=1e-12, max_iter=3000)).solve(dense, Termination.after(1e-3))
    assert res.solver_status == "Deadline_Reached" and not res.success
    assert res.iterations <= 2


@pytest.mark.slow
def test_goal_yaw_pitch_and_speed_bounds_hold_at_arrival():
    import math
    from dataclasses import replace

    pb = cluttered_problem()
    g = pb.goal
    goal = GoalRegion(
        g.center, g.radius, 0.2, yaw=math.pi / 2, yaw_tolerance=0.1, pitch=-0.3, pitch_tolerance=0.05
    )
    pb = replace(pb, goal=goal)
    res = plan(pb, PlanOptions(seed=0, budget_s=30))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    final = res.trajectory.states[-1]
    assert abs((final[3] - math.pi / 2 + math.pi) % (2 * math.pi) - math.pi) <= 0.1
    assert abs(final[4] + 0.3) <= 0.05
    assert abs(final[5]) <= 0.2 + 1e-9
    cert = assert_verified(pb, res.trajectory)
    assert cert.final_attitude_error_rad == 0.0


@pytest.mark.slow
def test_guide_start_converges_where_the_sampler_has_no_seed():
    """A wall with one small window: the OCP from the lower bound's path succeeds even with no RRT seed."""
    from bench.scenes import wall_window
    from kinopt.planning.format import PlanRequestModel, to_problem

    pb, _ = to_problem(PlanRequestModel.model_validate(wall_window()))
    res = plan(pb, PlanOptions(seed=0, budget_s=30, starts=("guide",), seed_budget_after_ocp_s=0.05))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.ocp_stage is not None and res.ocp_stage.start == "guide"
    assert res.duration_s <= 1.1 * res.lower_bound.time_s
    assert_verified(pb, res.trajectory)


def test_thin_pillar_at_the_inner_corner_of_a_bend_is_not_cut():
    """An L-shaped route around a wall, with a 5 cm pillar just off the wall's corner, where the fastest path
    bends: the result re-flown at 5 ms keeps clear of both."""
    from kinopt.core.geometry.scene import Box

    scene = Scene(
        Room((0, 0, 0), (8, 8, 3)),
        (Box((2.5, 5.5, 1.5), (5.0, 5.0, 3.0)), Cylinder((5.35, 2.65), 0.05, 0.0, 3.0)),
    )
    pb = PlanningProblem(scene, (1.0, 1.5, 1.5, 0, 0, 0), GoalRegion((6.5, 7.0, 1.5), 0.3))
    res = plan(pb, PlanOptions(seed=0, budget_s=30))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    cert = assert_verified(pb, res.trajectory, step_s=0.005)
    assert cert.samples >= res.trajectory.duration / 0.005
    # The route really bends past the pillar: it goes round the corner region on one side of it.
    xy = _flown_xy(pb, res.trajectory)
    assert np.min(np.linalg.norm(xy - np.array([5.35, 2.65]), axis=1)) < 0.6


def _flown_xy(pb: PlanningProblem, traj) -> np.ndarray:
    from kinopt.core.verify import Verifier

    return Verifier(pb, step_s=0.005).fly(traj).states[:, :2]


@pytest.mark.parametrize("margin", [0.0, 0.01, 0.05])
def test_the_ocp_keeps_the_margin_between_its_points(margin):
    """A small ball on the straight line: the OCP's points (knots and midpoints, 0.1 s apart here) hug it at
    the body radius + margin + the between-points allowance, so that the 10 ms re-flight keeps the margin
    everywhere; without the allowance the re-flight cuts in below the margin (by about 1 cm, into the ball at
    margin 0), without the margin term it keeps only the allowance."""
    from kinopt.core.geometry.grid import lower_bound
    from kinopt.core.geometry.scene import Sphere
    from kinopt.core.verify import Verifier
    from kinopt.ocp.warm_start import guide_warm_start

    scene = Scene(Room((0, 0, 0), (8, 6, 3)), (Sphere((4.0, 3.0, 1.5), 0.05),))
    pb = PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((7.0, 3.0, 1.5), 0.3))
    warm = guide_warm_start(pb, lower_bound(pb).path)
    opts = OCPOptions(clearance_margin_m=margin)
    res = MinTimeOCP(pb, opts).solve(warm)
    assert res.success, res.solver_status
    cert = Verifier(pb, required_clearance_m=margin).verify(res.trajectory)
    assert cert.passed, cert.reason
    assert cert.required_clearance_m == margin
    assert margin <= cert.min_clearance_m < margin + 0.02  # the constraint is active: it hugs the ball
    allowance = min_time.clearance_allowance_m(pb, opts, 0, warm, np.full(res.intervals, 1 / res.intervals))
    assert 0.005 < allowance < 0.02
    posed = min_time.planning_options(pb, opts, 0, warm, np.full(res.intervals, 1 / res.intervals))
    assert posed.clearance_margin_m == pytest.approx(margin + allowance)


def test_a_solve_without_the_time_its_nlp_needs_to_a_first_iteration_is_not_started():
    """After a solve the callback knows how long this NLP takes to its first iteration; a solve with less time
    than that left is not started (it could only end past the deadline): the warm start stands, stopped."""
    import time

    from kinopt.core.geometry.grid import lower_bound
    from kinopt.core.termination import Termination
    from kinopt.ocp.warm_start import guide_warm_start

    pb = cluttered_problem()
    warm = guide_warm_start(pb, lower_bound(pb).path)
    ocp = MinTimeOCP(pb, OCPOptions(intervals=30))
    first = ocp.solve(warm)
    assert first.success
    assert ocp.build_cost_s(warm, 30) == 0.0  # cached now
    assert ocp.build_cost_s(warm, 37) > 0.0  # a shape never built
    key = ocp._key(OCPOptions().solver, 30)
    built = min_time.NLP_CACHE.get(key)
    assert built is not None and built.callback.first_s > 0.0
    short = Termination(time.monotonic() + 0.5 * built.callback.first_s)
    res = ocp.solve(warm, short)
    assert not res.success and res.solver_status == "Deadline_Reached" and res.iterations == 0
    np.testing.assert_allclose(res.trajectory.duration, warm.duration)


def test_a_slow_field_build_does_not_price_box_nlps_out(monkeypatch: pytest.MonkeyPatch) -> None:
    """The build rate is learned per kind of NLP: a distance-field build far slower per counted instruction
    raises the estimate of field NLPs only (it once priced a box-only replan out of its 5 s budget)."""
    from kinopt.core.geometry.grid import lower_bound
    from kinopt.ocp.nlp_size import NLPShape
    from kinopt.ocp.obstacles import MovingShape
    from kinopt.ocp.warm_start import guide_warm_start

    monkeypatch.setattr(min_time, "_BUILD_RATE", {False: 2e-6, True: 2e-6})
    pb = cluttered_problem()
    warm = guide_warm_start(pb, lower_bound(pb).path)
    ocp = MinTimeOCP(pb, OCPOptions())
    before = ocp.build_cost_s(warm, 41)  # a shape never built
    field_shape = NLPShape.of(40, (0, 0, 0), MovingShape(), pb.vehicle.body, field=True)
    min_time._learn_build_rate(10.0, field_shape)
    assert min_time._BUILD_RATE[True] > 10 * 2e-6
    assert ocp.build_cost_s(warm, 41) == pytest.approx(before)
    box_shape = NLPShape.of(40, (1, 0, 0), MovingShape(), pb.vehicle.body)
    min_time._learn_build_rate(10.0, box_shape)
    assert ocp.build_cost_s(warm, 41) > 10 * before


def test_the_lifted_midpoint_is_the_interpolants_and_its_clearance_row_reads_it():
    """The NLP's midpoint positions are variables of their own (``ocp.min_time``): three equality rows per
    interval tie each to the Hermite interpolant of its knots, and the midpoint's clearance row reads it. At
    the warm start (midpoints on the interpolant) those rows are zero; moving one midpoint by d moves exactly
    its interval's three rows by d, and moving it into the pillar makes its clearance row negative."""
    from dataclasses import replace

    from kinopt.core.geometry.grid import lower_bound
    from kinopt.ocp.bounds import problem_data
    from kinopt.ocp.collocation import MIDPOINT_ROWS
    from kinopt.ocp.warm_start import guide_warm_start

    scene = Scene(Room((0, 0, 0), (8, 6, 3)), (Cylinder((4.0, 3.0), 0.5, 0.0, 3.0),))
    pb = PlanningProblem(scene, (1.0, 3.2, 1.5, 0, 0, 0), GoalRegion((7.0, 3.2, 1.5), 0.3))
    warm = guide_warm_start(pb, lower_bound(pb).path)
    ocp, n = MinTimeOCP(pb), 20
    key = ocp._key(ocp.options.solver, n)
    assert key.lifted and not replace(key, counts=(0, 0, 0)).lifted  # nothing to lift without obstacles
    built, _ = min_time._get(key)
    data = problem_data(pb, ocp.options, 0, warm, n, None)
    lbx, ubx, w0, lbg, ubg, p = min_time._arrays(built, data, key.final_yaw)
    g_fn = built.solver.get_function("nlp_g")
    rows = 6 + MIDPOINT_ROWS + 4 + built.obs_rows  # one interval's, interval by interval
    assert len(lbg) == n * rows + 1
    mid = np.concatenate([np.arange(k * rows + 6, k * rows + 9) for k in range(n)])
    assert np.all(lbg[mid] == 0.0) and np.all(ubg[mid] == 0.0)  # equalities
    g0 = np.asarray(g_fn(w0, p)).ravel()
    assert np.max(np.abs(g0[mid])) < 1e-9  # the warm start's midpoints are its interpolant's

    k, m0 = 10, 1 + 9 * (n + 1)  # interval 10's midpoint position in w
    w = w0.copy()
    w[m0 + 3 * k : m0 + 3 * k + 3] += [0.1, -0.2, 0.05]
    g = np.asarray(g_fn(w, p)).ravel()
    np.testing.assert_allclose(
        g[k * rows + 6 : k * rows + 9] - g0[k * rows + 6 : k * rows + 9], [0.1, -0.2, 0.05]
    )
    others = np.setdiff1d(mid, np.arange(k * rows + 6, k * rows + 9))
    assert np.max(np.abs(g[others] - g0[others])) < 1e-12
    # Its clearance rows (the knot's, then the midpoint's) read the lifted position: at the pillar's axis
    # the midpoint's is negative, the knot's unchanged.
    w[m0 + 3 * k : m0 + 3 * k + 3] = [4.0, 3.0, 1.5]
    g = np.asarray(g_fn(w, p)).ravel()
    knot_row, mid_row = k * rows + 13, k * rows + 14
    assert g[mid_row] < min(g0[mid_row], 0.0) - 0.03  # inside, the row is -(required)^2
    assert g[knot_row] == pytest.approx(g0[knot_row], abs=1e-12)


@pytest.mark.slow
def test_zero_initial_multipliers_let_a_guide_far_from_feasible_converge_in_fewer_iterations():
    """The two windows' guide (the grid's path at full speed through two windows at different heights: corners
    no turn rate flies): from IPOPT's least-squares multipliers it crawls to feasibility, from zero it does not.
    Iteration counts, not times: the same NLP and IPOPT build give the same counts."""
    from bench.scenes import two_windows
    from kinopt.core.geometry.grid import lower_bound
    from kinopt.ocp.min_time import MinTimeOCP
    from kinopt.ocp.options import OCPOptions
    from kinopt.ocp.warm_start import guide_warm_start
    from kinopt.planning.format import PlanRequestModel, to_problem
    from kinopt.planning.stages import start_ocp_options

    problem, _ = to_problem(PlanRequestModel.model_validate(two_windows()))
    guide = guide_warm_start(problem, lower_bound(problem).path)
    least_squares = MinTimeOCP(problem, OCPOptions()).solve(guide)
    zero = MinTimeOCP(problem, start_ocp_options("guide", OCPOptions())).solve(guide)
    assert least_squares.success and zero.success
    assert zero.iterations <= 0.6 * least_squares.iterations
    assert zero.trajectory.duration == pytest.approx(least_squares.trajectory.duration, rel=2e-3)
    assert not start_ocp_options("seed", OCPOptions()).zero_multipliers  # a seed flies its own dynamics
    assert start_ocp_options("guide2", OCPOptions()).zero_multipliers
