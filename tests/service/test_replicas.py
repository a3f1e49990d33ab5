"""Two ``kinopt serve`` replicas (real uvicorn processes) on one real PostgreSQL job store: a job submitted to
either is planned by whichever has a free worker, its events stream from either, a cancel sent to the replica
that does not run it stops it, and when the replica running a job is killed (SIGKILL, with its workers) the
other takes the job over once the dead one's lease lapses: nothing lost, nothing run twice at once."""

from __future__ import annotations

import signal
from typing import Any

import httpx
import psycopg
import pytest

from tests.conftest import lab_request
from tests.service.conftest import wait_event, wait_state, walled_request

TERMINAL = {"succeeded", "failed", "cancelled"}
pytestmark = pytest.mark.slow


def _submit(url: str, body: dict[str, Any]) -> str:
    r = httpx.post(f"{url}/v1/jobs", json=body, timeout=10.0)
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def _owner(db_url: str, job_id: str) -> str | None:
    with psycopg.connect(db_url) as conn:
        row = conn.execute("SELECT owner FROM jobs WHERE id = %s", (job_id,)).fetchone()
    return None if row is None else row[0]


def _replicas(make_server: Any, pg_url: str) -> dict[str, Any]:
    servers = {}
    for name in ("r1", "r2"):
        servers[name] = make_server(
            workers=1,
            KINOPT_DB_URL=pg_url,
            KINOPT_REPLICA_ID=name,
            KINOPT_REPLICA_LEASE_S="2",
            KINOPT_MAX_JOB_BUDGET_S="60",
        ).start()
    return servers


def test_two_replicas_share_jobs_events_and_cancels(make_server: Any, pg_url: str) -> None:
    servers = _replicas(make_server, pg_url)
    r1, r2 = servers["r1"], servers["r2"]
    # a long job submitted to r1; its events stream from r2, whichever replica runs it
    long_id = _submit(r1.url, walled_request(30.0))
    wait_event(r2.url, long_id, "stage_started", "seed")
    owner = _owner(pg_url, long_id)
    assert owner in servers
    other = servers["r2" if owner == "r1" else "r1"]
    # a plan submitted to either replica is planned (by the replica with the free worker)
    lab_id = _submit(servers[owner].url, lab_request())
    # a long poll at the replica that does not plan it (its worker is busy) answers once the other has
    # finished it: the poll re-reads the shared store, no notification crosses replicas
    r = httpx.get(f"{servers[owner].url}/v1/jobs/{lab_id}", params={"wait_s": 50}, timeout=70.0)
    assert r.status_code == 200 and r.json()["state"] == "succeeded", r.text
    lab = wait_state(other.url, lab_id, TERMINAL, timeout_s=120)
    assert lab["state"] == "succeeded" and lab["plan_status"] == "optimal"
    assert _owner(pg_url, lab_id) is None  # finished: no owner left
    # a cancel sent to the replica that does not run the job stops it
    r = httpx.post(f"{other.url}/v1/jobs/{long_id}/cancel", timeout=30.0)
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "cancelled"
    assert wait_state(servers[owner].url, long_id, TERMINAL, timeout_s=10)["state"] == "cancelled"
    # both replicas list the same jobs
    for srv in (r1, r2):
        items = httpx.get(f"{srv.url}/v1/jobs", timeout=10.0).json()["items"]
        assert {j["id"] for j in items} == {long_id, lab_id}


def test_a_killed_replicas_job_is_taken_over_once(make_server: Any, pg_url: str) -> None:
    servers = _replicas(make_server, pg_url)
    job_id = _submit(servers["r1"].url, walled_request(6.0))  # runs 6 s, answers no_solution
    wait_event(servers["r2"].url, job_id, "stage_started", "seed")
    owner = _owner(pg_url, job_id)
    assert owner in servers
    survivor = servers["r2" if owner == "r1" else "r1"]
    servers[owner].stop(signal.SIGKILL)  # the replica and its planning worker die at once

    job = wait_state(survivor.url, job_id, TERMINAL, timeout_s=120)
    assert job["state"] == "succeeded" and job["plan_status"] == "no_solution"
    assert job["attempts"] == 2  # the killed attempt counts
    states = [
        (e["data"]["state"], e["data"].get("reason"))
        for e in _events(survivor.url, job_id)
        if e["kind"] == "state"
    ]
    # one run, then the take-over, then one run: never two "running" without a re-queue between them
    assert states == [
        ("queued", None),
        ("running", None),
        ("queued", "server restart"),
        ("running", None),
        ("succeeded", None),
    ]
    with psycopg.connect(pg_url) as conn:
        n = conn.execute("SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'running')").fetchone()
    assert n is not None and n[0] == 0
    assert "recovered jobs left by the previous run: 1 re-queued" in survivor.log_path.read_text()


def _events(url: str, job_id: str) -> list[dict[str, Any]]:
    import json

    text = httpx.get(f"{url}/v1/jobs/{job_id}/events", timeout=30.0).text
    return [json.loads(line[5:]) for line in text.splitlines() if line.startswith("data:")]
