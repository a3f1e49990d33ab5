"""PlanResult: the pipeline's answer, and the stage records it carries (:class:`SeedStage`, :class:`OCPStage`,
:class:`StartReport`). Plain frozen dataclasses: the answer format serialises them as they are."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from kinopt.core.certificate import Certificate
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import Trajectory

if TYPE_CHECKING:
    from kinopt.core.geometry.grid import LowerBound
    from kinopt.ocp.contingency import ContingencyPlan


@dataclass(frozen=True)
class SeedStage:
    planner: str
    time_s: float
    attempts: int
    nodes: int
    iterations: int
    duration_s: float | None


@dataclass(frozen=True)
class OCPStage:
    """The refinement that produced the answer (``start``: ``guide`` or ``seed``), with every start tried."""

    solver: str
    start: str
    status: str
    success: bool
    iterations: int
    rounds: int
    constraint_violation: float
    build_time_s: float
    solve_time_s: float
    cached: bool
    intervals: int
    active_obstacles: int
    duration_s: float
    verified: bool
    starts: tuple[StartReport, ...] = ()


@dataclass(frozen=True)
class StartReport:
    """One warm start's outcome: converged and verified, duration [s], solve time [s], iterations, rounds."""

    start: str
    verified: bool
    status: str
    duration_s: float
    solve_time_s: float
    build_time_s: float
    iterations: int
    rounds: int


@dataclass(frozen=True)
class PlanResult:
    """The answer. ``trajectory`` is set exactly when ``status.has_trajectory``; gap = duration / bound - 1."""

    status: PlanStatus
    reason: str
    trajectory: Trajectory | None
    certificate: Certificate | None
    seed: Trajectory | None
    seed_certificate: Certificate | None
    lower_bound: LowerBound
    seed_stage: SeedStage
    ocp_stage: OCPStage | None
    lower_bound_time_s: float
    total_time_s: float
    contingency: ContingencyPlan | None = None
    escape_time_s: float | None = None  # time spent computing the escape motion, when one was computed

    @property
    def duration_s(self) -> float | None:
        return self.trajectory.duration if self.trajectory is not None else None

    @property
    def gap(self) -> float | None:
        if self.trajectory is None or self.lower_bound.time_s <= 0:
            return None
        return self.trajectory.duration / self.lower_bound.time_s - 1.0
