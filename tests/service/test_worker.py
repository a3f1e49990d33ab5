"""The planning worker's typed tasks in-process through ``run_task``: plan, replan (strike: test_strike), and the
idle-time replan warm-up with its setting."""

from __future__ import annotations

import pickle

import pytest

from kinopt.core.errors import ErrorDetail
from kinopt.ocp.min_time import clear_cache
from kinopt.service.tasks import PlanTask, ReplanTask, StrikeTask, TaskOutcome
from kinopt.service.worker import after_task, run_task
from tests.conftest import lab_request, walker_request


class Never:
    def is_set(self) -> bool:
        return False


def _replan_task(request: dict, response: dict) -> ReplanTask:
    traj = response["trajectory"]
    replan = {
        "time_s": 1.0,
        "state": {"position": traj["states"][0][:3]},  # a measured state off the plan is allowed
        "deadline_s": 20.0,
    }
    return ReplanTask(request, response, replan)


@pytest.mark.slow
def test_warm_up_after_a_moving_plan_makes_the_first_replan_cached() -> None:
    request = PlanTask(walker_request())
    # Without the warm-up the first replan builds its NLP (its shape differs from the plan's).
    clear_cache()
    outcome = run_task(request, Never(), None)
    assert outcome.http_status == 200 and outcome.response is not None
    assert outcome.response["status"] == "optimal"
    cold = run_task(_replan_task(request.request, outcome.response), Never(), None)
    assert cold.response is not None and cold.response["replan"]["plan"]["stages"]["ocp"]["cached"] is False
    # With it, the first replan finds the NLP built.
    clear_cache()
    outcome = run_task(request, Never(), None)
    assert outcome.response is not None
    took = after_task(request, outcome)
    assert took is not None and took > 0.0
    task = _replan_task(request.request, outcome.response)
    answer = run_task(task, Never(), None)
    assert answer.http_status == 200 and answer.response is not None, answer.error
    plan = answer.response["replan"]["plan"]
    assert plan["status"] in ("optimal", "seed_only")
    ocp = plan["stages"]["ocp"]
    assert ocp["cached"] is True and ocp["build_time_s"] == 0.0  # built by the warm-up, not by this replan
    # Nothing to warm up after a replan.
    assert after_task(task, answer) is None


def test_replan_task_errors_are_422_naming_the_field() -> None:
    request = walker_request()
    outcome = run_task(PlanTask(request), Never(), None)
    assert outcome.response is not None
    task = ReplanTask(request, outcome.response, {"time_s": 999.0, "state": {"position": [1, 3, 1.5]}})
    answer = run_task(task, Never(), None)
    assert answer.http_status == 422 and answer.error is not None and answer.error.field == "time_s"


class Always:
    def is_set(self) -> bool:
        return True


@pytest.mark.slow
def test_plan_task_answers_or_names_the_field() -> None:
    outcome = run_task(PlanTask(lab_request()), Never(), None)
    assert (outcome.http_status, outcome.error) == (200, None) and outcome.response is not None
    assert outcome.response["status"] == "optimal"
    assert outcome.response["duration_s"] >= outcome.response["lower_bound_s"] > 0.0
    bad = lab_request()
    bad["start"]["position"] = [2.5, 2.0, 1.0]  # inside pillar-a
    refused = run_task(PlanTask(bad), Never(), None)
    assert refused.http_status == 422 and refused.response is None
    assert refused.error == ErrorDetail("start_in_collision", refused.error.message, "start.position")
    cancelled = run_task(PlanTask(lab_request()), Always(), None)
    assert (cancelled.http_status, cancelled.cancelled) == (499, True)
    assert cancelled.error is not None and cancelled.error.code == "cancelled"


def test_tasks_and_outcomes_pickle_across_the_pipes() -> None:
    tasks = [
        PlanTask(lab_request()),
        ReplanTask(lab_request(), {"status": "optimal"}, {"time_s": 1.0}),
        StrikeTask("p1", lab_request(), {"status": "optimal"}, {"sign": 1}),
    ]
    for task in tasks:
        assert pickle.loads(pickle.dumps(task)) == task
    outcome = TaskOutcome(None, ErrorDetail("timeout", "stopped"), 504, 1.5, cancelled=True)
    assert pickle.loads(pickle.dumps(outcome)) == outcome


def test_warm_up_follows_the_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    import kinopt.service.worker as worker

    built: list[object] = []
    monkeypatch.setattr(worker, "current_plan", lambda request, response: "the plan")
    monkeypatch.setattr(worker, "warm_up_replans", lambda plan, options: built.append(plan) or 0.25)
    task = PlanTask(walker_request())  # moving obstacles: there are replans to warm up for
    outcome = TaskOutcome({"status": "optimal", "trajectory": {"times": [0.0]}}, None, 200, 1.0)
    assert after_task(task, outcome, replan_warm_up=False) is None
    assert built == []  # nothing built with the setting off
    assert after_task(task, outcome, replan_warm_up=True) == 0.25
    assert built == ["the plan"]
    static = PlanTask(lab_request())
    assert after_task(static, outcome, replan_warm_up=True) is None and len(built) == 1


def test_an_internal_error_is_answered_by_reference_and_logged_in_full(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import logging

    import kinopt.service.worker as worker

    def explode(*args: object, **kwargs: object) -> None:
        raise MemoryError("Unable to allocate 380. GiB for an array with shape (1000000, 51000)")

    monkeypatch.setattr(worker, "plan", explode)
    with caplog.at_level(logging.ERROR, logger="kinopt.service.worker"):
        outcome = run_task(PlanTask(lab_request()), Never(), None)
    assert outcome.http_status == 500 and outcome.error is not None and outcome.error.code == "internal_error"
    assert "GiB" not in outcome.error.message and "MemoryError" not in outcome.error.message
    (record,) = [r for r in caplog.records if r.name == "kinopt.service.worker"]
    ref = record.error_ref  # type: ignore[attr-defined]
    assert f"reference {ref}" in outcome.error.message and ref in record.getMessage()
    assert record.exc_info is not None and "380. GiB" in str(record.exc_info[1])
