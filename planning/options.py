"""PlanOptions: one tree of options for the whole pipeline (seed planners, OCP, refinement, contingency, escape).

No casadi, scipy or FCL here: the request format and the SDK import it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from kinopt.core.planners.options import RRTOptions, Steering
from kinopt.core.problem import PlanningProblem
from kinopt.ocp.options import ContingencyOptions, OCPOptions, RefineOptions
from kinopt.planning.resources import ResourceLimits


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
    """The options of one plan: the root of the options tree.

    planner: the seed planner (see :class:`PlannerKind`)
    seed: random seed of every random choice (seed search, escape motion, contingency sampler seeds)
    budget_s: wall-clock budget of the whole pipeline [s]
    refine: run the OCP (False: the verified seed is the answer)
    verify_step_s: the verifier's RK4 step [s] (<= 0.01)
    rrt: the tree planners' options (``steering`` and ``improve`` below override theirs)
    steering: the seed planners' extension, ``control`` or ``state`` (see ``core.planners.options.Steering``)
    improve: keep the seed search going until its budget and keep the shortest seed
    ocp: the OCP's transcription and solver, for the refinement and the contingency plan alike
    refine_options: how each warm start is refined until it verifies
    starts: the OCP warm starts to try, in order (see :class:`WarmStart`); None: by the scene
        (:meth:`starts_for`)
    seed_budget_after_ocp_s: the seed search's budget once a verified refinement exists [s]
    seed_skip_gap: no seed search once a verified refinement is within this fraction of the lower bound (the
        optimum lies between the two: no other start can shorten it by more); None: always search (an
        answer that must carry a seed, for ``seed_only`` comparisons or the export of its ``seed`` part)
    seed_retry_factor: among moving obstacles, a verified seed longer than this many times the lower bound gets
        one more search, with at most the nodes the first grew, and the shorter seed is kept (None: the first
        seed stands)
    refine_homotopic_seed: search for a seed and refine it even when its path is, or can only be, homotopic to a
        verified refinement's in the lower bound's grid (``core.geometry.homotopy``; static scenes only). False:
        the OCP from such a seed is skipped, since it refines the same class of paths (its answers were within
        0.4 % of the refinement's on the bench scenes, for 0.2 - 7.5 s), and the seed stays the fallback; and where
        the grid's free space has one class only (no loop, no floating obstacle) the search is skipped too
    guide_classes: in a static scene with the grid bound, how many homotopy classes of paths the guide starts
        cover: where the grid's free space has a loop around an obstacle and the guide's answer is not within
        ``seed_skip_gap`` of the bound, the shortest grid paths of up to ``guide_classes - 1`` other classes are
        refined after it (starts ``guide2``, ``guide3``, ...; ``OccupancyGrid.other_class_paths``). Where the free
        space has one loop and no floating obstacle and both classes' answers verify, no seed is searched for
        (any other path winds once more around the loop). 1: the shortest path only
    moving_first_answer: among moving obstacles, answer with the first verified refinement (no second start):
        the predictions age while a second start shaves a few per cent, and every replan refines again
    contingency: the contingency plan for a rope plane (mode ``none``: none)
    lower_bound: ``grid`` or ``straight`` (see :class:`LowerBoundKind`)
    escape: compute a safe escape motion alongside the search (None: when the scene moves or the start does)
    escape_horizon_s: the escape motion's least duration [s]
    escape_hold_s: how long its resting point must stay clear after it [s] (time for the next replan)
    escape_budget_fraction: share of ``budget_s`` the escape motion may use
    resources: what the plan may allocate and run (``planning.resources``), checked before any work
    """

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
    starts: tuple[WarmStart, ...] | None = None
    seed_budget_after_ocp_s: float = 3.0
    seed_skip_gap: float | None = 0.02
    seed_retry_factor: float | None = 2.0
    refine_homotopic_seed: bool = False
    guide_classes: int = 2
    moving_first_answer: bool = True
    contingency: ContingencyOptions = field(default_factory=ContingencyOptions)
    lower_bound: LowerBoundKind = LowerBoundKind.GRID
    escape: bool | None = None
    escape_horizon_s: float = 2.0
    escape_hold_s: float = 2.0
    escape_budget_fraction: float = 0.15
    resources: ResourceLimits = field(default_factory=ResourceLimits)

    def __post_init__(self) -> None:  # raises ValueError for an unknown name
        object.__setattr__(self, "planner", PlannerKind(self.planner))
        object.__setattr__(self, "steering", Steering(self.steering))
        object.__setattr__(self, "lower_bound", LowerBoundKind(self.lower_bound))
        if self.starts is not None:
            object.__setattr__(self, "starts", tuple(WarmStart(s) for s in self.starts))
        if (
            isinstance(self.guide_classes, bool)
            or not isinstance(self.guide_classes, int)
            or self.guide_classes < 1
        ):
            raise ValueError(f"guide_classes must be an integer of at least 1, got {self.guide_classes!r}")

    def starts_for(self, problem: PlanningProblem, guide_held_up: bool = False) -> tuple[WarmStart, ...]:
        """The warm starts for ``problem``, in order: ``starts`` when given; otherwise the guide first (the taut
        path is the best start in a static scene and often ends the plan, ``seed_skip_gap``), unless
        ``guide_held_up``: flown at its own timing, the taut path meets a moving obstacle standing on it, and
        no timing of it waits for the obstacle (``ocp.path_timing``; a cart parked on the guide makes its OCP
        infeasible after seconds of iterations). Then the seed, found in space-time, goes first, and the guide
        is tried only if no verified refinement exists after it."""
        if self.starts is not None:
            return self.starts
        if guide_held_up and problem.scene.moving:
            return (WarmStart.SEED, WarmStart.GUIDE)
        return (WarmStart.GUIDE, WarmStart.SEED)

    def escape_enabled(self, problem: PlanningProblem) -> bool:
        """Whether the escape motion is computed for ``problem`` (see ``escape``)."""
        if self.escape is not None:
            return self.escape
        return bool(problem.scene.moving) or abs(problem.start[5]) > 1e-9
