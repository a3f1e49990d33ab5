"""GuideFlight: the guide path flown stop-turn-go, an exact seed built in milliseconds where it is clear.

The vehicle model is kinematic in its attitude: at rest (v = 0) the yaw and pitch turn in place, and with the
yaw and pitch held the drone flies a straight line along its heading. So a polyline whose segments are no
steeper than the pitch bound is flown exactly by: braking to rest (a moving start), then per vertex: yaw to the
segment's heading, pitch to its slope (both at rest, at their rate bounds), accelerate, cruise and brake along
the segment (bang-cruise-bang over its length), and at the goal's centre the yaw and pitch the goal demands.
A broken vehicle (``Vehicle.mode_sign``) commands its yaw rate less its drift throughout, so that it turns and
holds its heading the same way (its turns at the rate bound less the drift); a drift that leaves less than
:data:`MIN_TURN_SHARE` of the bound to turn with gets no flight. A stop at rest ends with the speed exactly 0.
Each piece holds one control: a yaw or pitch turn at rest moves nothing, and along a segment the position is
quadratic in time, which RK4 integrates exactly; the verifier's re-flight at any step lands on the same
states.

Every piece is checked like any tree edge (``TreePlanner.valid_prefix``: the body at each RK4 step of
``step_s``, with the seed's clearance margin, and the state bounds); the first piece that fails ends the
flight (None). The guide's conservative path keeps the body's bounding sphere plus the margin off every
obstacle at its samples, so its flight is usually valid whatever the attitude; a permissive guide's (a slot
narrower than a cell plus the body) often is not, and the search then runs as before.

The rates and the speed are flown at :data:`BOUND_FRACTION` of their bounds, so that round-off never breaks a
bound the verifier checks. Static scenes only: a stop-and-go flight would meet moving obstacles at times the
path does not know.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from kinopt.core.integrate import rollout_constant
from kinopt.core.planners.tree import Edge, join, wrap_angle
from kinopt.core.problem import PlanningProblem
from kinopt.core.vehicle import Array

BOUND_FRACTION = 0.999  # of each rate, acceleration and speed bound flown

# Pushes between two of the path's own vertices (see GuideFlight._pushed), and the clearance a pushed point gets over the margin [m].
MAX_PUSHES = 3
STRAIGHT_RAD = 1e-3  # a vertex turning less than this is flown through (no stop) [rad]
MIN_TURN_SHARE = 0.5  # of the yaw rate bound a broken vehicle's drift must leave for a flight
PUSH_CLEARANCE_M = 0.01

# A piece shorter than this is not flown [s] (a segment of zero length, a turn already done).
_MIN_PIECE_S = 1e-9


class GuideFlight:
    """Stop-turn-go flights of ``problem``'s vehicle from its start state along polylines; ``valid(traj)``: the
    number of valid steps of a rollout (steps + 1, 1, 6) from its start (``TreePlanner.valid_prefix``), checked
    at RK4 steps of at most ``step_s`` [s]; ``clearance(points)``: the scene's signed distance at points (n, 3)
    [m]; ``margin_m``: the clearance the seed keeps over the body [m]."""

    def __init__(
        self,
        problem: PlanningProblem,
        valid: Callable[[Array], np.ndarray],
        clearance: Callable[[Array], Array],
        step_s: float,
        margin_m: float,
    ) -> None:
        self.problem = problem
        self.valid = valid
        self.clearance = clearance
        self.step_s = step_s
        self.margin_m = margin_m
        b = problem.vehicle.bounds
        # A broken vehicle's yaw drifts by ``bias``: every yaw command cancels it, so turns get what is left.
        self.bias = problem.vehicle.yaw_bias()
        self.omega = BOUND_FRACTION * b.omega_max - abs(self.bias)
        # Holding a heading commands -bias, turning +-omega - bias: both within the bound only while the drift
        # leaves MIN_TURN_SHARE of it to turn with (below that the turns take minutes: no flight).
        self.available = self.omega >= MIN_TURN_SHARE * b.omega_max
        self.alpha = BOUND_FRACTION * b.alpha_max
        self.accel = BOUND_FRACTION * b.accel_max
        self.speed = BOUND_FRACTION * problem.vehicle.speed_max()
        self.theta_max = BOUND_FRACTION * b.theta_max

    def along(self, path: Array) -> Edge | None:
        """The flight from the start state through the vertices ``path[1:]`` (k, 3) [m] (``path[0]`` is taken
        as the start's position) into the goal region, or None where a piece is invalid (after
        :data:`MAX_PUSHES` pushes between two of the path's own vertices), a segment is steeper than the pitch
        bound, or the end is not in the goal region."""
        problem = self.problem
        if not self.available:
            return None
        pieces: list[Edge] = []
        start = problem.start_array.copy()
        # A moving start brakes to rest along its heading first.
        brake = np.array([0.0, 0.0, -math.copysign(self.accel, start[5])])
        x = self._piece(pieces, start, brake, abs(start[5]) / self.accel, rest=True)
        # The vertices still to reach, last first, each with whether it is the path's own (not a pushed point).
        todo = [(np.asarray(v, dtype=float), True) for v in _corners(np.asarray(path, dtype=float))[1:]][::-1]
        pushes = 0  # since the last of the path's own vertices
        while x is not None and todo:
            vertex, own = todo[-1]
            kept = len(pieces)
            end = self._segment(pieces, x, vertex)
            if end is not None:
                x = end
                pushes = 0 if own else pushes
                todo.pop()
                continue
            del pieces[kept:]
            pushed = self._pushed(x[:3], vertex) if pushes < MAX_PUSHES else None
            if pushed is None:
                return None
            todo.append((pushed, False))  # fly to the pushed point first, then on to the vertex
            pushes += 1
        goal = problem.goal
        if x is not None and goal.yaw is not None:
            x = self._turn(pieces, x, 0, float(wrap_angle(goal.yaw - x[3])))
        if x is not None and goal.pitch is not None:
            x = self._turn(pieces, x, 1, goal.pitch - x[4])
        if x is None or not pieces or not bool(goal.contains(x)):
            return None
        return join(*pieces)

    def _pushed(self, a: Array, b: Array) -> Array | None:
        """The point of the segment ``a`` -> ``b`` (3,) [m] closest to the scene (of 63 inside it), moved along
        the clearance's gradient until its clearance is the body's bounding radius plus the margin plus
        :data:`PUSH_CLEARANCE_M` (by at least that much); None where the gradient is flat. The guide's cells
        test their segments at samples, and between two samples a segment can pass a few millimetres closer
        than the samples do."""
        s = np.linspace(0.0, 1.0, 65)[1:-1]
        pts = a + s[:, None] * (b - a)
        c = self.clearance(pts)
        k = int(np.argmin(c))
        p = pts[k]
        h = 1e-4
        # Central differences along the three axes, in one query: (p + h e_i) then (p - h e_i).
        around = self.clearance(np.vstack([p + h * np.eye(3), p - h * np.eye(3)]))
        grad = (around[:3] - around[3:]) / (2 * h)
        norm = float(np.linalg.norm(grad))
        if norm < 1e-6:
            return None
        need = self.problem.vehicle.body.bounding_radius + self.margin_m + PUSH_CLEARANCE_M - float(c[k])
        return p + grad / norm * max(need, PUSH_CLEARANCE_M)

    def _segment(self, pieces: list[Edge], x: Array, vertex: Array) -> Array | None:
        """Turn at rest to face ``vertex`` (3,) from the state ``x`` (6,), fly to it and stop there: the end
        state, or None."""
        d = vertex - x[:3]
        length = float(np.linalg.norm(d))
        if length < 1e-9:
            return x
        horizontal = math.hypot(float(d[0]), float(d[1]))
        # A vertical segment keeps the heading it has: only the pitch matters, and it is out of bounds anyway.
        psi = math.atan2(float(d[1]), float(d[0])) if horizontal > 1e-9 else float(x[3])
        theta = math.atan2(float(d[2]), horizontal)
        if abs(theta) > self.theta_max:
            return None
        out = self._turn(pieces, x, 0, float(wrap_angle(psi - x[3])))
        if out is not None:
            out = self._turn(pieces, out, 1, theta - out[4])
        if out is None:
            return None
        # Bang-cruise-bang over the length: full acceleration to the cruise speed (or as far as half the
        # length allows), cruise, full braking to rest at the vertex.
        a, v = self.accel, self.speed
        if length >= v * v / a:
            t_acc, t_cruise = v / a, (length - v * v / a) / v
        else:
            t_acc, t_cruise = math.sqrt(length / a), 0.0
        for u, dt, rest in (
            ((0.0, 0.0, a), t_acc, False),
            ((0.0, 0.0, 0.0), t_cruise, False),
            ((0.0, 0.0, -a), t_acc, True),
        ):
            out = self._piece(pieces, out, np.array(u), dt, rest)
            if out is None:
                return None
        return out

    def _turn(self, pieces: list[Edge], x: Array, axis: int, angle: float) -> Array | None:
        """Yaw (``axis`` 0) or pitch (1) by ``angle`` [rad] at rest at its rate bound: the end state, or None."""
        rate = self.omega if axis == 0 else self.alpha
        u = np.zeros(3)
        u[axis] = math.copysign(rate, angle)
        return self._piece(pieces, x, u, abs(angle) / rate)

    def _piece(
        self, pieces: list[Edge], x: Array, u: Array, duration: float, rest: bool = False
    ) -> Array | None:
        """Fly ``u`` (3,) for ``duration`` [s] from ``x`` (6,), checked at RK4 steps of at most ``step_s``:
        append the piece and return its end state, or None when a step is invalid. ``rest``: the piece brakes to
        rest, and its end speed's round-off (1e-17 m/s) is removed, so that a goal that bounds the final speed to
        zero holds it exactly (as ``TreePlanner.brake`` does)."""
        if duration < _MIN_PIECE_S:
            return x
        u = u.copy()
        u[0] -= self.bias  # psi' = omega + bias: the commanded rate cancels the drift
        steps = max(1, math.ceil(duration / self.step_s))
        traj = rollout_constant(self.problem.vehicle, x, u[None, :], duration / steps, steps)
        if int(self.valid(traj)[0]) < steps:
            return None
        end = traj[-1, 0].copy()
        if rest:
            end[5] = 0.0
        pieces.append(Edge.constant(u, duration, end))
        return end.copy()


def _corners(path: Array) -> Array:
    """``path`` (k, 3) [m] without its repeated vertices and those where it goes straight on (a turn under
    :data:`STRAIGHT_RAD`): a grid path pulled taut keeps collinear cells, and each would be a stop."""
    keep = [path[0]]
    for i in range(1, len(path)):
        d_in = path[i] - keep[-1]
        if float(np.linalg.norm(d_in)) < 1e-9:
            continue
        if i + 1 < len(path):
            d_out = path[i + 1] - path[i]
            cos = float(np.dot(d_in, d_out)) / max(float(np.linalg.norm(d_in) * np.linalg.norm(d_out)), 1e-18)
            if cos > math.cos(STRAIGHT_RAD):
                continue
        keep.append(path[i])
    return np.asarray(keep)
