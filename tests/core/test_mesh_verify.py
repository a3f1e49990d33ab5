"""The verifier against meshes and clouds: FCL (BVH, spheres) and the exact distances agree, and a graze of 1 mm
between two checked points is caught."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from kinopt.core.geometry.collision import CollisionWorld
from kinopt.core.geometry.mesh import EXACT_BAND_M, posed_mesh
from kinopt.core.geometry.pointcloud import posed_cloud
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.integrate import rollout_constant
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier
from kinopt.planning.format import load_request

ROOT = Path(__file__).resolve().parents[2]
SIDE = 0.6


def _edge_box(gap_m: float, mesh: bool):
    """A 0.6 m square pillar turned 45 degrees, its vertical edge ``gap_m`` beyond the body (radius 0.2) of a
    flight along y = 2: the body passes the edge, not a face, so only a short stretch comes close."""
    cy = 2.0 + 0.2 + gap_m + SIDE / math.sqrt(2.0)
    if not mesh:
        return Box((4.0, cy, 1.5), (SIDE, SIDE, 3.0), (0.0, 0.0, math.pi / 4))
    m = trimesh.creation.box(extents=(SIDE, SIDE, 3.0))
    return posed_mesh(m.vertices, m.faces, position=(4.0, cy, 1.5), rpy=(0, 0, math.pi / 4), mode="solid")


def _problem(obstacle) -> PlanningProblem:
    scene = Scene(Room((0.0, 0.0, 0.0), (12.0, 4.0, 3.0)), (obstacle,))
    return PlanningProblem(scene, (1.0, 2.0, 1.5, 0.0, 0.0, 0.0), GoalRegion((7.0, 2.0, 1.5), 0.3))


def _straight(pb: PlanningProblem) -> Trajectory:
    """Accelerate for 2 s, cruise for 4.75 s: three knots, none near x = 4 (checked points 2 and 4.75 s apart)."""
    x0 = pb.start_array
    u1 = np.array([0.0, 0.0, 0.5])
    x1 = rollout_constant(pb.vehicle, x0, u1, 0.02, 100)[-1]
    x2 = rollout_constant(pb.vehicle, x1, np.zeros(3), 0.0475, 100)[-1]
    return Trajectory(
        np.array([0.0, 2.0, 6.75]),
        np.stack([x0, x1, x2]),
        np.stack([u1, np.zeros(3), np.zeros(3)]),
        ControlHold.ZERO_ORDER,
    )


@pytest.mark.parametrize("mesh", [True, False])
def test_a_graze_of_one_millimetre_between_checked_points_is_rejected(mesh):
    pb = _problem(_edge_box(-0.001, mesh))
    traj = _straight(pb)
    assert np.all(pb.body_clearance(traj.states) > 0.5)  # the checked points are far from the pillar
    cert = Verifier(pb).verify(traj)
    assert not cert.passed and not cert.collision_free
    assert cert.min_clearance_m == pytest.approx(-0.001, abs=2e-4)
    assert 3.9 < cert.min_clearance_time_s < 4.1  # x = 4 is passed at t = 4 s


def test_one_millimetre_clear_of_the_mesh_passes_and_equals_the_primitive():
    clear = Verifier(_problem(_edge_box(0.001, True))).verify(_straight(_problem(_edge_box(0.001, True))))
    assert clear.passed, clear.reason
    prim = Verifier(_problem(_edge_box(0.001, False))).verify(_straight(_problem(_edge_box(0.001, False))))
    assert clear.min_clearance_m == pytest.approx(prim.min_clearance_m, abs=1e-9)
    assert 0.0 < clear.min_clearance_m < 0.0012


def test_a_body_wholly_inside_a_solid_mesh_is_a_collision():
    m = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    big = posed_mesh(m.vertices, m.faces, position=(4.0, 2.0, 1.5), mode="solid")
    pb = _problem(big)
    x = np.array([4.0, 2.0, 1.5, 0, 0, 0])
    hover = Trajectory(np.array([0.0, 1.0]), np.stack([x, x]), np.zeros((2, 3)), ControlHold.ZERO_ORDER)
    # FCL alone (the surface) sees nothing: the exact signed distance does.
    d, hit = CollisionWorld(pb.scene).sphere_clearance(x[None, :3], 0.2)
    assert not hit[0] and d[0] > 0.7
    cert = Verifier(pb, world=CollisionWorld(pb.scene)).verify(hover, start=x)
    assert not cert.passed and cert.min_clearance_m < -1.0


@pytest.mark.parametrize("which", ["mesh_lab.json", "mesh_lab_cloud.json"])
def test_fcl_and_the_exact_distances_agree_on_random_queries(which, rng):
    problem, _ = load_request(ROOT / "examples" / which)
    scene = problem.scene
    world = CollisionWorld(scene)
    (ob,) = scene.obstacles
    # 600 probes, most within half a metre of a surface: near a surface is where they could disagree.
    lo, hi = scene.room.lo_array, scene.room.hi_array
    p = rng.uniform(lo, hi, (3000, 3))
    d_ob = ob.signed_distance(p)
    p = np.concatenate([p[(d_ob > -0.1) & (d_ob < 0.5)][:500], p[:100]])
    assert len(p) == 600
    r = 0.2
    d, hit = world.sphere_clearance(p, r)
    exact = scene.clearance(p) - r
    outside = ob.signed_distance(p) > -r  # a probe wholly inside a solid is the exact distance's alone
    assert np.array_equal(hit[outside], exact[outside] <= 0.0)
    band = outside & ~hit & (exact + r < EXACT_BAND_M)
    assert band.sum() >= 200
    assert np.max(np.abs(d[band] - exact[band])) < 1e-6


def test_a_cloud_graze_is_rejected_and_equals_the_ball():
    # One ball of radius 0.3 whose surface the body passes 1 mm into.
    cloud = posed_cloud([[4.0, 2.0 + 0.2 + 0.3 - 0.001, 1.5]], radius=0.3)
    pb = _problem(cloud)
    cert = Verifier(pb).verify(_straight(pb))
    assert not cert.passed and cert.min_clearance_m == pytest.approx(-0.001, abs=2e-4)
