"""CloudQuery: exact distances to a point cloud's balls or cubes through a KD-tree (scipy.spatial).

Balls of one radius: the nearest point's distance minus the radius. Cubes (voxels, sizes per point): the
nearest centre's cube is at most U away; a cube whose centre is farther than ``U + reach_max`` (reach: half
its diagonal) cannot be nearer, so the exact distance is the minimum of the exact box distances over the
centres in that ball. Inside overlapping shapes the deepest one counts (as ``Scene.obstacle_distance`` does
for overlapping primitives).
"""

from __future__ import annotations

import itertools
import time

import numpy as np
from scipy.spatial import cKDTree

from kinopt.core.geometry.pointcloud import PointCloudObstacle
from kinopt.core.memo import Memo
from kinopt.core.vehicle import Array

CACHED_QUERIES = 16
_CACHE: Memo[str, CloudQuery] = Memo(CACHED_QUERIES)
_CHUNK = 8192


def _box_sdf(rel: Array, half: Array) -> Array:
    """Signed distance (m,) of offsets rel (m, 3) from cube centres to cubes of half sides half (m,)."""
    q = np.abs(rel) - half[:, None]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(np.max(q, axis=-1), 0.0)


class CloudQuery:
    """Exact signed distances to one posed cloud; :attr:`build_s` is the KD-tree's build time [s]."""

    def __init__(self, cloud: PointCloudObstacle) -> None:
        t0 = time.perf_counter()
        self.cloud = cloud
        R = cloud.rotation
        self._R = R
        # Cubes are measured in the cloud's frame (rotation only: distances do not change).
        self._local = cloud.points @ R if cloud.voxels else cloud.points
        self._tree = cKDTree(self._local)
        if cloud.voxel_sizes is not None:
            self._half = 0.5 * cloud.voxel_sizes
            self._reach_max = float(np.sqrt(3.0) * self._half.max())
        self.build_s = time.perf_counter() - t0

    @property
    def nbytes(self) -> int:
        return int(self._local.nbytes * 2.5)

    def signed_distance(self, p: Array, cap_m: float | None = None) -> Array:
        """(..., 3) -> (...) [m], exact; with ``cap_m``, ``min(distance, cap_m)`` (a far search is slow)."""
        pts = np.asarray(p, dtype=float)
        flat = pts.reshape(-1, 3)
        if not self.cloud.voxels:
            if cap_m is None or cap_m < 0.0:  # a negative cap would hide how deep inside a ball a point is
                d, _ = self._tree.query(flat)
            else:
                d, _ = self._tree.query(flat, distance_upper_bound=cap_m + self.cloud.radius)
                d = np.minimum(d, cap_m + self.cloud.radius)
            return (d - self.cloud.radius).reshape(pts.shape[:-1])
        local = flat @ self._R
        out = np.empty(len(local))
        for lo in range(0, len(local), _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            out[sl] = self._voxel_distance(local[sl])
        return out.reshape(pts.shape[:-1])

    def _voxel_distance(self, q: Array) -> Array:
        _, i = self._tree.query(q)
        upper = _box_sdf(q - self._local[i], self._half[i])
        lists = self._tree.query_ball_point(q, np.maximum(upper, 0.0) + self._reach_max + 1e-12)
        lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        rows = np.repeat(np.arange(len(q)), lens)
        cols = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
        d = _box_sdf(q[rows] - self._local[cols], self._half[cols])
        out = upper.copy()
        np.minimum.at(out, rows, d)
        return out


def cloud_query(cloud: PointCloudObstacle) -> CloudQuery:
    """The process's cached query of ``cloud`` (by digest)."""
    return _CACHE.get_or_build(cloud.digest, lambda: CloudQuery(cloud))
