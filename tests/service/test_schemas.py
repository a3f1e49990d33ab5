"""Committed JSON Schema files, the request round trip to core types, and schema defaults against core; what
the schema says is valid against what the models accept (strict numbers, name limits, tagged moving obstacles,
the rules the schema cannot express), and the committed examples and factories validating as before."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from pydantic import BaseModel, ValidationError

from kinopt.core.geometry.scene import Box, Cylinder, Sphere
from kinopt.core.problem import Objective, PlanningProblem
from kinopt.core.vehicle import Body, Bounds, BrokenMotor
from kinopt.planning.format import (
    MAX_MAGNITUDE,
    NAME_MAX_LENGTH,
    RULES_BEYOND_SCHEMA,
    BoundsModel,
    BrokenMotorModel,
    PlanRequestModel,
    SceneModel,
    VehicleModel,
    request_model,
    to_problem,
    to_vehicle,
)
from kinopt.planning.options import PlannerKind
from kinopt.planning.simulation_format import EventsModel
from kinopt.service.models import ReplanRequestModel, StrikeRequest
from tests.conftest import (
    ROOT,
    cluttered_problem,
    lab_request,
    open_room_problem,
    sealed_goal_problem,
    walker_request,
)
from tests.service.conftest import walled_request

SCHEMA_DIR = Path(__file__).resolve().parents[2] / "service" / "jsonschema"


@pytest.mark.parametrize(
    ("filename", "model", "command"),
    [
        ("scene.schema.json", SceneModel, "kinopt schema scene"),
        ("plan_request.schema.json", PlanRequestModel, "kinopt schema request"),
    ],
)
def test_committed_schema_is_current(filename: str, model: type[BaseModel], command: str) -> None:
    path = SCHEMA_DIR / filename
    assert path.is_file(), f"{path} is missing: generate it with `{command} > service/jsonschema/{filename}`"
    assert json.loads(path.read_text()) == model.model_json_schema(), (
        f"{path} is out of date: regenerate it with `{command} > service/jsonschema/{filename}`"
    )


def test_lab_request_round_trip() -> None:
    raw = lab_request()
    req = PlanRequestModel.model_validate(raw)
    problem, options = to_problem(req)
    assert isinstance(problem, PlanningProblem)

    s = raw["start"]
    assert problem.start == (*s["position"], s["yaw"], s["pitch"], s["speed"])
    assert problem.goal.center == tuple(raw["goal"]["position"])
    assert problem.goal.radius == raw["goal"]["radius"]
    assert problem.goal.speed_max is None
    assert problem.objective is Objective.MIN_TIME

    room = problem.scene.room
    assert tuple(room.lo) == tuple(raw["scene"]["room"]["min"])
    assert tuple(room.hi) == tuple(raw["scene"]["room"]["max"])
    kinds = [type(ob) for ob in problem.scene.obstacles]
    assert kinds == [Cylinder, Cylinder, Cylinder, Box, Box, Sphere]
    assert [ob.name for ob in problem.scene.obstacles] == [ob["name"] for ob in raw["scene"]["obstacles"]]
    pillar = problem.scene.obstacles[0]
    assert isinstance(pillar, Cylinder)
    assert tuple(pillar.center_xy) == (2.5, 2.0)
    assert pillar.radius == 0.3

    assert options.planner is PlannerKind.RRT
    assert options.seed == 0
    assert options.budget_s == 10.0
    assert options.refine is True
    problem.validate()  # the example is a plannable request


def test_json_dump_round_trip_is_lossless() -> None:
    # The app sends request.model_dump(mode="json") to the worker, which validates it again.
    req = PlanRequestModel.model_validate(lab_request())
    again = PlanRequestModel.model_validate(json.loads(json.dumps(req.model_dump(mode="json"))))
    assert again == req
    assert to_problem(again)[0] == to_problem(req)[0]


def test_schema_defaults_match_core_defaults() -> None:
    assert to_vehicle(VehicleModel()).bounds == Bounds()
    assert to_vehicle(VehicleModel()).body == Body()
    assert to_vehicle(VehicleModel()).broken == BrokenMotor()
    b = BoundsModel()
    assert (b.omega_max, b.alpha_max, b.accel_max, b.theta_max, b.speed_max) == (
        Bounds().omega_max,
        Bounds().alpha_max,
        Bounds().accel_max,
        Bounds().theta_max,
        Bounds().speed_max,
    )
    broken = BrokenMotorModel()
    assert (broken.kappa, broken.eps_psi) == (BrokenMotor().kappa, BrokenMotor().eps_psi)


def test_obstacle_type_discriminator() -> None:
    raw = lab_request()
    raw["scene"]["obstacles"] = [{"type": "torus", "center": [1, 1, 1], "radius": 0.2}]
    with pytest.raises(ValidationError) as exc:
        PlanRequestModel.model_validate(raw)
    err = exc.value.errors()[0]
    assert err["type"] == "union_tag_invalid"
    assert err["loc"] == ("scene", "obstacles", 0)


def test_room_must_be_ordered() -> None:
    with pytest.raises(ValidationError) as exc:
        SceneModel.model_validate({"room": {"min": [0, 0, 0], "max": [10, 0, 3]}})
    assert "room.max must exceed room.min" in str(exc.value)


def _with_moving(*moving: dict) -> dict:
    req = lab_request()
    req["scene"]["moving_obstacles"] = list(moving)
    return req


def test_moving_obstacles_convert_to_core() -> None:
    req = _with_moving(
        {
            "type": "box",
            "name": "cart",
            "size": [1, 0.6, 1.2],
            "waypoints": [{"t": 0, "position": [5, 0.5, 0.6]}, {"t": 4, "position": [5, 3, 0.6]}],
            "after": "leave",
        },
        {
            "type": "sphere",
            "name": "d2",
            "radius": 0.3,
            "motion": {"position": [9, 1, 1.5], "velocity": [-0.5, 0, 0]},
        },
    )
    problem, options = to_problem(PlanRequestModel.model_validate(req))
    cart, d2 = problem.scene.moving
    assert cart.size == (1.0, 0.6, 1.2) and cart.times == (0.0, 4.0) and cart.after == "leave"
    assert d2.radius == 0.3 and d2.after == "leave" and d2.end_time == pytest.approx((9 + 0.3) / 0.5)
    assert options.escape_enabled(problem)  # on by default with moving obstacles


@pytest.mark.parametrize(
    ("moving", "loc", "kind"),
    [
        # the shape is the schema's (a union tagged by type): pydantic puts the tag into the location
        ({"type": "sphere", "waypoints": [{"t": 0, "position": [1, 1, 1]}]}, ("sphere", "radius"), "missing"),
        (
            {"type": "box", "radius": 0.3, "size": [1, 1, 1], "waypoints": [{"t": 0, "position": [1, 1, 1]}]},
            ("box", "radius"),
            "none_required",
        ),
        (
            {"type": "box", "radius": 0.3, "waypoints": [{"t": 0, "position": [1, 1, 1]}]},
            ("box", "size"),
            "missing",
        ),
        ({"type": "sphere", "radius": 0.3}, ("sphere",), "value_error"),
        (
            {
                "type": "sphere",
                "radius": 0.3,
                "waypoints": [{"t": 1, "position": [1, 1, 1]}, {"t": 1, "position": [2, 1, 1]}],
            },
            ("sphere",),
            "waypoint_order",
        ),
        (
            {
                "type": "sphere",
                "radius": 0.3,
                "motion": {"position": [1, 1, 1], "velocity": [1, 0, 0], "until_s": 0},
            },
            ("sphere", "motion"),
            "until_order",
        ),
    ],
)
def test_bad_moving_obstacles_name_the_field(moving: dict, loc: tuple, kind: str) -> None:
    with pytest.raises(ValidationError) as err:
        PlanRequestModel.model_validate(_with_moving(moving))
    e = err.value.errors()[0]
    assert e["loc"] == ("scene", "moving_obstacles", 0, *loc) and e["type"] == kind, e


def test_contingency_with_moving_obstacles_converts() -> None:
    req = _with_moving(
        {"type": "sphere", "radius": 0.3, "motion": {"position": [9, 1, 1.5], "velocity": [0, 0, 0]}}
    )
    req["scene"]["rope_plane"] = {"a": [5, 0], "b": [5, 6]}
    req["options"]["contingency"] = "nominal"
    problem, options = to_problem(PlanRequestModel.model_validate(req))
    assert problem.scene.moving and problem.scene.rope_plane is not None
    assert options.contingency.mode == "nominal"


# --- the format before and after: every committed request validates as it did --------------------------------
GOLDEN = json.loads((Path(__file__).parent / "data" / "format_golden.json").read_text())


def _sources() -> dict[str, tuple[type[BaseModel], Callable[[], dict[str, Any]]]]:
    def file(path: Path, key: str | None = None) -> Callable[[], dict[str, Any]]:
        return lambda: json.loads(path.read_text()) if key is None else json.loads(path.read_text())[key]

    out: dict[str, tuple[type[BaseModel], Callable[[], dict[str, Any]]]] = {}
    for path in sorted((ROOT / "examples").glob("*.json")):
        model: type[BaseModel] = EventsModel if path.name.endswith("_events.json") else PlanRequestModel
        out[f"examples/{path.name}"] = (model, file(path))
    rope = ROOT / "tests" / "service" / "data" / "rope_plan.json"
    out["tests/service/data/rope_plan.json:request"] = (PlanRequestModel, file(rope, "request"))
    for name, factory in [("lab_request()", lab_request), ("walker_request()", walker_request)]:
        out[name] = (PlanRequestModel, factory)
    out["walled_request()"] = (PlanRequestModel, walled_request)
    for name, problem in [
        ("open_room_problem()", open_room_problem),
        ("cluttered_problem()", cluttered_problem),
        ("sealed_goal_problem()", sealed_goal_problem),
    ]:
        out[f"request_model({name})"] = (
            PlanRequestModel,
            lambda problem=problem: request_model(problem()).model_dump(mode="json"),
        )
    return out


SOURCES = _sources()


def test_every_example_and_factory_is_in_the_golden_file() -> None:
    assert set(SOURCES) == set(GOLDEN) - {"_about"}


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_examples_and_factories_validate_as_before(name: str) -> None:
    model, source = SOURCES[name]
    raw = source()
    # The same values as the format before strict numbers and the moving-obstacle union gave (golden file).
    assert model.model_validate(raw).model_dump(mode="json") == GOLDEN[name]
    # ... and the published schema calls the request valid.
    schema = (
        json.loads((SCHEMA_DIR / "plan_request.schema.json").read_text())
        if model is PlanRequestModel
        else model.model_json_schema()
    )
    jsonschema.Draft202012Validator(schema).validate(raw)


# --- strict numbers and booleans -------------------------------------------------------------------------------
def _set(body: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    body = copy.deepcopy(body)
    *parents, last = [int(p) if p.isdigit() else p for p in path.split(".")]
    node: Any = body
    for key in parents:
        node = node[key]
    node[last] = value
    return body


def _first_error(model: type[BaseModel], body: dict[str, Any]) -> dict[str, Any]:
    with pytest.raises(ValidationError) as exc:
        model.model_validate(body)
    return dict(exc.value.errors()[0])


NUMBER_FIELDS = [
    "scene.room.min.0",
    "scene.obstacles.0.radius",  # the lab's first obstacle, a cylinder
    "scene.obstacles.0.z_min",
    "start.position.2",
    "start.yaw",
    "goal.radius",
    "options.budget_s",
    "options.clearance_margin_m",
]


@pytest.mark.parametrize("path", NUMBER_FIELDS)
@pytest.mark.parametrize("value", ["0.5", True, False, "NaN"])
def test_strings_and_booleans_are_no_numbers(path: str, value: Any) -> None:
    err = _first_error(PlanRequestModel, _set(lab_request(), path, value))
    loc = ".".join(str(p) for p in err["loc"] if p not in ("cylinder",))  # the union's tag
    assert loc == path and err["type"] == "float_type", err


@pytest.mark.parametrize("path", ["options.seed", "options.ocp_intervals", "options.guide_classes"])
@pytest.mark.parametrize("value", ["8", True])
def test_strings_and_booleans_are_no_integers(path: str, value: Any) -> None:
    err = _first_error(PlanRequestModel, _set(lab_request(), path, value))
    assert err["loc"] == tuple(path.split(".")) and err["type"] == "int_type", err


@pytest.mark.parametrize(("value", "ok"), [(0, False), (1, True), (4, True), (5, False), (2.5, False)])
def test_guide_classes_are_bounded(value: Any, ok: bool) -> None:
    """At least the shortest path's class; at most GUIDE_CLASSES_MAX (each class is one more OCP start)."""
    body = _set(lab_request(), "options.guide_classes", value)
    if ok:
        _, options = to_problem(PlanRequestModel.model_validate(body))
        assert options.guide_classes == value
    else:
        err = _first_error(PlanRequestModel, body)
        assert err["loc"] == ("options", "guide_classes"), err


