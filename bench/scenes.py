"""Benchmark scenes: plan requests (the body of ``POST /v1/plan``) built in code, deterministic.

Six lab layouts of increasing difficulty (:data:`SCENES`), and six harder ones (:data:`HARD_SCENES`: a slot 4 cm
wider than the body on each side, a slalom, a trap around the start, a curtain to dive under, two windows at
different heights, dense 3-D clutter). Each request starts at rest, level, facing +x, and aims at a goal ball
of radius 0.3 m; budgets and seeds are set by the benchmark that uses them. The default body is a sphere of
0.2 m radius.
"""

from __future__ import annotations

from typing import Any

import numpy as np

ROOM = {"min": [0.0, 0.0, 0.0], "max": [10.0, 6.0, 3.0]}


def _request(
    obstacles: list[dict[str, Any]],
    start: list[float],
    goal: list[float],
    room: dict[str, list[float]] | None = None,
) -> dict[str, Any]:
    return {
        "scene": {"room": room or ROOM, "obstacles": obstacles},
        "start": {"position": start, "yaw": 0.0, "pitch": 0.0, "speed": 0.0},
        "goal": {"position": goal, "radius": 0.3},
    }


def _pillar(x: float, y: float, r: float) -> dict[str, Any]:
    return {"type": "cylinder", "center_xy": [x, y], "radius": r, "z_min": 0.0, "z_max": 3.0}


def _box(c: list[float], s: list[float], yaw: float = 0.0) -> dict[str, Any]:
    return {"type": "box", "center": c, "size": s, "rpy": [0.0, 0.0, yaw]}


def open_room() -> dict[str, Any]:
    return _request([], [1.0, 1.0, 1.5], [9.0, 5.0, 1.5])


def pillar_forest() -> dict[str, Any]:
    rng = np.random.default_rng(2024)
    pillars = []
    for i, x in enumerate(np.linspace(2.2, 7.8, 5)):
        for y in np.linspace(1.0, 5.0, 4) + (0.5 if i % 2 else 0.0):
            if y < 5.6:
                jx, jy = rng.uniform(-0.2, 0.2, size=2)
                pillars.append(_pillar(float(x + jx), float(y + jy), 0.22))
    return _request(pillars, [0.8, 1.0, 1.5], [9.2, 5.0, 1.5])


def wall_window() -> dict[str, Any]:
    """A wall across the room at x = 5 with one 0.9 x 0.9 m window near a corner, away from the straight line."""
    wx, wy, wz, w = 5.0, 5.0, 2.2, 0.9
    t = 0.2
    y0, y1, z0, z1 = wy - w / 2, wy + w / 2, wz - w / 2, wz + w / 2
    parts = [
        _box([wx, y0 / 2, 1.5], [t, y0, 3.0]),  # left of the window, full height
        _box([wx, (y1 + 6.0) / 2, 1.5], [t, 6.0 - y1, 3.0]),  # right of the window
        _box([wx, wy, z0 / 2], [t, w, z0]),  # below
        _box([wx, wy, (z1 + 3.0) / 2], [t, w, 3.0 - z1]),  # above
    ]
    return _request(parts, [1.0, 1.0, 1.0], [9.0, 1.0, 1.0])


def zigzag_maze() -> dict[str, Any]:
    """Three walls with their gaps at alternate ends: an S-shaped corridor."""
    walls = [
        _box([2.5, 2.25, 1.5], [0.2, 4.5, 3.0]),  # gap at y in [4.5, 6]
        _box([5.0, 3.75, 1.5], [0.2, 4.5, 3.0]),  # gap at y in [0, 1.5]
        _box([7.5, 2.25, 1.5], [0.2, 4.5, 3.0]),  # gap at y in [4.5, 6]
    ]
    return _request(walls, [1.0, 1.0, 1.5], [9.0, 1.0, 1.5])


def boxes_and_rope() -> dict[str, Any]:
    """Boxes around the middle of the room where a rope plane would hang (x = 5); the plane itself is added to
    the scene format with the switched-dynamics work."""
    boxes = [
        _box([3.5, 1.5, 1.0], [1.2, 1.2, 2.0], 0.3),
        _box([5.0, 4.2, 1.5], [1.0, 1.6, 3.0]),
        _box([6.5, 2.0, 0.75], [1.0, 2.0, 1.5], -0.4),
        _box([3.8, 4.6, 2.2], [1.4, 0.8, 1.0]),
    ]
    return _request(boxes, [1.0, 3.0, 1.5], [9.0, 3.0, 1.5])


Range = tuple[float, float]


