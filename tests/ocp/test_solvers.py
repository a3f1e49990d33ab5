"""fatrop (multiple shooting) against IPOPT (Hermite-Simpson collocation): two transcriptions, two solvers."""

import dataclasses

import numpy as np
import pytest

from kinopt.core.geometry.grid import lower_bound
from kinopt.core.verify import Verifier
from kinopt.ocp.min_time import MinTimeOCP, OCPResult
from kinopt.ocp.options import OCPOptions, OCPSolver
from kinopt.ocp.warm_start import guide_warm_start
from tests.conftest import assert_verified, cluttered_problem, open_room_problem


@pytest.mark.parametrize("speed_max, extra", [(None, 1.0), (0.0, 2.0)])
def test_fatrop_meets_the_straight_line_closed_form(speed_max, extra):
    d, r = 6.0, 0.3
    pb = open_room_problem(distance=d, radius=r, speed_max=speed_max)
    warm = guide_warm_start(pb, lower_bound(pb).path)
    res = MinTimeOCP(pb, OCPOptions(solver=OCPSolver.FATROP)).solve(warm)
    assert res.success and res.solver is OCPSolver.FATROP, res.solver_status
    assert res.trajectory.duration == pytest.approx((d - r) + extra, rel=0.005, abs=0.011)
    assert_verified(pb, res.trajectory)


@pytest.mark.slow
def test_fatrop_and_ipopt_agree_in_clutter():
    pb = cluttered_problem()
    warm = guide_warm_start(pb, lower_bound(pb).path)
    a = MinTimeOCP(pb, OCPOptions(solver=OCPSolver.IPOPT)).solve(warm, intervals=40)
    b = MinTimeOCP(pb, OCPOptions(solver=OCPSolver.FATROP)).solve(warm, intervals=40)
    assert a.success and b.success
    assert b.trajectory.duration == pytest.approx(a.trajectory.duration, rel=2e-3)
    np.testing.assert_allclose(b.trajectory.states[:, :3], a.trajectory.states[:, :3], atol=0.05)
    for res in (a, b):
        assert_verified(pb, res.trajectory)


def test_fatrop_failure_falls_back_to_ipopt(monkeypatch):
    pb = cluttered_problem()
    warm = guide_warm_start(pb, lower_bound(pb).path)
    real_run = MinTimeOCP._run

    def failing_fatrop(self, solver_name, *args, **kwargs):  # type: ignore[no-untyped-def]
        res: OCPResult = real_run(self, solver_name, *args, **kwargs)
        if solver_name is OCPSolver.FATROP:
            return dataclasses.replace(res, success=False, solver_status="Maximum_Iterations_Exceeded")
        return res

    monkeypatch.setattr(MinTimeOCP, "_run", failing_fatrop)
    res = MinTimeOCP(pb, OCPOptions(solver=OCPSolver.FATROP)).solve(warm, intervals=40)
    assert res.success and res.solver is OCPSolver.IPOPT
    assert res.solver_status.startswith("fatrop Maximum_Iterations_Exceeded; ipopt")
    assert Verifier(pb).verify(res.trajectory).passed
