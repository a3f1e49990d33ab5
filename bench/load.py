"""Bounded load test of the HTTP service on loopback.

    python -m bench.load [--requests 200] [--concurrency 16] [--workers 2] [--mode jobs|sync]
                         [--single 10] [--url URL] [--request examples/lab.json] [--queue N] [--retries N]
                         [--client-nice N]

Without ``--url`` it starts its own ``kinopt serve`` on a free loopback port (fresh SQLite file, ``--workers``
planning processes, a queue long enough for every client) and stops it at the end. Phases:

1. warm-up: one plan per worker at once (each worker builds its NLP once);
2. single-plan time: ``--single`` plans one after another (seeds 0, 1, ...), client-side latency, measured
   before the load and again after it (the median of both is the reference);
3. load: ``--requests`` plans from ``--concurrency`` concurrent clients (the SDK's AsyncKinoptClient; seeds
   cycle like phase 2), as jobs (submit, then the SDK's ``wait``: long polls of the job) or synchronous plans;
4. audit: every accepted job must be listed and finished (no lost jobs).

Prints throughput, latency percentiles, errors and lost jobs, and the throughput against the ideal
``workers / median single-plan time``.
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from kinopt.service.client import ApiError, AsyncKinoptClient

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Outcome:
    """latency_s: client-side; plan_s: the planner's own wall time in its worker (answer's total_time_s)."""

    latency_s: float
    ok: bool
    detail: str
    job_id: str | None = None
    plan_s: float = 0.0


@dataclass
class Report:
    mode: str
    requests: int
    concurrency: int
    workers: int
    single_s: list[float]
    wall_s: float
    outcomes: list[Outcome] = field(default_factory=list)
    lost: int = 0
    single_plan_s: list[float] = field(default_factory=list)
    load_before: float = 0.0
    load_after: float = 0.0
    server_cpu_s: float | None = None  # the server process alone (not its workers), during the load phase
    client_cpu_s: float = 0.0  # this process, during the load phase
    queue_full: int = 0  # 429 answers the clients received (and retried after)
    queue_full_with_retry_after: int = 0
    client_nice: int = 0  # the load clients' niceness (--client-nice)

    def table(self) -> str:
        lat = np.array([o.latency_s for o in self.outcomes])
        errors = [o for o in self.outcomes if not o.ok]
        done = len(self.outcomes) - len(errors)
        throughput = done / self.wall_s
        single = statistics.median(self.single_s)
        ideal = self.workers / single
        rows = [
            ("mode", self.mode + (f" (load clients at nice {self.client_nice})" if self.client_nice else "")),
            (
                "requests / concurrent clients / workers",
                f"{self.requests} / {self.concurrency} / {self.workers}",
            ),
            (
                "median single-plan time (before + after)",
                f"{single:.3f} s (min {min(self.single_s):.3f}, max {max(self.single_s):.3f})",
            ),
            ("wall time", f"{self.wall_s:.1f} s"),
            ("throughput", f"{throughput:.3f} plans/s"),
            ("ideal (workers / median single)", f"{ideal:.3f} plans/s"),
            ("throughput / ideal", f"{100 * throughput / ideal:.1f} %"),
            ("latency p50 / p95 / p99", " / ".join(f"{np.percentile(lat, q):.2f} s" for q in (50, 95, 99))),
            ("latency max", f"{lat.max():.2f} s"),
            (
                "planner time per plan: alone / under load",
                f"{statistics.median(self.single_plan_s):.3f} s / "
                f"{statistics.median([o.plan_s for o in self.outcomes if o.ok] or [0.0]):.3f} s (medians)",
            ),
            (
                "worker occupancy (planner time / workers x wall)",
                f"{100 * sum(o.plan_s for o in self.outcomes) / (self.workers * self.wall_s):.1f} %",
            ),
            (
                "service CPU per plan: server process / load client",
                (
                    f"{1000 * self.server_cpu_s / len(self.outcomes):.1f} ms"
                    if self.server_cpu_s is not None
                    else "n/a"
                )
                + f" / {1000 * self.client_cpu_s / len(self.outcomes):.1f} ms",
            ),
            ("machine load average before / after", f"{self.load_before:.2f} / {self.load_after:.2f}"),
            ("errors", f"{len(errors)}" + (f" ({errors[0].detail})" if errors else "")),
            ("lost jobs", str(self.lost) if self.mode == "jobs" else "n/a"),
            ("429 answers (with Retry-After)", f"{self.queue_full} ({self.queue_full_with_retry_after})"),
        ]
        width = max(len(k) for k, _ in rows)
        lines = [f"| {'figure':<{width}} | value |", f"|{'-' * (width + 2)}|-------|"]
        lines += [f"| {k:<{width}} | {v} |" for k, v in rows]
        return "\n".join(lines)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(workers: int, queue: int, db: Path, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("KINOPT_")}
    env.update(
        {
            "KINOPT_WORKERS": str(workers),
            "KINOPT_MAX_QUEUE": str(queue),
            "KINOPT_DB_PATH": str(db),
            "KINOPT_LOG_LEVEL": "WARNING",
            "PYTHONPATH": os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]),
        }
    )
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "kinopt.service.cli", "serve", "--port", str(port)],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {log.read_text()[-2000:]}")
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise SystemExit("server did not start")


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def process_cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of one process (Linux /proc), None if unknown."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def with_seed(request: dict[str, Any], seed: int) -> dict[str, Any]:
    body = copy.deepcopy(request)
    body.setdefault("options", {})["seed"] = seed
    return body


async def one(client: AsyncKinoptClient, mode: str, body: dict[str, Any]) -> Outcome:
    t0 = time.perf_counter()
    try:
        if mode == "sync":
            answer = await client.plan(body)
            ok = (
                answer.trajectory is not None and answer.certificate is not None and answer.certificate.passed
            )
            return Outcome(time.perf_counter() - t0, ok, str(answer.status), plan_s=answer.total_time_s)
        job = await client.submit(body)
        done = await client.wait(job.id)
        result = done.result
        ok = done.state == "succeeded" and result is not None and result.trajectory is not None
        detail = f"{done.state}/{result.status if result else '-'}"
        plan_s = result.total_time_s if result is not None else 0.0
        return Outcome(time.perf_counter() - t0, ok, detail, job.id, plan_s)
    except ApiError as exc:
        return Outcome(time.perf_counter() - t0, False, f"{exc.status} {exc.code}")
    except Exception as exc:  # a load test reports every failure rather than stopping at the first
        return Outcome(time.perf_counter() - t0, False, f"{type(exc).__name__}: {exc}")


class CountingTransport(httpx.AsyncHTTPTransport):
    """Counts the 429 answers (the SDK retries them) and how many of them carried Retry-After."""

    def __init__(self) -> None:
        super().__init__()
        self.queue_full = 0
        self.with_retry_after = 0

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        response = await super().handle_async_request(request)
        if response.status_code == 429:
            self.queue_full += 1
            self.with_retry_after += "retry-after" in response.headers
        return response


async def run(args: argparse.Namespace, url: str, request: dict[str, Any], server_pid: int | None) -> Report:
    transport = CountingTransport()
    async with AsyncKinoptClient(
        url, timeout_s=120.0, max_retries=args.retries, backoff_s=0.2, max_backoff_s=2.0, transport=transport
    ) as client:
        warm = await asyncio.gather(
            *(one(client, "sync", with_seed(request, s)) for s in range(args.workers))
        )
        if not all(o.ok for o in warm):
            raise SystemExit(f"warm-up failed: {[o.detail for o in warm]}")
        single, single_plan = [], []
        for s in range(args.single):
            o = await one(client, "sync", with_seed(request, s))
            if not o.ok:
                raise SystemExit(f"single plan failed: {o.detail}")
            single.append(o.latency_s)
            single_plan.append(o.plan_s)
        load_before = os.getloadavg()[0]
        sys.stderr.write(f"median single-plan time {statistics.median(single):.3f} s; load test ...\n")

        counter = iter(range(args.requests))
        outcomes: list[Outcome] = []

        async def worker() -> None:
            for i in counter:
                outcomes.append(await one(client, args.mode, with_seed(request, i % max(1, args.single))))

        server0, client0 = process_cpu_s(server_pid), time.process_time()
        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(args.concurrency)))
        wall = time.perf_counter() - t0
        server1, client_cpu = process_cpu_s(server_pid), time.process_time() - client0
        server_cpu = server1 - server0 if server0 is not None and server1 is not None else None

        # the single-plan time again, after the load: the machine may be shared, and its load may have changed
        for s in range(args.single):
            o = await one(client, "sync", with_seed(request, s))
            if o.ok:
                single.append(o.latency_s)
                single_plan.append(o.plan_s)

        lost = 0
        if args.mode == "jobs":
            listed: dict[str, str] = {}
            cursor = None
            while True:
                page = await client.list(limit=100, cursor=cursor)
                listed.update({j.id: str(j.state) for j in page.items})
                cursor = page.next_cursor
                if cursor is None:
                    break
            submitted = [o.job_id for o in outcomes if o.job_id]
            lost = sum(1 for j in submitted if listed.get(j) != "succeeded")
            lost += args.requests - len(outcomes)
    return Report(
        args.mode,
        args.requests,
        args.concurrency,
        args.workers,
        single,
        wall,
        outcomes,
        lost,
        single_plan,
        load_before,
        os.getloadavg()[0],
        server_cpu,
        client_cpu,
        transport.queue_full,
        transport.with_retry_after,
        args.client_nice,
    )


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--workers", type=int, default=2, help="planning workers of the server it starts")
    parser.add_argument("--mode", choices=["jobs", "sync"], default="jobs")
    parser.add_argument("--single", type=int, default=10, help="sequential plans for the single-plan time")
    parser.add_argument(
        "--url", default=None, help="an already running server (then --workers must match it)"
    )
    parser.add_argument("--request", default=str(ROOT / "examples" / "lab.json"))
    parser.add_argument("--json", default=None, help="also write the raw figures here")
    parser.add_argument(
        "--queue",
        type=int,
        default=None,
        help="the server's KINOPT_MAX_QUEUE (default: room for every client; smaller: a burst that meets 429s)",
    )
    parser.add_argument("--retries", type=int, default=20, help="the SDK's retries of 429/503 per request")
    parser.add_argument(
        "--client-nice",
        type=int,
        default=0,
        help="run the load clients at this niceness (after starting the server): on a machine without a spare "
        "core they stand in for remote clients without taking the workers' CPU at equal priority",
    )
    args = parser.parse_args()
    request = json.loads(Path(args.request).read_text())

    proc = None
    tmp = tempfile.TemporaryDirectory(prefix="kinopt-load-")
    try:
        if args.url is None:
            proc, url = start_server(
                args.workers,
                args.queue if args.queue is not None else args.concurrency + 4,
                Path(tmp.name) / "jobs.db",
                Path(tmp.name) / "server.log",
            )
        else:
            url = args.url
        if args.client_nice:
            os.nice(args.client_nice)  # this process only: the server was started before
        report = asyncio.run(run(args, url, request, proc.pid if proc is not None else None))
    finally:
        if proc is not None:
            stop_server(proc)
        tmp.cleanup()
    sys.stdout.write(report.table() + "\n")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "single_s": report.single_s,
                    "wall_s": report.wall_s,
                    "latencies_s": [o.latency_s for o in report.outcomes],
                    "errors": [o.detail for o in report.outcomes if not o.ok],
                    "lost": report.lost,
                },
                indent=1,
            )
        )
    errors = sum(1 for o in report.outcomes if not o.ok)
    return 0 if errors == 0 and report.lost == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
