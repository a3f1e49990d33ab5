"""The seed-planner interface and its result."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination
from kinopt.core.trajectory import Trajectory


@dataclass(frozen=True)
class SeedResult:
    """A feasible trajectory found by a sampler: planner name, tree size, iterations, wall time [s]."""

    trajectory: Trajectory
    planner: str
    nodes: int
    iterations: int
    time_s: float


class SeedPlanner(Protocol):
    """Finds a feasible (zero-order-hold) trajectory for a problem, or raises ``NoSolutionFound`` /
    ``PlanningStopped``. The same problem, options and generator state give the same result."""

    name: str

    def solve(
        self, problem: PlanningProblem, termination: Termination, rng: np.random.Generator
    ) -> SeedResult: ...
