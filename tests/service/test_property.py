"""Property-based requests from the committed JSON Schema (hypothesis-jsonschema), valid ones and mutated ones,
posted to the app through FastAPI's TestClient with one real planning worker: never a 5xx; every 4xx carries
``error.code``, every 422 the field to blame; a request the schema calls valid is planned, or refused for a
documented reason (a rule the schema cannot express, a planner check or a server limit, each with its code),
never for a reason the schema hides; a request the schema calls invalid is refused (422 naming the field).

Bounded: a fixed example budget per test (``derandomize``: the same examples every run), generated budgets at
most ``BUDGET_S`` (a schema override for the test only), so each generated plan costs at most about that.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Iterator
from typing import Any

import httpx
import jsonschema
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st
from hypothesis_jsonschema import from_schema

from kinopt.planning.format import PlanResponseModel
from kinopt.service.app import create_app
from kinopt.service.models import ReplanRequestModel, StrikeRequest
from kinopt.service.settings import Settings
from tests.conftest import ROOT, lab_request
from tests.service.conformance import refusal_gap

pytestmark = pytest.mark.slow

SCHEMA: dict[str, Any] = json.loads(
    (ROOT / "service" / "jsonschema" / "plan_request.schema.json").read_text()
)
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)
BUDGET_S = 0.2  # generated plans' budget at most: the test's cost, not a property of the format

EXAMPLES = settings(
    deadline=None,
    derandomize=True,
    database=None,
    # Generating from a schema this size is slow, and the requests are large by design.
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)


def check_answer(response: httpx.Response, schema_valid: bool) -> None:
    """The properties every answer has (``schema_valid``: what the committed schema says of the request)."""
    status = response.status_code
    assert status < 500, response.text
    body = response.json()
    if status >= 400:
        error = body["error"]
        assert error["code"] and error["message"], body
    if status == 422:
        assert body["error"]["field"], body  # the field to blame
    if not schema_valid:
        assert status == 422 and body["error"]["code"] == "validation_error", body
    elif status == 422:
        gap = refusal_gap(body)
        assert gap is None, gap
    elif status == 200 and "status" in body:
        PlanResponseModel.model_validate(body)


# --- strategies ------------------------------------------------------------------------------------------------
def _draft7(node: Any) -> Any:
    """hypothesis-jsonschema reads tuples as draft 7 does (``items`` as a list), not as ``prefixItems``."""
    if isinstance(node, dict):
        out = {k: _draft7(v) for k, v in node.items() if k != "$schema"}
        if "prefixItems" in out:
            out["items"] = out.pop("prefixItems")
        return out
    if isinstance(node, list):
        return [_draft7(v) for v in node]
    return node


def _cheap(schema: dict[str, Any]) -> dict[str, Any]:
    """The request schema narrowed for generation: a budget of at most BUDGET_S, always given (the default, 10 s,
    would be refused by the test server's cap every time), and short lists (quicker to generate, the same
    kinds of values). Narrower than the committed schema, so every request it gives is valid by that one."""
    out = copy.deepcopy(schema)
    defs = out["$defs"]
    defs["OptionsModel"]["properties"]["budget_s"]["maximum"] = BUDGET_S
    defs["OptionsModel"]["required"] = ["budget_s"]
    out["required"] = [*out["required"], "options"]
    scene = defs["SceneModel"]["properties"]
    scene["obstacles"]["maxItems"] = 4
    scene["moving_obstacles"]["maxItems"] = 2
    for name in ("MovingSphereModel", "MovingBoxModel"):
        defs[name]["properties"]["waypoints"]["anyOf"][0]["maxItems"] = 4
    defs["VehicleModel"]["properties"]["body"]["maxItems"] = 3
    return dict(_draft7(out))


CHEAP = _cheap(SCHEMA)


def _part(node: dict[str, Any]) -> dict[str, Any]:
    """A part of the narrowed schema, with the definitions it refers to."""
    return {**node, "$defs": CHEAP["$defs"]}


def _model(name: str) -> dict[str, Any]:
    return _part(CHEAP["$defs"][name])


# Built once: hypothesis-jsonschema canonicalises a schema when its strategy is built, which costs far more than
# drawing from it.
requests = from_schema(CHEAP)
_LISTS = CHEAP["$defs"]["SceneModel"]["properties"]
_OBSTACLES = st.lists(from_schema(_part(_LISTS["obstacles"]["items"])), max_size=3)
_MOVING = st.lists(from_schema(_part(_LISTS["moving_obstacles"]["items"])), max_size=2)
_VEHICLES = from_schema(_model("VehicleModel"))
_GOALS = from_schema(_model("GoalModel"))
_OPTIONS = from_schema(_model("OptionsModel"))
_OBJECTIVES = st.sampled_from(SCHEMA["$defs"]["Objective"]["enum"])


@st.composite
def plannable(draw: st.DrawFn) -> dict[str, Any]:
    """The lab's room, start and goal position (so that most requests reach the planner) with everything else
    generated: obstacles, moving obstacles, vehicle, goal attitude and speed, objective and options."""
    body = lab_request()
    body["scene"]["obstacles"] = draw(_OBSTACLES)
    body["scene"]["moving_obstacles"] = draw(_MOVING)
    body["vehicle"] = draw(_VEHICLES)
    body["goal"] = {**draw(_GOALS), "position": body["goal"]["position"]}
    body["objective"] = draw(_OBJECTIVES)
    body["options"] = draw(_OPTIONS)
    return body


DELETE, EXTRA = object(), object()
MUTATIONS = st.sampled_from(["1.5", True, False, None, "x" * 65, {}, [], -1e300, 1e300, 0, "", DELETE, EXTRA])


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    if isinstance(node, dict):
        for key, value in node.items():
            yield (*prefix, key)
            yield from _paths(value, (*prefix, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield (*prefix, i)
            yield from _paths(value, (*prefix, i))


@st.composite
def mutated(draw: st.DrawFn, base: st.SearchStrategy[dict[str, Any]]) -> dict[str, Any]:
    """A valid request with one value replaced by another kind (a string, a boolean, null, a long string, an
    object, a list, a huge number...), deleted, or given an unknown sibling field."""
    body = copy.deepcopy(draw(base))
    *parents, last = draw(st.sampled_from(sorted(_paths(body), key=repr)))
    node: Any = body
    for key in parents:
        node = node[key]
    change = draw(MUTATIONS)
    if change is DELETE:
        del node[last]
    elif change is EXTRA:
        target = node[last] if isinstance(node[last], dict) else node if isinstance(node, dict) else None
        if target is None:
            node[last] = {"unexpected": 1}
        else:
            target["unexpected"] = 1
    else:
        node[last] = change
    return body


# --- the app ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    # One app and one real planning worker for the module; the server's cap is the generated budgets' bound.
    # No replan warm-up: it builds a replan NLP after every plan among moving obstacles, unbounded by the plan's
    # budget, which is the test's time and none of its properties.
    db = tmp_path_factory.mktemp("property") / "jobs.db"
    app = create_app(Settings(workers=1, max_sync_budget_s=BUDGET_S, db_path=db, replan_warm_up=False))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def _post_plan(client: TestClient, body: dict[str, Any]) -> None:
    note(json.dumps(body))  # the request, printed when a property fails
    check_answer(client.post("/v1/plan", json=body), VALIDATOR.is_valid(body))


def test_generated_requests(client: TestClient) -> None:
    @settings(EXAMPLES, max_examples=40)
    @given(body=requests)
    def run(body: dict[str, Any]) -> None:
        assert VALIDATOR.is_valid(body)  # the narrowed schema gives only valid requests
        _post_plan(client, body)

    run()


def test_generated_plannable_requests(client: TestClient) -> None:
    @settings(EXAMPLES, max_examples=60)
    @given(body=plannable())
    def run(body: dict[str, Any]) -> None:
        assert VALIDATOR.is_valid(body)
        _post_plan(client, body)

    run()


def test_mutated_requests(client: TestClient) -> None:
    @settings(EXAMPLES, max_examples=80)
    @given(body=mutated(st.one_of(requests, plannable())))
    def run(body: dict[str, Any]) -> None:
        _post_plan(client, body)

    run()


@pytest.mark.parametrize(
    ("model", "route"),
    [(ReplanRequestModel, "replan"), (StrikeRequest, "strike")],
)
def test_replan_and_strike_bodies(client: TestClient, model: Any, route: str) -> None:
    # No such plan: a valid body reaches the route (404), an invalid one is refused first (422 naming the field).
    schema = model.model_json_schema()
    validator = jsonschema.Draft202012Validator(schema)
    bodies = from_schema(_draft7(schema))

    @settings(EXAMPLES, max_examples=30)
    @given(body=st.one_of(bodies, mutated(bodies)))
    def run(body: dict[str, Any]) -> None:
        note(json.dumps(body))
        response = client.post(f"/v1/plans/no-such-plan/{route}", json=body)
        valid = validator.is_valid(body)
        check_answer(response, valid)
        if valid:
            assert response.status_code in (404, 422), response.text

    run()


# --- the check itself ------------------------------------------------------------------------------------------
def _answer(code: str, *types: str) -> dict[str, Any]:
    return {
        "error": {"code": code, "message": "m", "field": "scene.room"},
        "detail": [{"loc": ["body", "scene"], "msg": "m", "type": t} for t in types] or None,
    }


@pytest.mark.parametrize(
    ("body", "gap"),
    [
        (_answer("validation_error", "room_order"), False),
        (_answer("validation_error", "room_order", "waypoint_order"), False),
        (_answer("start_out_of_bounds"), False),  # the planner's check, with its own code
        (_answer("budget_too_large"), False),  # a server limit, with its own code
        (_answer("validation_error", "value_error"), True),  # a model validator the schema does not know
        (_answer("validation_error", "room_order", "missing"), True),
        (_answer("validation_error"), True),  # raised after the schema (no pydantic detail)
        (_answer("invalid_scene"), True),  # a core constructor refusing what the format let through
        (_answer("invalid_bounds"), True),
    ],
)
def test_refusal_gap(body: dict[str, Any], gap: bool) -> None:
    assert (refusal_gap(body) is not None) is gap
