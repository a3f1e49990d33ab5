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
