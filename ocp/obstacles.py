"""Smooth, conservative obstacle-clearance constraints for IPOPT.

Exact signed distances to boxes and cylinders have kinks (max, |.|) that stall Newton-type solvers. Here
``|z|`` is replaced by ``sqrt(z^2 + d^2) - d`` (never larger than |z|) and ``max(q, 0)`` by
``(q + sqrt(q^2 + d^2)) / 2`` (never smaller, by at most d/2). The smoothed "outside distance" therefore
overestimates the true one by at most ``d/2 * sqrt(k)`` for a k-dimensional kink, and that amount is added to the
required clearance: a point satisfying the smooth constraint is at least ``required`` away from the true shape.
Spheres need no smoothing. Obstacle data enter as NLP parameters, so one solver serves every scene of the same
shape (counts per type).

Moving obstacles (``core.geometry.moving``) get their own rows, evaluated at each point's time and padded to a fixed
shape (:class:`MovingShape`, :func:`moving_parameters`, :func:`moving_constraint`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Box, Cylinder, Scene, Sphere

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


# -- moving obstacles ------------------------------------------------------------------------------------------
# A moving obstacle's constraint is evaluated at each collocation point's own time t = t0 + T * tau_cum (T the
# free final time), so the NLP sees where the obstacle is when the drone is there. Waypoints are parameters; a
# scene is padded to a fixed shape (waypoint count, obstacle count) so that replans with updated predictions
# reuse one cached NLP.

WAYPOINT_PADS = (4, 8, 16, 32, 64)  # from 4: a prediction that drops a passed waypoint keeps its shape
MOVING_COUNT_PAD = 4
LEAVE_GAIN_M_PER_S = (
    50.0  # a left obstacle's distance grows this fast after its last waypoint: continuous, soon huge
)
DUMMY_OFFSET_M = 100.0  # padding obstacles sit this far beyond the room's upper corner
MOVING_HEAD = 7  # v_rel, t_leave, leave_gain, radius (0 for a box), p0 (3)
MOVING_BOX_TAIL = 12  # half extents (3), R (9, row-major body-to-world)


@dataclass(frozen=True)
class MovingShape:
    """Padded shape of a scene's moving obstacles (part of the NLP cache key): sphere and box counts (each a
    multiple of ``MOVING_COUNT_PAD``) and waypoints per obstacle (one of ``WAYPOINT_PADS``, or a larger power
    of two); all zero without moving obstacles."""

    spheres: int = 0
    boxes: int = 0
    waypoints: int = 0

    @property
    def count(self) -> int:
        return self.spheres + self.boxes

    @property
    def segments(self) -> int:
        return max(self.waypoints - 1, 0)

    def size(self, box: bool) -> int:
        """Parameters per obstacle of one kind."""
        return MOVING_HEAD + 6 * self.segments + (MOVING_BOX_TAIL if box else 0)

    @property
    def parameters_size(self) -> int:
        return self.spheres * self.size(False) + self.boxes * self.size(True)


def _pad_count(n: int) -> int:
    return MOVING_COUNT_PAD * math.ceil(n / MOVING_COUNT_PAD)


def moving_shape(scene: Scene) -> MovingShape:
    """The padded shape of ``scene.moving`` (see :class:`MovingShape`)."""
    if not scene.moving:
        return MovingShape()
    k = max(max(len(ob.times) for ob in scene.moving), 2)
    pad = next((p for p in WAYPOINT_PADS if p >= k), 1 << (k - 1).bit_length())
    n_sph = sum(ob.is_sphere for ob in scene.moving)
    return MovingShape(_pad_count(n_sph), _pad_count(len(scene.moving) - n_sph), pad)


def _moving_row(ob: MovingObstacle, segments: int, v_body: float) -> list[float]:
    """One obstacle's parameters: head, segment start times (S), 1/durations (S), displacements (3S,
    segment-major), growth per segment (S), then a box's half extents and rotation."""
    t = np.asarray(ob.times, dtype=float)
    p = np.asarray(ob.positions, dtype=float)
    n_pad = segments + 1 - len(t)
    # Padding repeats the last waypoint at later times: zero-length segments that change nothing.
    t = np.concatenate([t, t[-1] + 1.0 + np.arange(n_pad)])
    p = np.concatenate([p, np.repeat(p[-1:], n_pad, axis=0)])
    dp = np.diff(p, axis=0)
    seg_len = np.linalg.norm(dp, axis=1)
    leave = ob.after is AfterLast.LEAVE
    head = [
        v_body + ob.max_speed + ob.max_growth_speed,
        ob.end_time,
        LEAVE_GAIN_M_PER_S if leave else 0.0,
        float(ob.radius) if ob.radius is not None else 0.0,
        *p[0],
    ]
    row = [*head, *t[:-1], *(1.0 / np.diff(t)), *dp.reshape(-1), *(ob.growth_rate * seg_len)]
    if ob.size is not None:
        row += [*(0.5 * np.asarray(ob.size)), *ob.rotation.reshape(-1)]
    return row


def _dummy_row(scene: Scene, segments: int, v_body: float, box: bool) -> list[float]:
    far = np.asarray(scene.room.hi, dtype=float) + DUMMY_OFFSET_M
    row = [v_body, 0.0, 0.0, 0.0 if box else 0.01, *far]
    row += [*(1.0 + np.arange(segments)), *np.ones(segments), *np.zeros(4 * segments)]
    if box:
        row += [0.01, 0.01, 0.01, *np.eye(3).reshape(-1)]
    return row


