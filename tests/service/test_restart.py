"""A restart loses no accepted job: after a crash (SIGKILL of the server and its workers) and after a graceful
stop (SIGTERM), jobs left queued or running are run again; after too many crashes, failed as ``interrupted``."""

from __future__ import annotations

import signal
import threading
import time
from typing import Any

import httpx
import pytest

from tests.conftest import lab_request
from tests.service.conftest import wait_event, wait_state, walled_request

TERMINAL = {"succeeded", "failed", "cancelled"}


def _submit(url: str, body: dict[str, Any]) -> str:
    r = httpx.post(f"{url}/v1/jobs", json=body, timeout=10.0)
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def test_restart_mid_job_loses_nothing(make_server: Any) -> None:
    srv = make_server(workers=1).start()
    long_id = _submit(srv.url, walled_request(8.0))  # runs 8 s, answers no_solution
    lab_id = _submit(srv.url, lab_request())  # waits behind it
    wait_event(srv.url, long_id, "stage_started", "seed")
    assert httpx.get(f"{srv.url}/v1/jobs/{long_id}", timeout=10.0).json()["state"] == "running"

    # 1. crash: the server and its workers die at once; the database says "running" and "queued"
    srv.stop(signal.SIGKILL)
    srv.start()
    long_job = wait_state(srv.url, long_id, TERMINAL, timeout_s=90)
    lab_job = wait_state(srv.url, lab_id, TERMINAL, timeout_s=90)
    assert long_job["state"] == "succeeded" and long_job["plan_status"] == "no_solution"
    assert long_job["attempts"] == 2  # the crashed attempt counts
    assert lab_job["state"] == "succeeded" and lab_job["plan_status"] == "optimal"
    assert lab_job["attempts"] == 1
    events = httpx.get(f"{srv.url}/v1/jobs/{long_id}/events", timeout=30.0).text
    assert '"reason":"server restart"' in events  # the re-queue is in the job's log
    assert "recovered jobs left by the previous run: 1 re-queued" in srv.log_path.read_text()

    # 2. graceful stop while a job runs: it is re-queued without spending an attempt
    graceful_id = _submit(srv.url, walled_request(8.0))
    wait_event(srv.url, graceful_id, "stage_started", "seed")
    assert httpx.get(f"{srv.url}/v1/jobs/{graceful_id}", timeout=10.0).json()["state"] == "running"
    assert srv.stop(signal.SIGTERM) in (0, -signal.SIGTERM)
    srv.start()
    job = wait_state(srv.url, graceful_id, TERMINAL, timeout_s=90)
    assert job["state"] == "succeeded" and job["attempts"] == 1
    # The stop is no end of the job: its log has one final event, the answer's, never a "cancelled" one.
    log_text = httpx.get(f"{srv.url}/v1/jobs/{graceful_id}/events", timeout=30.0).text
    assert log_text.count("event: final") == 1 and '"status":"cancelled"' not in log_text, log_text

    # every job accepted before the restarts is there and finished
    listed = httpx.get(f"{srv.url}/v1/jobs", params={"limit": 100}, timeout=10.0).json()["items"]
    assert {j["id"] for j in listed} == {long_id, lab_id, graceful_id}
    assert all(j["state"] == "succeeded" for j in listed)


def test_too_many_crashes_fail_as_interrupted(make_server: Any) -> None:
    srv = make_server(workers=1, KINOPT_MAX_ATTEMPTS="1").start()
    job_id = _submit(srv.url, walled_request(30.0))
    wait_state(srv.url, job_id, {"running"})
    srv.stop(signal.SIGKILL)
    srv.start()
    job = httpx.get(f"{srv.url}/v1/jobs/{job_id}", timeout=10.0).json()
    assert job["state"] == "failed"
    assert job["error"]["code"] == "interrupted"
    assert job["attempts"] == 1


def _in_progress(url: str) -> float:
    for line in httpx.get(f"{url}/metrics", timeout=10.0).text.splitlines():
        if line.startswith("kinopt_http_requests_in_progress "):
            return float(line.split()[1])
    raise AssertionError("no kinopt_http_requests_in_progress in /metrics")


def test_a_long_poll_open_at_a_graceful_stop_answers_with_the_job_as_it_is(make_server: Any) -> None:
    # Without the drain, uvicorn holds the poll until its graceful timeout, then cuts it off: a 500.
    srv = make_server(workers=1).start()
    job_id = _submit(srv.url, walled_request(30.0))
    wait_event(srv.url, job_id, "stage_started", "seed")
    answer: dict[str, Any] = {}

    def poll() -> None:
        try:
            answer["r"] = httpx.get(f"{srv.url}/v1/jobs/{job_id}", params={"wait_s": 50}, timeout=60.0)
        except httpx.TransportError as exc:
            answer["error"] = exc

    waiter = threading.Thread(target=poll)
    waiter.start()
    deadline = time.monotonic() + 30.0
    while _in_progress(srv.url) < 2:  # the poll and this /metrics request
        assert time.monotonic() < deadline, "the long poll never reached the server"
        time.sleep(0.01)
    assert srv.stop(signal.SIGTERM) in (0, -signal.SIGTERM)
    waiter.join(30.0)
    assert not waiter.is_alive() and "error" not in answer, answer
    r = answer["r"]
    assert r.status_code == 200, r.text
    assert r.json()["id"] == job_id and r.json()["state"] == "running"
    assert "Exception in ASGI application" not in srv.log_path.read_text()


def test_the_sdks_wait_rides_out_a_restart(make_server: Any) -> None:
    # No request retries at all (max_retries=0): only wait()'s own reconnection can carry it over the gap
    # between the old server's stop and the new one's start, which this test holds open until it has seen the
    # client still waiting.
    from kinopt.service.client import KinoptClient

    srv = make_server(workers=1).start()
    job_id = _submit(srv.url, walled_request(6.0))
    wait_event(srv.url, job_id, "stage_started", "seed")
    client = KinoptClient(srv.url, max_retries=0, timeout_s=10.0)
    outcome: dict[str, Any] = {}

    def waiter() -> None:
        try:
            outcome["job"] = client.wait(job_id, timeout_s=120.0)  # reconnects for RECONNECT_S (60 s)
        except Exception as exc:  # noqa: BLE001 (the test reports it)
            outcome["error"] = exc

    thread = threading.Thread(target=waiter, daemon=True)
    thread.start()
    assert srv.stop(signal.SIGTERM) in (0, -signal.SIGTERM)
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{srv.url}/healthz", timeout=2.0)  # down, and the client is polling a closed port
    thread.join(timeout=2.0)
    assert thread.is_alive(), outcome  # still waiting, not failed on the first refused connection
    srv.start()
    thread.join(timeout=120.0)
    assert "error" not in outcome, outcome
    job = outcome["job"]
    assert job.state == "succeeded" and job.id == job_id
