"""POST /v1/plans/{id}/strike through a live server and the SDK."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from kinopt.planning.format import StartModel
from kinopt.service.client import ApiError, KinoptClient
from tests.conftest import lab_request
from tests.service.conftest import LiveServer

ROPE = Path(__file__).resolve().parents[2] / "examples" / "rope_lab.json"


def test_strike_returns_the_matching_branch_or_resolves(live: LiveServer) -> None:
    raw = json.loads(ROPE.read_text())
    raw["options"]["budget_s"] = 60.0
    with KinoptClient(live.url) as kc:
        job = kc.wait(kc.submit(raw).id, timeout_s=180)
        assert job.state == "succeeded" and job.result is not None and job.result.contingency is not None
        branches = {b.sign: b for b in job.result.contingency.branches}
        for sign in (1, -1):
            ans = kc.strike(job.id, sign)
            assert ans.source == "stored" and ans.sign == sign and ans.certificate.passed
            assert ans.trajectory.states == branches[sign].trajectory.states
        xc = job.result.contingency.crossing_state
        state = StartModel(position=(xc[0] + 0.1, xc[1] + 0.1, xc[2]), yaw=xc[3], pitch=xc[4], speed=0.5)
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
