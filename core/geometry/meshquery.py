"""MeshQuery: exact point-to-mesh distances, vectorised, independent of FCL (the verifier's second method).

How a query works. The surface is sampled so that every point of every triangle lies within ``eps`` of a
sample (a barycentric lattice per triangle, ``eps`` the covering radius: a sub-triangle's diameter is its
longest edge). For a point p whose nearest sample is ``d_s`` away, the true distance d lies in
``[d_s - eps, d_s]``, and the triangle holding the closest point has a sample within ``d + eps <= d_s + eps``
of p; so the exact distance is the minimum of the exact point-triangle distances (Ericson's regions) over the
triangles of the samples in that ball. Points farther than the band (``core.geometry.mesh.EXACT_BAND_M``) get
the lower bound ``d_s - eps`` instead (no consumer needs far distances exactly; every one needs them never
too large).

The side of a solid: near the surface, the sign of ``(p - q) . n`` with q the closest point and n the
angle-weighted pseudo-normal of its feature (face, edge or vertex; Baerentzen and Aanaes 2005), exact for
a watertight, consistently oriented mesh; far from it, an inside/outside voxel grid filled once (cells whose
centre is provably farther than half a cell diagonal from the surface, joined face to face, are on one side;
those connected to the grid's border are outside).
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from kinopt.core.geometry.mesh import EXACT_BAND_M, MeshObstacle
from kinopt.core.memo import Memo
from kinopt.core.vehicle import Array

log = logging.getLogger(__name__)

SAMPLE_SPACING_M = 0.15  # covering radius of the surface samples (finer on small triangles)
COARSE_SPACING_M = 0.5  # a second, coarse sampling answers far points (a KD-tree search from far is slow)
MAX_SAMPLES = 4_000_000  # the spacing grows for larger surfaces (memory: ~40 bytes a sample)
SIGN_CELL_M = 0.25  # inside/outside grid for far points
_CHUNK = 4096  # query points per batch of candidate pairs
CACHED_QUERIES = 16
_CACHE: Memo[str, MeshQuery] = Memo(CACHED_QUERIES)


def closest_on_triangles(p: Array, a: Array, b: Array, c: Array) -> tuple[Array, NDArray[np.int64]]:
    """Closest points q (m, 3) on triangles (a, b, c) (each (m, 3)) to points p (m, 3), and the feature holding
    q: 0 the face's interior, 1/2/3 the edges ab/bc/ca, 4/5/6 the vertices a/b/c (Ericson, Real-Time
    Collision Detection 5.1.5, vectorised: the first region that matches wins)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = 1.0 / (va + vb + vc)
    conds = [
        (d1 <= 0) & (d2 <= 0),
        (d3 >= 0) & (d4 <= d3),
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        (d6 >= 0) & (d5 <= d6),
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
    ]
    feature = np.select(conds, [4, 5, 1, 6, 3, 2], default=0).astype(np.int64)
    v = np.where(feature == 0, vb * denom, 0.0)
    w = np.where(feature == 0, vc * denom, 0.0)
    q = a + ab * v[:, None] + ac * w[:, None]
    q = np.where((feature == 4)[:, None], a, q)
    q = np.where((feature == 5)[:, None], b, q)
    q = np.where((feature == 6)[:, None], c, q)
    q = np.where((feature == 1)[:, None], a + ab * np.nan_to_num(t_ab)[:, None], q)
    q = np.where((feature == 3)[:, None], a + ac * np.nan_to_num(t_ac)[:, None], q)
    q = np.where((feature == 2)[:, None], b + (c - b) * np.nan_to_num(t_bc)[:, None], q)
    return q, feature


