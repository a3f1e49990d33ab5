import numpy as np
import pytest

from kinopt.core.errors import InvalidSceneError
from kinopt.core.geometry.collision import CollisionWorld
from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene, Sphere


def _scene() -> Scene:
    return Scene(
        Room((0.0, 0.0, 0.0), (6.0, 6.0, 3.0)),
        (
            Sphere((1.5, 1.5, 1.5), 0.5),
            Box((4.0, 1.5, 1.0), (1.0, 0.6, 2.0), (0.3, -0.2, 0.7)),
            Cylinder((2.0, 4.5), 0.4, 0.5, 2.0),
            Box((4.5, 4.5, 1.5), (0.8, 0.8, 0.8)),
        ),
    )


def test_analytic_distances_agree_with_fcl(rng):
    """Two independent methods: analytic SDF (sampler) and FCL signed distance (verifier)."""
    scene = _scene()
    world = CollisionWorld(scene)
    pts = rng.uniform([0.3, 0.3, 0.3], [5.7, 5.7, 2.7], size=(400, 3))
    r = 0.05
    fcl_d, hit = world.sphere_clearance(pts, r)
    ana = scene.clearance(pts) - r
    outside = ana > 0.01
    np.testing.assert_allclose(fcl_d[outside], ana[outside], atol=2e-3)
    # Inside an obstacle both say negative.
    assert np.all(hit[ana < -0.01]) and not np.any(hit[ana > 0.01])


def test_sdf_closed_forms():
    s = Sphere((0, 0, 0), 1.0)
    assert s.signed_distance(np.array([3.0, 0, 0])) == pytest.approx(2.0)
    assert s.signed_distance(np.array([0.0, 0, 0])) == pytest.approx(-1.0)
    b = Box((0, 0, 0), (2, 2, 2))
    assert b.signed_distance(np.array([2.0, 2.0, 0])) == pytest.approx(np.sqrt(2))
    assert b.signed_distance(np.array([0.5, 0, 0])) == pytest.approx(-0.5)
    rb = Box((0, 0, 0), (2, 2, 2), (0, 0, np.pi / 4))
    assert rb.signed_distance(np.array([2.0, 0, 0])) == pytest.approx(2.0 - np.sqrt(2))
    c = Cylinder((0, 0), 1.0, 0.0, 2.0)
    assert c.signed_distance(np.array([3.0, 0, 1.0])) == pytest.approx(2.0)
    assert c.signed_distance(np.array([0.0, 0, 3.0])) == pytest.approx(1.0)
    room = Room((0, 0, 0), (4, 4, 4))
    assert room.wall_distance(np.array([1.0, 2.0, 3.5])) == pytest.approx(0.5)


def test_walls_collide_in_fcl():
    scene = Scene(Room((0, 0, 0), (4, 4, 4)))
    world = CollisionWorld(scene)
    d, hit = world.sphere_clearance(np.array([[0.5, 2, 2], [0.1, 2, 2], [2, 2, 3.8]]), 0.2)
    np.testing.assert_allclose(d[[0, 2]], [0.3, 0.0], atol=1e-6)
    assert hit[1] and not hit[0]
    assert world.collides(np.array([0.1, 2, 2]), 0.2)
    assert not world.collides(np.array([2.0, 2, 2]), 0.2)


def test_invalid_shapes_raise():
    with pytest.raises(InvalidSceneError):
        Sphere((0, 0, 0), -1.0)
    with pytest.raises(InvalidSceneError):
        Cylinder((0, 0), 1.0, 2.0, 1.0)
    with pytest.raises(InvalidSceneError):
        Room((0, 0, 0), (1, -1, 1))
    with pytest.raises(InvalidSceneError):
        Box((0, 0), (1, 1, 1))


def test_the_path_query_measures_where_its_bound_does_not_prove_enough(rng):
    # A path through the clutter, one centimetre a step: FCL's distance is 1-Lipschitz in the centre.
    scene = _scene()
    world = CollisionWorld(scene)
    t = np.linspace(0.0, 1.0, 1500)
    path = np.stack([0.5 + 5.0 * t, 0.6 + 4.8 * t + 0.6 * np.sin(9 * t), 1.0 + 0.8 * np.sin(5 * t)], axis=1)
    exact, hit = world.sphere_clearance(path, 0.2)
    enough = 0.11
    d, h, measured = world.sphere_clearance_along(path, 0.2, enough)
    np.testing.assert_array_equal(h, hit)
    np.testing.assert_array_equal(d[measured], exact[measured])
    # Unmeasured samples: a true lower bound of the distance, and at least `enough`.
    assert np.all(d[~measured] <= exact[~measured] + 1e-9)
    assert np.all(d[~measured] >= enough - 1e-12)
    # Every sample closer than `enough` (or colliding) was measured, and the far ones mostly were not.
    assert np.all(measured[(exact < enough) | hit])
    assert hit.any() and measured.sum() < 0.5 * len(path)
