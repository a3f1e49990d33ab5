"""GuideFlight: the guide path flown stop-turn-go, and the RRT's use of it when its search finds nothing."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from kinopt.core.errors import NoSolutionFound
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.planners import rrt as rrt_module
from kinopt.core.planners.flight import BOUND_FRACTION, GuideFlight
from kinopt.core.planners.options import TreeOptions
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Vehicle
from kinopt.core.verify import Verifier
from kinopt.planning.options import PlanOptions
from kinopt.planning.stages import seed_stage
from tests.conftest import assert_verified

MARGIN = 0.03
ROOM = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))


def _problem(
    scene: Scene, start=(1.0, 1.0, 1.5, 0.0, 0.0, 0.0), goal=(8.0, 5.0, 1.5), vehicle=None, **goal_kw
):
    return PlanningProblem(scene, start, GoalRegion(goal, 0.3, **goal_kw), vehicle or Vehicle())


def _flight(pb: PlanningProblem) -> GuideFlight:
    planner = RRTPlanner(TreeOptions(clearance_margin_m=MARGIN))
    return GuideFlight(pb, lambda t: planner.valid_prefix(pb, t), planner.clearance_of(pb), 0.1, MARGIN)


def _trajectory(pb: PlanningProblem, edge) -> Trajectory:
    return RRTPlanner()._trajectory(pb, edge)


def _bang_cruise_bang_s(length: float, v: float, a: float) -> float:
    return length / v + v / a if length >= v * v / a else 2.0 * math.sqrt(length / a)


def test_an_l_shaped_path_is_flown_exactly_stopping_at_its_corner():
    pb = _problem(Scene(ROOM))
    path = np.array([[1.0, 1.0, 1.5], [6.0, 1.0, 1.5], [6.0, 5.0, 2.5], [8.0, 5.0, 1.5]])
    edge = _flight(pb).along(path)
    assert edge is not None
    traj = _trajectory(pb, edge)
    assert traj.hold is ControlHold.ZERO_ORDER
    assert_verified(pb, traj)
    b, f = pb.vehicle.bounds, BOUND_FRACTION
    v, a = f * b.speed_max, f * b.accel_max
    # Each corner is a knot at rest on the vertex; the straight pieces between do not leave the segment.
    for vertex in path[1:]:
        at = np.flatnonzero(np.linalg.norm(traj.states[:, :3] - vertex, axis=1) < 1e-9)
        assert at.size >= 1 and np.all(np.abs(traj.states[at, 5]) < 1e-12)
    # The duration in closed form: per segment, the turns at rest at the rate bounds and bang-cruise-bang.
    expected, psi, theta = 0.0, 0.0, 0.0
    for p, q in zip(path[:-1], path[1:], strict=True):
        d = q - p
        new_psi = math.atan2(d[1], d[0])
        new_theta = math.atan2(d[2], math.hypot(d[0], d[1]))
        expected += abs(math.remainder(new_psi - psi, 2 * math.pi)) / (f * b.omega_max)
        expected += abs(new_theta - theta) / (f * b.alpha_max)
        expected += _bang_cruise_bang_s(float(np.linalg.norm(d)), v, a)
        psi, theta = new_psi, new_theta
    assert traj.duration == pytest.approx(expected, rel=1e-12)
    assert np.max(np.abs(traj.states[:, 5])) <= v + 1e-12


def test_collinear_vertices_are_flown_through_and_a_moving_start_brakes_first():
    pb = _problem(Scene(ROOM), start=(1.0, 1.0, 1.5, 0.0, 0.0, 0.8), goal=(8.0, 1.0, 1.5))
    path = np.array([[1.0, 1.0, 1.5], [3.0, 1.0, 1.5], [5.0, 1.0, 1.5], [8.0, 1.0, 1.5]])
    edge = _flight(pb).along(path)
    assert edge is not None
    a = BOUND_FRACTION * pb.vehicle.bounds.accel_max
    assert edge.controls[0, 2] == pytest.approx(-a) and edge.durations[0] == pytest.approx(0.8 / a)
    # Braked, then one straight flight: no stop at 3 or 5 m (accelerate, cruise, brake).
    assert len(edge.durations) == 4
    assert_verified(pb, _trajectory(pb, edge))


def test_a_segment_steeper_than_the_pitch_bound_is_not_flown():
    pb = _problem(Scene(ROOM), goal=(1.0, 1.0, 2.7))
    assert _flight(pb).along(np.array([[1.0, 1.0, 1.5], [1.0, 1.0, 2.7]])) is None


def test_a_path_through_an_obstacle_is_not_flown():
    pb = _problem(Scene(ROOM, (Box((4.0, 1.0, 1.5), (0.4, 0.4, 3.0)),)), goal=(8.0, 1.0, 1.5))
    assert _flight(pb).along(np.array([[1.0, 1.0, 1.5], [8.0, 1.0, 1.5]])) is None


def test_a_segment_that_grazes_an_obstacle_is_pushed_off_it():
    """A guide's segments keep their clearance at samples only: one passing 5 mm under the margin between two
    of them is flown through a point pushed off the obstacle, and the whole flight keeps the margin."""
    radius = Vehicle().body.bounding_radius
    # The box's face at y = 1.0 - (radius + margin - 0.005): the straight line along y = 1 is 5 mm too close.
    face = 1.0 - (radius + MARGIN - 0.005)
    box = Box((5.0, face - 0.5, 1.5), (0.4, 1.0, 3.0))
    pb = _problem(Scene(ROOM, (box,)), goal=(8.0, 1.0, 1.5))
    edge = _flight(pb).along(np.array([[1.0, 1.0, 1.5], [8.0, 1.0, 1.5]]))
    assert edge is not None
    traj = _trajectory(pb, edge)
    cert = assert_verified(pb, traj)
    assert cert.min_clearance_m >= MARGIN - 1e-6
    # It went round: a stop off the line, on the free side.
    assert np.max(traj.states[:, 1]) > 1.0 + 0.004


def test_a_broken_vehicle_cancels_its_yaw_drift():
    broken = dataclasses.replace(Vehicle(), mode_sign=1)
    pb = _problem(Scene(ROOM), vehicle=broken)
    path = np.array([[1.0, 1.0, 1.5], [6.0, 1.0, 1.5], [8.0, 5.0, 1.5]])
    edge = _flight(pb).along(path)
    assert edge is not None
    traj = dataclasses.replace(_trajectory(pb, edge), sign=1)  # flown with the drift, as the verifier does
    flown = Verifier(pb, step_s=0.01).fly(traj)
    np.testing.assert_allclose(flown.states[-1, :3], path[-1], atol=1e-6)
    assert np.max(np.abs(traj.controls[:, 0])) <= pb.vehicle.bounds.omega_max
    assert_verified(pb, traj)


def test_the_goal_yaw_and_pitch_are_turned_to_at_the_end():
    pb = _problem(Scene(ROOM), goal=(8.0, 1.0, 1.5), yaw=math.pi / 2, pitch=0.2, pitch_tolerance=0.05)
    edge = _flight(pb).along(np.array([[1.0, 1.0, 1.5], [8.0, 1.0, 1.5]]))
    assert edge is not None
    end = edge.states[-1]
    assert math.remainder(end[3] - math.pi / 2, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert end[4] == pytest.approx(0.2, abs=1e-9)
    assert_verified(pb, _trajectory(pb, edge))


def _slot_problem() -> PlanningProblem:
    """A wall across the room whose one passage is a slot 4 cm wider than the body on each side."""
    r = Vehicle().body.bounding_radius
    lo, hi = 3.0 - (r + 0.04), 3.0 + (r + 0.04)
    walls = (Box((5.0, lo / 2, 1.5), (0.2, lo, 3.0)), Box((5.0, (hi + 6.0) / 2, 1.5), (0.2, 6.0 - hi, 3.0)))
    return _problem(Scene(ROOM, walls), goal=(9.0, 5.0, 1.5))


def test_the_rrt_flies_the_guide_after_its_iterations_where_its_search_finds_nothing():
    pb = _slot_problem()
    options = TreeOptions(guide_flight_after=40)
    res = RRTPlanner(options).solve(pb, Termination.after(60), np.random.default_rng(0))
    assert res.iterations == 40
    assert_verified(pb, res.trajectory)
    # The same search without the flight, given the same iterations (a node cap), finds nothing.
    with pytest.raises(NoSolutionFound):
        RRTPlanner(dataclasses.replace(options, guide_flight_after=-1, max_nodes=41)).solve(
            pb, Termination.after(60), np.random.default_rng(0)
        )
    again = RRTPlanner(options).solve(pb, Termination.after(60), np.random.default_rng(0))
    np.testing.assert_array_equal(again.trajectory.states, res.trajectory.states)


def test_the_pipelines_seed_for_another_class_never_flies_the_guide(monkeypatch):
    calls: list[int] = []
    real = RRTPlanner._guide_flight

    def counted(self, ctx):
        calls.append(1)
        return real(self, ctx)

    monkeypatch.setattr(rrt_module.RRTPlanner, "_guide_flight", counted)
    pb = _slot_problem()
    options = PlanOptions(seed=0, budget_s=30.0, seed_budget_after_ocp_s=30.0)
    options = dataclasses.replace(options, rrt=dataclasses.replace(options.rrt, guide_flight_after=0))
    verifier = Verifier(pb)
    first = seed_stage(pb, options, verifier, Termination.after(30.0), None, after_ocp=False)
    assert first.trajectory is not None and calls
    calls.clear()
    capped = dataclasses.replace(
        options, rrt=dataclasses.replace(options.rrt, guide_flight_after=0, max_nodes=30)
    )
    seed_stage(pb, capped, verifier, Termination.after(30.0), None, after_ocp=True)
    assert calls == []


def test_a_hover_goal_is_reached_at_rest_exactly():
    """A goal that bounds the final speed to zero: the braking's round-off (1e-17 m/s) would miss it."""
    pb = _problem(Scene(ROOM), goal=(8.0, 5.0, 1.5), speed_max=0.0)
    edge = _flight(pb).along(np.array([[1.0, 1.0, 1.5], [6.0, 1.0, 1.5], [8.0, 5.0, 1.5]]))
    assert edge is not None and edge.states[-1, 5] == 0.0
    assert_verified(pb, _trajectory(pb, edge))


