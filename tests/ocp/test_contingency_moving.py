"""Contingency plans among moving obstacles: every phase is constrained, and verified, at its own scene time."""

from __future__ import annotations

import numpy as np
import pytest

from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Room, RopePlane, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.vehicle import Vehicle
from kinopt.core.verify import Verifier
from kinopt.ocp import contingency
from kinopt.ocp.contingency import ContingencyOCP, ContingencyPlan
from kinopt.ocp.obstacles import MovingShape, moving_shape
from kinopt.ocp.options import ContingencyMethod, ContingencyMode, ContingencyOptions, OCPOptions
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.recovery import recover
from kinopt.planning.result import PlanResult

pytestmark = pytest.mark.slow

# A ball crossing the straight corridor at x = 7.5 (y 1 -> 5 from t = 8.4 s to 10.4 s, then gone). The intact
# drone is past x = 7.5 at t ~ 7.9 s, the broken branches (0.6 m/s from the crossing at t ~ 5.17 s) only at
# t ~ 9.4 s: right when the ball is there.
BALL = MovingObstacle((8.4, 10.4), ((7.5, 1.0, 1.5), (7.5, 5.0, 1.5)), radius=0.4, after=AfterLast.LEAVE)

# The static rope plan before moving obstacles reached ContingencyOCP (recorded with ocp/contingency.py of
# commit 53df7e8), from the guide-only plain plan (no sampler: no dependence on the wall clock). Re-recorded when
# the NLP's clearance gained the between-points allowance (the room walls moved in by it; the branches changed
# by under 2e-8 s), and again when the broken branches got the plain plan's spatial resolution (intervals from
# their distance, not their slower time: the NLP 27 % smaller; arrivals within 0.4 %), and the nominal mode's
# once more when its broken branches' weight went from 1 % to 10 % (the broken branches 3 ms shorter, the
# nominal arrival 4e-7 s later), and the worst case's when its tie-break weight went from 1 % to 10 % (the latest
# arrival 6.6 ms later, 11.3958 s, the intact one 0.10 s sooner, 15 IPOPT iterations instead of 20).
STATIC_PLAIN_S = 8.72344955038464
STATIC = {  # mode: crossing time, branch durations (intact, plus, minus), nominal duration [s]
    ContingencyMode.NOMINAL: (  # re-recorded when the nominal broken weight went from 1 % to 10 %
        5.211460227153439,
        (3.9194708494047283, 6.193678426645119, 6.193678426645115),
        9.130931076558166,
    ),
    ContingencyMode.WORST_CASE: (  # re-recorded when the worst case's tie-break weight went from 1 % to 10 %
        5.189431061701183,
        (3.9418134819517654, 6.206376853879537, 6.206376853879537),
        9.131244543652947,
    ),
}


def rope_problem(moving: tuple[MovingObstacle, ...] = ()) -> PlanningProblem:
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (), RopePlane((5.0, 0.0), (5.0, 6.0)), moving=moving)
    return PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9.0, 3.0, 1.5), 0.3), Vehicle())


def _plan(pb: PlanningProblem, method: ContingencyMethod = ContingencyMethod.COUPLED) -> PlanResult:
    """The plan with the coupled NLP (what the recorded numbers below are of), or ``method``."""
    opts = PlanOptions(
        seed=0,
        budget_s=30,
        seed_budget_after_ocp_s=0.5,
        contingency=ContingencyOptions(ContingencyMode.NOMINAL, method=method),
    )
    return plan(pb, opts)


@pytest.fixture(scope="module")
def moving_pb() -> PlanningProblem:
    return rope_problem((BALL,))


@pytest.fixture(scope="module")
def static_plan() -> ContingencyPlan:
    res = _plan(rope_problem())
    assert res.status is PlanStatus.OPTIMAL and res.contingency is not None, res.reason
    return res.contingency


@pytest.fixture(scope="module")
def moving_plan(moving_pb) -> ContingencyPlan:
    res = _plan(moving_pb)
    assert res.status is PlanStatus.OPTIMAL and res.contingency is not None, res.reason
    return res.contingency


def test_a_static_rope_scene_plans_exactly_as_before():
    pb = rope_problem()
    res = plan(pb, PlanOptions(seed=0, budget_s=30, starts=("guide",), seed_budget_after_ocp_s=0.0))
    assert res.status is PlanStatus.OPTIMAL and res.trajectory is not None
    assert res.trajectory.duration == pytest.approx(STATIC_PLAIN_S, abs=1e-9)
    for mode, (crossing, durations, nominal) in STATIC.items():
        c = ContingencyOCP(pb, ContingencyOptions(mode), OCPOptions()).solve(res.trajectory)
        assert c.verified, c.reason
        assert c.crossing_time_s == pytest.approx(crossing, abs=1e-9)
        for b, d in zip(c.branches, durations, strict=True):
            assert b.duration_s == pytest.approx(d, abs=1e-9)
        assert c.nominal.duration == pytest.approx(nominal, abs=1e-9)
    # Its NLP key carries no moving shape: the same key (and solver) as before.
    assert any(
        k == contingency._Key(k.n0, k.nb, k.counts, k.body, k.max_iter, k.tol) for k in contingency._CACHE
    )


