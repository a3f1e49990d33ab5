"""The resource model (``kinopt.planning.resources``): every request-driven allocation bounded before any work.

One test per resource: a request over its limit is refused by the library pipeline with ``resource_limit``
naming the field that drives it, before any stage has started (no progress event at all). The crash requests
of the issue (rooms of 1e308 and 1e6 m, bounds of +-1e308, a speed bound of 1e-9) are refused the same way. The
estimates agree with what the planner really builds (grids cell for cell, NLPs from above within 1.5x), the
defaults accept every example, benchmark scene and test problem, and the occupancy grid itself refuses shapes it
cannot build with a typed error instead of crashing.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
import pytest

from kinopt.core.errors import ErrorCode, InvalidRequestError, InvalidSceneError, ResourceLimitError
from kinopt.core.geometry import grid as grid_module
from kinopt.core.geometry.grid import OccupancyGrid
from kinopt.core.geometry.lattice import LOWER_BOUND_CELLS, auto_resolution, lattice_cells
from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.planners.escape import EscapeOptions
from kinopt.core.planners.guide import Guide
from kinopt.core.planners.options import GuideOptions
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.ocp import nlp_size, obstacles
from kinopt.ocp.options import OCPOptions
from kinopt.planning.format import load_request
from kinopt.planning.options import PlannerKind, PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.resources import (
    ESCAPE_CANDIDATES,
    ESCAPE_STEP_S,
    ResourceLimits,
    check_resources,
    estimate_resources,
    within_limits,
)
from tests.conftest import (
    ROOT,
    cluttered_problem,
    lab_request,
    lab_request_with,
    open_room_problem,
    walker_request,
)

ROPE_JSON = ROOT / "examples" / "rope_lab.json"


_request = lab_request_with


def _refused(source: Any, options: PlanOptions | None = None) -> ResourceLimitError:
    """Plan through the library pipeline and return its refusal; no stage may have started (no event)."""
    if isinstance(source, PlanningProblem):
        problem, opts = source, options or PlanOptions()
    else:
        problem, opts = load_request(source)
        opts = options if options is not None else opts
    events: list[Any] = []
    with pytest.raises(ResourceLimitError) as info:
        plan(problem, opts, progress=events.append)
    assert events == [], "a stage started before the resource check"
    assert info.value.code is ErrorCode.RESOURCE_LIMIT
    assert isinstance(info.value, InvalidRequestError)  # HTTP 422, status invalid_request
    return info.value


# --- the crash requests of the issue ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("lo", "hi"),
    [
        ((0.0, 0.0, 0.0), (1e308, 1e308, 1e308)),  # segfaulted the grid code
        ((-1e308,) * 3, (1e308,) * 3),  # "cannot convert float NaN to integer"
        ((0.0, 0.0, 0.0), (1e6, 1e6, 1e6)),  # "broadcast dimensions too large"
    ],
)
def test_absurd_rooms_are_refused_naming_the_room(lo: tuple[float, ...], hi: tuple[float, ...]) -> None:
    # Built in code (the request format may refuse such numbers at its edge already).
    problem = PlanningProblem(
        Scene(Room(lo, hi)), (1.0, 1.0, 1.0, 0.0, 0.0, 0.0), GoalRegion((9.0, 5.0, 1.5), 0.3)
    )
    err = _refused(problem)
    assert err.field == "scene.room"
    assert "warehouse" in err.message


@pytest.mark.parametrize("hi", [1e308, 1e6])
def test_absurd_rooms_in_a_request_are_refused_naming_the_room(hi: float) -> None:
    body = _request(scene__room={"min": [0, 0, 0], "max": [hi] * 3})
    try:
        problem, options = load_request(body)
    except InvalidRequestError as exc:  # the format's own range on numbers
        assert exc.field is not None and exc.field.startswith("scene.room"), exc
        return
    assert _refused(problem, options).field == "scene.room"


def test_a_room_larger_than_a_warehouse_is_refused_and_one_within_is_not() -> None:
    assert _refused(_request(scene__room={"min": [0, 0, 0], "max": [101, 6, 3]})).field == "scene.room"
    problem, options = load_request(_request(scene__room={"min": [0, 0, 0], "max": [99, 6, 3]}))
    assert check_resources(problem, options)["room_side_m"].amount == 99


@pytest.mark.parametrize("speed", [1e-9, 1e-4])  # 1e-9 asked for 380 GiB; 1e-4 ran 87 s on a 5 s budget
def test_a_speed_bound_too_small_to_reach_the_goal_names_the_speed_bound(speed: float) -> None:
    err = _refused(_request(vehicle__bounds__speed_max=speed))
    assert err.field == "vehicle.bounds.speed_max"
    assert "shortest flight" in err.message


def test_the_flight_limit_is_the_straight_line_minimum_time() -> None:
    # From rest, free final speed: L / v_max + v_max / (2 a_max) (docs/design.md, the lower bound).
    problem = open_room_problem(distance=6.0, radius=0.3)
    est = estimate_resources(problem, PlanOptions(), ResourceLimits())
    assert est["flight_s"].amount == pytest.approx(5.7 / 1.0 + 1.0 / (2 * 0.5))
    tight = ResourceLimits(max_flight_s=6.6)
    with pytest.raises(ResourceLimitError) as info:
        check_resources(problem, PlanOptions(), tight)
    assert info.value.field == "vehicle.bounds.speed_max"
    check_resources(problem, PlanOptions(), ResourceLimits(max_flight_s=6.8))


def test_an_acceleration_bound_too_small_names_the_acceleration_bound() -> None:
    assert _refused(_request(vehicle__bounds__accel_max=1e-7)).field == "vehicle.bounds.accel_max"


def test_a_broken_motor_too_slow_for_the_branches_names_kappa() -> None:
    body = json.loads(ROPE_JSON.read_text())
    body.setdefault("vehicle", {})["broken"] = {"kappa": 1e-4}
    assert _refused(body).field == "vehicle.broken.kappa"
    # Without a contingency plan there are no branches to fly.
    body["options"]["contingency"] = "none"
    problem, options = load_request(body)
    assert "broken_flight_s" not in [u.name for u in check_resources(problem, options)]


# --- allocations -----------------------------------------------------------------------------------------------
def test_a_guide_grid_over_the_limit_names_the_room() -> None:
    # 100 x 100 x 10 m is within the room limit, but its 0.2 m guide grid has 12.5 million cells.
    err = _refused(_request(scene__room={"min": [0, 0, 0], "max": [100, 100, 10]}))
    assert err.field == "scene.room"
    assert "cells" in err.message


def test_a_fine_guide_resolution_names_the_resolution() -> None:
    problem, options = load_request(lab_request())
    rrt = dataclasses.replace(options.rrt, guide=GuideOptions(resolution_m=0.01))
    err = _refused(problem, dataclasses.replace(options, rrt=rrt))
    assert err.field == "options.rrt.guide.resolution_m"


def test_too_many_intervals_name_the_interval_fields() -> None:
    problem, options = load_request(lab_request())
    many = dataclasses.replace(options, ocp=OCPOptions(intervals=500))
    assert _refused(problem, many).field == "options.ocp_intervals"
    cap = dataclasses.replace(options, ocp=OCPOptions(max_intervals=1000))
    assert _refused(problem, cap).field == "options.ocp.max_intervals"


def test_a_lower_interval_cap_clamps_what_the_library_chooses() -> None:
    # A server capping intervals at 100 plans default requests with at most 100 (their duration's count would
    # reach max_intervals = 150) rather than refusing every one of them.
    problem, options = load_request(lab_request())
    limits = ResourceLimits(max_ocp_intervals=100)
    with pytest.raises(ResourceLimitError):
        check_resources(problem, options, limits)
    clamped = within_limits(options, limits)
    assert clamped.ocp.max_intervals == 100 and clamped.ocp.intervals_for(1e3) == 100
    assert check_resources(problem, clamped, limits)["ocp_intervals"].amount == 100
    assert within_limits(options, ResourceLimits()) is options


def test_the_interval_count_includes_the_refinements_growth() -> None:
    problem, options = load_request(lab_request())
    given = dataclasses.replace(options, ocp=OCPOptions(intervals=100, max_intervals=150))
    # Three rounds: the third adds 10 intervals (ocp.refine).
    assert check_resources(problem, given)["ocp_intervals"].amount == 110


def _boxes(n: int, z: float = 2.7) -> list[dict[str, Any]]:
    """n small boxes in a layer under the lab's ceiling, away from the start and the goal."""
    out = []
    for i in range(n):
        x, y = 1.0 + 8.0 * (i % 20) / 19, 1.0 + 4.0 * (i // 20) / max(1, (n - 1) // 20)
        out.append({"type": "box", "center": [x, y, z], "size": [0.1, 0.1, 0.1]})
    return out


def _moving_boxes(n: int, waypoints: list[int]) -> list[dict[str, Any]]:
    """n moving boxes near the ceiling, obstacle i with ``waypoints[i]`` waypoints."""
    out = []
    for i in range(n):
        k = waypoints[i]
        wps = [
            {"t": float(j), "position": [1.0 + 8.0 * j / max(1, k - 1), 1.0 + 0.2 * i, 2.7]} for j in range(k)
        ]
        out.append({"type": "box", "size": [0.1, 0.1, 0.1], "waypoints": wps})
    return out


def test_moving_obstacles_whose_nlp_is_too_large_name_the_waypoints_that_pad_it() -> None:
    counts = [8] * 16
    counts[3] = 64  # obstacle 3 sets every obstacle's padded segments
    body = _request(scene__moving_obstacles=_moving_boxes(16, counts))
    err = _refused(body)
    assert err.field == "scene.moving_obstacles.3.waypoints"
    assert "NLP" in err.message
    # Four waypoints each (no more than the smallest pad): the count itself drives it.
    problem, options = load_request(_request(scene__moving_obstacles=_moving_boxes(16, [4] * 16)))
    tight = ResourceLimits(max_nlp_bytes=1 << 20)
    with pytest.raises(ResourceLimitError) as info:
        check_resources(problem, options, tight)
    assert info.value.field == "scene.moving_obstacles"


def test_static_obstacles_count_when_every_one_is_in_the_nlp() -> None:
    # A replan (or a strike re-solve) puts every static obstacle into its NLP: 200 boxes at 40 intervals.
    problem, options = load_request(_request(scene__obstacles=_boxes(200)))
    check_resources(problem, options)  # the plain plan's first round takes only those near the warm start
    every = dataclasses.replace(
        options, refine_options=dataclasses.replace(options.refine_options, active_radius_m=math.inf)
    )
    assert _refused(problem, every).field == "scene.obstacles"


def test_a_contingency_plan_counts_every_static_obstacle() -> None:
    body = json.loads(ROPE_JSON.read_text())
    body["scene"]["obstacles"] += _boxes(200)
    assert _refused(body).field == "scene.obstacles"


def test_tree_nodes_over_the_limit_name_max_nodes() -> None:
    problem, options = load_request(lab_request())
    big = dataclasses.replace(options, rrt=dataclasses.replace(options.rrt, max_nodes=10**6))
    assert _refused(problem, big).field == "options.rrt.max_nodes"
    # BiRRT grows two trees.
    two = dataclasses.replace(
        options, planner=PlannerKind.BIRRT, rrt=dataclasses.replace(options.rrt, max_nodes=250_000)
    )
    check_resources(problem, dataclasses.replace(two, planner=PlannerKind.RRT))  # one tree of 250 000
    assert _refused(problem, two).field == "options.rrt.max_nodes"


@pytest.mark.parametrize("planner", list(PlannerKind))
def test_every_planner_in_its_default_configuration_is_within_the_default_limits(
    planner: PlannerKind,
) -> None:
    problem, options = load_request(lab_request())
    check_resources(problem, dataclasses.replace(options, planner=planner))


@pytest.mark.parametrize("step", [1e-6, 0.02, 0.0])
def test_a_verification_step_too_fine_or_out_of_range_names_the_step(step: float) -> None:
    problem, options = load_request(lab_request())
    err = _refused(problem, dataclasses.replace(options, verify_step_s=step))
    assert err.field == "options.verify_step_s"
    if step > 0.01 or step <= 0.0:  # out of range: said so, not "inf samples, over the limit"
        assert f"got {step:g} s" in err.message and "no finite number of samples" in err.message
        assert "inf" not in err.message


def test_escape_candidates_over_the_limit_name_what_lengthens_them() -> None:
    # A moving start turns the escape motion on; braking from 1 m/s at 0.004 m/s^2 takes 250 s of 0.1 s steps.
    slow = _request(start__speed=0.5, vehicle__bounds__accel_max=0.004)
    assert _refused(slow).field == "vehicle.bounds.accel_max"
    problem, options = load_request(_request(start__speed=0.5, options__escape_horizon_s=60.0))
    est = check_resources(problem, options)
    steps = 600 + math.ceil(1.0 / 0.5 / ESCAPE_STEP_S) + 1
    assert est["escape_samples"].amount == ESCAPE_CANDIDATES * (steps + 1)
    with pytest.raises(ResourceLimitError) as info:
        check_resources(problem, options, ResourceLimits(max_escape_samples=10_000))
    assert info.value.field == "options.escape_horizon_s"


def test_no_escape_no_escape_samples() -> None:
    problem, options = load_request(lab_request())  # static scene, start at rest: no escape motion
    assert "escape_samples" not in [u.name for u in check_resources(problem, options)]


def test_batched_clearance_checks_over_the_limit_name_the_body_or_the_obstacles() -> None:
    sixteen = [{"offset": [0.02 * i - 0.15, 0.0, 0.0], "radius": 0.05} for i in range(16)]
    many = _request(start__speed=0.5, vehicle__body=sixteen, scene__obstacles=_boxes(100))
    assert _refused(many).field == "scene.obstacles"
    problem, options = load_request(_request(start__speed=0.5, vehicle__body=sixteen))
    with pytest.raises(ResourceLimitError) as info:
        check_resources(problem, options, ResourceLimits(max_clearance_terms=10_000))
    assert info.value.field == "vehicle.body"


def test_limits_must_be_positive_and_grids_buildable() -> None:
    with pytest.raises(ValueError, match="max_flight_s"):
        ResourceLimits(max_flight_s=0.0)
    with pytest.raises(ValueError, match="max_grid_cells"):
        ResourceLimits(max_grid_cells=10**9)


def test_the_options_carry_the_limits_to_the_pipeline() -> None:
    problem, options = load_request(lab_request())
    tight = dataclasses.replace(options, resources=ResourceLimits(max_room_side_m=5.0))
    assert _refused(problem, tight).field == "scene.room"


# --- the estimates agree with what is built ---------------------------------------------------------------------
@pytest.mark.parametrize("size", [(10.0, 6.0, 3.0), (30.0, 0.6, 0.6), (20.0, 10.0, 3.0)])
def test_grid_estimates_are_the_cells_the_grids_have(size: tuple[float, float, float]) -> None:
    scene = Scene(Room((0.0, 0.0, 0.0), size))
    lb = OccupancyGrid(scene, 0.2)
    assert math.prod(lb.shape) == lattice_cells(list(size), auto_resolution(list(size), LOWER_BOUND_CELLS))
    start = (0.5, 0.3, 0.3, 0.0, 0.0, 0.0)
    problem = PlanningProblem(scene, start, GoalRegion((size[0] - 0.5, 0.3, 0.3), 0.2))
    guide = Guide(problem, GuideOptions())
    guide_cells = lattice_cells(list(size), GuideOptions().resolution_m)
    # In the 0.6 m corridor no conservative cell is free: the guide falls back to permissive cells at its own
    # resolution, as many as the estimate.
    assert guide.permissive is (size[1] < 1.0)
    assert math.prod(guide.grid.shape) == guide_cells
    est = estimate_resources(problem, PlanOptions(), ResourceLimits())["grid_cells"].amount
    assert est == max(math.prod(lb.shape), guide_cells)


def test_the_escape_constants_are_the_escape_planners() -> None:
    opt = EscapeOptions()
    assert opt.candidates + 1 == ESCAPE_CANDIDATES and opt.step_s == ESCAPE_STEP_S


def test_the_size_models_lifted_midpoints_are_the_ocps() -> None:
    from kinopt.ocp.collocation import lifts_midpoints

    for counts in [(0, 0, 0), (1, 0, 0), (0, 2, 0), (0, 0, 3)]:
        for field in (False, True):
            shape = nlp_size.NLPShape(40, statics=counts, field=field)
            assert shape.lifted == lifts_midpoints(counts, field)
    assert not nlp_size.NLPShape(40, moving_spheres=4, waypoints=8).lifted  # moving rows use the chord


def test_the_nlp_padding_is_the_ocps() -> None:
    assert nlp_size.WAYPOINT_PADS == obstacles.WAYPOINT_PADS
    assert nlp_size.MOVING_COUNT_PAD == obstacles.MOVING_COUNT_PAD
    room = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))
    for n, k in [(1, 1), (3, 5), (5, 9), (9, 64), (2, 100)]:
        moving = tuple(
            MovingObstacle(
                tuple(float(t) for t in range(k)),
                tuple((1.0, 1.0, 1.0 + 0.01 * t) for t in range(k)),
                radius=0.1,
            )
            for _ in range(n)
        )
        shape = obstacles.moving_shape(Scene(room, moving=moving))
        assert shape.spheres == nlp_size.pad_moving_count(n)
        assert shape.waypoints == nlp_size.pad_waypoints(k)


