"""No request can crash, stall or exhaust the service.

In-process (FastAPI's TestClient, an executor that records what it is given): every request over a resource
limit is a 422 ``resource_limit`` naming the field, for ``POST /v1/plan``, ``POST /v1/jobs``, replans and strike
re-solves, before anything is queued (the executor received nothing, the store holds no new job) and fast. The
CLI exits 2 with the field on each crash request of the issue. Live (a real ``kinopt serve``): a worker killed
(SIGKILL) while it runs a job ends the job ``failed`` with ``worker_crashed``, counts the crash in /metrics and
the next job is served; a job whose worker dies on every attempt fails after ``max_attempts`` instead of being
retried for ever; the crash requests leave the workers alive; the workers report their NLP cache to /metrics.
"""

from __future__ import annotations

import json
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier
from kinopt.planning.format import load_request, trajectory_model
from kinopt.service.app import create_app
from kinopt.service.cli import main
from kinopt.service.executor import PoolStats
from kinopt.service.metrics import Metrics
from kinopt.service.settings import Settings
from kinopt.service.store import SqliteJobStore
from tests.conftest import ROOT, lab_request, lab_request_with
from tests.service.conftest import LiveServer, walled_request
from tests.service.fakes import CANNED, AnsweringExecutor

_lab = lab_request_with


def _moving_boxes(n: int, waypoints: list[int]) -> list[dict[str, Any]]:
    out = []
    for i, k in enumerate(waypoints[:n]):
        wps = [
            {"t": float(j), "position": [1.0 + 8.0 * j / max(1, k - 1), 1.0 + 0.2 * i, 2.7]} for j in range(k)
        ]
        out.append({"type": "box", "size": [0.1, 0.1, 0.1], "waypoints": wps})
    return out


# The requests of the issue that crashed or exhausted the service, and the field each is refused with.
CRASHES: dict[str, tuple[dict[str, Any], str]] = {
    "room_1e308": (_lab(scene__room={"min": [0, 0, 0], "max": [1e308] * 3}), "scene.room"),  # SIGSEGV
    "bounds_1e308": (_lab(scene__room={"min": [-1e308] * 3, "max": [1e308] * 3}), "scene.room"),  # NaN (500)
    "room_1e6": (_lab(scene__room={"min": [0, 0, 0], "max": [1e6] * 3}), "scene.room"),  # broadcast (500)
    "speed_1e-9": (_lab(vehicle__bounds__speed_max=1e-9), "vehicle.bounds.speed_max"),  # 380 GiB (500)
    "speed_1e-4": (_lab(vehicle__bounds__speed_max=1e-4), "vehicle.bounds.speed_max"),  # 87 s on a 5 s budget
    "guide_cells": (_lab(scene__room={"min": [0, 0, 0], "max": [100, 100, 10]}), "scene.room"),
    "waypoints": (
        _lab(scene__moving_obstacles=_moving_boxes(16, [8, 8, 8, 64] + [8] * 12)),
        "scene.moving_obstacles.3.waypoints",
    ),
    "escape_braking": (_lab(start__speed=0.5, vehicle__bounds__accel_max=0.004), "vehicle.bounds.accel_max"),
}


# --- in-process: the app before any queue ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def app(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[TestClient, AnsweringExecutor, SqliteJobStore]]:
    d = tmp_path_factory.mktemp("crash")
    executor = AnsweringExecutor()
    store = SqliteJobStore(d / "jobs.db")
    settings = Settings(db_path=d / "jobs.db", workers=1, max_flight_s=60.0)
    with TestClient(create_app(settings, store, executor)) as client:
        yield client, executor, store


def _post(client: TestClient, url: str, body: dict[str, Any]) -> tuple[httpx.Response, float]:
    t0 = time.perf_counter()
    r = client.post(url, json=body)
    return r, time.perf_counter() - t0


def _names(err: dict[str, Any], field: str) -> None:
    """The error refuses the request for a resource naming ``field``, or, for numbers beyond the request
    format's own range (rooms of 1e308 m), as a schema error naming a field under it."""
    if err["code"] == "validation_error" and field == "scene.room":
        assert err["field"].startswith("scene.room."), err
    else:
        assert (err["code"], err["field"]) == ("resource_limit", field), err


