"""POST /v1/plans/{id}/strike through a live server and the SDK; a re-solve waits in the plans' queue."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import pytest

from kinopt.planning.format import StartModel
from kinopt.service.client import ApiError, KinoptClient
from kinopt.service.models import JobModel
from tests.conftest import lab_request
from tests.service.conftest import LiveServer, wait_state, walled_request

ROPE = Path(__file__).resolve().parents[2] / "examples" / "rope_lab.json"


@pytest.fixture(scope="module")
def rope_job(live: LiveServer) -> JobModel:
    raw = json.loads(ROPE.read_text())
    raw["options"]["budget_s"] = 60.0
    with KinoptClient(live.url) as kc:
        job = kc.wait(kc.submit(raw).id, timeout_s=180)
    assert job.state == "succeeded" and job.result is not None and job.result.contingency is not None
    return job


def _off_plan(job: JobModel) -> dict[str, Any]:
    """A measured state near the crossing, off the plan."""
    assert job.result is not None and job.result.contingency is not None
    xc = job.result.contingency.crossing_state
    return {"position": [xc[0] + 0.1, xc[1] + 0.1, xc[2]], "yaw": xc[3], "pitch": xc[4], "speed": 0.5}


def _metric(url: str, name: str) -> float:
    """The sum of the /metrics samples whose name with labels starts with ``name`` (0 if none yet)."""
    lines = httpx.get(f"{url}/metrics", timeout=5.0).text.splitlines()
    return sum(float(line.split()[-1]) for line in lines if line.startswith(name))


def test_the_rope_plan_says_how_its_contingency_was_solved(live: LiveServer, rope_job: JobModel) -> None:
    """The example's request leaves ``contingency_method`` at its default: the staged solve answers, verified,
    and the answer says so; asked for the coupled NLP, the server solves that."""
    c = rope_job.result.contingency if rope_job.result else None
    assert c is not None and c.verified and c.method == "staged", c
    assert c.solver_status.startswith("staged: ")
    raw = json.loads(ROPE.read_text())
    raw["options"].update(budget_s=60.0, contingency_method="coupled")
    with KinoptClient(live.url) as kc:
        job = kc.wait(kc.submit(raw).id, timeout_s=180)
    assert job.result is not None and job.result.contingency is not None
    assert job.result.contingency.method == "coupled" and job.result.contingency.verified
    # The staged plan arrives no later on the intact branch (it brakes exactly at accel_max).
    assert c.branches[0].arrival_s <= job.result.contingency.branches[0].arrival_s + 1e-6


def test_strike_returns_the_matching_branch_or_resolves(live: LiveServer, rope_job: JobModel) -> None:
    job = rope_job
    assert job.result is not None and job.result.contingency is not None
    with KinoptClient(live.url) as kc:
        branches = {b.sign: b for b in job.result.contingency.branches}
        for sign in (1, -1):
            ans = kc.strike(job.id, sign)
            assert ans.source == "stored" and ans.sign == sign and ans.certificate.passed
            assert ans.trajectory.states == branches[sign].trajectory.states
        state = StartModel.model_validate(_off_plan(job))
        ans = kc.strike(job.id, -1, state=state, time_s=job.result.contingency.crossing_time_s)
        assert ans.source == "resolved" and ans.certificate.passed, ans.certificate.reason
        assert ans.trajectory.states[0][:3] == pytest.approx(list(state.position))

        plain = kc.wait(kc.submit(lab_request()).id, timeout_s=180)
        with pytest.raises(ApiError) as err:
            kc.strike(plain.id, 1)
        assert (err.value.status, err.value.code) == (409, "no_contingency")
        with pytest.raises(ApiError) as err:
            kc.strike("no-such-plan", 1)
        assert err.value.status == 404
    r = httpx.post(f"{live.url}/v1/plans/{job.id}/strike", json={"sign": 2}, timeout=10)
    assert r.status_code == 422 and r.json()["error"]["field"] == "sign"


def test_a_resolve_waits_in_the_queue_stored_branches_do_not(live: LiveServer, rope_job: JobModel) -> None:
    url, strike = live.url, f"{live.url}/v1/plans/{rope_job.id}/strike"
    resolve = {"sign": 1, "state": _off_plan(rope_job)}
    rejected = 'kinopt_rejected_total{code="queue_full"} '
    resolved = 'kinopt_plans_total{kind="strike",'
    rejected_before, resolved_before = _metric(url, rejected), _metric(url, resolved)
    # The live server has one worker and room for two waiting plans: one running job and two queued fill it.
    ids = [httpx.post(f"{url}/v1/jobs", json=walled_request(30.0), timeout=10.0).json()["id"]]
    try:
        wait_state(url, ids[0], {"running"})
        for _ in range(2):
            r = httpx.post(f"{url}/v1/jobs", json=walled_request(30.0), timeout=10.0)
            assert r.status_code == 202 and r.json()["state"] == "queued", r.text
            ids.append(r.json()["id"])
        r = httpx.post(strike, json=resolve, timeout=10.0)
        assert r.status_code == 429, r.text
        assert r.json()["error"]["code"] == "queue_full" and int(r.headers["retry-after"]) >= 1
        assert _metric(url, rejected) == rejected_before + 1
        stored = httpx.post(strike, json={"sign": 1}, timeout=10.0)  # no worker needed: answered at once
        assert stored.status_code == 200 and stored.json()["source"] == "stored"
    finally:
        for job_id in reversed(ids):
            r = httpx.post(f"{url}/v1/jobs/{job_id}/cancel", timeout=10.0)
            assert r.json()["state"] == "cancelled"
    assert _metric(url, resolved) == resolved_before  # the refused re-solve never ran
    # With room again, the re-solve runs in the worker, through the job manager (which counts it).
    r = httpx.post(strike, json=resolve, timeout=120.0)
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["source"] == "resolved" and answer["certificate"]["passed"], answer["certificate"]["reason"]
    assert answer["trajectory"]["states"][0][:3] == pytest.approx(resolve["state"]["position"])
    status = answer["solver_status"]
    outcome = f'kinopt_plans_total{{kind="strike",outcome="{status}"}} '
    assert _metric(url, resolved) == resolved_before + 1 and _metric(url, outcome) >= 1.0
