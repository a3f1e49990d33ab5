"""Pipeline benchmark: plan one request file over many seeds and print per-stage medians.

    python -m bench.pipeline examples/lab.json --seeds 10 [--csv out.csv]

Each seed runs in this process one after another; the first run includes the NLP build (reported apart).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path

from kinopt.planning.format import PlanRequestModel, to_problem
from kinopt.planning.pipeline import plan


def run(path: Path, seeds: int, budget: float | None) -> list[dict[str, float | str]]:
    raw = json.loads(path.read_text())
    rows: list[dict[str, float | str]] = []
    for seed in range(seeds):
        raw.setdefault("options", {})["seed"] = seed
        if budget is not None:
            raw["options"]["budget_s"] = budget
        problem, options = to_problem(PlanRequestModel.model_validate(raw))
        res = plan(problem, options)
        ocp = res.ocp_stage
        rows.append(
            {
                "seed": seed,
                "status": str(res.status),
                "verified": str(bool(res.certificate and res.certificate.passed)),
                "seed_time_s": res.seed_stage.time_s,
                "seed_duration_s": res.seed_stage.duration_s or float("nan"),
                "ocp_build_s": ocp.build_time_s if ocp else float("nan"),
                "ocp_solve_s": ocp.solve_time_s if ocp else float("nan"),
                "ocp_iterations": ocp.iterations if ocp else -1,
                "duration_s": res.duration_s if res.duration_s is not None else float("nan"),
                "lower_bound_s": res.lower_bound.time_s,
                "gap": res.gap if res.gap is not None else float("nan"),
                "total_s": res.total_time_s,
            }
        )
    return rows


def table(rows: list[dict[str, float | str]]) -> str:
    keys = [
        "seed_time_s",
        "seed_duration_s",
        "ocp_build_s",
        "ocp_solve_s",
        "ocp_iterations",
        "duration_s",
        "lower_bound_s",
        "gap",
        "total_s",
    ]
    ok = sum(r["status"] == "optimal" and r["verified"] == "True" for r in rows)
    lines = [
        f"runs: {len(rows)}, optimal and verified: {ok}",
        "",
        "| figure | median | min | max |",
        "|---|---|---|---|",
    ]
    for k in keys:
        vals = [float(r[k]) for r in rows if r[k] == r[k]]  # drop NaN
        if k == "ocp_build_s":
            vals = [v for v in vals if v > 0]  # cached runs report 0
        if not vals:
            continue
        lines.append(f"| {k} | {statistics.median(vals):.3f} | {min(vals):.3f} | {max(vals):.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("request", type=Path)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--budget", type=float, default=None)
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = run(args.request, args.seeds, args.budget)
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    sys.stdout.write(table(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