def test_every_phase_keeps_clear_of_the_ball_at_its_own_scene_time(moving_pb, moving_plan):
    c = moving_plan
    assert c.verified, c.reason
    assert moving_shape(moving_pb.scene) == MovingShape(4, 0, 4)
    assert any(k.moving == MovingShape(4, 0, 4) for k in contingency._CACHE)
    verifier = Verifier(moving_pb)
    xc = np.asarray(c.crossing_state)
    # The nominal flight hardly notices the ball: its crossing moves by a few ms (the broken branches' 10 % weight
    # lets it trade a little of the intact arrival for their wait).
    assert c.crossing_time_s == pytest.approx(STATIC[ContingencyMode.NOMINAL][0], abs=5e-3)
    nominal = verifier.verify(c.nominal, t0=0.0)
    assert nominal.passed, nominal.reason
    # The ball is 2 m off when it passes (0.723 m at the 1 % broken weight).
    assert nominal.min_clearance_m == pytest.approx(0.718, abs=5e-3)
    # And its arrival by a few ms (5.6 ms: the broken branches weigh 10 % and wait for the ball).
    assert c.nominal.duration == pytest.approx(STATIC[ContingencyMode.NOMINAL][2], abs=1e-2)
    for b in c.branches:
        # The branch's own certificate is the one at scene time crossing + branch time; re-check independently.
        cert = verifier.verify(b.trajectory, start=xc, t0=c.crossing_time_s)
        assert cert.passed and b.certificate.passed, cert.reason
        assert b.certificate.min_clearance_m == pytest.approx(cert.min_clearance_m, abs=1e-12)
    for sign in (1, -1):
        b = c.branch(sign)
        # The ball is what limits the broken branches: they wait for it, just clear (by the margin, the moving
        # allowance, the between-points one and the chord slack at the midpoints: about 1.4 cm on these 0.33 s
        # intervals), about 0.4 s later than without.
        assert 0.01 <= b.certificate.min_clearance_m < 0.065
        assert b.duration_s == pytest.approx(6.53, abs=0.03)  # 6.60 at the 1 % weight, for 5.6 ms of intact
        assert b.duration_s > STATIC[ContingencyMode.NOMINAL][1][1] + 0.3


def test_the_plan_that_ignores_the_ball_hits_it_after_a_strike(moving_pb, static_plan):
    c = static_plan
    verifier = Verifier(moving_pb)
    xc = np.asarray(c.crossing_state)
    assert verifier.verify(c.nominal, t0=0.0).passed  # the intact flight never meets it
    assert verifier.verify(c.branch(0).trajectory, start=xc, t0=c.crossing_time_s).passed
    for sign in (1, -1):
        cert = verifier.verify(c.branch(sign).trajectory, start=xc, t0=c.crossing_time_s)
        assert not cert.collision_free
        assert cert.min_clearance_m == pytest.approx(-0.59, abs=0.01)
        assert c.crossing_time_s + cert.min_clearance_time_s == pytest.approx(9.4, abs=0.2)


def test_a_resolve_after_a_strike_is_posed_at_the_strike_time(moving_pb, moving_plan, static_plan):
    """A measured state 22 cm off the crossing, 0.3 s after it: the re-solve keeps clear of the ball at scene
    time strike + its own time; the same re-solve without the ball hits it."""
    verifier = Verifier(moving_pb)
    results = {}
    for name, pb, c in (("moving", moving_pb, moving_plan), ("static", rope_problem(), static_plan)):
        x = np.asarray(c.crossing_state).copy()
        x[0] += 0.2
        x[1] += 0.1
        t_strike = c.crossing_time_s + 0.3
        rec = recover(pb, c, 1, measured_state=x, measured_time_s=t_strike)
        assert rec.source == "resolved" and not rec.solver_status.startswith("failed"), rec.solver_status
        np.testing.assert_array_equal(rec.trajectory.states[0], x)
        results[name] = (rec, verifier.verify(rec.trajectory, start=x, t0=t_strike))
    rec, cert = results["moving"]
    assert rec.certificate.passed and cert.passed, cert.reason
    assert rec.certificate.min_clearance_m == pytest.approx(cert.min_clearance_m, abs=1e-12)
    assert 0.0 <= cert.min_clearance_m < 0.05
    rec, cert = results["static"]
    assert rec.certificate.passed  # in its own (ball-free) scene
    assert not cert.collision_free and cert.min_clearance_m < -0.3


def test_the_staged_plan_waits_for_the_ball_in_its_broken_branches(moving_pb):
    """The staged solve among the ball: the retimed nominal passes it 2 m off; the broken branches' warm starts
    (the nominal's path at 0.6 m/s) would meet it at t ~ 9.4 s, so each branch's NLP runs from the crossing, on
    the scene's clock from the crossing time, and waits for it."""
    res = _plan(moving_pb, ContingencyMethod.STAGED)
    assert res.status is PlanStatus.OPTIMAL and res.contingency is not None, res.reason
    c = res.contingency
    assert c.method is ContingencyMethod.STAGED and c.verified, c.reason
    verifier = Verifier(moving_pb)
    xc = np.asarray(c.crossing_state)
    assert verifier.verify(c.nominal, t0=0.0).passed
    for sign in (1, -1):
        b = c.branch(sign)
        cert = verifier.verify(b.trajectory, start=xc, t0=c.crossing_time_s)
        assert cert.passed, cert.reason
        assert 0.01 <= cert.min_clearance_m < 0.1  # just clear of the ball, by the margin and the allowances
        assert "NLP" in c.solver_status
        # Later than the ball-free branch at the broken bound (about 6.2 s from the crossing), as it waits.
        assert b.duration_s > STATIC[ContingencyMode.NOMINAL][1][1] + 0.2
