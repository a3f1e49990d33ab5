import numpy as np
import pytest

from kinopt.core.geometry.grid import OccupancyGrid, lower_bound, min_time_1d, path_length
from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from tests.conftest import open_room_problem


@pytest.mark.parametrize(
    "L, v0, vf, expected",
    [
        (5.0, 0.0, None, 6.0),  # accelerate 1 s over 1 m, cruise 4 m
        (5.0, 0.0, 0.0, 7.0),  # and brake 1 s over 1 m
        (0.5, 0.0, 0.0, 2.0),  # triangular: peak 0.5 m/s
        (0.25, 0.0, None, 1.0),  # never reaches v_max: 0.25 = a t^2 / 2
        (5.0, 1.0, None, 5.0),  # already at full speed
        (0.5, 1.0, 0.0, 2.0),  # cannot brake within L: at least the braking time
    ],
)
def test_min_time_1d_closed_forms(L, v0, vf, expected):
    assert min_time_1d(L, v0, vf, 1.0, 0.5) == pytest.approx(expected)


def test_lower_bound_open_room_is_the_straight_line():
    pb = open_room_problem(distance=6.0, radius=0.3)
    lb = lower_bound(pb)
    assert lb.path_length_m == pytest.approx(5.7)
    assert lb.time_s == pytest.approx(6.7)


def test_lower_bound_detours_around_a_wall():
    # A wall across the room with a gap at y in [3.5, 5]: the path must go through the gap.
    scene = Scene(Room((0, 0, 0), (10, 5, 3)), (Box((5.0, 1.75, 1.5), (0.4, 3.5, 3.0)),))
    pb = PlanningProblem(scene, (1.0, 1.0, 1.5, 0, 0, 0), GoalRegion((9.0, 1.0, 1.5), 0.3))
    lb = lower_bound(pb)
    straight = 8.0 - 0.3
    # Geodesic for the 0.2 m body: via the gap corner at (5, 3.5 + 0.2) roughly.
    corner = np.array([5.0, 3.7])
    geodesic = 2 * np.linalg.norm(corner - np.array([1.0, 1.0])) - 0.3
    assert lb.path_length_m > straight + 1.0
    assert lb.path_length_m <= geodesic + 1e-9  # a lower bound never exceeds the true geodesic
    assert lb.path_length_m >= geodesic - 0.3  # and is tight to the grid resolution
    grid = OccupancyGrid(scene, 0.2)
    s = np.linspace(0, 1, 200)[None, :, None]
    pts = lb.path[:-1, None, :] + s * (lb.path[1:] - lb.path[:-1])[:, None, :]
    # The path keeps the conservative clearance (to the sampling of the segment checks).
    assert np.min(scene.clearance(pts)) >= grid.threshold - 0.01
    assert path_length(lb.path) == pytest.approx(lb.path_length_m + 0.3)


def test_lower_bound_with_a_goal_ball_across_a_wall_stays_below_a_feasible_flight():
    # The ball (radius 1.5) reaches over a thin wall: entering it from this side is allowed.
    scene = Scene(Room((0, 0, 0), (10, 8, 3)), (Box((5.5, 4.0, 1.5), (0.1, 8.0, 3.0)),))
    pb = PlanningProblem(scene, (1.0, 5.0, 1.5, 0, 0, 0), GoalRegion((6.0, 5.0, 1.5), 1.5))
    # Straight flight to x = 4.5 (ball edge) from rest: 3.5 m in 4.5 s.
    assert lower_bound(pb).time_s <= 4.5 + 1e-9