# The issue asks for the refusal within 100 ms. Measured in-process here: 2-6 ms (the check is arithmetic on
# the request). The assertion allows 1 s: a 2-core machine shared with other test runs can stall any request
# by a few hundred milliseconds, and a refusal after planning had started would take seconds (a grid build
# alone is 0.1-9 s), which 1 s still tells apart.
REFUSAL_BOUND_S = 1.0


@pytest.mark.parametrize("name", list(CRASHES))
@pytest.mark.parametrize("route", ["/v1/plan", "/v1/jobs"])
def test_requests_over_a_limit_are_422_before_anything_is_queued(
    app: tuple[TestClient, AnsweringExecutor, SqliteJobStore], route: str, name: str
) -> None:
    client, executor, store = app
    body, field = CRASHES[name]
    tasks, jobs = len(executor.tasks), len(store.list_jobs(1000))
    r, took = _post(client, route, body)
    assert r.status_code == 422, r.text
    _names(r.json()["error"], field)
    assert len(executor.tasks) == tasks, "a worker was given the request"
    assert len(store.list_jobs(1000)) == jobs, "the request was stored as a job"
    assert took < REFUSAL_BOUND_S, took


def test_a_request_within_the_limits_is_still_planned(
    app: tuple[TestClient, AnsweringExecutor, SqliteJobStore],
) -> None:
    client, executor, _ = app
    tasks = len(executor.tasks)
    r = client.post("/v1/plan", json=lab_request())
    assert r.status_code == 200 and r.json() == CANNED
    assert len(executor.tasks) == tasks + 1


def _stored_plan(request: dict[str, Any], contingency: bool = False) -> dict[str, Any]:
    """A stored answer to ``request`` (a straight flight at half speed, as a replan or strike reads it)."""
    problem, _ = load_request(request)
    start, goal = np.asarray(problem.start[:3]), np.asarray(problem.goal.center)
    t = np.linspace(0.0, 20.0, 21)
    states = np.zeros((21, 6))
    states[:, :3] = start + (goal - start) * (t / 20.0)[:, None]
    traj = Trajectory(t, states, np.zeros((21, 3)), ControlHold.ZERO_ORDER)
    tm = trajectory_model(traj).model_dump(mode="json")
    result: dict[str, Any] = {"status": "optimal", "trajectory": tm, "start_time_s": 0.0}
    if contingency:
        cert = Verifier(problem).verify(traj).to_dict()
        branches = [
            {"name": n, "sign": s, "trajectory": tm, "certificate": cert}
            for n, s in (("plus", 1), ("minus", -1))
        ]
        result["contingency"] = {"verified": True, "crossing_time_s": 10.0, "branches": branches}
    return result


def test_a_replan_over_a_limit_is_422_naming_its_own_field(
    app: tuple[TestClient, AnsweringExecutor, SqliteJobStore],
) -> None:
    client, executor, store = app
    rec = store.create_finished(lab_request(), 10.0, "optimal", _stored_plan(lab_request()))
    moving = _moving_boxes(16, [8, 8, 8, 64] + [8] * 12)
    state = {"position": [1.0, 1.0, 1.0]}
    tasks = len(executor.tasks)
    r, took = _post(
        client, f"/v1/plans/{rec.id}/replan", {"time_s": 1.0, "state": state, "moving_obstacles": moving}
    )
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "resource_limit"
    assert r.json()["error"]["field"] == "moving_obstacles.3.waypoints"
    assert len(executor.tasks) == tasks and took < REFUSAL_BOUND_S
    # The same plan replanned with harmless predictions goes to a worker.
    r = client.post(f"/v1/plans/{rec.id}/replan", json={"time_s": 1.0, "state": state})
    assert len(executor.tasks) == tasks + 1


def test_a_strike_resolve_over_a_limit_is_422_before_it_is_queued(
    app: tuple[TestClient, AnsweringExecutor, SqliteJobStore],
) -> None:
    client, executor, store = app
    rope = json.loads((ROOT / "examples" / "rope_lab.json").read_text())
    rope["vehicle"] = {"broken": {"kappa": 0.05}}  # 1 m/s intact, 5 cm/s after a strike
    rec = store.create_finished(rope, 20.0, "optimal", _stored_plan(rope, contingency=True))
    tasks = len(executor.tasks)
    # This server flies at most 60 s: from (1, 1, 1) to the goal at 5 cm/s is about three minutes.
    body = {"sign": 1, "state": {"position": [1.0, 1.0, 1.0]}}
    r, took = _post(client, f"/v1/plans/{rec.id}/strike", body)
    assert r.status_code == 422, r.text
    assert (r.json()["error"]["code"], r.json()["error"]["field"]) == (
        "resource_limit",
        "vehicle.bounds.speed_max",
    )
    assert len(executor.tasks) == tasks and took < REFUSAL_BOUND_S
    # The stored branch needs no work: still answered.
    assert client.post(f"/v1/plans/{rec.id}/strike", json={"sign": 1}).status_code == 200


