"""``create_app`` as a factory: several apps in one process, each answering with its own settings, metrics and
executor (through the typed dependencies); ``kinopt serve`` builds its Settings from the flags and hands uvicorn
a factory; ``Settings(replan_warm_up=False)`` reaches the worker processes. With executors that spawn nothing:
deleting and cancelling jobs, retention, a locked store (503, results retried), readiness, the generic 500,
the Allow, nosniff and CSP headers, the offline docs, event-stream cursors, strike re-solves in the queue."""

from __future__ import annotations

import asyncio
import copy
import json
import logging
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
from kinopt.service.job import JobState
from kinopt.service.settings import Settings
from kinopt.service.store import SqliteJobStore
from kinopt.service.tasks import PlanTask, Task, TaskOutcome
from tests.conftest import lab_request, walker_request
from tests.service.fakes import CANNED, AnsweringExecutor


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

    servers: list[Any] = []

    def run(self: Any, sockets: Any = None) -> None:  # what uvicorn.Server.run is handed; serves nothing
        servers.append(self)
        self.started = True

    monkeypatch.setattr(uvicorn.Server, "run", run)
    # The test process keeps its own logging set-up.
    monkeypatch.setattr(kinopt.service.logs, "configure_logging", lambda *a: None)
    monkeypatch.setenv("KINOPT_DB_PATH", str(tmp_path / "jobs.db"))
    monkeypatch.delenv("KINOPT_WORKERS", raising=False)
    assert main(["serve", "--port", "8123", "--workers", "3"]) == 0
    (server,) = servers
    assert server.config.factory is True and server.config.port == 8123
    assert "KINOPT_WORKERS" not in os.environ  # the flag went into Settings, not the environment
    app = server.config.app()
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


# --- the store off the event loop, its faults, deletion, retention, headers (no worker processes) -----------
ROPE_PLAN = json.loads((Path(__file__).resolve().parent / "data" / "rope_plan.json").read_text())
ROPE_REQUEST = ROPE_PLAN.pop("request")  # what remains is the answer, as a job stores it


class HoldingExecutor:
    """An executor without processes that answers only when the test says so (``finish``); ``capacity``
    idle workers (0: everything waits in the queue). Records what it was given and asked to cancel."""

    workers = 1

    def __init__(self, capacity: int = 1) -> None:
        self.capacity = capacity
        self.sink: Any = None
        self.running: dict[str, Task] = {}
        self.cancelled: list[str] = []
        self.submitted = threading.Event()

    def start(self, sink: Any) -> None:
        self.sink = sink

    def idle(self) -> int:
        return max(0, self.capacity - len(self.running))

    def busy(self) -> int:
        return len(self.running)

    def submit(self, task_id: str, task: Task, hard_deadline_s: float, events: bool = True) -> bool:
        if self.idle() == 0:
            return False
        self.running[task_id] = task
        self.submitted.set()
        return True

    def cancel(self, task_id: str) -> bool:
        self.cancelled.append(task_id)
        if self.running.pop(task_id, None) is None:
            return False
        self.sink.on_done(task_id, TaskOutcome(None, None, 499, 0.0, cancelled=True))
        return True

    def finish(self, task_id: str, response: dict[str, Any]) -> None:
        self.running.pop(task_id)
        self.sink.on_done(task_id, TaskOutcome(response, None, 200, 0.5))

    def shutdown(self, timeout_s: float = 10.0) -> None:
        for task_id in list(self.running):
            self.cancel(task_id)


def _holding_app(
    tmp_path: Path, capacity: int = 1, **settings: Any
) -> tuple[Any, HoldingExecutor, SqliteJobStore]:
    executor = HoldingExecutor(capacity)
    s = Settings(db_path=tmp_path / "jobs.db", workers=1, **settings)
    store = SqliteJobStore(tmp_path / "jobs.db", s.store_busy_timeout_s)
    return create_app(s, store, executor), executor, store