def test_lower_bound_lets_an_elongated_body_through_a_slot():
    from kinopt.core.vehicle import Body, Vehicle

    body = Body(offsets=((0.3, 0.0, 0.0), (-0.3, 0.0, 0.0)), radii=(0.1, 0.1))
    # A 2 m wall with a 0.35 m slot at the start's height and y: too narrow for the bounding sphere (0.4 m).
    wall = (Box((3.0, 2.0, 0.75), (0.2, 4.0, 1.5 - 0.175)), Box((3.0, 2.0, 2.4125), (0.2, 4.0, 1.175)))
    scene = Scene(Room((0, 0, 0), (6, 4, 3)), wall)
    pb = PlanningProblem(
        scene, (1.0, 2.0, 1.5, 0, 0, 0), GoalRegion((4.0, 2.0, 1.5), 0.3), Vehicle(body=body)
    )
    assert body.inner_radius == 0.0 and body.bounding_radius == pytest.approx(0.4)
    # Flying straight through the slot from rest: 2.7 m in 3.7 s.
    assert lower_bound(pb).time_s <= 3.7 + 1e-9


def test_shared_grids_are_per_static_scene():
    """One grid per room, obstacles and inflation: moving obstacles and the rope plane do not change it, an
    obstacle does, and its graph is built once."""
    from kinopt.core.geometry.moving import MovingObstacle
    from kinopt.core.geometry.scene import RopePlane

    room = Room((0, 0, 0), (6, 4, 3))
    wall = Box((3.0, 1.5, 1.5), (0.2, 3.0, 3.0))
    base = Scene(room, (wall,))
    ball = MovingObstacle.constant_velocity((1.0, 1.0, 1.0), (0.3, 0.0, 0.0), room, radius=0.3)
    busy = Scene(room, (wall,), RopePlane((2.0, 0.0), (2.0, 4.0)), (ball,))
    g = OccupancyGrid.shared(base, 0.2)
    assert OccupancyGrid.shared(busy, 0.2) is g
    assert OccupancyGrid.shared(base, 0.25) is not g
    other = OccupancyGrid.shared(Scene(room, (Box((3.0, 2.5, 1.5), (0.2, 3.0, 3.0)),)), 0.2)
    assert other is not g and not np.array_equal(other.free, g.free)
    np.testing.assert_array_equal(g.free, OccupancyGrid(base, 0.2).free)
    assert g._graph() is g._graph()


def test_a_grid_keeps_each_shortest_path_and_hands_out_copies():
    scene = Scene(Room((0, 0, 0), (10, 5, 3)), (Box((5.0, 1.75, 1.5), (0.4, 3.5, 3.0)),))
    grid = OccupancyGrid(scene, 0.2)
    a, b = np.array([1.0, 1.0, 1.5]), np.array([9.0, 1.0, 1.5])
    first = grid.shortest_path(a, b)
    assert first is not None and len(first) > 2  # around the wall
    first[:] = 0.0  # a caller's changes do not reach the kept path
    again = grid.shortest_path(a, b)
    assert again is not None and np.all(np.isfinite(again)) and not np.allclose(again, 0.0)
    np.testing.assert_array_equal(again, grid.shortest_path(a.copy(), b.copy()))
    # Another start is its own search, not the kept one.
    other = grid.shortest_path(np.array([1.0, 4.0, 1.5]), b)
    assert other is not None and not np.array_equal(other[0], again[0])
    # A pair the grid disconnects stays disconnected when asked again.
    sealed = Scene(Room((0, 0, 0), (10, 5, 3)), (Box((5.0, 2.5, 1.5), (0.4, 5.0, 3.0)),))
    cut = OccupancyGrid(sealed, 0.2)
    assert cut.shortest_path(a, b) is None and cut.shortest_path(a, b) is None


