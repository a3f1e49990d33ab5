"""Jobs through a real uvicorn process: lifecycle, SSE order, cancel, back-pressure, pagination, metrics, logs,
and the 3-D viewer in headless chromium."""

from __future__ import annotations

import json
import time
from typing import Any

import httpx
import pytest

from kinopt.planning.format import PlanRequestModel
from tests.conftest import lab_request
from tests.service.conftest import LiveServer, check_viewer_page, wait_event, wait_state, walled_request

TERMINAL = {"succeeded", "failed", "cancelled"}
# The promise: a cancelled planner stops by itself or its worker is killed after cancel_grace_s (0.1 s). The
# rest is the executor noticing, the kill and the event's write, which on a loaded 2-core machine (CI builds
# the container beside the tests) took 0.3 s once; a planner that neither polls nor is killed runs the walled
# request's whole 30 s, so 1 s still tells the two apart.
CANCEL_BOUND_S = 1.0
HTTP_SLACK_S = 0.3  # the request's own way in and out, on a machine whose two cores may be shared


def _cancel(url: str, job_id: str) -> tuple[float, float]:
    """Cancel the job; (seconds until the server recorded the planner stopped, seconds until the answer).
    The stop time is the wall time of the job's ``cancelled`` state event, written when the worker reported
    the planner stopped or was killed."""
    t0 = time.time()
    r = httpx.post(f"{url}/v1/jobs/{job_id}/cancel", timeout=10.0)
    answered = time.time() - t0
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "cancelled"
    events = _sse_events(url, job_id)
    assert events[-1]["data"]["state"] == "cancelled"
    return events[-1]["wall_time"] - t0, answered


def _sse_events(
    url: str, job_id: str, headers: dict[str, str] | None = None, timeout_s: float = 90.0
) -> list[dict]:
    events = []
    with httpx.stream("GET", f"{url}/v1/jobs/{job_id}/events", headers=headers, timeout=timeout_s) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        ids = []
        for line in r.iter_lines():
            if line.startswith("id:"):
                ids.append(int(line[3:]))
            elif line.startswith("data:"):
                events.append(json.loads(line[5:]))
        assert ids == [e["seq"] for e in events]  # the SSE id is the event's seq
    return events


def _metric(url: str, name: str) -> float:
    """A sample of /metrics by its full name with labels (0 if not exported yet)."""
    for line in httpx.get(f"{url}/metrics", timeout=5.0).text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    return 0.0


def _busy(url: str) -> float:
    return _metric(url, "kinopt_workers_busy")


@pytest.fixture(scope="module")
def lab_job(live: LiveServer) -> dict[str, Any]:
    """A lab job, its live event stream (opened right after the 202) and its final document."""
    r = httpx.post(f"{live.url}/v1/jobs", json=lab_request(), timeout=10.0)
    assert r.status_code == 202, r.text
    accepted = r.json()
    events = _sse_events(live.url, accepted["id"])
    final = httpx.get(f"{live.url}/v1/jobs/{accepted['id']}", timeout=10.0).json()
    return {"response": r, "accepted": accepted, "events": events, "final": final}


def test_job_lifecycle(lab_job: dict[str, Any]) -> None:
    r, accepted, final = lab_job["response"], lab_job["accepted"], lab_job["final"]
    assert r.headers["location"] == f"/v1/jobs/{accepted['id']}"
    assert accepted["state"] in ("queued", "running")
    assert accepted["result"] is None
    assert accepted["request"] == PlanRequestModel.model_validate(lab_request()).model_dump(mode="json")

    assert final["state"] == "succeeded"
    assert final["plan_status"] == "optimal"
    assert final["attempts"] == 1
    assert final["error"] is None
    assert final["created_at"] <= final["started_at"] <= final["finished_at"]
    result = final["result"]
    assert result["status"] == "optimal"
    assert result["certificate"]["passed"] is True
    assert result["duration_s"] >= result["lower_bound_s"] > 0


