"""``kinopt batch REQUESTS... [--sweep sweep.json] [--ray-address auto] --out results.jsonl``: plan many
requests without a server, on the local process pool or on a Ray cluster (``service.batch.BatchRunner``),
with a progress bar on stderr; results in the batch's order as JSON lines (``.jsonl``) or CSV (``.csv``)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kinopt.service.cli_io import load_object, writable, write_text

if TYPE_CHECKING:  # the planner's modules load only when a batch runs (the CLI starts fast)
    from kinopt.service.batch import BatchItem


def add_parser(sub: Any) -> None:
    b = sub.add_parser("batch", help="plan many requests (listed, or a sweep over each) locally or on Ray")
    b.add_argument("requests", nargs="+", help="JSON plan requests; with --sweep, the bases of the sweep")
    b.add_argument(
        "--sweep", default=None, help="JSON sweep: seeds, starts, goals, grid (see docs/distributed.md)"
    )
    b.add_argument("--ray-address", default=None, help="plan on this Ray cluster (auto: the local one)")
    b.add_argument("--workers", type=int, default=None, help="planning processes or Ray actors")
    b.add_argument("--out", required=True, help="results: .jsonl (full answers) or .csv")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=run)


class _Bar:
    def __init__(self, enabled: bool) -> None:
        self.enabled, self.t0 = enabled, time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        width = 30
        filled = int(width * done / max(1, total))
        rate = done / max(1e-9, time.monotonic() - self.t0)
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total}  {rate:.2f} plans/s")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def load_items(paths: list[str], sweep_path: str | None) -> list[BatchItem]:
    """The batch's requests from files (each a request; with a sweep, each a base swept in turn); each is
    checked against the request format. Raises ``ValueError`` naming the file and the field."""
    from pydantic import ValidationError

    from kinopt.planning.format import PlanRequestModel
    from kinopt.service.batch import BatchItem, expand

    sweep = load_object(sweep_path, "sweep") if sweep_path else None
    items: list[BatchItem] = []
    for path in paths:
        body = load_object(path, "request")
        swept = expand(body, sweep) if sweep is not None else [BatchItem(0, {}, body)]
        for item in swept:
            try:
                request = PlanRequestModel.model_validate(item.request).model_dump(mode="json")
            except ValidationError as exc:
                first = exc.errors()[0]
                where = ".".join(str(p) for p in first["loc"])
                raise ValueError(f"{path} {item.params}: {where}: {first['msg']}") from None
            params = {"file": path, **item.params} if len(paths) > 1 else item.params
            items.append(BatchItem(len(items), params, request))
    return items


def run(args: argparse.Namespace) -> int:
    from kinopt.core.errors import KinoptError
    from kinopt.service.batch import BatchRunner, to_csv, to_jsonl
    from kinopt.service.executor import Executor, LocalProcessExecutor, WorkerConfig
    from kinopt.service.settings import Settings

    if args.workers is not None and args.workers < 1:
        sys.stderr.write("kinopt batch: --workers must be at least 1\n")
        return 2
    # The output before the work: a typo in its path must not cost the batch.
    if not writable(args.out, "--out", (".jsonl", ".csv")):
        return 2
    try:
        items = load_items(args.requests, args.sweep)
    except (ValueError, KinoptError, OSError) as exc:
        sys.stderr.write(f"kinopt batch: {exc}\n")
        return 2
    settings = Settings()
    # No more processes than requests: each loads the planner (about 0.5 GB and a second or more to start).
    workers = max(1, min(args.workers or settings.workers, len(items)))
    # the workers' log lines would interleave with the progress bar: warnings only, unless -v
    config = dataclasses.replace(
        WorkerConfig.from_settings(settings), log_level="INFO" if args.verbose else "WARNING"
    )
    executor: Executor
    if args.ray_address:
        from kinopt.service.ray_executor import RayExecutor

        executor = RayExecutor(workers, settings.cancel_grace_s, config, args.ray_address)
    else:
        executor = LocalProcessExecutor(workers, settings.cancel_grace_s, config)
    rows: list[dict[str, Any]] = []
    runner = BatchRunner(executor, rows.append, _Bar(not args.no_progress))
    took = runner.run(items)
    rows.sort(key=lambda r: int(r["index"]))
    out = Path(args.out)
    if not write_text(args.out, to_csv(rows) if out.suffix.lower() == ".csv" else to_jsonl(rows), "--out"):
        return 2
    ok = sum(1 for r in rows if r["state"] == "succeeded")
    sys.stdout.write(f"{ok} of {len(rows)} plans answered in {took:.1f} s; wrote {out}\n")
    return 0 if ok == len(rows) else 1
