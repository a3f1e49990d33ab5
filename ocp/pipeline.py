"""The planning pipeline: validate -> lower bound -> seed -> verify -> refine (OCP) -> verify -> answer.

A trajectory is only ever returned after the independent verifier has passed it: the refined one with status
``optimal``; otherwise the verified seed with ``seed_only`` and the reason; ``no_solution`` when no seed was
found within the budget, ``cancelled`` when the cancel flag was raised.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from core.errors import ErrorCode, NoSolutionFound, PlanningStopped
from core.grid import LowerBound, lower_bound
from core.problem import PlanningProblem
from core.progress import EventKind, ProgressSink, emit
from core.rrt import RRTOptions, RRTPlanner
from core.seed import SeedPlanner, SeedResult
from core.status import PlanStatus
from core.termination import CancelFlag, Termination
from core.trajectory import Trajectory
from core.verify import Certificate, Verifier
from ocp.min_time import MinTimeOCP, OCPOptions, OCPResult

log = logging.getLogger(__name__)


class PlannerKind(StrEnum):
    RRT = "rrt"


@dataclass(frozen=True)
class PlanOptions:
    """planner: seed planner; seed: random seed; budget_s: wall-clock budget of the whole pipeline [s];
    refine: run the OCP; verify_step_s: verifier's RK4 step (<= 10 ms)."""

    planner: PlannerKind = PlannerKind.RRT
    seed: int = 0
    budget_s: float = 10.0
    refine: bool = True
    verify_step_s: float = 0.01
    rrt: RRTOptions = field(default_factory=RRTOptions)
    ocp: OCPOptions = field(default_factory=OCPOptions)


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
    solver: str
    status: str
    success: bool
    iterations: int
    constraint_violation: float
    build_time_s: float
    solve_time_s: float
    cached: bool
    intervals: int
    duration_s: float
    verified: bool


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

    @property
    def duration_s(self) -> float | None:
        return self.trajectory.duration if self.trajectory is not None else None

    @property
    def gap(self) -> float | None:
        if self.trajectory is None or self.lower_bound.time_s <= 0:
            return None
        return self.trajectory.duration / self.lower_bound.time_s - 1.0


def make_planner(kind: PlannerKind, options: PlanOptions) -> SeedPlanner:
    if kind is PlannerKind.RRT:
        return RRTPlanner(options.rrt)
    raise ValueError(f"unknown planner {kind}")


def _dense(traj: Trajectory, times: np.ndarray, states: np.ndarray) -> Trajectory:
    """The re-flown trajectory on its fine time grid, controls as ``traj`` holds them (OCP warm start)."""
    return Trajectory(times, states, traj.control_at(times), traj.hold)


