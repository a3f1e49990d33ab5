"""Seed benchmark: kinopt's seed planners against OMPL's control planners, side by side in one run.

    python -m bench.seeds [--seeds 20] [--budget 5] [--workers 3] [--csv seeds.csv] [--md seeds.md]

For each scene of ``bench.scenes`` (all twelve by default) x planner x seed: success within the budget, time to the seed [s] (for
kinopt the whole ``solve``: the grid guide, its occupancy grid included, is rebuilt for every run - both caches
are cleared - and the solution path's rewiring is included), seed duration [s], tree size. Every seed, kinopt's and OMPL's, is re-simulated by
``core.verify`` (RK4 at 10 ms, FCL): ``verified`` and the minimum clearance; OMPL checks validity only at its
0.1 s propagation steps, so its clearance violations between checks are counted. Runs go to a process pool in
a fixed order; medians count a failed run as taking forever (so a median over runs that mostly fail is "> budget").
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from bench.scenes import ALL_SCENES as SCENES

KINOPT = ("rrt", "birrt", "est")
OMPL = ("ompl:RRT", "ompl:KPIECE1", "ompl:EST")


def _problem(scene: str) -> Any:
    from kinopt.planning.format import PlanRequestModel, to_problem

    return to_problem(PlanRequestModel.model_validate(SCENES[scene]()))[0]


def run_one(job: tuple[str, str, int, float]) -> dict[str, Any]:
    scene, planner, seed, budget = job
    import logging

    logging.disable(logging.INFO)
    from kinopt.core.errors import KinoptError
    from kinopt.core.verify import Verifier

    problem = _problem(scene)
    row: dict[str, Any] = {"scene": scene, "planner": planner, "seed": seed}
    traj = None
    if planner.startswith("ompl:"):
        from bench.ompl_adapter import solve

        r = solve(problem, planner.split(":")[1], seed, budget)
        row.update(success=r.solved, time_s=r.time_s, nodes=r.nodes)
        traj = r.trajectory
    else:
        from kinopt.core.geometry.grid import clear_shared_grids
        from kinopt.core.planners.guide import clear_cache
        from kinopt.core.termination import Termination
        from kinopt.planning.options import PlannerKind, PlanOptions
        from kinopt.planning.pipeline import make_planner

        clear_cache()
        clear_shared_grids()  # the guide's occupancy grids too: each run pays for its own
        p = make_planner(PlannerKind(planner), PlanOptions())
        t0 = time.perf_counter()
        try:
            res = p.solve(problem, Termination.after(budget), np.random.default_rng(seed))
            traj = res.trajectory
            row.update(nodes=res.nodes)
        except KinoptError:
            row.update(nodes=-1)
        row.update(time_s=time.perf_counter() - t0)
        row.update(success=traj is not None and row["time_s"] <= budget)
    if traj is not None:
        cert = Verifier(problem).verify(traj)
        row.update(duration_s=traj.duration, verified=cert.passed, min_clearance_m=cert.min_clearance_m)
        if not planner.startswith("ompl:"):
            row["success"] = row["success"] and cert.passed
    else:
        row.update(duration_s=math.nan, verified=False, min_clearance_m=math.nan)
    return row


def _median_time(rows: list[dict[str, Any]]) -> float:
    return statistics.median([r["time_s"] if r["success"] else math.inf for r in rows])


def _median(vals: list[float]) -> float:
    vals = [v for v in vals if v == v]
    return statistics.median(vals) if vals else math.nan


def _fmt(v: float, budget: float) -> str:
    if v == math.inf:
        return f"> {budget:g}"
    return "n/a" if v != v else f"{v:.3f}" if v < 10 else f"{v:.2f}"


def _count(v: float) -> str:
    return "n/a" if v != v else f"{v:.0f}"


def table(rows: list[dict[str, Any]], budget: float, auto: str = "rrt") -> str:
    lines = [
        "| scene | planner | success | median time [s] | median seed duration [s] | median nodes | verified at 10 ms | clearance violations |",
        "|---|---|---|---|---|---|---|---|",
    ]
    verdicts = []
    for scene in SCENES:
        per = {p: [r for r in rows if r["scene"] == scene and r["planner"] == p] for p in KINOPT + OMPL}
        for p, rs in per.items():
            if not rs:
                continue
            ok = [r for r in rs if r["success"]]
            viol = sum(1 for r in ok if r["min_clearance_m"] < 0)
            lines.append(
                f"| {scene} | {p} | {len(ok)}/{len(rs)} | {_fmt(_median_time(rs), budget)} | "
                f"{_fmt(_median([r['duration_s'] for r in ok]), budget)} | {_count(_median([r['nodes'] for r in rs if r['nodes'] >= 0]))} | "
                f"{sum(r['verified'] for r in ok)}/{len(ok)} | {viol if p.startswith('ompl') else '-'} |"
            )
        om = [p for p in OMPL if per[p]]
        if per[auto] and om:
            mine = per[auto]
            t_mine = _median_time(mine)
            t_best = min(_median_time(per[p]) for p in om)
            d_mine = _median([r["duration_s"] for r in mine if r["success"]])
            d_omp = [_median([r["duration_s"] for r in per[p] if r["success"]]) for p in om]
            d_omp = [d for d in d_omp if d == d]
            d_best = min(d_omp) if d_omp else math.nan
            success = all(r["success"] for r in mine)
            verdicts.append(
                f"| {scene} | {'yes' if success else 'NO'} | {_fmt(t_mine, budget)} vs {_fmt(t_best, budget)}: "
                f"{'yes' if t_mine <= t_best else 'NO'} | {_fmt(d_mine, budget)} vs 0.75 x {_fmt(d_best, budget)}: "
                f"{'n/a (no OMPL solution)' if d_best != d_best else 'yes' if d_mine <= 0.75 * d_best else 'NO'} |"
            )
    lines += [
        "",
        f"Targets for `{auto}` (the `auto` choice): 100 % success; median time <= the fastest OMPL planner's; "
        "median duration <= 0.75 x the shortest OMPL median duration.",
        "",
        "| scene | 100 % success | median time vs fastest OMPL | median duration vs best OMPL |",
        "|---|---|---|---|",
        *verdicts,
        "",
        "OMPL control::SST and control::PDST: not run - the ompl 2.0.1 PyPI wheel defines no Python constructor "
        "for them.",
    ]
    return "\n".join(lines)


def _read(path: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    with path.open() as fh:
        for r in csv.DictReader(fh):
            rows.append(
                {
                    "scene": r["scene"],
                    "planner": r["planner"],
                    "seed": int(r["seed"]),
                    "success": r["success"] == "True",
                    "time_s": float(r["time_s"]),
                    "nodes": int(r["nodes"]),
                    "duration_s": float(r["duration_s"]),
                    "verified": r["verified"] == "True",
                    "min_clearance_m": float(r["min_clearance_m"]),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--budget", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--planners", nargs="*", default=list(KINOPT + OMPL))
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--table-from", type=Path, default=None, help="print the table of an earlier run's CSV")
    args = ap.parse_args(argv)
    if args.table_from:
        sys.stdout.write(table(_read(args.table_from), args.budget) + "\n")
        return 0
    jobs = [(s, p, k, args.budget) for k in range(args.seeds) for s in args.scenes for p in args.planners]
    # OMPL's runs are the long ones: start them first so the pool stays busy.
    jobs.sort(key=lambda j: not j[1].startswith("ompl:"))
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(pool.map(run_one, jobs))
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    md = table(rows, args.budget)
    if args.md:
        args.md.write_text(md + "\n")
    sys.stdout.write(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
