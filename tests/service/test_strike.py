"""Strike answers from a stored contingency plan (the HTTP route is tested in test_strike_http)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kinopt.planning.format import PlanRequestModel, response_model, to_problem
from kinopt.planning.pipeline import plan
from kinopt.service.models import StrikeRequest
from kinopt.service.strike import NoContingency, resolve_answer, stored_answer
from kinopt.service.tasks import StrikeTask
from kinopt.service.worker import run_task

ROPE = Path(__file__).resolve().parents[2] / "examples" / "rope_lab.json"


@pytest.fixture(scope="module")
def rope_plan() -> tuple[dict, dict]:
    raw = json.loads(ROPE.read_text())
    raw["options"].update({"budget_s": 60.0})
    req = PlanRequestModel.model_validate(raw)
    problem, options = to_problem(req)
    result = response_model(plan(problem, options)).model_dump(mode="json")
    assert result["status"] == "optimal" and result["contingency"]["verified"]
    return req.model_dump(mode="json"), result


@pytest.mark.slow
def test_stored_branch_matches_the_sign(rope_plan):
    _, result = rope_plan
    for sign in (1, -1):
        ans = stored_answer("p1", result, sign)
        branch = next(b for b in result["contingency"]["branches"] if b["sign"] == sign)
        assert ans.source == "stored" and ans.sign == sign and ans.certificate.passed
        assert ans.status == "optimal" and ans.reason == ""
        assert ans.trajectory.states == branch["trajectory"]["states"]


@pytest.mark.slow
def test_a_measured_state_is_resolved_and_verified(rope_plan):
    request, result = rope_plan
    xc = result["contingency"]["crossing_state"]
    strike = {
        "sign": 1,
        "state": {
            "position": [xc[0] + 0.15, xc[1] - 0.1, xc[2]],
            "yaw": xc[3],
            "pitch": xc[4],
            "speed": min(xc[5], 0.5),
        },
        "time_s": result["contingency"]["crossing_time_s"],
    }
    ans = resolve_answer("p1", request, result, strike)
    assert ans["source"] == "resolved" and ans["certificate"]["passed"], ans["certificate"]["reason"]
    assert ans["status"] == "optimal" and ans["solver_status"] == "Solve_Succeeded"
    np.testing.assert_allclose(ans["trajectory"]["states"][0][:3], strike["state"]["position"])
    assert ans["trajectory"]["sign"] == 1


def test_plans_without_branches_are_refused():
    with pytest.raises(NoContingency):
        stored_answer("p2", {"status": "optimal", "contingency": None}, 1)
    with pytest.raises(ValueError):
        StrikeRequest.model_validate({"sign": 0})


class Never:
    def is_set(self) -> bool:
        return False


@pytest.mark.slow
def test_strike_task_through_the_worker(rope_plan):
    request, result = rope_plan
    xc = result["contingency"]["crossing_state"]
    state = {"position": [xc[0] - 0.1, xc[1] + 0.1, xc[2]], "yaw": xc[3], "pitch": xc[4], "speed": 0.4}
    task = StrikeTask("p3", request, result, {"sign": -1, "state": state})
    outcome = run_task(task, Never(), None)
    assert (outcome.http_status, outcome.error) == (200, None), outcome.error
    ans = outcome.response
    assert ans is not None and (ans["plan_id"], ans["sign"], ans["source"]) == ("p3", -1, "resolved")
    assert ans["certificate"]["passed"], ans["certificate"]["reason"]
    np.testing.assert_allclose(ans["trajectory"]["states"][0][:3], state["position"])
    # A measured state outside the room is bad input: a 422 naming the field, not a dead worker.
    off = {**state, "position": [-5.0, xc[1], xc[2]]}
    refused = run_task(StrikeTask("p3", request, result, {"sign": -1, "state": off}), Never(), None)
    assert refused.response is None and refused.http_status == 422, refused.error
    assert refused.error is not None
    assert (refused.error.code, refused.error.field) == ("start_out_of_bounds", "state.position")


@pytest.mark.slow
def test_a_strike_at_full_speed_is_resolved_with_braking_and_its_status_follows_the_certificate(rope_plan):
    """Struck at 1 m/s (the intact bound, above kappa v_max = 0.6): the answer brakes for 0.8 s and verifies."""
    request, result = rope_plan
    xc = result["contingency"]["crossing_state"]
    state = {"position": list(xc[:3]), "yaw": xc[3], "pitch": xc[4], "speed": 1.0}
    ans = resolve_answer("p4", request, result, {"sign": 1, "state": state})
    assert ans["status"] == "optimal" and ans["certificate"]["passed"], ans["reason"]
    assert ans["brake_s"] == pytest.approx(0.8)
    assert ans["trajectory"]["states"][0][5] == 1.0


@pytest.mark.slow
def test_a_strike_with_no_verified_recovery_answers_no_solution_or_escape(rope_plan):
    """Flying back at the plane at full speed from 5 cm past it: every motion crosses it again, so the answer
    is an escape (with the reason) or nothing, never a solver success."""
    request, result = rope_plan
    xc = result["contingency"]["crossing_state"]
    plane = result["contingency"]
    assert plane["verified"]
    # The rope lab's plane: the start's side is where the plan came from; head back that way.
    start = request["start"]["position"]
    back = np.arctan2(start[1] - xc[1], start[0] - xc[0])
    ahead = np.array(xc[:2]) - 0.05 * np.array([np.cos(back), np.sin(back)])
    state = {"position": [*ahead.tolist(), xc[2]], "yaw": float(back), "pitch": 0.0, "speed": 1.0}
    ans = resolve_answer("p5", request, result, {"sign": -1, "state": state})
    assert ans["status"] in ("escape", "no_solution"), ans
    assert ans["status"] != "optimal" and ans["reason"]
    if ans["status"] == "escape":
        assert ans["certificate"]["passed"] and ans["trajectory"] is not None
    else:
        assert ans["trajectory"] is None


@pytest.mark.slow
def test_a_replan_of_the_stored_contingency_plan_keeps_its_branches(rope_plan):
    """Through the worker's replan task: the stored branches are the warm start, the answer carries new ones."""
    from kinopt.service.replanning import current_plan, run_replan
    from kinopt.service.tasks import ReplanTask

    request, result = rope_plan
    cur = current_plan(request, result)
    assert sorted(s for s, _ in cur.branches) == [-1, 1]
    times = result["trajectory"]["times"]
    states = result["trajectory"]["states"]
    k = next(i for i, t in enumerate(times) if t >= 1.0)
    x = states[k]
    state = {"position": x[:3], "yaw": x[3], "pitch": x[4], "speed": x[5]}
    body = {"time_s": times[k], "state": state, "deadline_s": 20.0}
    out = run_replan(ReplanTask(request, result, body))
    plan_answer = out["replan"]["plan"]
    assert plan_answer["status"] == "optimal", plan_answer["reason"]
    cont = plan_answer["contingency"]
    assert cont is not None and cont["verified"] and len(cont["branches"]) == 3
