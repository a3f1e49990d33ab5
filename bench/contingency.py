"""Contingency benchmark: rope scenes x seeds x modes, and the naive approach for contrast.

    python -m bench.contingency [--seeds 20] [--csv out.csv] [--md out.md]

For each scene and random seed: the plain plan (mode ``none``), then the contingency OCP in the three modes
warm-started from it (as the pipeline does). Reported per mode: success (verified: nominal and all three
branches), solve time, arrival times per branch, the price of robustness (nominal arrival minus the plain
duration). The naive approach: take the plain plan, strike at its crossing, and try to recover with the
broken motor: (strict) the broken speed bound holds from the strike on, so a crossing faster than
kappa * v_max is unrecoverable; (braking) the drone first brakes straight at full deceleration down to
kappa * v_max, cancelling the yaw drift, and that segment must be collision-free, then the broken-motor
minimum-time OCP must reach the goal from there and verify. A naive plan counts as recovered only if both
strike signs recover.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from kinopt.core.geometry.grid import OccupancyGrid
from kinopt.core.integrate import rollout_constant
from kinopt.core.problem import PlanningProblem
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import ContingencyOCP, first_crossing_time
from kinopt.ocp.min_time import MinTimeOCP
from kinopt.ocp.options import ContingencyMode, ContingencyOptions
from kinopt.ocp.warm_start import guide_warm_start
from kinopt.planning.format import PlanRequestModel, to_problem
from kinopt.planning.pipeline import plan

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


SCENES = {
    "open_crossing": open_crossing,
    "crossing_near_wall": crossing_near_wall,
    "crossing_before_turn": crossing_before_turn,
}


def naive_recovery(problem: PlanningProblem, plain: Trajectory, sign: int) -> tuple[bool, bool]:
    """(strict, braking) recoverability of a strike with ``sign`` at the plain plan's crossing."""
    plane = problem.scene.rope_plane
    assert plane is not None
    verifier = Verifier(problem)
    flown = verifier.fly(plain)
    tc = first_crossing_time(plane, flown.times, flown.states)
    if tc is None:
        return True, True
    xc = plain.state_at(np.array([tc]))[0]
    vehicle = problem.vehicle
    vb = vehicle.speed_max(sign)
    strict = abs(xc[5]) <= vb
    x = xc.copy()
    if abs(x[5]) > vb:
        dt = (abs(x[5]) - vb) / vehicle.bounds.accel_max
        steps = max(1, math.ceil(dt / 0.01))
        u = np.array([-sign * vehicle.broken.eps_psi, 0.0, -math.copysign(vehicle.bounds.accel_max, x[5])])
        seg = rollout_constant(vehicle, x, u[None, :], dt / steps, steps, sign)[:, 0]
        if np.min(problem.body_clearance(seg)) < 0:
            return strict, False
        x = seg[-1].copy()
        x[5] = math.copysign(vb, x[5])
    sub = dataclasses.replace(problem, start=tuple(float(v) for v in x))  # type: ignore[arg-type]
    grid = OccupancyGrid(problem.scene, vehicle.body.inner_radius)
    path = grid.shortest_path(x[:3], problem.goal.center_array)
    if path is None:
        return strict, False
    slow = dataclasses.replace(
        sub, vehicle=dataclasses.replace(vehicle, bounds=dataclasses.replace(vehicle.bounds, speed_max=vb))
    )
    warm = guide_warm_start(slow, path)
    warm = Trajectory(warm.times, warm.states, warm.controls, ControlHold.LINEAR, sign=sign)
    res = MinTimeOCP(sub, sign=sign).solve(warm)
    ok = res.success and Verifier(sub).verify(res.trajectory).passed
    return strict, ok


def run(seeds: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for name, fn in SCENES.items():
        problem, options = to_problem(PlanRequestModel.model_validate(fn()))
        for s in range(seeds):
            opts = dataclasses.replace(options, seed=s, budget_s=60.0, seed_budget_after_ocp_s=1.0)
            t0 = time.perf_counter()
            plain = plan(problem, opts)
            t_plain = time.perf_counter() - t0
            if plain.trajectory is None:
                rows.append({"scene": name, "seed": s, "mode": "none", "verified": False, "solve_s": t_plain})
                continue
            strict = braking = True
            for sign in (1, -1):
                st, br = naive_recovery(problem, plain.trajectory, sign)
                strict &= st
                braking &= br
            rows.append(
                {
                    "scene": name,
                    "seed": s,
                    "mode": "none",
                    "verified": True,
                    "solve_s": t_plain,
                    "arrival_intact_s": plain.trajectory.duration,
                    "naive_strict": strict,
                    "naive_braking": braking,
                }
            )
            for mode in (ContingencyMode.NOMINAL, ContingencyMode.WORST_CASE, ContingencyMode.EXPECTED):
                t0 = time.perf_counter()
                c = ContingencyOCP(problem, ContingencyOptions(mode, 0.2), options.ocp).solve(
                    plain.trajectory
                )
                dt = time.perf_counter() - t0
                rows.append(
                    {
                        "scene": name,
                        "seed": s,
                        "mode": str(mode),
                        "verified": c.verified,
                        "solve_s": dt,
                        "plain_s": t_plain,
                        **{f"arrival_{b.name}_s": b.arrival_s for b in c.branches},
                        "price_s": c.price_of_robustness_s,
                        "crossing_speed": c.crossing_state[5],
                        "reason": c.reason[:120],
                    }
                )
        sys.stderr.write(f"{name} done\n")
    return rows


def _med(vals: list[float]) -> float:
    vals = [v for v in vals if v == v]
    return statistics.median(vals) if vals else float("nan")


def table(rows: list[dict[str, Any]]) -> str:
    out = [
        "| scene | mode | runs | verified | solve s (median) | x plain solve | arrival intact / plus / minus s "
        "| price of robustness s | naive unrecoverable (strict / braking) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for scene in SCENES:
        for mode in ("none", "nominal", "worst_case", "expected"):
            rs = [r for r in rows if r["scene"] == scene and r["mode"] == mode]
            if not rs:
                continue
            ok = [r for r in rs if r["verified"]]
            solve = _med([r["solve_s"] for r in rs])
            if mode == "none":
                strict = sum(not r.get("naive_strict", True) for r in ok)
                braking = sum(not r.get("naive_braking", True) for r in ok)
                out.append(
                    f"| {scene} | none | {len(rs)} | {len(ok)} | {solve:.2f} | 1.00 | "
                    f"{_med([r['arrival_intact_s'] for r in ok]):.2f} / - / - | 0 | "
                    f"{strict}/{len(ok)} / {braking}/{len(ok)} |"
                )
                continue
            ratio = _med([r["solve_s"] / r["plain_s"] for r in rs])
            arr = " / ".join(
                f"{_med([r.get(f'arrival_{b}_s', float('nan')) for r in ok]):.2f}"
                for b in ("intact", "plus", "minus")
            )
            out.append(
                f"| {scene} | {mode} | {len(rs)} | {len(ok)} | {solve:.2f} | {1 + ratio:.2f} | {arr} | "
                f"{_med([r['price_s'] for r in ok]):+.2f} | - |"
            )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = run(args.seeds)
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