@pytest.mark.parametrize("eps, flies", [(0.2, True), (0.3, False), (0.6, False)])
def test_a_drift_that_leaves_too_little_of_the_yaw_rate_bound_gets_no_flight(eps, flies):
    """Holding a heading commands minus the drift: at eps above omega_max (0.524) that alone breaks the control
    bound, and below half the bound left to turn with the turns take minutes."""
    vehicle = dataclasses.replace(Vehicle(), mode_sign=1)
    vehicle = dataclasses.replace(vehicle, broken=dataclasses.replace(vehicle.broken, eps_psi=eps))
    pb = _problem(Scene(ROOM), goal=(8.0, 1.0, 1.5), vehicle=vehicle)
    edge = _flight(pb).along(np.array([[1.0, 1.0, 1.5], [8.0, 1.0, 1.5]]))
    assert (edge is not None) is flies
    if edge is not None:
        assert np.max(np.abs(edge.controls[:, 0])) <= vehicle.bounds.omega_max
        assert_verified(pb, dataclasses.replace(_trajectory(pb, edge), sign=1))


def test_a_moving_start_that_would_brake_into_a_wall_gets_no_flight():
    box = Box((2.1, 1.0, 1.5), (0.2, 2.0, 3.0))
    pb = _problem(Scene(ROOM, (box,)), start=(1.0, 1.0, 1.5, 0.0, 0.0, 1.0), goal=(1.0, 5.0, 1.5))
    assert _flight(pb).along(np.array([[1.0, 1.0, 1.5], [1.0, 5.0, 1.5]])) is None
