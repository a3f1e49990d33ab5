"""Recovery after a rope strike from any measured state (planning.recovery, ocp.recovery): over-speed strikes
brake to the broken bound, no answer crosses the plane again, states next to obstacles keep what clearance
they can, and an impossible recovery says so."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinopt.core.geometry.scene import Box, Room, RopePlane, Scene
from kinopt.core.problem import PLANE_TOL_M, GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Vehicle
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import ContingencyOCP, ContingencyPlan, first_crossing_time
from kinopt.ocp.options import ContingencyMode, ContingencyOptions, OCPOptions
from kinopt.ocp.recovery import brake_time_s
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.recovery import recover

pytestmark = pytest.mark.slow

# Past the rope plane (x = 5) a block stands in the way: x 5.5..6.5, y 2.7..3.3.
BLOCK = Box((6.0, 3.0, 1.5), (1.0, 0.6, 3.0))


def blocked_problem() -> PlanningProblem:
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (BLOCK,), RopePlane((5.0, 0.0), (5.0, 6.0)))
    return PlanningProblem(scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9.0, 3.0, 1.5), 0.3), Vehicle())


@pytest.fixture(scope="module")
def planned() -> tuple[PlanningProblem, Trajectory, ContingencyPlan, float, np.ndarray]:
    """The plain plan (which crosses the plane at full speed), its contingency plan, and the plain plan's
    crossing time and state: where a drone flying the plain plan is struck."""
    pb = blocked_problem()
    res = plan(pb, PlanOptions(seed=0, budget_s=30))
    assert res.status is PlanStatus.OPTIMAL
    c = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions()).solve(res.trajectory)
    assert c.verified, c.reason
    flown = Verifier(pb).fly(res.trajectory)
    tc = first_crossing_time(pb.scene.rope_plane, flown.times, flown.states)
    assert tc is not None
    return pb, res.trajectory, c, tc, res.trajectory.state_at(np.array([tc]))[0]


def _independent_check(pb: PlanningProblem, rec, x: np.ndarray, t0: float) -> np.ndarray:
    """Re-fly the answer ourselves; return the flown states after checking speed, plane and clearance."""
    flown = Verifier(pb).fly(rec.trajectory, start=x)
    v = np.abs(flown.states[:, 5])
    vehicle = pb.vehicle
    kb, amax = vehicle.speed_max(1), vehicle.bounds.accel_max
    # The post-strike rule, written out here: kappa v_max, or full braking down to it.
    limit = np.maximum(kb, min(abs(x[5]), vehicle.bounds.speed_max) - amax * flown.times)
    assert np.all(v <= limit + 1e-6)
    plane = pb.scene.rope_plane
    ahead = np.sign(plane.side(pb.goal.center_array))  # the goal's side (here x > 5)
    assert np.all(ahead * plane.side(flown.states) >= min(0.0, ahead * float(plane.side(x))) - 1e-3)
    clear = pb.body_clearance(flown.states, t0 + flown.times)
    assert np.min(clear) >= rec.required_clearance_m - 1e-6
    return flown.states


def test_an_over_speed_strike_brakes_to_the_broken_bound_and_reaches_the_goal(planned):
    pb, _, c, tc, xc = planned
    assert xc[5] > pb.vehicle.speed_max(1) + 0.3  # the plain plan crosses at ~1 m/s, the bound is 0.6
    for sign in (1, -1):
        rec = recover(pb, c, sign, measured_state=xc, measured_time_s=tc)
        assert rec.status is PlanStatus.OPTIMAL and rec.source == "resolved", rec.reason
        assert rec.certificate is not None and rec.certificate.passed, rec.certificate.reason
        assert rec.solver_status == "Solve_Succeeded" and rec.trajectory.sign == sign
        np.testing.assert_array_equal(rec.trajectory.states[0], xc)
        assert rec.brake_s == pytest.approx(brake_time_s(pb, xc[5])) == pytest.approx((xc[5] - 0.6) / 0.5)
        states = _independent_check(pb, rec, xc, tc)
        assert np.linalg.norm(states[-1, :3] - pb.goal.center_array) <= pb.goal.radius
        # Braking at full deceleration: the speed at the end of the braking is the broken bound.
        at_brake = rec.trajectory.state_at(np.array([rec.brake_s]))[0]
        assert at_brake[5] == pytest.approx(0.6, abs=1e-6)


def test_the_broken_bound_without_the_braking_rule_would_reject_every_over_speed_strike(planned):
    """The verifier's speed rule is what admits these answers: held to kappa v_max from t = 0 they fail, and a
    profile that brakes more gently than the full deceleration fails the rule itself."""
    pb, _, c, tc, xc = planned
    rec = recover(pb, c, 1, measured_state=xc, measured_time_s=tc)
    assert rec.status is PlanStatus.OPTIMAL
    flown = Verifier(pb).fly(rec.trajectory, start=xc)
    assert np.max(pb.vehicle.state_violation(flown.states, 1)) > 0.3  # the constant bound: violated at once
    gentle = rec.trajectory.controls.copy()
    gentle[:, 2] = np.where(gentle[:, 2] < -0.45, -0.45, gentle[:, 2])  # brake at 0.45 m/s^2, not 0.5
    soft = dataclasses.replace(rec.trajectory, controls=gentle)
    cert = Verifier(pb).verify(soft, start=xc, t0=tc, keep_goal_side=True)
    assert not cert.passed and "bound violated" in cert.reason


def test_speed_limit_is_the_broken_bound_or_full_braking_from_a_faster_start():
    v = Vehicle()
    t = np.array([0.0, 0.2, 0.8, 1.0, 5.0])
    np.testing.assert_allclose(v.speed_limit(t, 1.0, 1), [1.0, 0.9, 0.6, 0.6, 0.6])
    np.testing.assert_allclose(v.speed_limit(t, -0.9, -1), [0.9, 0.8, 0.6, 0.6, 0.6])
    np.testing.assert_allclose(v.speed_limit(t, 0.3, 1), 0.6)  # from below: the broken bound throughout
    np.testing.assert_allclose(v.speed_limit(t, 1.0, 0), 1.0)  # intact: v_max
    np.testing.assert_allclose(v.speed_limit(t, 5.0, 1)[0], 1.0)  # never above the intact bound


def test_a_state_pointing_back_at_the_plane_turns_without_crossing_it(planned):
    pb, _, c, tc, xc = planned
    x = np.array([5.4, 4.5, 1.5, np.pi, 0.0, 0.5])  # 40 cm past the plane, flying back towards it at 0.5 m/s
    for sign in (1, -1):
        rec = recover(pb, c, sign, measured_state=x, measured_time_s=tc + 0.5)
        assert rec.status is PlanStatus.OPTIMAL, rec.reason
        _independent_check(pb, rec, x, tc + 0.5)


def test_the_verifier_rejects_a_recovery_that_crosses_back(planned):
    """The plane check is the verifier's: the same trajectory passes without it and fails with it."""
    pb, _, c, tc, xc = planned
    x = xc.copy()
    x[0] += 0.05
    x[3], x[5] = np.pi, 0.5  # flying back
    # Fly straight on for 1.5 s at the broken bound: 0.75 m, 70 cm back across the plane.
    n = 16
    t = np.linspace(0.0, 1.5, n)
    states = np.tile(x, (n, 1))
    states[:, 0] = x[0] - 0.5 * t
    back = Trajectory(t, states, np.tile([1 * -0.2, 0.0, 0.0], (n, 1)), ControlHold.LINEAR, sign=1)
    v = Verifier(pb)
    assert v.verify(back, start=x, t0=tc, require_goal=False).passed
    cert = v.verify(back, start=x, t0=tc, require_goal=False, keep_goal_side=True)
    assert not cert.passed and "crosses the rope plane again, by 0.7" in cert.reason