def surface_samples(tri: Array, spacing: float) -> tuple[Array, NDArray[np.int64], float]:
    """Samples (s, 3) on triangles (k, 3, 3), the triangle of each, and their covering radius [m]."""
    edges = np.stack(
        [tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1
    )  # (k, 3, 3)
    longest = np.linalg.norm(edges, axis=2).max(axis=1)
    while True:
        ks = np.maximum(np.ceil(longest / spacing).astype(np.int64), 1)
        if int(np.sum((ks + 1) * (ks + 2) // 2)) <= MAX_SAMPLES:
            break
        spacing *= 1.5
    pts, ids = [], []
    for k in np.unique(ks):
        sel = np.flatnonzero(ks == k)
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = (i + j) <= k
        u, v = i[keep] / k, j[keep] / k  # barycentric weights of corners 1 and 2
        t = tri[sel]
        p = t[:, None, 0] + u[None, :, None] * (t[:, None, 1] - t[:, None, 0])
        p = p + v[None, :, None] * (t[:, None, 2] - t[:, None, 0])
        pts.append(p.reshape(-1, 3))
        ids.append(np.repeat(sel, len(u)))
    eps = float(np.max(longest / ks))
    return np.concatenate(pts), np.concatenate(ids), eps


class MeshQuery:
    """Exact distances to one posed mesh (see the module docstring). Build cost: the samples' KD-tree and, for
    a solid, the pseudo-normals and the inside grid; :attr:`build_s` says how long it took."""

    def __init__(self, mesh: MeshObstacle, spacing_m: float = SAMPLE_SPACING_M) -> None:
        t0 = time.perf_counter()
        self.mesh = mesh
        self.band_m = EXACT_BAND_M
        tri = mesh.triangles
        self._a, self._b, self._c = (np.ascontiguousarray(tri[:, i]) for i in range(3))
        samples, self._sample_tri, self.eps_m = surface_samples(tri, spacing_m)
        self._tree = cKDTree(samples)
        self.samples = len(samples)
        coarse, _, self._eps_coarse = surface_samples(tri, COARSE_SPACING_M)
        self._coarse = cKDTree(coarse)
        self._solid = mesh.solid
        if self._solid:
            self._pseudo_normals(tri)
            self._inside_grid()
        self.build_s = time.perf_counter() - t0
        log.info(
            "mesh %s: %d triangles, %d samples (eps %.3f m) in %.2f s",
            mesh.source or mesh.digest[:8],
            len(tri),
            self.samples,
            self.eps_m,
            self.build_s,
        )

    @property
    def nbytes(self) -> int:
        """Approximate memory held [bytes]: samples and their tree, the triangles, normals, the sign grid."""
        n = self.samples * (3 * 8 + 8 + 16) + 3 * self._a.nbytes
        if self._solid:
            n += self._face_n.nbytes * 3 + self._vert_n.nbytes + self._inside.nbytes
        return n

    def _pseudo_normals(self, tri: Array) -> None:
        faces: NDArray[np.int64] = np.asarray(self.mesh.faces, dtype=np.int64)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn = cross / np.linalg.norm(cross, axis=1, keepdims=True)
        self._face_n = fn
        # Edge pseudo-normals: the sum of the two faces' normals (watertight: exactly two).
        edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        _, inv = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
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

    def _inside_grid(self) -> None:
        lo, hi = self.mesh.aabb()
        c = SIGN_CELL_M
        pad = 2 * c
        self._g_lo = lo - pad
        shape = np.maximum(np.ceil((hi - lo + 2 * pad) / c).astype(int), 1)
        axes = [self._g_lo[i] + c * (np.arange(shape[i]) + 0.5) for i in range(3)]
        centers = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        d_s, _ = self._tree.query(centers, distance_upper_bound=c + self.eps_m)
        free = (d_s - self.eps_m > 0.5 * c * math.sqrt(3)).reshape(tuple(shape))  # inf (far): free
        labels, _ = ndimage.label(free)
        border = np.unique(
            np.concatenate(
                [labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(), labels[:, -1].ravel()]
                + [labels[:, :, 0].ravel(), labels[:, :, -1].ravel()]
            )
        )
        self._inside = free & ~np.isin(labels, border)
        self._free = free
        self._g_shape = shape

    def coarse_nearest(self, p: Array) -> tuple[Array, Array]:
        """Distance (m,) to the nearest coarse surface sample (an upper bound of the distance) and its index."""
        d, i = self._coarse.query(np.asarray(p, dtype=float).reshape(-1, 3))
        return d, i

    @property
    def sign_reach_m(self) -> float:
        """How far from the surface a point must be for :meth:`far_inside` to tell its side [m]: its cell's
        centre is within half a diagonal of it, and the cell is filled only when its centre is provably more
        than half a diagonal (plus the sampling's covering radius) away."""
        return SIGN_CELL_M * math.sqrt(3.0) + self.eps_m

    def far_inside(self, p: Array) -> NDArray[np.bool_]:
        """Whether points (m, 3) lie inside the solid; valid for points farther than :attr:`sign_reach_m`
        from the surface."""
        return self._far_inside(np.asarray(p, dtype=float).reshape(-1, 3))

    def _far_inside(self, p: Array) -> NDArray[np.bool_]:
        """Whether points (m, 3) farther than the band from the surface lie inside the solid."""
        idx = np.floor((p - self._g_lo) / SIGN_CELL_M).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < self._g_shape), axis=1)
        out = np.zeros(len(p), dtype=bool)
        i = idx[ok]
        out[ok] = self._inside[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def _nearest(self, p: Array, band: float) -> tuple[Array, Array]:
        """(distance to the nearest fine sample, +inf beyond ``band + eps``; a lower bound of the true
        distance) for points p (m, 3): far points are bounded from the coarse samples."""
        d_s, _ = self._tree.query(p, distance_upper_bound=band + self.eps_m + 1e-9)
        lower = d_s - self.eps_m
        far = np.flatnonzero(~np.isfinite(d_s))
        if far.size:
            d_c, _ = self._coarse.query(p[far])
            lower[far] = np.maximum(d_c - self._eps_coarse, band)
        return d_s, lower

    def distance(self, p: Array) -> tuple[Array, NDArray[np.bool_]]:
        """Unsigned distance (m,) [m] of points p (m, 3), and whether each is exact (else the lower bound)."""
        d_s, lower = self._nearest(p, self.band_m)
        out = np.maximum(lower, 0.0)
        near = np.flatnonzero(np.isfinite(d_s) & (lower <= self.band_m))
        exact = np.zeros(len(p), dtype=bool)
        for lo in range(0, len(near), _CHUNK):
            idx = near[lo : lo + _CHUNK]
            d, _, _ = self._exact(p[idx], d_s[idx])
            out[idx] = d
            exact[idx] = True
        return out, exact

    def _exact(self, p: Array, d_s: Array) -> tuple[Array, Array, Array]:
        """Exact distances (m,), closest points (m, 3) and the sign from the pseudo-normal (m,) of points p
        (m, 3) whose nearest sample is d_s (m,) away."""
        lists = self._tree.query_ball_point(p, d_s + self.eps_m + 1e-12)
        lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        rows = np.repeat(np.arange(len(p)), lens)
        cols = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
        tris = self._sample_tri[cols]
        pairs = np.unique(rows * (len(self._a) + 1) + tris)
        rows, tris = pairs // (len(self._a) + 1), pairs % (len(self._a) + 1)
        q, feature = closest_on_triangles(p[rows], self._a[tris], self._b[tris], self._c[tris])
        d2 = np.sum((p[rows] - q) ** 2, axis=1)
        # The best pair per point: sort by (row, distance) and keep each row's first.
        order = np.lexsort((d2, rows))
        first = order[np.r_[True, rows[order][1:] != rows[order][:-1]]]
        best_rows = rows[first]
        dist = np.empty(len(p))
        dist[best_rows] = np.sqrt(d2[first])
        qbest = np.empty((len(p), 3))
        qbest[best_rows] = q[first]
        sign = np.ones(len(p))
        if self._solid:
            t, f = tris[first], feature[first]
            faces = self.mesh.faces
            n = self._face_n[t].copy()
            for code, e in ((1, 0), (2, 1), (3, 2)):
                m = f == code
                n[m] = self._edge_n[t[m], e]
            for code, corner in ((4, 0), (5, 1), (6, 2)):
                m = f == code
                n[m] = self._vert_n[faces[t[m], corner]]
            side = np.einsum("ij,ij->i", p[best_rows] - q[first], n)
            sign[best_rows] = np.where(side < 0.0, -1.0, 1.0)
        return dist, qbest, sign

    def signed_distance(self, p: Array, band_m: float | None = None) -> Array:
        """(..., 3) -> (...) [m]: negative inside a solid; exact within the band (``band_m``, at least a sign
        cell's half diagonal; default :data:`EXACT_BAND_M`), a lower bound beyond."""
        pts = np.asarray(p, dtype=float)
        flat = pts.reshape(-1, 3)
        band = self.band_m if band_m is None else max(band_m, self.sign_reach_m)
        d_s, lower = self._nearest(flat, band)
        out = np.maximum(lower, 0.0)
        near = np.flatnonzero(np.isfinite(d_s) & (lower <= band))
        for lo in range(0, len(near), _CHUNK):
            idx = near[lo : lo + _CHUNK]
            d, _, sign = self._exact(flat[idx], d_s[idx])
            out[idx] = sign * d
        if self._solid:
            far = np.flatnonzero(lower > band)
            if far.size:
                inside = self._far_inside(flat[far])
                # Deep inside: minus an upper bound of the distance (the nearest coarse sample's) is at most
                # the true signed distance.
                d_c, _ = self._coarse.query(flat[far[inside]])
                out[far[inside]] = -d_c
        return out.reshape(pts.shape[:-1])

    def closest_points(self, p: Array) -> Array:
        """Exact closest points (m, 3) on the mesh to points p (m, 3) (any distance)."""
        flat = np.asarray(p, dtype=float).reshape(-1, 3)
        d_s, _ = self._tree.query(flat)
        out = np.empty_like(flat)
        for lo in range(0, len(flat), _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            out[sl] = self._exact(flat[sl], d_s[sl])[1]
        return out


def mesh_query(mesh: MeshObstacle) -> MeshQuery:
    """The process's cached query of ``mesh`` (by digest: the same asset in the same pose is built once)."""
    return _CACHE.get_or_build(mesh.digest, lambda: MeshQuery(mesh))


def cache_info() -> dict[str, Any]:
    queries = list(_CACHE.values())
    return {"entries": len(queries), "bytes": sum(q.nbytes for q in queries)}
