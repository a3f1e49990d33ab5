"""Contingency benchmark: rope scenes x seeds x modes, and the naive approach for contrast.

    python -m bench.contingency [--seeds 20] [--jitter 0.25] [--csv out.csv] [--md out.md]

For each scene and random seed: the scene's start and goal moved by up to ``--jitter`` [m] per axis (seed 0
as drawn; a start or goal that would come near an obstacle, a wall or the rope plane is drawn again), so that
the seeds are different requests and the p95 sees the solver's spread; then the plain plan (mode ``none``), then the pipeline's contingency stage in the
three modes from it (``planning.contingency``: the staged solve, then the coupled contingency OCP if that fails
to verify, once more from sampler seeds if that fails too). Reported per mode: success (verified: nominal and all three branches), the whole
contingency answer's time as a multiple of the plain plan's (plain + contingency stage over plain; median and
p95 of the per-seed ratio), IPOPT iterations, arrival times per branch, the price of robustness (nominal
arrival minus the plain duration). And a strike on the *plain* plan: the drone flies the plain plan, is struck
at its crossing (at up to 1 m/s, above kappa * v_max), and recovers from that measured state
(``planning.recovery``); counted are the recoveries, over both signs, whose status is ``optimal``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from kinopt.core.problem import PlanningProblem
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import first_crossing_time
from kinopt.ocp.options import ContingencyMode, ContingencyOptions
from kinopt.planning.contingency import contingency_stage
from kinopt.planning.format import PlanRequestModel, to_problem
from kinopt.planning.pipeline import plan
from kinopt.planning.recovery import recover

ROOM = {"min": [0.0, 0.0, 0.0], "max": [10.0, 6.0, 3.0]}


def _req(
    obstacles: list[dict[str, Any]],
    plane: tuple[list[float], list[float]],
    start: list[float],
    goal: list[float],
) -> dict[str, Any]:
    return {
        "scene": {"room": ROOM, "obstacles": obstacles, "rope_plane": {"a": plane[0], "b": plane[1]}},
        "start": {"position": start},
        "goal": {"position": goal, "radius": 0.3},
    }


def open_crossing() -> dict[str, Any]:
    return _req([], ([5.0, 0.0], [5.0, 6.0]), [1.0, 3.0, 1.5], [9.0, 3.0, 1.5])


def crossing_near_wall() -> dict[str, Any]:
    """The plane runs close along the far wall's approach: the plain plan crosses it heading for a gap by the
    wall, fast."""
    boxes = [{"type": "box", "center": [7.2, 2.2, 1.5], "size": [0.4, 4.4, 3.0]}]
    return _req(boxes, ([6.3, 0.0], [6.3, 6.0]), [1.0, 1.0, 1.5], [9.0, 1.0, 1.5])


def crossing_before_turn() -> dict[str, Any]:
    """Right after the plane a wall forces a sharp turn: at full speed with a yaw drift there is no room."""
    boxes = [{"type": "box", "center": [6.6, 3.6, 1.5], "size": [0.4, 4.8, 3.0]}]
    return _req(boxes, ([5.6, 0.0], [5.6, 6.0]), [1.0, 5.0, 1.5], [9.0, 5.0, 1.5])


def window_in_a_wall() -> dict[str, Any]:
    """A wall along the plane with one window (y 2.4..3.6, z 1.0..2.0): every plan crosses the plane there."""
    boxes = [
        {"type": "box", "center": [4.8, 1.2, 1.5], "size": [0.2, 2.4, 3.0]},
        {"type": "box", "center": [4.8, 4.8, 1.5], "size": [0.2, 2.4, 3.0]},
        {"type": "box", "center": [4.8, 3.0, 0.5], "size": [0.2, 1.2, 1.0]},
        {"type": "box", "center": [4.8, 3.0, 2.5], "size": [0.2, 1.2, 1.0]},
    ]
    return _req(boxes, ([5.2, 0.0], [5.2, 6.0]), [1.0, 1.0, 1.2], [9.0, 5.0, 1.5])


def pillars_past_the_plane() -> dict[str, Any]:
    """A diagonal plane, then a forest of pillars to weave through with the broken motor."""
    pillars = [
        {"type": "cylinder", "center_xy": [x, y], "radius": 0.25, "z_min": 0.0, "z_max": 3.0}
        for x, y in ((6.0, 2.0), (6.5, 3.6), (7.2, 1.2), (7.5, 2.8), (8.0, 4.3), (8.4, 2.0))
    ]
    return _req(pillars, ([4.0, 0.0], [6.0, 6.0]), [1.0, 4.0, 1.5], [9.2, 3.0, 1.5])


def climb_across() -> dict[str, Any]:
    """Start low, goal high on the far side, a table past the plane: the crossing comes while climbing."""
    boxes = [{"type": "box", "center": [6.5, 3.0, 0.6], "size": [1.6, 2.0, 1.2]}]
    return _req(boxes, ([5.0, 0.0], [5.0, 6.0]), [1.5, 3.0, 0.5], [8.5, 3.0, 2.4])


SCENES = {
    "open_crossing": open_crossing,
    "crossing_near_wall": crossing_near_wall,
    "crossing_before_turn": crossing_before_turn,
    "window_in_a_wall": window_in_a_wall,
    "pillars_past_the_plane": pillars_past_the_plane,
    "climb_across": climb_across,
}


def strike_recovery(problem: PlanningProblem, plain: Trajectory, cplan: Any, sign: int) -> tuple[str, float]:
    """A strike on the *plain* plan at its crossing (at its speed, up to v_max): the recovery from that
    measured state (``planning.recovery``), its status and wall time [s]."""
    plane = problem.scene.rope_plane
    assert plane is not None
    flown = Verifier(problem).fly(plain)
    tc = first_crossing_time(plane, flown.times, flown.states)
    if tc is None:
        return "no crossing", 0.0
    xc = plain.state_at(np.array([tc]))[0]
    t0 = time.perf_counter()
    rec = recover(problem, cplan, sign, measured_state=xc, measured_time_s=tc)
    return str(rec.status), time.perf_counter() - t0


def jittered(problem: PlanningProblem, index: int, seed: int, jitter_m: float) -> PlanningProblem:
    """``problem`` with its start and goal moved by up to ``jitter_m`` [m] per axis (seed 0 and a zero jitter:
    as drawn), each kept 0.3 m off obstacles and walls and 0.5 m off the rope plane, on its own side."""
    if seed == 0 or jitter_m <= 0.0:
        return problem
    rng = np.random.default_rng([index, seed])
    plane = problem.scene.rope_plane
    assert plane is not None
    start, goal = problem.start_array, problem.goal.center_array
    for _ in range(50):
        ds, dg = rng.uniform(-jitter_m, jitter_m, size=(2, 3))
        s_new, g_new = start[:3] + ds, goal + dg
        sides = plane.side(np.stack([s_new, g_new, start[:3], goal]))
        if (
            float(problem.scene.clearance(s_new)) > problem.vehicle.body.bounding_radius + 0.3
            and float(problem.scene.clearance(g_new)) > problem.goal.radius + 0.3
            and np.all(np.abs(sides[:2]) > 0.5)
            and np.all(np.sign(sides[:2]) == np.sign(sides[2:]))
        ):
            return dataclasses.replace(
                problem,
                start=(*(float(v) for v in s_new), *problem.start[3:]),  # type: ignore[arg-type]
                goal=dataclasses.replace(problem.goal, center=tuple(float(v) for v in g_new)),
            )
    return problem


def run(seeds: int, jitter_m: float = 0.25) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for index, (name, fn) in enumerate(SCENES.items()):
        drawn, options = to_problem(PlanRequestModel.model_validate(fn()))
        for s in range(seeds):
            problem = jittered(drawn, index, s, jitter_m)
            opts = dataclasses.replace(options, seed=s, budget_s=60.0, seed_budget_after_ocp_s=1.0)
            t0 = time.perf_counter()
            plain = plan(problem, opts)
            t_plain = time.perf_counter() - t0
            if plain.trajectory is None:
                rows.append({"scene": name, "seed": s, "mode": "none", "verified": False, "solve_s": t_plain})
                continue
            rows.append(
                {
                    "scene": name,
                    "seed": s,
                    "mode": "none",
                    "verified": True,
                    "solve_s": t_plain,
                    "iterations": plain.ocp_stage.iterations if plain.ocp_stage else 0,
                    "arrival_intact_s": plain.trajectory.duration,
                }
            )
            for mode in (ContingencyMode.NOMINAL, ContingencyMode.WORST_CASE, ContingencyMode.EXPECTED):
                copts = dataclasses.replace(opts, contingency=ContingencyOptions(mode, 0.2))
                t0 = time.perf_counter()
                rec = contingency_stage(problem, copts, plain.trajectory, t0, None, None)
                dt = time.perf_counter() - t0
                c = rec.plan
                assert c is not None, rec.case
                row: dict[str, Any] = {
                    "scene": name,
                    "seed": s,
                    "mode": str(mode),
                    "verified": c.verified,
                    "solve_s": dt,
                    "plain_s": t_plain,
                    "iterations": c.iterations,
                    "attempts": rec.attempts,
                    **{f"arrival_{b.name}_s": b.arrival_s for b in c.branches},
                    "price_s": c.price_of_robustness_s,
                    "crossing_speed": c.crossing_state[5],
                    "reason": c.reason[:120],
                }
                if mode is ContingencyMode.NOMINAL and c.verified:
                    for sign in (1, -1):
                        row[f"strike_{sign:+d}"], row[f"strike_{sign:+d}_s"] = strike_recovery(
                            problem, plain.trajectory, c, sign
                        )
                rows.append(row)
        sys.stderr.write(f"{name} done\n")
    return rows


def _med(vals: list[float]) -> float:
    vals = [v for v in vals if v == v]
    return statistics.median(vals) if vals else float("nan")


def _p95(vals: list[float]) -> float:
    vals = [v for v in vals if v == v]
    return float(np.percentile(vals, 95)) if vals else float("nan")


def table(rows: list[dict[str, Any]]) -> str:
    """Per scene and mode: the whole contingency answer's time against the plain plan's (median and p95 of the
    per-seed ratio; targets 2x and 3x), iterations, arrivals, the price of robustness, and strikes on the plain
    plan at its crossing recovered from the measured state."""
    out = [
        "| scene | mode | runs | verified | solve s (median) | x plain (median / p95; target <= 2 / <= 3) "
        "| iterations (median / max) "
        "| arrival intact / plus / minus s | price of robustness s | strike on the plain plan: optimal recoveries |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scene in SCENES:
        for mode in ("none", "nominal", "worst_case", "expected"):
            rs = [r for r in rows if r["scene"] == scene and r["mode"] == mode]
            if not rs:
                continue
            ok = [r for r in rs if r["verified"]]
            solve = _med([r["solve_s"] for r in rs])
            its = [float(r.get("iterations", float("nan"))) for r in rs]
            it_txt = f"{_med(its):.0f} / {max(its):.0f}"
            if mode == "none":
                out.append(
                    f"| {scene} | none | {len(rs)} | {len(ok)} | {solve:.2f} | 1.00 | {it_txt} | "
                    f"{_med([r['arrival_intact_s'] for r in ok]):.2f} / - / - | 0 | - |"
                )
                continue
            ratios = [1 + r["solve_s"] / r["plain_s"] for r in rs]
            arr = " / ".join(
                f"{_med([r.get(f'arrival_{b}_s', float('nan')) for r in ok]):.2f}"
                for b in ("intact", "plus", "minus")
            )
            strikes = "-"
            if mode == "nominal":
                got = [r[k] for r in ok for k in ("strike_+1", "strike_-1") if k in r]
                strikes = f"{sum(g == 'optimal' for g in got)}/{len(got)}"
            out.append(
                f"| {scene} | {mode} | {len(rs)} | {len(ok)} | {solve:.2f} | {_med(ratios):.2f} / "
                f"{_p95(ratios):.2f} | {it_txt} | {arr} | {_med([r['price_s'] for r in ok]):+.2f} | {strikes} |"
            )
    met = total = 0
    for scene in SCENES:
        for mode in ("nominal", "worst_case", "expected"):
            rs = [r for r in rows if r["scene"] == scene and r["mode"] == mode]
            if rs:
                ratios = [1 + r["solve_s"] / r["plain_s"] for r in rs]
                total += 1
                met += _med(ratios) <= 2.0 and _p95(ratios) <= 3.0
    out.append("")
    out.append(f"Scene and mode pairs meeting both targets (median <= 2x, p95 <= 3x): {met} / {total}.")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--jitter", type=float, default=0.25, help="start and goal moved per seed, up to [m]")
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = run(args.seeds, args.jitter)
    if args.csv:
        keys = sorted({k for r in rows for k in r})
        with args.csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    text = table(rows)
    if args.md:
        args.md.write_text(text + "\n")
    sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