def _every_sample_free(g: OccupancyGrid, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The free test by its definition: every sample a quarter cell apart keeps the threshold."""
    n = max(2, int(np.ceil(np.linalg.norm(b - a, axis=1).max() / (0.25 * g.resolution))) + 1)
    s = np.linspace(0.0, 1.0, n)[None, :, None]
    pts = a[:, None, :] + s * (b - a)[:, None, :]
    return np.all(g._clearance(pts, g.threshold) >= g.threshold, axis=1)


@pytest.mark.parametrize("direct", [0, 4096])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_free_segment_test_answers_as_evaluating_every_sample(seed, direct, monkeypatch):
    """segment_free evaluates every 8th sample first and proves the rest by the clearance's Lipschitz bound
    where it can (small tests, up to ``_DIRECT_POINTS`` samples, evaluate them all): the answers are those of
    evaluating every sample, for long and short segments, across walls, between near and far obstacles, and for
    segments that graze an obstacle at the threshold."""
    from kinopt.core.geometry import grid as grid_module
    from kinopt.core.geometry.scene import Cylinder, Sphere

    monkeypatch.setattr(grid_module, "_DIRECT_POINTS", direct)
    rng = np.random.default_rng(seed)
    scene = Scene(
        Room((0, 0, 0), (12, 6, 3)),
        (
            Box((4.0, 2.0, 1.5), (0.2, 4.0, 3.0)),
            Box((8.0, 4.0, 1.5), (0.2, 4.0, 3.0)),
            Cylinder((6.0, 1.0), 0.3, 0.0, 3.0),
            Sphere((10.0, 3.0, 1.5), 0.5),
        ),
    )
    g = OccupancyGrid(scene, 0.2)
    a = rng.uniform((0, 0, 0), (12, 6, 3), size=(300, 3))
    b = a + rng.normal(size=(300, 3)) * rng.choice([0.2, 1.0, 5.0], size=(300, 1))
    # Segments that graze the sphere's inflated surface, from just inside to just outside it, from starts
    # that put the samples at every phase: where the coarse samples all pass and a fine one fails, only the
    # fine test can answer.
    r = 0.5 + g.threshold
    off = rng.uniform(-0.02, 0.002, size=200)
    x0 = 8.6 + rng.uniform(0.0, 0.3, size=200)
    a = np.vstack([a, np.column_stack([x0, 3.0 + r + off, np.full(200, 1.5)])])
    b = np.vstack([b, np.column_stack([x0 + 2.8, 3.0 + r + off, np.full(200, 1.5)])])
    fast = g.segment_free(a, b)
    brute = _every_sample_free(g, a, b)
    assert np.array_equal(fast, brute)
    assert fast.any() and not fast.all()
    assert fast[-200:].any() and not fast[-200:].all()


def test_the_free_segment_tests_lipschitz_proof_is_exact_at_slope_one(monkeypatch):
    """A clearance with slope exactly 1 and a dip just below the threshold between two coarse samples (a V,
    as far from the coarse samples as a distance allows): the proof must not cover the dip. Any looser proof
    (a larger margin than the clearance's excess) calls the segment free."""
    from kinopt.core.geometry import grid as grid_module

    monkeypatch.setattr(grid_module, "_DIRECT_POINTS", 0)  # the proof, not the direct test
    g = OccupancyGrid(Scene(Room((0, 0, 0), (10, 4, 3)), ()), 0.2)
    thr = g.threshold
    rng = np.random.default_rng(5)
    for _ in range(50):
        x0, delta = rng.uniform(1.0, 9.0), rng.uniform(1e-4, 0.01)

        def v_shape(pts: np.ndarray, cap: float, x0: float = x0, delta: float = delta) -> np.ndarray:
            return thr + np.abs(pts[..., 0] - x0) - delta

        g._clearance = v_shape  # type: ignore[method-assign]
        a, b = np.array([[0.5, 2.0, 1.5]]), np.array([[9.5, 2.0, 1.5]])
        assert np.array_equal(g.segment_free(a, b), _every_sample_free(g, a, b))
        # Lifted clear of the threshold, the same segment is free without a fine sample: the V's excess
        # proves it all.
        g._clearance = lambda pts, cap, f=v_shape: f(pts, cap) + 0.02  # type: ignore[method-assign]
        assert g.segment_free(a, b)[0]


# --- other classes of paths (OccupancyGrid.other_class_paths) ---------------------------------------------------
TRAP_ROOM = Room((0, 0, 0), (10, 6, 3))
# A U of full-height walls around the start, open away from the goal (the bench's trap): one loop, around the U.
TRAP = (
    Box((2.9, 3.0, 1.5), (0.2, 2.6, 3.0)),
    Box((1.95, 1.8, 1.5), (2.1, 0.2, 3.0)),
    Box((1.95, 4.2, 1.5), (2.1, 0.2, 3.0)),
)
TRAP_START, TRAP_GOAL = np.array([2.2, 3.0, 1.5]), np.array([9.0, 3.0, 1.5])


def _side_at(path: np.ndarray, x: float) -> float:
    """The path's y where it last crosses x [m]."""
    i = int(np.flatnonzero(np.diff(np.sign(path[:, 0] - x)) != 0)[-1])
    a, b = path[i], path[i + 1]
    return float(a[1] + (x - a[0]) / (b[0] - a[0]) * (b[1] - a[1]))


def _free_path(grid: OccupancyGrid, path: np.ndarray, start: np.ndarray, goal: np.ndarray) -> None:
    """From start to goal, its vertices in free cells, each segment free for the conservative test or one step
    of the grid (to a neighbouring cell: past a blocked corner, a grid path's step need not be)."""
    np.testing.assert_allclose(path[[0, -1]], [start, goal])
    assert grid.free_at(path[1:-1]).all()
    step = np.linalg.norm(np.diff(path, axis=0), axis=1) <= np.sqrt(3.0) * grid.resolution * (1 + 1e-9)
    assert (grid.segment_free(path[:-1], path[1:]) | step).all()


def test_the_other_class_out_of_a_trap_goes_round_the_other_side():
    """Out of the U the shortest path passes one side wall and the other class the other: the only other
    locally shortest way (one loop), free for the body, and asked twice the same copy."""
    grid = OccupancyGrid(Scene(TRAP_ROOM, TRAP), 0.2)
    assert grid.betti_numbers(TRAP_START) == (1, 0)
    shortest = grid.shortest_path(TRAP_START, TRAP_GOAL)
    assert shortest is not None
    paths = [o.path for o in grid.other_class_paths(TRAP_START, TRAP_GOAL, 3)]
    assert len(paths) == 1  # the U has two sides; a path winding round it again is not locally shortest
    (other,) = paths
    _free_path(grid, other, TRAP_START, TRAP_GOAL)
    # Past the U (x = 2) on the other side of the centre line y = 3 than the shortest path.
    assert (_side_at(shortest, 2.0) - 3.0) * (_side_at(other, 2.0) - 3.0) < 0
    assert abs(_side_at(other, 2.0) - 3.0) > 1.2  # outside the U's side walls (at 1.8 and 4.2)
    assert path_length(other) == pytest.approx(path_length(shortest), rel=0.05)  # the U is symmetric
    kept = other.copy()
    other[:] = 0.0  # the grid keeps its own copy
    np.testing.assert_array_equal(grid.other_class_paths(TRAP_START, TRAP_GOAL, 3)[0].path, kept)


def test_past_two_pillars_the_other_class_goes_round_one_of_them():
    """Two floor-to-ceiling pillars across the way, the straight line between them: a cut across that gap
    leaves the ways round the outside of either pillar (one of the two, by symmetry), and every other cut
    across the straight line fills the room's cross-section. Asked for more, there is no other class that
    differs from the shortest path at one passage."""
    pillars = (Cylinder((5.0, 1.9), 0.5, 0.0, 3.0), Cylinder((5.0, 4.1), 0.5, 0.0, 3.0))
    grid = OccupancyGrid(Scene(TRAP_ROOM, pillars), 0.2)
    a, b = np.array([1.0, 3.0, 1.5]), np.array([9.0, 3.0, 1.5])
    shortest = grid.shortest_path(a, b)
    assert shortest is not None and len(shortest) == 2  # straight through the gap
    paths = [o.path for o in grid.other_class_paths(a, b, 3)]
    assert len(paths) == 1
    (other,) = paths
    _free_path(grid, other, a, b)
    assert abs(_side_at(other, 5.0) - 3.0) > 1.6  # outside a pillar (their far sides at 1.4 and 4.6, grown)
    assert path_length(other) < 1.2 * path_length(shortest)  # round the pillar, not the room


@pytest.mark.parametrize(
    "walls",
    [
        # Three walls with their gaps at alternate ends: one corridor, whose grid path steps diagonally past
        # the walls' corners (the nearest cell of a point on such a step can be blocked).
        (
            Box((2.5, 2.25, 1.5), (0.2, 4.5, 3.0)),
            Box((5.0, 3.75, 1.5), (0.2, 4.5, 3.0)),
            Box((7.5, 2.25, 1.5), (0.2, 4.5, 3.0)),
        ),
        # A wall with one window.
        (
            Box((5.0, 1.0, 1.5), (0.2, 2.0, 3.0)),
            Box((5.0, 4.5, 1.5), (0.2, 3.0, 3.0)),
            Box((5.0, 2.5, 0.5), (0.2, 1.0, 1.0)),
            Box((5.0, 2.5, 2.5), (0.2, 1.0, 1.0)),
        ),
    ],
)
def test_a_free_space_of_one_class_has_no_other(walls):
    grid = OccupancyGrid(Scene(TRAP_ROOM, walls), 0.2)
    a, b = np.array([1.0, 1.0, 1.5]), np.array([9.0, 1.0, 1.5])
    assert grid.betti_numbers(a) == (0, 0) and grid.shortest_path(a, b) is not None
    assert grid.other_class_paths(a, b, 2) == ()


def test_no_other_class_where_the_grid_disconnects_the_ends():
    sealed = Scene(TRAP_ROOM, (Box((5.0, 3.0, 1.5), (0.4, 6.0, 3.0)),))
    grid = OccupancyGrid(sealed, 0.2)
    assert grid.other_class_paths(np.array([1.0, 3.0, 1.5]), np.array([9.0, 3.0, 1.5]), 2) == ()


@pytest.mark.parametrize("normal", [(1, 0, 0), (1, 1, 0), (1, 1, 1), (0.3, -0.8, 0.5), (0.9, 0.1, -0.2)])
def test_a_cut_across_the_room_leaves_no_grid_path_through_it(normal):
    """A cut is as thick as a digital plane that separates 26-connected paths (|n_x| + |n_y| + |n_z| cells
    along its normal): across an empty room, no grid path gets from one side to the other."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    grid = OccupancyGrid(Scene(TRAP_ROOM, ()), 0.2)
    centre, n = np.array([5.0, 3.0, 1.5]), np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    cut = grid._cut(centre, n)
    assert cut is not None
    g, ids = grid._graph()
    keep = ~cut[g.row] & ~cut[g.col]
    sub = coo_matrix((g.data[keep], (g.row[keep], g.col[keep])), shape=g.shape)
    side = (grid.centers.reshape(-1, 3) - centre) @ n
    a = int(np.flatnonzero(grid.free.reshape(-1) & ~cut & (side < 0))[0])
    dist = dijkstra(sub, directed=False, indices=a)
    behind = grid.free.reshape(-1) & ~cut & (side > 0)
    assert behind.any() and not np.isfinite(dist[behind]).any()
    assert np.isfinite(dist[grid.free.reshape(-1) & ~cut & (side < 0)]).all()  # and it cuts nothing else


def test_a_cut_the_shortest_path_crosses_twice_or_misses_proves_nothing(monkeypatch):
    """A path that crosses a cut twice (there and back) can be homotopic to one that avoids it, and one that
    misses it says nothing: such cuts are skipped, here every cut, so no other class is claimed."""
    grid = OccupancyGrid(Scene(TRAP_ROOM, TRAP), 0.2)
    real = grid._cut
    shortest = grid.shortest_path(TRAP_START, TRAP_GOAL)
    assert shortest is not None
    far = shortest[len(shortest) // 2]  # a second crossing, somewhere else along the path

    def doubled(point, direction):
        a, b = real(point, direction), real(far, direction)
        if a is None or b is None or np.linalg.norm(point - far) < 1.0:
            return None  # only cuts well apart along the path: two separate crossings
        return a | b

    monkeypatch.setattr(grid, "_cut", doubled)
    assert grid.other_class_paths(TRAP_START, TRAP_GOAL, 1) == ()
    monkeypatch.setattr(grid, "_cut", lambda point, direction: np.zeros(grid.free.size, dtype=bool))
    assert grid.other_class_paths(TRAP_START, TRAP_GOAL, 2) == ()  # missed: nothing blocked, nothing claimed


def test_in_a_corridor_the_other_side_of_a_pillar_is_found():
    """A corridor with one floor-to-ceiling pillar in the middle (one loop): the other class passes the pillar's
    other side, and the shortest grid path crosses its cut once while the other class's path does not."""
    room = Room((0, 0, 0), (20, 3, 3))
    grid = OccupancyGrid(Scene(room, (Cylinder((10.0, 1.5), 0.4, 0.0, 3.0),)), 0.2)
    a, b = np.array([1.0, 1.5, 1.5]), np.array([19.0, 1.5, 1.5])
    shortest = grid.shortest_path(a, b)
    assert shortest is not None and grid.betti_numbers(a) == (1, 0)
    (other,) = grid.other_class_paths(a, b, 2)
    _free_path(grid, other.path, a, b)
    assert (_side_at(shortest, 10.0) - 1.5) * (_side_at(other.path, 10.0) - 1.5) < 0
    assert grid.crossings(other.cut, shortest) % 2 == 1 and grid.crossings(other.cut, other.path) == 0
    assert path_length(other.path) <= other.grid_length_m <= 1.1281 * path_length(other.path) * 1.05


def test_crossings_count_passes_through_the_cut_only():
    """A path there and back through a cut crosses it twice; one that passes beside its slab's plane (not
    through its cells, round the pillar's other side) crosses it no times."""
    room = Room((0, 0, 0), (20, 3, 3))
    grid = OccupancyGrid(Scene(room, (Cylinder((10.0, 1.5), 0.4, 0.0, 3.0),)), 0.2)
    a, b = np.array([1.0, 1.5, 1.5]), np.array([19.0, 1.5, 1.5])
    (other,) = grid.other_class_paths(a, b, 1)
    side = 1.0 if other.cut.point[1] > 1.5 else -1.0  # the cut is on the shortest path's side
    through = np.array([[9.0, 1.5 + side * 1.0, 1.5], [11.0, 1.5 + side * 1.0, 1.5]])
    assert grid.crossings(other.cut, through) == 1
    assert grid.crossings(other.cut, np.vstack([through, through[::-1][1:]])) == 2
    beside = np.array([[9.0, 1.5 - side * 1.0, 1.5], [11.0, 1.5 - side * 1.0, 1.5]])
    assert grid.crossings(other.cut, beside) == 0


def test_a_stopped_search_answers_nothing_and_is_not_kept():
    from kinopt.core.termination import Termination

    grid = OccupancyGrid(Scene(TRAP_ROOM, TRAP), 0.2)
    assert grid.other_class_paths(TRAP_START, TRAP_GOAL, 1, Termination.after(0.0)) == ()
    assert len(grid.other_class_paths(TRAP_START, TRAP_GOAL, 1)) == 1  # asked again with time: searched
