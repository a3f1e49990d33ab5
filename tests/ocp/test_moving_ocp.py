"""The min-time OCP with moving obstacles: constraints at each collocation point's own time, verified at 10 ms."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from kinopt.core.certificate import Certificate
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import Verifier
from kinopt.ocp import min_time
from kinopt.ocp.min_time import MinTimeOCP, OCPResult
from kinopt.ocp.obstacles import MovingShape, moving_constraint, moving_parameters, moving_shape
from kinopt.ocp.options import OCPOptions
from kinopt.ocp.refine import refine
from kinopt.ocp.warm_start import guide_warm_start

ROOM = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))
START = (1.0, 3.0, 1.5, 0.0, 0.0, 0.0)
GOAL = GoalRegion((9.0, 3.0, 1.5), 0.3)
# From rest, facing the goal: accelerate 2 s over 1 m, then cruise at 1 m/s to the ball's edge.
CLOSED_FORM_S = (8.0 - 0.3) + 1.0
BODY_R = 0.2
# A wall at x = 5 with a 1 m x 1 m window around (5, 3, 1.5).
WALL = (
    Box((5.0, 1.25, 1.5), (0.2, 2.5, 3.0)),
    Box((5.0, 4.75, 1.5), (0.2, 2.5, 3.0)),
    Box((5.0, 3.0, 0.5), (0.2, 1.0, 1.0)),
    Box((5.0, 3.0, 2.5), (0.2, 1.0, 1.0)),
)


def _problem(moving: tuple[MovingObstacle, ...], statics: tuple[Box, ...] = ()) -> PlanningProblem:
    return PlanningProblem(Scene(ROOM, statics, moving=moving), START, GOAL)


def _straight_warm(pb: PlanningProblem) -> Trajectory:
    return guide_warm_start(pb, np.array([START[:3], GOAL.center]))


def _solve(pb: PlanningProblem, **opts: object) -> tuple[OCPResult, Certificate]:
    res = MinTimeOCP(pb, OCPOptions(**opts)).solve(_straight_warm(pb))  # type: ignore[arg-type]
    return res, Verifier(pb).verify(res.trajectory)


def _frozen(pb: PlanningProblem, t: float = 0.0) -> PlanningProblem:
    """The same problem with every moving obstacle frozen at time t as a static one."""
    snaps = tuple(s for s in (ob.snapshot(t) for ob in pb.scene.moving) if s is not None)
    return PlanningProblem(Scene(pb.scene.room, pb.scene.obstacles + snaps), pb.start, pb.goal)


def _crossing(y0: float, vy: float, **shape: object) -> MovingObstacle:
    """A sphere at (5, y0, 1.5) at t = 0 moving along +y at vy [m/s] (crosses the start-goal line at x = 5)."""
    return MovingObstacle.constant_velocity((5.0, y0, 1.5), (0.0, vy, 0.0), ROOM, **shape)  # type: ignore[arg-type]


def test_static_scene_keeps_its_shape_and_closed_form():
    pb = _problem(())
    assert moving_shape(pb.scene) == MovingShape()
    res, cert = _solve(pb)
    assert res.success and cert.passed, cert.reason
    assert res.trajectory.duration == pytest.approx(CLOSED_FORM_S, rel=0.005)


@pytest.mark.parametrize(
    "y0, vy",
    [
        (
            3.0,
            1.0,
        ),  # on the line at t = 0, gone by y = 6.4 at t = 3.4: long before the drone reaches x = 5 (t ~ 5)
        (-1.5, 0.5),  # on the line at t = 9, after the drone has passed x = 5
    ],
)
def test_an_obstacle_passing_early_or_late_costs_nothing(y0, vy):
    pb = _problem((_crossing(y0, vy, radius=0.4),))
    res, cert = _solve(pb)
    assert res.success and cert.passed, cert.reason
    assert res.trajectory.duration == pytest.approx(CLOSED_FORM_S, rel=0.01)
    # The straight line is kept.
    assert np.max(np.abs(res.trajectory.states[:, 1] - 3.0)) < 0.02
    if y0 == 3.0:
        # Frozen where it is at t = 0 the obstacle sits on that line: a time-blind planner would detour.
        frozen = Verifier(_frozen(pb)).verify(res.trajectory)
        assert not frozen.collision_free and frozen.min_clearance_m < -0.3


def test_an_obstacle_reaching_the_line_with_the_drone_makes_it_slow_down_or_deviate():
    """At (5, 0.5) at t = 0 (2.1 m clear of the line) and at y = 3 at t = 5, when the drone gets to x = 5."""
    pb = _problem((_crossing(0.5, 0.5, radius=0.4),))
    frozen_pb = _frozen(pb)
    blind, blind_cert = _solve(frozen_pb)
    assert blind.success and blind_cert.passed, blind_cert.reason
    assert blind.trajectory.duration == pytest.approx(CLOSED_FORM_S, rel=0.01)
    hit = Verifier(pb).verify(blind.trajectory)
    assert not hit.collision_free and hit.min_clearance_m < -0.3
    assert 4.0 < hit.min_clearance_time_s < 6.0

    res, cert = _solve(pb)
    assert res.success and cert.passed, cert.reason
    assert cert.min_clearance_m >= 0.0
    deviation = float(np.max(np.abs(res.trajectory.states[:, 1] - 3.0)))
    assert res.trajectory.duration > blind.trajectory.duration + 0.05 or deviation > 0.3
    assert res.trajectory.duration < 1.1 * CLOSED_FORM_S


def test_fatrop_handles_moving_obstacles_like_ipopt():
    pb = _problem((_crossing(0.5, 0.5, radius=0.4),))
    a, _ = _solve(pb, solver="ipopt")
    b, cert = _solve(pb, solver="fatrop")
    assert b.success and cert.passed, cert.reason
    assert b.trajectory.duration == pytest.approx(a.trajectory.duration, rel=2e-3)


@pytest.mark.slow
def test_window_blocked_until_six_seconds_is_passed_after_the_plug_has_left():
    plug = MovingObstacle((0.0, 6.0), ((5.0, 3.0, 1.5),) * 2, size=(0.3, 1.0, 1.0), after=AfterLast.LEAVE)
    open_res, open_cert = _solve(_problem((), WALL))
    assert open_res.success and open_cert.passed, open_cert.reason
    pb = _problem((plug,), WALL)
    res, cert = _solve(pb)
    assert res.success and cert.passed, cert.reason
    flown = Verifier(pb).fly(res.trajectory)
    # Until the plug leaves the body stays out of its slab (x in [4.85, 5.15] grown by the body radius).
    before = flown.times < 6.0
    assert np.max(flown.states[before, 0]) < 4.85 - BODY_R
    # It slows down (loiters) in front of the window: later than the unblocked plan by more than a second.
    assert res.trajectory.duration > open_res.trajectory.duration + 1.0
    assert res.trajectory.duration < open_res.trajectory.duration + 2.5


@pytest.mark.slow
def test_padding_reuses_the_cached_nlp_and_matches_a_cold_solve():
    # One sphere with 3 waypoints, or three spheres with 4 waypoints: both pad to 4 spheres x 4 waypoints.
    a = MovingObstacle((0.0, 3.0, 6.0), ((5.0, 0.5, 1.5), (5.0, 2.0, 1.5), (5.0, 6.5, 1.5)), radius=0.4)
    b = (
        MovingObstacle(
            (0.0, 2.0, 4.0, 8.0),
            ((5.0, 0.5, 1.5), (5.0, 1.0, 1.5), (5.0, 2.0, 1.5), (5.0, 6.0, 1.5)),
            radius=0.4,
        ),
        MovingObstacle((0.0, 5.0), ((8.0, 5.5, 2.5), (2.0, 5.5, 2.5)), radius=0.2, after=AfterLast.LEAVE),
        MovingObstacle((1.0,), ((3.0, 0.5, 0.5),), radius=0.3),
    )
    pa, pb = _problem((a,)), _problem(b)
    assert moving_shape(pa.scene) == moving_shape(pb.scene) == MovingShape(4, 0, 4)
    min_time.clear_cache()
    first, cert_a = _solve(pa)
    n_built = len(min_time._CACHE)
    again, cert_b = _solve(pb)
    assert not first.cached and first.build_time_s > 0
    assert again.cached and again.build_time_s == 0.0 and len(min_time._CACHE) == n_built
    assert cert_a.passed and cert_b.passed, (cert_a.reason, cert_b.reason)
    min_time.clear_cache()
    cold, _ = _solve(pb)
    assert not cold.cached
    np.testing.assert_allclose(again.trajectory.states, cold.trajectory.states, atol=1e-9)
    assert again.trajectory.duration == pytest.approx(cold.trajectory.duration, abs=1e-9)
    # More waypoints than the pad: a new shape (and a new NLP).
    many = MovingObstacle(
        tuple(float(t) for t in range(5)), tuple((5.0, 0.5 + 0.1 * k, 1.5) for k in range(5)), radius=0.4
    )
    assert moving_shape(_problem((many,)).scene) == MovingShape(4, 0, 8)


def test_growing_obstacle_is_cleared_grown():
    grow = _crossing(0.5, 0.5, radius=0.3, growth_rate=0.2)
    pb = _problem((grow,))
    res, cert = _solve(pb)
    assert res.success and cert.passed, cert.reason
    flown = Verifier(pb).fly(res.trajectory)
    d = grow.signed_distance(flown.states[:, :3], flown.times) - BODY_R
    i = int(np.argmin(d))
    assert d[i] >= 0.0
    # The obstacle had grown substantially where it came closest (0.2 m per m travelled, 0.5 m/s).
    assert grow.growth_at(flown.times[i]) > 0.4
    # Against the ungrown sphere the same plan keeps (at least) that growth more clearance.
    ungrown = MovingObstacle(grow.times, grow.positions, radius=0.3, after=grow.after)
    d0 = ungrown.signed_distance(flown.states[:, :3], flown.times) - BODY_R
    assert float(np.min(d0)) >= float(d[i]) + 0.3


def test_refine_keeps_moving_obstacles_even_far_from_the_warm_start():
    pb = _problem((_crossing(0.5, 0.5, radius=0.4),))
    from kinopt.ocp.options import RefineOptions

    ref = refine(
        pb, _straight_warm(pb), "line", Verifier(pb), None, OCPOptions(), RefineOptions(active_radius_m=-1.0)
    )
    assert ref.verified, ref.certificate.reason
    assert ref.rounds == 1  # in the NLP from round 0, though no static obstacle is


@pytest.mark.parametrize("box", [False, True])
def test_moving_constraint_matches_the_exact_distance(box):
    """With no gap allowance the smooth constraint is conservative by at most its smoothing error, at any time
    (before the first waypoint, between, on padded segments, and after leaving)."""
    shape: dict[str, object] = {"size": (0.6, 0.4, 0.8), "rpy": (0.1, 0.2, 0.7)} if box else {"radius": 0.5}
    ob = MovingObstacle(
        (1.0, 2.0, 4.0),
        ((3.0, 3.0, 1.5), (4.0, 2.0, 1.5), (4.0, 4.0, 2.0)),
        growth_rate=0.1,
        after=AfterLast.LEAVE,
        **shape,  # type: ignore[arg-type]
    )
    sc = Scene(ROOM, moving=(ob,))
    shp = moving_shape(sc)
    assert shp == (MovingShape(0, 4, 4) if box else MovingShape(4, 0, 4))
    par = moving_parameters(sc, shp, 1.0)[: shp.size(box)]  # the obstacle's own row comes first
    ps, ts, req = ca.SX.sym("p", 3), ca.SX.sym("t"), 0.2
    fn = ca.Function("g", [ps, ts], [moving_constraint(ps, ts, 0.0, par, req, shp.segments, box)])
    rng = np.random.default_rng(3)
    pts = rng.uniform((2.0, 1.0, 0.5), (5.0, 5.0, 2.5), (400, 3))
    times = rng.uniform(0.0, 4.0, 400)  # the obstacle leaves at t = 4: its distance is +inf only after
    g = np.array([float(fn(p, t)) for p, t in zip(pts, times, strict=True)])
    exact = ob.signed_distance(pts, times) - req
    outside = (
        exact + req + ob.growth_at(times) >= 0.0
    )  # outside the ungrown shape, where the smoothing is exact
    assert outside.sum() > 300
    assert np.all(g[outside] <= exact[outside] + 1e-9)  # conservative
    assert np.max(exact[outside] - g[outside]) <= 0.04  # by no more than the smoothing errors (a few cm)
    assert np.all(g[~outside] < 0)
    # Once it has left, it no longer constrains anything.
    assert float(fn(ob.positions[-1], 4.5)) > 10.0
