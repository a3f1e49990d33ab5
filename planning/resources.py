"""The resource model: what a plan will allocate and run, computed from the request alone, bounded before any work.

Every allocation whose size a request drives is estimated here with arithmetic only (no grid is built, no NLP
transcribed): the occupancy grids of the lower bound and of the seed planners' guide, the OCP's intervals and
the memory of the NLPs every solve must build, the trees' nodes, the verifier's fine samples, the escape
planner's candidates and the batched clearance checks. Two physical ranges come first, because the allocations
follow from them: the room must not be larger than a warehouse, and the shortest possible flight (the straight
line at the speed and acceleration bounds) must be one a plan can cover. :func:`check_resources` raises a
:class:`~kinopt.core.errors.ResourceLimitError` (code ``resource_limit``, HTTP 422) naming the request field
that drives the first resource over its limit; the pipeline calls it first (``planning.pipeline``), the service
before a plan is queued (``service.limits``).

One resource is known only once planning runs: which static obstacles the refinement brings into the NLP (the
first round takes those near the warm start). The model counts what every solve must hold (the moving obstacles,
the body, the intervals; every static obstacle where all of them are in the NLP: contingency plans, replans,
strike re-solves); the OCP layer refuses to build any NLP larger than its process's NLP cache may hold
(``ocp.cache.check_fits``), so that part is bounded too.

Light on purpose (no scipy, fcl or casadi): ``planning.options`` carries the limits, and the request format
imports the options.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from kinopt.core.errors import ResourceLimitError
from kinopt.core.geometry.lattice import HARD_CELL_LIMIT, LOWER_BOUND_CELLS, auto_resolution, lattice_cells
from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.pointcloud import PointCloudObstacle
from kinopt.core.geometry.scene import Box, Cylinder, Sphere
from kinopt.core.planners.options import GuideOptions, TreeOptions
from kinopt.ocp.nlp_size import NLPShape, pad_moving_count, pad_waypoints
from kinopt.ocp.options import ContingencyMode, OCPSolver

if TYPE_CHECKING:
    from kinopt.core.problem import PlanningProblem
    from kinopt.planning.options import PlanOptions

MiB = 1 << 20

# The escape planner's fixed options (``core.planners.escape.EscapeOptions`` defaults, which the pipeline uses;
# a test keeps them equal; that module is not imported here because it loads scipy).
ESCAPE_CANDIDATES = 96 + 1  # random candidates plus brake-and-hover
ESCAPE_STEP_S = 0.1


@dataclass(frozen=True)
class ResourceLimits:
    """What one plan may cost, with defaults a 2-core lab machine handles (several plans at once, one per
    worker process). Each limit says its unit and why.

    max_room_side_m: longest side of the room [m]. 100 m is a large warehouse hall; the grids scale with the
        room's volume, the free-path searches with its length.
    max_flight_s: longest flight the shortest possible answer may need [s]: the straight line to the goal ball
        at the speed and acceleration bounds. 600 s (10 minutes, a small drone's battery); every trajectory is
        verified at the verifier's step, and the OCP resolves it with at most ``max_ocp_intervals`` intervals.
    max_grid_cells: cells of any occupancy grid (the lower bound's, the seed planners' guide at its
        resolution, 0.2 m by default) [cells]. About 650 bytes per cell at the peak of a guide build and 9 us per
        cell (measured): 1 million cells is about 650 MB and 9 s. At most ``HARD_CELL_LIMIT``.
    max_ocp_intervals: collocation intervals of one OCP phase, refinement included [intervals]. Each adds
        9 variables and about 1750 instructions plus the clearance rows of every obstacle; 400 is the request
        format's own cap.
    max_nlp_bytes: estimated memory of the largest NLP every solve of this request must build [bytes]
        (``ocp.nlp_size``: about 70 bytes per SX instruction, measured); 512 MiB. Keep it within the NLP
        cache's bound (``ocp.cache``), which refuses to build anything larger than itself.
    max_tree_nodes: nodes of the seed planners' trees [nodes] (``rrt.max_nodes``; BiRRT grows two trees).
        About 1.3 KB per node (states, edges, three KD indices; measured). The default admits every planner's
        default configuration, BiRRT's two trees of ``TreeOptions().max_nodes`` each: 400 000 nodes, about
        520 MB.
    max_verify_samples: the verifier's fine samples for the shortest possible flight [samples] (its duration
        over ``verify_step_s``): each is an RK4 step and an FCL query per body sphere, about 25 us; 100 000 is
        2.5 s. (With the default 10 ms step this is ``max_flight_s`` again; a finer step is what it catches.)
    max_escape_samples: states the escape planner simulates at once [candidates x steps]: 97 candidates, each
        ``escape_horizon_s`` plus the braking time ``speed_max / accel_max`` at 0.1 s steps. 200 000 states are
        15 MB.
    max_clearance_terms: point-obstacle pairs of one batched clearance check [points x body spheres x
        obstacles of one type]: the escape candidates' samples, or one tree extension's 16 rollouts. NumPy
        holds about five (3,)-float temporaries per pair, 120 bytes: 4 million pairs are about 480 MB.
    max_triangles: triangles of all the scene's meshes together [triangles]. A mesh's exact distance
        structure (its own BVH, pseudo-normals) holds about 300 bytes per triangle (24 MB measured for 81 920)
        and its FCL BVH about 200; its query cost grows slowly with the triangles near a point (16 us a point
        at 81 920, ``bench.mesh --queries``). 500 000 triangles: about 250 MB of the two.
    max_points: points of all the scene's clouds and OctoMap leaves together [points]. Each is a KD-tree
        entry (~60 bytes) and an FCL sphere or box (~400 bytes, about 2 us to build): 2 million points are
        about 900 MB and 5 s.
    """

    max_room_side_m: float = 100.0
    max_flight_s: float = 600.0
    max_grid_cells: int = 1_000_000
    max_ocp_intervals: int = 400
    max_nlp_bytes: int = 512 * MiB
    max_tree_nodes: int = 2 * TreeOptions().max_nodes
    max_verify_samples: int = 100_000
    max_escape_samples: int = 200_000
    max_clearance_terms: int = 4_000_000
    max_triangles: int = 500_000
    max_points: int = 2_000_000

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ResourceLimits.{name} must be finite and positive, not {value}")
        if self.max_grid_cells > HARD_CELL_LIMIT:
            raise ValueError(
                f"ResourceLimits.max_grid_cells is at most {HARD_CELL_LIMIT} (no grid is larger)"
            )


@dataclass(frozen=True)
class Usage:
    """One resource of one request: name, estimated ``amount`` in ``unit``, the ``limit``, the request ``field``
    that drives it, and what it is (for the error message)."""

    name: str
    amount: float
    limit: float
    unit: str
    field: str
    what: str

    @property
    def over(self) -> bool:
        return not self.amount <= self.limit  # NaN is over


@dataclass(frozen=True)
class ResourceEstimate:
    """What a request costs, resource by resource (``usages``, in the order they are checked)."""

    usages: tuple[Usage, ...] = field(default_factory=tuple)

    def __getitem__(self, name: str) -> Usage:
        for u in self.usages:
            if u.name == name:
                return u
        raise KeyError(name)

    def __iter__(self) -> Iterator[Usage]:
        return iter(self.usages)

    @property
    def first_over(self) -> Usage | None:
        return next((u for u in self.usages if u.over), None)


def within_limits(options: PlanOptions, limits: ResourceLimits) -> PlanOptions:
    """``options`` with what the library chooses by itself kept within ``limits``: the OCP's most intervals
    (``ocp.max_intervals``, which no request sets) clamped to ``max_ocp_intervals``. A server plans with these,
    so that a lower interval cap bounds its plans instead of refusing every request."""
    ocp = options.ocp
    if ocp.max_intervals <= limits.max_ocp_intervals:
        return options
    return dataclasses.replace(options, ocp=dataclasses.replace(ocp, max_intervals=limits.max_ocp_intervals))


def check_resources(
    problem: PlanningProblem,
    options: PlanOptions,
    limits: ResourceLimits | None = None,
    moving_field: str = "scene.moving_obstacles",
) -> ResourceEstimate:
    """The request's :class:`ResourceEstimate`; raises ``ResourceLimitError`` naming the driving field of the
    first resource over its limit. ``moving_field``: where the request holds the moving obstacles (a replan's
    body holds them at ``moving_obstacles``). Cheap: arithmetic on the request (microseconds)."""
    est = estimate_resources(problem, options, limits or options.resources, moving_field)
    over = est.first_over
    if over is not None:
        amount = (
            f"{_fmt(over.amount)} {over.unit}, over the limit of {_fmt(over.limit)} {over.unit}"
            if math.isfinite(over.amount)
            else f"no finite number of {over.unit}"
        )
        raise ResourceLimitError(f"{over.what}: {amount}", field=over.field)
    return est


def estimate_resources(
    problem: PlanningProblem,
    options: PlanOptions,
    limits: ResourceLimits,
    moving_field: str = "scene.moving_obstacles",
) -> ResourceEstimate:
    """Every resource of the request against ``limits`` (nothing raised; see :func:`check_resources`)."""
    guarded = _contingency(problem, options)
    flight = _flight(problem)
    usages = [
        _room(problem, limits),
        Usage("flight_s", flight[0], limits.max_flight_s, "s", flight[1], flight[2]),
    ]
    if guarded:
        usages.append(_broken_flight(problem, limits))
    usages += [
        _grid_cells(problem, options, limits, guarded),
        _intervals(options, limits),
        _nlp(problem, options, limits, guarded, flight[0], moving_field),
        _tree_nodes(options, limits, guarded),
        _verify_samples(options, limits, flight[0]),
    ]
    if options.escape_enabled(problem):
        usages.append(_escape_samples(problem, options, limits))
    usages.append(_clearance_terms(problem, options, limits))
    usages += _asset_elements(problem, limits)
    return ResourceEstimate(tuple(usages))


def _asset_elements(problem: PlanningProblem, limits: ResourceLimits) -> list[Usage]:
    """Triangles of the meshes and points of the clouds (the field: the largest obstacle of the kind)."""
    tris: list[tuple[int, int]] = []
    pts: list[tuple[int, int]] = []
    for i, ob in enumerate(problem.scene.obstacles):
        if isinstance(ob, MeshObstacle):
            tris.append((len(ob.faces), i))
        elif isinstance(ob, PointCloudObstacle):
            pts.append((len(ob.points), i))
    out = []
    for name, items, limit, unit, what in (
        ("triangles", tris, limits.max_triangles, "triangles", "triangles of the scene's meshes"),
        ("points", pts, limits.max_points, "points", "points of the scene's clouds and OctoMaps"),
    ):
        if items:
            total = sum(n for n, _ in items)
            biggest = max(items)[1]
            out.append(Usage(name, float(total), float(limit), unit, f"scene.obstacles.{biggest}", what))
    return out


# --- physical ranges -----------------------------------------------------------------------------------------
def _room(problem: PlanningProblem, limits: ResourceLimits) -> Usage:
    side = max(hi - lo for lo, hi in zip(problem.scene.room.lo, problem.scene.room.hi, strict=True))
    what = "the room's longest side (a room larger than a warehouse is no indoor lab)"
    return Usage("room_side_m", side, limits.max_room_side_m, "m", "scene.room", what)


def _straight_time(length_m: float, v0: float, v_max: float, a_max: float) -> float:
    """Least time [s] to cover ``length_m`` from speed |v0| with |v| <= v_max, |dv/dt| <= a_max and a free final
    speed (``core.geometry.grid.min_time_1d`` without a final-speed bound, a bound from below either way)."""
    v0 = min(abs(v0), v_max)
    vp = min(v_max, math.sqrt(v0 * v0 + 2 * a_max * length_m))
    return (vp - v0) / a_max + (length_m - (vp * vp - v0 * v0) / (2 * a_max)) / v_max


def _flight(problem: PlanningProblem) -> tuple[float, str, str]:
    """The shortest flight any answer needs [s] (the straight line to the goal ball), the field that drives it
    (the speed bound when cruising dominates, else the acceleration bound) and what it is."""
    b, goal = problem.vehicle.bounds, problem.goal
    length = max(0.0, math.dist(goal.center, problem.start[:3]) - goal.radius)
    v, a = problem.vehicle.speed_max(), b.accel_max
    t = _straight_time(length, problem.start[5], v, a)
    driver = "vehicle.bounds.speed_max" if length / v >= v / (2 * a) else "vehicle.bounds.accel_max"
    what = (
        f"the shortest flight to the goal ({length:.3g} m in a straight line at speed_max {v:.3g} m/s and "
        f"accel_max {a:.3g} m/s^2) is longer than a plan may fly"
    )
    return t, driver, what


def _broken_flight(problem: PlanningProblem, limits: ResourceLimits) -> Usage:
    """A contingency branch after a strike flies from the rope plane to the goal at ``kappa * speed_max``."""
    plane = problem.scene.rope_plane
    assert plane is not None
    (ax, ay), (bx, by) = plane.a, plane.b
    gx, gy = problem.goal.center[0], problem.goal.center[1]
    dist = abs((bx - ax) * (gy - ay) - (by - ay) * (gx - ax)) / math.hypot(bx - ax, by - ay)
    v = problem.vehicle.speed_max(1)
    t = max(0.0, dist - problem.goal.radius) / v
    what = f"a broken-motor branch from the rope plane to the goal at kappa * speed_max = {v:.3g} m/s"
    return Usage("broken_flight_s", t, limits.max_flight_s, "s", "vehicle.broken.kappa", what)


# --- allocations ---------------------------------------------------------------------------------------------
def _cells(size: list[float], resolution_m: float) -> float:
    try:
        return float(lattice_cells(size, resolution_m))
    except ValueError:  # a non-finite room or step: as large as it gets
        return math.inf


def _grid_cells(
    problem: PlanningProblem, options: PlanOptions, limits: ResourceLimits, guarded: bool
) -> Usage:
    """The largest occupancy grid: the lower bound's (about ``LOWER_BOUND_CELLS``, more in a thin room, where
    every axis keeps at least one cell; also the contingency warm start's), and the guides of the seed
    planners (``rrt.guide``) and of the contingency sampler seeds (default guide options)."""
    from kinopt.planning.options import LowerBoundKind

    room = problem.scene.room
    size = [hi - lo for lo, hi in zip(room.lo, room.hi, strict=True)]
    try:
        auto = auto_resolution(size, LOWER_BOUND_CELLS)
    except (OverflowError, ValueError):
        auto = math.inf
    grids: list[tuple[float, str]] = []
    if options.lower_bound is LowerBoundKind.GRID or guarded:
        grids.append((_cells(size, auto), "scene.room"))
    guide_res = [options.rrt.guide.resolution_m] if options.rrt.guide_bias > 0 else []
    if guarded:
        guide_res.append(GuideOptions().resolution_m)
    for res in guide_res:
        drives = "scene.room" if res >= GuideOptions().resolution_m else "options.rrt.guide.resolution_m"
        grids.append((_cells(size, res), drives))
    cells, drives = max(grids, default=(0.0, "scene.room"), key=lambda g: g[0])
    what = "cells of the occupancy grid over the room"
    return Usage("grid_cells", cells, limits.max_grid_cells, "cells", drives, what)


def _interval_cap(options: PlanOptions) -> tuple[int, str]:
    """Most intervals an OCP phase starts with: the requested ``intervals``, else ``max_intervals`` (the
    duration's count is capped there), and the field that sets it."""
    ocp = options.ocp
    if ocp.intervals is not None:
        return ocp.intervals, "options.ocp_intervals"
    return ocp.max_intervals, "options.ocp.max_intervals"


def _intervals(options: PlanOptions, limits: ResourceLimits) -> Usage:
    """Most intervals of one phase, the refinement's growth included (10 more from its third round on, up to
    ``max_intervals``)."""
    n, drives = _interval_cap(options)
    if options.refine:
        grown = n + 10 * max(0, options.refine_options.max_rounds - 2)
        n = max(n, min(options.ocp.max_intervals, grown))
    what = "collocation intervals of one OCP phase"
    return Usage("ocp_intervals", float(n), limits.max_ocp_intervals, "intervals", drives, what)


def _nlp(
    problem: PlanningProblem,
    options: PlanOptions,
    limits: ResourceLimits,
    guarded: bool,
    flight_s: float,
    moving_field: str,
) -> Usage:
    """The smallest the largest NLP this request must build can be [bytes] (``ocp.nlp_size``): the first
    minimum-time NLP has at least the intervals of the shortest flight and every moving obstacle (static
    ones only when the refinement takes all of them: a replan); a contingency plan's has phase 0 and three
    branches of at least ``min_intervals`` each, and every static obstacle."""
    if not options.refine:
        return Usage("nlp_bytes", 0.0, limits.max_nlp_bytes, "bytes", "options.refine", "no NLP")
    ocp = options.ocp
    scene = problem.scene
    n_first = ocp.intervals_for(flight_s) if math.isfinite(flight_s) else ocp.max_intervals
    all_static = options.refine_options.active_radius_m >= _diagonal(problem)
    shapes = [_shape(problem, n_first, all_static, ocp.solver is OCPSolver.FATROP)]
    if guarded:
        n = ocp.intervals if ocp.intervals is not None else ocp.min_intervals
        shapes.append(_shape(problem, 4 * n, True, False, phases=4))
    shape = max(shapes, key=lambda s: s.bytes)
    parts = {"intervals": shape.interval_part(), "static": shape.static_part(), "moving": shape.moving_part()}
    largest = max(parts, key=lambda k: parts[k])
    if largest == "moving":
        drives = _moving_driver(scene.moving, moving_field)
    elif largest == "static":
        drives = "scene.obstacles"
    else:
        drives = _interval_cap(options)[1] if ocp.intervals is not None else "vehicle.bounds.speed_max"
    what = (
        f"memory of the NLP every solve must build ({shape.intervals} intervals, {sum(shape.statics)} static "
        f"and {shape.moving_spheres + shape.moving_boxes} moving obstacles as padded, {shape.waypoints} "
        f"waypoints each, {shape.body_spheres} body spheres)"
    )
    return Usage("nlp_bytes", float(shape.bytes), limits.max_nlp_bytes, "bytes", drives, what)


def _shape(
    problem: PlanningProblem, intervals: int, all_static: bool, fatrop: bool, phases: int = 1
) -> NLPShape:
    scene, body = problem.scene, problem.vehicle.body
    statics = _static_counts(problem) if all_static else (0, 0, 0)
    spheres = sum(1 for m in scene.moving if m.is_sphere)
    k = max((len(m.times) for m in scene.moving), default=0)
    return NLPShape(
        intervals,
        statics,
        pad_moving_count(spheres),
        pad_moving_count(len(scene.moving) - spheres),
        pad_waypoints(k) if scene.moving else 0,
        len(body.radii),
        body.is_single_centered_sphere,
        fatrop,
        phases,
    )


def _moving_driver(moving: tuple[MovingObstacle, ...], moving_field: str) -> str:
    """The moving obstacle with the most waypoints (they set every obstacle's padded segments), or the list."""
    counts = [len(m.times) for m in moving]
    if counts and max(counts) > pad_waypoints(2):
        return f"{moving_field}.{counts.index(max(counts))}.waypoints"
    return moving_field


def _tree_nodes(options: PlanOptions, limits: ResourceLimits, guarded: bool) -> Usage:
    from kinopt.planning.options import PlannerKind

    nodes = options.rrt.max_nodes * (2 if options.planner is PlannerKind.BIRRT else 1)
    if guarded:  # the broken branches' sampler seeds: RRTs with the default options
        nodes = max(nodes, TreeOptions().max_nodes)
    what = "nodes the seed planners' trees may grow"
    return Usage("tree_nodes", float(nodes), limits.max_tree_nodes, "nodes", "options.rrt.max_nodes", what)


def _verify_samples(options: PlanOptions, limits: ResourceLimits, flight_s: float) -> Usage:
    step = options.verify_step_s
    if not (0.0 < step <= 0.01):
        samples = math.inf  # the verifier refuses such a step: name the field here instead
    else:
        samples = math.ceil(flight_s / step) + 1 if math.isfinite(flight_s) else math.inf
    what = f"fine samples to verify the shortest possible flight (the step must be in (0, 0.01] s, got {step:g} s)"
    return Usage(
        "verify_samples", float(samples), limits.max_verify_samples, "samples", "options.verify_step_s", what
    )


def _escape_steps(problem: PlanningProblem, options: PlanOptions) -> tuple[float, str]:
    """The escape planner's steps per candidate (its horizon, then braking to rest) and what drives them."""
    b = problem.vehicle.bounds
    horizon = max(1, math.ceil(options.escape_horizon_s / ESCAPE_STEP_S - 1e-9))
    braking = problem.vehicle.speed_max() / b.accel_max / ESCAPE_STEP_S
    steps = horizon + (math.ceil(braking) if math.isfinite(braking) else math.inf) + 1
    return steps, "options.escape_horizon_s" if horizon >= braking else "vehicle.bounds.accel_max"


def _escape_samples(problem: PlanningProblem, options: PlanOptions, limits: ResourceLimits) -> Usage:
    steps, drives = _escape_steps(problem, options)
    what = "states the escape planner simulates at once (candidates x steps of its horizon and braking)"
    return Usage(
        "escape_samples", ESCAPE_CANDIDATES * (steps + 1), limits.max_escape_samples, "states", drives, what
    )


def _static_counts(problem: PlanningProblem) -> tuple[int, int, int]:
    obs = problem.scene.obstacles
    return (
        sum(isinstance(o, Sphere) for o in obs),
        sum(isinstance(o, Box) for o in obs),
        sum(isinstance(o, Cylinder) for o in obs),
    )


def _clearance_terms(problem: PlanningProblem, options: PlanOptions, limits: ResourceLimits) -> Usage:
    """The largest batched clearance check: points x body spheres x obstacles of the most numerous type (each
    type is one broadcast), for the escape candidates' samples and for one tree extension's rollouts."""
    spheres = len(problem.vehicle.body.radii)
    per_type = max(1, *_static_counts(problem))
    tree = options.rrt.k_controls * options.rrt.steps_max
    checks = [(float(tree), "options.rrt.k_controls")]
    if options.escape_enabled(problem):
        steps, drives = _escape_steps(problem, options)
        checks.append((ESCAPE_CANDIDATES * steps, drives))
    points, drives = max(checks, key=lambda c: c[0])
    if spheres > 1 and spheres >= per_type:
        drives = "vehicle.body"
    elif per_type > spheres and per_type > 16:
        drives = "scene.obstacles"
    what = "point-obstacle pairs of one batched clearance check (points x body spheres x obstacles of a type)"
    return Usage(
        "clearance_terms", points * spheres * per_type, limits.max_clearance_terms, "pairs", drives, what
    )


# --- helpers -------------------------------------------------------------------------------------------------
def _contingency(problem: PlanningProblem, options: PlanOptions) -> bool:
    """Whether a contingency plan will be posed: a mode, a rope plane, start and goal on opposite sides."""
    plane = problem.scene.rope_plane
    if plane is None or options.contingency.mode is ContingencyMode.NONE:
        return False
    (ax, ay), (bx, by) = plane.a, plane.b

    def side(p: tuple[float, ...]) -> float:
        s = (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)
        return math.copysign(1.0, s) if s else 0.0

    # As planning.contingency decides: the plan is guarded unless both lie on the same side (signs equal).
    return side(problem.start) != side(problem.goal.center)


def _diagonal(problem: PlanningProblem) -> float:
    room = problem.scene.room
    return math.dist(room.lo, room.hi)


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return str(x)
    if x >= 1e6:
        return f"{x:.3g}"
    return f"{x:.4g}" if x != int(x) else str(int(x))
