"""OCP benchmark: convergence, verification, solve and build time, iterations, and duration against the seed
and the lower bound, per scene and warm start.

    python -m bench.ocp [--seeds 20] [--scenes open_room,pillar_forest] [--starts guide/ipopt] [--csv out.csv] [--md out.md]

For each scene: the ``guide`` start (the lower bound's taut path; deterministic, so it is solved once cold and
then ``--seeds`` times against the cached NLP for timing) with IPOPT and with fatrop, and the ``seed`` start
(an RRT seed per random seed, refined with IPOPT; only runs whose RRT found a seed count). ``best`` is the
faster verified of guide and seed for each random seed, as the pipeline returns it. ``--scenes`` takes any of
the twelve scenes of ``bench.scenes`` (the six first by default); ``--starts`` runs only the starts it names
(``guide/ipopt``, ``guide/fatrop``, ``seed``; ``best`` needs ``guide/ipopt`` and ``seed``).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

import numpy as np

from bench.scenes import ALL_SCENES, SCENES
from kinopt.core.errors import KinoptError
from kinopt.core.geometry.grid import lower_bound
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.termination import Termination
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import Verifier
from kinopt.ocp import min_time
from kinopt.ocp.options import OCPOptions
from kinopt.ocp.refine import Refinement, refine
from kinopt.ocp.warm_start import guide_warm_start
from kinopt.planning.format import PlanRequestModel, to_problem
from kinopt.planning.stages import start_ocp_options


def _row(
    scene: str,
    start: str,
    seed: int,
    ref: Refinement | None,
    lb: float,
    seed_dur: float | None,
    cold_build: float,
) -> dict[str, object]:
    if ref is None:
        return {
            "scene": scene,
            "start": start,
            "seed": seed,
            "verified": False,
            "status": "no_seed",
            "solve_s": float("nan"),
            "iterations": -1,
            "rounds": 0,
            "build_cold_s": cold_build,
            "build_cached_s": float("nan"),
            "duration_s": float("nan"),
            "lower_bound_s": lb,
            "seed_duration_s": seed_dur if seed_dur is not None else float("nan"),
        }
    return {
        "scene": scene,
        "start": start,
        "seed": seed,
        "verified": ref.verified,
        "status": ref.result.solver_status,
        "solve_s": ref.solve_time_s,
        "iterations": ref.iterations,
        "rounds": ref.rounds,
        "build_cold_s": cold_build,
        "build_cached_s": ref.build_time_s,
        "duration_s": ref.result.trajectory.duration,
        "lower_bound_s": lb,
        "seed_duration_s": seed_dur if seed_dur is not None else float("nan"),
    }


STARTS = ("guide/ipopt", "guide/fatrop", "seed")


def run_scene(
    name: str, seeds: int, seed_budget: float, starts: tuple[str, ...] = STARTS
) -> list[dict[str, object]]:
    problem, _ = to_problem(PlanRequestModel.model_validate(ALL_SCENES[name]()))
    verifier = Verifier(problem)
    lb = lower_bound(problem)
    rows: list[dict[str, object]] = []
    guide = guide_warm_start(problem, lb.path)
    guide_rows: dict[str, list[dict[str, object]]] = {}
    for solver in ("ipopt", "fatrop"):
        if f"guide/{solver}" not in starts:
            continue
        opts = start_ocp_options("guide", OCPOptions(solver=solver))  # as the pipeline refines a guide
        min_time.clear_cache()
        cold = refine(problem, guide, "guide", verifier, None, opts)
        guide_rows[solver] = []
        for s in range(seeds):
            ref = refine(problem, guide, "guide", verifier, None, opts)
            row = _row(name, f"guide/{solver}", s, ref, lb.time_s, None, cold.build_time_s)
            guide_rows[solver].append(row)
            rows.append(row)
    if "seed" not in starts:
        return rows
    opts = OCPOptions()
    seed_cold = float("nan")
    for s in range(seeds):
        try:
            res = RRTPlanner().solve(problem, Termination.after(seed_budget), np.random.default_rng(s))
        except KinoptError:
            seed_row = _row(name, "seed/ipopt", s, None, lb.time_s, None, seed_cold)
            seed_dur = None
        else:
            fl = verifier.fly(res.trajectory)
            dense = Trajectory(fl.times, fl.states, res.trajectory.control_at(fl.times), res.trajectory.hold)
            ref = refine(problem, dense, "seed", verifier, None, opts)
            if ref.build_time_s > 0 and seed_cold != seed_cold:
                seed_cold = ref.build_time_s
            seed_dur = res.trajectory.duration
            seed_row = _row(name, "seed/ipopt", s, ref, lb.time_s, seed_dur, seed_cold)
        rows.append(seed_row)
        if "guide/ipopt" not in guide_rows:
            continue
        # What the pipeline returns: the faster verified of the guide and seed starts (IPOPT).
        g = guide_rows["ipopt"][s]
        cands = [r for r in (g, seed_row) if r["verified"]]
        best = min(cands, key=lambda r: float(r["duration_s"])) if cands else g
        rows.append(
            {
                **best,
                "start": "best",
                "seed": s,
                "seed_duration_s": seed_dur if seed_dur is not None else float("nan"),
            }
        )
    return rows


def _med(vals: list[float]) -> float:
    vals = [v for v in vals if v == v]
    return statistics.median(vals) if vals else float("nan")


def table(rows: list[dict[str, object]]) -> str:
    lines = [
        "| scene | start | runs | converged & verified | solve s (median) | iterations | build cold s | "
        "build cached s | duration s | / lower bound | / seed duration |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = ["guide/ipopt", "guide/fatrop", "seed/ipopt", "best"]
    keys = sorted(
        {(str(r["scene"]), str(r["start"])) for r in rows},
        key=lambda k: (list(ALL_SCENES).index(k[0]), order.index(k[1])),
    )
    for scene, start in keys:
        rs = [r for r in rows if r["scene"] == scene and r["start"] == start]
        runs = len(rs)
        if start == "seed/ipopt":
            found = [r for r in rs if r["status"] != "no_seed"]
            start = f"seed/ipopt ({len(found)}/{runs} seeds)"
            rs, runs = found, len(found)
        ok = [r for r in rs if r["verified"]]
        dur = [float(r["duration_s"]) for r in ok]
        lbv = float(rs[0]["lower_bound_s"])
        ratio_seed = [
            float(r["duration_s"]) / float(r["seed_duration_s"])
            for r in ok
            if float(r["seed_duration_s"]) == float(r["seed_duration_s"])
        ]
        lines.append(
            f"| {scene} | {start} | {runs} | {100 * len(ok) / max(runs, 1):.0f} % | "
            f"{_med([float(r['solve_s']) for r in rs]):.3f} | {_med([float(r['iterations']) for r in rs]):.0f} | "
            f"{_med([float(r['build_cold_s']) for r in rs]):.2f} | {_med([float(r['build_cached_s']) for r in rs]):.2f} | "
            f"{_med(dur):.3f} | {_med(dur) / lbv:.3f} | "
            + (f"{_med(ratio_seed):.3f}" if ratio_seed else "-")
            + " |"
        )
    lines.append("")
    for start in ("guide/ipopt", "guide/fatrop", "seed/ipopt"):
        vals = [float(r["solve_s"]) for r in rows if r["start"] == start]
        if vals:
            scenes = {str(r["scene"]) for r in rows if r["start"] == start}
            total = sum(
                _med([float(r["solve_s"]) for r in rows if r["start"] == start and r["scene"] == sc])
                for sc in scenes
            )
            lines.append(
                f"median solve time over all scenes, {start}: {_med(vals):.3f} s; "
                f"sum of the scenes' medians {total:.3f} s"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--seed-budget", type=float, default=10.0, help="RRT budget per seed [s]")
    ap.add_argument("--starts", default=",".join(STARTS), help="comma-separated, of " + ", ".join(STARTS))
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    args = ap.parse_args(argv)
    starts = tuple(args.starts.split(","))
    unknown = [s for s in starts if s not in STARTS] + [
        n for n in args.scenes.split(",") if n not in ALL_SCENES
    ]
    if unknown:
        ap.error(f"unknown start or scene: {', '.join(unknown)}")
    rows: list[dict[str, object]] = []
    for name in args.scenes.split(","):
        rows.extend(run_scene(name, args.seeds, args.seed_budget, starts))
        sys.stderr.write(f"{name} done\n")
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    out = table(rows)
    if args.md:
        args.md.write_text(out + "\n")
    sys.stdout.write(out + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
