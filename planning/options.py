"""PlanOptions: one tree of options for the whole pipeline (seed planners, OCP, refinement, contingency, escape).

No casadi, scipy or FCL here: the request format and the SDK import it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from kinopt.core.planners.options import RRTOptions, Steering
from kinopt.core.problem import PlanningProblem
from kinopt.ocp.options import ContingencyOptions, OCPOptions, RefineOptions


class PlannerKind(StrEnum):
    """Seed planners (``core``): ``auto`` is the RRT, the fastest with 100 % success on ``bench.seeds``."""

    RRT = "rrt"
    BIRRT = "birrt"
    EST = "est"
    AUTO = "auto"


class WarmStart(StrEnum):
    """OCP warm starts: ``guide``, the lower bound's taut path; ``seed``, the sampler's verified seed."""

    GUIDE = "guide"
    SEED = "seed"


class LowerBoundKind(StrEnum):
    """``grid``: the occupancy-grid bound (which also gives the ``guide`` start); ``straight``: the straight-line
    bound (free; for replans on a deadline)."""

    GRID = "grid"
    STRAIGHT = "straight"


@dataclass(frozen=True)
class PlanOptions:
    """planner: seed planner; seed: random seed; budget_s: wall-clock budget of the whole pipeline [s];
    steering: the seed planners' extension (``control`` or ``state``, see ``core.planners.tree.Steering``); improve:
    keep the seed search going until its budget and keep the shortest seed; refine: run the OCP; verify_step_s: verifier's RK4 step (<= 10 ms); starts: OCP warm starts to try
    (``guide``: the lower bound's taut path; ``seed``: the sampler's seed); seed_budget_after_ocp_s: seed
    search budget once a verified refinement exists [s]; lower_bound: ``grid`` (the occupancy-grid bound, which
    also gives the ``guide`` start) or ``straight`` (free, for replans on a deadline); escape: compute a safe
    escape motion alongside the search (``None``: when the scene has moving obstacles or the start moves),
    returned with status ``escape`` when no plan to the goal is found in the budget; escape_horizon_s: how long
    the escape motion lasts at least [s]; escape_hold_s: how long its resting point must stay clear after it
    [s] (time for the next replan); escape_budget_fraction: share of the budget it may use."""

    planner: PlannerKind = PlannerKind.RRT
    seed: int = 0
    budget_s: float = 10.0
    refine: bool = True
    verify_step_s: float = 0.01
    rrt: RRTOptions = field(default_factory=RRTOptions)
    steering: Steering = Steering.CONTROL
    improve: bool = False
    ocp: OCPOptions = field(default_factory=OCPOptions)
    refine_options: RefineOptions = field(default_factory=RefineOptions)
    starts: tuple[WarmStart, ...] = (WarmStart.GUIDE, WarmStart.SEED)
    seed_budget_after_ocp_s: float = 3.0
    contingency: ContingencyOptions = field(default_factory=ContingencyOptions)
    lower_bound: LowerBoundKind = LowerBoundKind.GRID
    escape: bool | None = None
    escape_horizon_s: float = 2.0
    escape_hold_s: float = 2.0
    escape_budget_fraction: float = 0.15

    def escape_enabled(self, problem: PlanningProblem) -> bool:
        if self.escape is not None:
            return self.escape
        return bool(problem.scene.moving) or abs(problem.start[5]) > 1e-9