def test_event_order(live: LiveServer, lab_job: dict[str, Any]) -> None:
    events = lab_job["events"]
    seqs = [e["seq"] for e in events]
    assert seqs == list(range(1, len(events) + 1))
    kinds = [(e["kind"], e["stage"]) for e in events]
    assert kinds[0] == ("state", "job") and events[0]["data"]["state"] == "queued"
    assert kinds[1] == ("state", "job") and events[1]["data"] == {"state": "running", "attempt": 1}
    assert kinds[-1] == ("state", "job")
    assert events[-1]["data"] == {"state": "succeeded", "plan_status": "optimal"}
    assert kinds[-2] == ("final", "plan") and events[-2]["data"]["status"] == "optimal"
    # every stage that finished started before, and nothing of the planner comes after "final"
    for i, (kind, stage) in enumerate(kinds):
        if kind == "stage_finished":
            assert ("stage_started", stage) in kinds[:i], (stage, kinds[:i])
        if kind == "ocp_iteration":
            assert ("stage_started", "ocp") in kinds[:i]
    for stage in ("lower_bound", "ocp"):
        assert ("stage_started", stage) in kinds and ("stage_finished", stage) in kinds
    assert any(k == "ocp_iteration" for k, _ in kinds)
    times = [e["wall_time"] for e in events]
    assert times == sorted(times)

    # The log replays identically after the fact, and resumes after Last-Event-ID.
    job_id = lab_job["accepted"]["id"]
    assert _sse_events(live.url, job_id) == events
    assert _sse_events(live.url, job_id, headers={"Last-Event-ID": str(len(events) - 2)}) == events[-2:]


def test_cancel_stops_a_long_job(live: LiveServer) -> None:
    r = httpx.post(f"{live.url}/v1/jobs", json=walled_request(30.0), timeout=10.0)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    # The worker sends this event as the sampler starts: from here it samples (and polls the cancel flag)
    # until its 30 s budget runs out.
    wait_event(live.url, job_id, "stage_started", "seed")
    stopped_s, answered_s = _cancel(live.url, job_id)
    assert stopped_s < CANCEL_BOUND_S, stopped_s
    assert answered_s < CANCEL_BOUND_S + HTTP_SLACK_S, answered_s
    assert _busy(live.url) == 0.0  # the worker is free: the planner has stopped
    # cancelling again is a no-op
    again = httpx.post(f"{live.url}/v1/jobs/{job_id}/cancel", timeout=10.0)
    assert again.status_code == 200 and again.json()["state"] == "cancelled"


def test_cancel_early_is_as_fast(live: LiveServer) -> None:
    # Right after it starts the planner may be in a stage that does not poll the flag: the worker is then
    # killed after the grace and replaced, so the bound holds all the same.
    r = httpx.post(f"{live.url}/v1/jobs", json=walled_request(30.0), timeout=10.0)
    job_id = r.json()["id"]
    wait_state(live.url, job_id, {"running"})
    stopped_s, answered_s = _cancel(live.url, job_id)
    assert stopped_s < CANCEL_BOUND_S, stopped_s
    assert answered_s < CANCEL_BOUND_S + HTTP_SLACK_S, answered_s
    assert _busy(live.url) == 0.0


def test_cancel_finished_job_is_a_conflict(live: LiveServer, lab_job: dict[str, Any]) -> None:
    r = httpx.post(f"{live.url}/v1/jobs/{lab_job['accepted']['id']}/cancel", timeout=10.0)
    assert r.status_code == 409
    assert r.json()["error"]["code"] == "job_finished"


def test_delete_removes_a_finished_job_and_cancels_an_active_one_deprecated(live: LiveServer) -> None:
    url = live.url
    job_id = httpx.post(f"{url}/v1/jobs", json=walled_request(30.0), timeout=10.0).json()["id"]
    wait_state(url, job_id, {"running"})
    # Old clients cancel with DELETE: still done, once more, with the deprecation said in the headers.
    r = httpx.delete(f"{url}/v1/jobs/{job_id}", timeout=10.0)
    assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
    assert r.headers["deprecation"].startswith("@")
    assert r.headers["link"] == f'</v1/jobs/{job_id}/cancel>; rel="successor-version"'
    # On the finished job it deletes: 204, then the job and its events are gone.
    r = httpx.delete(f"{url}/v1/jobs/{job_id}", timeout=10.0)
    assert r.status_code == 204 and r.content == b""
    for path in ("", "/events", "/view"):
        assert httpx.get(f"{url}/v1/jobs/{job_id}{path}", timeout=10.0).status_code == 404
    assert httpx.delete(f"{url}/v1/jobs/{job_id}", timeout=10.0).status_code == 404


