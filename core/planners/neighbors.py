"""NearestNeighbors: a KD-tree over a weighted state embedding, rebuilt geometrically, plus a small buffer.

The state metric (the mini-project's closeness) is

    d(x, y)^2 = |p_x - p_y|^2 + w_psi^2 * chord(psi_x, psi_y)^2 + w_theta^2 (theta_x - theta_y)^2
                + w_v^2 (v_x - v_y)^2

with ``chord`` the distance between the unit vectors of the two headings (yaw on the circle). The embedding
``(px, py, pz, w_psi cos psi, w_psi sin psi, w_theta theta, w_v v)`` makes it Euclidean, so scipy's cKDTree
answers it exactly. Points added since the last build are scanned linearly; the tree is rebuilt when that
buffer exceeds a fraction of the indexed points, which keeps insertion amortised O(log n).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from kinopt.core.vehicle import Array


class NearestNeighbors:
    """Incremental nearest-neighbour index over embedded points (dimension fixed at construction)."""

    def __init__(self, dim: int, capacity: int = 1024, rebuild_fraction: float = 0.5, min_buffer: int = 64):
        self._data = np.empty((capacity, dim))
        self._n = 0
        self._indexed = 0
        self._tree: cKDTree | None = None
        self._rebuild_fraction = rebuild_fraction
        self._min_buffer = min_buffer

    def __len__(self) -> int:
        return self._n

    def add(self, point: Array) -> None:
        if self._n == len(self._data):
            self._data = np.concatenate([self._data, np.empty_like(self._data)])
        self._data[self._n] = point
        self._n += 1
        if self._n - self._indexed > max(self._min_buffer, self._rebuild_fraction * self._indexed):
            self._tree = cKDTree(self._data[: self._n])
            self._indexed = self._n

    def nearest(self, query: Array) -> tuple[int, float]:
        """Index and distance of the nearest stored point to query (dim,)."""
        best_i, best_d = -1, np.inf
        if self._tree is not None:
            d, i = self._tree.query(query)
            best_i, best_d = int(i), float(d)
        if self._n > self._indexed:
            buf = self._data[self._indexed : self._n]
            dd = np.linalg.norm(buf - query, axis=1)
            j = int(np.argmin(dd))
            if dd[j] < best_d:
                best_i, best_d = self._indexed + j, float(dd[j])
        return best_i, best_d

    def within(self, query: Array, radius: float) -> Array:
        """Indices of all stored points within radius of query."""
        out: list[int] = []
        if self._tree is not None:
            out.extend(self._tree.query_ball_point(query, radius))
        if self._n > self._indexed:
            buf = self._data[self._indexed : self._n]
            out.extend(
                (self._indexed + np.flatnonzero(np.linalg.norm(buf - query, axis=1) <= radius)).tolist()
            )
        return np.asarray(sorted(out), dtype=int)
