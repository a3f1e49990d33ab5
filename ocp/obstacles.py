"""Smooth, conservative obstacle-clearance constraints for IPOPT.

Exact signed distances to boxes and cylinders have kinks (max, |.|) that stall Newton-type solvers. Here
``|z|`` is replaced by ``sqrt(z^2 + d^2) - d`` (never larger than |z|) and ``max(q, 0)`` by
``(q + sqrt(q^2 + d^2)) / 2`` (never smaller, by at most d/2). The smoothed "outside distance" therefore
overestimates the true one by at most ``d/2 * sqrt(k)`` for a k-dimensional kink, and that amount is added to the
required clearance: a point satisfying the smooth constraint is at least ``required`` away from the true shape.
Spheres need no smoothing. Obstacle data enter as NLP parameters, so one solver serves every scene of the same
shape (counts per type).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from core.scene import Box, Cylinder, Scene, Sphere

SMOOTHING_M = 0.01

SPHERE_PARAMS = 4  # cx, cy, cz, r
BOX_PARAMS = 15  # cx, cy, cz, hx, hy, hz, R (9, row-major body-to-world)
CYLINDER_PARAMS = 5  # cx, cy, r, zc, hz


def _sabs(z: Any) -> Any:
    return ca.sqrt(z * z + SMOOTHING_M**2) - SMOOTHING_M


def _srelu(q: Any) -> Any:
    return 0.5 * (q + ca.sqrt(q * q + SMOOTHING_M**2))


def sphere_constraint(p: Any, par: Any, required: Any) -> Any:
    """>= 0 iff the point p is at least ``required`` from the sphere."""
    d = p - par[0:3]
    return ca.dot(d, d) - (par[3] + required) ** 2


def box_constraint(p: Any, par: Any, required: Any) -> Any:
    R = ca.reshape(par[6:15], 3, 3).T  # stored row-major
    local = ca.mtimes(R.T, p - par[0:3])
    q = ca.vertcat(*[_srelu(_sabs(local[i]) - par[3 + i]) for i in range(3)])
    need = required + 0.5 * SMOOTHING_M * math.sqrt(3)
    return ca.dot(q, q) - need**2


def cylinder_constraint(p: Any, par: Any, required: Any) -> Any:
    dx, dy = p[0] - par[0], p[1] - par[1]
    dr = ca.sqrt(dx * dx + dy * dy + SMOOTHING_M**2) - SMOOTHING_M - par[2]
    dz = _sabs(p[2] - par[3]) - par[4]
    q1, q2 = _srelu(dr), _srelu(dz)
    need = required + 0.5 * SMOOTHING_M * math.sqrt(2)
    return q1 * q1 + q2 * q2 - need**2


def obstacle_counts(scene: Scene) -> tuple[int, int, int]:
    """(spheres, boxes, cylinders): the shape key of the obstacle parameters."""
    obs = scene.obstacles
    return (
        sum(isinstance(o, Sphere) for o in obs),
        sum(isinstance(o, Box) for o in obs),
        sum(isinstance(o, Cylinder) for o in obs),
    )


def obstacle_parameters_size(counts: tuple[int, int, int]) -> int:
    """Length of the obstacle parameter vector for (spheres, boxes, cylinders) counts."""
    return counts[0] * SPHERE_PARAMS + counts[1] * BOX_PARAMS + counts[2] * CYLINDER_PARAMS


def obstacle_parameters(scene: Scene) -> np.ndarray:
    """Flat parameter vector: all spheres, then all boxes, then all cylinders (layouts above)."""
    sph, box, cyl = [], [], []
    for o in scene.obstacles:
        if isinstance(o, Sphere):
            sph.append([*o.center, o.radius])
        elif isinstance(o, Box):
            box.append([*o.center, *o.half_extents, *o.rotation.reshape(-1)])
        elif isinstance(o, Cylinder):
            cyl.append([*o.center_xy, o.radius, 0.5 * (o.z_min + o.z_max), 0.5 * (o.z_max - o.z_min)])
    parts = [np.asarray(v, dtype=float).reshape(-1) for v in (sph, box, cyl)]
    return np.concatenate(parts) if parts else np.zeros(0)


_KINDS = (
    (sphere_constraint, SPHERE_PARAMS),
    (box_constraint, BOX_PARAMS),
    (cylinder_constraint, CYLINDER_PARAMS),
)


def clearance_constraints(p: Any, params: Any, counts: tuple[int, int, int], required: Any) -> list[Any]:
    """Constraint rows (>= 0 when clear), one per obstacle, for points p (3, M): each row is (1, M).

    Each obstacle kind is one CasADi function mapped over the M points, so building the NLP costs one
    Python call per obstacle, not per obstacle and point."""
    out: list[Any] = []
    off = 0
    m = int(p.shape[1])
    for (fn, size), n in zip(_KINDS, counts, strict=True):
        if n == 0:
            continue
        ps, pars, req = ca.SX.sym("p", 3), ca.SX.sym("par", size), ca.SX.sym("req")
        mapped = ca.Function(fn.__name__, [ps, pars, req], [fn(ps, pars, req)]).map(m)
        for _ in range(n):
            out.append(mapped(p, params[off : off + size], required))
            off += size
    return out
