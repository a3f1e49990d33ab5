"""Memo: a small thread-safe cache of built objects (grids, guides, distance fields, asset queries), the least
recently used dropped beyond its size. A known lab is planned in many times; what is built once per scene or
asset is kept for the next request. The build runs outside the lock: two threads may build one key at once,
and the last one stored is kept (both are equal)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class Memo(Generic[K, V]):
    """At most ``size`` built values by key."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: K) -> V | None:
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
            return hit

    def get_or_build(self, key: K, build: Callable[[], V]) -> V:
        """The value of ``key``, built by ``build()`` and kept when it is not there."""
        hit = self.get(key)
        if hit is not None:
            return hit
        value = build()
        with self._lock:
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return value

    def __contains__(self, key: object) -> bool:
        with self._lock:
            return key in self._items

    def values(self) -> Iterator[V]:
        """The values now (a copy: safe against concurrent builds)."""
        with self._lock:
            return iter(list(self._items.values()))

    def items(self) -> Iterator[tuple[K, V]]:
        """The (key, value) pairs now (a copy)."""
        with self._lock:
            return iter(list(self._items.items()))

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
