"""A keyed, thread-safe, least-recently-used cache bounded by entries and by bytes, and the process's NLP cache.

Built NLP solvers are worth keeping (a symbolic build costs 0.1-20 s, a solve from a warm start a few tenths),
but each holds its expression graphs and derivative functions: about 14 MB for the lab at 60 intervals, 750 MB
for eight moving boxes with 64 waypoints each. Kept for ever, every new shape a process meets grows it for good;
so :data:`NLP_CACHE` keeps the most recently used ones within ``max_entries`` and ``max_bytes`` and drops the
least recently used first. An entry's size is given when it is stored (CasADi reports no byte size:
``ocp.nlp_size.solver_bytes`` estimates it from the solver's instruction count). A dropped solver is freed when
the last solve using it returns (a solve holds its own reference), so eviction never disturbs a running solve.

Light (no casadi): the resource model and the service read the bounds and statistics from here.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar, cast

from kinopt.core.errors import ResourceLimitError
from kinopt.ocp.nlp_size import NLPShape, solver_bytes

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

DEFAULT_MAX_ENTRIES = 16
DEFAULT_MAX_BYTES = 768 * 1024 * 1024


@dataclass(frozen=True)
class CacheStats:
    """A cache's state: entries and their estimated bytes now, its bounds, and counts since the process
    started: hits, misses (builds), evictions (entries dropped to stay within the bounds) and rejections
    (entries larger than ``max_bytes`` alone, used once and not kept)."""

    name: str
    entries: int
    bytes: int
    max_entries: int
    max_bytes: int
    hits: int = 0
    misses: int = 0
    evictions: int = 0
    rejected: int = 0


class KeyView(Generic[K]):
    """The keys of one type in a shared cache (a module's own entries): ``len``, ``in`` and iteration."""

    def __init__(self, cache: LRUCache[Hashable, object], kind: type[K]) -> None:
        self._cache, self._kind = cache, kind

    def _mine(self) -> list[K]:
        return [k for k in self._cache.keys() if isinstance(k, self._kind)]  # noqa: SIM118 (a locked copy)

    def __len__(self) -> int:
        return len(self._mine())

    def __iter__(self) -> Iterator[K]:
        return iter(self._mine())

    def __contains__(self, key: object) -> bool:
        return isinstance(key, self._kind) and key in self._cache


class LRUCache(Generic[K, V]):
    """Least-recently-used cache: at most ``max_entries`` entries whose sizes sum to at most ``max_bytes``.

    :meth:`get` marks an entry used; :meth:`put` stores one with its size [bytes] and then drops the least
    recently used others until both bounds hold (an entry larger than ``max_bytes`` on its own is not stored:
    the caller keeps it for its one use). Every method takes the one lock; nothing is built under it."""

    def __init__(self, name: str, max_entries: int = DEFAULT_MAX_ENTRIES, max_bytes: int = DEFAULT_MAX_BYTES):
        _check_bounds(max_entries, max_bytes)
        self.name = name
        self._max_entries, self._max_bytes = max_entries, max_bytes
        self._items: OrderedDict[K, tuple[V, int]] = OrderedDict()
        self._bytes = 0
        self._hits = self._misses = self._evictions = self._rejected = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def __contains__(self, key: object) -> bool:
        with self._lock:
            return key in self._items

    @property
    def max_bytes(self) -> int:
        return self._max_bytes

    def keys(self) -> list[K]:
        """The keys, least recently used first."""
        with self._lock:
            return list(self._items)

    def get(self, key: K) -> V | None:
        """The entry of ``key`` (now the most recently used), or None."""
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            self._items.move_to_end(key)
            self._hits += 1
            return item[0]

    def put(self, key: K, value: V, nbytes: int) -> V:
        """Store ``value`` of ``nbytes`` under ``key`` and return what the cache holds for it: an entry stored
        meanwhile by another thread wins (one solver per shape), so its value is returned instead."""
        if nbytes < 0:
            raise ValueError("an entry's size must be >= 0 bytes")
        with self._lock:
            self._misses += 1  # whoever calls put has built the value
            held = self._items.get(key)
            if held is not None:
                self._items.move_to_end(key)
                return held[0]
            if nbytes > self._max_bytes:
                self._rejected += 1
                return value
            self._items[key] = (value, nbytes)
            self._bytes += nbytes
            self._shrink()
            return value

    def get_or_build(self, key: K, build: Callable[[], tuple[V, int]]) -> tuple[V, bool]:
        """The entry of ``key`` and True, or ``build()``'s value (stored with its size) and False. The build
        runs outside the lock: two threads may build one key at once, and the first one stored is kept."""
        hit = self.get(key)
        if hit is not None:
            return hit, True
        value, nbytes = build()
        return self.put(key, value, nbytes), False

    def resize(self, max_entries: int, max_bytes: int) -> None:
        """New bounds, applied at once (dropping the least recently used entries beyond them)."""
        _check_bounds(max_entries, max_bytes)
        with self._lock:
            self._max_entries, self._max_bytes = max_entries, max_bytes
            self._shrink()

    def discard(self, where: Callable[[K], bool] | None = None) -> int:
        """Drop every entry (or those whose key satisfies ``where``), not counted as evictions; how many."""
        with self._lock:
            gone = [k for k in self._items if where is None or where(k)]
            for k in gone:
                self._bytes -= self._items.pop(k)[1]
            return len(gone)

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(
                self.name,
                len(self._items),
                self._bytes,
                self._max_entries,
                self._max_bytes,
                self._hits,
                self._misses,
                self._evictions,
                self._rejected,
            )

    def _shrink(self) -> None:
        """Drop least recently used entries until both bounds hold (the lock is held)."""
        while self._items and (len(self._items) > self._max_entries or self._bytes > self._max_bytes):
            _, (_, nbytes) = self._items.popitem(last=False)
            self._bytes -= nbytes
            self._evictions += 1


def _check_bounds(max_entries: int, max_bytes: int) -> None:
    if max_entries < 1 or max_bytes < 1:
        raise ValueError("a cache keeps at least one entry and one byte")


# The process's built NLPs, every transcription's (``ocp.min_time``, ``ocp.contingency``): one bound for the
# memory they may hold together. The keys are the modules' own frozen shape keys (distinct types, so they never
# collide).
NLP_CACHE: LRUCache[Hashable, object] = LRUCache("nlp")


def check_fits(shape: NLPShape, what: str) -> None:
    """Refuse to build an NLP whose estimated memory (``ocp.nlp_size``) exceeds what this process's NLP cache
    may hold at all: a ``ResourceLimitError`` naming the request field that makes it large. The resource model
    (``planning.resources``) refuses requests whose NLPs are too large before planning; this guards the part
    it cannot know beforehand (which static obstacles the refinement brings into the NLP) and callers that
    bypass it."""
    limit = NLP_CACHE.max_bytes
    if shape.bytes <= limit:
        return
    parts = {
        "options.ocp_intervals": shape.interval_part(),
        "scene.obstacles": shape.static_part(),
        "scene.moving_obstacles": shape.moving_part(),
    }
    field = max(parts, key=lambda k: parts[k])
    raise ResourceLimitError(
        f"{what} ({shape.intervals} intervals, {sum(shape.statics)} static and "
        f"{shape.moving_spheres + shape.moving_boxes} moving obstacles (padded), {shape.body_spheres} body "
        f"spheres) would hold about {shape.bytes / 2**20:.0f} MiB, more than this process's NLP cache may "
        f"({limit / 2**20:.0f} MiB)",
        field=field,
    )


def configure_nlp_cache(max_entries: int, max_bytes: int) -> None:
    """Bound this process's NLP cache (a worker is told at start-up, from the server's ``Settings``)."""
    NLP_CACHE.resize(max_entries, max_bytes)


def nlp_cache_stats() -> CacheStats:
    return NLP_CACHE.stats()


class BuiltNLP(Protocol):
    """What an OCP module caches per NLP shape: at least its CasADi solver (whose size is estimated)."""

    @property
    def solver(self) -> Any: ...


B = TypeVar("B", bound=BuiltNLP)


def cached_nlp(
    key: Hashable, kind: type[B], shape: NLPShape, what: str, build: Callable[[], B]
) -> tuple[B, bool]:
    """The NLP of ``key`` from :data:`NLP_CACHE` and True; else ``build()`` now (refused first when it would
    not fit the cache at all, :func:`check_fits`; ``what`` names it in that error), stored with its estimated
    size, and False."""
    hit = NLP_CACHE.get(key)
    if isinstance(hit, kind):
        return hit, True
    check_fits(shape, what)
    built = build()
    return cast(B, NLP_CACHE.put(key, built, solver_bytes(built.solver))), False
