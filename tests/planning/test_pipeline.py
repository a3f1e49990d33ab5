"""The pipeline end to end on small problems: what its answer reports about the stages."""

from __future__ import annotations

import pytest

from kinopt.core.status import PlanStatus
from kinopt.ocp.options import OCPOptions, OCPSolver
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from tests.conftest import assert_verified, open_room_problem


@pytest.mark.parametrize("solver", [OCPSolver.FATROP, OCPSolver.IPOPT])
def test_the_ocp_stage_names_the_solver_that_answered(solver: OCPSolver) -> None:
    d, r = 6.0, 0.3
    pb = open_room_problem(distance=d, radius=r)
    res = plan(pb, PlanOptions(seed=0, budget_s=30, ocp=OCPOptions(solver=solver)))
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.ocp_stage is not None and res.ocp_stage.solver == str(solver)
    assert res.trajectory is not None and res.duration_s == pytest.approx((d - r) + 1.0, rel=0.005, abs=0.011)
    assert_verified(pb, res.trajectory)
