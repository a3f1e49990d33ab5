"""The whole pipeline among moving obstacles: waiting for a gap, time-aware versus frozen obstacles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.scene import Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.verify import Verifier
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from tests.conftest import window_wall

pytestmark = pytest.mark.slow

ROOM = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))
WALL = window_wall(1.2, 0.9, 2.1)


def _window_cart() -> PlanningProblem:
    """A cart fills the only window until t = 7 s, then leaves along +x and parks at x = 7; straight flight would
    reach the window at about 5 s."""
    cart = MovingObstacle(
        (0.0, 7.0, 9.0), ((5.0, 3.0, 1.5), (5.0, 3.0, 1.5), (7.0, 3.0, 1.5)), size=(0.6, 1.2, 1.2)
    )
    return PlanningProblem(
        Scene(ROOM, WALL, moving=(cart,)), (0.6, 3.0, 1.5, 0.0, 0.0, 0.0), GoalRegion((9.4, 3.0, 1.5), 0.3)
    )


def test_plan_waits_for_the_window_to_clear() -> None:
    problem = _window_cart()
    result = plan(problem, PlanOptions(seed=0, budget_s=20.0))
    assert result.status in (PlanStatus.OPTIMAL, PlanStatus.SEED_ONLY), result.reason
    traj = result.trajectory
    assert traj is not None and result.certificate is not None and result.certificate.passed
    flown = Verifier(problem).fly(traj)
    t_pass = float(flown.times[np.argmax(flown.states[:, 0] >= 5.0)])
    assert t_pass > 7.0  # through the window only once the cart has started to leave
    # The taut path at its own timing meets the cart in the window: the guide is timed to wait for it
    # (ocp.path_timing) and refined first; once that verifies, the first answer ends the plan (no seed search).
    assert result.ocp_stage is not None and [s.start for s in result.ocp_stage.starts] == ["guide"]
    assert result.seed is None and "moving_first_answer" in result.seed_stage.skipped
    assert traj.duration < 14.0  # it waits, but not for ever
    # Without the cart the same request is about 5 s faster: the wait is real.
    free = dataclasses.replace(problem, scene=Scene(ROOM, WALL))
    assert plan(free, PlanOptions(seed=0, budget_s=20.0)).duration_s < traj.duration - 2.0  # type: ignore[operator]


def test_without_a_timed_guide_the_seed_goes_first(monkeypatch: pytest.MonkeyPatch) -> None:
    # The same wait when no timing of the path fits the lattice's memory cap (ocp.path_timing): the seed
    # (found in space-time) is refined first, and once it verifies the guide held up in the window is not
    # tried at all (its OCP would start inside the cart).
    import kinopt.ocp.path_timing as path_timing

    monkeypatch.setattr(path_timing, "MAX_LATTICE_CELLS", 0)
    problem = _window_cart()
    result = plan(problem, PlanOptions(seed=0, budget_s=20.0))
    assert result.status in (PlanStatus.OPTIMAL, PlanStatus.SEED_ONLY), result.reason
    assert result.ocp_stage is not None and [s.start for s in result.ocp_stage.starts] == ["seed"]
    assert [s.stage for s in result.timeline].index("seed") < [s.stage for s in result.timeline].index("ocp")


def test_plan_against_moving_obstacles_differs_from_frozen() -> None:
    # The obstacle sits on the straight line at t = 0 and leaves at 1 m/s; frozen, it would force a detour.
    leaving = MovingObstacle.constant_velocity((4.0, 3.0, 1.5), (0.0, 1.0, 0.0), ROOM, radius=0.5)
    start, goal = (1.0, 3.0, 1.5, 0.0, 0.0, 0.0), GoalRegion((9.0, 3.0, 1.5), 0.3)
    moving = PlanningProblem(Scene(ROOM, moving=(leaving,)), start, goal)
    frozen = PlanningProblem(Scene(ROOM, (leaving.snapshot(0.0),)), start, goal)  # type: ignore[arg-type]
    r_moving = plan(moving, PlanOptions(seed=0, budget_s=20.0))
    r_frozen = plan(frozen, PlanOptions(seed=0, budget_s=20.0))
    assert r_moving.status is PlanStatus.OPTIMAL and r_frozen.status is PlanStatus.OPTIMAL
    # Gone before the drone gets there, the obstacle does not block the taut path at its own timing: the guide
    # is refined first, as in a static scene.
    assert r_moving.ocp_stage is not None and r_moving.ocp_stage.starts[0].start == "guide"
    # Within 2 % of the bound, the skipped seed says so (the proof), not that the first answer ends the plan.
    assert "within 2.0% of the lower bound" in r_moving.seed_stage.skipped
    assert r_moving.trajectory is not None and r_frozen.trajectory is not None
    # Moving: straight through where the obstacle was (it has gone by then): the closed form 8 - 0.3 + 1 s.
    assert abs(r_moving.duration_s - 8.7) < 0.05  # type: ignore[operator]
    assert not Verifier(frozen).verify(r_moving.trajectory).collision_free
    # Frozen: a detour, which is slower.
    assert r_frozen.duration_s > r_moving.duration_s + 0.02  # type: ignore[operator]


def _parked_cart_and_static() -> tuple[PlanningProblem, PlanningProblem]:
    """Through the window, with a cart parked in it until t = 9 s; and the same without the cart."""
    cart = MovingObstacle((0.0, 9.0), ((5.0, 3.0, 1.5), (5.0, 3.0, 1.5)), size=(0.6, 1.2, 1.2))
    moving = PlanningProblem(
        Scene(ROOM, WALL, moving=(cart,)), (0.6, 3.0, 1.5, 0, 0, 0), GoalRegion((9.4, 3.0, 1.5), 0.3)
    )
    return moving, dataclasses.replace(moving, scene=Scene(ROOM, WALL))


def test_the_start_order_follows_the_scene_unless_given() -> None:
    from kinopt.planning.options import WarmStart

    moving, static = _parked_cart_and_static()
    default = PlanOptions()
    assert default.starts_for(static) == (WarmStart.GUIDE, WarmStart.SEED)
    assert default.starts_for(static, guide_held_up=True) == (WarmStart.GUIDE, WarmStart.SEED)
    assert default.starts_for(moving) == (WarmStart.GUIDE, WarmStart.SEED)
    assert default.starts_for(moving, guide_held_up=True) == (WarmStart.SEED, WarmStart.GUIDE)
    given = PlanOptions(starts=("guide",))
    assert given.starts_for(moving, guide_held_up=True) == (WarmStart.GUIDE,)


@pytest.mark.parametrize("first_answer", [True, False])
def test_among_moving_obstacles_the_first_verified_answer_ends_the_plan_unless_asked(
    first_answer: bool,
) -> None:
    # The bench's window near a corner, 5 % above the bound (turns the bound cannot see): a static scene would
    # search for a seed for a second start. A walker along the far wall moves the scene without blocking it.
    from bench.scenes import wall_window
    from kinopt.planning.format import load_request

    static, _ = load_request(wall_window())
    walker = MovingObstacle.constant_velocity(
        (1.0, 5.6, 0.4), (0.3, 0.0, 0.0), ROOM, radius=0.2, name="walker"
    )
    problem = dataclasses.replace(static, scene=dataclasses.replace(static.scene, moving=(walker,)))
    result = plan(problem, PlanOptions(seed=0, budget_s=30.0, moving_first_answer=first_answer))
    assert result.status is PlanStatus.OPTIMAL, result.reason
    assert result.duration_s > 1.02 * result.lower_bound.time_s  # type: ignore[operator]
    starts = [s.start for s in result.ocp_stage.starts]  # type: ignore[union-attr]
    if first_answer:
        assert starts == ["guide"] and result.seed is None
        assert "moving_first_answer" in result.seed_stage.skipped
    else:
        assert starts == ["guide", "seed"] and result.seed_stage.attempts >= 1


def test_the_request_format_carries_moving_first_answer() -> None:
    from kinopt.planning.format import load_request, options_model
    from tests.conftest import lab_request_with

    _, options = load_request(lab_request_with(options__moving_first_answer=False))
    assert options.moving_first_answer is False
    assert options_model(options).moving_first_answer is False
    assert load_request(lab_request_with())[1].moving_first_answer is True


@pytest.mark.parametrize("factor", [None, 2.0])
def test_a_seed_over_twice_the_bound_gets_one_more_search_capped_by_its_nodes(factor: float | None) -> None:
    # The bench's gate, random seed 6: the first seed waits for the window in a 61 s wander (6.4 x the bound),
    # from which the OCP needs 150 iterations; a second search with as many nodes finds a 35 s one.
    from bench.moving import gate

    problem = gate(6)
    options = PlanOptions(seed=6, budget_s=60.0, refine=False, seed_retry_factor=factor)
    first = plan(problem, dataclasses.replace(options, seed_retry_factor=None))
    res = plan(problem, options)
    assert res.status is PlanStatus.SEED_ONLY and first.seed is not None and res.seed is not None
    bound = res.lower_bound.time_s
    assert first.seed.duration > 2.0 * bound and first.seed_stage.attempts == 1
    if factor is None:
        assert res.seed_stage.attempts == 1 and res.seed.duration == first.seed.duration
    else:
        assert res.seed_stage.attempts == 2 and res.seed.duration < 0.7 * first.seed.duration
        # The second search grew no more nodes than the first.
        assert res.seed_stage.nodes <= 2 * first.seed_stage.nodes
    assert res.certificate is not None and res.certificate.passed


def test_only_a_moving_scene_retries_a_long_seed() -> None:
    from kinopt.planning.stages import _worth_another_seed

    moving, static = _parked_cart_and_static()
    options = PlanOptions()
    assert _worth_another_seed(moving, options, 21.0, 10.0, 1)
    assert not _worth_another_seed(moving, options, 19.0, 10.0, 1)  # under twice the bound
    assert not _worth_another_seed(moving, options, 21.0, 10.0, 2)  # one retry only
    assert not _worth_another_seed(static, options, 21.0, 10.0, 1)  # a static detour the OCP straightens
    assert not _worth_another_seed(
        moving, dataclasses.replace(options, seed_retry_factor=None), 50.0, 10.0, 1
    )
