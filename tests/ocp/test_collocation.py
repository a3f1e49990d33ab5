"""Hermite-Simpson collocation's shared pieces (``ocp.collocation``): the midpoint slack of the moving rows."""

from __future__ import annotations

import casadi as ca
import numpy as np

from kinopt.core.integrate import rk4_step
from kinopt.core.vehicle import Body, Bounds, BrokenMotor, Vehicle
from kinopt.ocp.collocation import midpoint_slack

# A fast-turning, slowly-accelerating vehicle with an offset sphere: every term of the bound matters here (the
# turn at speed beats the acceleration, the yaw drift adds to the turn, and the offset sphere's swing while
# hovering beats both).
BOUNDS = Bounds(omega_max=2.0, alpha_max=0.2, accel_max=0.1, theta_max=1.2, speed_max=1.0)
BODY = Body(((0.0, 0.0, 0.0), (0.3, 0.0, 0.1)), (0.15, 0.1))


def _slack_fn(body: Body) -> ca.Function:
    X, U, h = ca.SX.sym("X", 6, 2), ca.SX.sym("U", 3, 2), ca.SX.sym("h")
    umax, bias = ca.SX.sym("umax", 3), ca.SX.sym("bias")
    return ca.Function("slack", [X, U, h, umax, bias], [midpoint_slack(X, U, h, umax, bias, body)])


def _fly(vehicle: Vehicle, x0: np.ndarray, u0: np.ndarray, u1: np.ndarray, h: float, sign: int, n: int = 40):
    """States at 0, h/2 and h under the linear control hold from u0 to u1 (RK4, n fine steps)."""
    x, out, dt = x0, [x0], h / n
    for k in range(n):
        a, b = u0 + (u1 - u0) * k / n, u0 + (u1 - u0) * (k + 1) / n
        x = rk4_step(vehicle, x, a, 0.5 * (a + b), b, dt, sign)
        if k + 1 in (n // 2, n):
            out.append(x)
    return np.array(out)


def test_the_midpoint_slack_bounds_every_sphere_centres_chord_error_and_is_not_vacuous() -> None:
    vehicle = Vehicle(BOUNDS, BODY, BrokenMotor(kappa=0.6, eps_psi=0.3))
    fn, umax = _slack_fn(BODY), BOUNDS.control_max
    rng = np.random.default_rng(0)
    ratios = []
    for case in range(300):
        sign = int(rng.choice([0, 1, -1]))
        x0 = np.array([0.0, 0.0, 1.0, *rng.uniform(-np.pi, np.pi, 1), *rng.uniform(-0.8, 0.8, 1), 0.0])
        x0[5] = rng.uniform(-1.0, 1.0) if case % 3 else 0.0  # a third hover: the offset sphere's swing
        # Controls within their bounds, at their extremes half the time (full turns at full speed).
        u0, u1 = (
            (rng.choice([-1.0, 1.0], 3) if case % 2 else rng.uniform(-1, 1, 3)) * umax,
            rng.uniform(-1, 1, 3) * umax,
        )
        h = float(rng.uniform(0.05, 0.4))
        xs = _fly(vehicle, x0, u0, u1, h, sign)
        c = BODY.sphere_centers(xs)  # (3, n_sph, 3): at 0, h/2, h
        dev = np.linalg.norm(c[1] - 0.5 * (c[0] + c[2]), axis=-1)
        slack = np.asarray(
            fn(np.column_stack([xs[0], xs[2]]), np.column_stack([u0, u1]), h, umax, vehicle.yaw_bias(sign))
        ).ravel()
        assert np.all(dev <= slack + 1e-12), (case, dev, slack)
        ratios.append(float(np.max(dev / slack)))
    # Conservative, but within a factor of a few where the motion is extreme (a looser bound costs clearance).
    assert max(ratios) >= 0.4


def test_a_single_centred_sphere_needs_only_the_path_term() -> None:
    fn = _slack_fn(Body())
    X = np.zeros((6, 2))
    X[5] = (1.0, 1.0)
    h, umax = 0.2, Bounds().control_max
    w = np.hypot(umax[0], umax[1])
    expected = h * h / 8 * (umax[2] + (1.0 + 0.5 * umax[2] * h) * w)
    assert abs(float(fn(X, np.zeros((3, 2)), h, umax, 0.0)) - expected) <= 1e-12


def test_the_moving_row_at_a_midpoint_is_the_chord_midpoint_less_the_slack() -> None:
    """One interval on a turn past a standing sphere: the midpoint's moving row is exactly the chord midpoint's
    distance less the clearance it needs, the slack added to it (``ocp.obstacles.moving_constraint``)."""
    from kinopt.core.geometry.moving import MovingObstacle
    from kinopt.core.geometry.scene import Room, Scene
    from kinopt.ocp.collocation import hermite_simpson_phase
    from kinopt.ocp.obstacles import SMOOTHING_M, moving_parameters, moving_shape

    room = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))
    ball = MovingObstacle((0.0, 20.0), ((3.0, 3.6, 1.5), (3.0, 3.6, 1.5)), radius=0.3)
    scene = Scene(room, moving=(ball,))
    shape = moving_shape(scene)
    params = moving_parameters(scene, shape, 1.0)
    bounds, body = Bounds(), Body()
    X = np.array([[2.5, 3.0, 1.5, 0.3, 0.0, 1.0], [3.4, 3.2, 1.5, 0.6, 0.0, 1.0]]).T
    U = np.array([[0.5, 0.0, 0.0], [0.5, 0.0, 0.2]]).T
    T, required = 0.3, 0.25
    ph = hermite_simpson_phase(
        ca.DM(X), ca.DM(U), ca.DM(T), ca.DM([1.0]), 0.0, ca.DM(bounds.control_max), ca.DM.zeros(0, 1),
        (0, 0, 0), body, ca.DM([required]), shape, ca.DM(params),
    )  # fmt: skip
    knot_row, mid_row = (float(v) for v in ca.evalf(ph.g_obs[0]).full().ravel())
    slack = float(ca.evalf(midpoint_slack(ca.DM(X), ca.DM(U), T, bounds.control_max, 0.0, body)))
    assert 0.01 < slack < 0.02  # 1 - 2 cm on a 0.3 s interval, about the default mesh
    mid = 0.5 * (X[:3, 0] + X[:3, 1])
    centre = np.array([3.0, 3.6, 1.5])
    L = 0.5 * T * 1.0  # half an interval at v_body + 0 (the ball stands still)
    need = np.sqrt((0.3 + required + slack) ** 2 + 0.25 * L * L) + SMOOTHING_M
    dist = np.sqrt(np.sum((mid - centre) ** 2) + SMOOTHING_M**2)
    assert abs(mid_row - (dist - need)) <= 1e-9
    # The knot row takes the knot itself, with no slack, and the longer half-gap on both sides.
    need_k = np.sqrt((0.3 + required) ** 2 + 0.25 * L * L) + SMOOTHING_M
    dist_k = np.sqrt(np.sum((X[:3, 1] - centre) ** 2) + SMOOTHING_M**2)
    assert abs(knot_row - (dist_k - need_k)) <= 1e-9