def test_ints_serve_where_floats_belong_and_integral_floats_where_ints_do() -> None:
    body = _set(_set(lab_request(), "start.yaw", 1), "options.budget_s", 2)
    body = _set(_set(body, "options.seed", 7.0), "options.ocp_intervals", 40.0)  # JSON Schema integers too
    req = PlanRequestModel.model_validate(body)
    assert req.start.yaw == 1.0 and isinstance(req.start.yaw, float) and req.options.budget_s == 2.0
    assert req.options.seed == 7 and isinstance(req.options.seed, int) and req.options.ocp_intervals == 40


@pytest.mark.parametrize("path", ["options.refine", "options.improve", "options.escape"])
@pytest.mark.parametrize("value", [1, 0, "true", "yes"])
def test_booleans_stay_booleans(path: str, value: Any) -> None:
    err = _first_error(PlanRequestModel, _set(lab_request(), path, value))
    assert err["loc"] == tuple(path.split(".")) and err["type"] == "bool_type", err
    options = PlanRequestModel.model_validate(_set(lab_request(), path, False)).options
    assert getattr(options, path.split(".")[1]) is False


@pytest.mark.parametrize(
    ("body", "loc", "kind"),
    [
        ({"sign": True}, ("sign",), "int_type"),
        ({"sign": "1"}, ("sign",), "int_type"),
        ({"sign": 1, "time_s": "2"}, ("time_s",), "float_type"),
        ({"sign": -1, "state": {"position": [1, "1", 1]}}, ("state", "position", 1), "float_type"),
    ],
)
def test_strike_numbers_are_strict(body: dict[str, Any], loc: tuple[Any, ...], kind: str) -> None:
    err = _first_error(StrikeRequest, body)
    assert err["loc"] == loc and err["type"] == kind, err
    assert StrikeRequest.model_validate({"sign": 1.0}).sign == 1  # JSON Schema's enum counts 1.0 as 1


