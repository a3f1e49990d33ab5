"""The seed-planner interface and its result."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kinopt.core.errors import ErrorCode, NoSolutionFound, PlanningStopped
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


class SearchStopped(PlanningStopped):
    """A seed search stopped by its termination (deadline or cancel) before a solution, with the tree nodes and
    iterations it had used."""

    def __init__(self, message: str, nodes: int, iterations: int, code: ErrorCode | None = None) -> None:
        super().__init__(message, code=code)
        self.nodes = nodes
        self.iterations = iterations


class SearchExhausted(NoSolutionFound):
    """A seed search that ended without a solution (its node limit), with the nodes and iterations it used."""

    def __init__(self, message: str, nodes: int, iterations: int) -> None:
        super().__init__(message)
        self.nodes = nodes
        self.iterations = iterations


class SeedPlanner(Protocol):
    """Finds a feasible (zero-order-hold) trajectory for a problem, or raises ``NoSolutionFound`` /
    ``PlanningStopped`` (the tree planners: :class:`SearchExhausted` / :class:`SearchStopped`, which carry the
    nodes and iterations used). The same problem, options and generator state give the same result."""

    name: str

    def solve(
        self, problem: PlanningProblem, termination: Termination, rng: np.random.Generator
    ) -> SeedResult: ...
