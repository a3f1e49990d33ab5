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


@pytest.mark.slow
def test_a_contingency_plan_sends_one_final_event_last_with_the_answer_status() -> None:
    from kinopt.core.progress import EventKind, ProgressEvent
    from kinopt.planning.format import load_request
    from tests.conftest import ROOT

    problem, options = load_request(ROOT / "examples" / "rope_lab.json")
    events: list[ProgressEvent] = []
    res = plan(problem, options, progress=events.append)
    kinds = [e.kind for e in events]
    assert kinds.count(EventKind.FINAL) == 1 and kinds[-1] is EventKind.FINAL
    assert "contingency" in {e.stage for e in events}
    assert events[-1].data["status"] == str(res.status) and res.contingency is not None