REPLAN = {"time_s": 1.0, "state": {"position": [1, 1, 1]}}


@pytest.mark.parametrize(
    ("change", "loc", "kind"),
    [
        ({"time_s": "1"}, ("time_s",), "float_type"),
        ({"seed": True}, ("seed",), "int_type"),
        ({"start_delay_s": False}, ("start_delay_s",), "float_type"),
        ({"deadline_s": "2"}, ("deadline_s",), "float_type"),
    ],
)
def test_replan_numbers_are_strict(change: dict[str, Any], loc: tuple[Any, ...], kind: str) -> None:
    err = _first_error(ReplanRequestModel, {**REPLAN, **change})
    assert err["loc"] == loc and err["type"] == kind, err


# --- names -----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("path", "tag"),
    [("scene.obstacles.0.name", "cylinder"), ("scene.moving_obstacles.0.name", "sphere")],
)
def test_names_are_at_most_64_characters(path: str, tag: str) -> None:
    body = walker_request()
    body["scene"]["obstacles"] = [
        {"type": "cylinder", "center_xy": [2.5, 2], "radius": 0.3, "z_min": 0, "z_max": 3}
    ]
    assert PlanRequestModel.model_validate(_set(body, path, "n" * NAME_MAX_LENGTH))
    for name in ("n" * (NAME_MAX_LENGTH + 1), "x" * 500_000):  # the 500 KB name
        err = _first_error(PlanRequestModel, _set(body, path, name))
        *head, last = path.split(".")
        assert err["loc"] == (*[int(p) if p.isdigit() else p for p in head], tag, last), err
        assert err["type"] == "string_too_long"