def _until(check: Any, what: str, timeout_s: float = 30.0) -> Any:
    """Wait for ``check()`` to be truthy (a state, not a time), at most ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not (value := check()):
        assert time.monotonic() < deadline, f"not {what} after {timeout_s} s"
        time.sleep(0.01)
    return value


def _running_job(client: TestClient, executor: HoldingExecutor) -> str:
    r = client.post("/v1/jobs", json=_plan(5.0))
    assert r.status_code == 202, r.text
    job_id = str(r.json()["id"])
    _until(lambda: job_id in executor.running, "dispatched")
    return job_id


def test_a_finished_job_is_deleted_an_active_one_cancelled_by_the_deprecated_delete(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        r = client.delete(f"/v1/jobs/{job_id}")  # the old way to cancel still cancels, for a release
        assert r.status_code == 200 and r.json()["state"] == "cancelled"
        assert r.headers["deprecation"] == "@1797292800"
        assert r.headers["link"] == f'</v1/jobs/{job_id}/cancel>; rel="successor-version"'
        assert executor.cancelled == [job_id]
        r = client.delete(f"/v1/jobs/{job_id}")
        assert r.status_code == 204 and r.content == b""
        for path in ("", "/events"):
            assert client.get(f"/v1/jobs/{job_id}{path}").json()["error"]["code"] == "not_found"
        assert client.delete(f"/v1/jobs/{job_id}").status_code == 404
        assert client.delete("/v1/jobs/nope").json()["error"] == {
            "code": "not_found",
            "message": "no job nope",
            "field": "job_id",
        }


def test_delete_of_an_active_job_is_a_conflict_once_legacy_cancel_is_off(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path, legacy_delete_cancels=False)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        r = client.delete(f"/v1/jobs/{job_id}")
        assert r.status_code == 409 and r.json()["error"]["code"] == "job_not_finished", r.text
        assert r.json()["error"]["field"] == "job_id" and "/cancel" in r.json()["error"]["message"]
        assert executor.cancelled == [] and client.get(f"/v1/jobs/{job_id}").json()["state"] == "running"
        r = client.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code == 200 and r.json()["state"] == "cancelled"
        again = client.post(f"/v1/jobs/{job_id}/cancel")
        assert again.status_code == 200 and again.json()["state"] == "cancelled"  # a no-op
        assert client.delete(f"/v1/jobs/{job_id}").status_code == 204


def test_cancel_of_a_succeeded_job_is_a_conflict(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        executor.finish(job_id, ROPE_PLAN)
        _until(lambda: client.get(f"/v1/jobs/{job_id}").json()["state"] == "succeeded", "succeeded")
        r = client.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code == 409 and r.json()["error"]["code"] == "job_finished"


def test_a_cancel_whose_job_is_deleted_meanwhile_is_a_404_not_the_old_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The planner stops, a DELETE removes the finished job, and only then does the cancel's wait read it: the
    # wait finds no job (None). The answer must not be the record read before the cancel (state "running").
    from kinopt.service.jobs import JobManager

    app, executor, _ = _holding_app(tmp_path)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)

        async def deleted_meanwhile(self: Any, job: str, timeout_s: float, until_stop: bool = False) -> None:
            return None

        monkeypatch.setattr(JobManager, "wait_terminal", deleted_meanwhile)
        r = client.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code == 404, r.text
        assert r.json()["error"]["field"] == "job_id" and "deleted" in r.json()["error"]["message"]
        assert executor.cancelled == [job_id]


def test_a_strike_on_a_plan_still_running_says_so(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        r = client.post(f"/v1/plans/{job_id}/strike", json={"sign": 1})
        assert r.status_code == 409, r.text
        assert (r.json()["error"]["code"], r.json()["error"]["field"]) == ("job_not_finished", "plan_id")
        assert "running" in r.json()["error"]["message"]


def test_a_batch_is_cancelled_whole_its_finished_jobs_kept(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path, capacity=1)
    with TestClient(app) as client:
        done = client.post("/v1/batches", json={"base": _plan(5.0), "sweep": {"seeds": [0]}}).json()
        first = _until(lambda: next(iter(executor.running), None), "dispatched")
        executor.finish(first, ROPE_PLAN)
        _until(lambda: client.get(f"/v1/batches/{done['id']}").json()["finished"], "answered")
        r = client.post("/v1/batches", json={"base": _plan(5.0), "sweep": {"seeds": [1, 2, 3]}})
        assert r.status_code == 202, r.text
        batch_id = r.json()["id"]
        running = _until(lambda: next(iter(executor.running), None), "dispatched")  # one runs, two wait
        r = client.post(f"/v1/batches/{batch_id}/cancel")
        assert r.status_code == 200, r.text
        batch = r.json()
        assert batch["finished"] and batch["counts"]["cancelled"] == 3, batch
        assert executor.cancelled == [running]  # the queued ones never reached a planner
        again = client.post(f"/v1/batches/{done['id']}/cancel").json()  # finished: nothing to cancel
        assert (
            again["counts"]["succeeded"] == 1
            and client.get(f"/v1/jobs/{first}").json()["state"] == "succeeded"
        )
        assert client.post("/v1/batches/nope/cancel").status_code == 404


def test_cancelling_a_batch_reads_no_job_request(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each job's cancel read its whole record twice, parsing its request: 0.45 s a job for a batch of 388 KB
    requests (172 jobs: 79 s). A batch's cancel reads the jobs' states only (and the record of a job whose
    planner it waits for)."""
    app, executor, store = _holding_app(tmp_path, capacity=1)
    with TestClient(app) as client:
        r = client.post("/v1/batches", json={"base": _plan(5.0), "sweep": {"seeds": [1, 2, 3]}})
        batch_id = r.json()["id"]
        running = _until(lambda: next(iter(executor.running), None), "dispatched")
        reads: list[str] = []
        get = store.get
        monkeypatch.setattr(store, "get", lambda job_id: reads.append(job_id) or get(job_id))
        batch = client.post(f"/v1/batches/{batch_id}/cancel").json()
        assert batch["finished"] and batch["counts"]["cancelled"] == 3, batch
        assert executor.cancelled == [running]
        assert set(reads) <= {running}  # only the job whose planner is waited for, never the queued ones