def test_unknown_job(live: LiveServer) -> None:
    for method, path in (
        ("GET", ""),
        ("DELETE", ""),
        ("POST", "/cancel"),
        ("GET", "/events"),
        ("GET", "/view"),
    ):
        r = httpx.request(method, f"{live.url}/v1/jobs/no-such-job{path}", timeout=10.0)
        assert r.status_code == 404, (method, path, r.text)
        assert r.json()["error"] == {"code": "not_found", "message": "no job no-such-job", "field": "job_id"}


def test_queue_full_is_429_with_retry_after(live: LiveServer) -> None:
    # One worker, at most two waiting: a running job plus two queued fill it.
    ids = []
    rejected = 'kinopt_rejected_total{code="queue_full"}'
    rejected_before = _metric(live.url, rejected)
    first = httpx.post(f"{live.url}/v1/jobs", json=walled_request(30.0), timeout=10.0).json()["id"]
    ids.append(first)
    wait_state(live.url, first, {"running"})
    for _ in range(2):
        r = httpx.post(f"{live.url}/v1/jobs", json=walled_request(30.0), timeout=10.0)
        assert r.status_code == 202, r.text
        assert r.json()["state"] == "queued"
        ids.append(r.json()["id"])
    try:
        for path in ("/v1/jobs", "/v1/plan"):
            body = lab_request()
            r = httpx.post(f"{live.url}{path}", json=body, timeout=10.0)
            assert r.status_code == 429, (path, r.text)
            assert r.json()["error"]["code"] == "queue_full"
            assert int(r.headers["retry-after"]) >= 1
        assert _metric(live.url, "kinopt_queue_depth") == 2.0
        assert _metric(live.url, rejected) == rejected_before + 2
    finally:
        for job_id in reversed(ids):
            r = httpx.post(f"{live.url}/v1/jobs/{job_id}/cancel", timeout=10.0)
            assert r.json()["state"] == "cancelled"
    # queued jobs were cancelled without ever running
    for job_id in ids[1:]:
        job = httpx.get(f"{live.url}/v1/jobs/{job_id}", timeout=10.0).json()
        assert job["attempts"] == 0 and job["started_at"] is None


