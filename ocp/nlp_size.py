"""How large an NLP is before it is built, and how much memory a built one holds.

CasADi reports no byte size. What a built solver holds grows with its SX instructions (the expression graphs of
the objective, the constraints and their first and second derivatives): measured as RSS growth per build with
CasADi 3.8 (IPOPT, ``ocp.min_time`` and ``ocp.contingency``, from 20 to 150 intervals, 0 to 30 static obstacles,
up to 8 moving obstacles of 64 waypoints), 42 to 79 bytes per instruction, 70 for the obstacle-laden ones.
:func:`solver_bytes` counts a built solver's instructions; :func:`nlp_instructions` predicts them from the shape
alone (fitted to the same builds; never below the measured count, at most 1.5 times it), so that a request can
be refused before anything is built (``planning.resources``) and an NLP too large for the cache is never built
(``ocp.min_time``, ``ocp.contingency``).

The minimum-time NLP of IPOPT (``ocp.min_time``) is assembled from one interval's SX functions mapped over the
mesh (``ocp.interval_nlp``, ``structured``): its SX instructions are one interval's (with their derivatives),
counted with constants of their own (``STRUCTURED_*``: the midpoint's position is a variable there, so a
midpoint's clearance row costs what a knot's does), and do not grow with the intervals; what does is the
assembly's index data, about :data:`BYTES_PER_ENTRY` per
Jacobian nonzero and twice per Hessian nonzero (measured as RSS growth over 40 - 400 intervals, 0 - 30 static
and up to 16 moving obstacles of 64 waypoints: 17 - 110 bytes). Such a shape's ``instructions`` are
instruction-equivalents for the build-time estimate: the interval's instructions plus
:data:`PER_INTERVAL_ASSEMBLY` per interval.

The Hermite-Simpson transcription checks clearance at ``2 N + 1`` points (knots and midpoints) for every body
sphere against every obstacle in the NLP, and moving obstacles through their padded waypoint interpolation
(``ocp.obstacles.moving_shape``: counts padded to multiples of 4, waypoints to 4, 8, 16, ... so that replans
share an NLP); the instructions are a sum over those terms. No casadi here: the request format imports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

BYTES_PER_INSTRUCTION = 70  # measured (see the module docstring)

# Instructions, fitted on IPOPT builds of ocp.min_time. A body of one sphere at its centre is cheaper (its
# centre is the position); for other bodies the per-sphere cost of a two-sphere body is used.
PER_INTERVAL = 1750  # dynamics, defects, bounds, objective
PER_STATIC = {"sphere": 255, "box": 1910, "cylinder": 860}  # per checked point, body sphere and obstacle
PER_STATIC_CENTRED = {"sphere": 175, "box": 1445, "cylinder": 635}
PER_MOVING = {"sphere": 580, "box": 2340}  # per checked point, body sphere and (padded) moving obstacle
PER_MOVING_CENTRED = {"sphere": 465, "box": 1820}
PER_FIELD = 40  # per checked point and body sphere: a call of the mapped distance-field spline (ocp.field)
PER_MOVING_SEGMENT = 152  # per checked point, body sphere, moving obstacle and waypoint segment
FATROP_FACTOR = 2.1  # fatrop's multiple shooting (two RK4 steps per interval) over IPOPT's collocation
# The contingency NLP (ocp.contingency: four phases, the branches' moving obstacles posed from a free crossing
# time, the plane's side rows) over the same intervals and obstacles in one phase, with this factor; its
# midpoint positions are variables of their own (as in the structured NLP), so a static obstacle costs less per
# checked point there (PER_STATIC_LIFTED*; the model is 1.02 - 1.32 x the measured builds).
CONTINGENCY_FACTOR = 1.2
PER_STATIC_LIFTED = {"sphere": 315, "box": 1470, "cylinder": 750}
PER_STATIC_LIFTED_CENTRED = {"sphere": 65, "box": 620, "cylinder": 265}

BYTES_PER_ENTRY = 120  # per assembled Jacobian nonzero (twice per Hessian nonzero); measured, see above
# One interval's SX instructions (its functions and their derivatives) in the structured NLP, fitted on builds
# of ocp.min_time (CasADi 3.8; one- and two-sphere bodies, each obstacle kind alone, moving obstacles of 4 and
# 8 waypoints): per interval, then per body sphere and obstacle (a moving one: its head plus each segment).
# STRUCTURED_MARGIN keeps the prediction above every measured build (the fit is within 4 % of them).
STRUCTURED_BASE = 2700  # dynamics, defects, the midpoint's rows, bounds, objective, the final point
STRUCTURED_STATIC = {"sphere": 720, "box": 3450, "cylinder": 1700}
STRUCTURED_STATIC_CENTRED = {"sphere": 160, "box": 1480, "cylinder": 620}
STRUCTURED_MOVING = {"sphere": 1000, "box": 3760}
STRUCTURED_MOVING_CENTRED = {"sphere": 690, "box": 2680}
STRUCTURED_MOVING_SEGMENT = 345  # per body sphere, moving obstacle and waypoint segment (311 centred)
STRUCTURED_FIELD = 110  # per body sphere: the distance field's two calls (knot and midpoint)
STRUCTURED_MARGIN = 1.1
PER_INTERVAL_ASSEMBLY = 300  # instruction-equivalents of assembly per interval (build time)
LOCAL_VARIABLES = 22  # one interval's: T, two knots' states and controls, the midpoint's position
DYNAMICS_ROWS = 13  # one interval's defects (6), the midpoint's position (3), pitch and speed (4)
DYNAMICS_ENTRIES = 110  # Jacobian nonzeros of one interval's defects, midpoint, pitch and speed rows
# Without a lifted midpoint (``NLPShape.lifted``) an interval has its position's variables and rows fewer, and
# their Jacobian entries.
MIDPOINT_VARIABLES = 3
MIDPOINT_ENTRIES = 30
CLEARANCE_ENTRIES = 12  # per clearance row: a knot's or midpoint's position and the attitude they depend on
CLEARANCE_ENTRIES_CENTRED = 4  # per clearance row of a body of one sphere at its centre: the position

WAYPOINT_PADS = (4, 8, 16, 32, 64)  # as ocp.obstacles.WAYPOINT_PADS (a test keeps them equal)
MOVING_COUNT_PAD = 4  # as ocp.obstacles.MOVING_COUNT_PAD


@dataclass(frozen=True)
class NLPShape:
    """What an NLP's size depends on: intervals (all phases together), static obstacles (spheres, boxes,
    cylinders), moving obstacles padded as the NLP pads them (spheres, boxes, waypoints each), body spheres
    (``centred``: the body is one sphere at its centre), whether fatrop's shooting transcription is built
    (IPOPT's collocation otherwise), and the phases (4: the contingency NLP, ``ocp.contingency``)."""

    intervals: int
    statics: tuple[int, int, int] = (0, 0, 0)
    moving_spheres: int = 0
    moving_boxes: int = 0
    waypoints: int = 0
    body_spheres: int = 1
    centred: bool = True
    fatrop: bool = False
    phases: int = 1
    field: bool = False  # the meshes' and clouds' distance field (its coefficients: DistanceField.nbytes)
    structured: bool = False  # assembled from one interval's functions (ocp.interval_nlp), see the module

    @classmethod
    def of(
        cls,
        intervals: int,
        statics: tuple[int, int, int],
        moving: Any,
        body: Any,
        phases: int = 1,
        fatrop: bool = False,
        field: bool = False,
        structured: bool = False,
    ) -> NLPShape:
        """The shape of an NLP with ``intervals`` over all its ``phases``, the static obstacle counts, the padded
        moving-obstacle shape ``moving`` (an ``ocp.obstacles.MovingShape``) and the ``body`` (a
        ``core.vehicle.Body``)."""
        return cls(
            intervals,
            statics,
            moving.spheres,
            moving.boxes,
            moving.waypoints,
            len(body.radii),
            body.is_single_centered_sphere,
            fatrop=fatrop,
            phases=phases,
            field=field,
            structured=structured,
        )

    @property
    def lifted(self) -> bool:
        """Whether the NLP lifts its midpoint positions (:func:`lifts_midpoints`)."""
        return lifts_midpoints(self.statics, self.field)

    @property
    def points(self) -> int:
        """Checked points: knots and midpoints of every phase."""
        return 2 * self.intervals + self.phases

    def interval_part(self) -> float:
        return PER_INTERVAL * self.intervals

    def static_part(self) -> float:
        s, b, c = self.statics
        if self.phases > 1:  # the contingency NLP: lifted midpoints
            k = PER_STATIC_LIFTED_CENTRED if self.centred else PER_STATIC_LIFTED
        else:
            k = PER_STATIC_CENTRED if self.centred else PER_STATIC
        per = s * k["sphere"] + b * k["box"] + c * k["cylinder"]
        return self.points * self.body_spheres * per

    def moving_part(self) -> float:
        segments = max(self.waypoints - 1, 0)
        k = PER_MOVING_CENTRED if self.centred else PER_MOVING
        per = (
            self.moving_spheres * k["sphere"]
            + self.moving_boxes * k["box"]
            + (self.moving_spheres + self.moving_boxes) * segments * PER_MOVING_SEGMENT
        )
        return self.points * self.body_spheres * per

    def unrolled(self) -> float:
        """SX instructions of the whole NLP unrolled (its derivatives included)."""
        field = self.points * self.body_spheres * PER_FIELD if self.field else 0
        total = self.interval_part() + self.static_part() + self.moving_part() + field
        factor = (FATROP_FACTOR if self.fatrop else 1.0) * (CONTINGENCY_FACTOR if self.phases > 1 else 1.0)
        return total * factor

    @property
    def interval_instructions(self) -> int:
        """A structured NLP's SX instructions: one interval's functions and the final point's (``STRUCTURED_*``;
        fatrop's shooting and the contingency NLP are unrolled: :meth:`unrolled`)."""
        s, b, c = self.statics
        static = STRUCTURED_STATIC_CENTRED if self.centred else STRUCTURED_STATIC
        moving = STRUCTURED_MOVING_CENTRED if self.centred else STRUCTURED_MOVING
        segments = max(self.waypoints - 1, 0)
        per_sphere = (
            s * static["sphere"]
            + b * static["box"]
            + c * static["cylinder"]
            + self.moving_spheres * moving["sphere"]
            + self.moving_boxes * moving["box"]
            + (self.moving_spheres + self.moving_boxes) * segments * STRUCTURED_MOVING_SEGMENT
            + (STRUCTURED_FIELD if self.field else 0)
        )
        return math.ceil(STRUCTURED_MARGIN * (STRUCTURED_BASE + self.body_spheres * per_sphere))

    @property
    def rows_per_interval(self) -> int:
        """Constraint rows of one interval: :data:`DYNAMICS_ROWS`, and the clearance rows of its two checked
        points (every body sphere against every obstacle and the field)."""
        obstacles = sum(self.statics) + self.moving_spheres + self.moving_boxes + (1 if self.field else 0)
        return self._dynamics_rows + 2 * self.body_spheres * obstacles

    @property
    def _dynamics_rows(self) -> int:
        return DYNAMICS_ROWS if self.lifted else DYNAMICS_ROWS - MIDPOINT_VARIABLES

    @property
    def entries(self) -> int:
        """A structured NLP's assembled entries (Jacobian nonzeros plus twice the Hessian's), at most: per
        interval :data:`DYNAMICS_ENTRIES` for its :data:`DYNAMICS_ROWS`, :data:`CLEARANCE_ENTRIES`
        (:data:`CLEARANCE_ENTRIES_CENTRED`) per clearance row, and a dense Hessian block."""
        v = LOCAL_VARIABLES if self.lifted else LOCAL_VARIABLES - MIDPOINT_VARIABLES
        dynamics = DYNAMICS_ENTRIES if self.lifted else DYNAMICS_ENTRIES - MIDPOINT_ENTRIES
        clearance_rows = self.rows_per_interval - self._dynamics_rows
        per_row = CLEARANCE_ENTRIES_CENTRED if self.centred else CLEARANCE_ENTRIES
        return self.intervals * (dynamics + per_row * clearance_rows + v * (v + 1))

    @property
    def instructions(self) -> int:
        """SX instructions (structured: instruction-equivalents, the assembly per interval included)."""
        if self.structured:
            return self.interval_instructions + PER_INTERVAL_ASSEMBLY * self.intervals
        return math.ceil(self.unrolled())

    @property
    def bytes(self) -> int:
        """Estimated memory of the built solver [bytes]."""
        if self.structured:
            return self.interval_instructions * BYTES_PER_INSTRUCTION + self.entries * BYTES_PER_ENTRY
        return self.instructions * BYTES_PER_INSTRUCTION


def lifts_midpoints(counts: tuple[int, int, int], field: bool) -> bool:
    """Whether a collocation NLP lifts its midpoint positions (``ocp.collocation``: ``p_mid``): when it has
    rows at the midpoints that read them, against static obstacles (``counts``: spheres, boxes, cylinders) or a
    distance field. Without those the lifted variables and rows only enlarge the NLP (moving obstacles' rows use
    the knots' chord)."""
    return sum(counts) > 0 or field


def pad_moving_count(n: int) -> int:
    return MOVING_COUNT_PAD * math.ceil(n / MOVING_COUNT_PAD)


def pad_waypoints(k: int) -> int:
    """Waypoints per moving obstacle as the NLP holds them, for an obstacle with ``k``."""
    k = max(k, 2)
    return next((p for p in WAYPOINT_PADS if p >= k), 1 << (k - 1).bit_length())


def _functions(solver: Any) -> dict[str, Any]:
    """Every function a built ``casadi.nlpsol`` holds, the ones its MX functions call included, by name."""
    out: dict[str, Any] = {}
    for name in solver.get_function():
        fn = solver.get_function(name)
        out[fn.name()] = fn
        if fn.is_a("MXFunction"):
            for inner in fn.find_functions():
                out[inner.name()] = inner
    return out


def solver_instructions(solver: Any) -> int:
    """SX instructions of a built ``casadi.nlpsol`` (its NLP functions and their derivatives, and the SX
    functions that assembled ones map)."""
    return sum(int(f.n_instructions()) for f in _functions(solver).values() if f.is_a("SXFunction"))


def solver_entries(solver: Any) -> int:
    """Assembled entries of a built ``casadi.nlpsol`` whose derivatives are MX assemblies
    (``ocp.interval_nlp``): Jacobian nonzeros plus twice the Hessian's; 0 when they are SX."""
    jac, hess = solver.get_function("nlp_jac_g"), solver.get_function("nlp_hess_l")
    if not (jac.is_a("MXFunction") and hess.is_a("MXFunction")):
        return 0
    return int(jac.nnz_out(1)) + 2 * int(hess.nnz_out(0))


def solver_bytes(solver: Any) -> int:
    """Estimated memory held by a built ``casadi.nlpsol`` [bytes] (see the module docstring)."""
    return solver_instructions(solver) * BYTES_PER_INSTRUCTION + solver_entries(solver) * BYTES_PER_ENTRY
