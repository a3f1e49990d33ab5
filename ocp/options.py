"""The OCP layer's options: how the minimum-time OCP is transcribed and solved (:class:`OCPOptions`), refined
(:class:`RefineOptions`), and how the contingency plan is posed (:class:`ContingencyOptions`). No casadi here:
the request format and the SDK import these."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum


class OCPSolver(StrEnum):
    """``ipopt``: Hermite-Simpson collocation solved by IPOPT (the default); ``fatrop``: stage-structured multiple
    shooting solved by fatrop, falling back to IPOPT when it fails."""

    IPOPT = "ipopt"
    FATROP = "fatrop"


@dataclass(frozen=True)
class OCPOptions:
    """How the minimum-time OCP is transcribed and solved (shared by the refinement and the contingency OCP).

    intervals: number of intervals (None: the warm start's duration / seconds_per_interval, see intervals_for)
    seconds_per_interval: warm-start duration per interval when ``intervals`` is None [s]
    min_intervals: fewest intervals chosen from the duration
    max_intervals: most intervals chosen from the duration (and the refinement's cap)
    clearance_margin_m: clearance demanded beyond the body, every obstacle [m]
    goal_margin_m: how much the goal ball is shrunk [m]
    bound_backoff: relative tightening of the pitch and speed bounds
    control_rate_weight: weight of the control-rate regularisation
    energy_offset_b: Hsu's b in the ``time_energy`` cost
    attitude_margin_rad: how much the final yaw and pitch tolerances are shrunk [rad]
    max_iter: solver iteration limit
    tol: solver convergence tolerance
    solver: ``ipopt`` (Hermite-Simpson collocation) or ``fatrop`` (multiple shooting, IPOPT fallback)
    field_step_m: grid step of the meshes' and clouds' distance field (``core.geometry.sdf``) [m]: its error
        bound, added to the required clearance, shrinks with it; its build time and memory grow as 1/step^3
    zero_multipliers: IPOPT starts the constraint multipliers at zero (``constr_mult_init_max = 0``) instead of
        its least-squares estimate at the warm start. For a warm start far from feasible (the grid's path at
        full speed, with corners no turn rate can fly) the estimate is large and wrong: the Lagrangian's Hessian
        is then indefinite, IPOPT regularises it by up to 100 x I and crawls to feasibility in steps of a few per
        cent. The pipeline sets it for the guide starts (``planning.stages.start_ocp_options``)
    """

    intervals: int | None = None
    seconds_per_interval: float = 0.3
    min_intervals: int = 20
    max_intervals: int = 150
    clearance_margin_m: float = 0.01
    goal_margin_m: float = 0.01
    bound_backoff: float = 1e-3
    control_rate_weight: float = 1e-3
    energy_offset_b: float = 1.0
    attitude_margin_rad: float = 0.005
    max_iter: int = 1000
    tol: float = 1e-6
    solver: OCPSolver = OCPSolver.IPOPT
    field_step_m: float = 0.05
    zero_multipliers: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "solver", OCPSolver(self.solver))  # raises ValueError for an unknown name

    def intervals_for(self, duration_s: float) -> int:
        """The intervals for a warm start of ``duration_s`` [s]: ``intervals``, or the duration over
        ``seconds_per_interval`` rounded up to a multiple of 10, within [min_intervals, max_intervals]."""
        if self.intervals is not None:
            return self.intervals
        # Rounded up to a multiple of 10 so that similar requests share one cached NLP.
        n = 10 * math.ceil(duration_s / self.seconds_per_interval / 10)
        return int(min(self.max_intervals, max(self.min_intervals, n)))


@dataclass(frozen=True)
class RefineOptions:
    """How one warm start is refined until its result verifies (``ocp.refine``).

    active_radius_m: obstacles within this distance of the warm start enter the first NLP [m]
    max_rounds: solves per warm start
    refine_width_s: width of the mesh refinement around a violation [s]
    refine_gain: how much denser the mesh gets at a violation (1 + gain times the density)
    """

    active_radius_m: float = 1.0
    max_rounds: int = 3
    refine_width_s: float = 0.6
    refine_gain: float = 3.0


class BranchWarmStart(StrEnum):
    """How the contingency OCP's broken-motor branches are warm-started: ``plain``, the plain plan's own path
    after the crossing slowed to kappa * v_max, its turn rate less the yaw drift (a time-scaling of a flown
    path: dynamically consistent under the broken dynamics); ``guide``, the lower bound's taut path from the
    crossing at kappa * v_max; ``sampler``, RRT seeds from the crossing state under the broken dynamics
    (falling back to the guide)."""

    PLAIN = "plain"
    GUIDE = "guide"
    SAMPLER = "sampler"


class ContingencyMethod(StrEnum):
    """How the contingency plan is solved (``ocp.contingency``): ``staged``, the plain plan retimed to cross at
    the broken bound and each broken branch from that crossing on its own (its verified warm start kept when
    within ``branch_skip_gap`` of its bound, else a broken-motor NLP from the crossing state), the coupled NLP
    when that does not verify; ``coupled``, the one NLP of all phases at once."""

    STAGED = "staged"
    COUPLED = "coupled"


class ContingencyMode(StrEnum):
    """The contingency plan's objective: ``none``, no contingency plan; ``nominal``, the intact arrival with the
    broken branches only required to reach the goal; ``worst_case``, the latest arrival of the three branches;
    ``expected``, the expected arrival with the strike probability."""

    NONE = "none"
    NOMINAL = "nominal"
    WORST_CASE = "worst_case"
    EXPECTED = "expected"


# In the worst-case objective, the weight of each branch's duration beside the latest arrival. At 1 % the
# branches that do not set the latest arrival (the intact one) left the NLP all but flat along them: on the
# contingency bench 17 - 34 iterations (median per scene), up to 46; at 10 % 16 - 20, up to 28, for a latest
# arrival at most 0.01 s later (under 0.1 %) and an intact one 0.07 - 0.12 s sooner (docs/design.md).
WORST_CASE_TIE_WEIGHT = 0.1


@dataclass(frozen=True)
class ContingencyOptions:
    """How the contingency plan for a rope plane is posed (``ocp.contingency``); its transcription takes the
    plan's :class:`OCPOptions` and its random seed the plan's seed.

    mode: the objective (``none``: no contingency plan)
    strike_probability: p in the ``expected`` objective
    broken_weight: weight of the broken branches' durations in the ``nominal`` objective (0.1: at 0.01 the NLP
        is all but flat along the broken branches, and IPOPT took up to 454 iterations where it now takes 61,
        for an intact arrival 0.2 % later; docs/design.md, "Rope strikes")
    branch_warm_start: the broken branches' warm start (``plain`` and ``guide``: retried from ``sampler``
        seeds on failure)
    sampler_budget_s: budget of each broken branch's sampler seed [s]
    method: ``staged`` (default) or ``coupled`` (:class:`ContingencyMethod`)
    branch_skip_gap: in the staged solve, a broken branch's verified warm start within this fraction of its
        straight-line bound is kept without an NLP (the same 2 % as the plan's ``seed_skip_gap``)
    """

    mode: ContingencyMode = ContingencyMode.NONE
    strike_probability: float = 0.1
    broken_weight: float = 0.1
    branch_warm_start: BranchWarmStart = BranchWarmStart.PLAIN
    sampler_budget_s: float = 3.0
    method: ContingencyMethod = ContingencyMethod.STAGED
    branch_skip_gap: float = 0.02

    def __post_init__(self) -> None:  # raises ValueError for an unknown name
        object.__setattr__(self, "mode", ContingencyMode(self.mode))
        object.__setattr__(self, "method", ContingencyMethod(self.method))
        if not self.branch_skip_gap >= 0.0:
            raise ValueError("branch_skip_gap must be at least 0")
        object.__setattr__(self, "branch_warm_start", BranchWarmStart(self.branch_warm_start))

    def weights(self) -> tuple[float, float, float, float, float]:
        """(c0, c_intact, c_plus, c_minus, c_worst) on T0, the branch durations and the epigraph variable."""
        w = self.broken_weight
        if self.mode is ContingencyMode.NOMINAL:
            return (1.0, 1.0, w, w, 0.0)
        if self.mode is ContingencyMode.WORST_CASE:
            # The epigraph decides; the branch durations weigh 10 % each beside it (WORST_CASE_TIE_WEIGHT), which
            # may trade a few ms of the latest arrival for a faster intact one (6.6 ms on the rope test scene).
            return (0.0, WORST_CASE_TIE_WEIGHT, WORST_CASE_TIE_WEIGHT, WORST_CASE_TIE_WEIGHT, 1.0)
        if self.mode is ContingencyMode.EXPECTED:
            p = self.strike_probability
            return (1.0, 1.0 - p, 0.5 * p, 0.5 * p, 0.0)
        raise ValueError("no contingency weights for mode none")
