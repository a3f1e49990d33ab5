"""Plan through traffic, then replan on the fly when a prediction changes, with the synchronous SDK.

    kinopt serve --port 8000 &          # in another shell (or the Docker image)
    python examples/client_replan.py [--url http://127.0.0.1:8000] [--api-key KEY]

Submits examples/traffic.json as a job and waits for it; replans once with a generous deadline (this builds the
replans' NLP in the worker, as a flight stack would before take-off); then, 2 s into the flight, the person
turns towards the drone's path: it replans from the state measured then, with the new prediction and the 0.4 s
start delay as the deadline, and prints what came back (a new plan, or a verified escape motion).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from kinopt.planning.format import StartModel, TrajectoryModel
from kinopt.service.client import ApiError, KinoptClient

TRAFFIC = Path(__file__).resolve().parent / "traffic.json"


def say(text: str) -> None:
    sys.stdout.write(text + "\n")


def state_at(traj: TrajectoryModel, t: float) -> StartModel:
    """The planned state at t (the measured state, for this example)."""
    times, states = np.asarray(traj.times), np.asarray(traj.states)
    x = [float(np.interp(t, times, states[:, j])) for j in range(6)]
    return StartModel(position=(x[0], x[1], x[2]), yaw=x[3], pitch=x[4], speed=x[5])


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--api-key", default=None)
    args = parser.parse_args()
    request = json.loads(TRAFFIC.read_text())
    with KinoptClient(args.url, api_key=args.api_key) as client:
        try:
            job = client.wait(client.submit(request).id)
            if job.result is None or job.result.trajectory is None:
                say(f"no plan: {job.state} {job.result.reason if job.result else job.error}")
                return 1
            plan = job.result.trajectory
            say(f"plan {job.id}: {job.result.status}, {job.result.duration_s:.2f} s")
            warm = client.replan(job.id, 0.0, state_at(plan, 0.0), deadline_s=10.0)
            say(f"warm-up replan: {warm.latency_s:.2f} s (NLP built in the worker)")
            # 2 s in, the person turns: from where it is then, towards the middle of the room at 0.5 m/s.
            moving = request["scene"]["moving_obstacles"]
            person = next(m for m in moving if m["name"] == "person")
            p2 = [3.6, 6.3 - 0.6 * 2.0, 0.95]
            path = [{"t": 2.0, "position": p2}, {"t": 6.0, "position": [5.0, 3.0, 0.95]}]
            turned = {k: v for k, v in person.items() if k != "motion"} | {"waypoints": path, "after": "hold"}
            updated = [turned if m["name"] == "person" else m for m in moving]
            ans = client.replan(job.id, 2.0, state_at(plan, 2.0), updated, start_delay_s=0.4)
        except ApiError as exc:  # typed: exc.status, exc.code, exc.field
            say(f"the service said no: {exc}")
            return 1
    say(
        f"replan {ans.plan_id} (from {ans.parent_id}): {ans.plan.status} in {ans.latency_s:.3f} s "
        f"({'on time' if ans.on_time else 'LATE'} for the {ans.start_delay_s:.1f} s start delay); the new plan "
        f"starts at t = {ans.start_time_s:.2f} s and lasts {ans.plan.duration_s or 0.0:.2f} s"
    )
    if ans.plan.certificate is not None:
        c = ans.plan.certificate
        say(f"verification: {'PASSED' if c.passed else 'FAILED'}, min clearance {c.min_clearance_m:.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
