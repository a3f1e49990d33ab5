"""Replanning over HTTP: round-trip latency of ``POST /v1/plans/{id}/replan`` against the planner's own.

    python -m bench.replan_http [--replans 20] [--port 8765]

Starts ``kinopt serve`` with one worker, plans ``examples/traffic.json`` as a job, warms the replans' NLP up
with one replan (generous deadline), then replans ``--replans`` times from states along the plan, each time with
one obstacle's prediction turned to a random heading, with the default 0.4 s start delay as the deadline.
Prints the planner's latency (``latency_s``, measured in the worker) and the client's round trip (SDK call,
including HTTP, JSON and the queue), p50 / p95 / max, and the statuses.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from kinopt.planning.format import StartModel, TrajectoryModel
from kinopt.service.client import InvalidRequestError, KinoptClient

TRAFFIC = Path(__file__).resolve().parents[1] / "examples" / "traffic.json"


def state_at(traj: TrajectoryModel, t: float) -> StartModel:
    times, states = np.asarray(traj.times), np.asarray(traj.states)
    x = [float(np.interp(t, times, states[:, j])) for j in range(6)]
    return StartModel(position=(x[0], x[1], x[2]), yaw=x[3], pitch=x[4], speed=x[5])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replans", type=int, default=20)
    ap.add_argument("--port", type=int, default=8765)
    args = ap.parse_args(argv)
    env = {**os.environ, "KINOPT_WORKERS": "1", "KINOPT_DB_PATH": f"/tmp/kinopt-bench-{os.getpid()}.db"}
    server = subprocess.Popen(
        [sys.executable, "-m", "kinopt.service.cli", "serve", "--port", str(args.port), "--workers", "1"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{args.port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        request = json.loads(TRAFFIC.read_text())
        moving = request["scene"]["moving_obstacles"]
        rng = np.random.default_rng(0)
        worker, round_trip, statuses = [], [], []
        with KinoptClient(url) as kc:
            job = kc.wait(kc.submit(request).id, timeout_s=300)
            assert job.result is not None and job.result.trajectory is not None, job
            traj = job.result.trajectory
            duration = float(traj.times[-1])
            kc.replan(job.id, 0.0, state_at(traj, 0.0), deadline_s=20.0)  # warm-up: builds the NLP
            for _ in range(args.replans):
                t = float(rng.uniform(0.5, 0.6 * duration))
                k = int(rng.integers(len(moving)))
                heading = rng.uniform(-np.pi, np.pi)
                # The obstacle k, from where the first prediction puts it at t, turned to a random heading.
                updated = list(moving)
                ob = dict(moving[k])
                p = ob.get("motion", {}).get("position")
                if p is not None:
                    v = ob["motion"]["velocity"]
                    here = [p[i] + v[i] * t for i in range(3)]
                else:
                    w = ob["waypoints"]
                    ts = [q["t"] for q in w]
                    here = [float(np.interp(t, ts, [q["position"][i] for q in w])) for i in range(3)]
                ob.pop("waypoints", None)
                ob["motion"] = {
                    "position": here,
                    "velocity": [0.5 * np.cos(heading), 0.5 * np.sin(heading), 0.0],
                    "t0": t,
                }
                updated[k] = ob
                t0 = time.perf_counter()
                try:
                    ans = kc.replan(job.id, t, state_at(traj, t), updated)
                except InvalidRequestError as exc:  # the turned obstacle is on the drone within the delay
                    statuses.append(f"refused ({exc.code})")
                    continue
                round_trip.append(time.perf_counter() - t0)
                worker.append(ans.latency_s)
                statuses.append(ans.plan.status)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(20)

    def row(name: str, xs: list[float]) -> str:
        return f"| {name} | {np.percentile(xs, 50):.3f} | {np.percentile(xs, 95):.3f} | {max(xs):.3f} |"

    sys.stdout.write(
        "\n".join(
            [
                f"{len(worker)} replans of examples/traffic.json over HTTP (one worker, 0.4 s start delay)",
                "",
                "| latency [s] | p50 | p95 | max |",
                "|---|---|---|---|",
                row("planner (latency_s, in the worker)", worker),
                row("client round trip (SDK, HTTP)", round_trip),
                "",
                "statuses: " + ", ".join(f"{s} {statuses.count(s)}" for s in sorted(set(statuses))),
            ]
        )
        + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
