"""Faults with real processes: the job database locked by another process or damaged under a running server,
resumed event streams of finished jobs, malformed cursors. The server must keep answering HTTP: liveness at
once, readiness and store calls 503 with what is wrong, and nothing lost once the fault is gone."""

from __future__ import annotations

import http.client
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service.conftest import LiveServer, wait_state, walled_request

pytestmark = pytest.mark.live

# The bound for liveness while the store is locked. An idle /healthz takes a few ms here; before the
# fix it took as long as the lock was held (8 s observed, up to the 30 s busy timeout).
LIVENESS_BOUND_S = 0.1
BUSY_TIMEOUT_S = "0.5"
HOLD_LOCK = """
import sqlite3, sys
db = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=30)
db.execute("BEGIN EXCLUSIVE")
print("locked", flush=True)
sys.stdin.readline()
db.execute("ROLLBACK")
"""


class LockHolder:
    """Another process holding the database's write lock (``BEGIN EXCLUSIVE``) until released."""

    def __init__(self, db_path: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", HOLD_LOCK, str(db_path)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "locked"

    def release(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.write("\n")
            self.proc.stdin.flush()
            assert self.proc.wait(timeout=30) == 0


def _metric(url: str, name: str) -> float:
    for line in httpx.get(f"{url}/metrics", timeout=10.0).text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    return 0.0


def _until(check: Any, what: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"not {what} after {timeout_s} s"
        time.sleep(0.05)


def _finished_job(url: str) -> str:
    """A job cancelled while queued: finished, with its event log, in no time."""
    job = httpx.post(f"{url}/v1/jobs", json=walled_request(30.0), timeout=10.0).json()
    r = httpx.post(f"{url}/v1/jobs/{job['id']}/cancel", timeout=10.0)
    assert r.json()["state"] == "cancelled", r.text
    return str(job["id"])


def _events(url: str, job_id: str, headers: dict[str, str] | None = None) -> list[dict[str, Any]]:
    # A read timeout below the 15 s keep-alive: a stream that does not end fails here instead of hanging.
    with httpx.stream(
        "GET", f"{url}/v1/jobs/{job_id}/events", headers=headers, timeout=httpx.Timeout(10.0, read=10.0)
    ) as r:
        assert r.status_code == 200, r.read()
        return [json.loads(line[5:]) for line in r.iter_lines() if line.startswith("data:")]


def test_a_locked_store_answers_503_liveness_stays_instant_and_nothing_is_lost(make_server: Any) -> None:
    srv: LiveServer = make_server(workers=1, KINOPT_STORE_BUSY_TIMEOUT_S=BUSY_TIMEOUT_S).start()
    url = srv.url
    finished = _finished_job(url)
    # A short plan that will answer while the store is locked: a wall leaves no seed, so it samples for its
    # whole 3 s budget and answers no_solution.
    running = httpx.post(f"{url}/v1/jobs", json=walled_request(3.0), timeout=10.0).json()["id"]
    wait_state(url, running, {"running"})
    outcome = 'kinopt_plans_total{kind="job",outcome="no_solution"}'
    before = _metric(url, outcome)

    holder = LockHolder(srv.db_path)
    try:
        submits: list[httpx.Response] = []

        def submit() -> None:
            submits.append(httpx.post(f"{url}/v1/jobs", json=walled_request(3.0), timeout=60.0))

        pending = [threading.Thread(target=submit) for _ in range(3)]
        for t in pending:
            t.start()
        # Liveness while the submits wait out the busy timeout (each at least 0.5 s: the lock is held).
        # One keep-alive client, so that what is timed is the server's answer, not a new client's set-up.
        probes = []
        with httpx.Client(timeout=10.0) as probe:
            probe.get(f"{url}/healthz")
            while not probes or any(t.is_alive() for t in pending):
                t0 = time.perf_counter()
                r = probe.get(f"{url}/healthz")
                probes.append((r.status_code, time.perf_counter() - t0, any(t.is_alive() for t in pending)))
        assert any(alive for _, _, alive in probes)
        assert all(code == 200 and took < LIVENESS_BOUND_S for code, took, _ in probes), probes
        for t in pending:
            t.join()
        for r in submits:
            assert r.status_code == 503, r.text
            assert r.json()["error"]["code"] == "store_unavailable"
            # (or busy: waiting behind one of the server's own writes, itself waiting for the lock)
            assert r.json()["error"]["message"].startswith(
                ("the job store is locked by another process", "the job store is busy")
            )
            assert int(r.headers["retry-after"]) >= 1
        ready = httpx.get(f"{url}/readyz", timeout=10.0)
        assert ready.status_code == 503, ready.text
        assert ready.json()["status"] == "not_ready" and ready.json()["workers"] == "ok"
        assert ready.json()["store"] == "the job store is locked by another process"
        assert httpx.get(f"{url}/v1/jobs/{finished}", timeout=10.0).status_code == 200  # reads go on
        # The running plan answers meanwhile: reported by its worker (counted) but not yet written.
        _until(lambda: _metric(url, outcome) == before + 1, "answered")
        # Its last events and outcome wait in order behind the first write, which waits out the busy timeout,
        # fails and is retried (logged) for as long as the lock is held.
        _until(lambda: "not written yet" in srv.log_path.read_text(), "retried")
        assert httpx.get(f"{url}/v1/jobs/{running}", timeout=10.0).json()["state"] == "running"
    finally:
        holder.release()

    done = wait_state(url, running, {"succeeded", "failed", "cancelled"})
    assert done["state"] == "succeeded" and done["plan_status"] == "no_solution"  # written once released
    events = _events(url, running)
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    assert any(e["kind"] == "final" for e in events) and events[-1]["data"]["state"] == "succeeded"
    assert httpx.get(f"{url}/readyz", timeout=10.0).status_code == 200
    assert httpx.get(f"{url}/v1/jobs/{finished}", timeout=10.0).json()["state"] == "cancelled"
    r = httpx.post(f"{url}/v1/jobs", json=walled_request(3.0), timeout=10.0)
    assert r.status_code == 202, r.text
    httpx.post(f"{url}/v1/jobs/{r.json()['id']}/cancel", timeout=10.0)
    log = srv.log_path.read_text()
    assert "written after" in log  # retried, not dropped
    assert "Exception in ASGI application" not in log


def test_a_damaged_store_is_503_and_the_connection_keeps_answering(make_server: Any) -> None:
    import os
    import sqlite3

    srv: LiveServer = make_server(workers=1).start()
    url = srv.url
    job_id = _finished_job(url)
    # Another process writes (every connection then re-reads the file), checkpoints, and the file is
    # overwritten.
    other = sqlite3.connect(srv.db_path, isolation_level=None)
    other.execute("CREATE TABLE IF NOT EXISTS probe (x)")
    other.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    other.close()
    srv.db_path.write_bytes(os.urandom(srv.db_path.stat().st_size))

    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)  # one keep-alive connection
    try:
        for path, status in (
            (f"/v1/jobs/{job_id}", 503),
            ("/healthz", 200),
            ("/v1/jobs", 503),
            (f"/v1/jobs/{job_id}/events", 503),
            ("/readyz", 503),
            ("/healthz", 200),
        ):
            conn.request("GET", path)
            r = conn.getresponse()
            body = json.loads(r.read())
            assert r.status == status, (path, body)
            if path.startswith("/v1/"):
                assert body["error"]["code"] == "store_unavailable"
                assert body["error"]["message"].startswith("the job store file is damaged")
                assert "DatabaseError" not in json.dumps(body) and r.getheader("retry-after")
            if path == "/readyz":
                assert body["store"] == "the job store file is damaged"
    finally:
        conn.close()
    assert "Exception in ASGI application" not in srv.log_path.read_text()


def test_a_resumed_stream_of_a_finished_job_ends_after_its_cursor(live: LiveServer) -> None:
    from kinopt.service.client import KinoptClient

    job_id = _finished_job(live.url)
    full = _events(live.url, job_id)
    last = full[-1]["seq"]
    assert full[-1]["data"]["state"] == "cancelled"
    for cursor, expect in ((last, []), (last + 7, []), (last - 1, full[-1:]), (0, full)):
        assert _events(live.url, job_id, {"Last-Event-ID": str(cursor)}) == expect, cursor
    # The SDK resumes like that after a dropped connection: at the last event, it ends at once too.
    with KinoptClient(live.url, max_retries=0) as kc:
        assert list(kc.events(job_id, after=last)) == []


@pytest.mark.parametrize("value", ["abc", "-3", str(2**63 + 5), "12.0"])
def test_a_malformed_last_event_id_is_a_422(live: LiveServer, value: str) -> None:
    job_id = _finished_job(live.url)
    r = httpx.get(f"{live.url}/v1/jobs/{job_id}/events", headers={"Last-Event-ID": value}, timeout=10.0)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == "Last-Event-ID"
    r = httpx.get(f"{live.url}/v1/jobs/{job_id}/events", params={"after": 2**63}, timeout=10.0)
    assert r.status_code == 422 and r.json()["error"]["field"] == "after"
    assert "Exception in ASGI application" not in live.log_path.read_text()
