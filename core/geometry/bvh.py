"""TriangleBVH: exact nearest-triangle queries for many points at once, by a bounding-volume hierarchy walked
breadth-first and vectorised over (point, node) pairs (NumPy, no FCL: the verifier's second method).

The tree. A complete binary tree over leaves of :data:`LEAF` triangles (padded to a power of two with empty
slots): each node's triangles are split at the median of their centroids along the longest side of their
box, every node of a level at once; each node's box is the union of its children's. Each node also keeps one point that lies on a
triangle under it (its first triangle's centroid): its distance bounds the nearest distance from above.

A query. For every point, an upper bound U of its distance (the nearest representative point seen so far)
and the nodes still open. Going one level down, a child is kept only if the distance to its box is at most
U (and, for a capped query, at most the cap): a pruned box holds no point nearer than U, hence not the
closest. At the leaves the exact point-triangle distances (Ericson's regions) over the kept leaves' triangles
give the answer. A capped query proves only ``distance >= cap`` for points with nothing nearer than the cap,
and returns a lower bound at least the cap for them.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from kinopt.core.vehicle import Array

LEAF = 8  # triangles per leaf
BRUTE_PAIRS = (
    16_384  # a query of at most this many point-triangle pairs measures them all (fewer NumPy calls)
)
_CHUNK = 4096  # query points per batch (bounds the (point, node) pair arrays)
_TOL = 1e-12  # box distances are exact lower bounds; the tolerance covers their last-bit rounding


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
    # The edge parameters are used only in their own regions, where their denominators are positive; elsewhere
    # they are 0 (no NaN to clean up).
    zero = np.zeros_like(d1)
    den_ab, den_ac, den_bc = d1 - d3, d2 - d6, (d4 - d3) + (d5 - d6)
    t_ab = np.divide(d1, den_ab, out=zero.copy(), where=den_ab != 0)
    t_ac = np.divide(d2, den_ac, out=zero.copy(), where=den_ac != 0)
    t_bc = np.divide(d4 - d3, den_bc, out=zero.copy(), where=den_bc != 0)
    den = va + vb + vc
    denom = np.divide(1.0, den, out=zero.copy(), where=den != 0)
    conds = [
        (d1 <= 0) & (d2 <= 0),
        (d3 >= 0) & (d4 <= d3),
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        (d6 >= 0) & (d5 <= d6),
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
    ]
    feature = np.select(conds, [4, 5, 1, 6, 3, 2], default=0).astype(np.int64)
    face = feature == 0
    v = np.where(face, vb * denom, 0.0)
    w = np.where(face, vc * denom, 0.0)
    q = a + ab * v[:, None] + ac * w[:, None]
    q = np.where((feature == 4)[:, None], a, q)
    q = np.where((feature == 5)[:, None], b, q)
    q = np.where((feature == 6)[:, None], c, q)
    q = np.where((feature == 1)[:, None], a + ab * t_ab[:, None], q)
    q = np.where((feature == 3)[:, None], a + ac * t_ac[:, None], q)
    q = np.where((feature == 2)[:, None], b + (c - b) * t_bc[:, None], q)
    return q, feature


def _box_distance(p: Array, lo: Array, hi: Array) -> Array:
    """Distance (m,) from points p (m, 3) to boxes [lo, hi] (m, 3); +inf for an empty box (lo = +inf)."""
    gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return np.sqrt(np.einsum("ij,ij->i", gap, gap))


class TriangleBVH:
    """The hierarchy over triangles (k, 3, 3) [m]; see the module docstring. :attr:`depth` levels below the
    root; :attr:`nbytes` what it holds."""

    def __init__(self, triangles: Array) -> None:
        tri = np.asarray(triangles, dtype=float)
        k = len(tri)
        centroid = tri.mean(axis=1)
        self.depth = max(0, math.ceil(math.log2(max(1, math.ceil(k / LEAF)))))
        n_leaves = 1 << self.depth
        # Top-down median splits, one level at a time for every node at once: each node's block of slots is
        # sorted along the longest side of its centroids' box, and its halves are the children. Padding slots
        # (-1, centroid +inf) sort to the end of their blocks, so a filled node's left child is filled.
        slots = np.full(n_leaves * LEAF, -1, dtype=np.int64)
        slots[:k] = np.arange(k)
        cent = np.vstack([centroid, np.full((1, 3), np.inf)])
        for level in range(self.depth):
            blocks = slots.reshape(1 << level, -1)
            c = cent[blocks]  # (nodes, block, 3)
            real = np.isfinite(c[..., 0])
            lo = np.where(real[..., None], c, np.inf).min(axis=1)
            hi = np.where(real[..., None], c, -np.inf).max(axis=1)
            axis = np.argmax(np.nan_to_num(hi - lo, nan=0.0, neginf=0.0), axis=1)
            key = np.take_along_axis(c, axis[:, None, None], axis=2)[..., 0]
            slots = np.take_along_axis(blocks, np.argsort(key, axis=1, kind="stable"), axis=1).reshape(-1)
        self._slots = slots.reshape(n_leaves, LEAF)
        self._a, self._b, self._c = (np.ascontiguousarray(tri[:, i]) for i in range(3))
        # Per triangle: its centroid, the radius reaching its corners and its unit normal.
        self._centroid = centroid
        self._rho = np.sqrt(np.max(np.sum((tri - centroid[:, None]) ** 2, axis=2), axis=1))
        cross = np.cross(self._b - self._a, self._c - self._a)
        self._n = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
        # Leaf boxes and representatives, then each level up from its children.
        filled = self._slots >= 0
        corners = tri[np.where(filled, self._slots, 0)]  # (n_leaves, LEAF, 3, 3)
        big = np.where(filled[:, :, None, None], corners, np.inf)
        small = np.where(filled[:, :, None, None], corners, -np.inf)
        leaf_lo = big.min(axis=(1, 2))
        leaf_hi = small.max(axis=(1, 2))
        leaf_rep = np.where(filled[:, :1], centroid[np.where(filled[:, 0], self._slots[:, 0], 0)], np.inf)
        self._lo: list[Array] = [leaf_lo]
        self._hi: list[Array] = [leaf_hi]
        self._rep: list[Array] = [leaf_rep]
        for _ in range(self.depth):
            clo, chi, crep = self._lo[0], self._hi[0], self._rep[0]
            self._lo.insert(0, np.minimum(clo[0::2], clo[1::2]))
            self._hi.insert(0, np.maximum(chi[0::2], chi[1::2]))
            self._rep.insert(0, crep[0::2])  # the left child is filled whenever its parent is
        self.triangles = k

    def _every_pair(self, p: Array) -> tuple[Array, NDArray[np.int64], NDArray[np.int64], Array, Array]:
        """:meth:`nearest` by measuring every point-triangle pair: for a few points (the walk's fixed cost in
        NumPy calls, a millisecond, would dominate)."""
        m, k = len(p), self.triangles
        rows = np.repeat(np.arange(m), k)
        tris = np.tile(np.arange(k), m)
        q, feature = closest_on_triangles(p[rows], self._a[tris], self._b[tris], self._c[tris])
        d2 = np.sum((p[rows] - q) ** 2, axis=1).reshape(m, k)
        best = np.argmin(d2, axis=1)
        pick = np.arange(m) * k + best
        dist = np.sqrt(d2[np.arange(m), best])
        return dist, best.astype(np.int64), feature[pick], q[pick], dist.copy()

    @property
    def nbytes(self) -> int:
        levels = sum(a.nbytes for a in self._lo) * 3
        return int(levels + self._slots.nbytes + 6 * self._a.nbytes)

    def nearest(
        self, p: Array, cap_m: float = math.inf
    ) -> tuple[Array, NDArray[np.int64], NDArray[np.int64], Array, Array]:
        """For points p (m, 3): (distance (m,) [m], triangle (m,), feature (m,) as in
        :func:`closest_on_triangles`, closest point (m, 3), upper bound (m,) [m]).

        Exact wherever the distance is below ``cap_m``; elsewhere the distance is exact too (small queries,
        which measure every pair: :data:`BRUTE_PAIRS`) or a lower bound at least ``cap_m`` with the triangle -1
        and the closest point NaN. The upper bound is always at least the distance (the nearest triangle point
        seen)."""
        pts = np.asarray(p, dtype=float).reshape(-1, 3)
        m = len(pts)
        dist = np.empty(m)
        tri = np.empty(m, dtype=np.int64)
        feat = np.empty(m, dtype=np.int64)
        closest = np.empty((m, 3))
        upper = np.empty(m)
        for lo in range(0, m, _CHUNK):
            sl = slice(lo, min(lo + _CHUNK, m))
            dist[sl], tri[sl], feat[sl], closest[sl], upper[sl] = self._nearest(pts[sl], cap_m)
        return dist, tri, feat, closest, upper

    def _nearest(
        self, p: Array, cap: float
    ) -> tuple[Array, NDArray[np.int64], NDArray[np.int64], Array, Array]:
        m = len(p)
        if m * self.triangles <= BRUTE_PAIRS:
            return self._every_pair(p)
        pt = np.arange(m)
        node = np.zeros(m, dtype=np.int64)
        upper = np.sqrt(np.sum((p - self._rep[0][0]) ** 2, axis=1))
        pruned = np.full(m, np.inf)  # the least box distance pruned by the cap (a lower bound beyond it)
        lb = _box_distance(p, self._lo[0][node], self._hi[0][node])
        for level in range(self.depth + 1):
            if level:
                child = np.concatenate([2 * node, 2 * node + 1])
                pt = np.concatenate([pt, pt])
                q = p[pt]
                lb = _box_distance(q, self._lo[level][child], self._hi[level][child])
                rep = np.sqrt(np.sum((q - self._rep[level][child]) ** 2, axis=1))
                np.minimum.at(upper, pt, rep)
                node = child
            else:
                rep = upper.copy()
            keep = lb <= upper[pt] + _TOL
            over = keep & (lb > cap)
            if over.any():
                np.minimum.at(pruned, pt[over], lb[over])
            keep &= lb <= cap
            pt, node, rep = pt[keep], node[keep], rep[keep]
        # Leaves, in two rounds: exactly first each point's leaf with the nearest representative (a tight
        # upper bound; the nearest box may be a long one over distant triangles), then the
        # other kept leaves' triangles whose own lower bound does not exceed it.
        dist = np.full(m, np.inf)
        tri = np.full(m, -1, dtype=np.int64)
        feat = np.zeros(m, dtype=np.int64)
        closest = np.full((m, 3), np.nan)
        order = np.lexsort((rep, pt))
        head = np.zeros(len(pt), dtype=bool)
        if len(pt):
            head[order[np.r_[True, pt[order][1:] != pt[order][:-1]]]] = True
        for rnd in (head, ~head):
            rows = np.repeat(pt[rnd], LEAF)
            tris = self._slots[node[rnd]].reshape(-1)
            ok = tris >= 0
            rows, tris = rows[ok], tris[ok]
            if rnd is not head:
                # The triangle lies in the disk of its plane around its centroid reaching its corners: the
                # distance to that disk bounds the triangle's from below (tight from afar).
                w = p[rows] - self._centroid[tris]
                h = np.einsum("ij,ij->i", w, self._n[tris])
                lateral = np.sqrt(np.maximum(np.einsum("ij,ij->i", w, w) - h * h, 0.0))
                tlb = np.sqrt(h * h + np.maximum(lateral - self._rho[tris], 0.0) ** 2)
                near = tlb <= np.minimum(dist[rows], cap) + _TOL
                over = ~near & (tlb > cap)
                if over.any():
                    np.minimum.at(pruned, rows[over], tlb[over])
                rows, tris = rows[near], tris[near]
            if not len(rows):
                continue
            q, feature = closest_on_triangles(p[rows], self._a[tris], self._b[tris], self._c[tris])
            d2 = np.sum((p[rows] - q) ** 2, axis=1)
            srt = np.lexsort((d2, rows))
            first = srt[np.r_[True, rows[srt][1:] != rows[srt][:-1]]]
            r = rows[first]
            better = np.sqrt(d2[first]) < dist[r]
            r, first = r[better], first[better]
            dist[r] = np.sqrt(d2[first])
            tri[r], feat[r], closest[r] = tris[first], feature[first], q[first]
        upper = np.minimum(upper, dist)
        capped = dist >= cap
        if capped.any():
            # Nothing nearer than the cap was kept: the true distance is at least the least pruned box's
            # distance (or the best found, when that is less), and at least the cap.
            dist[capped] = np.minimum(dist[capped], pruned[capped])
            tri[capped], closest[capped] = -1, np.nan
        return dist, tri, feat, closest, upper
