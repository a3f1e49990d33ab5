"""The planning worker's tasks in-process: plan, replan, and the idle-time replan warm-up."""

from __future__ import annotations

import pytest

from kinopt.ocp.min_time import clear_cache
from kinopt.service.tasks import PlanTask, ReplanTask
from kinopt.service.worker import after_task, run_task
from tests.conftest import walker_request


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
