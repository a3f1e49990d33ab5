"""End-to-end plan time, cold and warm, with the stage breakdown, on the twelve scenes of ``bench.scenes``.

    python -m bench.e2e [--seeds 20] [--cold-seeds 5] [--scenes narrow_slot,trap] [--budget 10] [--rows rows.json]
    python -m bench.e2e --table-from rows.json      # the table of an earlier run (against the reference now)

``cold``: a fresh process per run (``python -m bench.e2e --child SCENE SEED``), its first plan: nothing built,
nothing cached (grids, NLPs, fields), the imports not counted (``total_time_s`` is the plan's own clock).
``warm``: one process per scene that has planned in the scene once before (random seed 1000, not counted),
then plans the same request with seeds 0 .. ``--seeds`` - 1: same scene, start and goal, its own random choices.
Per run: ``total_time_s``, status, duration, and the stages' wall times from the answer's timeline (lower
bound, the OCP from the guide, the seed search, the OCP from the seed) and the NLP builds. The table gives
medians (p95 for the totals) per scene and mode, against issue 13's targets (warm p50 <= 0.5 s, p95 <= 1.5 s;
cold p50 <= 1 s), and each duration against the scene's careful reference (``bench.reference``, its committed
``bench/reference.json``): the worst run's excess and how many runs are within 2 % of it.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from bench.reference import OUT as REFERENCE
from bench.scenes import ALL_SCENES

STAGES = ("lower_bound", "ocp/guide", "seed", "ocp/seed")


def _plan(scene: str, seed: int, budget: float) -> dict[str, Any]:
    from kinopt.planning.format import PlanRequestModel, to_problem
    from kinopt.planning.pipeline import plan

    raw = ALL_SCENES[scene]()
    raw.setdefault("options", {}).update({"seed": seed, "budget_s": budget})
    problem, options = to_problem(PlanRequestModel.model_validate(raw))
    res = plan(problem, options)
    stages = dict.fromkeys(STAGES, 0.0)
    classes = 0.0  # the other classes' guide paths: their search and their OCPs (guide2, guide3, ...)
    for t in res.timeline:
        name = f"{t.stage}/{t.start}" if t.start else t.stage
        if name in stages:
            stages[name] += t.finished_s - t.started_s
        elif t.stage == "guide_classes" or (t.stage == "ocp" and t.start.startswith("guide")):
            classes += t.finished_s - t.started_s
    ocp = res.ocp_stage
    build = sum(s.build_time_s for s in ocp.starts) if ocp is not None else 0.0
    return {
        "scene": scene,
        "seed": seed,
        "status": str(res.status),
        "duration_s": res.duration_s if res.duration_s is not None else float("nan"),
        "bound_s": res.lower_bound.time_s,
        "start": ocp.start if ocp is not None else "",
        "total_s": res.total_time_s,
        "build_s": build,
        **{f"{k}_s": v for k, v in stages.items()},
        "classes_s": classes,
        "seed_skipped": bool(res.seed_stage.skipped),
        "seed_not_refined": bool(res.seed_stage.not_refined),
    }


def _cold(scene: str, seed: int, budget: float) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, "-m", "bench.e2e", "--child", scene, str(seed), "--budget", str(budget)],
        capture_output=True,
        text=True,
        check=True,
    )
    return {**json.loads(out.stdout.strip().splitlines()[-1]), "mode": "cold"}


def _warm(scene: str, seeds: int, budget: float) -> list[dict[str, Any]]:
    out = subprocess.run(
        [sys.executable, "-m", "bench.e2e", "--warm-child", scene, str(seeds), "--budget", str(budget)],
        capture_output=True,
        text=True,
        check=True,
    )
    return [{**json.loads(line), "mode": "warm"} for line in out.stdout.strip().splitlines()]


def _p(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    xs = sorted(values)
    return xs[min(len(xs) - 1, max(0, math.ceil(q * len(xs)) - 1))]


def table(rows: list[dict[str, Any]]) -> str:
    ref = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}
    head = (
        "| scene | mode | runs | optimal | total p50 / p95 s | lower bound s | OCP guide s | other classes s "
        "| seed s | OCP seed s "
        "| builds s | seed skipped / not refined | duration s (median) | / lower bound | worst vs reference "
        "| within 2 % |"
    )
    lines = [head, "|" + "---|" * 16]
    for scene in dict.fromkeys(r["scene"] for r in rows):
        for mode in ("cold", "warm"):
            rs = [r for r in rows if r["scene"] == scene and r["mode"] == mode]
            if not rs:
                continue
            tot = [r["total_s"] for r in rs]

            def med(k: str, rs: list[dict[str, Any]] = rs) -> float:
                return statistics.median(r.get(k, 0.0) for r in rs)  # rows of earlier runs lack new keys

            ok = sum(r["status"] == "optimal" for r in rs)
            durs = [r["duration_s"] for r in rs if not math.isnan(r["duration_s"])]
            dur = statistics.median(durs) if durs else math.nan
            best = (ref.get(scene) or {}).get("duration_s")
            if best and durs:
                worst = f"{100 * (max(durs) / best - 1):+.2f} %"
                within = f"{sum(d <= 1.02 * best for d in durs)} / {len(rs)}"
            else:
                worst = within = "n/a"
            lines.append(
                f"| {scene} | {mode} | {len(rs)} | {ok} | {_p(tot, 0.5):.2f} / {_p(tot, 0.95):.2f} "
                f"| {med('lower_bound_s'):.2f} | {med('ocp/guide_s'):.2f} | {med('classes_s'):.2f} | {med('seed_s'):.2f} "
                f"| {med('ocp/seed_s'):.2f} | {med('build_s'):.2f} | {sum(r['seed_skipped'] for r in rs)} / "
                f"{sum(r.get('seed_not_refined', False) for r in rs)} "
                f"| {dur:.3f} | {dur / rs[0]['bound_s']:.3f} | {worst} | {within} |"
            )
    cold = [
        statistics.median(r["total_s"] for r in rows if r["scene"] == s and r["mode"] == "cold")
        for s in dict.fromkeys(r["scene"] for r in rows if r["mode"] == "cold")
    ]
    warm_scenes = list(dict.fromkeys(r["scene"] for r in rows if r["mode"] == "warm"))
    lines.append("")
    if warm_scenes:
        w50 = {
            s: _p([r["total_s"] for r in rows if r["scene"] == s and r["mode"] == "warm"], 0.5)
            for s in warm_scenes
        }
        w95 = {
            s: _p([r["total_s"] for r in rows if r["scene"] == s and r["mode"] == "warm"], 0.95)
            for s in warm_scenes
        }
        lines.append(
            f"warm p50 <= 0.5 s on {sum(v <= 0.5 for v in w50.values())} / {len(w50)} scenes, "
            f"p95 <= 1.5 s on {sum(v <= 1.5 for v in w95.values())} / {len(w95)}"
        )
    if cold:
        lines.append(f"cold p50 <= 1.0 s on {sum(v <= 1.0 for v in cold)} / {len(cold)} scenes")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20, help="warm runs per scene")
    ap.add_argument("--cold-seeds", type=int, default=5, help="cold runs (fresh processes) per scene")
    ap.add_argument("--scenes", default=",".join(ALL_SCENES))
    ap.add_argument("--budget", type=float, default=10.0)
    ap.add_argument("--rows", type=Path, default=None, help="write every run as JSON")
    ap.add_argument("--table-from", type=Path, default=None, help="print the table of an earlier --rows file")
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--child", nargs=2, metavar=("SCENE", "SEED"), help=argparse.SUPPRESS)
    ap.add_argument("--warm-child", nargs=2, metavar=("SCENE", "SEEDS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        sys.stdout.write(json.dumps(_plan(args.child[0], int(args.child[1]), args.budget)) + "\n")
        return 0
    if args.warm_child:
        scene, n = args.warm_child[0], int(args.warm_child[1])
        _plan(scene, 1000, args.budget)  # the worker has planned in this scene before
        for seed in range(n):
            sys.stdout.write(json.dumps(_plan(scene, seed, args.budget)) + "\n")
            sys.stdout.flush()
        return 0
    rows: list[dict[str, Any]] = []
    if args.table_from:
        rows = json.loads(args.table_from.read_text())
    else:
        for scene in args.scenes.split(","):
            rows += [_cold(scene, seed, args.budget) for seed in range(args.cold_seeds)]
            rows += _warm(scene, args.seeds, args.budget)
            sys.stderr.write(f"{scene}: done\n")
            if args.rows:
                args.rows.write_text(json.dumps(rows) + "\n")
    text = table(rows)
    if args.md:
        args.md.write_text(text + "\n")
    sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