# --- the defaults accept what kinopt is for ------------------------------------------------------------------------
def _known_requests() -> list[tuple[str, Any]]:
    import bench.scenes as scenes

    reqs: list[tuple[str, Any]] = [
        (p.name, p)  # by path: asset files are relative to the request file
        for p in sorted((ROOT / "examples").glob("*.json"))
        if "events" not in p.name
    ]
    reqs += [
        (name, getattr(scenes, name)())
        for name in ("open_room", "pillar_forest", "zigzag_maze", "clutter_3d")
    ]
    reqs.append(("walker", walker_request()))
    return reqs


@pytest.mark.parametrize(("name", "body"), _known_requests())
def test_the_default_limits_accept_every_example_and_benchmark(name: str, body: Any) -> None:
    problem, options = load_request(body)
    est = check_resources(problem, options)
    assert est.first_over is None, name


def test_the_default_limits_accept_the_test_problems() -> None:
    for problem in (open_room_problem(), cluttered_problem()):
        check_resources(problem, PlanOptions())


# --- the grid itself refuses what it cannot build ------------------------------------------------------------------
def test_the_grid_refuses_a_non_finite_room_with_a_typed_error() -> None:
    # Before: SIGSEGV (a room of 1e308 m overflows the volume; NumPy's grid code then read NaN shapes).
    huge = Scene(Room((0.0, 0.0, 0.0), (1e308, 1e308, 1e308)))
    with pytest.raises(InvalidSceneError) as info:
        OccupancyGrid(huge, 0.2)
    assert info.value.field == "scene.room"
    wide = Scene(Room((-1e308,) * 3, (1e308,) * 3))
    with pytest.raises(InvalidSceneError):
        OccupancyGrid(wide, 0.2, resolution_m=0.2)


