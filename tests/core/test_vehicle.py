import math

import numpy as np
import pytest

from kinopt.core.errors import InvalidBoundsError
from kinopt.core.integrate import rk4_step, rollout_constant
from kinopt.core.vehicle import Body, Bounds, BrokenMotor, Vehicle, dynamics


def test_dynamics_matches_the_model_formula(rng):
    x = rng.uniform(-2, 2, size=(50, 6))
    u = rng.uniform(-1, 1, size=(50, 3))
    f = dynamics(x, u)
    psi, th, v = x[:, 3], x[:, 4], x[:, 5]
    np.testing.assert_allclose(f[:, 0], v * np.cos(psi) * np.cos(th), atol=1e-15)
    np.testing.assert_allclose(
        f[:, 1], v * np.sin(psi) * np.cos(th), atol=1e-15
    )  # not sin(theta): source typo
    np.testing.assert_allclose(f[:, 2], v * np.sin(th), atol=1e-15)
    np.testing.assert_allclose(f[:, 3:], u, atol=1e-15)
    # Speed along the path equals |v|.
    np.testing.assert_allclose(np.linalg.norm(f[:, :3], axis=1), np.abs(v), atol=1e-12)


def test_broken_motor_adds_yaw_bias():
    veh = Vehicle(broken=BrokenMotor(kappa=0.6, eps_psi=0.2))
    x, u = np.zeros(6), np.array([0.1, 0.0, 0.0])
    assert veh.f(x, u, 0)[3] == pytest.approx(0.1)
    assert veh.f(x, u, +1)[3] == pytest.approx(0.3)
    assert veh.f(x, u, -1)[3] == pytest.approx(-0.1)
    assert veh.speed_max(0) == 1.0 and veh.speed_max(1) == pytest.approx(0.6)


def test_dynamics_broadcasts_over_batches(rng):
    x = rng.normal(size=(4, 1, 6))
    u = rng.normal(size=(1, 5, 3))
    f = dynamics(x, u)
    assert f.shape == (4, 5, 6)
    np.testing.assert_allclose(f[2, 3], dynamics(x[2, 0], u[0, 3]))


def test_rk4_exact_on_straight_acceleration():
    veh = Vehicle()
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.2])
    traj = rollout_constant(veh, x0, np.array([0.0, 0.0, 0.5]), 0.1, 20)
    t = 2.0
    assert traj[-1, 0] == pytest.approx(0.2 * t + 0.25 * t * t, abs=1e-12)
    assert traj[-1, 5] == pytest.approx(0.2 + 0.5 * t, abs=1e-12)


def test_rk4_circle_converges_at_fourth_order():
    veh = Vehicle()
    omega, v, T = 0.5, 1.0, 2.0
    x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, v])
    exact = np.array([v / omega * math.sin(omega * T), v / omega * (1 - math.cos(omega * T))])
    errs = []
    for n in (10, 20):
        x = rollout_constant(veh, x0, np.array([omega, 0.0, 0.0]), T / n, n)[-1]
        errs.append(np.linalg.norm(x[:2] - exact))
    assert errs[0] / errs[1] == pytest.approx(16, rel=0.15)


def test_rk4_step_linear_control_is_exact_for_speed():
    veh = Vehicle()
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    # a(t) = t on [0, 1]: v(1) = 1/2, s(1) = 1/6 exactly (polynomials of degree <= 3).
    y = rk4_step(veh, x, np.array([0, 0, 0.0]), np.array([0, 0, 0.5]), np.array([0, 0, 1.0]), 1.0)
    assert y[5] == pytest.approx(0.5, abs=1e-14)
    assert y[0] == pytest.approx(1 / 6, abs=1e-14)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"speed_max": -1.0}, "vehicle.speed_max"),
        ({"theta_max": 1.6}, "vehicle.theta_max"),
        ({"accel_max": float("nan")}, "vehicle.accel_max"),
    ],
)
def test_bad_bounds_raise_typed_errors(kwargs, field):
    with pytest.raises(InvalidBoundsError) as err:
        Bounds(**kwargs)
    assert err.value.field == field


def test_body_sphere_centres_follow_heading_and_pitch():
    body = Body(offsets=((0.3, 0.0, 0.0), (0.0, 0.2, 0.0)), radii=(0.1, 0.1))
    x = np.array([1.0, 2.0, 3.0, math.pi / 2, 0.0, 0.0])
    c = body.sphere_centers(x)
    np.testing.assert_allclose(c[0], [1.0, 2.3, 3.0], atol=1e-12)  # forward is +y at psi = pi/2
    np.testing.assert_allclose(c[1], [0.8, 2.0, 3.0], atol=1e-12)  # left is -x
    x[4] = math.pi / 2 * 0.5
    c = body.sphere_centers(x)
    assert c[0, 2] == pytest.approx(3.0 + 0.3 * math.sin(math.pi / 4))
    assert body.bounding_radius == pytest.approx(0.4)


@pytest.mark.parametrize(
    ("offsets", "radii"),
    [
        (((0.0, 0.0, 0.0),), (0.2,)),
        (((0.5, 0.0, 0.0),), (0.1,)),
        (((0.3, 0.0, 0.4),), (0.1,)),
        (((0.05, 0.0, 0.5),), (0.1,)),  # pointing nearly up: the largest reach is inside the pitch interval
        (((0.3, 0.0, 0.05), (-0.3, 0.0, 0.05), (0.0, 0.3, 0.0), (0.0, -0.3, -0.1)), (0.1, 0.1, 0.1, 0.1)),
    ],
)
def test_body_extent_is_the_farthest_sphere_surface_over_every_heading_and_pitch(offsets, radii):
    body, theta_max = Body(offsets=offsets, radii=radii), 0.7
    psi, theta = np.meshgrid(np.linspace(-np.pi, np.pi, 361), np.linspace(-theta_max, theta_max, 1401))
    states = np.zeros((*psi.shape, 6))
    states[..., 3], states[..., 4] = psi, theta
    reach = (np.abs(body.sphere_centers(states)) + body.radii_array[:, None]).max(axis=(0, 1, 2))
    extent = body.extent_m(theta_max)
    assert extent[2] == pytest.approx(reach[2], abs=1e-5)  # vertically exact
    assert np.all(extent >= reach - 1e-9)  # never short
    assert np.all(extent[:2] <= body.bounding_radius + 1e-12)
    # Level, only the offsets' heights count.
    level = body.extent_m(0.0)[2]
    assert level == pytest.approx(float(np.max(np.abs(body.offsets_array[:, 2]) + body.radii_array)))