def test_finished_jobs_past_their_retention_are_purged_at_start_up(tmp_path: Path) -> None:
    import sqlite3

    store = SqliteJobStore(tmp_path / "jobs.db")
    old, recent, queued = (store.create(ROPE_REQUEST, 5.0) for _ in range(3))
    for job in (old, recent):
        store.finish(job.id, JobState.SUCCEEDED, plan_status="optimal", result=ROPE_PLAN)
    store.close()
    db = sqlite3.connect(tmp_path / "jobs.db")
    with db:  # finished two days ago; the queued one was created then
        db.execute("UPDATE jobs SET finished_at = ? WHERE id = ?", (time.time() - 2 * 86400, old.id))
        db.execute("UPDATE jobs SET created_at = ? WHERE id = ?", (time.time() - 2 * 86400, queued.id))
    db.close()
    app, _, _ = _holding_app(tmp_path, capacity=0, job_retention_s=86400.0)
    with TestClient(app) as client:
        assert client.get(f"/v1/jobs/{old.id}").status_code == 404
        assert client.get(f"/v1/jobs/{old.id}/events").status_code == 404
        assert client.get(f"/v1/jobs/{recent.id}").json()["state"] == "succeeded"
        assert client.get(f"/v1/jobs/{queued.id}").json()["state"] == "queued"  # never purged unfinished
    app, _, _ = _holding_app(tmp_path, capacity=0, job_retention_s=0.0)  # 0: kept
    with TestClient(app) as client:
        assert client.get(f"/v1/jobs/{recent.id}").status_code == 200


def test_purge_interval_follows_the_retention() -> None:
    from kinopt.service.jobs import purge_interval_s

    assert purge_interval_s(30 * 86400.0) == 3600.0  # at most hourly
    assert purge_interval_s(600.0) == 60.0
    assert purge_interval_s(2.0) == 1.0


def test_a_locked_store_is_503_with_retry_after_and_a_result_waits_for_it(tmp_path: Path) -> None:
    import sqlite3

    app, executor, store = _holding_app(tmp_path, store_busy_timeout_s=0.05)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        manager = app.state.manager
        other = sqlite3.connect(tmp_path / "jobs.db", isolation_level=None)
        other.execute("BEGIN EXCLUSIVE")  # as another process would
        try:
            r = client.post("/v1/jobs", json=_plan(5.0))
            assert r.status_code == 503, r.text
            assert r.json()["error"] == {
                "code": "store_unavailable",
                "message": "the job store is locked by another process; retry in 1 s",
                "field": None,
            }
            assert r.headers["retry-after"] == "1"
            ready = client.get("/readyz")
            assert (
                ready.status_code == 503
                and ready.json()["store"] == "the job store is locked by another process"
            )
            assert ready.json()["workers"] == "ok"
            assert client.get("/healthz").status_code == 200  # liveness never asks the store
            assert client.get(f"/v1/jobs/{job_id}").json()["state"] == "running"  # reads go on
            # The plan answers while the store is locked: its result is retried, not dropped.
            executor.finish(job_id, ROPE_PLAN)
            _until(lambda: manager._writer.retries >= 2, "retried")
            assert client.get(f"/v1/jobs/{job_id}").json()["state"] == "running"
        finally:
            other.execute("ROLLBACK")
            other.close()
        _until(lambda: client.get(f"/v1/jobs/{job_id}").json()["state"] == "succeeded", "written")
        assert client.get(f"/v1/jobs/{job_id}").json()["result"]["duration_s"] == ROPE_PLAN["duration_s"]
        assert client.get("/readyz").json() == {
            "status": "ready",
            "store": "ok",
            "workers": "ok",
            "workers_up": 1,
            "workers_expected": 1,
        }
        assert client.post("/v1/jobs", json=_plan(5.0)).status_code == 202
    assert store is not None