def test_event_obstacle_names_are_1_to_64_characters() -> None:
    event = {"time_s": 1.0, "obstacle": "cart", "velocity": [0, 0, 0]}
    assert EventsModel.model_validate({"events": [event]})
    for name, kind in (("", "string_too_short"), ("c" * (NAME_MAX_LENGTH + 1), "string_too_long")):
        err = _first_error(EventsModel, {"events": [{**event, "obstacle": name}]})
        assert err["loc"] == ("events", 0, "obstacle") and err["type"] == kind


# --- the schema says what is valid -----------------------------------------------------------------------------
def _request_schema() -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads((SCHEMA_DIR / "plan_request.schema.json").read_text()))


MOVING_PATH = {"waypoints": [{"t": 0, "position": [5, 3, 1]}]}


@pytest.mark.parametrize(
    "moving",
    [
        {"type": "box", "radius": 0.3, **MOVING_PATH},  # a box needs size
        {"type": "sphere", "size": [1, 1, 1], **MOVING_PATH},  # a sphere needs radius
        {"type": "sphere", "radius": 0.3, "size": [1, 1, 1], **MOVING_PATH},
        {"type": "sphere", "radius": 0.3},  # neither waypoints nor motion
        {"type": "sphere", "radius": 0.3, "motion": None, "waypoints": None},
        {
            "type": "sphere",
            "radius": 0.3,
            "motion": {"position": [1, 1, 1], "velocity": [0, 0, 0]},
            **MOVING_PATH,
        },
        {"type": "torus", "radius": 0.3, **MOVING_PATH},
    ],
)
def test_schema_refuses_what_the_models_refuse(moving: dict[str, Any]) -> None:
    body = _with_moving(moving)
    assert not _request_schema().is_valid(body)
    with pytest.raises(ValidationError):
        PlanRequestModel.model_validate(body)


