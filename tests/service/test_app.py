"""``create_app`` as a factory: several apps in one process, each answering with its own settings, metrics and
executor (through the typed dependencies); ``kinopt serve`` builds its Settings from the flags and hands uvicorn
a factory; ``Settings(replan_warm_up=False)`` reaches the worker processes."""

from __future__ import annotations

import copy
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from kinopt.planning.format import MAX_OBSTACLES
from kinopt.service.app import create_app
from kinopt.service.settings import Settings
from kinopt.service.store import SqliteJobStore
from kinopt.service.tasks import PlanTask, Task, TaskOutcome
from tests.conftest import lab_request, walker_request

CANNED = {"canned": True}  # what the fake executor answers: returned as is by POST /v1/plan


class AnsweringExecutor:
    """An :class:`~kinopt.service.executor.Executor` without processes: records each task and answers it
    with ``CANNED`` from another thread (as the real one answers from its I/O thread)."""

    workers = 1

    def __init__(self) -> None:
        self.tasks: list[Task] = []
        self.sink: Any = None

    def start(self, sink: Any) -> None:
        self.sink = sink
        sink.on_capacity()

    def idle(self) -> int:
        return 1

    def busy(self) -> int:
        return 0

    def submit(self, task_id: str, task: Task, hard_deadline_s: float, events: bool = True) -> bool:
        self.tasks.append(task)
        outcome = TaskOutcome(dict(CANNED), None, 200, 0.01)
        threading.Thread(target=self.sink.on_done, args=(task_id, outcome)).start()
        return True

    def cancel(self, task_id: str) -> bool:
        return False

    def shutdown(self, timeout_s: float = 10.0) -> None:
        pass


def _app(tmp_path: Path, name: str, **settings: Any) -> tuple[Any, AnsweringExecutor]:
    executor = AnsweringExecutor()
    s = Settings(db_path=tmp_path / f"{name}.db", workers=1, **settings)
    return create_app(s, SqliteJobStore(tmp_path / f"{name}.db"), executor), executor


def _plan(budget_s: float) -> dict[str, Any]:
    body = copy.deepcopy(lab_request())
    body["options"]["budget_s"] = budget_s
    return body


def test_two_apps_in_one_process_answer_with_their_own_settings(tmp_path: Path) -> None:
    strict, strict_exec = _app(tmp_path, "strict", max_sync_budget_s=5.0, max_obstacles=3)
    lenient, lenient_exec = _app(tmp_path, "lenient", max_sync_budget_s=9.0)
    assert strict is not lenient
    with TestClient(strict) as a, TestClient(lenient) as b:
        # The same request: over the strict app's caps, within the lenient one's.
        r = a.post("/v1/plan", json=_plan(7.0))
        assert r.status_code == 422
        assert r.json()["error"] == {
            "code": "budget_too_large",
            "message": "synchronous plans are capped at 5.0 s",
            "field": "options.budget_s",
        }
        r = a.post("/v1/plan", json=_plan(4.0))  # 6 obstacles in the lab
        assert r.status_code == 422 and r.json()["error"]["message"] == (
            "6 obstacles; this server plans with at most 3"
        )
        r = b.post("/v1/plan", json=_plan(7.0))
        assert r.status_code == 200 and r.json() == CANNED
        # Each app hands its tasks to its own executor, typed.
        assert strict_exec.tasks == []
        assert len(lenient_exec.tasks) == 1 and isinstance(lenient_exec.tasks[0], PlanTask)
        assert lenient_exec.tasks[0].request["options"]["budget_s"] == 7.0
        # ... and counts its requests in its own registry.
        count = 'kinopt_http_requests_total{method="POST",route="/v1/plan",status="%s"}'
        a_metrics, b_metrics = a.get("/metrics").text, b.get("/metrics").text
        assert count % "422" + " 2.0" in a_metrics and count % "200" not in a_metrics
        assert count % "200" + " 1.0" in b_metrics and count % "422" not in b_metrics


def test_an_app_is_built_only_when_asked(tmp_path: Path) -> None:
    import kinopt.service.app as module

    assert not hasattr(module, "app")  # nothing built (no Settings read, no database opened) at import
    one, _ = _app(tmp_path, "one")
    two, _ = _app(tmp_path, "two")
    assert one.state.settings.db_path != two.state.settings.db_path
    assert one.state.metrics is not two.state.metrics


def test_settings_cap_obstacles_at_the_format_limit(tmp_path: Path) -> None:
    assert Settings(db_path=tmp_path / "x.db").max_obstacles == 200
    assert Settings(db_path=tmp_path / "x.db", max_obstacles=MAX_OBSTACLES).max_obstacles == MAX_OBSTACLES
    with pytest.raises(ValidationError) as exc:
        Settings(db_path=tmp_path / "x.db", max_obstacles=MAX_OBSTACLES + 1)
    assert exc.value.errors()[0]["loc"] == ("max_obstacles",)


def test_serve_builds_settings_from_its_flags_and_hands_uvicorn_a_factory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import uvicorn

    import kinopt.service.logs
    from kinopt.service.cli import main

    calls: list[tuple[Any, dict[str, Any]]] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: calls.append((app, kw)))
    # The test process keeps its own logging set-up.
    monkeypatch.setattr(kinopt.service.logs, "configure_logging", lambda *a: None)
    monkeypatch.setenv("KINOPT_DB_PATH", str(tmp_path / "jobs.db"))
    monkeypatch.delenv("KINOPT_WORKERS", raising=False)
    assert main(["serve", "--port", "8123", "--workers", "3"]) == 0
    ((factory, kw),) = calls
    assert kw["factory"] is True and kw["port"] == 8123
    assert "KINOPT_WORKERS" not in os.environ  # the flag went into Settings, not the environment
    app = factory()
    assert app.state.settings.workers == 3
    assert app.state.settings.db_path == tmp_path / "jobs.db"


def _wait_job(client: TestClient, job_id: str, timeout_s: float = 180.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return dict(job)
        assert time.monotonic() < deadline, f"job {job_id} still {job['state']}"
        time.sleep(0.05)


@pytest.mark.slow
def test_replan_warm_up_off_reaches_the_workers(tmp_path: Path) -> None:
    # With the warm-up on, the worker builds the replans' NLP while idle after a plan among moving obstacles
    # (test_worker: the first replan then finds it cached). Off in the Settings given to create_app, the
    # worker process must not: the first replan builds its NLP itself. The replan waits in the worker's pipe
    # while any idle-time work runs, so this does not depend on timing.
    settings = Settings(workers=1, db_path=tmp_path / "jobs.db", replan_warm_up=False)
    with TestClient(create_app(settings)) as client:
        r = client.post("/v1/jobs", json=walker_request())
        assert r.status_code == 202, r.text
        job = _wait_job(client, r.json()["id"])
        assert job["state"] == "succeeded" and job["result"]["status"] == "optimal"
        traj = job["result"]["trajectory"]
        body = {"time_s": 1.0, "state": {"position": traj["states"][0][:3]}, "deadline_s": 20.0}
        r = client.post(f"/v1/plans/{job['id']}/replan", json=body)
        assert r.status_code == 200, r.text
        ocp = r.json()["plan"]["stages"]["ocp"]
        assert ocp["cached"] is False and ocp["build_time_s"] > 0.0