def moving_parameters(scene: Scene, shape: MovingShape, v_body: float) -> np.ndarray:
    """Flat parameter vector of ``scene.moving`` padded to ``shape``: spheres then boxes, each padded with
    dummies far outside the room. ``v_body``: the fastest any body sphere centre may move [m/s]."""
    if shape.count == 0:
        return np.zeros(0)
    sph = [ob for ob in scene.moving if ob.is_sphere]
    box = [ob for ob in scene.moving if not ob.is_sphere]
    if len(sph) > shape.spheres or len(box) > shape.boxes:
        raise ValueError("the moving obstacles do not fit the padded shape")
    if any(len(ob.times) > shape.waypoints for ob in scene.moving):
        raise ValueError("an obstacle has more waypoints than the padded shape")
    s = shape.segments
    rows = [_moving_row(ob, s, v_body) for ob in sph]
    rows += [_dummy_row(scene, s, v_body, False)] * (shape.spheres - len(sph))
    rows += [_moving_row(ob, s, v_body) for ob in box]
    rows += [_dummy_row(scene, s, v_body, True)] * (shape.boxes - len(box))
    out = np.concatenate([np.asarray(r, dtype=float) for r in rows])
    assert out.shape == (shape.parameters_size,)
    return out


def moving_constraint(
    p: Any, t: Any, half_gap: Any, par: Any, required: Any, segments: int, box: bool
) -> Any:
    """>= 0 when the point p at time t keeps ``required`` from the moving obstacle ``par`` at t, with the
    between-points allowance for a gap of ``half_gap`` [s] to the neighbouring checked points.

    Centre and growth are the piecewise-linear interpolation of the waypoints written with clips, so the
    constraint is a function of t and hence of the free final time. Between two checked points, the relative
    motion of body and obstacle surface is at most ``L = half_gap * v_rel`` (v_rel = body speed + obstacle
    speed + growth speed). A point q of the obstacle at distance >= sqrt(D^2 + (L/2)^2) from both ends of a
    straight segment of length L is at distance >= D from all of it; so requiring that at every checked
    point keeps D in between. For a sphere the bound is applied to the centre distance with D = radius + growth
    + required (tighter); for a box to the smoothed outside distance with D = required + growth + smoothing
    error. It is exact for straight relative motion and a rigid obstacle; curved relative motion (turning,
    changing obstacle segment between the points) and the growth between the points make it approximate: the
    verifier at 10 ms decides, and mesh refinement reacts to the violation times."""
    s = segments
    v_rel, t_leave, gain, radius, p0 = par[0], par[1], par[2], par[3], par[4:7]
    o = MOVING_HEAD
    if s:
        frac = ca.fmin(ca.fmax((t - par[o : o + s]) * par[o + s : o + 2 * s], 0), 1)  # (S,)
        center = p0 + ca.mtimes(ca.reshape(par[o + 2 * s : o + 5 * s], 3, s), frac)
        growth = ca.dot(par[o + 5 * s : o + 6 * s], frac)
    else:
        center, growth = p0, 0
    L = half_gap * v_rel
    # A left obstacle stops counting, continuously, but only once the previous checked point is past its exit
    # too: until then the gap before this point still has the obstacle in it (held at its last waypoint).
    gone = gain * ca.fmax(t - t_leave - half_gap, 0)
    if not box:
        rel = p - center
        dist = ca.sqrt(ca.dot(rel, rel) + SMOOTHING_M**2)  # >= |rel|, by at most SMOOTHING_M
        need = ca.sqrt((radius + growth + required) ** 2 + 0.25 * L * L) + SMOOTHING_M
    else:
        t0 = o + 6 * s
        half = par[t0 : t0 + 3]
        R = ca.reshape(par[t0 + 3 : t0 + 12], 3, 3).T  # stored row-major
        local = ca.mtimes(R.T, p - center)
        q = ca.vertcat(*[_srelu(_sabs(local[i]) - half[i]) for i in range(3)])
        dist = ca.sqrt(ca.dot(q, q) + SMOOTHING_M**2)  # at most the true distance + both errors
        smooth_err = SMOOTHING_M * (1 + 0.5 * math.sqrt(3))
        need = ca.sqrt((required + growth) ** 2 + 0.25 * L * L) + smooth_err
    return dist + gone - need


def moving_constraints(
    p: Any, t: Any, half_gap: Any, params: Any, shape: MovingShape, required: Any
) -> list[Any]:
    """Rows (1, M) >= 0, one per (padded) moving obstacle, for points p (3, M) at times t (1, M) with
    half-gaps half_gap (1, M) [s] (see :func:`moving_constraint`)."""
    out: list[Any] = []
    if shape.count == 0:
        return out
    m = int(p.shape[1])
    off = 0
    for box, n in ((False, shape.spheres), (True, shape.boxes)):
        if n == 0:
            continue
        size = shape.size(box)
        ps, ts, hs = ca.SX.sym("p", 3), ca.SX.sym("t"), ca.SX.sym("hg")
        pars, req = ca.SX.sym("par", size), ca.SX.sym("req")
        expr = moving_constraint(ps, ts, hs, pars, req, shape.segments, box)
        name = "moving_box" if box else "moving_sphere"
        mapped = ca.Function(name, [ps, ts, hs, pars, req], [expr]).map(m)
        for _ in range(n):
            out.append(mapped(p, t, half_gap, params[off : off + size], required))
            off += size
    return out
