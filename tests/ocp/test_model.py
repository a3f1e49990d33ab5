import casadi as ca
import numpy as np

from kinopt.core.vehicle import Body, dynamics
from kinopt.ocp.model import body_sphere_centers, f_casadi


def test_numpy_and_casadi_dynamics_agree(rng):
    xs = ca.SX.sym("x", 6)
    us = ca.SX.sym("u", 3)
    bias = ca.SX.sym("b")
    fn = ca.Function("f", [xs, us, bias], [f_casadi(xs, us, bias)])
    for _ in range(200):
        x = rng.uniform(-4, 4, size=6)
        u = rng.uniform(-1, 1, size=3)
        s = int(rng.choice([-1, 0, 1]))
        eps = float(rng.uniform(0, 0.5))
        got = np.asarray(fn(x, u, s * eps)).reshape(-1)
        np.testing.assert_allclose(got, dynamics(x, u, s, eps), rtol=0, atol=1e-12)


def test_numpy_and_casadi_body_spheres_agree(rng):
    body = Body(offsets=((0.25, 0.0, 0.0), (-0.1, 0.15, 0.05)), radii=(0.1, 0.12))
    xs = ca.SX.sym("x", 6)
    fn = ca.Function("c", [xs], [ca.horzcat(*body_sphere_centers(body, xs))])
    for _ in range(50):
        x = rng.uniform(-2, 2, size=6)
        got = np.asarray(fn(x)).T
        np.testing.assert_allclose(got, body.sphere_centers(x), atol=1e-12)
