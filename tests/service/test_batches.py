"""Batches: the sweep's expansion (service.batch), and ``/v1/batches`` on the app with the SQLite store and the
process-free executor (every plan answered at once), on PostgreSQL too; the CLI on the local pool."""

from __future__ import annotations

import csv
import io
import json
import threading
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from kinopt.core.errors import KinoptError
from kinopt.service.app import create_app
from kinopt.service.batch import expand, sweep_bytes
from kinopt.service.models import PlanRequestModel
from kinopt.service.postgres_store import PostgresJobStore
from kinopt.service.settings import Settings
from kinopt.service.store import JobStore, SqliteJobStore
from kinopt.service.tasks import PlanTask, Task, TaskOutcome
from tests.conftest import lab_request
from tests.service.fakes import CANNED, AnsweringExecutor

SWEEP = {
    "seeds": [0, 1, 2],
    "goals": [{"position": [8.0, 3.0, 1.5], "radius": 0.3}, {"position": [8.0, 2.0, 1.5], "radius": 0.3}],
    "grid": {"options.ocp_intervals": [30, 40]},
}


def test_expand_is_the_product_in_order() -> None:
    items = expand(lab_request(), SWEEP)
    assert len(items) == 12
    assert items[0].params == {"goal": 0, "seed": 0, "options.ocp_intervals": 30}
    assert items[1].params == {"goal": 0, "seed": 0, "options.ocp_intervals": 40}
    assert items[-1].params == {"goal": 1, "seed": 2, "options.ocp_intervals": 40}
    last = items[-1].request
    assert last["options"]["seed"] == 2 and last["options"]["ocp_intervals"] == 40
    assert last["goal"]["position"] == [8.0, 2.0, 1.5]
    assert lab_request()["options"].get("seed") != 99  # the base is not changed
    with pytest.raises(KinoptError, match="unknown sweep keys") as exc:
        expand(lab_request(), {"seed": [1]})
    assert exc.value.field == "sweep.seed"
    with pytest.raises(KinoptError, match="at most 5"):
        expand(lab_request(), {"seeds": list(range(6))}, limit=5)
    with pytest.raises(KinoptError, match="non-empty"):
        expand(lab_request(), {"grid": {"options.seed": []}})


def test_expand_refuses_a_sweep_over_its_bytes_before_copying() -> None:
    """The sweep's cost is copies x (base + the largest swept value) of JSON, checked before any copy."""
    base = lab_request()
    one = len(json.dumps(base, separators=(",", ":")).encode()) + len("7")
    assert sweep_bytes(base, [("seeds", [1, 7, 3])], 3) == 3 * one
    assert len(expand(base, {"seeds": [1, 7, 3]}, max_bytes=3 * one)) == 3  # at the budget: expanded
    with pytest.raises(KinoptError, match=f"3 requests of up to {one} bytes each: {3 * one} bytes") as exc:
        expand(base, {"seeds": [1, 7, 3]}, max_bytes=3 * one - 1)
    assert exc.value.field == "sweep" and exc.value.code == "resource_limit"
    # a large swept value counts in every copy that may carry it
    big = {"position": [8.0, 3.0, 1.5], "radius": 0.3, "comment": "x" * 5000}
    cost = sweep_bytes(base, [("goals", [big, base["goal"]]), ("seeds", [0, 1])], 4)
    assert cost == 4 * (one - 1 + len(json.dumps(big, separators=(",", ":"))) + 1)


def test_a_sweep_over_the_batch_bytes_is_422_before_anything_is_stored(tmp_path: Path) -> None:
    base = PlanRequestModel.model_validate(lab_request()).model_dump(mode="json")
    budget = sweep_bytes(base, [("seeds", [0, 1, 2])], 3)  # three seeds of one digit fit, four do not
    client, executor = _client(SqliteJobStore(tmp_path / "jobs.db"), tmp_path, max_batch_bytes=budget)
    with client:
        r = client.post("/v1/batches", json={"base": lab_request(), "sweep": {"seeds": [0, 1, 2, 3]}})
        assert r.status_code == 422, r.text
        error = r.json()["error"]
        assert (error["code"], error["field"]) == ("resource_limit", "sweep")
        assert f"{budget // 3 * 4} bytes of requests; at most {budget} per batch" in error["message"]
        assert client.get("/v1/jobs").json()["items"] == []
        r = client.post("/v1/batches", json={"base": lab_request(), "sweep": {"seeds": [0, 1, 2]}})
        assert r.status_code == 202 and r.json()["total"] == 3
    assert Settings().max_batch_bytes == 64 * 1_048_576  # the documented default


class PlanAnsweringExecutor(AnsweringExecutor):
    """Answers each plan at once with a plan-shaped answer carrying the request's seed."""

    def submit(self, task_id: str, task: Task, hard_deadline_s: float, events: bool = True) -> bool:
        self.tasks.append(task)
        assert isinstance(task, PlanTask)
        answer = {**CANNED, "status": "optimal", "seed_used": task.request["options"]["seed"]}
        threading.Thread(
            target=self.sink.on_done, args=(task_id, TaskOutcome(answer, None, 200, 0.01))
        ).start()
        return True


def _client(store: JobStore, tmp_path: Path, **settings: int) -> tuple[TestClient, AnsweringExecutor]:
    executor = PlanAnsweringExecutor()
    app = create_app(Settings(db_path=tmp_path / "unused.db", workers=1, **settings), store, executor)
    return TestClient(app), executor


