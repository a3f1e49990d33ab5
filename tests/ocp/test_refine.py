import numpy as np
import pytest

from kinopt.core.geometry.grid import lower_bound
from kinopt.core.verify import Verifier
from kinopt.ocp.options import OCPOptions, RefineOptions
from kinopt.ocp.refine import refine, refined_mesh
from kinopt.ocp.warm_start import guide_warm_start
from tests.conftest import assert_verified, cluttered_problem, open_room_problem


def test_refined_mesh_is_a_partition_denser_at_violations():
    times = np.linspace(0.0, 10.0, 41)
    tau = refined_mesh(times, (3.0,), width_s=0.6, gain=3.0)
    assert tau.shape == (40,) and tau.sum() == pytest.approx(1.0)
    knots = 10.0 * np.concatenate([[0.0], np.cumsum(tau)])
    mid = 0.5 * (knots[1:] + knots[:-1])
    near = tau[np.abs(mid - 3.0) < 0.3].max()
    far = tau[np.abs(mid - 8.0) < 1.0].min()
    assert near < 0.5 * far
    np.testing.assert_allclose(refined_mesh(times, (), 0.6, 3.0), np.full(40, 1 / 40))


def test_guide_warm_start_follows_the_bound_path_from_the_start_state():
    pb = open_room_problem(distance=6.0, radius=0.3)
    lb = lower_bound(pb)
    warm = guide_warm_start(pb, lb.path)
    np.testing.assert_array_equal(warm.states[0], pb.start_array)
    assert lb.time_s <= warm.duration <= 1.01 * lb.time_s
    assert np.max(np.abs(warm.controls) - pb.vehicle.bounds.control_max) <= 1e-12
    # Ends 2 cm inside the goal ball, on the way to its centre.
    assert np.linalg.norm(warm.states[-1, :3] - pb.goal.center_array) == pytest.approx(0.28, abs=1e-6)


def test_refinement_adds_obstacles_it_first_left_out():
    """With an active radius of zero, round 0 ignores every obstacle; verification fails and the next rounds
    bring the obstacles the trajectory runs into, until it verifies."""
    pb = cluttered_problem()
    lb = lower_bound(pb)
    warm = guide_warm_start(pb, lb.path)
    ref = refine(
        pb, warm, "guide", Verifier(pb), None, OCPOptions(), RefineOptions(active_radius_m=-1.0, max_rounds=4)
    )
    assert ref.rounds >= 2 and ref.active_obstacles >= 1
    assert ref.verified, ref.certificate.reason
    assert_verified(pb, ref.result.trajectory)


def test_guide_warm_start_from_the_goal_centre_turns_in_place():
    """A start at the goal's centre (zero path length) facing away from the goal's yaw: the warm start stays
    put and turns for as long as the rate bound needs."""
    import math
    from dataclasses import replace

    from kinopt.core.problem import GoalRegion

    pb = open_room_problem(distance=6.0, radius=0.3)
    pb = replace(pb, goal=GoalRegion(pb.start[:3], 0.3, yaw=math.pi / 2, yaw_tolerance=0.1))
    warm = guide_warm_start(pb, np.stack([pb.start_array[:3], pb.goal.center_array]))
    assert warm.duration == pytest.approx((math.pi / 2 - 0.1) / pb.vehicle.bounds.omega_max)
    np.testing.assert_allclose(warm.states[:, :3], np.tile(pb.start_array[:3], (len(warm.times), 1)))
    assert warm.states[-1, 3] == pytest.approx(math.pi / 2)
    assert np.max(np.abs(warm.controls) - pb.vehicle.bounds.control_max) <= 1e-12
