"""Meshes and clouds as obstacles: the mesh lab against the same lab as primitives, field and query build costs
per asset size, large assets within the budget, and the two verification methods' agreement.

    python -m bench.mesh [--seeds 20] [--sizes] [--large] [--agree 1000] [--budget 30] [--queries]

1. ``examples/mesh_lab.json`` (one STL), ``examples/mesh_lab_primitives.json`` (the same six boxes) and
   ``examples/mesh_lab_cloud.json`` (a point cloud of the same surfaces), each planned with seeds 0..N-1 in one
   process: status, duration, and the plan's wall time (the first plan of each scene is cold: it builds the
   distance field and the NLPs; the medians are over the warm ones, seeds 1..N-1).
2. ``--sizes``: meshes (icospheres of 1 280 to 81 920 triangles) and clouds (10 000 to 200 000 points) in an
   8 x 6 x 3 m room: the exact-distance structure's and the distance field's build time and memory.
3. ``--large``: a mesh of at least 50 000 triangles and a cloud of at least 200 000 points between start and
   goal, planned cold within ``--budget``.
4. ``--agree N``: N random body-sphere queries near each example asset, FCL against the exact distances: the
   samples the two disagree on (one says clear, the other not).
5. ``--queries``: the exact distance's cost per point against icospheres of 5 120 to 81 920 triangles, by
   default, capped as a threshold test, and near the surface.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

from kinopt.core.geometry.collision import CollisionWorld
from kinopt.core.geometry.mesh import EXACT_BAND_M, MeshObstacle, posed_mesh
from kinopt.core.geometry.meshquery import MeshQuery
from kinopt.core.geometry.pointcloud import posed_cloud
from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.geometry.sdf import build_field, cap_for
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.planning.format import load_request
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ("mesh_lab_primitives.json", "mesh_lab.json", "mesh_lab_cloud.json")
FIELD_CAP_M = cap_for(0.21, 0.05)  # the default body's sphere (0.2 m) and clearance margin (0.01 m)


def say(line: str = "") -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def labs(seeds: int) -> None:
    say(f"1. the mesh lab, {seeds} seeds (medians; wall time over the warm plans, seeds 1..{seeds - 1})")
    say(
        f"{'scene':<28} {'optimal':>7} {'duration s':>10} {'vs boxes':>9} {'cold s':>7} {'warm s':>7} {'x boxes':>7}"
    )
    durations: dict[str, list[float]] = {}
    warm: dict[str, float] = {}
    for name in EXAMPLES:
        problem, options = load_request(ROOT / "examples" / name)
        rows = []
        for s in range(seeds):
            t0 = time.perf_counter()
            result = plan(problem, PlanOptions(**{**options.__dict__, "seed": s}))
            took = time.perf_counter() - t0
            rows.append(
                (str(result.status), result.trajectory.duration if result.trajectory else np.nan, took)
            )
        durations[name] = [d for _, d, _ in rows]
        optimal = sum(st == "optimal" for st, _, _ in rows)
        warm[name] = statistics.median(t for _, _, t in rows[1:]) if seeds > 1 else rows[0][2]
        ratio = [d / b - 1.0 for d, b in zip(durations[name], durations[EXAMPLES[0]], strict=True)]
        say(
            f"{name:<28} {optimal:>4}/{seeds:<2} {np.nanmedian(durations[name]):>10.3f} "
            f"{100 * np.nanmedian(ratio):>+8.2f}% {rows[0][2]:>7.2f} {warm[name]:>7.2f} "
            f"{warm[name] / warm[EXAMPLES[0]]:>7.2f}"
        )
        if name != EXAMPLES[0]:
            worst = np.nanmax(np.abs(ratio))
            say(f"{'':<28} largest |duration difference| over the seeds: {100 * worst:.2f} %")


def _sphere_mesh(subdivisions: int, radius: float, center: tuple[float, float, float]) -> MeshObstacle:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return posed_mesh(s.vertices, s.faces, position=center, mode="solid", name=f"ico{subdivisions}")


def _cloud(n: int, rng: np.random.Generator) -> object:
    """n points on a 1 m sphere's surface and a 2 x 3 m wall (a scan), balls of 5 cm."""
    k = n // 2
    d = rng.normal(size=(k, 3))
    sphere = np.array([4.0, 3.0, 1.5]) + d / np.linalg.norm(d, axis=1, keepdims=True)
    wall = np.c_[np.full(n - k, 6.0), rng.uniform(1.5, 4.5, n - k), rng.uniform(0.0, 2.0, n - k)]
    return posed_cloud(np.vstack([sphere, wall]), radius=0.05, name=f"cloud{n}")


