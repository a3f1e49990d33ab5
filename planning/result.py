"""PlanResult: the pipeline's answer, and the stage records it carries (:class:`SeedStage`, :class:`OCPStage`,
:class:`StartReport`, :class:`StageTiming`). Plain frozen dataclasses: the answer format serialises them as they
are.

Every ``started_s`` / ``finished_s`` is on the plan's clock: seconds since the call started (``kinopt.plan``,
``plan_plain``), the clock the budget is counted on."""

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
    """The seed search: planner, time spent [s], attempts, tree nodes and iterations used (found or not), the
    seed's duration [s] (None: none), when the stage ran [s, plan clock], why it did not run at all
    (``skipped``; empty when it ran), and why the OCP did not refine the seed it found (``not_refined``; empty
    when it did, or when there was no seed)."""

    planner: str
    time_s: float
    attempts: int
    nodes: int
    iterations: int
    duration_s: float | None
    started_s: float = 0.0
    finished_s: float = 0.0
    skipped: str = ""
    not_refined: str = ""


@dataclass(frozen=True)
class OCPStage:
    """The refinement that produced the answer (``start``: ``guide`` or ``seed``), with every start tried;
    ``started_s`` / ``finished_s``: when the first start tried began and the last one ended [s, plan clock]."""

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
    started_s: float = 0.0
    finished_s: float = 0.0


@dataclass(frozen=True)
class StartReport:
    """One warm start's outcome: converged and verified, duration [s], solve time [s], iterations, rounds, when
    it ran and when its first verified result existed (None: none) [s, plan clock]."""

    start: str
    verified: bool
    status: str
    duration_s: float
    solve_time_s: float
    build_time_s: float
    iterations: int
    rounds: int
    started_s: float = 0.0
    finished_s: float = 0.0
    feasible_s: float | None = None


@dataclass(frozen=True)
class StageTiming:
    """One stage as it ran: its name (``at_goal``, ``lower_bound``, ``escape``, ``ocp``, ``guide_classes``,
    ``seed``, ``escape_check``, ``contingency``), the warm start for an OCP stage, start and end [s, plan clock]."""

    stage: str
    started_s: float
    finished_s: float
    start: str = ""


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
    # Every stage that ran, in order, on the plan's clock; when the first verified trajectory to the goal
    # existed (a verified OCP result or seed, or the start already in the goal) [s], None: never.
    timeline: tuple[StageTiming, ...] = ()
    first_feasible_s: float | None = None

    @property
    def duration_s(self) -> float | None:
        return self.trajectory.duration if self.trajectory is not None else None

    @property
    def gap(self) -> float | None:
        if self.trajectory is None or self.lower_bound.time_s <= 0:
            return None
        return self.trajectory.duration / self.lower_bound.time_s - 1.0
