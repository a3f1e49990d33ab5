"""The FastAPI app through TestClient: real planning in the worker pool, error envelope, codes and fields."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from typing import Any

import casadi
import numpy as np
import pytest
from fastapi.testclient import TestClient

from kinopt import __version__
from kinopt.planning.format import PlanResponseModel
from kinopt.service.app import create_app
from kinopt.service.settings import Settings
from tests.conftest import lab_request

SYNC_CAP_S = 20.0


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    # One app (and one spawned worker) for the whole module: starting workers is slow.
    # raise_server_exceptions=False: a server crash shows up as a 500 the tests can assert on.
    db = tmp_path_factory.mktemp("http") / "jobs.db"
    app = create_app(
        Settings(workers=1, max_sync_budget_s=SYNC_CAP_S, db_path=db, max_obstacles=8, max_ocp_intervals=100)
    )
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


@pytest.fixture(scope="module")
def lab_answer(client: TestClient) -> dict[str, Any]:
    r = client.post("/v1/plan", json=lab_request())
    assert r.status_code == 200, r.text
    return dict(r.json())


def _lab() -> dict[str, Any]:
    return copy.deepcopy(lab_request())


def _error(client: TestClient, body: dict[str, Any]) -> dict[str, Any]:
    r = client.post("/v1/plan", json=body)
    assert r.status_code == 422, r.text
    payload = r.json()
    assert set(payload["error"]) == {"code", "message", "field"}
    assert payload["error"]["message"]
    return dict(payload["error"])


# --- meta ---------------------------------------------------------------------------------------------------
def test_healthz(client: TestClient) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200
    assert r.json() == {"status": "ok"}


def test_version(client: TestClient) -> None:
    r = client.get("/v1/version")
    assert r.status_code == 200
    assert r.json() == {"kinopt": __version__, "casadi": casadi.__version__}


# --- planning -----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_plan_lab_is_optimal_and_verified(lab_answer: dict[str, Any]) -> None:
    PlanResponseModel.model_validate(lab_answer)  # the answer has the documented shape
    assert lab_answer["status"] == "optimal", lab_answer["reason"]
    assert lab_answer["reason"] == ""
    cert = lab_answer["certificate"]
    assert cert["passed"] is True, cert["reason"]
    assert cert["collision_free"] is True
    assert cert["min_clearance_m"] >= 0.0
    assert cert["max_bound_violation"] <= 1e-6
    assert cert["goal_error_m"] <= 1e-6
    assert 0.0 < cert["step_s"] <= 0.01
    assert cert["samples"] >= lab_answer["duration_s"] / cert["step_s"]

    duration, bound = lab_answer["duration_s"], lab_answer["lower_bound_s"]
    assert bound > 0.0
    assert duration >= bound
    assert lab_answer["gap"] >= 0.0
    assert lab_answer["gap"] == pytest.approx(duration / bound - 1.0, rel=1e-9)

    stages = lab_answer["stages"]
    assert stages["ocp"] is not None
    assert stages["ocp"]["success"] is True
    assert stages["ocp"]["verified"] is True
    assert stages["ocp"]["duration_s"] == pytest.approx(duration)
    # The guide's answer is within options.seed_skip_gap (2 %) of the bound: no seed search, and the answer
    # says why.
    assert lab_answer["gap"] <= 0.02
    assert lab_answer["seed"] is None and lab_answer["seed_certificate"] is None
    assert "within 2.0% of the lower bound" in stages["seed"]["skipped"]
    assert stages["seed"]["attempts"] == 0 and [t["stage"] for t in stages["timeline"]] == [
        "lower_bound",
        "ocp",
    ]


@pytest.mark.slow
def test_plan_lab_trajectory_shape(lab_answer: dict[str, Any]) -> None:
    req = lab_request()
    traj = lab_answer["trajectory"]
    times = np.asarray(traj["times"])
    states = np.asarray(traj["states"])
    controls = np.asarray(traj["controls"])
    n = times.shape[0]
    assert n >= 2
    assert times.shape == (n,)
    assert states.shape == (n, 6)
    assert controls.shape == (n, 3)
    assert traj["control_hold"] == "linear"
    assert traj["state_names"] == ["px", "py", "pz", "psi", "theta", "v"]
    assert traj["control_names"] == ["omega", "alpha", "a"]

    assert times[0] == 0.0
    assert times[-1] == pytest.approx(lab_answer["duration_s"], abs=1e-9)
    assert np.all(np.diff(times) > 0.0)

    s = req["start"]
    expected_start = [*s["position"], s["yaw"], s["pitch"], s["speed"]]
    np.testing.assert_allclose(states[0], expected_start, atol=1e-9)

    goal = req["goal"]
    assert np.linalg.norm(states[-1, :3] - np.asarray(goal["position"])) <= goal["radius"] + 1e-6
    # default bounds: speed <= 1 m/s, |pitch| <= pi/3
    assert np.all(np.abs(states[:, 5]) <= 1.0 + 1e-6)
    assert np.all(np.abs(states[:, 4]) <= math.pi / 3 + 1e-6)
    assert np.all(np.isfinite(controls))


# --- request validation (pydantic, in the event loop) -------------------------------------------------------
def test_invalid_json_body(client: TestClient) -> None:
    r = client.post("/v1/plan", content=b'{"scene": {not json', headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "validation_error"


def test_non_utf8_body(client: TestClient) -> None:
    body = b"\xff\xfe\x00\x81garbage"  # not decodable as any JSON encoding
    r = client.post("/v1/plan", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "validation_error"


def test_negative_obstacle_radius(client: TestClient) -> None:
    body = _lab()
    body["scene"]["obstacles"][0]["radius"] = -0.3  # pillar-a, a cylinder
    err = _error(client, body)
    assert err["code"] == "validation_error"
    # pydantic puts the union's tag into the location (scene.obstacles.0.cylinder.radius); the answer names the
    # request's own path
    assert err["field"] == "scene.obstacles.0.radius"


def test_negative_sphere_radius_names_its_index(client: TestClient) -> None:
    body = _lab()
    body["scene"]["obstacles"][5]["radius"] = -1.0  # the lamp, a sphere
    err = _error(client, body)
    assert err["code"] == "validation_error"
    assert err["field"].startswith("scene.obstacles.5")
    assert err["field"].endswith("radius")


def test_negative_speed_bound(client: TestClient) -> None:
    body = _lab()
    body["vehicle"] = {"bounds": {"speed_max": -1}}
    err = _error(client, body)
    assert err["code"] == "validation_error"
    assert err["field"] == "vehicle.bounds.speed_max"


def test_pitch_bound_at_or_above_half_pi(client: TestClient) -> None:
    body = _lab()
    body["vehicle"] = {"bounds": {"theta_max": 2.0}}
    err = _error(client, body)
    assert err["code"] == "validation_error"
    assert err["field"] == "vehicle.bounds.theta_max"


@pytest.mark.parametrize(
    "spheres, field",
    [
        ([{"offset": [0, 0, 0], "radius": 0}], "vehicle.body.0.radius"),
        ([{"offset": [0, 0, "up"], "radius": 0.2}], "vehicle.body.0.offset.2"),
        ([], "vehicle.body"),
    ],
)
def test_a_bad_body_sphere_is_named_under_vehicle_body(client: TestClient, spheres, field) -> None:
    # "body" is also FastAPI's prefix of every request-body error: only that prefix is dropped.
    body = _lab()
    body["vehicle"] = {"body": spheres}
    err = _error(client, body)
    assert err["code"] == "validation_error"
    assert err["field"] == field


def test_unknown_field_rejected(client: TestClient) -> None:
    body = _lab()
    body["colour"] = "red"
    err = _error(client, body)
    assert err["code"] == "validation_error"
    assert err["field"] == "colour"


def test_unknown_nested_field_rejected(client: TestClient) -> None:
    body = _lab()
    body["start"]["velocity"] = 1.0
    err = _error(client, body)
    assert err["field"] == "start.velocity"


def test_missing_goal(client: TestClient) -> None:
    body = _lab()
    del body["goal"]
    err = _error(client, body)
    assert err["code"] == "validation_error"
    assert err["field"] == "goal"


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "1e999"])
def test_non_finite_number_is_a_clean_422(client: TestClient, literal: str) -> None:
    # Python's json accepts NaN / Infinity / overflowing literals; the schema forbids them. The answer must
    # still be the JSON error envelope, not a 500 from echoing the non-finite input back.
    raw = (
        '{"scene": {"room": {"min": [0, 0, 0], "max": [10, 6, 3]}}, '
        f'"start": {{"position": [{literal}, 0.6, 1.0]}}, "goal": {{"position": [9.4, 5.4, 1.5]}}}}'
    )
    r = client.post("/v1/plan", content=raw.encode(), headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "validation_error"
    assert err["field"] == "start.position.0"


# --- problem validation (core, in the worker) ---------------------------------------------------------------
def test_start_in_collision(client: TestClient) -> None:
    body = _lab()
    body["start"]["position"] = [2.5, 2.0, 1.0]  # inside pillar-a
    err = _error(client, body)
    assert err["code"] == "start_in_collision"
    assert err["field"] == "start.position"


def test_start_touching_wall_is_in_collision(client: TestClient) -> None:
    body = _lab()
    body["start"]["position"] = [0.1, 3.0, 1.5]  # inside the room, but the 0.2 m body overlaps the wall
    err = _error(client, body)
    assert err["code"] == "start_in_collision"
    assert err["field"] == "start.position"


def test_goal_in_collision(client: TestClient) -> None:
    body = _lab()
    body["goal"]["position"] = [5.0, 1.5, 0.5]  # the workbench centre; ball of 0.3 m is deep inside
    err = _error(client, body)
    assert err["code"] == "goal_in_collision"
    assert err["field"] == "goal.position"


def test_start_out_of_bounds(client: TestClient) -> None:
    body = _lab()
    body["start"]["position"] = [-1.0, 3.0, 1.5]
    err = _error(client, body)
    assert err["code"] == "start_out_of_bounds"
    assert err["field"] == "start.position"


def test_goal_out_of_bounds(client: TestClient) -> None:
    body = _lab()
    body["goal"]["position"] = [5.0, 3.0, 3.5]  # above the ceiling
    err = _error(client, body)
    assert err["code"] == "goal_out_of_bounds"
    assert err["field"] == "goal.position"


@pytest.mark.parametrize(
    ("key", "value", "field"), [("pitch", 1.3, "start.pitch"), ("speed", 2.0, "start.speed")]
)
def test_start_violating_state_bounds_names_request_field(
    client: TestClient, key: str, value: float, field: str
) -> None:
    # The field must be a dotted path into the request, whose start has "pitch" and "speed".
    body = _lab()
    body["start"][key] = value
    err = _error(client, body)
    assert err["code"] == "start_violates_bounds"
    assert err["field"] == field


def test_budget_above_sync_cap(client: TestClient) -> None:
    body = _lab()
    body["options"]["budget_s"] = SYNC_CAP_S + 5.0
    err = _error(client, body)
    assert err["code"] == "budget_too_large"
    assert err["field"] == "options.budget_s"
    assert str(SYNC_CAP_S) in err["message"]


def test_budget_above_schema_limit(client: TestClient) -> None:
    body = _lab()
    body["options"]["budget_s"] = 601
    err = _error(client, body)
    assert err["code"] == "validation_error"
    assert err["field"] == "options.budget_s"


# --- OpenAPI ------------------------------------------------------------------------------------------------
def test_openapi_document(client: TestClient) -> None:
    r = client.get("/openapi.json")
    assert r.status_code == 200
    doc = r.json()
    op = doc["paths"]["/v1/plan"]["post"]
    assert op["operationId"] == "plan"
    content = op["requestBody"]["content"]["application/json"]
    assert content["schema"] == {"$ref": "#/components/schemas/PlanRequestModel"}
    assert content["examples"]["lab"]["value"] == lab_request()
    assert op["responses"]["422"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ErrorResponse"
    }
    assert doc["paths"]["/healthz"]["get"]["operationId"] == "healthz"
    assert doc["paths"]["/v1/version"]["get"]["operationId"] == "version"


# --- limits ---------------------------------------------------------------------------------------------------
def test_body_too_large_is_413(client: TestClient) -> None:
    big = b'{"scene": ' + b" " * (1_048_576 + 10) + b"}"
    r = client.post("/v1/plan", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert r.json()["error"] == {
        "code": "payload_too_large",
        "message": "request bodies are limited to 1048576 bytes",
        "field": "body",
    }


def test_streamed_body_too_large_is_413(client: TestClient) -> None:
    def chunks() -> Iterator[bytes]:  # no Content-Length: the limit counts what arrives
        for _ in range(20):
            yield b" " * 65536

    r = client.post("/v1/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert r.json()["error"]["code"] == "payload_too_large"


@pytest.mark.parametrize("path", ["/v1/plan", "/v1/jobs"])
def test_too_many_obstacles(client: TestClient, path: str) -> None:
    body = _lab()
    body["scene"]["obstacles"] = body["scene"]["obstacles"] + [
        {"type": "sphere", "center": [1.0 + 0.5 * i, 5.5, 2.5], "radius": 0.1} for i in range(3)
    ]  # 9 > 8
    r = client.post(path, json=body)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert (err["code"], err["field"]) == ("too_many_obstacles", "scene.obstacles")
    assert "at most 8" in err["message"]


def test_ocp_resolution_cap(client: TestClient) -> None:
    body = _lab()
    body["options"]["ocp_intervals"] = 150
    r = client.post("/v1/jobs", json=body)
    assert r.status_code == 422
    err = r.json()["error"]
    assert (err["code"], err["field"]) == ("ocp_resolution_too_large", "options.ocp_intervals")


def test_job_budget_cap_is_separate_from_sync_cap(client: TestClient) -> None:
    body = _lab()
    body["options"]["budget_s"] = SYNC_CAP_S + 5.0  # too long to wait for, fine as a job (cap 600 s)
    r = client.post("/v1/jobs", json=body)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert client.post(f"/v1/jobs/{job_id}/cancel").json()["state"] == "cancelled"


def test_cors_is_off_by_default(client: TestClient) -> None:
    r = client.get("/healthz", headers={"Origin": "https://example.org"})
    assert "access-control-allow-origin" not in r.headers
    r = client.options(
        "/v1/plan", headers={"Origin": "https://example.org", "Access-Control-Request-Method": "POST"}
    )
    assert "access-control-allow-origin" not in r.headers


def test_openapi_operation_ids(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    ops = {op["operationId"] for path in doc["paths"].values() for op in path.values()}
    assert ops >= {
        "healthz",
        "readyz",
        "version",
        "metrics",
        "plan",
        "submit_job",
        "list_jobs",
        "get_job",
        "cancel_job",
        "cancel_job_v2",
        "job_events",
        "view_job",
    }
    submit = doc["paths"]["/v1/jobs"]["post"]
    assert set(submit["responses"]) >= {"202", "401", "413", "422", "429"}
    # A strike with a measured state is re-solved through the plans' queue: it may be refused like a plan.
    strike = doc["paths"]["/v1/plans/{plan_id}/strike"]["post"]
    assert strike["operationId"] == "strike"
    assert set(strike["responses"]) >= {"200", "401", "404", "409", "429", "503", "504"}
    assert doc["paths"]["/v1/plans/{plan_id}/replan"]["post"]["operationId"] == "replan"


def test_job_that_cannot_be_planned_is_refused_at_submission(client: TestClient) -> None:
    before = len(client.get("/v1/jobs", params={"limit": 100}).json()["items"])
    body = _lab()
    body["start"]["position"] = [2.5, 2.0, 1.0]  # inside pillar-a
    r = client.post("/v1/jobs", json=body)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert (err["code"], err["field"]) == ("start_in_collision", "start.position")
    assert len(client.get("/v1/jobs", params={"limit": 100}).json()["items"]) == before  # nothing stored
