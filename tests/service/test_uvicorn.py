"""`kinopt serve` as a real uvicorn process on a free port: health, one real plan, clean shutdown."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.conftest import lab_request

REPO = Path(__file__).resolve().parents[2]
STARTUP_TIMEOUT_S = 60.0
SHUTDOWN_TIMEOUT_S = 15.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


class Server:
    def __init__(self, proc: subprocess.Popen[bytes], url: str, log: Path) -> None:
        self.proc, self.url, self.log = proc, url, log

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")[-4000:]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    port = _free_port()
    log = tmp_path_factory.mktemp("uvicorn") / "server.log"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env.pop("KINOPT_WORKERS", None)
    env.pop("KINOPT_MAX_SYNC_BUDGET_S", None)
    with log.open("wb") as out:
        # Own process group (session): the teardown can reach the spawned planning workers too.
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", "1"],
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    srv = Server(proc, f"http://127.0.0.1:{port}", log)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"server exited with {proc.returncode} during startup:\n{srv.log_text()}")
            try:
                if httpx.get(f"{srv.url}/healthz", timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"server not healthy after {STARTUP_TIMEOUT_S} s:\n{srv.log_text()}")
            time.sleep(0.25)
        yield srv
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=SHUTDOWN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=SHUTDOWN_TIMEOUT_S)
        if _group_alive(proc.pid):  # leftover planning workers of this server only
            os.killpg(proc.pid, signal.SIGKILL)


def test_served_health_and_plan(server: Server) -> None:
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


def test_served_shutdown_is_clean(server: Server) -> None:
    # Runs after the plan test (same module fixture): SIGTERM must stop uvicorn and its planning workers.
    server.proc.terminate()
    try:
        code = server.proc.wait(timeout=SHUTDOWN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"server ignored SIGTERM for {SHUTDOWN_TIMEOUT_S} s:\n{server.log_text()}")
    # uvicorn shuts down gracefully, then re-raises the captured SIGTERM (exit -15); 0 is fine as well.
    assert code in (0, -signal.SIGTERM), server.log_text()
    deadline = time.monotonic() + 5.0
    while _group_alive(server.proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _group_alive(server.proc.pid), "planning workers outlived the server"
    assert "Application shutdown complete" in server.log_text()