@pytest.mark.parametrize(
    "moving",
    [
        {"type": "sphere", "radius": 0.3, "size": None, "motion": None, **MOVING_PATH},  # as models dump them
        {
            "type": "box",
            "size": [1, 1, 1],
            "radius": None,
            "waypoints": None,
            "motion": {"position": [1, 1, 1], "velocity": [0, 0, 0]},
        },
    ],
)
def test_schema_and_models_accept_dumped_moving_obstacles(moving: dict[str, Any]) -> None:
    body = _with_moving(moving)
    assert _request_schema().is_valid(body)
    assert PlanRequestModel.model_validate(body).scene.moving_obstacles[0].type == moving["type"]


# One request per rule the schema cannot express: valid by the schema, refused by the model with the rule's
# type, and the rule said in the field's description in the committed schema.
BEYOND = {
    "room_order": (lambda b: _set(b, "scene.room.max.1", 0), "RoomModel", "max"),
    "cylinder_height": (lambda b: _set(b, "scene.obstacles.0.z_max", -1), "CylinderModel", "z_max"),
    "rope_points": (
        lambda b: {**b, "scene": {**b["scene"], "rope_plane": {"a": [5, 0], "b": [5, 0]}}},
        "RopePlaneModel",
        "b",
    ),
    "waypoint_order": (
        lambda b: _with_moving(
            {
                "type": "sphere",
                "radius": 0.3,
                "waypoints": [{"t": 2, "position": [1, 1, 1]}, {"t": 1, "position": [2, 2, 1]}],
            }
        ),
        "MovingSphereModel",
        "waypoints",
    ),
    "until_order": (
        lambda b: _with_moving(
            {
                "type": "box",
                "size": [1, 1, 1],
                "motion": {"position": [1, 1, 1], "velocity": [1, 0, 0], "t0": 3, "until_s": 2},
            }
        ),
        "VelocityModel",
        "until_s",
    ),
    "asset_source": (
        lambda b: _set(
            b, "scene.obstacles.0", {"type": "mesh", "mode": "solid", "file": "a.stl", "asset_id": "0" * 64}
        ),
        "MeshModel",
        "file",
    ),
    "cloud_shape": (
        lambda b: _set(b, "scene.obstacles.0", {"type": "point_cloud", "points": [[1, 1, 1]]}),
        "PointCloudModel",
        "radius",
    ),
}


def test_every_rule_beyond_the_schema_has_a_case() -> None:
    assert set(BEYOND) == set(RULES_BEYOND_SCHEMA)


