"""Live servers for the service tests: ``kinopt serve`` as a real uvicorn process on a free port, each with its
own SQLite file, stopped (and its planning workers with it) at the end."""

from __future__ import annotations

import copy
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import lab_request
from tests.service.pgserver import PostgresServer

REPO = Path(__file__).resolve().parents[2]
STARTUP_TIMEOUT_S = 60.0
SHUTDOWN_TIMEOUT_S = 15.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def walled_request(budget_s: float = 20.0) -> dict[str, Any]:
    """The lab with a wall across the whole room between start and goal: no seed exists, so the planner
    samples for the whole budget (a long job that answers ``no_solution``, or stops when cancelled)."""
    body = copy.deepcopy(lab_request())
    body["scene"]["obstacles"].append(
        {"type": "box", "name": "wall", "center": [4.3, 3.0, 1.5], "size": [0.2, 6.0, 3.0]}
    )
    body["options"]["budget_s"] = budget_s
    return body


class LiveServer:
    """One ``kinopt serve`` process (own process group, so its workers can be reached too)."""

    def __init__(self, db_path: Path, log_path: Path, workers: int = 1, **env: str) -> None:
        self.db_path, self.log_path, self.workers, self.extra_env = db_path, log_path, workers, env
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, **env: str) -> LiveServer:
        full = dict(os.environ)
        full["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [full.get("PYTHONPATH")])])
        for key in list(full):
            if key.startswith("KINOPT_"):
                del full[key]
        full.update({"KINOPT_DB_PATH": str(self.db_path), "KINOPT_LOG_LEVEL": "INFO"})
        full.update(self.extra_env)
        full.update(env)
        with self.log_path.open("ab") as out:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "kinopt.service.cli",
                    "serve",
                    "--port",
                    str(self.port),
                    "--workers",
                    str(self.workers),
                ],
                cwd=REPO,
                env=full,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"server exited with {self.proc.returncode} during startup:\n{self.log_text()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"server not healthy after {STARTUP_TIMEOUT_S} s:\n{self.log_text()}")
            time.sleep(0.1)
        return self

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")[-6000:]

    def stop(self, sig: int = signal.SIGTERM) -> int | None:
        """Stop the server: SIGTERM (graceful) or SIGKILL of the whole group (a crash). Returns the exit code."""
        proc = self.proc
        if proc is None:
            return None
        code: int | None = None
        if sig == signal.SIGKILL:
            if group_alive(proc.pid):
                os.killpg(proc.pid, signal.SIGKILL)
            code = proc.wait(timeout=SHUTDOWN_TIMEOUT_S)
        elif proc.poll() is None:
            proc.send_signal(sig)
            try:
                code = proc.wait(timeout=SHUTDOWN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait(timeout=SHUTDOWN_TIMEOUT_S)
        else:
            code = proc.returncode
        deadline = time.monotonic() + 5.0
        while group_alive(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        if group_alive(proc.pid):  # leftover planning workers of this server only
            os.killpg(proc.pid, signal.SIGKILL)
        self.proc = None
        return code


@pytest.fixture
def make_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """Factory of live servers, all stopped at the end of the test."""
    servers: list[LiveServer] = []

    def make(workers: int = 1, db_path: Path | None = None, **env: str) -> LiveServer:
        d = tmp_path_factory.mktemp("server")
        srv = LiveServer(db_path or d / "jobs.db", d / "server.log", workers, **env)
        servers.append(srv)
        return srv

    yield make
    for srv in servers:
        srv.stop()


def wait_state(
    url: str, job_id: str, states: set[str], timeout_s: float = 60.0, headers: dict | None = None
) -> dict:
    """Poll a job until its state is one of ``states``."""
    deadline = time.monotonic() + timeout_s
    while True:
        job = httpx.get(f"{url}/v1/jobs/{job_id}", timeout=10.0, headers=headers).json()
        if job["state"] in states:
            return dict(job)
        if time.monotonic() > deadline:
            pytest.fail(f"job {job_id} still {job['state']} after {timeout_s} s")
        time.sleep(0.05)


def wait_event(url: str, job_id: str, kind: str, stage: str | None = None, timeout_s: float = 60.0) -> None:
    """Follow the SSE stream until an event of ``kind`` (and ``stage``) arrives."""
    import json

    with httpx.stream("GET", f"{url}/v1/jobs/{job_id}/events", timeout=timeout_s) as r:
        for line in r.iter_lines():
            if line.startswith("data:"):
                ev = json.loads(line[5:])
                if ev["kind"] == kind and (stage is None or ev["stage"] == stage):
                    return
    pytest.fail(f"no {kind} event for job {job_id}")


@pytest.fixture(scope="session")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """The shared live server of the job tests: one worker, at most 2 plans waiting."""
    d = tmp_path_factory.mktemp("live")
    srv = LiveServer(
        d / "jobs.db", d / "server.log", workers=1, KINOPT_MAX_QUEUE="2", KINOPT_MAX_JOB_BUDGET_S="60"
    )
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """One real PostgreSQL server for the session (skipped, or failed under KINOPT_REQUIRE_POSTGRES=1, when
    its binaries are missing)."""
    server = PostgresServer().start()
    yield server
    server.stop()


@pytest.fixture
def pg_url(postgres_server: PostgresServer) -> str:
    """A fresh empty database on the session's PostgreSQL server."""
    return postgres_server.new_database()


CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def require_chromium() -> None:
    """Skip without Debian's chromium, unless KINOPT_REQUIRE_BROWSER=1 (set by .ci/run) makes that a failure."""
    if CHROMIUM.exists():
        return
    if os.environ.get("KINOPT_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{CHROMIUM} is missing and KINOPT_REQUIRE_BROWSER=1")
    pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")


def check_viewer_page(
    url: str, expect_traces: int, serve: tuple[str, dict[str, str]] | None = None
) -> dict[str, Any]:
    """Open ``url`` in headless chromium: the plotly figure must draw (a WebGL canvas, the expected traces, a
    time slider), moving the slider must redraw, and the page must log no errors (a Content-Security-Policy
    violation is one) and fetch nothing else. ``serve``: answer ``url`` with this page and these headers
    (the browser applies them as if a server had sent them)."""
    from playwright.sync_api import sync_playwright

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
            if serve is not None:
                body, headers = serve
                page.route(url, lambda route: route.fulfill(status=200, body=body, headers=headers))
            page.goto(url, wait_until="load", timeout=60_000)
            page.wait_for_selector("#kinopt-view .gl-container canvas", timeout=30_000)
            info = page.evaluate(
                """() => {
                    const gd = document.getElementById('kinopt-view');
                    return {
                        traces: gd._fullData.length,
                        frames: (gd._transitionData && gd._transitionData._frames || []).length,
                        sliders: document.querySelectorAll('#kinopt-view .slider-container').length,
                        canvas: document.querySelectorAll('#kinopt-view .gl-container canvas').length,
                        title: (gd.layout.title && gd.layout.title.text) || '',
                    };
                }"""
            )
            if info["frames"]:
                last = page.evaluate(
                    """async () => {
                        const gd = document.getElementById('kinopt-view');
                        const frames = gd._transitionData._frames;
                        const name = frames[frames.length - 1].name;
                        await Plotly.animate(gd, [name], {mode: 'immediate', frame: {duration: 0, redraw: true},
                                                           transition: {duration: 0}});
                        const tr = gd.data[gd.data.length - 1];
                        return [tr.x[0], tr.y[0], tr.z[0]];
                    }"""
                )
                info["vehicle_at_end"] = last
        finally:
            browser.close()
    assert not errors, errors
    assert info["traces"] == expect_traces, info
    assert info["canvas"] >= 1, info
    assert all(r == url or r.startswith(("data:", "blob:", "about:")) for r in requests), requests
    return dict(info)
