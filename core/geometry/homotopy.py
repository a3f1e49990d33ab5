"""homotopic: whether two paths with the same ends deform into one another without leaving the free space.

The minimum-time OCP converges to a local optimum in the homotopy class of its warm start: two warm starts in one
class usually end, as measured on the bench scenes, within a few tenths of a per cent of each other (not always:
flown forwards or backwards out of a U they ended 3.5 % apart, which the guide's flight direction now settles),
and the second costs a whole solve. This test lets the pipeline skip the OCP from a seed whose path lies in the class of a path
already refined.

The test is a discrete coupling of the two polylines (as in the discrete Frechet distance, with visibility in
place of distance): both are resampled by arc length, ``a`` to ``a_0 .. a_{M-1}`` and ``b`` to ``b_0 ..
b_{N-1}``, and they are homotopic when a chain of index pairs from (0, 0) to (M - 1, N - 1), each step advancing
i or j by one, has every segment ``a_i b_j`` free. Between two consecutive coupled segments lies a triangle whose
third side is one resampling step of a path, so the straight-line deformation across it stays within that step
of a checked segment: a homotopy in the free space, up to the sampling. Pairs farther apart than ``reach_m`` are
never coupled (their segment is not checked): paths that far apart count as different, which is the side that
costs time, never the side that skips work.

:func:`betti_numbers` answers for every pair of paths at once: the loops (b1) and cavities (b2) of the free
cells' component around a point. Where b1 = 0 the component has no loop around an obstacle (the walls of a maze
or a slalom all stand on the room's sides, a window wall has one window), and every two paths in it with the same
ends are homotopic: no second start can find another class. Homotopic is not the same as one local optimum for
the OCP in 3-D (over or under a floating ball are homotopic); b2 counts such floating obstacles.

``free`` says which points are free (for the body's centre: an occupancy grid's cells, for example). A test with
more free space than the body really has can call two classes one (a gap the body cannot pass joins them); the
pipeline uses the answer to skip a second start, never to accept a trajectory.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy import ndimage

from kinopt.core.vehicle import Array

__all__ = ["betti_numbers", "homotopic", "resample_by_arc_length"]

FreeTest = Callable[[Array], Array]


def resample_by_arc_length(path: Array, step_m: float, max_points: int) -> tuple[Array, float]:
    """``path`` (k, 3) [m] at equal arc-length spacing of at most ``step_m`` (or of length / (``max_points`` - 1)
    when that is longer): the points (n, 3) [m] and the spacing [m]. Its ends are kept."""
    path = np.asarray(path, dtype=float)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(cum[-1])
    n = int(min(max_points, max(2, math.ceil(length / step_m) + 1)))
    s = np.linspace(0.0, length, n)
    points = np.stack([np.interp(s, cum, path[:, d]) for d in range(3)], axis=1)
    return points, length / (n - 1)


def _visible(p: Array, q: Array, free: FreeTest, sample_m: float, reach_m: float) -> Array:
    """(k,) bool: whether each segment from ``p`` (3,) to ``q[k]`` (k, 3) is no longer than ``reach_m`` and free
    at points spaced at most ``sample_m`` along it (its ends included) [m]."""
    d = q - p
    length = np.linalg.norm(d, axis=1)
    near = length <= reach_m
    out = np.zeros(len(q), dtype=bool)
    if not near.any():
        return out
    n = max(2, math.ceil(float(length[near].max()) / sample_m) + 1)
    s = np.linspace(0.0, 1.0, n)[None, :, None]
    pts = p[None, None, :] + s * d[near][:, None, :]
    out[near] = np.all(free(pts.reshape(-1, 3)).reshape(-1, n), axis=1)
    return out


def homotopic(
    a: Array,
    b: Array,
    free: FreeTest,
    step_m: float,
    reach_m: float = 3.0,
    max_points: int = 400,
) -> bool:
    """Whether paths ``a`` (k, 3) and ``b`` (l, 3) [m], which share their ends (up to a free segment between
    them), are homotopic in the free space ``free`` (points (n, 3) -> (n,) bool): see the module docstring.
    ``step_m``: the resampling step and, halved, the spacing of the checked points on each segment (the free
    test's resolution is the natural choice) [m]; ``reach_m``: the longest segment coupled [m]; ``max_points``:
    most points per path (a path longer than ``max_points - 1`` steps is called different: the safe side)."""
    A, spacing_a = resample_by_arc_length(a, step_m, max_points)
    B, spacing_b = resample_by_arc_length(b, step_m, max_points)
    if max(spacing_a, spacing_b) > step_m * (1.0 + 1e-9):
        return False  # too long for max_points at this step: the triangles would not be thin (the safe side)
    M, N = len(A), len(B)
    sample_m = 0.5 * step_m
    # How far along b one point of a may couple beyond the pairs it inherits: 2 reach of b's arc length (a b
    # that coils may have more points within reach; cutting them off only errs towards "different").
    window = math.ceil(2.0 * reach_m / max(spacing_b, 1e-9)) + 1
    reached = np.zeros(N, dtype=bool)
    for i in range(M):
        if i == 0:
            entry = np.zeros(N, dtype=bool)
            entry[0] = True
        else:  # (i - 1, j) -> (i, j)
            entry = reached
        idx = np.flatnonzero(entry)
        if idx.size == 0:
            return False
        lo, hi = int(idx[0]), min(N, int(idx[-1]) + 1 + window)
        vis = _visible(A[i], B[lo:hi], free, sample_m, reach_m)
        row = np.zeros(N, dtype=bool)
        run = False
        for k, j in enumerate(range(lo, hi)):  # (i, j - 1) -> (i, j) along the row
            run = bool(vis[k]) and (bool(entry[j]) or run)
            row[j] = run
        reached = row
    return bool(reached[N - 1])


def _euler_characteristic(cells: Array) -> int:
    """Euler characteristic of the union of the closed unit cubes at the True cells of ``cells`` (nx, ny, nz):
    vertices - edges + faces - cubes of the cubical complex, each counted once where any cube has it."""
    p = np.pad(cells, 1)
    nx, ny, nz = cells.shape

    def touched(offsets: list[tuple[int, int, int]], shape: tuple[int, int, int]) -> int:
        hit = np.zeros(shape, dtype=bool)
        for a, b, c in offsets:
            hit |= p[a : a + shape[0], b : b + shape[1], c : c + shape[2]]
        return int(hit.sum())

    corner = [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    v = touched(corner, (nx + 1, ny + 1, nz + 1))
    e = (
        touched([(1, b, c) for b in (0, 1) for c in (0, 1)], (nx, ny + 1, nz + 1))
        + touched([(a, 1, c) for a in (0, 1) for c in (0, 1)], (nx + 1, ny, nz + 1))
        + touched([(a, b, 1) for a in (0, 1) for b in (0, 1)], (nx + 1, ny + 1, nz))
    )
    f = (
        touched([(a, 1, 1) for a in (0, 1)], (nx + 1, ny, nz))
        + touched([(1, b, 1) for b in (0, 1)], (nx, ny + 1, nz))
        + touched([(1, 1, c) for c in (0, 1)], (nx, ny, nz + 1))
    )
    return v - e + f - int(cells.sum())


def betti_numbers(component: Array) -> tuple[int, int]:
    """(b1, b2) of the union of the closed unit cubes at the True cells of ``component`` (nx, ny, nz), one
    component (26-connected cells, as closed cubes touch): its independent loops around obstacles and its cavities
    (obstacles floating in it, touching neither the room's sides nor an obstacle that does).

    By Alexander duality in the room, b0 - b1 + b2 = chi, with b0 = 1, b2 the components of the rest (6-connected,
    as an open set is) less the one outside the room, and chi counted on the cubical complex."""
    rest = np.pad(np.logical_not(component), 1, constant_values=True)
    _, pieces = ndimage.label(rest)  # 6-connected by default
    b2 = int(pieces) - 1
    return 1 + b2 - _euler_characteristic(component), b2