def sizes() -> None:
    say()
    say(
        f"2. build cost per asset size (8 x 6 x 3 m room, field step 0.05 m, cap {FIELD_CAP_M:.1f} m as the OCP uses)"
    )
    say(f"{'asset':<26} {'query s':>8} {'query MB':>8} {'field s':>8} {'field MB':>8} {'field pts':>11}")
    room = Room((0.0, 0.0, 0.0), (8.0, 6.0, 3.0))
    rng = np.random.default_rng(0)
    assets: list[object] = [_sphere_mesh(k, 1.0, (4.0, 3.0, 1.5)) for k in (3, 4, 5, 6)]
    assets += [_cloud(n, rng) for n in (10_000, 50_000, 200_000)]
    for ob in assets:
        t0 = time.perf_counter()
        if isinstance(ob, MeshObstacle):
            q = MeshQuery(ob)
            label, qbytes = f"mesh {len(ob.faces)} triangles", q.nbytes
        else:
            q = ob.query()  # type: ignore[attr-defined]
            label, qbytes = f"cloud {len(ob.points)} points", q.nbytes  # type: ignore[attr-defined]
        query_s = time.perf_counter() - t0
        if isinstance(ob, MeshObstacle):
            from kinopt.core.geometry import meshquery

            meshquery._CACHE.get_or_build(ob.digest, lambda q=q: q)  # the field reuses this query
        field = build_field(Scene(room, (ob,)), 0.05, FIELD_CAP_M)  # type: ignore[arg-type]
        assert field is not None
        pts = int(np.prod(field.shape))
        say(
            f"{label:<26} {query_s:>8.2f} {qbytes / 1e6:>8.1f} {field.build_s:>8.2f} {field.nbytes / 1e6:>8.1f} "
            f"{pts:>11}"
        )


def large(budget_s: float) -> None:
    say()
    say(f"3. large assets planned cold within a {budget_s:.0f} s budget")
    room = Room((0.0, 0.0, 0.0), (8.0, 6.0, 3.0))
    rng = np.random.default_rng(1)
    for ob in (_sphere_mesh(6, 1.0, (4.0, 3.0, 1.5)), _cloud(200_000, rng)):
        problem = PlanningProblem(
            Scene(room, (ob,)),  # type: ignore[arg-type]
            (1.0, 3.0, 1.5, 0.0, 0.0, 0.0),
            GoalRegion((7.0, 3.2, 1.5), 0.3),
        )
        t0 = time.perf_counter()
        result = plan(problem, PlanOptions(seed=0, budget_s=budget_s))
        took = time.perf_counter() - t0
        size = f"{len(ob.faces)} triangles" if isinstance(ob, MeshObstacle) else f"{len(ob.points)} points"  # type: ignore[attr-defined]
        dur = f"{result.trajectory.duration:.3f} s" if result.trajectory else "-"
        say(f"  {size:<18} {result.status!s:<10} duration {dur:<9} planned in {took:.1f} s")


def queries() -> None:
    say()
    say("5. exact-distance cost per point (20 000 random points in an 8 x 6 x 3 m room, a 1 m icosphere)")
    say(
        f"{'triangles':>10} {'default us':>11} {'cap 0.3 us':>11} {'near us':>8}   (near: within 0.5 m of it)"
    )
    rng = np.random.default_rng(3)
    p = rng.uniform((0.0, 0.0, 0.0), (8.0, 6.0, 3.0), (20_000, 3))
    near = p[np.abs(np.linalg.norm(p - (4.0, 3.0, 1.5), axis=1) - 1.0) < 0.5]
    for k in (4, 5, 6):
        q = MeshQuery(_sphere_mesh(k, 1.0, (4.0, 3.0, 1.5)))
        q.signed_distance(p[:10], 0.3)  # the inside grid, filled once
        row = []
        for pts, cap in ((p, None), (p, 0.3), (near, None)):
            t0 = time.perf_counter()
            q.signed_distance(pts, cap)
            row.append((time.perf_counter() - t0) / len(pts) * 1e6)
        say(f"{q.mesh.faces.shape[0]:>10} {row[0]:>11.1f} {row[1]:>11.1f} {row[2]:>8.1f}")


def agree(n: int) -> None:
    say()
    say(f"4. FCL against the exact distances, {n} body-sphere queries (radius 0.2 m) near each asset")
    rng = np.random.default_rng(2)
    for name in EXAMPLES[1:]:
        problem, _ = load_request(ROOT / "examples" / name)
        scene = problem.scene
        (ob,) = scene.obstacles
        world = CollisionWorld(scene)
        p = rng.uniform(scene.room.lo_array, scene.room.hi_array, (20 * n, 3))
        d = ob.signed_distance(p)
        p = p[(d > -0.2) & (d < 0.6)][:n]  # near the surfaces, outside the solid's inside
        dist, hit = world.sphere_clearance(p, 0.2)
        exact = scene.clearance(p) - 0.2
        fcl_clear, exact_clear = ~hit, exact > 0.0
        disagree = int(np.sum(fcl_clear != exact_clear))
        band = ~hit & (exact + 0.2 < EXACT_BAND_M)
        worst = float(np.max(np.abs(dist[band] - exact[band]))) if band.any() else 0.0
        say(
            f"  {name:<22} {len(p)} queries, {disagree} disagreements, largest distance difference {worst:.1e} m"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--sizes", action="store_true")
    ap.add_argument("--large", action="store_true")
    ap.add_argument("--agree", type=int, default=0)
    ap.add_argument("--budget", type=float, default=30.0)
    ap.add_argument("--queries", action="store_true")
    args = ap.parse_args(argv)
    if args.seeds:
        labs(args.seeds)
    if args.sizes:
        sizes()
    if args.large:
        large(args.budget)
    if args.agree:
        agree(args.agree)
    if args.queries:
        queries()
    return 0


if __name__ == "__main__":
    sys.exit(main())
