"""Does the answer keep its promises? The clearance against ``options.clearance_margin_m``, and the wall time
against ``options.budget_s``.

    python -m bench.promises clearance [0.01 0.05]     # bench.scenes x 3 seeds, budget 10 s, per margin
    python -m bench.promises budget [0.5 1 2]          # walled lab, clutter_3d, pillar_forest x 3 seeds

Every plan runs in this process (the budget runs after one warm-up plan of clutter_3d). ``--old`` imports the
module names before the ``kinopt`` package (``ocp.pipeline``, ``service.schemas``), to measure a checkout from
before it: run from that checkout's root with its interpreter (``python /path/to/bench/promises.py --old ...``).
"""

from __future__ import annotations

import argparse
import copy
import importlib
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path.cwd()))

from bench.scenes import SCENES  # noqa: E402

WALL = {"type": "box", "name": "wall", "center": [4.3, 3.0, 1.5], "size": [0.2, 6.0, 3.0]}


def _planner(old: bool) -> Any:
    if old:
        # A checkout from before the package, by name at run time: nothing here depends on those names.
        plan = importlib.import_module("ocp.pipeline").plan
        schemas = importlib.import_module("service.schemas")
        PlanRequestModel, to_problem = schemas.PlanRequestModel, schemas.to_problem
    else:
        from kinopt.planning.format import PlanRequestModel, to_problem
        from kinopt.planning.pipeline import plan

    def run(raw: dict[str, Any]) -> tuple[Any, float]:
        problem, options = to_problem(PlanRequestModel.model_validate(raw))
        t0 = time.monotonic()
        res = plan(problem, options)
        return res, time.monotonic() - t0

    return run


def _out(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def clearance(run: Any, margins: list[float]) -> None:
    _out("| scene | margin [m] | seed | status | min clearance [mm] | passed | duration [s] | total [s] |")
    _out("|---|---|---|---|---|---|---|---|")
    for margin in margins:
        for name, make in SCENES.items():
            for seed in range(3):
                raw = make()
                raw["options"] = {"seed": seed, "budget_s": 10.0, "clearance_margin_m": margin}
                res, elapsed = run(raw)
                c = res.certificate
                clear = f"{1000 * c.min_clearance_m:.2f}" if c is not None else "-"
                passed = c.passed if c is not None else "-"
                duration = res.duration_s if res.duration_s is not None else float("nan")
                _out(
                    f"| {name} | {margin} | {seed} | {res.status} | {clear} | {passed} | {duration:.3f} | "
                    f"{elapsed:.2f} |"
                )


def _walled(budget: float) -> dict[str, Any]:
    body = copy.deepcopy(json.loads(Path("examples/lab.json").read_text()))
    body["scene"]["obstacles"].append(dict(WALL))
    body["options"]["budget_s"] = budget
    return body


def budget(run: Any, budgets: list[float]) -> None:
    _out("| scene | budget [s] | seed | status | elapsed [s] | overrun [ms] |")
    _out("|---|---|---|---|---|---|")
    run(SCENES["clutter_3d"]())  # warm-up: one NLP cached, as in a worker that has planned before
    for name in ("walled_lab", "clutter_3d", "pillar_forest"):
        for b in budgets:
            for seed in range(3):
                if name == "walled_lab":
                    raw = _walled(b)
                    raw["options"]["seed"] = seed
                else:
                    raw = SCENES[name]()
                    raw["options"] = {"seed": seed, "budget_s": b}
                res, elapsed = run(raw)
                _out(
                    f"| {name} | {b} | {seed} | {res.status} | {elapsed:.3f} | {1000 * (elapsed - b):+.0f} |"
                )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["clearance", "budget"])
    ap.add_argument("values", nargs="*", type=float, help="margins [m] or budgets [s]")
    ap.add_argument("--old", action="store_true", help="the module names before the kinopt package")
    args = ap.parse_args(argv)
    run = _planner(args.old)
    if args.what == "clearance":
        clearance(run, args.values or [0.01, 0.05])
    else:
        budget(run, args.values or [0.5, 1.0, 2.0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
