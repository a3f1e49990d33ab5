"""Shared fixtures and problem factories; the ``live`` marker set from the fixtures a test uses."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kinopt.core.certificate import Certificate
from kinopt.core.geometry.scene import Box, Cylinder, Room, Scene, Sphere
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import Verifier

ROOT = Path(__file__).resolve().parent.parent
LAB_JSON = ROOT / "examples" / "lab.json"


def lab_request() -> dict:
    return json.loads(LAB_JSON.read_text())


def lab_request_with(**changes: Any) -> dict[str, Any]:
    """The lab request with dotted-path changes, ``__`` between keys (``vehicle__bounds__speed_max=1e-9``)."""
    body = copy.deepcopy(lab_request())
    for path, value in changes.items():
        node = body
        keys = path.split("__")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return body


def walker_request() -> dict:
    """Open 10 x 6 x 3 room, start (1, 3, 1.5) at rest, goal ball at (9, 3, 1.5); one sphere walking along the
    far wall at 0.5 m/s ("walker"), harmless to the straight line until it deviates."""
    return {
        "scene": {
            "room": {"min": [0, 0, 0], "max": [10, 6, 3]},
            "moving_obstacles": [
                {
                    "type": "sphere",
                    "name": "walker",
                    "radius": 0.3,
                    "motion": {"position": [2.0, 5.5, 1.5], "velocity": [0.5, 0.0, 0.0]},
                }
            ],
        },
        "start": {"position": [1.0, 3.0, 1.5]},
        "goal": {"position": [9.0, 3.0, 1.5], "radius": 0.3},
        "options": {"seed": 0, "budget_s": 30.0},
    }


def window_wall(width: float, z_lo: float = 1.0, z_hi: float = 2.0) -> tuple[Box, ...]:
    """A wall across the 10 x 6 x 3 room at x = 5 (0.2 m thick) with one window centred at y = 3, ``width``
    wide, from z_lo to z_hi."""
    y_lo, y_hi = 3.0 - width / 2, 3.0 + width / 2
    return (
        Box((5.0, y_lo / 2, 1.5), (0.2, y_lo, 3.0)),
        Box((5.0, (y_hi + 6.0) / 2, 1.5), (0.2, 6.0 - y_hi, 3.0)),
        Box((5.0, 3.0, z_lo / 2), (0.2, width, z_lo)),
        Box((5.0, 3.0, (z_hi + 3.0) / 2), (0.2, width, 3.0 - z_hi)),
    )


def open_room_problem(
    distance: float = 6.0, radius: float = 0.3, speed_max: float | None = None
) -> PlanningProblem:
    """Empty 12 x 4 x 3 room; start at rest at (1, 2, 1.5) facing +x; goal ball ``distance`` ahead."""
    scene = Scene(Room((0.0, 0.0, 0.0), (12.0, 4.0, 3.0)))
    return PlanningProblem(
        scene=scene,
        start=(1.0, 2.0, 1.5, 0.0, 0.0, 0.0),
        goal=GoalRegion((1.0 + distance, 2.0, 1.5), radius, speed_max),
    )


def cluttered_problem() -> PlanningProblem:
    """A 8 x 5 x 3 room with one of each obstacle type between start and goal."""
    scene = Scene(
        Room((0.0, 0.0, 0.0), (8.0, 5.0, 3.0)),
        (
            Cylinder((3.0, 2.5), 0.4, 0.0, 3.0),
            Box((5.0, 1.5, 1.5), (0.6, 1.6, 3.0), (0.0, 0.0, 0.4)),
            Sphere((5.5, 3.6, 1.5), 0.5),
        ),
    )
    return PlanningProblem(
        scene=scene, start=(0.7, 2.5, 1.5, 0.0, 0.0, 0.0), goal=GoalRegion((7.2, 2.5, 1.5), 0.3)
    )


def sealed_goal_problem() -> PlanningProblem:
    """The goal inside a closed box shell: unreachable, so only a deadline ends a search."""
    shell = [
        ((8, 2, 0.5), (2.0, 2.0, 0.2)),
        ((8, 2, 2.5), (2.0, 2.0, 0.2)),
        ((7.1, 2, 1.5), (0.2, 2.0, 2.2)),
        ((8.9, 2, 1.5), (0.2, 2.0, 2.2)),
        ((8, 1.1, 1.5), (2.0, 0.2, 2.2)),
        ((8, 2.9, 1.5), (2.0, 0.2, 2.2)),
    ]
    walls = tuple(Box(c, s) for c, s in shell)
    return PlanningProblem(
        Scene(Room((0, 0, 0), (10, 4, 3)), walls), (1, 2, 1.5, 0, 0, 0), GoalRegion((8, 2, 1.5), 0.3)
    )


def assert_verified(problem: PlanningProblem, traj: Trajectory, step_s: float = 0.01) -> Certificate:
    """Every trajectory a test obtains must pass the independent verifier."""
    cert = Verifier(problem, step_s=step_s).verify(traj)
    assert cert.passed, cert.reason
    assert cert.collision_free and cert.min_clearance_m >= 0.0
    assert cert.max_bound_violation <= 1e-6
    assert cert.goal_error_m <= 1e-6
    return cert


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


# Fixtures that start a real ``kinopt serve`` process (tests/service/conftest.py and test_schemathesis.py): a test
# using any of them, directly or through another fixture, is ``live``. Tests that spawn processes themselves
# (interpreter subprocesses, a browser) carry an explicit ``@pytest.mark.live``.
LIVE_FIXTURES = frozenset({"live", "make_server", "fuzz_server"})


@pytest.hookimpl(tryfirst=True)  # before ``-m`` deselects by marker
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if LIVE_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.live)