def test_list_pagination(live: LiveServer, lab_job: dict[str, Any]) -> None:
    everything = httpx.get(f"{live.url}/v1/jobs", params={"limit": 100}, timeout=10.0).json()
    assert everything["next_cursor"] is None
    all_ids = [j["id"] for j in everything["items"]]
    assert len(all_ids) >= 3 and lab_job["accepted"]["id"] in all_ids
    created = [j["created_at"] for j in everything["items"]]
    assert created == sorted(created, reverse=True)  # newest first
    assert "result" not in everything["items"][0] and "request" not in everything["items"][0]

    paged, cursor = [], None
    while True:
        params: dict[str, Any] = {"limit": 2}
        if cursor:
            params["cursor"] = cursor
        page = httpx.get(f"{live.url}/v1/jobs", params=params, timeout=10.0).json()
        assert len(page["items"]) <= 2
        paged += [j["id"] for j in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert paged == all_ids

    cancelled = httpx.get(
        f"{live.url}/v1/jobs", params={"state": "cancelled", "limit": 100}, timeout=10.0
    ).json()
    assert cancelled["items"] and all(j["state"] == "cancelled" for j in cancelled["items"])

    for params, field in (
        ({"cursor": "abc"}, "cursor"),
        ({"limit": 0}, "limit"),
        ({"state": "done"}, "state"),
    ):
        r = httpx.get(f"{live.url}/v1/jobs", params=params, timeout=10.0)
        assert r.status_code == 422, r.text
        assert r.json()["error"]["field"] == field


def test_metrics_after_jobs(live: LiveServer, lab_job: dict[str, Any]) -> None:
    r = httpx.get(f"{live.url}/metrics", timeout=5.0)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert 'kinopt_http_requests_total{method="POST",route="/v1/jobs",status="202"}' in text
    assert 'kinopt_http_request_duration_seconds_count{method="GET",route="/v1/jobs/{job_id}"}' in text
    assert 'kinopt_jobs_finished_total{state="succeeded"}' in text
    assert 'kinopt_plans_total{kind="job",outcome="optimal"}' in text
    for stage in ("lower_bound", "ocp_solve", "total"):
        assert f'kinopt_stage_duration_seconds_count{{stage="{stage}"}}' in text
    assert "kinopt_workers 1.0" in text
    assert "kinopt_cancel_latency_seconds_count" in text


def test_structured_logs_carry_request_and_job_ids(live: LiveServer, lab_job: dict[str, Any]) -> None:
    r = httpx.get(f"{live.url}/healthz", headers={"X-Request-ID": "probe-42"}, timeout=5.0)
    assert r.headers["x-request-id"] == "probe-42"
    assert len(httpx.get(f"{live.url}/healthz", timeout=5.0).headers["x-request-id"]) == 32  # generated
    job_id = lab_job["accepted"]["id"]
    # The server writes its log lines asynchronously to the file: read until the probe's access line is in.
    records = _log_records(live, lambda rec: rec.get("request_id") == "probe-42")
    assert all({"ts", "level", "logger", "msg", "request_id", "job_id"} <= set(rec) for rec in records)
    access = [rec for rec in records if rec["logger"] == "kinopt.access" and rec["request_id"] == "probe-42"]
    assert access and access[0]["route"] == "/healthz" and access[0]["status"] == 200
    job_lines = [rec for rec in records if rec["job_id"] == job_id]
    loggers = {rec["logger"] for rec in job_lines}
    assert "kinopt.service.jobs" in loggers  # the server's view of the job
    assert loggers - {"kinopt.service.jobs"}, loggers  # and the planner's own lines, from the worker process
    accepted = [rec for rec in job_lines if rec["msg"].startswith("job accepted")]
    assert accepted and accepted[0]["request_id"] is not None


def _log_records(live: LiveServer, until: Any, timeout_s: float = 30.0) -> list[dict[str, Any]]:
    """The server log's JSON records, re-read until one satisfies ``until`` (bounded by a deadline)."""
    deadline = time.monotonic() + timeout_s
    while True:
        records = []
        for line in live.log_path.read_text().splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        if any(until(rec) for rec in records):
            return records
        assert time.monotonic() < deadline, live.log_text()
        time.sleep(0.05)


def test_viewer_route_in_chromium(live: LiveServer, lab_job: dict[str, Any]) -> None:
    job_id = lab_job["accepted"]["id"]
    r = httpx.get(f"{live.url}/v1/jobs/{job_id}/view", timeout=30.0)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert "plotly.js v" in r.text[:20_000]  # inline; check_viewer_page asserts the page fetches nothing
    # room, 6 obstacles, goal, start, trajectory, vehicle, and the seed when the plan searched for one (the
    # lab's guide answer is within seed_skip_gap of its bound: none)
    seeded = lab_job["final"]["result"]["seed"] is not None
    info = check_viewer_page(f"{live.url}/v1/jobs/{job_id}/view", expect_traces=11 + seeded)
    assert info["frames"] >= 50
    assert info["sliders"] == 1
    final = lab_job["final"]["result"]["trajectory"]["states"][-1]
    assert info["vehicle_at_end"] == pytest.approx(final[:3], abs=1e-6)
    assert "succeeded" in info["title"]


def test_docs_render_offline_in_chromium(live: LiveServer) -> None:
    # Swagger UI from the server alone (the lab may have no internet), under the page's own policy: every
    # request the page makes goes to the server, and nothing logs an error (a policy violation would).
    from playwright.sync_api import sync_playwright

    from tests.service.conftest import CHROMIUM, CHROMIUM_ARGS, require_chromium

    require_chromium()
    errors: list[str] = []
    requests: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(f"{live.url}/docs", wait_until="load", timeout=60_000)
            page.wait_for_selector(".swagger-ui .opblock-summary-path", timeout=30_000)
            paths = page.eval_on_selector_all(
                ".swagger-ui .opblock-summary-path", "nodes => nodes.map(n => n.textContent)"
            )
        finally:
            browser.close()
    assert not errors, errors
    assert requests and all(r.startswith(live.url) or r.startswith("data:") for r in requests), requests
    assert any("/v1/jobs/{job_id}/cancel" in path for path in paths), paths
