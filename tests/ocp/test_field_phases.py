"""Meshes in every OCP: the contingency (rope) plan and the strike re-solve constrain the body with the same
distance field as the plain plan, so a lab given as a mesh gets verified branches and recoveries, as long as
the same lab given as boxes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from kinopt.core.geometry.mesh import posed_mesh
from kinopt.core.geometry.scene import Box, Room, RopePlane, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import ContingencyOCP, first_crossing_time
from kinopt.ocp.options import ContingencyMode, ContingencyOptions, OCPOptions
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.recovery import recover

pytestmark = pytest.mark.slow

BLOCK = Box((6.0, 3.0, 1.5), (1.0, 0.6, 3.0), (0.0, 0.0, 0.3))


def _problem(obstacle) -> PlanningProblem:
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (obstacle,), RopePlane((5.0, 0.0), (5.0, 6.0)))
    return PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9.0, 3.0, 1.5), 0.3))


def _block_mesh():
    m = trimesh.creation.box(extents=(1.0, 0.6, 3.0))
    v = m.vertices @ BLOCK.rotation.T + np.asarray(BLOCK.center)
    return posed_mesh(v, m.faces, mode="solid", name="block")


@pytest.fixture(scope="module")
def both():
    """(problem, plain trajectory, contingency plan) for the block as a box and as a mesh."""
    out = {}
    for name, ob in (("box", BLOCK), ("mesh", _block_mesh())):
        pb = _problem(ob)
        res = plan(pb, PlanOptions(seed=0, budget_s=60))
        assert res.status is PlanStatus.OPTIMAL
        c = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions()).solve(
            res.trajectory
        )
        out[name] = (pb, res.trajectory, c)
    return out


def test_a_contingency_plan_around_a_mesh_verifies_like_the_box(both):
    pb, _, c = both["mesh"]
    assert c.verified, c.reason
    # Every branch re-checked here against the exact mesh (the certificates' own clearance).
    for cert in (c.nominal_certificate, *(b.certificate for b in c.branches)):
        assert cert.passed and cert.min_clearance_m >= 0.0
    box = both["box"][2]
    # The same geometry: durations within the field's error bound's worth (0.3 %).
    assert c.nominal.duration == pytest.approx(box.nominal.duration, rel=3e-3)


def test_a_strike_re_solve_next_to_a_mesh_is_resolved_and_verified(both):
    pb, traj, c = both["mesh"]
    flown = Verifier(pb).fly(traj)
    tc = first_crossing_time(pb.scene.rope_plane, flown.times, flown.states)
    assert tc is not None
    xc = traj.state_at(np.array([tc]))[0]
    for sign in (1, -1):
        rec = recover(pb, c, sign, measured_state=xc, measured_time_s=tc)
        assert rec.status is PlanStatus.OPTIMAL and rec.source == "resolved", rec.reason
        assert rec.certificate is not None and rec.certificate.passed
        clear = pb.body_clearance(Verifier(pb).fly(rec.trajectory, start=xc).states)
        assert np.min(clear) >= rec.required_clearance_m - 1e-6
