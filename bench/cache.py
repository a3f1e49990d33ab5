"""NLP cache benchmark: a worker process's memory while it meets many distinct NLP shapes.

    python -m bench.cache [--shapes 100] [--batch 10] [--entries 16] [--mib 768] [--unbounded] [--csv out.csv]

Drives ``--shapes`` distinct minimum-time NLP shapes (intervals 20, 21, ...; every second half of them with one
more obstacle) through one process, each solved once from a straight-line warm start (5 IPOPT iterations: the
build is what is measured), and prints the process's resident memory after each batch of ``--batch`` shapes,
with the NLP cache's entries, estimated size and evictions. With the bounded cache (``kinopt.ocp.cache``) the
resident memory levels off once the cache is full; with ``--unbounded`` (bounds no shape reaches: what
``ocp.min_time`` did before, keeping every shape) it grows with every shape.

Resident memory is read from ``/proc/self/statm`` after ``gc.collect()`` and glibc's ``malloc_trim(0)`` (which
returns freed heap pages to the system, so that what is measured is what is held).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import ctypes
import gc
import sys
import time
from typing import Any

import numpy as np

from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.ocp import cache as nlp_cache
from kinopt.ocp.min_time import MinTimeOCP
from kinopt.ocp.options import OCPOptions
from kinopt.ocp.warm_start import guide_warm_start

PAGE = 4096
MiB = 1 << 20


def say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def rss_bytes() -> int:
    gc.collect()
    with contextlib.suppress(OSError):  # not glibc: the figure then includes freed heap the allocator keeps
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE


def problem(extra: bool) -> PlanningProblem:
    obstacles: tuple[Any, ...] = (Box((5.0, 1.0, 0.5), (1.0, 1.0, 1.0)), Cylinder((3.0, 3.0), 0.3, 0.0, 3.0))
    if extra:
        obstacles += (Box((7.0, 3.2, 2.5), (0.6, 0.6, 0.6)),)
    scene = Scene(Room((0.0, 0.0, 0.0), (10.0, 4.0, 3.0)), obstacles)
    return PlanningProblem(scene, (1.0, 2.0, 1.5, 0.0, 0.0, 0.0), GoalRegion((9.0, 2.0, 1.5), 0.3))


def shapes(n: int) -> list[tuple[int, bool]]:
    """n distinct (intervals, extra obstacle) shapes."""
    half = (n + 1) // 2
    return [(20 + i % half, i >= half) for i in range(n)]


def cache_row() -> tuple[str, str, str]:
    st = nlp_cache.nlp_cache_stats()
    return str(st.entries), f"{st.bytes / MiB:.0f}", str(st.evictions)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", type=int, default=100)
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--entries", type=int, default=None, help="NLP cache entries (default: the library's)")
    ap.add_argument("--mib", type=float, default=None, help="NLP cache bound [MiB] (default: the library's)")
    ap.add_argument("--unbounded", action="store_true", help="no bound any shape reaches (as before)")
    ap.add_argument("--csv", default=None)
    args = ap.parse_args(argv)
    st = nlp_cache.nlp_cache_stats()
    if args.unbounded:
        nlp_cache.configure_nlp_cache(1 << 30, 1 << 50)
    else:
        entries = args.entries or st.max_entries
        nlp_cache.configure_nlp_cache(entries, int(args.mib * MiB) if args.mib else st.max_bytes)
    st = nlp_cache.nlp_cache_stats()
    bound = (
        "unbounded" if args.unbounded else f"bounded: {st.max_entries} entries, {st.max_bytes / MiB:.0f} MiB"
    )
    problems = {False: problem(False), True: problem(True)}
    warms = {k: guide_warm_start(p, np.array([p.start[:3], p.goal.center])) for k, p in problems.items()}
    options = OCPOptions(max_iter=5)
    say(f"NLP cache {bound}; {args.shapes} shapes, RSS after each batch of {args.batch}")
    say(f"{'shapes':>6} {'RSS MiB':>8} {'entries':>7} {'cache MiB':>9} {'evictions':>9} {'time s':>7}")
    rows = [("shapes", "rss_mib", "entries", "cache_mib", "evictions", "time_s")]
    base = rss_bytes()
    say(f"{0:>6} {base / MiB:>8.0f} {'':>7} {'':>9} {'':>9} {0.0:>7.1f}")
    t0 = time.perf_counter()
    for i, (n, extra) in enumerate(shapes(args.shapes), start=1):
        MinTimeOCP(problems[extra], options).solve(warms[extra], intervals=n)
        if i % args.batch == 0 or i == args.shapes:
            rss = rss_bytes()
            entries, cache_mib, evictions = cache_row()
            took = time.perf_counter() - t0
            say(f"{i:>6} {rss / MiB:>8.0f} {entries:>7} {cache_mib:>9} {evictions:>9} {took:>7.1f}")
            rows.append((str(i), f"{rss / MiB:.1f}", entries, cache_mib, evictions, f"{took:.1f}"))
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            csv.writer(fh).writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
