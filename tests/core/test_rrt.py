import numpy as np
import pytest

from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold
from tests.conftest import assert_verified, cluttered_problem, open_room_problem


@pytest.mark.parametrize("make", [open_room_problem, cluttered_problem])
def test_rrt_seed_passes_the_verifier(make):
    pb = make()
    res = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(3))
    assert res.trajectory.hold is ControlHold.ZERO_ORDER
    assert res.nodes >= 2 and res.iterations >= 1
    assert_verified(pb, res.trajectory)


def test_rrt_is_reproducible_from_its_seed():
    pb = cluttered_problem()
    a = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(7))
    b = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(7))
    c = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(8))
    np.testing.assert_array_equal(a.trajectory.states, b.trajectory.states)
    np.testing.assert_array_equal(a.trajectory.controls, b.trajectory.controls)
    assert a.nodes == b.nodes
    assert not np.array_equal(a.trajectory.states[-1], c.trajectory.states[-1])


def test_rrt_brakes_exactly_for_a_landing_goal():
    pb = open_room_problem(distance=5.0, radius=0.4, speed_max=0.0)
    res = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(0))
    assert res.trajectory.states[-1, 5] == 0.0
    assert_verified(pb, res.trajectory)


def test_rrt_samples_a_room_lower_than_the_pitched_body():
    """Uniform samples were drawn within the bounding radius of the walls: a 0.9 m room and a body reaching
    0.6 m from its centre raised ``high - low < 0`` (an HTTP 500). The sampler draws where the body fits at
    the pitch it samples, and the seed verifies."""
    from tests.ocp.test_bounds import _low_room

    pb = _low_room()
    res = RRTPlanner().solve(pb, Termination.after(20), np.random.default_rng(0))
    assert_verified(pb, res.trajectory)
