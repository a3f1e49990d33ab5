"""Committed JSON Schema files, the request round trip to core types, and schema defaults against core."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from kinopt.core.geometry.scene import Box, Cylinder, Sphere
from kinopt.core.problem import Objective, PlanningProblem
from kinopt.core.vehicle import Body, Bounds, BrokenMotor
from kinopt.planning.format import (
    BoundsModel,
    BrokenMotorModel,
    PlanRequestModel,
    SceneModel,
    VehicleModel,
    to_problem,
    to_vehicle,
)
from kinopt.planning.options import PlannerKind
from tests.conftest import lab_request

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
    ("moving", "message"),
    [
        ({"type": "sphere", "waypoints": [{"t": 0, "position": [1, 1, 1]}]}, "needs radius"),
        ({"type": "box", "radius": 0.3, "waypoints": [{"t": 0, "position": [1, 1, 1]}]}, "needs size"),
        ({"type": "sphere", "radius": 0.3}, "exactly one of waypoints or motion"),
        (
            {
                "type": "sphere",
                "radius": 0.3,
                "waypoints": [{"t": 1, "position": [1, 1, 1]}, {"t": 1, "position": [2, 1, 1]}],
            },
            "strictly increasing",
        ),
    ],
)
def test_bad_moving_obstacles_name_the_field(moving: dict, message: str) -> None:
    with pytest.raises(ValidationError) as err:
        PlanRequestModel.model_validate(_with_moving(moving))
    e = err.value.errors()[0]
    assert e["loc"][:3] == ("scene", "moving_obstacles", 0) and message in e["msg"]


def test_contingency_with_moving_obstacles_converts() -> None:
    req = _with_moving(
        {"type": "sphere", "radius": 0.3, "motion": {"position": [9, 1, 1.5], "velocity": [0, 0, 0]}}
    )
    req["scene"]["rope_plane"] = {"a": [5, 0], "b": [5, 6]}
    req["options"]["contingency"] = "nominal"
    problem, options = to_problem(PlanRequestModel.model_validate(req))
    assert problem.scene.moving and problem.scene.rope_plane is not None
    assert options.contingency.mode == "nominal"
