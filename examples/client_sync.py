"""Plan the example lab through a running kinopt service with the synchronous SDK.

    kinopt serve --port 8000 &          # in another shell (or the Docker image)
    python examples/client_sync.py [--url http://127.0.0.1:8000] [--api-key KEY] [--html view.html]

Submits examples/lab.json as a job, prints its progress events, then the answer; writes the 3-D viewer page.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kinopt.service.client import ApiError, KinoptClient
from kinopt.service.models import JobEventModel

LAB = Path(__file__).resolve().parent / "lab.json"


def say(text: str) -> None:
    sys.stdout.write(text + "\n")


def show(ev: JobEventModel) -> None:
    if ev.kind == "ocp_iteration":
        if ev.data.get("iteration", 0) % 10 == 0:
            say(f"  {ev.seq:4d} ocp iteration {ev.data['iteration']}, objective {ev.data['objective']:.3f}")
        return
    say(f"  {ev.seq:4d} {ev.kind:15s} {ev.stage:12s} {json.dumps(ev.data)[:90]}")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--html", default="view.html", help="write the job's 3-D viewer here")
    args = parser.parse_args()
    request = json.loads(LAB.read_text())
    with KinoptClient(args.url, api_key=args.api_key) as client:
        try:
            job = client.submit(request)
            say(f"job {job.id}: {job.state}")
            job = client.wait(job.id, progress=show)
        except ApiError as exc:  # typed: exc.status, exc.code, exc.field
            say(f"the service said no: {exc}")
            return 1
        say(f"job {job.id}: {job.state}")
        if job.result is not None:
            r = job.result
            say(
                f"status {r.status}, duration {r.duration_s} s, lower bound {r.lower_bound_s:.3f} s, gap {r.gap}"
            )
        Path(args.html).write_text(client.view(job.id))
        say(f"wrote {args.html}")
    return 0 if job.result is not None and job.result.trajectory is not None else 1


if __name__ == "__main__":
    raise SystemExit(main())
