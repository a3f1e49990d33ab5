"""POST /v1/plans/{id}/replan through a live server and the SDK: continuity, chaining, escape, errors."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from kinopt.planning.format import StartModel, TrajectoryModel
from kinopt.service.client import ApiError, KinoptClient
from tests.conftest import walker_request
from tests.service.conftest import LiveServer


def state_at(traj: TrajectoryModel, t: float) -> StartModel:
    times = np.asarray(traj.times)
    x = np.array([np.interp(t, times, np.asarray(traj.states)[:, j]) for j in range(6)])
    return StartModel(position=(x[0], x[1], x[2]), yaw=x[3], pitch=x[4], speed=x[5])


def test_replan_chain_and_escape_over_http(live: LiveServer) -> None:
    turned = {
        "type": "sphere",
        "name": "walker",
        "radius": 0.4,
        "waypoints": [{"t": 2.0, "position": [3.0, 5.5, 1.5]}, {"t": 4.0, "position": [6.0, 3.0, 1.5]}],
    }
    with KinoptClient(live.url) as kc:
        job = kc.wait(kc.submit(walker_request()).id, timeout_s=180)
        assert job.state == "succeeded" and job.result is not None and job.result.trajectory is not None
        assert job.result.status == "optimal"
        first = job.result.trajectory
        ans = kc.replan(job.id, 2.0, state_at(first, 2.0), [turned], start_delay_s=0.4, deadline_s=20.0)
        assert ans.parent_id == job.id and ans.plan_id != job.id
        assert ans.start_time_s == pytest.approx(2.4, abs=0.02)
        assert ans.plan.status in ("optimal", "seed_only"), ans.plan.reason
        assert ans.prefix_certificate.collision_free
        assert ans.plan.start_time_s == ans.start_time_s
        new = ans.plan.trajectory
        assert new is not None
        # Continuous with the committed prefix.
        np.testing.assert_allclose(new.states[0], ans.prefix.states[-1], atol=1e-9)
        # The new plan avoids the walker's new path: it stands on the straight line at x = 6 from t = 4.
        times = ans.start_time_s + np.asarray(new.times)
        pos = np.asarray(new.states)[:, :3]
        walker = np.where(times[:, None] >= 4.0, [6.0, 3.0, 1.5], np.nan)
        late = times >= 4.0
        assert np.all(np.linalg.norm(pos[late] - walker[late], axis=1) > 0.4 + 0.2 - 1e-6)
        # The new plan is stored: it can be fetched, and replanned from in turn.
        stored = kc.get(ans.plan_id)
        assert stored.state == "succeeded" and stored.result is not None
        assert stored.result.start_time_s == pytest.approx(ans.start_time_s)
        again = kc.replan(ans.plan_id, 3.0, state_at(new, 3.0 - ans.start_time_s), None, deadline_s=20.0)
        assert again.parent_id == ans.plan_id and again.plan.status in ("optimal", "seed_only")
        assert again.start_time_s == pytest.approx(3.4, abs=0.02)

        # The goal is now blocked for 100 s: no plan to it exists, the answer is a verified escape.
        parked = {
            "type": "box",
            "name": "walker",
            "size": [1.2, 1.2, 1.2],
            "waypoints": [{"t": 0.0, "position": [9.0, 3.0, 1.5]}, {"t": 100.0, "position": [9.0, 3.0, 1.5]}],
        }
        esc = kc.replan(job.id, 1.0, state_at(first, 1.0), [parked], deadline_s=1.0, seed=2)
        assert esc.plan.status == "escape", esc.plan.reason
        assert esc.plan.certificate is not None and esc.plan.certificate.collision_free
        assert esc.plan.trajectory is not None and esc.plan.trajectory.states[-1][5] == pytest.approx(0.0)
        assert esc.plan.trajectory.times[-1] >= 2.0 - 1e-9

        with pytest.raises(ApiError) as err:
            kc.replan("no-such-plan", 1.0, state_at(first, 1.0))
        assert err.value.status == 404
        with pytest.raises(ApiError) as err:
            kc.replan(job.id, 500.0, state_at(first, 1.0))
        assert (err.value.status, err.value.field) == (422, "time_s")
    r = httpx.post(
        f"{live.url}/v1/plans/{job.id}/replan",
        json={"time_s": 1.0, "state": {"position": [1, 3, 1.5]}, "start_delay_s": -1},
        timeout=10,
    )
    assert r.status_code == 422 and r.json()["error"]["field"] == "start_delay_s"
    r = httpx.post(
        f"{live.url}/v1/plans/{job.id}/replan",
        json={
            "time_s": 1.0,
            "state": {"position": [1, 3, 1.5]},
            "moving_obstacles": [
                {"type": "sphere", "name": "x", "waypoints": [{"t": 0, "position": [1, 1, 1]}]}
            ],
        },
        timeout=10,
    )
    assert r.status_code == 422 and "moving_obstacles" in r.json()["error"]["field"]
