"""The distance field: its spline is a lower bound of the true distance up to its error bound, and the bound is
needed (without it a point passes that is not clear)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from kinopt.core.geometry.mesh import posed_mesh
from kinopt.core.geometry.pointcloud import posed_cloud
from kinopt.core.geometry.scene import Box, Room, Scene, Sphere
from kinopt.core.geometry.sdf import CAP_M, COARSE_STRIDE, build_field, distance_field, error_bound_m


def _scene(*obstacles) -> Scene:
    return Scene(Room((0.0, 0.0, 0.0), (3.0, 2.0, 2.0)), obstacles)


def _crate():
    m = trimesh.creation.box(extents=(0.8, 0.6, 0.6))
    return posed_mesh(m.vertices, m.faces, position=(1.5, 1.0, 1.0), rpy=(0.0, 0.2, 0.5), mode="solid")


# The crate's exact signed distance everywhere (the mesh query's is exact only near the surface inside).
CRATE = Box((1.5, 1.0, 1.0), (0.8, 0.6, 0.6), (0.0, 0.2, 0.5))


@pytest.fixture(scope="module")
def crate_field():
    scene = _scene(_crate())
    return scene, build_field(scene, 0.05)


def test_no_field_without_assets():
    assert build_field(_scene(Sphere((1.0, 1.0, 1.0), 0.3))) is None


def test_the_field_covers_the_room_and_its_coefficients_are_lower_bounds(crate_field):
    scene, field = crate_field
    lo, hi = field.valid_box()
    assert np.all(lo < scene.room.lo_array) and np.all(hi > scene.room.hi_array)
    n = np.asarray(field.shape)
    idx = np.random.default_rng(0).integers(0, n, (3000, 3))
    xi = field.origin + field.step_m * idx
    exact = np.minimum(CRATE.signed_distance(xi), CAP_M)
    assert np.all(field.coefficients[idx[:, 0], idx[:, 1], idx[:, 2]] <= exact + 1e-12)


def test_coefficients_are_exact_outside_and_near_the_surface_and_measured_only_there(crate_field):
    scene, field = crate_field
    n = field.shape
    grid = field.origin + field.step_m * np.stack(np.meshgrid(*map(np.arange, n), indexing="ij"), axis=-1)
    f = CRATE.signed_distance(grid)
    c = field.coefficients
    exact = f > -scene.obstacles[0].query().sign_reach_m
    # Outside (and just inside) each coefficient is the capped distance itself: the coarse pass may skip a
    # point only when it proves the cap, and it must not skip one that is nearer.
    assert np.max(np.abs(c[exact] - np.minimum(f[exact], CAP_M))) < 1e-9
    assert np.all(c[~exact] <= f[~exact] + 1e-12) and (~exact).sum() > 100
    # The far part of the room (farther than the cap plus the coarse cell's diagonal) is bounded from the
    # coarse pass, not measured.
    far = f > CAP_M + COARSE_STRIDE * field.step_m * np.sqrt(3.0)
    assert far.sum() > 0.05 * f.size and field.exact_points <= f.size - far.sum()


@pytest.mark.parametrize("required", [0.2, 0.25, 0.35])
def test_a_satisfied_constraint_is_truly_clear_and_the_bound_is_needed(crate_field, required, rng):
    scene, field = crate_field
    p = rng.uniform(scene.room.lo_array, scene.room.hi_array, (40000, 3))
    f = np.minimum(CRATE.signed_distance(p), CAP_M)
    s = field.evaluate(p)
    e = field.error_bound_m(required)
    assert 0.0 < e <= field.step_m
    assert not np.any((s >= required + e) & (f < required))
    # Without the bound the spline lets points through that are closer than required (near the convex
    # crate the spline of a convex distance lies above it).
    assert np.any((s >= required) & (f < required))
    assert np.max(s - f) <= field.step_m * np.sqrt(3.0) / 2.0  # the Lipschitz bound, everywhere


def test_the_error_bound_shrinks_with_the_step_and_grows_near_contact():
    # e f_min = 3 h^2 / 8 with f_min = 0.25 + e - 2 sqrt 3 h, worked by hand for h = 0.05: e = 0.01071.
    assert error_bound_m(0.05, 0.25) == pytest.approx(0.010713, abs=1e-5)
    assert error_bound_m(0.025, 0.25) < 0.2 * error_bound_m(0.05, 0.25)
    # At contact only the Lipschitz bound holds: (sqrt 3 / 2) h.
    assert error_bound_m(0.05, 0.0) == pytest.approx(0.05 * np.sqrt(3.0) / 2.0)


def test_the_field_is_cached_per_assets_room_and_step():
    scene = _scene(posed_cloud([[1.5, 1.0, 1.0]], radius=0.2))
    a = distance_field(scene, 0.1)
    assert a is not None and distance_field(scene, 0.1) is a
    moved = _scene(posed_cloud([[1.5, 1.1, 1.0]], radius=0.2))
    b = distance_field(moved, 0.1)
    assert b is not None and b is not a and b.digest != a.digest
    assert distance_field(scene, 0.05) is not a
    # A ball's field: exactly linear along a ray, where the spline reproduces linear functions.
    x = np.array([[1.5 + 0.5, 1.0, 1.0]])
    assert a.evaluate(x)[0] == pytest.approx(0.3, abs=0.02)


class _StopAfter:
    """A stop condition that says stop on its n-th question (deterministic: no clock)."""

    def __init__(self, n: int) -> None:
        self.n, self.asked = n, 0

    def __call__(self) -> bool:
        self.asked += 1
        return self.asked >= self.n


def test_a_stopped_build_raises_and_caches_nothing():
    from kinopt.core.errors import PlanningStopped

    scene = _scene(posed_cloud([[1.5, 1.0, 1.0], [0.5, 0.5, 0.5]], radius=0.2))
    stop = _StopAfter(3)
    with pytest.raises(PlanningStopped):
        distance_field(scene, 0.04, 0.5, stop)
    assert stop.asked >= 3
    # Nothing partial was kept: the next request builds the whole field.
    field = distance_field(scene, 0.04, 0.5)
    assert field is not None and field.cap_m == 0.5 and np.max(field.coefficients) == 0.5


def test_the_build_asks_to_stop_about_every_batch_time_whatever_a_point_costs(monkeypatch):
    """Batches of 32 768 points near a 327 680-triangle mesh took 1 - 3 s each: the plan overran its budget by
    that much. Batches are sized from the measured rate to take about ``_CHUNK_S``; on a fake clock (each
    point costs 20 us), no two questions to stop lie farther apart than a round of batches, one a thread."""
    import threading

    from kinopt.core.geometry import sdf as sdf_module

    clock = [0.0]
    lock = threading.Lock()
    monkeypatch.setattr(sdf_module.time, "perf_counter", lambda: clock[0])

    def slow_sdf(points: np.ndarray, cap: float) -> np.ndarray:
        with lock:
            clock[0] += 20e-6 * len(points)
        return np.zeros(len(points))  # every point near the surface: all measured on the fine grid

    asked: list[float] = []

    def should_stop() -> bool:
        asked.append(clock[0])
        return False

    axes = [np.linspace(0.0, 4.0, 101)] * 3
    out, measured = sdf_module._coarse_to_fine(slow_sdf, axes, 0.04, 0.5, should_stop)
    assert measured == 101**3 and np.all(out == 0.0)
    gaps = np.diff(asked)
    assert clock[0] == pytest.approx(20e-6 * (101**3 + 51**3))
    # The fake clock adds up both threads' work: a round of the fine pass is one batch a thread.
    most = sdf_module.FIELD_THREADS * sdf_module._CHUNK_S * 1.01
    assert gaps.max() <= most
    assert len(asked) >= clock[0] / most