def plan(
    problem: PlanningProblem,
    options: PlanOptions | None = None,
    cancel: CancelFlag | None = None,
    progress: ProgressSink | None = None,
) -> PlanResult:
    """Run the whole pipeline. Raises ``InvalidRequestError`` for requests that cannot be planned as posed."""
    options = options or PlanOptions()
    t_start = time.perf_counter()
    problem.validate()
    termination = Termination.after(options.budget_s, cancel)
    rng = np.random.default_rng(options.seed)

    t0 = time.perf_counter()
    emit(progress, EventKind.STAGE_STARTED, "lower_bound")
    bound = lower_bound(problem)
    lb_time = time.perf_counter() - t0
    emit(progress, EventKind.STAGE_FINISHED, "lower_bound", time_s=lb_time, lower_bound_s=bound.time_s)

    verifier = Verifier(problem, step_s=options.verify_step_s)
    planner = make_planner(options.planner, options)

    # Seed: sample until a seed passes the verifier (the sampler checks coarser than the verifier).
    seed_res: SeedResult | None = None
    seed_cert: Certificate | None = None
    flown = None
    attempts, nodes, iterations = 0, 0, 0
    t0 = time.perf_counter()
    stop_reason = ""
    stopped_status = PlanStatus.NO_SOLUTION
    emit(progress, EventKind.STAGE_STARTED, "seed", planner=planner.name)
    while not termination.should_stop():
        attempts += 1
        try:
            res = planner.solve(problem, termination, rng)
        except PlanningStopped as exc:
            stop_reason = exc.message
            if exc.code is ErrorCode.CANCELLED:
                stopped_status = PlanStatus.CANCELLED
            break
        except NoSolutionFound as exc:
            stop_reason = exc.message
            break
        nodes += res.nodes
        iterations += res.iterations
        cert, fl = verifier.check(res.trajectory)
        if cert.passed:
            seed_res, seed_cert, flown = res, cert, fl
            emit(progress, EventKind.SEED_FOUND, "seed", duration_s=res.trajectory.duration, nodes=res.nodes)
            break
        log.warning("seed attempt %d failed verification: %s", attempts, cert.reason)
        stop_reason = f"seeds failed verification: {cert.reason}"
    else:
        if termination.cancelled:
            stopped_status = PlanStatus.CANCELLED
            stop_reason = "cancelled"
    seed_time = time.perf_counter() - t0
    emit(progress, EventKind.STAGE_FINISHED, "seed", time_s=seed_time, found=seed_res is not None)
    seed_stage = SeedStage(
        planner.name,
        seed_time,
        attempts,
        nodes,
        iterations,
        seed_res.trajectory.duration if seed_res else None,
    )

    def finish(
        status: PlanStatus,
        reason: str,
        traj: Trajectory | None,
        cert: Certificate | None,
        ocp_stage: OCPStage | None,
    ) -> PlanResult:
        result = PlanResult(
            status,
            reason,
            traj,
            cert,
            seed_res.trajectory if seed_res else None,
            seed_cert,
            bound,
            seed_stage,
            ocp_stage,
            lb_time,
            time.perf_counter() - t_start,
        )
        log.info(
            "plan: %s (%s) duration %s, bound %.3f s", status, reason or "ok", result.duration_s, bound.time_s
        )
        emit(
            progress, EventKind.FINAL, "plan", status=str(status), reason=reason, duration_s=result.duration_s
        )
        return result

    if seed_res is None or flown is None:
        if termination.cancelled:
            stopped_status = PlanStatus.CANCELLED
        return finish(stopped_status, stop_reason or "no seed found within the budget", None, None, None)

    if not options.refine:
        return finish(PlanStatus.SEED_ONLY, "refinement disabled", seed_res.trajectory, seed_cert, None)
    if termination.should_stop():
        why = "cancelled before refinement" if termination.cancelled else "budget exhausted before refinement"
        return finish(PlanStatus.SEED_ONLY, why, seed_res.trajectory, seed_cert, None)

    warm = _dense(seed_res.trajectory, flown.times, flown.states)
    emit(progress, EventKind.STAGE_STARTED, "ocp")

    def on_iteration(k: int, objective: float) -> None:
        emit(progress, EventKind.OCP_ITERATION, "ocp", iteration=k, objective=objective)

    ocp_res: OCPResult = MinTimeOCP(problem, options.ocp).solve(
        warm, termination, on_iteration=on_iteration if progress is not None else None
    )
    emit(progress, EventKind.STAGE_FINISHED, "ocp", time_s=ocp_res.solve_time_s, status=ocp_res.solver_status)
    if termination.cancelled:
        return finish(PlanStatus.CANCELLED, "cancelled during refinement", None, None, None)
    cert = verifier.verify(ocp_res.trajectory)
    ocp_stage = OCPStage(
        "ipopt",
        ocp_res.solver_status,
        ocp_res.success,
        ocp_res.iterations,
        ocp_res.constraint_violation,
        ocp_res.build_time_s,
        ocp_res.solve_time_s,
        ocp_res.cached,
        ocp_res.intervals,
        ocp_res.trajectory.duration,
        cert.passed,
    )
    if not ocp_res.success:
        return finish(
            PlanStatus.SEED_ONLY,
            f"OCP did not converge: {ocp_res.solver_status}",
            seed_res.trajectory,
            seed_cert,
            ocp_stage,
        )
    if not cert.passed:
        return finish(
            PlanStatus.SEED_ONLY,
            f"OCP result failed verification: {cert.reason}",
            seed_res.trajectory,
            seed_cert,
            ocp_stage,
        )
    if ocp_res.trajectory.duration > seed_res.trajectory.duration:
        return finish(
            PlanStatus.SEED_ONLY,
            "OCP result is slower than its seed",
            seed_res.trajectory,
            seed_cert,
            ocp_stage,
        )
    return finish(PlanStatus.OPTIMAL, "", ocp_res.trajectory, cert, ocp_stage)
