import numpy as np
import pytest

from kinopt.core.geometry.collision import CollisionWorld
from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene
from kinopt.core.integrate import rollout_constant
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.verify import Verifier, gap_allowance_m
from tests.conftest import open_room_problem


def _straight(pb: PlanningProblem, accel_s: float, cruise_s: float, u_scale: float = 1.0) -> Trajectory:
    """Accelerate at 0.5 m/s^2 for accel_s, then cruise: an analytic, feasible trajectory."""
    veh = pb.vehicle
    x0 = pb.start_array
    u1 = np.array([0.0, 0.0, 0.5 * u_scale])
    x1 = rollout_constant(veh, x0, u1, accel_s / 100, 100)[-1]
    x2 = rollout_constant(veh, x1, np.zeros(3), cruise_s / 100, 100)[-1]
    return Trajectory(
        np.array([0.0, accel_s, accel_s + cruise_s]),
        np.stack([x0, x1, x2]),
        np.stack([u1, np.zeros(3), np.zeros(3)]),
        ControlHold.ZERO_ORDER,
    )


def test_accepts_the_time_optimal_straight_line():
    pb = open_room_problem(distance=6.0, radius=0.3)
    cert = Verifier(pb).verify(_straight(pb, 2.0, 4.75))  # reaches x = 1 + 1 + 4.75 = 6.75 >= 6.7
    assert cert.passed, cert.reason
    assert cert.samples == 676 and cert.step_s == 0.01
    assert cert.min_clearance_m == pytest.approx(1.0 - 0.2, abs=1e-6)  # the wall behind the start at x = 0


def test_rejects_goal_miss_bound_violation_and_collision():
    pb = open_room_problem(distance=6.0, radius=0.3)
    short = Verifier(pb).verify(_straight(pb, 2.0, 4.0))
    assert not short.passed and short.goal_error_m == pytest.approx(0.7, abs=1e-6)  # ends at x = 6, edge 6.7
    too_hard = Verifier(pb).verify(_straight(pb, 1.0, 6.0, u_scale=2.0))
    assert not too_hard.passed and too_hard.max_bound_violation == pytest.approx(0.5)
    pillar = Scene(pb.scene.room, (Cylinder((4.0, 2.0), 0.3, 0.0, 3.0),))
    blocked = PlanningProblem(pillar, pb.start, pb.goal)
    hit = Verifier(blocked).verify(_straight(pb, 2.0, 4.75))
    assert not hit.collision_free and not hit.passed
    assert hit.min_clearance_m == pytest.approx(-0.5, abs=1e-3)  # centre passes through the pillar axis
    assert "collision" in hit.reason


def test_rejects_states_that_do_not_follow_from_the_controls():
    pb = open_room_problem(distance=6.0, radius=0.3)
    good = _straight(pb, 2.0, 4.75)
    states = good.states.copy()
    states[1, 1] += 0.5  # claims a sidestep the controls never command
    forged = Trajectory(good.times, states, good.controls, good.hold)
    cert = Verifier(pb).verify(forged)
    assert not cert.passed and cert.max_state_deviation_m == pytest.approx(0.5)


def test_speed_bound_is_checked_on_the_fine_samples():
    pb = PlanningProblem(
        Scene(Room((0, 0, 0), (20, 4, 3))), (1.0, 2.0, 1.5, 0, 0, 0), GoalRegion((15.0, 2.0, 1.5), 0.5)
    )
    traj = _straight(pb, 3.0, 8.0)  # accelerating 3 s reaches 1.5 m/s > 1
    cert = Verifier(pb).verify(traj)
    assert cert.max_bound_violation == pytest.approx(0.5, abs=1e-9)
    assert not cert.passed


def test_forged_yaw_and_speed_are_caught():
    pb = open_room_problem(distance=6.0, radius=0.3)
    good = _straight(pb, 2.0, 4.75)
    states = good.states.copy()
    states[1:, 3] += 1.0
    forged = Trajectory(good.times, states, good.controls, good.hold)
    cert = Verifier(pb).verify(forged)
    assert not cert.passed and "yaw/pitch/speed" in cert.reason
    states = good.states.copy()
    states[1:, 5] = 3.0  # claims a speed far above the bound
    cert = Verifier(pb).verify(Trajectory(good.times, states, good.controls, good.hold))
    assert not cert.passed and cert.max_bound_violation == pytest.approx(2.0)


@pytest.mark.parametrize("depth", [1e-4, 1e-3, 0.01])
def test_small_penetration_of_a_sphere_is_a_collision(depth):
    from kinopt.core.geometry.scene import Sphere

    centre = np.array([5.0, 2.0, 1.5])
    scene = Scene(Room((0, 0, 0), (12, 4, 3)), (Sphere((5.0 + 0.7 - depth, 2.0, 1.5), 0.5),))
    pb = PlanningProblem(scene, (*centre, 0, 0, 0), GoalRegion(tuple(centre), 0.3))
    hover = Trajectory(
        np.array([0.0, 1.0]), np.array([[*centre, 0, 0, 0]] * 2), np.zeros((2, 3)), ControlHold.ZERO_ORDER
    )
    cert = Verifier(pb).verify(hover)
    assert not cert.collision_free and not cert.passed
    assert cert.min_clearance_m == pytest.approx(-depth, abs=1e-9)


def _beside_pillar(gap_m: float) -> PlanningProblem:
    """The straight-line problem with a pillar whose surface passes ``gap_m`` beside the body at x = 4."""
    pb = open_room_problem(distance=6.0, radius=0.3)
    pillar = Cylinder((4.0, 2.0 + 0.2 + 0.3 + gap_m), 0.3, 0.0, 3.0)
    return PlanningProblem(Scene(pb.scene.room, (pillar,)), pb.start, pb.goal)