def test_the_server_limits_come_from_its_settings(tmp_path: Path) -> None:
    s = Settings(db_path=tmp_path / "x.db", max_room_side_m=5.0, max_ocp_intervals=50)
    limits = s.resource_limits()
    assert limits.max_room_side_m == 5.0 and limits.max_ocp_intervals == 50
    with pytest.raises(ValueError, match="nlp_cache_bytes"):
        Settings(db_path=tmp_path / "x.db", max_nlp_bytes=2 << 30, nlp_cache_bytes=1 << 30)


def test_the_pool_report_reaches_metrics() -> None:
    m = Metrics()
    m.observe_pool(PoolStats(3, 50 << 20, nlp_hits=4, nlp_misses=5, nlp_evictions=2, worker_crashes=1))
    m.observe_pool(PoolStats(2, 40 << 20, nlp_hits=6, nlp_misses=7, nlp_evictions=5, worker_crashes=1))
    text = m.render().decode()
    assert _sample(text, "kinopt_nlp_cache_entries") == 2
    assert _sample(text, "kinopt_nlp_cache_bytes") == 40 << 20
    assert _sample(text, 'kinopt_nlp_cache_total{event="eviction"}') == 5
    assert _sample(text, 'kinopt_nlp_cache_total{event="miss"}') == 7
    assert _sample(text, "kinopt_worker_crashes_total") == 1


# --- the CLI ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["room_1e308", "bounds_1e308", "room_1e6", "speed_1e-9", "speed_1e-4"])
def test_kinopt_plan_exits_2_naming_the_field(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    body, field = CRASHES[name]
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(body))
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err
    # "kinopt: resource_limit: ... (scene.room)", or the format's range: "kinopt: invalid request: scene.room.max.0"
    assert f"({field})" in err or f"invalid request: {field}." in err, err


def test_kinopt_simulate_exits_2_on_a_request_over_a_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    body, field = CRASHES["speed_1e-9"]
    path = tmp_path / "slow.json"
    path.write_text(json.dumps(body))
    assert main(["simulate", str(path)]) == 2
    assert f"({field})" in capsys.readouterr().err


