import numpy as np

from kinopt.core.planners.neighbors import NearestNeighbors
from kinopt.core.planners.options import StateMetric


def test_incremental_kdtree_matches_brute_force(rng):
    metric = StateMetric()
    states = rng.uniform(-3, 3, size=(700, 6))
    nn = NearestNeighbors(7)
    emb = metric.embed(states)
    for i, e in enumerate(emb):
        nn.add(e)
        if i % 97 == 0 and i:
            q = rng.uniform(-3, 3, size=6)
            j, d = nn.nearest(metric.embed(q))
            brute = metric.distance(states[: i + 1], q[None, :])
            assert j == int(np.argmin(brute))
            assert d == np.min(brute)
    q = metric.embed(np.zeros(6))
    inside = nn.within(q, 2.0)
    brute = np.flatnonzero(np.linalg.norm(emb - q, axis=1) <= 2.0)
    np.testing.assert_array_equal(inside, brute)


def test_yaw_distance_is_on_the_circle():
    m = StateMetric(w_psi=1.0, w_theta=0.0, w_v=0.0)
    a = np.array([0, 0, 0, np.pi - 0.01, 0, 0])
    b = np.array([0, 0, 0, -np.pi + 0.01, 0, 0])
    assert m.distance(a, b) < 0.03
