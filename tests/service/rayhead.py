"""A real local Ray cluster for the Ray executor's tests: ``ray start --head --block`` with 2 CPUs on
127.0.0.1, in its own process group and temporary directory, stopped (that group killed) at the end; never
``ray stop``, which would end every Ray process on the machine.

Ray 2.61 requires token authentication on every cluster (``RAY_AUTH_MODE=token``, the default there; 2.59 on
local ones): the head gets a fresh token, and so does every client of it while it runs, through
``RAY_AUTH_TOKEN`` in this process's environment (the test's own ``ray.init`` and the servers it starts inherit
it); the environment is restored when the head stops."""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from tests.service.pgserver import free_port

START_TIMEOUT_S = 90.0


class RayHead:
    def __init__(self, num_cpus: int = 2) -> None:
        ray_cli = Path(sys.executable).parent / "ray"
        if not ray_cli.exists():
            pytest.skip("ray is not installed: pip install 'kinopt[ray]'")
        self.cli = ray_cli
        self.num_cpus = num_cpus
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.tmp = Path(tempfile.mkdtemp(prefix="kr-"))  # short: Ray's socket paths must stay short
        self.proc: subprocess.Popen[bytes] | None = None
        self._saved_env: dict[str, str | None] = {}

    def _authenticate(self) -> None:
        """This process (and what it starts) speaks to the head with its token."""
        auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
        self._saved_env = {k: os.environ.get(k) for k in auth}
        os.environ.update(auth)

    def start(self) -> RayHead:
        self._authenticate()
        env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
        log = (self.tmp / "head.log").open("ab")
        self.proc = subprocess.Popen(
            [
                str(self.cli),
                "start",
                "--head",
                "--block",
                f"--port={self.port}",
                "--node-ip-address=127.0.0.1",
                f"--num-cpus={self.num_cpus}",
                "--include-dashboard=false",
                "--disable-usage-stats",
                f"--temp-dir={self.tmp}",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        probe = [
            sys.executable,
            "-c",
            f"import ray; ray.init(address='{self.address}', logging_level='ERROR'); ray.shutdown()",
        ]
        while subprocess.run(probe, capture_output=True, timeout=60).returncode != 0:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                text = (self.tmp / "head.log").read_text(errors="replace")[-3000:]  # before stop() removes it
                self.stop()
                pytest.fail(f"the Ray head did not start: {text}")
            time.sleep(0.5)
        return self

    def stop(self) -> None:
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=20)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc = None
        shutil.rmtree(self.tmp, ignore_errors=True)
        for k, v in self._saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        self._saved_env = {}