def _batch_round_trip(client: TestClient, executor: AnsweringExecutor) -> None:
    r = client.post("/v1/batches", json={"base": lab_request(), "sweep": SWEEP})
    assert r.status_code == 202, r.text
    batch = r.json()
    assert batch["total"] == 12 and r.headers["Location"] == f"/v1/batches/{batch['id']}"
    # every plan is answered by the fake executor: wait on the batch's state, not on time
    deadline = time.monotonic() + 30.0
    while not (got := client.get(f"/v1/batches/{batch['id']}").json())["finished"]:
        assert time.monotonic() < deadline, got
        time.sleep(0.01)
    assert got["finished"] and got["counts"]["succeeded"] == 12 and got["progress"] == 1.0
    seeds = sorted(t.request["options"]["seed"] for t in executor.tasks if isinstance(t, PlanTask))
    assert seeds == [0] * 4 + [1] * 4 + [2] * 4
    lines = [json.loads(x) for x in client.get(f"/v1/batches/{batch['id']}/results").text.splitlines()]
    assert [x["index"] for x in lines] == list(range(12))
    assert lines[5]["params"] == {"goal": 0, "seed": 2, "options.ocp_intervals": 40}
    assert all(x["state"] == "succeeded" and x["plan_status"] == "optimal" for x in lines)
    assert all(
        x["elapsed_s"] is not None and x["elapsed_s"] >= 0.0 for x in lines
    )  # as kinopt batch gives it
    assert [x["result"]["seed_used"] for x in lines] == [x["params"]["seed"] for x in lines]
    assert {x["job_id"] for x in lines} == set(got["job_ids"])
    # each plan is an ordinary job too
    listed = client.get("/v1/jobs", params={"limit": 100}).json()["items"]
    assert {j["id"] for j in listed} == set(got["job_ids"])
    rows = list(csv.DictReader(io.StringIO(client.get(f"/v1/batches/{batch['id']}/results?format=csv").text)))
    assert len(rows) == 12 and rows[11]["state"] == "succeeded"
    assert json.loads(rows[11]["params"]) == {"goal": 1, "seed": 2, "options.ocp_intervals": 40}
    # A deleted job leaves its place out: the others keep their index and their sweep values.
    for i in (3, 7):
        assert client.delete(f"/v1/jobs/{lines[i]['job_id']}").status_code == 204
    kept = [json.loads(x) for x in client.get(f"/v1/batches/{batch['id']}/results").text.splitlines()]
    assert [x["index"] for x in kept] == [i for i in range(12) if i not in (3, 7)]
    assert [x["params"] for x in kept] == [x["params"] for i, x in enumerate(lines) if i not in (3, 7)]


def test_batch_round_trip_sqlite(tmp_path: Path) -> None:
    client, executor = _client(SqliteJobStore(tmp_path / "jobs.db"), tmp_path)
    with client:
        _batch_round_trip(client, executor)


def test_batch_round_trip_postgres(pg_url: str, tmp_path: Path) -> None:
    client, executor = _client(PostgresJobStore(pg_url), tmp_path)
    with client:
        _batch_round_trip(client, executor)


def test_bad_batches_are_422_naming_the_request(tmp_path: Path) -> None:
    client, executor = _client(SqliteJobStore(tmp_path / "jobs.db"), tmp_path)
    bad = lab_request()
    bad["start"]["position"] = [-5.0, 0.0, 0.0]  # outside the room
    with client:
        r = client.post("/v1/batches", json={"requests": [lab_request(), bad]})
        assert r.status_code == 422
        assert r.json()["error"]["field"].startswith("requests.1.start")
        r = client.post("/v1/batches", json={"requests": [{"scene": {}}]})
        assert r.status_code == 422 and r.json()["error"]["field"].startswith("requests.0.")
        # A grid value the schema cannot judge: the request it makes is refused, naming it.
        grid = {"options.budget_s": [-1.0]}
        r = client.post("/v1/batches", json={"base": lab_request(), "sweep": {"grid": grid}})
        assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_sweep"
        assert r.json()["error"]["field"] == "requests.0.options.budget_s"
        r = client.post("/v1/batches", json={"base": lab_request(), "sweep": {"seed": [1]}})
        assert r.status_code == 422 and r.json()["error"]["field"] == "sweep.seed"
        r = client.post("/v1/batches", json={"requests": []})
        assert r.status_code == 422 and r.json()["error"]["field"] == "requests"
        assert client.get("/v1/batches/nope").status_code == 404
        assert client.get("/v1/jobs").json()["items"] == []  # nothing of a refused batch was stored
    assert executor.tasks == []


@pytest.mark.slow
@pytest.mark.live
def test_cli_batch_on_the_local_pool(tmp_path: Path) -> None:
    from kinopt.service.cli import main

    sweep = tmp_path / "sweep.json"
    sweep.write_text(json.dumps({"seeds": [0, 1]}))
    out = tmp_path / "results.jsonl"
    assert (
        main(
            [
                "batch",
                "examples/lab.json",
                "--sweep",
                str(sweep),
                "--workers",
                "1",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["params"] for x in lines] == [{"seed": 0}, {"seed": 1}]
    assert all(x["plan_status"] == "optimal" and x["result"]["trajectory"] for x in lines)


@pytest.mark.slow
@pytest.mark.live
def test_cli_batch_starts_no_more_workers_than_requests(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--workers 1000`` for one request started 1000 planner processes (0.5 GB each) and never finished."""
    from kinopt.service import executor as ex
    from kinopt.service.cli import main

    started: list[int] = []

    class Counting(ex.LocalProcessExecutor):
        def __init__(self, workers: int, *args: object, **kwargs: object) -> None:
            started.append(workers)
            super().__init__(workers, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(ex, "LocalProcessExecutor", Counting)
    out = tmp_path / "results.jsonl"
    argv = ["batch", "examples/lab.json", "--workers", "1000", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    assert started == [1]
    assert json.loads(out.read_text())["plan_status"] == "optimal"
