"""OMPL adapter: the same problem for OMPL's control planners (PyPI wheel ``ompl`` 2.0.1, nanobind bindings).

Same model (``core.vehicle.dynamics``' six equations, written out for one state), same RK4 propagation step
(0.1 s) and control durations (3-10 steps), same validity (pitch and speed bounds, sphere body clearance
against the analytic signed distances of ``core.geometry.scene``, no extra margin) and the same goal region (ball, and
speed/attitude bounds when the goal has them). The state space is ``RealVectorStateSpace(6)`` (positions in
the room shrunk by the body radius, yaw wrapped into [-pi, pi] by the propagator, pitch and speed within their
bounds); the controls a ``RealVectorControlSpace(3)`` box.

Planners: ``control::RRT``, ``control::KPIECE1`` (default projection of the real-vector space) and
``control::EST``. The 2.0.1 wheel defines no Python constructor for ``control::SST`` or ``control::PDST``
(``TypeError: no constructor defined``), so they cannot be run from Python; :data:`UNAVAILABLE` says so.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from kinopt.core.problem import PlanningProblem
from kinopt.core.trajectory import ControlHold, Trajectory

PLANNERS = ("RRT", "KPIECE1", "EST")
UNAVAILABLE = {
    "SST": "no Python constructor in the ompl 2.0.1 wheel",
    "PDST": "no Python constructor in the ompl 2.0.1 wheel",
}
STEP_S = 0.1


@dataclass(frozen=True)
class OmplResult:
    """solved: an exact solution within the budget; time_s: wall time of ``solve`` [s]; nodes: tree size;
    trajectory: the solution path as a zero-order-hold trajectory (None when not solved)."""

    planner: str
    solved: bool
    time_s: float
    nodes: int
    trajectory: Trajectory | None


def _rk4(x: list[float], u: list[float], h: float) -> list[float]:
    """One RK4 step of the intact model for one state (plain floats: OMPL calls this once per step)."""

    def f(s: list[float]) -> list[float]:
        ct = math.cos(s[4])
        return [
            s[5] * math.cos(s[3]) * ct,
            s[5] * math.sin(s[3]) * ct,
            s[5] * math.sin(s[4]),
            u[0],
            u[1],
            u[2],
        ]

    k1 = f(x)
    k2 = f([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)])
    k3 = f([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)])
    k4 = f([a + h * b for a, b in zip(x, k3, strict=True)])
    return [a + h / 6.0 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4, strict=True)]


def solve(
    problem: PlanningProblem, planner: str, seed: int, budget_s: float, step_s: float = STEP_S
) -> OmplResult:
    """Run one OMPL control planner on ``problem`` until its first exact solution or ``budget_s``."""
    from ompl import base as ob
    from ompl import control as oc
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(int(seed) + 1)  # OMPL treats 0 as "no seed"
    veh, goal, room = problem.vehicle, problem.goal, problem.scene.room
    b = veh.bounds
    r = veh.body.bounding_radius
    lo = [*(room.lo_array + r), -math.pi, -b.theta_max, -b.speed_max]
    hi = [*(room.hi_array - r), math.pi, b.theta_max, b.speed_max]
    space = ob.RealVectorStateSpace(6)
    sb = ob.RealVectorBounds(6)
    for i in range(6):
        sb.setLow(i, float(lo[i]))
        sb.setHigh(i, float(hi[i]))
    space.setBounds(sb)
    cspace = oc.RealVectorControlSpace(space, 3)
    cb = ob.RealVectorBounds(3)
    for i, m in enumerate(b.control_max):
        cb.setLow(i, -float(m))
        cb.setHigh(i, float(m))
    cspace.setBounds(cb)
    ss = oc.SimpleSetup(cspace)

    def valid(s: object) -> bool:
        x = np.array([s[i] for i in range(6)])  # type: ignore[index]
        if abs(x[4]) > b.theta_max or abs(x[5]) > b.speed_max:
            return False
        return bool(problem.body_clearance(x) >= 0.0)

    def propagate(s: object, c: object, duration: float, out: object) -> None:
        x = [s[i] for i in range(6)]  # type: ignore[index]
        u = [c[i] for i in range(3)]  # type: ignore[index]
        n = max(1, round(duration / step_s))
        for _ in range(n):
            x = _rk4(x, u, duration / n)
        x[3] = (x[3] + math.pi) % (2 * math.pi) - math.pi
        for i in range(6):
            out[i] = x[i]  # type: ignore[index]

    ss.setStateValidityChecker(valid)
    ss.setStatePropagator(propagate)
    si = ss.getSpaceInformation()
    si.setPropagationStepSize(step_s)
    si.setMinMaxControlDuration(3, 10)

    class _Goal(ob.GoalRegion):
        def __init__(self, si: object) -> None:
            super().__init__(si)
            self.setThreshold(1e-12)

        def distanceGoal(self, s: object) -> float:  # noqa: N802 (OMPL's name)
            x = np.array([s[i] for i in range(6)])  # type: ignore[index]
            return float(goal.position_error(x) + goal.speed_error(x) + goal.attitude_error(x))

    start = space.allocState()
    for i, v in enumerate(problem.start):
        start[i] = float(v)
    ss.setStartState(start)
    ss.setGoal(_Goal(si))
    cls = {"RRT": oc.RRT, "KPIECE1": oc.KPIECE1, "EST": oc.EST}[planner]
    ss.setPlanner(cls(si))
    ss.setup()
    t0 = time.perf_counter()
    ss.solve(float(budget_s))
    elapsed = time.perf_counter() - t0
    pd = ob.PlannerData(si)
    ss.getPlannerData(pd)
    nodes = int(pd.numVertices())
    if not ss.haveExactSolutionPath():
        return OmplResult(planner, False, elapsed, nodes, None)
    path = ss.getSolutionPath()
    n = path.getStateCount()
    states = np.array([[path.getState(k)[i] for i in range(6)] for k in range(n)])
    controls = np.array([[path.getControl(k)[i] for i in range(3)] for k in range(n - 1)])
    durations = np.array([path.getControlDuration(k) for k in range(n - 1)])
    times = np.concatenate([[0.0], np.cumsum(durations)])
    traj = Trajectory(times, states, np.vstack([controls, controls[-1:]]), ControlHold.ZERO_ORDER)
    return OmplResult(planner, True, elapsed, nodes, traj)
