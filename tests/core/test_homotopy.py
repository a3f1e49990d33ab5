"""core.geometry.homotopy: the discrete coupling test on scenes whose classes are known by construction."""

import numpy as np
import pytest

from kinopt.core.geometry.grid import OccupancyGrid
from kinopt.core.geometry.homotopy import homotopic, resample_by_arc_length
from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene

ROOM = Room((0, 0, 0), (10, 6, 3))
INFLATE = 0.15  # a body's inner radius, as the lower bound's grid uses


def _grid(*obstacles) -> OccupancyGrid:
    return OccupancyGrid(Scene(ROOM, tuple(obstacles)), INFLATE)


def _via(*points) -> np.ndarray:
    return np.asarray(points, dtype=float)


A, B = (1.0, 3.0, 1.5), (9.0, 3.0, 1.5)
PILLAR = Cylinder((5.0, 3.0), 0.6, 0.0, 3.0)
LEFT = _via(A, (5.0, 4.4, 1.5), B)  # 0.8 m off the pillar's surface on +y
LEFT_WIGGLE = _via(A, (3.0, 3.9, 1.5), (4.0, 5.2, 1.5), (5.2, 4.3, 1.5), (6.5, 5.0, 1.5), B)
RIGHT = _via(A, (5.0, 1.6, 1.5), B)


def _check(grid: OccupancyGrid, a: np.ndarray, b: np.ndarray, **kw) -> bool:
    return homotopic(a, b, grid.free_at, grid.resolution, **kw)


def test_resampling_keeps_the_ends_and_spaces_evenly():
    pts, spacing = resample_by_arc_length(_via((0, 0, 0), (3, 0, 0), (3, 4, 0)), 0.5, 400)
    assert spacing <= 0.5 and spacing == pytest.approx(7.0 / (len(pts) - 1))
    np.testing.assert_allclose(pts[[0, -1]], [[0, 0, 0], [3, 4, 0]])
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1), spacing)
    capped, coarse = resample_by_arc_length(_via((0, 0, 0), (3, 0, 0), (3, 4, 0)), 0.01, 50)
    assert len(capped) == 50 and coarse == pytest.approx(7.0 / 49)


def test_the_two_sides_of_a_pillar_are_two_classes():
    grid = _grid(PILLAR)
    assert not _check(grid, LEFT, RIGHT)
    assert not _check(grid, RIGHT, LEFT)


def test_a_wiggle_on_one_side_is_the_same_class():
    grid = _grid(PILLAR)
    assert _check(grid, LEFT, LEFT_WIGGLE)
    assert _check(grid, LEFT_WIGGLE, LEFT)
    assert _check(grid, LEFT, LEFT)


def test_without_the_pillar_both_sides_are_one_class():
    # The same two paths, nothing between them: the test is about the obstacle, not the paths' distance.
    assert _check(_grid(), LEFT, RIGHT)


def test_a_loop_around_the_pillar_is_another_class():
    # Passes on +y, goes once around the pillar, then on: the same ends, a winding of its own.
    loop = _via(
        A,
        (4.0, 4.3, 1.5),
        (6.2, 4.3, 1.5),
        (6.2, 1.7, 1.5),
        (3.8, 1.7, 1.5),
        (3.8, 4.3, 1.5),
        (6.0, 4.4, 1.5),
        B,
    )
    grid = _grid(PILLAR)
    assert not _check(grid, LEFT, loop)
    assert _check(_grid(), LEFT, loop)  # in free space a loop contracts


def test_over_and_under_a_floating_box_are_two_classes():
    # A box across the whole width of the room, from z = 1.0 to 2.0: over it or under it (3-D classes).
    slab = Box((5.0, 3.0, 1.5), (0.4, 6.0, 1.0))
    over = _via(A, (5.0, 3.0, 2.5), B)
    under = _via(A, (5.0, 3.0, 0.5), B)
    grid = _grid(slab)
    assert not _check(grid, over, under)
    assert _check(grid, over, _via(A, (4.0, 2.0, 2.45), (6.0, 4.0, 2.55), B))


def test_paths_beyond_reach_are_not_coupled():
    grid = _grid()
    far_a = _via(A, (5.0, 5.5, 1.5), B)
    far_b = _via(A, (5.0, 0.5, 1.5), B)
    assert _check(grid, far_a, far_b, reach_m=6.0)
    assert not _check(grid, far_a, far_b, reach_m=2.0)


