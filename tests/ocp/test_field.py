"""The distance field in the NLP: the CasADi spline equals the field's own, and meshes plan to optimal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from kinopt.core.geometry.mesh import posed_mesh
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.geometry.sdf import build_field
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.ocp.field import field_function
from kinopt.planning.format import load_request
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from tests.conftest import assert_verified

ROOT = Path(__file__).resolve().parents[2]


def test_the_casadi_spline_equals_the_field(rng):
    m = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    scene = Scene(
        Room((0, 0, 0), (2.0, 2.0, 2.0)), (posed_mesh(m.vertices, m.faces, position=(1, 1, 1), mode="solid"),)
    )
    field = build_field(scene, 0.1)
    fn = field_function(field)
    p = rng.uniform(0.0, 2.0, (200, 3))
    got = np.asarray(fn.map(200)(p.T)).reshape(-1)
    assert np.max(np.abs(got - field.evaluate(p))) < 1e-9


def _pillar_problem(mesh: bool) -> PlanningProblem:
    room = Room((0.0, 0.0, 0.0), (8.0, 4.0, 3.0))
    if mesh:
        m = trimesh.creation.box(extents=(1.0, 1.2, 3.0))
        ob = posed_mesh(m.vertices, m.faces, position=(4.0, 1.8, 1.5), mode="solid")
    else:
        ob = Box((4.0, 1.8, 1.5), (1.0, 1.2, 3.0))
    return PlanningProblem(
        Scene(room, (ob,)), (1.0, 2.0, 1.5, 0.0, 0.0, 0.0), GoalRegion((7.0, 2.0, 1.5), 0.3)
    )


@pytest.mark.slow
def test_a_mesh_pillar_plans_optimal_within_one_percent_of_the_box():
    results = {}
    for mesh in (False, True):
        problem = _pillar_problem(mesh)
        result = plan(problem, PlanOptions(seed=0, budget_s=30.0))
        assert result.status == "optimal", result.reason
        assert_verified(problem, result.trajectory)
        results[mesh] = result.trajectory.duration
    # Within the field's error bound's worth either way: the field demands ``e`` (0.017 m) more clearance, the
    # box's smooth constraint its smoothing allowance (ocp.obstacles): neither is the true minimum.
    assert results[True] == pytest.approx(results[False], rel=0.003)


@pytest.mark.slow
@pytest.mark.parametrize("example", ["mesh_lab.json", "mesh_lab_cloud.json"])
def test_the_example_labs_plan_optimal(example):
    problem, options = load_request(ROOT / "examples" / example)
    result = plan(problem, options)
    assert result.status == "optimal", result.reason
    assert result.certificate is not None and result.certificate.passed
    assert_verified(problem, result.trajectory)


def test_the_first_nlp_on_a_field_is_priced_with_the_splines_derivation():
    # The first NLP built on a field's spline also derives it (seconds for a room at 5 cm; later NLPs on the
    # same spline take milliseconds): a stage that cannot stop a build must see that cost before it starts.
    from kinopt.core.trajectory import ControlHold, Trajectory
    from kinopt.ocp.field import derive_cost_s, scene_field
    from kinopt.ocp.min_time import MinTimeOCP, clear_cache
    from kinopt.ocp.options import OCPOptions

    m = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    room = Room((0.0, 0.0, 0.0), (3.0, 1.6, 1.2))
    ob = posed_mesh(m.vertices, m.faces, position=(1.5, 0.3, 0.6), mode="solid")
    problem = PlanningProblem(Scene(room, (ob,)), (0.5, 0.8, 0.6, 0, 0, 0), GoalRegion((2.5, 0.8, 0.6), 0.2))
    options = OCPOptions(field_step_m=0.1)
    field = scene_field(problem, options.field_step_m, options.clearance_margin_m)
    assert field is not None
    clear_cache()
    t = np.linspace(0.0, 4.0, 41)
    x = np.zeros((41, 6))
    x[:, 0], x[:, 1], x[:, 2], x[:, 5] = 0.5 + 0.5 * t, 0.8, 0.6, 0.5
    warm = Trajectory(t, x, np.zeros((41, 3)), ControlHold.LINEAR)
    ocp = MinTimeOCP(problem, options)
    derive = derive_cost_s(field.digest)
    assert derive > 0.0
    first = ocp.build_cost_s(warm, 20)
    assert first > derive
    ocp.solve(warm, intervals=20)
    assert derive_cost_s(field.digest) == 0.0  # derived: the next shape is priced as an NLP alone
    assert ocp.build_cost_s(warm, 30) < first - 0.5 * derive