# --- live: killed workers --------------------------------------------------------------------------------------
def _sample(text: str, name: str) -> float:
    """One Prometheus sample by its name with labels (0 when absent)."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def _metrics(srv: LiveServer) -> str:
    return httpx.get(f"{srv.url}/metrics", timeout=5.0).text


def worker_pids(srv: LiveServer) -> list[int]:
    """The live planning workers of ``srv``: spawned interpreters in its process group (the server's own
    process and multiprocessing's resource tracker excluded), not zombies."""
    assert srv.proc is not None
    pgid, out = srv.proc.pid, []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == pgid:
            continue
        try:
            if os.getpgid(int(entry)) != pgid:
                continue
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes()
            state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue  # gone meanwhile
        if b"spawn_main" in cmd and state != "Z":
            out.append(int(entry))
    return out


def _wait(what: str, check: Any, timeout_s: float = 90.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout_s} s")
        time.sleep(0.05)


def _job(srv: LiveServer, job_id: str) -> dict[str, Any]:
    return dict(httpx.get(f"{srv.url}/v1/jobs/{job_id}", timeout=5.0).json())


def _running_attempt(srv: LiveServer, job_id: str, attempt: int) -> Any:
    job = _job(srv, job_id)
    if job["state"] in ("succeeded", "failed", "cancelled"):
        pytest.fail(f"the job ended before attempt {attempt} ran: {job['state']} {job.get('error')}")
    return job if job["state"] == "running" and job["attempts"] == attempt else None


def _kill_the_worker(srv: LiveServer) -> int:
    """SIGKILL the server's one planning worker (the one running the job)."""
    pids = _wait("one live worker", lambda: (p := worker_pids(srv)) and len(p) == 1 and p)
    os.kill(pids[0], signal.SIGKILL)
    return int(pids[0])


def test_a_worker_killed_mid_job_fails_the_job_cleanly_and_the_next_is_served(make_server: Any) -> None:
    srv = make_server(workers=1, KINOPT_MAX_ATTEMPTS="1").start()
    job = httpx.post(f"{srv.url}/v1/jobs", json=walled_request(60.0), timeout=10.0).json()
    _wait("the job running", lambda: _running_attempt(srv, job["id"], 1))
    killed = _kill_the_worker(srv)
    done = _wait("the job failed", lambda: (j := _job(srv, job["id"]))["state"] == "failed" and j)
    assert done["error"]["code"] == "worker_crashed", done["error"]
    assert "-9" in done["error"]["message"] and done["attempts"] == 1
    text = _metrics(srv)
    assert _sample(text, "kinopt_worker_crashes_total") == 1
    assert _sample(text, 'kinopt_plans_total{kind="job",outcome="worker_crashed"}') == 1
    assert _sample(text, 'kinopt_jobs_finished_total{state="failed"}') == 1
    # A fresh worker takes the next job.
    nxt = httpx.post(f"{srv.url}/v1/jobs", json=lab_request(), timeout=10.0).json()
    served = _wait(
        "the next job", lambda: (j := _job(srv, nxt["id"]))["state"] in ("succeeded", "failed") and j, 180.0
    )
    assert served["state"] == "succeeded", served.get("error")
    assert killed not in worker_pids(srv)


def test_a_job_whose_worker_dies_on_every_attempt_fails_after_max_attempts(make_server: Any) -> None:
    srv = make_server(workers=1, KINOPT_MAX_ATTEMPTS="2").start()
    job = httpx.post(f"{srv.url}/v1/jobs", json=walled_request(60.0), timeout=10.0).json()
    for attempt in (1, 2):
        _wait(f"attempt {attempt} running", lambda a=attempt: _running_attempt(srv, job["id"], a))
        _kill_the_worker(srv)
    done = _wait("the job failed", lambda: (j := _job(srv, job["id"]))["state"] == "failed" and j)
    assert done["error"]["code"] == "worker_crashed" and done["attempts"] == 2
    text = _metrics(srv)
    assert _sample(text, "kinopt_worker_crashes_total") == 2
    assert _sample(text, 'kinopt_jobs_retried_total{reason="worker_crashed"}') == 1
    # Its event log shows it queued again once, and never a third start.
    events = httpx.get(f"{srv.url}/v1/jobs/{job['id']}/events", timeout=10.0).text
    states = re.findall(r'"state":\s*"(\w+)"', events)
    assert states.count("running") == 2 and states[-1] == "failed", states


def test_crash_requests_leave_the_workers_alive_and_the_cache_is_reported(make_server: Any) -> None:
    srv = make_server(workers=1, KINOPT_NLP_CACHE_ENTRIES="1").start()
    pids = _wait("one live worker", lambda: (p := worker_pids(srv)) and len(p) == 1 and p)
    for name, (body, field) in CRASHES.items():
        for route in ("/v1/plan", "/v1/jobs"):
            r = httpx.post(f"{srv.url}{route}", json=body, timeout=10.0)
            assert r.status_code == 422, (name, r.text)
            _names(r.json()["error"], field)
    assert httpx.get(f"{srv.url}/v1/jobs", timeout=5.0).json()["items"] == []
    assert worker_pids(srv) == pids
    # Two plans of different NLP shapes through a cache of one entry: one build each, one eviction.
    for n in (30, 40):
        body = _lab(options__ocp_intervals=n, options__budget_s=20.0)
        assert httpx.post(f"{srv.url}/v1/plan", json=body, timeout=120.0).status_code == 200
    text = _metrics(srv)
    assert _sample(text, "kinopt_nlp_cache_entries") == 1
    assert _sample(text, "kinopt_nlp_cache_bytes") > 0
    assert _sample(text, 'kinopt_nlp_cache_total{event="miss"}') >= 2
    assert _sample(text, 'kinopt_nlp_cache_total{event="eviction"}') >= 1
    assert _sample(text, "kinopt_worker_crashes_total") == 0