def test_a_state_next_to_an_obstacle_keeps_the_clearance_it_can(planned):
    pb, _, c, tc, _ = planned
    # Beside the block (its face at y = 2.7), 6 mm from it, flying along it at 0.9 m/s: closer than the
    # plan's margin (1 cm), so the required clearance is half what there is.
    x = np.array([5.6, 2.494, 1.5, 0.0, 0.0, 0.9])
    clear = float(pb.body_clearance(x))
    assert clear == pytest.approx(0.006, abs=1e-9) and clear < OCPOptions().clearance_margin_m
    for sign in (1, -1):
        rec = recover(pb, c, sign, measured_state=x, measured_time_s=tc)
        assert rec.status in (PlanStatus.OPTIMAL, PlanStatus.SEED_ONLY), rec.reason
        assert rec.required_clearance_m == pytest.approx(0.003)
        assert rec.certificate.required_clearance_m == pytest.approx(0.003)
        _independent_check(pb, rec, x, tc)


def test_an_unavoidable_second_crossing_is_an_escape_not_a_success(planned):
    """5 cm past the plane, flying back at 1 m/s: braking takes 1 m, so no plan keeps to the goal's side. The
    answer says so: a verified escape to hover with status escape and the reason, never a solver's success."""
    pb, _, c, tc, xc = planned
    x = xc.copy()
    x[0] += 0.05
    x[3], x[5] = np.pi, 1.0
    rec = recover(pb, c, 1, measured_state=x, measured_time_s=tc)
    assert rec.status is PlanStatus.ESCAPE and rec.source == "escape"
    assert rec.certificate.passed and "crossing the rope plane again" in rec.reason
    flown = Verifier(pb).fly(rec.trajectory, start=x)
    assert abs(flown.states[-1, 5]) < 1e-9  # at rest
    assert np.all(pb.body_clearance(flown.states) >= rec.required_clearance_m - 1e-9)


