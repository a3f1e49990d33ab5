"""The pipeline's stage records: what each stage of ``planning.stages`` (and ``planning.contingency``) found, as
small frozen dataclasses, and the :class:`Outcome` that ``planning.decision.decide`` chooses from them.

The records hold observations only (results, certificates, times, whether the cancel flag was up when the stage
ended); every choice between them is the decision's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

from kinopt.core.certificate import Certificate
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import Trajectory
from kinopt.planning.result import OCPStage, SeedStage

if TYPE_CHECKING:
    from kinopt.core.geometry.grid import LowerBound, OccupancyGrid
    from kinopt.core.verify import FlownTrajectory
    from kinopt.ocp.contingency import ContingencyPlan
    from kinopt.ocp.refine import Refinement


@dataclass(frozen=True)
class Clock:
    """The plan's clock: seconds since the call started (``origin``, a ``time.monotonic()`` instant, the clock
    of ``core.termination``). Every stage record's ``started_s`` / ``finished_s`` is on it."""

    origin: float

    @classmethod
    def start(cls) -> Clock:
        return cls(time.monotonic())

    def now(self) -> float:
        return time.monotonic() - self.origin

    def deadline(self, budget_s: float) -> float:
        """The ``time.monotonic()`` instant ``budget_s`` [s] after the start."""
        return self.origin + budget_s


@dataclass(frozen=True, eq=False)
class BoundRecord:
    """The lower bound (its taut path is the ``guide`` warm start), the time it took [s] and when it ran [s,
    plan clock]; ``occupancy``: the grid of the grid bound (the homotopy tests read it; None: the straight-line
    bound, asked for or because the budget left could not pay for the grid)."""

    bound: LowerBound
    time_s: float
    started_s: float = 0.0
    finished_s: float = 0.0
    occupancy: OccupancyGrid | None = None

    @property
    def grid(self) -> bool:
        """Whether the grid bound ran."""
        return self.occupancy is not None


@dataclass(frozen=True, eq=False)
class EscapeRecord:
    """The escape planner's candidate (not yet verified; None: none found, ``why_not`` says why) and the time
    it took [s]."""

    candidate: Trajectory | None
    time_s: float
    why_not: str = ""
    started_s: float = 0.0
    finished_s: float = 0.0


@dataclass(frozen=True, eq=False)
class EscapeCheck:
    """The escape candidate's verification: its certificate when accepted, else None and why not; when it ran
    [s, plan clock]."""

    certificate: Certificate | None
    why_not: str = ""
    started_s: float = 0.0
    finished_s: float = 0.0


@dataclass(frozen=True, eq=False)
class SeedRecord:
    """The seed search: the first seed that passed the verifier (None: none), its certificate and flight (the
    OCP warm start from the seed), the stage report, why the search stopped without a seed, whether the planner
    stopped on the cancel flag, and whether the cancel flag was up when the stage ended."""

    trajectory: Trajectory | None
    certificate: Certificate | None
    flight: FlownTrajectory | None
    stage: SeedStage
    stop_reason: str = ""
    planner_cancelled: bool = False
    cancelled: bool = False


@dataclass(frozen=True, eq=False)
class OCPRecord:
    """The OCP stages: every refinement in the order tried (the given warm starts, the guide, then the seed;
    each with when it ran, ``Refinement.started_s`` ...); enabled: refinement was asked for; from_seed: the OCP
    from the seed ran; cancelled: the cancel flag once the OCP from the seed was over (or skipped); classes:
    when the search for the other classes' guide paths ran (start, end) [s, plan clock], None: it did not."""

    refinements: tuple[Refinement, ...]
    enabled: bool = True
    from_seed: bool = False
    cancelled: bool = False
    classes: tuple[float, float] | None = None


class ContingencyCase(StrEnum):
    """What the contingency stage did: ``not_needed``, start and goal on the same side of the rope plane and the
    plain plan never crosses it (or the goal's ball reaches over the plane and the plain plan stops short of it);
    ``same_side_crossing``, same side but the plain plan crosses; ``start_on_plane``, the start lies on the rope
    plane (within ``ON_PLANE_M``), so there is no flight before a strike to plan; ``no_budget``, the budget ran
    out before it; ``solved``, the contingency OCP ran (see its plan)."""

    NOT_NEEDED = "not_needed"
    SAME_SIDE_CROSSING = "same_side_crossing"
    START_ON_PLANE = "start_on_plane"
    NO_BUDGET = "no_budget"
    SOLVED = "solved"


@dataclass(frozen=True, eq=False)
class ContingencyRecord:
    """The contingency stage: its case, the (last) contingency plan solved, how many solves (the staged one, the
    coupled NLP after it, the coupled NLP's retry from sampler seeds), and whether the cancel flag was up when it
    ended."""

    case: ContingencyCase
    plan: ContingencyPlan | None = None
    attempts: int = 0
    cancelled: bool = False
    started_s: float = 0.0
    finished_s: float = 0.0


@dataclass(frozen=True, eq=False)
class GoalRecord:
    """The start already meets the goal (ball, speed, attitude): the shortest trajectory there is, zero controls
    held for one verifier step, and its certificate (it may fail, for instance a moving obstacle arriving);
    when it ran [s, plan clock]."""

    trajectory: Trajectory
    certificate: Certificate
    started_s: float = 0.0
    finished_s: float = 0.0


@dataclass(frozen=True, eq=False)
class Records:
    """Everything the stages of one plan recorded; ``escape``: None when the escape motion was not enabled;
    ``escape_check``: None unless the decision needs it (``planning.decision.escape_wanted``);
    ``contingency``: None unless the contingency stage ran; ``at_goal``: None unless the start meets the
    goal."""

    bound: BoundRecord
    escape: EscapeRecord | None
    seed: SeedRecord
    ocp: OCPRecord
    escape_check: EscapeCheck | None = None
    contingency: ContingencyRecord | None = None
    at_goal: GoalRecord | None = None


@dataclass(frozen=True, eq=False)
class Outcome:
    """The decision: status and reason, the chosen trajectory and its certificate (both None exactly when the
    status carries no trajectory), the OCP stage reported, and the contingency plan (when one was solved)."""

    status: PlanStatus
    reason: str
    trajectory: Trajectory | None
    certificate: Certificate | None
    ocp_stage: OCPStage | None
    contingency: ContingencyPlan | None = None
