"""MeshQuery: exact signed distances to one posed mesh, vectorised, independent of FCL (the verifier's second
method).

Distances come from a triangle BVH (``core.geometry.bvh``), exact within a cap: :data:`EXACT_BAND_M` by
default, less when the caller only compares against a threshold (``Scene.clearance(p, cap_m)``). Points with
nothing nearer than the cap cost a few box tests and get a lower bound at least the cap.

The side of a solid: for a point with an exact answer, the sign of ``(p - q) . n`` with q the closest point
and n the angle-weighted pseudo-normal of its feature (face, edge or vertex; Baerentzen and Aanaes 2005),
exact for a watertight, consistently oriented mesh. For a capped point (farther than the cap, which is
raised to :attr:`MeshQuery.sign_reach_m` for a solid), an inside/outside voxel grid filled once: cells whose
centre is provably farther than half a cell diagonal from the surface, joined face to face, lie on one side
each (two such neighbours cannot have the surface between them), and each component's side is the exact
sign at one of its cells.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from kinopt.core.geometry.bvh import TriangleBVH
from kinopt.core.geometry.mesh import EXACT_BAND_M, MeshMode, MeshObstacle, edge_keys
from kinopt.core.memo import Memo
from kinopt.core.vehicle import Array

log = logging.getLogger(__name__)

SIGN_CELL_M = 0.1  # inside/outside grid cell for capped points of a solid
MAX_SIGN_CELLS = 4_000_000  # the cell grows for larger meshes (one byte a cell)
CACHED_QUERIES = 16
_CACHE: Memo[str, MeshQuery] = Memo(CACHED_QUERIES)
# A query's build (the BVH and a solid's pseudo-normals) costs about 12 us a triangle on the development
# machine (3.9 s for 327 680). It cannot be stopped, so a plan prices it first (:func:`build_cost_s`); the rate
# is learned per process from the last build of a mesh large enough to time.
_BUILD_S_PER_TRIANGLE = [12e-6]
_TIMED_TRIANGLES = 10_000


class MeshQuery:
    """Exact distances to one posed mesh (see the module docstring). Build cost: the BVH and, for a solid,
    the pseudo-normals (the inside grid is filled on the first capped query); :attr:`build_s` says how long
    the build took."""

    def __init__(self, mesh: MeshObstacle) -> None:
        t0 = time.perf_counter()
        self.mesh = mesh
        # A solid of several closed parts whose boxes overlap may interpenetrate (a CAD export of parts):
        # inside one part, the nearest surface can be another's, seen from its outside, and the pseudo-normal
        # would call the point outside. Each part then answers alone and the deepest counts (as overlapping
        # primitives do in ``Scene.obstacle_distance``).
        self._parts = _overlapping_parts(mesh) if mesh.solid else []
        tri = mesh.triangles
        self._bvh = TriangleBVH(tri)
        self._solid = mesh.solid
        lo, hi = mesh.aabb()
        cells = float(np.prod((hi - lo) / SIGN_CELL_M + 4.0))
        self._cell = SIGN_CELL_M * max(1.0, (cells / MAX_SIGN_CELLS) ** (1.0 / 3.0))
        self._inside: NDArray[np.bool_] | None = None
        self._lock = threading.Lock()
        if self._solid:
            self._pseudo_normals(tri)
        self.build_s = time.perf_counter() - t0
        if len(tri) >= _TIMED_TRIANGLES and not self._parts:
            _BUILD_S_PER_TRIANGLE[0] = self.build_s / len(tri)
        log.info(
            "mesh %s: %d triangles, BVH of depth %d in %.2f s",
            mesh.source or mesh.digest[:8],
            len(tri),
            self._bvh.depth,
            self.build_s,
        )

    @property
    def nbytes(self) -> int:
        """Approximate memory held [bytes]: the BVH and triangles, normals, the sign grid."""
        n = self._bvh.nbytes
        if self._solid:
            n += self._face_n.nbytes * 4 + self._vert_n.nbytes
        if self._inside is not None:
            n += self._inside.nbytes
        return n

    @property
    def sign_reach_m(self) -> float:
        """How far from the surface a point must be for the inside grid to tell its side [m]: its cell's centre
        is within half a diagonal of it, and a cell counts only when its centre is more than half a diagonal
        from the surface."""
        return 2.0 * self._half_diag * 1.001

    @property
    def _half_diag(self) -> float:
        return 0.5 * self._cell * math.sqrt(3.0)

    def _pseudo_normals(self, tri: Array) -> None:
        faces: NDArray[np.int64] = np.asarray(self.mesh.faces, dtype=np.int64)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn = cross / np.linalg.norm(cross, axis=1, keepdims=True)
        self._face_n = fn
        # Edge pseudo-normals: the sum of the two faces' normals (watertight: exactly two).
        _, inv = np.unique(edge_keys(faces)[1], return_inverse=True)
        inv = inv.reshape(-1)
        edge_n = np.zeros((int(inv.max()) + 1, 3))
        np.add.at(edge_n, inv, np.tile(fn, (3, 1)))
        k = len(faces)
        self._edge_n = edge_n[inv.reshape(3, k).T]  # (k, 3): edges ab, bc, ca of each face
        # Vertex pseudo-normals: face normals weighted by the face's angle at the vertex.
        vert_n = np.zeros((len(self.mesh.vertices), 3))
        for corner in range(3):
            e1 = tri[:, (corner + 1) % 3] - tri[:, corner]
            e2 = tri[:, (corner + 2) % 3] - tri[:, corner]
            cosang = np.einsum("ij,ij->i", e1, e2) / (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))
            ang = np.arccos(np.clip(cosang, -1.0, 1.0))
            np.add.at(vert_n, faces[:, corner], fn * ang[:, None])
        self._vert_n = vert_n

    def _sign(self, p: Array, q: Array, tri: NDArray[np.int64], feature: NDArray[np.int64]) -> Array:
        """-1 inside, +1 outside for points p (m, 3) with closest points q on triangles tri, features feature."""
        n = self._face_n[tri].copy()
        for code, e in ((1, 0), (2, 1), (3, 2)):
            m = feature == code
            n[m] = self._edge_n[tri[m], e]
        for code, corner in ((4, 0), (5, 1), (6, 2)):
            m = feature == code
            n[m] = self._vert_n[self.mesh.faces[tri[m], corner]]
        side = np.einsum("ij,ij->i", p - q, n)
        return np.where(side < 0.0, -1.0, 1.0)

    def _inside_grid(self) -> NDArray[np.bool_]:
        with self._lock:
            if self._inside is None:
                self._inside = self._fill_inside()
            return self._inside

    def _fill_inside(self) -> NDArray[np.bool_]:
        lo, hi = self.mesh.aabb()
        c = self._cell
        self._g_lo = lo - 2 * c
        shape = np.maximum(np.ceil((hi - lo + 4 * c) / c).astype(int), 1)
        self._g_shape = shape
        axes = [self._g_lo[i] + c * (np.arange(shape[i]) + 0.5) for i in range(3)]
        centers = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        hd = self._half_diag
        d, _, _, _, _ = self._bvh.nearest(centers, hd * 1.0005)
        free = (d > hd).reshape(tuple(shape))
        labels, n = ndimage.label(free)
        inside = np.zeros(n + 1, dtype=bool)
        if n:
            # One cell per component; its exact sign is the component's side.
            reps = np.asarray(ndimage.maximum_position(free, labels, np.arange(1, n + 1)), dtype=np.int64)
            pts = self._g_lo + c * (reps.reshape(n, 3) + 0.5)
            _, tri, feature, q, _ = self._bvh.nearest(pts)
            inside[1:] = self._sign(pts, q, tri, feature) < 0.0
        return inside[labels] & free

    def far_inside(self, p: Array) -> NDArray[np.bool_]:
        """Whether points (m, 3) lie inside the solid; valid for points farther than :attr:`sign_reach_m`
        from the surface."""
        grid = self._inside_grid()
        pts = np.asarray(p, dtype=float).reshape(-1, 3)
        idx = np.floor((pts - self._g_lo) / self._cell).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < self._g_shape), axis=1)
        out = np.zeros(len(pts), dtype=bool)
        i = idx[ok]
        out[ok] = grid[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def signed_distance(self, p: Array, cap_m: float | None = None) -> Array:
        """(..., 3) -> (...) [m]: negative inside a solid. Exact outside within ``cap_m`` (default
        :data:`EXACT_BAND_M`) and inside to a depth of :attr:`sign_reach_m`; elsewhere a value on the right side
        and never above the true signed distance: at least the cap outside, minus an upper bound of the depth
        inside (what every consumer needs: a clearance compared with a threshold below the cap, or a lower
        bound)."""
        pts = np.asarray(p, dtype=float)
        flat = pts.reshape(-1, 3)
        if self._parts:
            parts = [part.signed_distance(flat, cap_m) for part in self._parts]
            return np.min(parts, axis=0).reshape(pts.shape[:-1])
        cap = EXACT_BAND_M if cap_m is None else float(cap_m)
        if not self._solid:
            return self._bvh.nearest(flat, cap)[0].reshape(pts.shape[:-1])
        # Signs first, within the inside grid's reach (cheap even deep inside, where many triangles are
        # nearly equidistant); then the outside points the cap asks more of.
        reach = self.sign_reach_m
        d, tri, feature, q, upper = self._bvh.nearest(flat, reach)
        out = d
        hit = np.flatnonzero(tri >= 0)
        out[hit] *= self._sign(flat[hit], q[hit], tri[hit], feature[hit])
        far = np.flatnonzero(tri < 0)
        if far.size:
            inside = self.far_inside(flat[far])
            deep = far[inside]
            out[deep] = -upper[deep]
            outside = far[~inside]
            if cap > reach and outside.size:
                out[outside] = self._bvh.nearest(flat[outside], cap)[0]
        return out.reshape(pts.shape[:-1])


def _overlapping_parts(mesh: MeshObstacle) -> list[MeshQuery]:
    """One query per connected part (faces joined by shared vertices) when the parts' boxes overlap, else
    none (disjoint closed parts: the nearest surface of a point inside one is its own)."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    n = len(mesh.vertices)
    rows = np.repeat(faces[:, 0], 2)
    cols = faces[:, 1:].reshape(-1)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    if count < 2:
        return []
    part_of_face = label[faces[:, 0]]
    v = mesh.vertices
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, label, v)
    np.maximum.at(hi, label, v)
    overlap = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    np.fill_diagonal(overlap, False)
    if not overlap.any():
        return []
    out = []
    for k in range(count):
        mine = faces[part_of_face == k]
        used, inverse = np.unique(mine, return_inverse=True)
        name = f"{mesh.source or mesh.name or 'mesh'} part {k}"
        part = MeshObstacle(v[used], inverse.reshape(mine.shape), MeshMode.SOLID, name, mesh.source)
        out.append(MeshQuery(part))
    return out


def build_cost_s(meshes: list[MeshObstacle]) -> float:
    """Estimated time [s] to build the queries of ``meshes`` not yet cached in this process (0 when all are;
    a solid of overlapping parts also builds one per part, about as much again, not counted)."""
    todo = {m.digest: m for m in meshes if m.digest not in _CACHE}
    triangles = sum(len(m.faces) for m in todo.values())
    return _BUILD_S_PER_TRIANGLE[0] * float(triangles)


def mesh_query(mesh: MeshObstacle) -> MeshQuery:
    """The process's cached query of ``mesh`` (by digest: the same asset in the same pose is built once)."""
    return _CACHE.get_or_build(mesh.digest, lambda: MeshQuery(mesh))


def cache_info() -> dict[str, Any]:
    queries = list(_CACHE.values())
    return {"entries": len(queries), "bytes": sum(q.nbytes for q in queries)}