def test_no_recovery_and_no_escape_is_no_solution_without_a_trajectory(planned):
    """Heading into the block at full speed from 25 cm: braking takes 1 m and the turn is too wide, so every
    motion hits it. The answer is no_solution with no trajectory, and the solver's status as such."""
    pb, _, c, tc, _ = planned
    x = np.array([5.2, 3.0, 1.5, 0.0, 0.0, 1.0])  # the block's face at x = 5.5: 0.1 m clear of the body
    rec = recover(pb, c, 1, measured_state=x, measured_time_s=tc)
    assert rec.status is PlanStatus.NO_SOLUTION and rec.source == "none"
    assert rec.trajectory is None and rec.certificate is None
    assert "no verified recovery or escape" in rec.reason


def test_a_drone_knocked_back_across_the_plane_escapes_on_its_side(planned):
    """50 cm behind the plane (on the start's side), flying towards it: every plan to the goal meets the plane
    again, where another rope may hang. The answer says so, and its escape stays on the side it is on."""
    pb, _, c, tc, _ = planned
    x = np.array([4.5, 3.99, 1.38, 0.0, 0.0, 0.6])
    rec = recover(pb, c, 1, measured_state=x, measured_time_s=tc)
    assert rec.status is PlanStatus.ESCAPE and rec.source == "escape", rec.reason
    assert "behind the rope plane" in rec.reason and "crossing the rope plane again" not in rec.reason
    assert rec.certificate.passed
    flown = Verifier(pb).fly(rec.trajectory, start=x)
    plane = pb.scene.rope_plane
    goal_side = np.sign(plane.side(pb.goal.center_array))
    assert np.all(goal_side * plane.side(flown.states) < PLANE_TOL_M)  # never on the goal's side (x > 5)
    assert abs(flown.states[-1, 5]) < 1e-9


def test_the_verifier_rejects_a_knocked_back_drone_flying_on_through_the_plane(planned):
    pb, _, _, tc, _ = planned
    x = np.array([4.5, 4.5, 1.5, 0.0, 0.0, 0.5])  # behind the plane, flying at it, clear of the block
    t = np.linspace(0.0, 2.0, 21)
    states = np.tile(x, (21, 1))
    states[:, 0] = x[0] + 0.5 * t  # 50 cm past the plane at the end
    on = Trajectory(
        t, states, np.tile([-0.2, 0.0, 0.0], (21, 1)), ControlHold.LINEAR, sign=1
    )  # drift cancelled
    v = Verifier(pb)
    free = v.verify(on, start=x, t0=tc, require_goal=False)
    assert free.passed, free.reason
    cert = v.verify(on, start=x, t0=tc, require_goal=False, keep_goal_side=True)
    assert not cert.passed and "crosses the rope plane again, by 0.5" in cert.reason
