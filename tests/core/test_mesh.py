"""Meshes and point clouds as obstacles: exact distances against analytic shapes and trimesh, modes, errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import trimesh

from kinopt.core.errors import ErrorCode, InvalidRequestError, InvalidSceneError
from kinopt.core.geometry.clearance import BatchedClearance
from kinopt.core.geometry.collision import CollisionWorld
from kinopt.core.geometry.mesh import EXACT_BAND_M, MeshMode, posed_mesh
from kinopt.core.geometry.meshquery import MeshQuery
from kinopt.core.geometry.pointcloud import posed_cloud
from kinopt.core.geometry.scene import Box, Room, Scene, Sphere
from kinopt.core.problem import GoalRegion, PlanningProblem


def box_mesh(center, size, rpy=(0.0, 0.0, 0.0)):
    m = trimesh.creation.box(extents=size)
    return posed_mesh(m.vertices, m.faces, position=center, rpy=rpy, mode="solid", name="crate")


def test_box_mesh_distance_equals_the_analytic_box_within_the_band(rng):
    ob = box_mesh((1.0, 1.0, 1.0), (1.0, 2.0, 0.5), (0.1, 0.2, 0.3))
    ref = Box((1.0, 1.0, 1.0), (1.0, 2.0, 0.5), (0.1, 0.2, 0.3))
    p = rng.uniform(-1.5, 3.5, (20000, 3))
    d, e = ob.signed_distance(p), ref.signed_distance(p)
    reach = ob.query().sign_reach_m
    band = (e <= EXACT_BAND_M) & (e > -reach)
    assert band.sum() > 2000 and (e < 0).sum() > 100
    assert np.max(np.abs(d[band] - e[band])) < 1e-9
    # Elsewhere the right side and never above the truth: at least the band outside, negative inside.
    assert np.all(d <= e + 1e-9) and np.all(np.sign(d) == np.sign(e))
    assert np.all(d[e > EXACT_BAND_M] >= EXACT_BAND_M)


@pytest.mark.parametrize("cap", [0.05, 0.2, 0.5])
def test_a_capped_query_is_exact_below_the_cap_and_proves_the_cap_above_it(rng, cap):
    ob = box_mesh((1.0, 1.0, 1.0), (1.0, 2.0, 0.5), (0.1, 0.2, 0.3))
    ref = Box((1.0, 1.0, 1.0), (1.0, 2.0, 0.5), (0.1, 0.2, 0.3))
    p = rng.uniform(-1.5, 3.5, (20000, 3))
    d, e = ob.query().signed_distance(p, cap), ref.signed_distance(p)
    reach = ob.query().sign_reach_m
    near = (e > -reach) & (e < max(cap, reach))
    assert np.max(np.abs(d[near] - e[near])) < 1e-9
    # What a threshold test needs: d >= t exactly when e >= t, for every t up to the cap.
    for t in (0.0, 0.5 * cap, cap):
        assert np.array_equal(d >= t, e >= t - 1e-12)
    assert np.all(d <= e + 1e-9)


def test_concave_mesh_agrees_with_trimesh_signed_distance(rng):
    # An annulus (a thick ring): concave, watertight; trimesh's own signed distance is the reference.
    m = trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=0.6, sections=24)
    ob = posed_mesh(m.vertices, m.faces, mode="solid")
    p = rng.uniform(-1.4, 1.4, (1500, 3))
    ref = -trimesh.proximity.signed_distance(m, p)  # trimesh: positive inside
    d = ob.signed_distance(p)
    band = (ref <= EXACT_BAND_M) & (ref > -ob.query().sign_reach_m)
    assert np.max(np.abs(d[band] - ref[band])) < 1e-7 and np.all(np.sign(d) == np.sign(ref))
    # The hole in the middle is outside.
    assert ob.signed_distance(np.array([[0.0, 0.0, 0.0]]))[0] == pytest.approx(
        0.5 * np.cos(np.pi / 24)
    )  # a 24-gon


def test_far_points_deep_inside_a_solid_are_negative():
    ob = box_mesh((0.0, 0.0, 0.0), (5.0, 5.0, 5.0))
    d = ob.signed_distance(np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [3.3, 0.0, 0.0], [2.45, 0.0, 0.0]]))
    # Deep inside: minus an upper bound of the depth (never above the truth); near the surface exact.
    assert d[0] <= -2.5 + 1e-9 and d[1] <= -2.2 + 1e-9
    assert d[2] == pytest.approx(0.8) and d[3] == pytest.approx(-0.05)


def test_open_mesh_as_solid_is_refused_and_surface_mode_is_unsigned():
    quad_v = np.array([[0, 0, 1.0], [2, 0, 1], [2, 2, 1], [0, 2, 1]])
    quad_f = np.array([[0, 1, 2], [0, 2, 3]])
    with pytest.raises(InvalidSceneError) as err:
        posed_mesh(quad_v, quad_f, mode="solid", source="ceiling.stl")
    assert err.value.field == "mode" and "ceiling.stl" in err.value.message and "surface" in err.value.message
    sheet = posed_mesh(quad_v, quad_f, mode=MeshMode.SURFACE)
    d = sheet.signed_distance(np.array([[1.0, 1.0, 0.7], [1.0, 1.0, 1.3], [3.0, 1.0, 1.0]]))
    assert d == pytest.approx([0.3, 0.3, 1.0])


def test_flipped_face_is_not_a_solid():
    m = trimesh.creation.box(extents=(1, 1, 1))
    faces = np.array(m.faces)
    faces[0] = faces[0][::-1]
    with pytest.raises(InvalidSceneError, match="oriented"):
        posed_mesh(m.vertices, faces, mode="solid")


def test_an_inside_out_solid_encloses_the_same_volume():
    # Every face wound the other way (normals inward): the same solid, not a room-sized inside.
    m = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    right = posed_mesh(m.vertices, m.faces, position=(1, 1, 1), mode="solid")
    inside_out = posed_mesh(m.vertices, np.array(m.faces)[:, ::-1], position=(1, 1, 1), mode="solid")
    p = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.4], [3.0, 1.0, 1.0], [1.0, 1.9, 1.0]])
    np.testing.assert_allclose(inside_out.signed_distance(p), right.signed_distance(p), atol=1e-12)
    assert inside_out.signed_distance(p)[0] < 0 < inside_out.signed_distance(p)[2]


def test_bad_faces_are_typed_errors():
    with pytest.raises(InvalidSceneError) as err:
        posed_mesh(np.zeros((3, 3)) + np.eye(3), [[0, 1, 5]], mode="surface")
    assert err.value.field == "faces"
    with pytest.raises(InvalidSceneError, match="zero area"):
        posed_mesh(np.zeros((3, 3)), [[0, 1, 2]], mode="surface")


def test_equal_meshes_share_a_digest_and_survive_pickling():
    a, b = box_mesh((1, 1, 1), (1, 1, 1)), box_mesh((1, 1, 1), (1, 1, 1))
    c = box_mesh((1, 1, 1.5), (1, 1, 1))
    assert a == b and hash(a) == hash(b) and a != c
    back = pickle.loads(pickle.dumps(a))
    assert back == a and back.digest == a.digest and back.mode is MeshMode.SOLID


def test_query_reports_its_size_and_build_time():
    q = MeshQuery(box_mesh((0, 0, 0), (2, 2, 2)))
    assert q.nbytes > 12 * 9 * 8 and q.build_s > 0


def test_cloud_of_balls_and_voxels_is_exact(rng):
    pts = rng.uniform(0, 1, (40, 3))
    p = rng.uniform(-1, 2, (2000, 3))
    balls = posed_cloud(pts, radius=0.1)
    ref = np.min([Sphere(tuple(x), 0.1).signed_distance(p) for x in pts], axis=0)
    assert np.max(np.abs(balls.signed_distance(p) - ref)) < 1e-12
    cubes = posed_cloud(pts, voxel_size=0.2, rpy=(0.0, 0.0, 0.5), position=(1.0, 0.0, 0.0))
    ref = np.min(
        [Box(tuple(x), (0.2,) * 3, (0.0, 0.0, 0.5)).signed_distance(p) for x in cubes.points], axis=0
    )
    assert np.max(np.abs(cubes.signed_distance(p) - ref)) < 1e-12


def test_cloud_units_and_pose():
    c = posed_cloud(
        [[1000.0, 0.0, 0.0]], radius=0.1, units="mm", position=(0.0, 1.0, 0.0), rpy=(0, 0, np.pi / 2)
    )
    assert c.points[0] == pytest.approx([0.0, 2.0, 0.0])


def test_empty_cloud_and_missing_shape_are_refused():
    with pytest.raises(InvalidSceneError, match="no points"):
        posed_cloud(np.zeros((0, 3)), radius=0.1)
    with pytest.raises(InvalidSceneError) as err:
        posed_cloud(np.zeros((2, 3)))
    assert err.value.field == "radius"


def test_batched_clearance_and_fcl_see_meshes_and_clouds(rng):
    ob = box_mesh((3.0, 2.0, 1.5), (1.0, 1.0, 1.0))
    cloud = posed_cloud(rng.uniform(5.5, 6.5, (30, 3)) * [1, 0.5, 0.3], radius=0.05)
    scene = Scene(Room((0, 0, 0), (8, 4, 3)), (ob, cloud, Sphere((1.0, 1.0, 1.0), 0.3)))
    p = rng.uniform((0.2, 0.2, 0.2), (7.8, 3.8, 2.8), (3000, 3))
    assert np.allclose(BatchedClearance(scene)(p), scene.clearance(p), atol=1e-12)
    world = CollisionWorld(scene)
    d, hit = world.sphere_clearance(p, 0.2)
    e = scene.clearance(p) - 0.2
    # FCL holds the mesh's surface: a probe wholly inside the box is the analytic distance's to catch.
    wholly_inside = ob.signed_distance(p) < -0.2
    assert np.array_equal(hit[~wholly_inside], e[~wholly_inside] <= 0)
    near = ~hit & ~wholly_inside & (e + 0.2 < EXACT_BAND_M)
    assert near.sum() > 500 and np.max(np.abs(d[near] - e[near])) < 1e-6


def test_start_inside_a_mesh_is_start_in_collision():
    ob = box_mesh((3.0, 2.0, 1.5), (2.0, 2.0, 2.0))
    problem = PlanningProblem(
        Scene(Room((0, 0, 0), (8, 4, 3)), (ob,)), (3.0, 2.0, 1.5, 0, 0, 0), GoalRegion((7.0, 2.0, 1.5), 0.3)
    )
    with pytest.raises(InvalidRequestError) as err:
        problem.validate()
    assert err.value.code is ErrorCode.START_IN_COLLISION and err.value.field == "start.position"


@pytest.mark.parametrize("cap", [-0.05, 0.0, 0.15, 0.4])
def test_a_capped_scene_clearance_answers_every_threshold_below_the_cap_like_the_exact_one(rng, cap):
    ob = box_mesh((3.0, 2.0, 1.5), (1.0, 1.0, 1.0), (0.0, 0.0, 0.4))
    sheet = posed_mesh([[5, 0.5, 2.5], [7, 0.5, 2.5], [7, 3.5, 2.5]], [[0, 1, 2]], mode="surface")
    cloud = posed_cloud(rng.uniform(5.5, 6.5, (30, 3)) * [1, 0.5, 0.3], radius=0.05)
    scene = Scene(Room((0, 0, 0), (8, 4, 3)), (ob, sheet, cloud, Sphere((1.0, 1.0, 1.0), 0.3)))
    p = rng.uniform((0.2, 0.2, 0.2), (7.8, 3.8, 2.8), (20000, 3))
    exact, capped = scene.clearance(p), scene.clearance(p, cap)
    batched = BatchedClearance(scene)(p, cap)
    assert np.all(capped <= exact + 1e-12) and np.array_equal(batched, capped)
    for t in (cap - 0.1, cap - 0.01, cap):
        assert np.array_equal(capped >= t, exact >= t)
    assert np.array_equal(capped[exact < cap], exact[exact < cap])


def test_interpenetrating_closed_parts_of_one_solid_keep_their_inside(rng):
    # Two boxes crossing like a plus sign, exported as one mesh: inside the long box near the short one's
    # face (outside the short box), the nearest surface is the short box's, whose pseudo-normal says outside.
    a = trimesh.creation.box(extents=(2.0, 0.4, 0.4))
    b = trimesh.creation.box(extents=(0.4, 2.0, 0.4))
    verts = np.vstack([a.vertices, b.vertices]) + 1.5
    faces = np.vstack([a.faces, b.faces + len(a.vertices)])
    ob = posed_mesh(verts, faces, mode="solid")
    ra, rb = Box((1.5, 1.5, 1.5), (2.0, 0.4, 0.4)), Box((1.5, 1.5, 1.5), (0.4, 2.0, 0.4))
    p = rng.uniform(0.0, 3.0, (20000, 3))
    ref = np.minimum(ra.signed_distance(p), rb.signed_distance(p))
    d = ob.signed_distance(p)
    assert (ref < 0).sum() > 300
    assert np.array_equal(d < 0, ref < 0)
    exact = (ref > -ob.query().sign_reach_m) & (ref < 1.0)
    assert np.max(np.abs(d[exact] - ref[exact])) < 1e-9
    # The point the single pseudo-normal got wrong: inside the long box, 5 cm from the short box's side.
    probe = np.array([[1.5 + 0.25, 1.5, 1.5]])
    assert ob.signed_distance(probe)[0] < 0


def test_disjoint_closed_parts_share_one_query():
    a = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    verts = np.vstack([a.vertices + 1.0, a.vertices + 3.0])
    faces = np.vstack([a.faces, a.faces + len(a.vertices)])
    ob = posed_mesh(verts, faces, mode="solid")
    assert ob.query()._parts == []
    assert ob.signed_distance(np.array([[1.0, 1.0, 1.0], [3.0, 3.0, 3.3]])) == pytest.approx([-0.25, 0.05])


def _edge_check_by_rows(faces):
    """The edge test as it was (np.unique over rows): the reference for the keyed one."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    return bool(np.all(counts == 2)), bool(np.all(dcounts == 1))


