"""The bounded NLP cache (``kinopt.ocp.cache``) and the NLP size model (``kinopt.ocp.nlp_size``).

The LRU type: bounded by entries and by bytes, least recently used dropped first (a hit refreshes), an entry
larger than the whole byte bound not kept, new bounds applied at once, counts for the metrics, one entry per
key under concurrent builds. The process's NLP cache: both transcriptions store their solvers in it with an
estimated size, evict the least recently used shape once full, rebuild an evicted one, and refuse to build an
NLP that could never fit. The size model never under-estimates a built NLP and stays within 1.5 times it.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest

from kinopt.core.errors import ErrorCode, ResourceLimitError
from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene, Sphere
from kinopt.core.problem import GoalRegion, Objective, PlanningProblem
from kinopt.core.vehicle import Body
from kinopt.ocp import contingency, min_time
from kinopt.ocp.cache import NLP_CACHE, LRUCache, check_fits, configure_nlp_cache
from kinopt.ocp.nlp_size import (
    BYTES_PER_ENTRY,
    BYTES_PER_INSTRUCTION,
    NLPShape,
    solver_bytes,
    solver_entries,
    solver_instructions,
)
from kinopt.ocp.obstacles import MovingShape
from kinopt.ocp.options import OCPOptions, OCPSolver
from kinopt.ocp.warm_start import guide_warm_start


# --- the LRU type ---------------------------------------------------------------------------------------------
def test_the_entries_bound_drops_the_least_recently_used() -> None:
    c: LRUCache[str, int] = LRUCache("t", max_entries=2, max_bytes=100)
    c.put("a", 1, 10)
    c.put("b", 2, 10)
    assert c.get("a") == 1  # a is now the most recently used
    c.put("c", 3, 10)
    assert c.keys() == ["a", "c"] and "b" not in c
    st = c.stats()
    assert (st.entries, st.bytes, st.evictions, st.hits, st.misses) == (2, 20, 1, 1, 3)


def test_the_bytes_bound_drops_until_the_sizes_fit() -> None:
    c: LRUCache[str, int] = LRUCache("t", max_entries=10, max_bytes=100)
    for k, n in (("a", 40), ("b", 40), ("c", 15)):
        c.put(k, 0, n)
    c.put("d", 0, 50)  # 145 bytes: a goes, then 105: b goes
    assert c.keys() == ["c", "d"]
    assert c.stats().bytes == 65 and c.stats().evictions == 2


def test_an_entry_larger_than_the_bound_is_used_once_and_not_kept() -> None:
    c: LRUCache[str, str] = LRUCache("t", max_entries=10, max_bytes=100)
    c.put("small", "s", 10)
    assert c.put("huge", "h", 101) == "h"
    assert c.keys() == ["small"]
    assert c.stats().rejected == 1 and c.stats().evictions == 0


def test_new_bounds_apply_at_once_and_discard_is_not_an_eviction() -> None:
    c: LRUCache[int, int] = LRUCache("t", max_entries=10, max_bytes=1000)
    for k in range(5):
        c.put(k, k, 100)
    c.resize(max_entries=3, max_bytes=1000)
    assert c.keys() == [2, 3, 4] and c.stats().evictions == 2
    c.resize(max_entries=3, max_bytes=150)
    assert c.keys() == [4]
    assert c.discard(lambda k: k == 4) == 1 and len(c) == 0
    assert c.stats().evictions == 4 and c.stats().bytes == 0
    with pytest.raises(ValueError):
        c.resize(0, 10)


def test_the_first_value_stored_for_a_key_wins() -> None:
    c: LRUCache[str, object] = LRUCache("t", max_entries=4, max_bytes=1000)
    first, second = object(), object()
    assert c.put("k", first, 10) is first
    assert c.put("k", second, 10) is first  # built twice concurrently: one solver per shape
    value, cached = c.get_or_build("k", lambda: (second, 10))
    assert value is first and cached
    value, cached = c.get_or_build("j", lambda: (second, 10))
    assert value is second and not cached


def test_concurrent_use_keeps_both_bounds() -> None:
    c: LRUCache[int, int] = LRUCache("t", max_entries=8, max_bytes=800)
    barrier = threading.Barrier(4)

    def worker(offset: int) -> None:
        barrier.wait()
        for k in range(200):
            key = (k * 7 + offset) % 50
            c.get_or_build(key, lambda key=key: (key, 10 + key % 90))
            assert len(c) <= 8

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    st = c.stats()
    assert st.entries <= 8 and st.bytes <= 800
    assert st.bytes == sum(10 + k % 90 for k in c.keys())  # noqa: SIM118 (keys() copies under the lock)
    assert st.hits + st.misses == 800


# --- the process's NLP cache ------------------------------------------------------------------------------------
@pytest.fixture
def bounded() -> Iterator[None]:
    """The NLP cache emptied (every kind of NLP: whichever tests ran before), and its bounds restored
    afterwards."""
    st = NLP_CACHE.stats()
    NLP_CACHE.discard(lambda _k: True)
    yield
    configure_nlp_cache(st.max_entries, st.max_bytes)
    min_time.clear_cache()


def _problem(obstacles: tuple = ()) -> PlanningProblem:
    scene = Scene(Room((0.0, 0.0, 0.0), (10.0, 4.0, 3.0)), obstacles)
    return PlanningProblem(scene, (1.0, 2.0, 1.5, 0.0, 0.0, 0.0), GoalRegion((9.0, 2.0, 1.5), 0.3))


def _solve(problem: PlanningProblem, intervals: int) -> min_time.OCPResult:
    warm = guide_warm_start(problem, np.array([problem.start[:3], problem.goal.center]))
    return min_time.MinTimeOCP(problem, OCPOptions(intervals=intervals)).solve(warm)


@pytest.mark.slow
def test_the_nlp_cache_evicts_the_least_recently_used_shape(bounded: None) -> None:
    configure_nlp_cache(max_entries=2, max_bytes=NLP_CACHE.max_bytes)
    # The counters are the process's: whatever earlier tests left cached was just evicted, so count from here.
    evicted_before = NLP_CACHE.stats().evictions
    p = _problem()
    a = _solve(p, 10)
    b = _solve(p, 12)
    assert not a.cached and not b.cached
    assert _solve(p, 10).cached  # 10 is now more recent than 12
    c = _solve(p, 14)  # evicts 12
    assert not c.cached
    assert sorted(k.intervals for k in min_time._CACHE) == [10, 14]
    assert not _solve(p, 12).cached  # rebuilt
    st = NLP_CACHE.stats()
    assert st.entries == 2 and st.evictions - evicted_before == 2
    # Each entry is stored with the estimated size of its solver.
    sizes = sum(solver_bytes(NLP_CACHE.get(k).solver) for k in min_time._CACHE)  # type: ignore[union-attr]
    assert st.bytes == sizes > 0


@pytest.mark.slow
def test_the_nlp_cache_keeps_within_its_bytes(bounded: None) -> None:
    p = _problem()
    _solve(p, 18)  # the largest of the loop below
    largest = NLP_CACHE.stats().bytes
    estimate = min_time._shape(min_time.MinTimeOCP(p)._key(OCPSolver.IPOPT, 18)).bytes
    # Room for each estimate (a build is refused beyond it) and for two of the largest, not for five.
    bound = max(int(2.5 * largest), estimate)
    assert bound < 5 * largest
    configure_nlp_cache(max_entries=100, max_bytes=bound)
    for n in (10, 12, 14, 16, 18):
        _solve(p, n)
        assert NLP_CACHE.stats().bytes <= bound
    assert 1 <= NLP_CACHE.stats().entries <= 4
    assert NLP_CACHE.stats().evictions >= 1


def test_an_nlp_that_cannot_fit_the_cache_is_refused_before_it_is_built(bounded: None) -> None:
    configure_nlp_cache(max_entries=4, max_bytes=1 << 20)  # 1 MiB: not even the smallest lab NLP
    builds = NLP_CACHE.stats().misses
    with pytest.raises(ResourceLimitError) as info:
        _solve(_problem(), 40)
    assert info.value.code is ErrorCode.RESOURCE_LIMIT
    assert info.value.field == "options.ocp_intervals"
    assert len(min_time._CACHE) == 0 and NLP_CACHE.stats().misses == builds  # nothing was built


def test_check_fits_names_what_makes_the_nlp_large(bounded: None) -> None:
    configure_nlp_cache(max_entries=4, max_bytes=50 << 20)
    check_fits(NLPShape(40), "x")
    with pytest.raises(ResourceLimitError) as info:
        check_fits(NLPShape(40, statics=(0, 200, 0)), "x")
    assert info.value.field == "scene.obstacles"
    with pytest.raises(ResourceLimitError) as info:
        check_fits(NLPShape(40, moving_boxes=16, waypoints=64), "x")
    assert info.value.field == "scene.moving_obstacles"


# --- the size model ---------------------------------------------------------------------------------------------
ONE = Body()
TWO = Body(((0.1, 0.0, 0.0), (-0.1, 0.0, 0.0)), (0.15, 0.15))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("n", "body", "counts", "moving", "objective", "solver"),
    [
        (20, ONE, (1, 2, 3), MovingShape(), Objective.MIN_TIME, OCPSolver.IPOPT),
        (20, TWO, (2, 2, 2), MovingShape(4, 4, 8), Objective.MIN_TIME, OCPSolver.IPOPT),
        (30, TWO, (5, 0, 1), MovingShape(4, 0, 4), Objective.TIME_ENERGY, OCPSolver.IPOPT),
        (40, ONE, (0, 0, 30), MovingShape(), Objective.MIN_TIME, OCPSolver.IPOPT),
        (20, ONE, (1, 1, 1), MovingShape(), Objective.MIN_TIME, OCPSolver.FATROP),
    ],
)
def test_the_size_model_never_underestimates_a_built_nlp(
    n: int,
    body: Body,
    counts: tuple[int, int, int],
    moving: MovingShape,
    objective: Objective,
    solver: OCPSolver,
) -> None:
    key = min_time._ShapeKey(n, counts, body, objective, 100, 1e-6, True, solver, moving)
    if solver is OCPSolver.FATROP:
        obstacles = (
            Sphere((5.0, 1.0, 1.5), 0.3),
            Box((5.0, 3.0, 0.5), (0.5, 0.5, 0.5)),
            Cylinder((3.0, 3.2), 0.2, 0, 3),
        )
        p = _problem(obstacles)
        warm = guide_warm_start(p, np.array([p.start[:3], p.goal.center]))
        from kinopt.ocp.bounds import problem_data

        built = min_time._build_fatrop(key, len(problem_data(p, OCPOptions(), 0, warm, n, None).parameters))
    else:
        built = min_time._build(key)
    actual = solver_instructions(built.solver)
    shape = min_time._shape(key)
    if solver is OCPSolver.FATROP:  # one unrolled SX graph
        assert actual <= shape.instructions <= 1.5 * actual
        assert solver_bytes(built.solver) == actual * BYTES_PER_INSTRUCTION
        return
    # IPOPT's is assembled from one interval's SX functions (ocp.interval_nlp): their instructions do not grow
    # with the intervals, the assembly's entries do.
    assert shape.structured
    assert actual <= shape.interval_instructions <= 1.5 * actual + 1000
    entries = solver_entries(built.solver)
    assert 0 < entries <= shape.entries <= 3 * entries
    assert solver_bytes(built.solver) == actual * BYTES_PER_INSTRUCTION + entries * BYTES_PER_ENTRY
    assert solver_bytes(built.solver) <= shape.bytes


@pytest.mark.slow
@pytest.mark.parametrize(
    ("body", "counts", "moving"),
    [
        (ONE, (1, 2, 0), MovingShape()),
        (ONE, (0, 0, 0), MovingShape(4, 0, 4)),
        (TWO, (1, 1, 1), MovingShape()),
    ],
)
def test_the_size_model_covers_the_contingency_nlp(
    body: Body, counts: tuple[int, int, int], moving: MovingShape
) -> None:
    key = contingency._Key(20, 30, counts, body, 100, 1e-6, moving)
    built = contingency._build(key)
    actual = solver_instructions(built.solver)
    assert actual <= contingency._shape(key).instructions <= 1.5 * actual
