"""The contingency stage of the pipeline (``planning.contingency``): it poses the contingency OCP with the plan's
own OCP options, and reports the solver that answered."""

from __future__ import annotations

import numpy as np
import pytest

from kinopt.core.geometry.scene import Cylinder, Room, RopePlane, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.ocp.options import ContingencyMode, ContingencyOptions, OCPOptions
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from tests.conftest import assert_verified

MARGIN_M = 0.15


def pillar_rope_problem() -> PlanningProblem:
    """The open rope scene (plane x = 5) with a pillar on the straight line behind the plane: every branch
    passes it as closely as the clearance margin allows."""
    scene = Scene(
        Room((0, 0, 0), (10, 6, 3)), (Cylinder((7.0, 3.0), 0.4, 0.0, 3.0),), RopePlane((5.0, 0.0), (5.0, 6.0))
    )
    return PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9.0, 3.0, 1.5), 0.3))


@pytest.mark.slow
def test_the_plans_clearance_margin_reaches_the_contingency_plan() -> None:
    pb = pillar_rope_problem()
    opts = PlanOptions(
        seed=0,
        budget_s=60,
        seed_budget_after_ocp_s=0.5,
        ocp=OCPOptions(clearance_margin_m=MARGIN_M),
        contingency=ContingencyOptions(ContingencyMode.NOMINAL),
    )
    res = plan(pb, opts)
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.contingency is not None and res.contingency.verified, res.contingency
    assert res.trajectory is res.contingency.nominal
    assert_verified(pb, res.trajectory)
    # The branches pass the pillar: the margin is active, and it is the plan's (default: 0.01 m).
    clearances = [b.certificate.min_clearance_m for b in res.contingency.branches]
    assert min(clearances) >= MARGIN_M - 0.02, clearances
    assert min(clearances) <= MARGIN_M + 0.05, clearances  # active: the pillar is passed closely
    assert res.certificate is not None and res.certificate.min_clearance_m >= MARGIN_M - 0.02
    assert np.isfinite(res.contingency.price_of_robustness_s)


def _open_rope(plane_x: float) -> PlanningProblem:
    """The open room from (1, 3, 1.5) to the ball of 0.3 m round (9, 3, 1.5), the rope plane at x = plane_x."""
    return _rope((plane_x, 0.0), (plane_x, 6.0))


def _rope(a: tuple[float, float], b: tuple[float, float]) -> PlanningProblem:
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (), RopePlane(a, b))
    return PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9.0, 3.0, 1.5), 0.3))


CONTINGENCY = PlanOptions(
    seed=0, budget_s=60, seed_budget_after_ocp_s=0.5, contingency=ContingencyOptions(ContingencyMode.NOMINAL)
)


@pytest.mark.parametrize("plane_a, plane_b", [((1.0, 0.0), (1.0, 6.0)), ((1.0, 3.0), (9.0, 3.0))])
def test_a_start_on_the_rope_plane_is_answered_with_a_reason(plane_a, plane_b) -> None:
    # Through the start, and along the whole path (through start and goal): there is no flight before a strike.
    res = plan(_rope(plane_a, plane_b), CONTINGENCY)
    assert res.status is PlanStatus.NO_SOLUTION
    assert "start lies on the rope plane" in res.reason
    assert res.trajectory is None and res.contingency is None


def test_a_goal_ball_over_the_plane_needs_no_contingency_when_the_plan_stops_short_of_it() -> None:
    # The plane at x = 8.8 cuts the goal's ball (8.7 - 9.3); the plain plan enters the ball at x = 8.7, before it.
    res = plan(_open_rope(8.8), CONTINGENCY)
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.contingency is None
    assert res.trajectory is not None and res.trajectory.states[-1, 0] < 8.8
    assert_verified(_open_rope(8.8), res.trajectory)


@pytest.mark.slow
def test_a_goal_ball_over_the_plane_is_guarded_when_the_plan_crosses_before_it() -> None:
    # The plane at x = 8.6, just before the ball (8.7 - 9.3): the plan crosses, the branches start from there.
    pb = _open_rope(8.6)
    res = plan(pb, CONTINGENCY)
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.contingency is not None and res.contingency.verified
    assert abs(pb.scene.rope_plane.side(res.contingency.crossing_state)) < 1e-6
