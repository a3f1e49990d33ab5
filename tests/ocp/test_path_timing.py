"""The fastest timing of a fixed path among moving obstacles (ocp.path_timing) and the timed guide built on it."""

from __future__ import annotations

import numpy as np
import pytest

import kinopt.ocp.path_timing as path_timing
from kinopt.core.geometry.grid import min_time_1d
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Box, Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.ocp.path_timing import PathTiming, time_path
from kinopt.ocp.warm_start import timed_guide_warm_start

ROOM = Room((0.0, 0.0, 0.0), (10.0, 6.0, 3.0))
LINE = np.array([[1.0, 3.0, 1.5], [9.0, 3.0, 1.5]])  # 8 m along +x
V_MAX, A_MAX, R = 1.0, 0.5, 0.3


def _positions(timing: PathTiming, path: np.ndarray, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    t, s, _ = timing.sample(step_s)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    return t, np.stack([np.interp(s, cum, path[:, d]) for d in range(3)], axis=-1)


def _at_steps(timing: PathTiming, path: np.ndarray) -> np.ndarray:
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    return np.stack([np.interp(timing.arc, cum, path[:, d]) for d in range(3)], axis=-1)


def test_without_obstacles_the_timing_is_the_closed_form_within_a_step() -> None:
    timing = time_path(LINE, 8.0, (), R, 0.0, None, V_MAX, A_MAX)
    assert timing is not None
    best = min_time_1d(8.0, 0.0, None, V_MAX, A_MAX)  # 1 s accelerating plus 7 s... = 9.0 s
    dt = min(path_timing.MAX_STEP_S, V_MAX / (path_timing.SPEED_LEVELS * A_MAX))
    assert best - 1e-9 <= timing.duration <= best + dt + 1e-9
    assert timing.arc[0] == 0.0 and timing.arc[-1] == pytest.approx(8.0)
    assert np.all(np.diff(timing.arc) >= 0.0) and timing.speed.max() == pytest.approx(V_MAX)
    # Speeds and accelerations within the bounds, every step.
    assert np.all(np.abs(np.diff(timing.speed)) <= A_MAX * dt + 1e-9)
    # The goal's final-speed bound: the lattice brakes to it.
    stop = time_path(LINE, 8.0, (), R, 0.0, 0.0, V_MAX, A_MAX)
    assert stop is not None and stop.speed[-1] == 0.0
    best_stop = min_time_1d(8.0, 0.0, 0.0, V_MAX, A_MAX)
    assert best_stop - 1e-9 <= stop.duration <= best_stop + dt + 1e-9


def test_it_waits_for_a_gate_and_keeps_its_clearance_between_steps() -> None:
    # A box on the line at x = 5 until t = 6 s, then gone: the drone must not be near it before.
    blocker = MovingObstacle(
        (0.0, 6.0), ((5.0, 3.0, 1.5), (5.0, 3.0, 1.5)), size=(0.4, 1.2, 1.2), after=AfterLast.LEAVE
    )
    timing = time_path(LINE, 8.0, (blocker,), R, 0.0, None, V_MAX, A_MAX)
    assert timing is not None
    t, p = _positions(timing, LINE, 0.01)
    d = blocker.signed_distance(p, t)
    assert float(d.min()) >= R  # the padding covers the motion between the lattice's steps
    # At the lattice's own steps the box is R plus the padding (half a step at v_max) away: the samples along
    # the path cover the cells between them.
    at_steps = _at_steps(timing, LINE)
    present = timing.times <= blocker.end_time
    assert float(blocker.signed_distance(at_steps[present], timing.times[present]).min()) >= R + 0.1 - 1e-9
    # At t = 6 s the drone is at least R off the box's face (x = 4.8), so at most 3.5 m along, and then at most
    # 1 m/s: no timing beats 6 + 4.5 s. The lattice asks R plus its padding (0.1 m) and half a sample spacing,
    # and arrives within a step of the best it allows: not more conservative than that.
    assert 10.5 - 1e-9 <= timing.duration <= 6.0 + (8.0 - 3.8 + R + 0.125) + 0.2 + 1e-9
    assert timing.speed[(timing.times > 1.0) & (timing.times < 6.0)].min() < 0.5 * V_MAX  # it slows for it


@pytest.mark.parametrize("t_cross", [4.5, 5.0, 5.5])
@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_crossing_traffic_is_let_through_with_the_clearance_kept(speed: float, t_cross: float) -> None:
    # A sphere crossing the line at x = 5 in y about when the drone gets there: the timing lets it pass (or
    # passes first) and never comes within R of it, sampled far finer than the lattice's 0.2 s steps.
    ball = MovingObstacle.constant_velocity(
        (5.0, 3.0 - speed * t_cross, 1.5), (0.0, speed, 0.0), ROOM, radius=0.4
    )
    timing = time_path(LINE, 8.0, (ball,), R, 0.0, None, V_MAX, A_MAX)
    assert timing is not None
    t, p = _positions(timing, LINE, 0.005)
    assert float(ball.signed_distance(p, t).min()) >= R
    # At the steps, R plus the most both close in half a step (the ball's speed counts).
    pad = 0.5 * 0.2 * (V_MAX + speed)
    assert float(ball.signed_distance(_at_steps(timing, LINE), timing.times).min()) >= R + pad - 1e-9


def test_an_obstacle_parked_on_the_path_blocks_it_unless_the_path_avoids_the_settled_scene() -> None:
    cart = MovingObstacle((0.0, 2.0), ((5.0, 0.8, 1.5), (5.0, 3.0, 1.5)), size=(0.6, 1.2, 1.2))
    assert time_path(LINE, 8.0, (cart,), R, 0.0, None, V_MAX, A_MAX) is None  # it stays there for ever
    # A path planned around the settled scene (Scene.settled) no longer asks about the cart once it has stopped.
    trusted = time_path(LINE, 8.0, (cart,), R, 0.0, None, V_MAX, A_MAX, settled_path=True)
    assert trusted is not None
    # Before it stops it is still avoided: the drone is nowhere near x = 5 before t = 2 s anyway; a cart that
    # drives along the line towards the start is.
    oncoming = MovingObstacle((0.0, 4.0), ((8.0, 3.0, 1.5), (4.0, 3.0, 1.5)), size=(0.6, 1.2, 1.2))
    timing = time_path(LINE, 8.0, (oncoming,), R, 0.0, None, V_MAX, A_MAX, settled_path=True)
    assert timing is not None
    t, p = _positions(timing, LINE, 0.01)
    moving = t <= oncoming.end_time
    assert float(oncoming.signed_distance(p[moving], t[moving]).min()) >= R


def test_the_lattice_cap_refuses_rather_than_allocates(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(path_timing, "MAX_LATTICE_CELLS", 1000)
    assert time_path(LINE, 8.0, (), R, 0.0, None, V_MAX, A_MAX) is None


def test_the_timed_guide_holds_its_heading_through_the_wait() -> None:
    # Along +y (heading pi / 2), a box in the way until t = 5 s: the guide stops, and while it waits it keeps
    # facing along the path (a heading from a zero velocity would read 0).
    path = np.array([[5.0, 0.8, 1.5], [5.0, 5.2, 1.5]])
    blocker = MovingObstacle(
        (0.0, 5.0), ((5.0, 3.0, 1.5), (5.0, 3.0, 1.5)), size=(1.2, 0.4, 1.2), after=AfterLast.LEAVE
    )
    problem = PlanningProblem(
        Scene(ROOM, moving=(blocker,)), (5.0, 0.8, 1.5, np.pi / 2, 0.0, 0.0), GoalRegion((5.0, 5.2, 1.5), 0.3)
    )
    guide = timed_guide_warm_start(problem, path, R)
    assert guide is not None
    stopped = guide.states[:, 5] == 0.0
    assert stopped[1:].any()
    assert np.allclose(guide.states[:, 3], np.pi / 2, atol=1e-9)
    assert np.all(np.abs(guide.states[:, 4]) < 1e-9)
    # It begins at the start state and ends in the goal ball.
    assert np.allclose(guide.states[0], problem.start_array)
    assert np.linalg.norm(guide.states[-1, :3] - problem.goal.center_array) <= problem.goal.radius
    # And without the blocker it is the plain fastest profile (never stops after the start).
    free = timed_guide_warm_start(PlanningProblem(Scene(ROOM), problem.start, problem.goal), path, R)
    assert free is not None and np.all(free.states[1:, 5] > 0.0)


def test_the_settled_scene_keeps_what_holds_and_drops_what_leaves() -> None:
    holds = MovingObstacle((0.0, 2.0), ((5.0, 1.0, 1.5), (5.0, 3.0, 1.5)), size=(0.6, 1.2, 1.2), name="h")
    leaves = MovingObstacle((0.0, 2.0), ((2.0, 1.0, 1.5), (2.0, 3.0, 1.5)), radius=0.3, after=AfterLast.LEAVE)
    wall = Box((8.0, 3.0, 1.5), (0.2, 1.0, 1.0), name="wall")
    settled = Scene(ROOM, (wall,), moving=(holds, leaves)).settled()
    assert settled.moving == ()
    assert len(settled.obstacles) == 2 and settled.obstacles[0] == wall
    parked = settled.obstacles[1]
    assert isinstance(parked, Box) and parked.center == (5.0, 3.0, 1.5) and parked.size == (0.6, 1.2, 1.2)


def test_a_clear_cell_is_clear_between_the_distance_samples() -> None:
    # Random boxes and spheres at random times, a bent path: every cell called clear is, at its own point.
    rng = np.random.default_rng(3)
    path = np.array([[1.0, 1.0, 1.0], [5.0, 4.0, 1.5], [9.0, 2.0, 2.0]])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    arc = np.arange(0.0, cum[-1], 0.01)
    times = np.linspace(0.0, 10.0, 21)
    obstacles = []
    for i in range(6):
        a, b = rng.uniform([1, 1, 0.5], [9, 5, 2.5], size=(2, 3))
        shape = {"radius": 0.4} if i % 2 else {"size": (0.5, 0.8, 0.6)}
        obstacles.append(MovingObstacle((0.0, 10.0), (tuple(a), tuple(b)), **shape))  # type: ignore[arg-type]
    clear = path_timing.clear_cells(path, arc, times, tuple(obstacles), 0.5)
    p = np.stack([np.interp(arc, cum, path[:, d]) for d in range(3)], axis=-1)
    pt = np.broadcast_to(p[None, :, :], (len(times), len(arc), 3))
    truth = np.min([ob.signed_distance(pt, times[:, None]) for ob in obstacles], axis=0)
    assert clear.any() and (~clear).any()
    assert np.all(truth[clear] >= 0.5)
    # And it is not much more cautious than the truth: only within a sample spacing of the clearance.
    assert np.all(clear[truth >= 0.5 + path_timing.SAMPLE_SPACING_M])


def test_a_far_horizon_is_refused_and_a_deadline_stops_the_sweep() -> None:
    from kinopt.core.termination import Termination

    # An obstacle whose last waypoint lies an hour away: the horizon would need 18 000 steps.
    slow = MovingObstacle(
        (0.0, 3600.0), ((5.0, 3.0, 1.5), (5.0, 3.1, 1.5)), radius=0.3, after=AfterLast.LEAVE
    )
    assert time_path(LINE, 8.0, (slow,), R, 0.0, None, V_MAX, A_MAX) is None
    # A stop asked before the sweep starts: no timing, even of an open path.
    stopped = Termination.after(0.0)
    assert time_path(LINE, 8.0, (), R, 0.0, None, V_MAX, A_MAX, termination=stopped) is None
    assert (
        time_path(LINE, 8.0, (), R, 0.0, None, V_MAX, A_MAX, termination=Termination.after(60.0)) is not None
    )
