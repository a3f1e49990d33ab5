"""Several plans at once through a running kinopt service with the asyncio SDK.

    kinopt serve --port 8000 &
    python examples/client_async.py [--url http://127.0.0.1:8000] [--api-key KEY] [--seeds 4]

Submits examples/lab.json with several random seeds concurrently, waits for all, prints a table; the client
retries with back-off when the server's queue is full (429).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from kinopt.service.client import AsyncKinoptClient
from kinopt.service.models import JobModel

LAB = Path(__file__).resolve().parent / "lab.json"


def say(text: str) -> None:
    sys.stdout.write(text + "\n")


async def one(client: AsyncKinoptClient, request: dict, seed: int) -> JobModel:
    body = {**request, "options": {**request.get("options", {}), "seed": seed}}
    job = await client.submit(body)
    return await client.wait(job.id)


async def run(url: str, api_key: str | None, seeds: int) -> int:
    request = json.loads(LAB.read_text())
    async with AsyncKinoptClient(url, api_key=api_key) as client:
        jobs = await asyncio.gather(*(one(client, request, s) for s in range(seeds)))
    say(f"{'seed':>4} {'state':>10} {'status':>10} {'duration [s]':>13} {'gap':>7}")
    for seed, job in enumerate(jobs):
        r = job.result
        duration = f"{r.duration_s:.3f}" if r is not None and r.duration_s is not None else "-"
        gap = f"{100 * r.gap:.1f}%" if r is not None and r.gap is not None else "-"
        say(f"{seed:>4} {job.state:>10} {r.status if r else '-':>10} {duration:>13} {gap:>7}")
    return 0 if all(j.result is not None and j.result.trajectory is not None for j in jobs) else 1


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--seeds", type=int, default=4)
    args = parser.parse_args()
    return asyncio.run(run(args.url, args.api_key, args.seeds))


if __name__ == "__main__":
    raise SystemExit(main())
