"""`kinopt serve` as a real uvicorn process on a free port: health, one real plan, clean shutdown."""

from __future__ import annotations

import signal
import time
from typing import Any

import httpx

from tests.conftest import lab_request
from tests.service.conftest import group_alive


def test_served_health_plan_and_clean_shutdown(make_server: Any) -> None:
    server = make_server(workers=1).start()
    r = httpx.get(f"{server.url}/healthz", timeout=5.0)
    assert r.status_code == 200
    assert r.json() == {"status": "ok"}

    r = httpx.post(f"{server.url}/v1/plan", json=lab_request(), timeout=60.0)
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["status"] == "optimal", answer["reason"]
    assert answer["certificate"]["passed"] is True
    assert answer["duration_s"] >= answer["lower_bound_s"] > 0.0

    bad = lab_request()
    bad["start"]["position"] = [2.5, 2.0, 1.0]  # inside pillar-a
    r = httpx.post(f"{server.url}/v1/plan", json=bad, timeout=30.0)
    assert r.status_code == 422
    err = r.json()["error"]
    assert (err["code"], err["field"]) == ("start_in_collision", "start.position")

    # SIGTERM must stop uvicorn and its planning workers.
    pid = server.proc.pid
    t0 = time.monotonic()
    code = server.stop(signal.SIGTERM)
    # uvicorn shuts down gracefully, then re-raises the captured SIGTERM (exit -15); 0 is fine as well.
    assert code in (0, -signal.SIGTERM), server.log_text()
    assert time.monotonic() - t0 < 10.0
    assert not group_alive(pid), "planning workers outlived the server"
    log = server.log_path.read_text()
    assert "Application shutdown complete" in log
    assert "kinopt stopped" in log
