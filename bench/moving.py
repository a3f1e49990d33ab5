"""Moving-obstacle benchmark: crossing traffic, a gate that opens late, and the replanning loop.

    python -m bench.moving [--seeds 20] [--counts 3 5 8] [--workers 1] [--csv out.csv] [--md out.md]

Scenes (generated from the seed, so every run is a different scene): the lab room 10 x 6 x 3 m, start and goal
at the two ends; ``traffic-k``: k moving obstacles (people as boxes, carts, other drones as spheres) crossing
the room at 0.3-0.8 m/s at random times and places, some growing for uncertainty; ``gate``: a wall with one
window that a cart blocks until a random time in [4, 8] s (a plan exists only by waiting for it); ``doorway``: a
person standing in a doorway until a random time in [3, 7] s, then walking off; ``clutter``: 3-D clutter with
three boxes crossing the room.

For each run: the plan (``planning.pipeline.plan``, budget 10 s): status, planning time, duration, lower bound (the
grid bound ignores moving obstacles, so it is weak here). Then the closed loop (``planning.simulation``): two random
deviations (an obstacle turns to a random heading and speed) at random times in the first 60 % of the flight,
redrawn when the new motion would meet the drone's flight within 2.4 s (``reaction_s``: the 0.4 s committed
prefix and a full braking from 1 m/s at 0.5 m/s^2; no ambushes faster than the drone can
react: see ``draw_deviation``; the second is drawn against the flight after the first, from a probe
simulation); each is replanned with the 0.4 s start delay as the deadline. Only the probe's first deviation is
replanned there: its latencies are not in the table. A collision is "in a committed prefix" when the
deviated obstacle reaches the drone within the start delay after the deviation (the replan's prefix certificate
says so): the drone is committed to that motion, and no plan can act on it; every other collision is the
planner's. The replans' NLP is built before the flight
(``planning.replan.warm_up``, timed separately), as a flight stack would. Reported: replan latency p50 / p95 / max
against the delay, replans that were late, collisions of the flight with the truth (must be 0), arrivals.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.verify import Verifier
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.simulation import Deviation, SimulationOptions, deviate, simulate

ROOM = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))
START = (0.6, 3.0, 1.2, 0.0, 0.0, 0.0)
GOAL = GoalRegion((9.4, 3.0, 1.5), 0.3)


def traffic(k: int, seed: int) -> PlanningProblem:
    """k obstacles crossing the start-goal corridor in y at random x, times and speeds."""
    rng = np.random.default_rng([k, seed])
    moving = []
    xs = np.sort(rng.uniform(2.2, 8.2, size=k))
    for i, x in enumerate(xs):
        kind = ("person", "cart", "drone")[int(rng.integers(3))]
        speed = rng.uniform(0.3, 0.8)
        up = rng.random() < 0.5
        # Aim to be on the corridor line y = 3 around when the drone might pass x (at ~1 m/s), +- 3 s.
        t_cross = x * rng.uniform(0.7, 1.4) + rng.uniform(-3.0, 3.0)
        y0 = 3.0 - (1 if up else -1) * speed * t_cross
        vel = (rng.uniform(-0.1, 0.1), speed if up else -speed, 0.0)
        growth = 0.05 if rng.random() < 0.5 else 0.0
        if kind == "person":
            shape: dict[str, Any] = {"size": (0.5, 0.5, 1.9)}
            z = 0.95
        elif kind == "cart":
            shape = {"size": (1.0, 0.6, 1.2)}
            z = 0.6
        else:
            shape = {"radius": float(rng.uniform(0.25, 0.4))}
            z = float(rng.uniform(0.9, 2.1))
        p0 = (float(x), float(y0), z)
        if abs(y0 - 3.0) > 1e-9 and 0.0 < y0 < 6.0 and rng.random() < 0.3:
            p0 = (float(x), float(np.clip(y0, 0.4, 5.6)), z)
        ob = MovingObstacle.constant_velocity(
            p0, vel, ROOM, t0=0.0, growth_rate=growth, name=f"{kind}-{i}", **shape
        )
        # Constant-velocity obstacles that start inside the room near the start are moved off it.
        moving.append(ob)
    problem = PlanningProblem(Scene(ROOM, moving=tuple(moving)), START, GOAL)
    clear = problem.body_clearance(np.asarray(START), 0.0)
    if float(clear) < 0.3:
        return traffic(k, seed + 1000)  # an obstacle starts on the drone: draw again
    return problem


def gate(seed: int) -> PlanningProblem:
    """A wall at x = 5 with one 1.2 m window, blocked by a cart until t_open in [4, 8] s, which then leaves."""
    rng = np.random.default_rng([99, seed])
    t_open = float(rng.uniform(4.0, 8.0))
    walls = (
        Box((5.0, 1.2, 1.5), (0.2, 2.4, 3.0), name="wall-s"),
        Box((5.0, 4.8, 1.5), (0.2, 2.4, 3.0), name="wall-n"),
        Box((5.0, 3.0, 2.55), (0.2, 1.2, 0.9), name="lintel"),
        Box((5.0, 3.0, 0.45), (0.2, 1.2, 0.9), name="sill"),
    )
    cart = MovingObstacle(
        (0.0, t_open, t_open + 2.0),
        ((5.0, 3.0, 1.5), (5.0, 3.0, 1.5), (7.0, 3.0, 1.5)),
        size=(0.6, 1.2, 1.2),
        name="cart",
    )
    return PlanningProblem(Scene(ROOM, walls, moving=(cart,)), START, GOAL)


def doorway(seed: int) -> PlanningProblem:
    """A wall at x = 4.5 with a 1.2 m doorway (full height 2.1 m); a person stands in it until t_leave in [3, 7] s,
    then walks off along the wall: a plan passes only once the doorway is free."""
    rng = np.random.default_rng([98, seed])
    t_leave = float(rng.uniform(3.0, 7.0))
    walls = (
        Box((4.5, 1.2, 1.5), (0.2, 2.4, 3.0), name="wall-s"),
        Box((4.5, 4.8, 1.5), (0.2, 2.4, 3.0), name="wall-n"),
        Box((4.5, 3.0, 2.55), (0.2, 1.2, 0.9), name="lintel"),
    )
    person = MovingObstacle(
        (0.0, t_leave, t_leave + 4.0),
        ((4.5, 3.0, 0.95), (4.5, 3.0, 0.95), (4.9, 5.6, 0.95)),
        size=(0.5, 0.5, 1.9),
        name="person",
    )
    return PlanningProblem(Scene(ROOM, walls, moving=(person,)), START, GOAL)


def clutter(seed: int) -> PlanningProblem:
    """3-D clutter (shelves, a table, a hanging lamp box) and three boxes (carts, a person) crossing the room at
    0.3-0.7 m/s at random times: crossing traffic among static obstacles at several heights."""
    rng = np.random.default_rng([97, seed])
    static = (
        Box((2.5, 1.5, 1.0), (0.6, 1.6, 2.0), name="shelf-a"),
        Box((3.5, 4.6, 0.4), (1.4, 0.8, 0.8), name="table"),
        Box((5.5, 3.0, 2.5), (1.0, 1.0, 1.0), name="lamp"),
        Box((7.0, 1.2, 1.2), (0.6, 2.4, 2.4), name="shelf-b"),
        Box((7.5, 4.8, 0.75), (1.0, 1.2, 1.5), name="crate"),
    )
    moving = []
    for i, x in enumerate(np.sort(rng.uniform(3.0, 8.0, size=3))):
        speed = float(rng.uniform(0.3, 0.7))
        up = bool(rng.random() < 0.5)
        t_cross = float(x * rng.uniform(0.8, 1.3) + rng.uniform(-2.0, 2.0))
        y0 = 3.0 - (1 if up else -1) * speed * t_cross
        size = (0.5, 0.5, 1.9) if i == 1 else (1.0, 0.6, 1.2)
        moving.append(
            MovingObstacle.constant_velocity(
                (float(x), y0, 0.5 * size[2]),
                (0.0, speed if up else -speed, 0.0),
                ROOM,
                size=size,
                name=f"mover-{i}",
            )
        )
    problem = PlanningProblem(Scene(ROOM, static, moving=tuple(moving)), START, GOAL)
    if float(problem.body_clearance(np.asarray(START), 0.0)) < 0.3:
        return clutter(seed + 1000)
    return problem


SCENES = {"gate": gate, "doorway": doorway, "clutter": clutter}


START_DELAY_S = 0.4  # the replans' committed prefix


def reaction_s(problem: PlanningProblem) -> float:
    """How long [s] a deviation must leave the drone before it would meet the drone's current flight: the
    committed prefix, then the time to brake from full speed at full deceleration (2 s for the default
    vehicle: 1 m/s at 0.5 m/s^2, over 1 m). Nothing a planner does can avoid a deviation that meets the
    drone sooner, head on: it is still braking into it."""
    b = problem.vehicle.bounds
    return START_DELAY_S + b.speed_max / b.accel_max


DRAWS = 50  # draws per deviation before it is dropped


def draw_deviation(
    obstacles: dict[str, MovingObstacle],
    flight: tuple[np.ndarray, np.ndarray],
    t: float,
    rng: np.random.Generator,
    radius: float,
    reaction: float,
) -> tuple[Deviation | None, int]:
    """A random deviation at time t (an obstacle turns to a random heading at 0.3-0.8 m/s) and the number of
    draws rejected: a draw is rejected when its new motion would meet the flight (times, states) within
    ``reaction`` [s] (:func:`reaction_s`: the committed prefix and a full braking). Obstacles do not ambush the
    drone faster than it can react; later encounters are the planner's. None when all ``DRAWS`` draws are
    rejected."""
    t_fl, x_fl = flight
    names = list(obstacles)
    rejected = 0
    for _ in range(DRAWS):
        heading = rng.uniform(-np.pi, np.pi)
        speed = rng.uniform(0.3, 0.8)
        dev = Deviation(
            float(t),
            names[int(rng.integers(len(names)))],
            velocity=(float(speed * np.cos(heading)), float(speed * np.sin(heading)), 0.0),
        )
        new = deviate(obstacles[dev.obstacle], dev, ROOM)
        window = (t_fl >= t) & (t_fl <= t + reaction)
        d = new.signed_distance(x_fl[window, :3], t_fl[window]) - radius
        if d.size == 0 or float(np.min(d)) > 0.05:
            return dev, rejected
        rejected += 1
    return None, rejected  # every draw would ambush the drone (it is right next to the only obstacle): none


def run_one(args: tuple[str, int]) -> dict[str, Any]:
    name, seed = args
    problem = SCENES[name](seed) if name in SCENES else traffic(int(name.split("-")[1]), seed)
    options = PlanOptions(seed=seed, budget_s=10.0)
    t0 = time.perf_counter()
    result = plan(problem, options)
    row: dict[str, Any] = {
        "scene": name,
        "seed": seed,
        "status": str(result.status),
        "plan_time_s": time.perf_counter() - t0,
        "duration_s": result.duration_s,
        "lower_bound_s": result.lower_bound.time_s,
    }
    if result.status not in (PlanStatus.OPTIMAL, PlanStatus.SEED_ONLY) or result.duration_s is None:
        return row
    # Two deviations at random times in the first 60 % of the flight. The second is drawn against the flight
    # the drone really makes after the first (a probe simulation), so neither is an ambush.
    rng = np.random.default_rng([7, seed])
    t1, t2 = np.sort(rng.uniform(0.1, 0.6, size=2) * result.duration_s)
    radius = problem.vehicle.body.bounding_radius
    flown = Verifier(problem).fly(result.trajectory)
    obstacles = {ob.name: ob for ob in problem.scene.moving}
    reaction = reaction_s(problem)
    dev1, rej1 = draw_deviation(obstacles, (flown.times, flown.states), float(t1), rng, radius, reaction)
    sim_opts = SimulationOptions(start_delay_s=START_DELAY_S)
    first_devs = (dev1,) if dev1 is not None else ()
    probe = simulate(problem, first_devs, options, sim_opts, first=result)
    truth = {ob.name: ob for ob in probe.truth}
    dev2, rej2 = draw_deviation(truth, (probe.times, probe.states), float(t2), rng, radius, reaction)
    devs = first_devs + ((dev2,) if dev2 is not None else ())
    sim = simulate(problem, devs, options, sim_opts, first=result)
    committed = [
        tc
        for tc in sim.contact_times_s
        if any(
            not r.prefix_clear and r.time_s - 1e-6 <= tc <= r.time_s + START_DELAY_S + 0.02
            for r in sim.replans
        )
    ]
    row.update(
        rejected_draws=rej1 + rej2,
        dropped=(dev1 is None) + (dev2 is None),
        collisions_committed=len(committed),
        collisions_other=sim.collisions - len(committed),
        warm_up_s=sim.warm_up_s,
        latencies=[r.latency_s for r in sim.replans],
        late=sum(not r.on_time for r in sim.replans),
        replans=len(sim.replans),
        replan_statuses=[r.status for r in sim.replans],
        collisions=sim.collisions,
        min_clearance_m=sim.min_clearance_m,
        arrived=sim.arrival_s is not None,
        arrival_s=sim.arrival_s,
    )
    return row


def _median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def summarise(rows: list[dict[str, Any]], seeds: int) -> str:
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    out = [
        "| scene | plans found | first plan s, median / p95 (target <= 1.5 / <= 4) | median duration (s) | replans "
        "| late | latency p50 / p95 / max (s) | escapes | collisions: in a committed prefix / other | arrived |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    all_lat: list[float] = []
    for sc in scenes:
        rs = [r for r in rows if r["scene"] == sc]
        found = [r for r in rs if r["status"] in ("optimal", "seed_only")]
        lat = [x for r in found for x in r.get("latencies", [])]
        all_lat += lat
        out.append(
            f"| {sc} | {len(found)}/{len(rs)} | {_median([r['plan_time_s'] for r in rs]):.2f} / "
            f"{_pct([r['plan_time_s'] for r in rs], 95):.2f} | "
            f"{_median([r['duration_s'] for r in found]):.2f} | {sum(r.get('replans', 0) for r in found)} | "
            f"{sum(r.get('late', 0) for r in found)} | {_pct(lat, 50):.3f} / {_pct(lat, 95):.3f} / "
            f"{max(lat, default=float('nan')):.3f} | "
            f"{sum(s == 'escape' for r in found for s in r.get('replan_statuses', []))} | "
            f"{sum(r.get('collisions_committed', 0) for r in found)} / "
            f"{sum(r.get('collisions_other', 0) for r in found)} | {sum(bool(r.get('arrived')) for r in found)}"
            f"/{len(found)} |"
        )
    out.append("")
    out.append(
        f"All replans: {len(all_lat)}, latency p50 {_pct(all_lat, 50):.3f} s, p95 {_pct(all_lat, 95):.3f} s "
        f"(start delay 0.400 s), {seeds} seeds per scene. Deviation draws rejected as ambushes: "
        f"{sum(r.get('rejected_draws', 0) for r in rows)}; deviations dropped (every draw an ambush): "
        f"{sum(r.get('dropped', 0) for r in rows)}."
    )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--counts", type=int, nargs="+", default=[3, 5, 8], help="moving obstacles per scene")
    ap.add_argument("--no-gate", action="store_true", help="skip the gate, doorway and clutter scenes")
    ap.add_argument(
        "--scenes", nargs="+", default=None, help="only these scenes (e.g. gate doorway traffic-3)"
    )
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    args = ap.parse_args(argv)
    names = [f"traffic-{k}" for k in args.counts] + ([] if args.no_gate else list(SCENES))
    if args.scenes:
        names = [n for n in names if n in args.scenes]
    jobs = [(n, s) for n in names for s in range(args.seeds)]
    t0 = time.perf_counter()
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            rows = list(pool.map(run_one, jobs))
    else:
        rows = [run_one(j) for j in jobs]
    table = summarise(rows, args.seeds)
    sys.stdout.write(table + f"\n\nwall time {time.perf_counter() - t0:.0f} s, {args.workers} worker(s)\n")
    if args.csv:
        keys = sorted({k for r in rows for k in r})
        with args.csv.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    if args.md:
        args.md.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
