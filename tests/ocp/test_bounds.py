"""ocp.bounds: the walls' bounds on the body's centre, by the body's reach along each axis."""

import math

import numpy as np
import pytest

from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.vehicle import Body, Vehicle
from kinopt.ocp.bounds import fitted_pitch_rad, problem_data
from kinopt.ocp.min_time import MinTimeOCP
from kinopt.ocp.options import OCPOptions
from kinopt.ocp.warm_start import guide_warm_start
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from tests.conftest import assert_verified


def _low_room(height: float = 0.9, body: Body | None = None) -> PlanningProblem:
    """An 8 x 4 m room ``height`` high; a body with one sphere 0.5 m ahead of its centre (level, 0.2 m tall;
    pitched to the default 60 degrees, 1.07 m)."""
    body = body or Body(offsets=((0.5, 0.0, 0.0),), radii=(0.1,))
    z = height / 2
    return PlanningProblem(
        Scene(Room((0.0, 0.0, 0.0), (8.0, 4.0, height))),
        (1.0, 1.0, z, 0.0, 0.0, 0.0),
        GoalRegion((7.0, 3.0, z), 0.2),
        vehicle=Vehicle(body=body),
    )


def _data(problem: PlanningProblem, opt: OCPOptions, n: int = 20):
    warm = guide_warm_start(problem, np.array([problem.start_array[:3], problem.goal.center_array]))
    return problem_data(problem, opt, 0, warm, n, None)


def test_a_single_sphere_keeps_its_radius_from_every_wall():
    problem = _low_room(3.0, Body())
    opt = OCPOptions()
    data = _data(problem, opt)
    r = 0.2 + opt.clearance_margin_m
    np.testing.assert_allclose(data.x_lo[1:, :3], np.tile([r, r, r], (20, 1)))
    np.testing.assert_allclose(data.x_hi[1:, :3], np.tile([8.0 - r, 4.0 - r, 3.0 - r], (20, 1)))
    assert data.theta_max == pytest.approx(problem.vehicle.bounds.theta_max * (1 - opt.bound_backoff))
    assert data.unfit == ""


def test_a_room_lower_than_the_pitched_body_is_flown_at_the_pitch_at_which_it_fits():
    problem, opt = _low_room(), OCPOptions()
    data = _data(problem, opt)
    theta, m = data.theta_max, opt.clearance_margin_m
    assert 0.0 < theta < problem.vehicle.bounds.theta_max * 0.99
    np.testing.assert_allclose(data.x_hi[1:, 4], theta)
    np.testing.assert_allclose(data.x_lo[1:, 4], -theta)
    assert data.unfit == "" and np.all(data.x_lo[1:, 2] <= data.x_hi[1:, 2])
    # At the pitch bound and the height bound the sphere touches the ceiling less the margin, not more.
    for pitch, z in ((theta, data.x_hi[1, 2]), (-theta, data.x_lo[1, 2])):
        c = problem.vehicle.body.sphere_centers(np.array([4.0, 2.0, z, 0.3, pitch, 0.0]))[0]
        top, bottom = c[2] + 0.1, c[2] - 0.1
        assert max(top - (0.9 - m), m - bottom) == pytest.approx(0.0, abs=1e-6)
    # The body's vertical reach at that pitch is half the room's height less the margins: no more pitch fits.
    body = problem.vehicle.body
    assert fitted_pitch_rad(body, 0.9 - 2 * m, 1.0) == pytest.approx(theta, abs=1e-9)
    assert body.extent_m(theta + 1e-4)[2] > 0.5 * (0.9 - 2 * m)


def test_the_low_room_is_planned_with_the_pitch_it_leaves():
    """The sampler drew positions where the body pitched to the bound would not fit: a crash (HTTP 500)."""
    problem = _low_room()
    res = plan(problem, PlanOptions(seed=0, budget_s=10.0))
    assert res.status == "optimal"
    assert_verified(problem, res.trajectory)
    theta = _data(problem, OCPOptions()).theta_max
    assert float(np.max(np.abs(res.trajectory.states[:, 4]))) <= theta + 1e-6


def test_a_body_that_does_not_fit_even_level_is_not_posed():
    problem = _low_room(0.9, Body(offsets=((0.0, 0.0, 0.0),), radii=(0.3,)))
    opt = OCPOptions(clearance_margin_m=0.2)  # 0.5 m up and down in a 0.9 m room
    data = _data(problem, opt)
    assert "along z" in data.unfit and "0.500 m" in data.unfit
    assert fitted_pitch_rad(problem.vehicle.body, 0.9 - 0.4, 1.0) == 0.0
    warm = guide_warm_start(problem, np.array([problem.start_array[:3], problem.goal.center_array]))
    res = MinTimeOCP(problem, opt).solve(warm)
    assert not res.success and res.iterations == 0 and res.solver_status.startswith("not posed")
    assert math.isinf(res.objective)