def test_the_keyed_edge_test_agrees_with_the_row_test():
    from kinopt.core.geometry.mesh import _edge_check

    faces = np.asarray(trimesh.creation.icosphere(subdivisions=3).faces, dtype=np.int64)
    flipped = faces.copy()
    flipped[7] = flipped[7, ::-1]
    cases = {"closed": faces, "flipped": flipped, "open": faces[1:], "doubled": np.vstack([faces, faces[:1]])}
    expected = {
        "closed": (True, True),
        "flipped": (True, False),
        "open": (False, True),
        "doubled": (False, False),
    }
    for name, f in cases.items():
        assert _edge_check(f) == _edge_check_by_rows(f) == expected[name], name


def test_the_fcl_model_of_a_mesh_is_built_once_per_process_and_priced_until_then():
    from kinopt.core.geometry import collision

    m = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    mesh = posed_mesh(
        m.vertices, m.faces, position=(2.0, 1.0, 1.234567), mode="solid"
    )  # a pose no other test has
    assert collision.fcl_build_cost_s([mesh]) == pytest.approx(
        collision._BUILD_S_PER_TRIANGLE[0] * len(mesh.faces)
    )
    scene = Scene(Room((0, 0, 0), (4, 2, 3)), (mesh,))
    first = CollisionWorld(scene)
    assert collision.fcl_build_cost_s([mesh]) == 0.0
    second = CollisionWorld(scene)
    p = np.array([[2.0, 1.0, 0.3], [1.0, 1.0, 1.2], [2.0, 1.3, 1.234567]])
    d1, hit1 = first.sphere_clearance(p, 0.1)
    d2, hit2 = second.sphere_clearance(p, 0.1)
    np.testing.assert_allclose(d1, d2)
    assert list(hit1) == list(hit2) == [False, False, True]
    # Below the sphere (an icosphere's lowest vertex is at its radius): from the floor wall too.
    assert d2[0] == pytest.approx(min(1.234567 - 0.4 - 0.3, 0.3) - 0.1, abs=0.02)


def test_merged_vertices_are_np_uniques_rows_in_its_order(rng):
    """The lexsort merge gives what np.unique(axis=0) gave (same vertices in the same order, so the same
    digests), including negative coordinates and corners within the tolerance."""
    from kinopt.core.geometry.mesh import merge_vertices

    base = rng.uniform(-2.0, 2.0, size=(200, 3))
    corners = base[rng.integers(0, 200, size=900)] + rng.uniform(-1e-11, 1e-11, size=(900, 3))
    faces = np.arange(900).reshape(-1, 3)
    v, f = merge_vertices(corners, faces)
    key = np.round(corners / 1e-9).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    np.testing.assert_array_equal(v, corners[first])
    np.testing.assert_array_equal(f, inverse.reshape(-1)[faces])
    assert len(v) < 300  # merged (a corner rounded across a grid line of the tolerance may stay apart)
