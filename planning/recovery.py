"""Recovery: the plan after a rope strike, from the stored branch or from a measured state, and what it is worth.

Without a measured state the stored branch of the contingency plan is the answer at once. With one, from any
state the drone can be in (faster than the broken bound, next to an obstacle, pointing back at the plane), the
broken-motor OCP ``ocp.recovery`` is solved from it, warm-started along the rest of the stored branch and along
the grid's taut path, and each result is verified as the broken-motor trajectory it is: the post-strike speed rule
(``Vehicle.speed_limit``: full braking down to ``kappa v_max`` from a faster strike), clearance against every
obstacle and moving obstacle at its own time, the goal, and no second crossing of the rope plane.

``status`` follows the certificate, never the solver: ``optimal`` (verified, the solver converged),
``seed_only`` (verified, the solver stopped short: feasible, not minimum-time), ``escape`` (no verified plan to
the goal: a verified broken-motor escape to hover instead, which keeps to the goal's side of the plane unless
that is impossible, and the reason says so) or ``no_solution`` (nothing verified: no trajectory). The solver's
own status is reported beside it, as such.

The clearance required is the plan's margin, or half the measured state's clearance when that is smaller (a
drone already closer than the margin cannot be given it back at once; the certificate says what was required).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from kinopt.core.certificate import Certificate
from kinopt.core.errors import NoSolutionFound
from kinopt.core.geometry.grid import OccupancyGrid
from kinopt.core.planners.escape import EscapeOptions, EscapePlanner
from kinopt.core.problem import PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.termination import Termination
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import Array
from kinopt.core.verify import Verifier
from kinopt.ocp.contingency import ContingencyPlan
from kinopt.ocp.options import OCPOptions
from kinopt.ocp.recovery import RecoveryOCP
from kinopt.ocp.warm_start import guide_warm_start

log = logging.getLogger(__name__)

DEFAULT_BUDGET_S = 10.0  # a re-solve with no termination of its own stops after this long [s]
# The stored branch leads the warm starts when the measured state is this close to it [m]; else the taut path.
NEAR_BRANCH_M = 0.25
RecoverySource = Literal["stored", "resolved", "escape", "none"]


@dataclass(frozen=True)
class Recovery:
    """The plan after a strike with motor sign ``sign``. ``source``: ``stored`` (the branch as planned),
    ``resolved`` (the recovery OCP from the measured state), ``escape`` or ``none``; ``status`` follows the
    certificate (module docstring), ``reason`` says why it is not ``optimal``; ``trajectory`` (times from 0 at
    the strike) and ``certificate`` are None only with ``no_solution``. ``solver_status``: the OCP's own last
    status (``stored`` for a stored branch); ``brake_s`` [s]: how long the drone must brake at full deceleration
    to come down to the broken bound; ``required_clearance_m``: the clearance the certificate demanded [m]."""

    sign: int
    source: RecoverySource
    status: PlanStatus
    reason: str
    trajectory: Trajectory | None
    certificate: Certificate | None
    solver_status: str
    solve_time_s: float
    iterations: int = 0
    brake_s: float = 0.0
    required_clearance_m: float = 0.0


def recover(
    problem: PlanningProblem,
    plan: ContingencyPlan,
    sign: int,
    measured_state: Array | None = None,
    measured_time_s: float | None = None,
    termination: Termination | None = None,
    ocp: OCPOptions | None = None,
) -> Recovery:
    """The broken-motor plan after a strike with motor sign ``sign`` (+1 or -1): the stored branch without a
    measured state, else :func:`resolve_branch` from it (and the strike's time on the nominal plan's clock,
    default the planned crossing)."""
    if sign not in (1, -1):
        raise ValueError("sign must be +1 or -1")
    branch = plan.branch(sign)
    if measured_state is None:
        cert = branch.certificate
        status = PlanStatus.OPTIMAL if cert.passed else PlanStatus.NO_SOLUTION
        return Recovery(
            sign, "stored", status, cert.reason, branch.trajectory, cert, "stored", 0.0,
            required_clearance_m=cert.required_clearance_m,
        )  # fmt: skip
    return resolve_branch(
        problem,
        branch.trajectory,
        plan.crossing_time_s,
        sign,
        measured_state,
        measured_time_s,
        termination,
        ocp,
    )


def _required_clearance(problem: PlanningProblem, state: Array, t: float, margin: float) -> float:
    clear = float(problem.body_clearance(state, t))
    return float(min(margin, 0.5 * max(clear, 0.0)))


def _rest_warm_starts(
    problem: PlanningProblem, branch: Trajectory, offset: float, start: Array, sign: int, measured: Array
) -> list[tuple[str, Trajectory]]:
    """Phase R's warm starts from ``start`` (the end of the braking warm start): the rest of the stored branch
    after ``offset`` [s] and the grid's taut path at the broken bound; the branch first when the measured state
    is near it."""
    vehicle = problem.vehicle
    kb = vehicle.speed_max(sign)
    x = np.asarray(start, dtype=float).copy()
    x[5] = float(np.clip(x[5], -kb, kb))
    slow = dataclasses.replace(vehicle, bounds=dataclasses.replace(vehicle.bounds, speed_max=kb))
    from_x = dataclasses.replace(problem.starting_at(x), vehicle=slow)
    path = OccupancyGrid.shared(problem.scene, vehicle.body.inner_radius).shortest_path(
        x[:3], problem.goal.center_array
    )
    if path is None:
        path = np.stack([x[:3], problem.goal.center_array])
    guide = dataclasses.replace(guide_warm_start(from_x, path), sign=sign)
    offset = min(max(offset, 0.0), 0.9 * branch.duration)
    t = np.linspace(offset, branch.duration, max(len(branch.times), 8))
    states = branch.state_at(t)
    near = float(np.linalg.norm(states[0, :3] - measured[:3])) <= NEAR_BRANCH_M
    states[0] = x
    rest = Trajectory(t - offset, states, branch.control_at(t), ControlHold.LINEAR, sign=sign)
    starts = [("stored branch", rest), ("taut path", guide)]
    return starts if near else starts[::-1]


def resolve_branch(
    problem: PlanningProblem,
    branch: Trajectory,
    crossing_time_s: float,
    sign: int,
    measured_state: Array,
    measured_time_s: float | None = None,
    termination: Termination | None = None,
    ocp: OCPOptions | None = None,
) -> Recovery:
    """The broken-motor minimum-time plan from a measured state (module docstring).

    ``branch``: the stored branch (times from 0 at the planned crossing, ``crossing_time_s`` on the nominal
    plan's clock); ``measured_time_s``: the strike's scene time (default: the planned crossing). The re-solve
    poses the moving obstacles from there (the scene shifted by it) and its trajectory, times from 0 at the
    strike, is verified against the unshifted scene from that time. Raises ``InvalidRequestError`` (field
    ``start...``) for a measured state outside the room, in collision or beyond the intact bounds."""
    if sign not in (1, -1):
        raise ValueError("sign must be +1 or -1")
    x = np.asarray(measured_state, dtype=float).reshape(6)
    t_strike = crossing_time_s if measured_time_s is None else float(measured_time_s)
    sub = problem.starting_at(x)
    if problem.scene.moving:
        sub = dataclasses.replace(sub, scene=problem.scene.shifted(t_strike))
    sub.validate()
    ocp = ocp or OCPOptions()
    term = termination or Termination.after(DEFAULT_BUDGET_S)
    required = _required_clearance(problem, x, t_strike, ocp.clearance_margin_m)
    verifier = Verifier(problem, required_clearance_m=required)
    rocp = RecoveryOCP(sub, sign, ocp, required)
    brake = rocp.brake_warm_start()
    offset = 0.0 if measured_time_s is None else measured_time_s - crossing_time_s
    reasons: list[str] = []
    solver_status, solve_time, iterations = "not run", 0.0, 0
    back = problem.knocked_back_m(x)
    if back > 0.0:  # no plan to the goal keeps off the plane from here (the verifier would fail each): escape
        reasons.append(
            f"the measured state lies {back:.3f} m behind the rope plane (knocked back across it): every plan "
            "to the goal would meet the plane again"
        )
    starts = [] if back > 0.0 else _rest_warm_starts(problem, branch, offset, brake.states[-1], sign, x)
    for name, rest in starts:
        if term.should_stop():
            reasons.append("stopped before every warm start was tried")
            break
        res = rocp.solve(brake, rest, term)
        solver_status, iterations = res.solver_status, iterations + res.iterations
        solve_time += res.solve_time_s
        cert = verifier.verify(res.trajectory, start=x, t0=t_strike, keep_goal_side=True)
        log.info("recovery from the %s: %s, %s", name, res.solver_status, cert.reason or "verified")
        if cert.passed:
            status = PlanStatus.OPTIMAL if res.success else PlanStatus.SEED_ONLY
            why = "" if res.success else f"verified, but the solver stopped short ({res.solver_status})"
            return Recovery(
                sign, "resolved", status, why, res.trajectory, cert, solver_status, solve_time,
                iterations, rocp.brake_s, required,
            )  # fmt: skip
        reasons.append(f"from the {name}: {res.solver_status}, {cert.reason}")
    return _escape(problem, sub, sign, x, t_strike, required, verifier, term, reasons, rocp.brake_s) or Recovery(
        sign, "none", PlanStatus.NO_SOLUTION, "no verified recovery or escape: " + "; ".join(reasons), None, None,
        solver_status, solve_time, iterations, rocp.brake_s, required,
    )  # fmt: skip


def _escape(
    problem: PlanningProblem,
    sub: PlanningProblem,
    sign: int,
    x: Array,
    t_strike: float,
    required: float,
    verifier: Verifier,
    term: Termination,
    reasons: list[str],
    brake_s: float,
) -> Recovery | None:
    """The best safe fallback: a broken-motor escape to hover, verified; one that keeps to the goal's side of the
    plane if there is one, else one that does not (the reason says so); None when neither verifies."""
    broken = dataclasses.replace(sub, vehicle=dataclasses.replace(sub.vehicle, mode_sign=sign))
    planner = EscapePlanner(EscapeOptions(clearance_margin_m=required))
    for keep in (True, False):
        try:
            traj = planner.solve(
                broken, term, np.random.default_rng(0), max(brake_s, 1.0), t0=0.0, keep_goal_side=keep
            )
        except NoSolutionFound:
            continue
        traj = dataclasses.replace(traj, sign=sign)
        cert = verifier.verify(traj, start=x, t0=t_strike, require_goal=False, keep_goal_side=keep)
        if not cert.passed:
            reasons.append(f"escape: {cert.reason}")
            continue
        why = "no verified recovery to the goal (" + "; ".join(reasons) + "): escaped to hover"
        if not keep:
            why += ", crossing the rope plane again (no escape keeps off it from this state)"
        return Recovery(
            sign, "escape", PlanStatus.ESCAPE, why, traj, cert, "escape", 0.0, 0, brake_s, required
        )
    return None