def test_readiness_names_the_workers_when_none_is_up(tmp_path: Path) -> None:
    app, _, _ = _holding_app(tmp_path, capacity=0)
    with TestClient(app) as client:
        r = client.get("/readyz")
        assert r.status_code == 503
        assert r.json()["store"] == "ok" and r.json()["workers"] == "no planning worker is up (0 of 1)"


def test_a_bug_is_a_500_naming_only_the_request_id(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    class BrokenStore(SqliteJobStore):
        def get(self, job_id: str) -> Any:
            raise MemoryError("Unable to allocate 380. GiB for an array with shape (1000000, 51000)")

    executor = AnsweringExecutor()
    s = Settings(db_path=tmp_path / "jobs.db", workers=1)
    app = create_app(s, BrokenStore(tmp_path / "jobs.db"), executor)
    with TestClient(app) as client, caplog.at_level(logging.ERROR):
        r = client.get("/v1/jobs/abc", headers={"X-Request-ID": "req-42"})
        assert r.status_code == 500
        assert r.json()["error"] == {
            "code": "internal_error",
            "message": "internal error (reference req-42); the details are in the server log",
            "field": None,
        }
        assert r.headers["x-request-id"] == "req-42"
        assert "GiB" not in r.text and "MemoryError" not in r.text
        assert client.get("/healthz").status_code == 200
    logged = [rec for rec in caplog.records if "req-42" in rec.getMessage()]
    assert logged and logged[0].exc_info is not None and "380. GiB" in str(logged[0].exc_info[1])


def test_405_says_which_methods_are_allowed(tmp_path: Path) -> None:
    app, _ = _app(tmp_path, "allow")
    with TestClient(app) as client:
        r = client.post("/healthz")
        assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
        assert r.headers["allow"] == "GET, HEAD"
        r = client.put("/v1/jobs/x")
        assert r.status_code == 405 and r.headers["allow"] == "GET, DELETE"  # two routes, one resource
        assert client.get("/v1/jobs/x/cancel").headers["allow"] == "POST"


def test_every_answer_carries_nosniff_and_a_content_security_policy(tmp_path: Path) -> None:
    from kinopt.service.middleware import API_CSP

    executor = AnsweringExecutor()
    s = Settings(db_path=tmp_path / "jobs.db", workers=1, api_keys="k1")
    app = create_app(s, SqliteJobStore(tmp_path / "jobs.db"), executor)
    key = {"X-API-Key": "k1"}
    with TestClient(app) as client:
        for r in (
            client.get("/healthz"),
            client.get("/v1/jobs", headers=key),
            client.get("/v1/jobs"),  # 401, from the key middleware
            client.get("/no/such/route", headers=key),
            client.post("/v1/plan", content=b"x" * 2_000_000, headers=key),  # 413
            client.get("/metrics", headers=key),
        ):
            assert r.headers["x-content-type-options"] == "nosniff", r.url
            assert r.headers["content-security-policy"] == API_CSP, r.url
        assert "default-src 'none'" in API_CSP and "frame-ancestors 'none'" in API_CSP
        docs = client.get("/docs")
        csp = docs.headers["content-security-policy"]
        assert docs.headers["x-content-type-options"] == "nosniff"
        assert "script-src 'self' 'sha256-" in csp and "connect-src 'self'" in csp and "https:" not in csp


def test_docs_are_served_from_the_package_or_off(tmp_path: Path) -> None:
    app, _ = _app(tmp_path, "docs")
    with TestClient(app) as client:
        page = client.get("/docs")
        assert page.status_code == 200 and "http" not in page.text.replace("http-equiv", "")  # nothing remote
        for asset, kind in (
            ("swagger-ui-bundle.js", "text/javascript"),
            ("swagger-ui.css", "text/css"),
            ("favicon-32x32.png", "image/png"),
        ):
            r = client.get(f"/docs/static/{asset}")
            assert r.status_code == 200 and r.headers["content-type"].startswith(kind) and r.content
            assert f"/docs/static/{asset}" in page.text
        assert client.get("/docs/static/index.html").status_code == 404  # only what the page loads
        assert client.get("/redoc").status_code == 404  # ReDoc would come from a CDN
    off, _ = _app(tmp_path, "nodocs", docs=False)
    with TestClient(off) as client:
        assert client.get("/docs").status_code == 404
        assert client.get("/docs/static/swagger-ui.css").status_code == 404
        assert client.get("/openapi.json").status_code == 200


def test_a_stream_of_a_finished_job_ends_after_the_cursor(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        executor.finish(job_id, ROPE_PLAN)
        _until(lambda: client.get(f"/v1/jobs/{job_id}").json()["state"] == "succeeded", "succeeded")
        full = _seqs(client.get(f"/v1/jobs/{job_id}/events").text)
        last = full[-1]
        assert full == list(range(1, last + 1))
        for cursor, expect in ((last, []), (last + 5, []), (last - 1, [last]), (0, full)):
            assert (
                _seqs(client.get(f"/v1/jobs/{job_id}/events", headers={"Last-Event-ID": str(cursor)}).text)
                == expect
            )
            assert _seqs(client.get(f"/v1/jobs/{job_id}/events", params={"after": cursor}).text) == expect


def _seqs(stream: str) -> list[int]:
    return [int(line[3:]) for line in stream.splitlines() if line.startswith("id:")]


@pytest.mark.parametrize("value", ["abc", "-1", "1.5", "", " 7x", str(2**62 + 1), str(2**63 + 5), "9" * 40])
def test_a_malformed_last_event_id_is_a_422_naming_it(tmp_path: Path, value: str) -> None:
    app, _ = _app(tmp_path, "cursor")
    with TestClient(app) as client:
        r = client.get("/v1/jobs/x/events", headers={"Last-Event-ID": value})
        assert r.status_code == 422, (value, r.text)
        assert (
            r.json()["error"]["field"] == "Last-Event-ID" and r.json()["error"]["code"] == "validation_error"
        )
        for after in (str(2**62 + 1), str(2**63), "-1", "x"):
            r = client.get("/v1/jobs/x/events", params={"after": after})
            assert r.status_code == 422 and r.json()["error"]["field"] == "after", r.text


def test_a_strike_resolve_stuck_in_the_queue_times_out_and_leaves_it(tmp_path: Path) -> None:
    # Every worker busy (capacity 0): the re-solve waits in the plans' queue; it is bounded like a
    # synchronous plan (budget cap + grace), then answered 504 and taken out of the queue.
    app, executor, store = _holding_app(tmp_path, capacity=0, max_sync_budget_s=0.2, sync_timeout_grace_s=0.2)
    plan = store.create_finished(ROPE_REQUEST, 5.0, "optimal", ROPE_PLAN)
    body = {"sign": 1, "state": {"position": [5.0, 3.0, 1.5]}}
    with TestClient(app) as client:
        r = client.post(f"/v1/plans/{plan.id}/strike", json=body)
        assert r.status_code == 504 and r.json()["error"]["code"] == "request_timeout", r.text
        manager = app.state.manager
        assert manager.pending() == 0.0 and executor.running == {}
        assert client.post(f"/v1/plans/{plan.id}/strike", json={"sign": 1}).json()["source"] == "stored"


def test_a_strike_resolve_that_outlives_its_time_is_cancelled_in_its_worker(tmp_path: Path) -> None:
    app, executor, store = _holding_app(tmp_path, capacity=1, max_sync_budget_s=0.2, sync_timeout_grace_s=0.2)
    plan = store.create_finished(ROPE_REQUEST, 5.0, "optimal", ROPE_PLAN)
    with TestClient(app) as client:
        r = client.post(
            f"/v1/plans/{plan.id}/strike", json={"sign": -1, "state": {"position": [5.0, 3.0, 1.5]}}
        )
        assert r.status_code == 504, r.text
        assert len(executor.cancelled) == 1 and executor.cancelled[0].startswith("sync-")
        assert executor.running == {}  # the worker is free again


def test_a_strike_resolve_waiting_at_shutdown_is_answered_503(tmp_path: Path) -> None:
    app, executor, store = _holding_app(tmp_path, capacity=0)
    plan = store.create_finished(ROPE_REQUEST, 5.0, "optimal", ROPE_PLAN)
    answers: list[Any] = []
    client = TestClient(app)
    client.__enter__()
    try:
        manager = app.state.manager
        body = {"sign": 1, "state": {"position": [5.0, 3.0, 1.5]}}
        t = threading.Thread(
            target=lambda: answers.append(client.post(f"/v1/plans/{plan.id}/strike", json=body))
        )
        t.start()
        _until(lambda: manager.pending() == 1.0, "queued")
    finally:
        client.__exit__(None, None, None)  # the app stops: what waits in the queue is told so
    t.join(30.0)
    (r,) = answers
    assert r.status_code == 503 and r.json()["error"]["code"] == "shutting_down"
    assert int(r.headers["retry-after"]) >= 1


def test_a_long_poll_answers_when_the_job_finishes(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        # Not finished within its wait: the job as it is, once the wait is over.
        started = time.monotonic()
        r = client.get(f"/v1/jobs/{job_id}", params={"wait_s": 0.2})
        assert r.status_code == 200 and r.json()["state"] == "running"
        assert time.monotonic() - started >= 0.2
        # Finished while a 50 s poll waits: woken by the change, with the result.
        answer: dict[str, Any] = {}

        def poll() -> None:
            answer["r"] = client.get(f"/v1/jobs/{job_id}", params={"wait_s": 50})

        waiter = threading.Thread(target=poll)
        waiter.start()
        manager = app.state.manager
        _until(lambda: job_id in manager._waiters, "the poll subscribed")
        executor.finish(job_id, ROPE_PLAN)
        waiter.join(40.0)
        assert not waiter.is_alive(), "the long poll was not woken by the finished job"
        r = answer["r"]
        assert r.status_code == 200 and r.json()["state"] == "succeeded"
        assert r.json()["result"]["status"] == ROPE_PLAN["status"]
        # A finished job answers at once, a job that does not exist is a 404 naming it.
        assert client.get(f"/v1/jobs/{job_id}", params={"wait_s": 50}).json()["state"] == "succeeded"
        r = client.get("/v1/jobs/nope", params={"wait_s": 50})
        assert r.status_code == 404 and r.json()["error"]["field"] == "job_id"


@pytest.mark.parametrize("wait_s", ["-1", "50.5", "nan", "x"])
def test_a_long_poll_past_its_cap_is_a_422_naming_wait_s(tmp_path: Path, wait_s: str) -> None:
    app, _ = _app(tmp_path, "wait")
    with TestClient(app) as client:
        r = client.get("/v1/jobs/x", params={"wait_s": wait_s})
        assert r.status_code == 422, r.text
        assert r.json()["error"]["field"] == "wait_s"
        if wait_s == "nan":  # its own reason, not a bound's
            assert "finite" in r.json()["error"]["message"], r.text


def test_stored_events_wake_event_streams_but_not_long_polls(tmp_path: Path) -> None:
    app, executor, _ = _holding_app(tmp_path)
    with TestClient(app) as client:
        job_id = _running_job(client, executor)
        manager = app.state.manager
        event = {"kind": "stage_started", "stage": "seed", "data": {}, "wall_time": 0.0}

        async def check() -> tuple[bool, bool, bool]:
            async with (
                manager.subscribe(job_id, events=True) as stream,
                manager.subscribe(job_id, events=False) as poll,
            ):
                executor.sink.on_events(job_id, [event])  # as the worker's progress arrives
                await asyncio.wait_for(stream.wait(), 30.0)
                poll_woken_by_events = poll.is_set()
                stream.clear()
                executor.finish(job_id, ROPE_PLAN)  # its state changes
                await asyncio.wait_for(poll.wait(), 30.0)
                await asyncio.wait_for(stream.wait(), 30.0)
                return poll_woken_by_events, poll.is_set(), stream.is_set()

        assert client.portal is not None
        assert client.portal.call(check) == (False, True, True)


@pytest.mark.parametrize("method", ["fast", "", 1, None])
def test_an_unknown_contingency_method_is_a_422_naming_it(tmp_path: Path, method: object) -> None:
    app, _ = _app(tmp_path, "method")
    body = _plan(4.0)
    body["options"]["contingency_method"] = method
    with TestClient(app) as client:
        r = client.post("/v1/plan", json=body)
        assert r.status_code == 422, r.text
        assert r.json()["error"]["field"] == "options.contingency_method", r.text
