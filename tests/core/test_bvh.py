"""The triangle BVH against brute force: exact nearest distances at any range, capped queries that prove their
cap, and the upper bound it reports."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from kinopt.core.geometry.bvh import TriangleBVH, closest_on_triangles


def _soup(rng, k):
    """k triangles of sizes from 1 cm to 2 m scattered in a 4 m cube (mixed scales: walls and bolts)."""
    centres = rng.uniform(0.0, 4.0, (k, 1, 3))
    size = np.exp(rng.uniform(np.log(0.01), np.log(2.0), (k, 1, 1)))
    return centres + size * rng.normal(size=(k, 3, 3))


def _brute(tri, p):
    m, k = len(p), len(tri)
    rows, cols = np.repeat(np.arange(m), k), np.tile(np.arange(k), m)
    q, _ = closest_on_triangles(p[rows], tri[cols, 0], tri[cols, 1], tri[cols, 2])
    return np.sqrt(np.sum((p[rows] - q) ** 2, axis=1)).reshape(m, k).min(axis=1)


@pytest.mark.parametrize("k", [1, 7, 9, 300])
def test_nearest_is_exact_at_any_range(rng, k):
    tri = _soup(rng, k)
    p = rng.uniform(-3.0, 7.0, (600, 3))
    d, t, _, q, upper = TriangleBVH(tri).nearest(p)
    ref = _brute(tri, p)
    assert np.max(np.abs(d - ref)) < 1e-12
    # The triangle and closest point reported are the nearest ones, and the upper bound bounds.
    assert np.allclose(np.linalg.norm(p - q, axis=1), d, atol=1e-12)
    assert np.allclose(_brute(tri[t][:, None].reshape(-1, 3, 3)[:1], p[:1]), d[:1])
    assert np.all(upper >= d - 1e-12)


@pytest.mark.parametrize("cap", [0.03, 0.1, 0.5])
def test_a_capped_query_is_exact_below_the_cap_and_a_lower_bound_above(rng, cap):
    tri = _soup(rng, 300)
    p = rng.uniform(-1.0, 5.0, (800, 3))
    d, t, _, q, _ = TriangleBVH(tri).nearest(p, cap)
    ref = _brute(tri, p)
    below = ref < cap
    assert below.sum() > 20 and (~below).sum() > 20
    assert np.max(np.abs(d[below] - ref[below])) < 1e-12 and np.all(t[below] >= 0)
    assert np.all(d[~below] >= cap) and np.all(d[~below] <= ref[~below] + 1e-12)
    assert np.all(t[~below] == -1) and np.all(np.isnan(q[~below]))


def test_a_fine_sphere_is_its_sphere_within_the_chord_sag(rng):
    s = trimesh.creation.icosphere(subdivisions=5, radius=1.0)  # 20 480 triangles
    tri = (s.vertices + 2.0)[s.faces]
    p = rng.uniform(0.0, 4.0, (3000, 3))
    d, *_ = TriangleBVH(tri).nearest(p)
    r = np.linalg.norm(p - 2.0, axis=1)
    # The facets lie inside the sphere, at most the sag below it (their planes' least distance to the centre).
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sag = 1.0 - np.min(np.abs(np.einsum("ij,ij->i", tri[:, 0] - 2.0, n)))
    assert 0.0 < sag < 0.002
    out = r > 1.0 + sag
    assert np.all(d[out] >= r[out] - 1.0 - 1e-12) and np.all(d[out] <= r[out] - 1.0 + sag)


def test_a_small_query_measures_every_pair_and_agrees_with_the_walk(rng):
    from kinopt.core.geometry.bvh import BRUTE_PAIRS

    tri = _soup(rng, 300)
    bvh = TriangleBVH(tri)
    p = rng.uniform(-1.0, 5.0, (600, 3))
    few = p[:20]
    assert len(few) * 300 <= BRUTE_PAIRS < len(p) * 300  # one query of each kind
    d_few, t_few, f_few, q_few, _ = bvh.nearest(few, 0.1)
    d_all, t_all, _, _, _ = bvh.nearest(p)
    assert np.max(np.abs(d_few - d_all[:20])) < 1e-12 and np.array_equal(t_few, t_all[:20])
    assert np.allclose(np.linalg.norm(few - q_few, axis=1), d_few, atol=1e-12) and np.all(t_few >= 0)