def test_a_trajectory_closer_than_the_required_clearance_fails_though_it_touches_nothing():
    pb = _beside_pillar(0.005)
    traj = _straight(pb, 2.0, 4.75)
    free = Verifier(pb).verify(traj)
    assert free.passed and free.collision_free and free.required_clearance_m == 0.0
    assert free.min_clearance_m == pytest.approx(0.005, abs=1e-6)
    close = Verifier(pb, required_clearance_m=0.01).verify(traj)
    assert close.collision_free and not close.passed
    assert close.required_clearance_m == 0.01
    assert "below the required 0.0100 m" in close.reason
    # The samples below the margin are the violation times the refinement concentrates its mesh on.
    assert close.violation_times_s and all(2.0 < t < 5.0 for t in close.violation_times_s)
    assert Verifier(pb, required_clearance_m=0.004).verify(traj).passed
    with pytest.raises(ValueError):
        Verifier(pb, required_clearance_m=-0.01)


def test_the_hover_check_keeps_the_required_clearance():
    pb = _beside_pillar(0.005)
    at_pillar = np.array([4.0, 2.0, 1.5, 0.0, 0.0, 0.0])
    assert Verifier(pb).hover_clear(at_pillar, 0.0, 1.0)
    assert not Verifier(pb, required_clearance_m=0.01).hover_clear(at_pillar, 0.0, 1.0)


@pytest.mark.parametrize("margin", [0.0, 0.01, 0.05])
def test_the_gap_allowance_bounds_what_the_body_loses_between_checked_samples(margin):
    """Constant-control pieces at full speed flown past a box's vertical edge (the worst case, a sharp corner),
    checked every 0.1 s like the seed planners: wherever those samples all keep margin + allowance, every
    10 ms sample keeps the margin; and the allowance is not idle (the fine samples dip by most of it)."""
    pb = open_room_problem(distance=6.0, radius=0.3)
    scene = Scene(pb.scene.room, (Box((4.0, 2.0, 1.5), (0.6, 0.6, 0.6)),))  # an edge at (4.3, 2.3)
    veh = pb.vehicle
    rng = np.random.default_rng(5)
    need = margin + gap_allowance_m(veh, 0.1, margin)
    k = 300
    x0 = np.zeros((k, 6))
    x0[:, 0] = 3.0 + rng.uniform(0.0, 0.1, k)
    x0[:, 1] = 2.3 + 0.2 + margin + rng.uniform(0.0, 0.03, k)
    x0[:, 2], x0[:, 3], x0[:, 5] = 1.5, rng.uniform(-0.3, 0.3, k), 1.0
    u = np.zeros((k, 3))
    u[:, 0] = rng.uniform(-1.0, 1.0, k) * veh.bounds.omega_max
    u[:, 2] = rng.uniform(-0.5, 0.5, k)
    states = rollout_constant(veh, x0, u, 0.01, 200)  # (201, k, 6): 2 s at 10 ms
    clear = scene.clearance(states[..., :3]) - veh.body.radii[0]
    kept = np.min(clear[::10], axis=0) >= need  # every 0.1 s sample keeps margin + allowance
    assert np.all(np.min(clear[:, kept], axis=0) >= margin)
    dips = np.min(clear[::10, kept], axis=0) - np.min(clear[:, kept], axis=0)
    assert kept.sum() > 50 and np.max(dips) > 0.5 * (need - margin)


class _UpAfter:
    """A cancel flag that comes up after ``n`` looks (a stop after a fixed amount of work, not of time)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def is_set(self) -> bool:
        self.n -= 1
        return self.n < 0


def test_a_verification_stops_at_its_termination_and_estimates_its_cost():
    from kinopt.core.errors import ErrorCode, PlanningStopped
    from kinopt.core.termination import Termination

    pb = open_room_problem(distance=6.0, radius=0.3)
    traj = _straight(pb, 2.0, 4.75)  # 676 fine samples: the termination is looked at a few times
    verifier = Verifier(pb)
    with pytest.raises(PlanningStopped) as err:
        verifier.check(traj, termination=Termination(cancel=_UpAfter(1)))
    assert err.value.code is ErrorCode.CANCELLED and "verification cancelled" in err.value.message
    assert verifier.verify(traj, termination=Termination(cancel=_UpAfter(100))).passed
    # The cost estimate is proportional to the samples (duration / step) at this verifier's own rate.
    assert verifier.samples(6.75) == 677
    assert verifier.cost_s(20.0) == pytest.approx(verifier.cost_s(10.0) * 2002 / 1002)
    assert verifier.cost_s(10.0) > 0.0


@pytest.mark.parametrize("gap_m", [0.005, -0.05, 0.4])
def test_fcl_alone_decides_where_the_analytic_distance_sees_nothing(gap_m):
    # The verifier's FCL world holds a pillar the analytic scene does not: FCL's answer must still fail the
    # samples it proves too close, including those after a long run that its earlier answers certified.
    pb = open_room_problem(distance=6.0, radius=0.3)
    traj = _straight(pb, 2.0, 4.75)
    hidden = _beside_pillar(gap_m).scene
    cert = Verifier(pb, required_clearance_m=0.01, world=CollisionWorld(hidden)).verify(traj)
    if gap_m >= 0.01 + 0.1:
        assert cert.passed, cert.reason
        # Far from the required clearance: FCL's answers where it measured (some near the pillar's 0.4 m).
        assert gap_m - 1e-6 <= cert.min_clearance_m <= gap_m + 0.05
    else:
        assert not cert.passed
        assert cert.min_clearance_m == pytest.approx(gap_m if gap_m > 0 else 0.0, abs=1e-4)
        assert cert.collision_free is (gap_m > 0)