@pytest.mark.parametrize("kind", sorted(BEYOND))
def test_rules_beyond_the_schema_are_described(kind: str) -> None:
    make, model_name, field = BEYOND[kind]
    body = make(lab_request())
    assert _request_schema().is_valid(body)  # JSON Schema cannot tell
    err = _first_error(PlanRequestModel, body)
    assert err["type"] == kind and err["loc"][0] == "scene", err
    schema = json.loads((SCHEMA_DIR / "plan_request.schema.json").read_text())
    assert "not expressible in JSON Schema" in schema["$defs"][model_name]["properties"][field]["description"]


def test_event_rules_beyond_the_schema() -> None:
    schema = jsonschema.Draft202012Validator(EventsModel.model_json_schema())
    late = {"time_s": 3.0, "obstacle": "cart", "waypoints": [{"t": 2, "position": [1, 1, 1]}]}
    early_stop = {"time_s": 3.0, "obstacle": "cart", "velocity": [1, 0, 0], "until_s": 3.0}
    for event, kind in ((late, "waypoint_order"), (early_stop, "until_order")):
        assert schema.is_valid({"events": [event]})
        assert _first_error(EventsModel, {"events": [event]})["type"] == kind
    both = {**late, "waypoints": [{"t": 4, "position": [1, 1, 1]}], "velocity": [1, 0, 0]}
    neither = {"time_s": 3.0, "obstacle": "cart"}
    for event in (both, neither):
        assert not schema.is_valid({"events": [event]})
        with pytest.raises(ValidationError):
            EventsModel.model_validate({"events": [event]})


# --- magnitudes ------------------------------------------------------------------------------------------------
def _number_nodes(node: Any, path: str = "") -> Any:
    if isinstance(node, dict):
        if node.get("type") in ("number", "integer"):
            yield path, node
        for key, value in node.items():
            yield from _number_nodes(value, f"{path}/{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _number_nodes(value, f"{path}/{i}")


@pytest.mark.parametrize("filename", ["plan_request.schema.json", "scene.schema.json"])
def test_every_number_in_the_schema_is_bounded(filename: str) -> None:
    # A number without bounds lets a request reach the geometry with values that overflow (FCL crashed the
    # worker on a box of size 1e307); every one is bounded, by its own range or by MAX_MAGNITUDE.
    nodes = list(_number_nodes(json.loads((SCHEMA_DIR / filename).read_text())))
    assert len(nodes) > 20
    for path, node in nodes:
        low = node.get("minimum", node.get("exclusiveMinimum"))
        high = node.get("maximum", node.get("exclusiveMaximum"))
        assert low is not None and high is not None, path
        assert low >= -MAX_MAGNITUDE and high <= max(MAX_MAGNITUDE, 2**32 - 1), path  # the seed is an integer


@pytest.mark.parametrize(
    "path",
    ["scene.obstacles.3.size.0", "scene.obstacles.0.center_xy.1", "start.yaw", "goal.radius", "options.seed"],
)
def test_magnitudes_beyond_the_bound_are_refused(path: str) -> None:
    big = 2**32 if path == "options.seed" else 1e307  # 1e307: the box size that crashed the worker in FCL
    body = _set(lab_request(), path, big)
    assert not _request_schema().is_valid(body)
    err = _first_error(PlanRequestModel, body)
    assert err["type"] == "less_than_equal" and str(err["loc"][-1]) == path.split(".")[-1], err
    edge = _set(body, path, 2**32 - 1 if path == "options.seed" else MAX_MAGNITUDE)
    assert _request_schema().is_valid(edge)
    PlanRequestModel.model_validate(edge)


def test_field_paths_leave_out_the_union_tags() -> None:
    from kinopt.planning.format import field_path

    assert field_path(("scene", "obstacles", 6, "cylinder", "radius")) == "scene.obstacles.6.radius"
    assert (
        field_path(("scene", "moving_obstacles", 0, "sphere", "radius")) == "scene.moving_obstacles.0.radius"
    )
    assert field_path(("scene", "obstacles", 2, "box", "size", 2)) == "scene.obstacles.2.size.2"
    assert field_path(("goal", "speed_max")) == "goal.speed_max"
