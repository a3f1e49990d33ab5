"""The vehicle model in CasADi symbols: the same ``core.vehicle.derivative_terms`` the sampler uses."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.vehicle import Body, derivative_terms


def f_casadi(x: Any, u: Any, yaw_bias: Any = 0.0) -> Any:
    """``f(x, u, s)`` for CasADi column vectors x (6,) and u (3,); ``yaw_bias = s * eps_psi`` [rad/s]."""
    xs = [x[i] for i in range(6)]
    us = [u[i] for i in range(3)]
    return ca.vertcat(*derivative_terms(xs, us, 1.0, yaw_bias, ca.cos, ca.sin))


def body_sphere_centers(body: Body, x: Any) -> list[Any]:
    """World centres (3,) of each body sphere for a CasADi state x, matching ``Body.sphere_centers``."""
    pos = x[0:3]
    if body.is_single_centered_sphere:
        return [pos]
    psi, theta = x[3], x[4]
    fwd = ca.vertcat(ca.cos(psi) * ca.cos(theta), ca.sin(psi) * ca.cos(theta), ca.sin(theta))
    left = ca.vertcat(-ca.sin(psi), ca.cos(psi), 0)
    up = ca.cross(fwd, left)
    return [pos + o[0] * fwd + o[1] * left + o[2] * up for o in np.asarray(body.offsets, dtype=float)]