def test_a_path_through_a_wall_is_not_coupled_with_one_through_its_window():
    # A wall with a window at y in [4, 5]: a path through the window against one straight through the wall
    # (which no trajectory flies, but the test must not call them one class).
    wall = (Box((5.0, 2.0, 1.5), (0.2, 4.0, 3.0)), Box((5.0, 5.5, 1.5), (0.2, 1.0, 3.0)))
    grid = _grid(*wall)
    window = _via(A, (5.0, 4.5, 1.5), B)
    assert not _check(grid, window, _via(A, B))
    assert _check(grid, window, _via(A, (4.0, 4.2, 1.5), (5.0, 4.6, 1.5), (6.0, 4.0, 1.5), B))


def test_free_at_is_false_outside_the_room_and_in_obstacles():
    grid = _grid(PILLAR)
    pts = np.array([[5.0, 3.0, 1.5], [1.0, 1.0, 1.0], [-0.5, 1.0, 1.0], [5.0, 3.0, 3.5]])
    np.testing.assert_array_equal(grid.free_at(pts), [False, True, False, False])


# --- the free space's loops and cavities ------------------------------------------------------------------------
def test_euler_characteristic_of_small_cube_sets():
    from kinopt.core.geometry.homotopy import _euler_characteristic

    one = np.zeros((3, 3, 3), dtype=bool)
    one[1, 1, 1] = True
    two = one.copy()
    two[2, 1, 1] = True
    ring = np.ones((3, 3, 1), dtype=bool)
    ring[1, 1, 0] = False
    shell = np.ones((3, 3, 3), dtype=bool)
    shell[1, 1, 1] = False
    corners = np.zeros((2, 2, 1), dtype=bool)
    corners[0, 0, 0] = corners[1, 1, 0] = True  # two cubes sharing one edge: one piece, contractible
    assert [_euler_characteristic(c) for c in (one, two, ring, shell, corners)] == [1, 1, 0, 2, 1]


@pytest.mark.parametrize(
    ("obstacles", "expected"),
    [
        ((), (0, 0)),
        ((PILLAR,), (1, 0)),  # floor to ceiling: around it on either side
        ((PILLAR, Cylinder((2.5, 1.5), 0.4, 0.0, 3.0)), (2, 0)),
        ((Cylinder((5.0, 3.0), 0.6, 0.0, 1.5),), (0, 0)),  # standing on the floor: over it is the same class
        ((Box((5.0, 3.0, 1.5), (0.6, 0.6, 0.6)),), (0, 1)),  # floating: a cavity, no loop
        (
            (Box((5.0, 2.0, 1.5), (0.2, 4.0, 3.0)), Box((5.0, 5.5, 1.5), (0.2, 1.0, 3.0))),
            (0, 0),
        ),  # one window
        (  # the same wall with two windows: through either
            (
                Box((5.0, 1.0, 1.5), (0.2, 2.0, 3.0)),
                Box((5.0, 3.5, 1.5), (0.2, 1.0, 3.0)),
                Box((5.0, 5.5, 1.5), (0.2, 1.0, 3.0)),
            ),
            (1, 0),
        ),
    ],
)
def test_betti_numbers_count_loops_and_cavities(obstacles, expected):
    grid = _grid(*obstacles)
    assert grid.betti_numbers(np.array(A)) == expected
    assert grid.betti_numbers(np.array(B)) == expected  # one component, one answer (cached per component)


def test_betti_numbers_of_a_blocked_point():
    assert _grid(PILLAR).betti_numbers(np.array([5.0, 3.0, 1.5])) == (-1, -1)


def test_betti_numbers_of_cell_sets():
    from kinopt.core.geometry.homotopy import betti_numbers

    block = np.ones((5, 5, 5), dtype=bool)
    hole = block.copy()
    hole[2, 2, 2] = False
    two = block.copy()
    two[1, 1, 2] = two[2, 2, 2] = False  # touching along an edge only: two cavities, the edge is free space
    column = block.copy()
    column[2, 2, :] = False  # through, outside to outside: a loop
    assert [betti_numbers(c) for c in (block, hole, two, column)] == [(0, 0), (0, 1), (0, 2), (1, 0)]


def test_the_two_sides_of_a_thin_fin_are_two_classes():
    # A 0.1 m fin along the flight, floor to ceiling (its blocked cells one column wide): the segments between
    # the two paths cross it, which points half a cell apart see and a coarser spacing would step over.
    grid = _grid(Box((5.0, 3.0, 1.5), (4.0, 0.1, 3.0)))
    left = _via(A, (5.0, 2.5, 1.5), B)
    right = _via(A, (5.0, 3.5, 1.5), B)
    assert not _check(grid, left, right)
    assert _check(grid, left, _via(A, (4.0, 2.45, 1.5), (6.0, 2.55, 1.5), B))


def test_a_path_too_long_for_max_points_is_called_different():
    grid = _grid()
    assert _check(grid, LEFT, RIGHT)
    assert not _check(grid, LEFT, RIGHT, max_points=20)  # 8.6 m at 0.144 m needs 61 points