def test_the_grid_refuses_more_cells_than_any_machine_here_holds() -> None:
    big = Scene(Room((0.0, 0.0, 0.0), (1e6, 1e6, 1e6)))
    with pytest.raises(ResourceLimitError) as info:
        OccupancyGrid(big, 0.2, resolution_m=0.2)  # before: "broadcast dimensions too large" (a 500)
    assert info.value.field == "scene.room"


def test_the_free_segment_test_in_chunks_answers_as_in_one_piece(monkeypatch: pytest.MonkeyPatch) -> None:
    problem = cluttered_problem()
    g = OccupancyGrid(problem.scene, 0.2)
    rng = np.random.default_rng(3)
    a = rng.uniform((0, 0, 0), (8, 5, 3), size=(40, 3))
    b = rng.uniform((0, 0, 0), (8, 5, 3), size=(40, 3))
    whole = g.segment_free(a, b)
    monkeypatch.setattr(grid_module, "_SEGMENT_POINTS", 50)  # a few segments per chunk
    assert np.array_equal(g.segment_free(a, b), whole)
    assert whole.any() and not whole.all()


def test_the_crash_room_as_a_scene_object_is_refused_through_the_planner_too() -> None:
    problem = PlanningProblem(
        Scene(Room((0.0, 0.0, 0.0), (1e308, 1e308, 1e308)), (Box((5.0, 5.0, 5.0), (1.0, 1.0, 1.0)),)),
        (1.0, 1.0, 1.0, 0.0, 0.0, 0.0),
        GoalRegion((9.0, 5.0, 1.5), 0.3),
    )
    assert _refused(problem).field == "scene.room"


def test_the_check_is_arithmetic_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """No grid or guide is built by the check (each would raise here)."""

    def boom(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the resource check built a grid")

    monkeypatch.setattr(OccupancyGrid, "__init__", boom)
    monkeypatch.setattr(Guide, "__init__", boom)
    for _, body in _known_requests():
        check_resources(*load_request(body))