def _clutter(
    seed: int, spheres: int, boxes: int, x: Range, z: Range, radius: Range, size: Range
) -> list[dict[str, Any]]:
    """Random spheres, then boxes (of random yaw), with centres in x by y in [0.8, 5.2] by z."""
    rng = np.random.default_rng(seed)
    obs: list[dict[str, Any]] = []
    for _ in range(spheres):
        c = [float(rng.uniform(*x)), float(rng.uniform(0.8, 5.2)), float(rng.uniform(*z))]
        obs.append({"type": "sphere", "center": c, "radius": float(rng.uniform(*radius))})
    for _ in range(boxes):
        c = [float(rng.uniform(*x)), float(rng.uniform(0.8, 5.2)), float(rng.uniform(*z))]
        s = [float(v) for v in rng.uniform(*size, size=3)]
        obs.append(_box(c, s, float(rng.uniform(-0.8, 0.8))))
    return obs


def clutter_3d() -> dict[str, Any]:
    """Boxes and spheres at varied heights: the shortest paths climb and dive."""
    return _request(
        _clutter(7, 7, 5, (2.5, 7.5), (0.6, 2.4), (0.3, 0.55), (0.4, 1.0)), [0.8, 3.0, 1.5], [9.2, 3.0, 1.5]
    )


BODY_RADIUS_M = 0.2  # the request format's default body


def narrow_slot() -> dict[str, Any]:
    """A full-height wall across the room at x = 5 whose only passage is a vertical slot 4 cm wider than the
    body on each side (0.48 m), off the straight line."""
    width = 2 * (BODY_RADIUS_M + 0.04)
    yc = 3.0
    lo, hi = yc - width / 2, yc + width / 2
    walls = [
        _box([5.0, lo / 2, 1.5], [0.2, lo, 3.0]),
        _box([5.0, (hi + 6.0) / 2, 1.5], [0.2, 6.0 - hi, 3.0]),
    ]
    return _request(walls, [1.0, 1.0, 1.5], [9.0, 5.0, 1.5])


def slalom() -> dict[str, Any]:
    """Five full-height partial walls, alternately from either side of the room: a long weave."""
    walls = []
    for i, x in enumerate(np.linspace(2.0, 8.0, 5)):
        if i % 2 == 0:
            walls.append(_box([float(x), 2.1, 1.5], [0.2, 4.2, 3.0]))  # gap at y in [4.2, 6]
        else:
            walls.append(_box([float(x), 3.9, 1.5], [0.2, 4.2, 3.0]))  # gap at y in [0, 1.8]
    return _request(walls, [0.8, 1.0, 1.5], [9.2, 1.0, 1.5])


def trap() -> dict[str, Any]:
    """A U of full-height walls around the start, open away from the goal: the way out starts backwards."""
    walls = [
        _box([2.9, 3.0, 1.5], [0.2, 2.6, 3.0]),  # in front of the start
        _box([1.95, 1.8, 1.5], [2.1, 0.2, 3.0]),  # the two sides, from x = 0.9 to 3.0
        _box([1.95, 4.2, 1.5], [2.1, 0.2, 3.0]),
    ]
    return _request(walls, [2.2, 3.0, 1.5], [9.0, 3.0, 1.5])


def curtain() -> dict[str, Any]:
    """A wall across the whole room at x = 5 hanging from the ceiling to 0.9 m: dive under it."""
    return _request([_box([5.0, 3.0, 1.95], [0.2, 6.0, 2.1])], [1.0, 3.0, 2.0], [9.0, 3.0, 2.0])


def two_windows() -> dict[str, Any]:
    """Two walls with one 0.8 m window each, high on one side and low on the other."""
    parts: list[dict[str, Any]] = []
    for x, wy, wz in ((3.5, 1.2, 2.2), (6.5, 4.8, 0.8)):
        w = 0.8
        y0, y1, z0, z1 = wy - w / 2, wy + w / 2, wz - w / 2, wz + w / 2
        parts += [
            _box([x, y0 / 2, 1.5], [0.2, y0, 3.0]),
            _box([x, (y1 + 6.0) / 2, 1.5], [0.2, 6.0 - y1, 3.0]),
            _box([x, wy, z0 / 2], [0.2, w, z0]),
            _box([x, wy, (z1 + 3.0) / 2], [0.2, w, 3.0 - z1]),
        ]
    return _request(parts, [1.0, 3.0, 1.5], [9.0, 3.0, 1.5])


def dense_clutter() -> dict[str, Any]:
    """Eighteen spheres and boxes at varied heights across the middle of the room."""
    obs = _clutter(11, 10, 8, (2.2, 7.8), (0.5, 2.5), (0.25, 0.45), (0.3, 0.8))
    return _request(obs, [0.8, 3.0, 1.5], [9.2, 3.0, 1.5])


SCENES = {
    "open_room": open_room,
    "pillar_forest": pillar_forest,
    "wall_window": wall_window,
    "zigzag_maze": zigzag_maze,
    "boxes_and_rope": boxes_and_rope,
    "clutter_3d": clutter_3d,
}

HARD_SCENES = {
    "narrow_slot": narrow_slot,
    "slalom": slalom,
    "trap": trap,
    "curtain": curtain,
    "two_windows": two_windows,
    "dense_clutter": dense_clutter,
}

ALL_SCENES = {**SCENES, **HARD_SCENES}
