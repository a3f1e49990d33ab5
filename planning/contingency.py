"""The contingency stage: the switched-dynamics plan (``ocp.contingency``) warm-started from the plain plan.

Within what is left of the plan's budget: when start and goal lie on the same side of the rope plane there is
nothing to guard (if the plain plan never crosses it; one that does is refused). Otherwise, with ``method =
staged`` (the default), the staged solve first (``ContingencyOCP.solve_staged``: the plain plan retimed to cross
at the broken bound, each broken branch from that crossing); when it does not verify, the coupled contingency OCP
runs with the plan's OCP options; its broken branches start from the plain plan's path slowed to the broken
bound (``branch_warm_start = plain``, the default) or from the guide (``guide``), and when that plan fails to
verify, once more from sampler seeds: RRT seeds grown from the crossing state under
the broken dynamics (:func:`sampler_seed`, seeded from the plan's seed), which the OCP layer takes as given
trajectories. With ``branch_warm_start = sampler`` the sampler seeds are the first (and only) try.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import cast

import numpy as np

from kinopt.core.errors import KinoptError
from kinopt.core.planners.rrt import RRTPlanner
from kinopt.core.problem import PlanningProblem
from kinopt.core.progress import EventKind, ProgressSink, emit
from kinopt.core.termination import CancelFlag, Termination
from kinopt.core.trajectory import Trajectory
from kinopt.core.vehicle import Array
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import ContingencyOCP, ContingencyPlan, crossing_count
from kinopt.ocp.options import BranchWarmStart, ContingencyMethod
from kinopt.planning.options import PlanOptions
from kinopt.planning.records import ContingencyCase, ContingencyRecord

log = logging.getLogger(__name__)

# A start this close to the rope plane [m] is on it: a strike may come at once, and the contingency plan's
# first phase (start to crossing) would have no length.
ON_PLANE_M = 1e-3

State6 = tuple[float, float, float, float, float, float]


def sampler_seed(
    problem: PlanningProblem, start: Array, sign: int, t0: float, budget_s: float, seed: int
) -> Trajectory | None:
    """An RRT seed from ``start`` (6,) flown with the broken dynamics of motor sign ``sign`` (a vehicle whose
    default mode is that strike; the mini-project's switch variable), or None within ``budget_s`` [s]. ``t0``:
    the scene time of the crossing [s]; the seed is grown among the moving obstacles on the clock shifted by it.
    The generator is seeded with ``seed + (sign > 0)``."""
    broken = dataclasses.replace(problem.vehicle, mode_sign=sign)
    sub = dataclasses.replace(problem, start=cast(State6, tuple(float(v) for v in start)), vehicle=broken)
    if problem.scene.moving:
        sub = dataclasses.replace(sub, scene=problem.scene.shifted(t0))
    try:
        res = RRTPlanner().solve(sub, Termination.after(budget_s), np.random.default_rng(seed + (sign > 0)))
    except KinoptError:
        return None
    t = res.trajectory
    return Trajectory(t.times, t.states, t.controls, t.hold, sign=sign)


def sampler_seeds(ocp: ContingencyOCP, plain: Trajectory, seed: int) -> dict[int, Trajectory]:
    """The broken branches' sampler seeds from ``plain``'s crossing, by sign (a sign without one is left out:
    its branch starts from the guide)."""
    tc, start = ocp.branch_start(plain)
    seeds: dict[int, Trajectory] = {}
    for sign in (1, -1):
        traj = sampler_seed(ocp.problem, start, sign, tc, ocp.options.sampler_budget_s, seed)
        if traj is not None:
            seeds[sign] = traj
    return seeds


def staged_then_coupled(
    ocp: ContingencyOCP,
    plain: Trajectory,
    termination: Termination,
    branch_warm_starts: dict[int, Trajectory] | None = None,
) -> tuple[ContingencyPlan, int]:
    """The staged solve (``method = staged``), then, when that does not verify and time is left, the coupled NLP
    (its broken branches from ``branch_warm_starts`` where given); the plan and the number of solves. A coupled
    plan after a staged one says why in its ``solver_status`` (its ``reason`` lists its own failures only)."""
    if ocp.options.method is not ContingencyMethod.STAGED:
        return ocp.solve(plain, termination, branch_warm_starts=branch_warm_starts), 1
    staged = ocp.solve_staged(plain, termination)
    if staged.verified or termination.should_stop():
        return staged, 1
    log.info("staged contingency failed (%s); solving the coupled NLP", staged.reason)
    cplan = ocp.solve(plain, termination, branch_warm_starts=branch_warm_starts)
    why = f"staged not verified ({staged.reason}); coupled: "
    return dataclasses.replace(cplan, solver_status=why + cplan.solver_status), 2


def _solve(
    ocp: ContingencyOCP, plain: Trajectory, termination: Termination, options: PlanOptions
) -> tuple[ContingencyPlan, int]:
    """The contingency plan and the number of solves: :func:`staged_then_coupled` (the coupled NLP from the
    configured branch warm start), then (``plain`` or ``guide``, when that plan failed and time is left) the
    coupled NLP from sampler seeds."""
    first = ocp.options.branch_warm_start
    given = sampler_seeds(ocp, plain, options.seed) if first is BranchWarmStart.SAMPLER else None
    cplan, solves = staged_then_coupled(ocp, plain, termination, given)
    if cplan.verified or first is BranchWarmStart.SAMPLER or termination.should_stop():
        return cplan, solves
    # Second try: warm-start the broken branches from sampler seeds flown with the broken dynamics.
    log.info("contingency from the %s failed (%s); retrying from sampler seeds", first, cplan.reason)
    seeds = sampler_seeds(ocp, plain, options.seed)
    return ocp.solve(plain, termination, branch_warm_starts=seeds), solves + 1


def contingency_stage(
    problem: PlanningProblem,
    options: PlanOptions,
    plain: Trajectory,
    t_start: float,
    cancel: CancelFlag | None,
    progress: ProgressSink | None,
) -> ContingencyRecord:
    """The contingency plan from the verified plain trajectory ``plain``, within the plan's budget counted from
    ``t_start`` (a ``time.perf_counter()`` instant); see the module docstring. The problem has a rope plane."""
    plane = problem.scene.rope_plane
    if plane is None:
        raise ValueError("the scene has no rope plane")
    side_start = float(plane.side(problem.start_array))
    side_goal = float(plane.side(problem.goal.center_array))
    if abs(side_start) <= ON_PLANE_M:
        return ContingencyRecord(ContingencyCase.START_ON_PLANE)
    same_side = np.sign(side_start) == np.sign(side_goal)
    # A goal ball that reaches over the plane may be entered without crossing it: then nothing to guard either.
    if same_side or abs(side_goal) <= problem.goal.radius:
        flown = Verifier(problem).fly(plain)
        if crossing_count(plane, flown.states) == 0:
            return ContingencyRecord(ContingencyCase.NOT_NEEDED)
        if same_side:
            return ContingencyRecord(ContingencyCase.SAME_SIDE_CROSSING)
    remaining = options.budget_s - (time.perf_counter() - t_start)
    termination = Termination.after(max(remaining, 0.0), cancel)
    if termination.should_stop():
        return ContingencyRecord(ContingencyCase.NO_BUDGET)
    copts = options.contingency
    emit(progress, EventKind.STAGE_STARTED, "contingency", mode=str(copts.mode))
    cplan, attempts = _solve(ContingencyOCP(problem, copts, options.ocp), plain, termination, options)
    emit(
        progress,
        EventKind.STAGE_FINISHED,
        "contingency",
        time_s=cplan.solve_time_s,
        verified=cplan.verified,
        price_of_robustness_s=cplan.price_of_robustness_s,
    )
    return ContingencyRecord(ContingencyCase.SOLVED, cplan, attempts, termination.cancelled)
