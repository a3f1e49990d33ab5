"""A careful reference duration per scene of ``bench.scenes``: what ``bench.e2e`` compares its answers with.

    python -m bench.reference [--seeds 8] [--scenes narrow_slot,trap] [--budget 30] [--out bench/reference.json]

Per scene: the pipeline with a generous budget (30 s), a mesh three times finer than the default (0.1 s of warm
start per interval, up to 400 intervals), the seed search never skipped, and ``--seeds`` random seeds, each
refining both the guide and its own seed: ``2 x seeds`` warm starts in as many homotopy classes as the seeds find. The reference is the
shortest verified ``optimal`` duration over all of them (with the start and seed that gave it); the file keeps
every run's duration too. Its results are committed (``bench/reference.json``) with the date they were made.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import sys
from pathlib import Path
from typing import Any

from bench.scenes import ALL_SCENES

OUT = Path(__file__).with_name("reference.json")


def reference(scene: str, seeds: int, budget: float) -> dict[str, Any]:
    from kinopt.ocp.options import OCPOptions
    from kinopt.planning.format import PlanRequestModel, to_problem
    from kinopt.planning.pipeline import plan

    raw = ALL_SCENES[scene]()
    runs: list[dict[str, Any]] = []
    for seed in range(seeds):
        raw.setdefault("options", {}).update({"seed": seed, "budget_s": budget})
        problem, options = to_problem(PlanRequestModel.model_validate(raw))
        fine = OCPOptions(seconds_per_interval=0.1, max_intervals=400)
        options = dataclasses.replace(options, ocp=fine, seed_skip_gap=None, refine_homotopic_seed=True)
        res = plan(problem, options)
        starts = res.ocp_stage.starts if res.ocp_stage is not None else ()
        runs.append(
            {
                "seed": seed,
                "status": str(res.status),
                "duration_s": res.duration_s,
                "starts": {s.start: s.duration_s for s in starts if s.verified},
            }
        )
    best = math.inf
    where: dict[str, Any] = {}
    for r in runs:
        for start, d in r["starts"].items():
            if d < best:
                best, where = d, {"seed": r["seed"], "start": start}
    return {"duration_s": best if math.isfinite(best) else None, **where, "runs": runs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--scenes", default=",".join(ALL_SCENES))
    ap.add_argument("--budget", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    data = json.loads(args.out.read_text()) if args.out.exists() else {}
    for scene in args.scenes.split(","):
        data[scene] = reference(scene, args.seeds, args.budget)
        d = data[scene]["duration_s"]
        sys.stdout.write(f"{scene}: {d if d is None else round(d, 4)} s\n")
        data["_made"] = f"{datetime.date.today().isoformat()}, {args.seeds} seeds, budget {args.budget} s"
        args.out.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
