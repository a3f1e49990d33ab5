"""The library API behind the front door (``kinopt.plan``, ``replan``, ``simulate``): thin entry points over the
planning layer that also take a plan request (a file path, a mapping or a request model) where a problem goes."""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from typing import Any

from kinopt.core.problem import PlanningProblem
from kinopt.core.progress import ProgressSink
from kinopt.core.termination import CancelFlag
from kinopt.planning.format import PlanRequestModel, load_request
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan as run
from kinopt.planning.replan import CurrentPlan, ReplanRequest, ReplanResult, current_plan
from kinopt.planning.replan import replan as _replan
from kinopt.planning.result import PlanResult
from kinopt.planning.simulation import Deviation, SimulationOptions, SimulationResult
from kinopt.planning.simulation import simulate as _simulate

RequestLike = str | PathLike[str] | Mapping[str, Any] | PlanRequestModel


def _problem(
    problem_or_request: PlanningProblem | RequestLike, options: PlanOptions | None
) -> tuple[PlanningProblem, PlanOptions]:
    if isinstance(problem_or_request, PlanningProblem):
        return problem_or_request, options or PlanOptions()
    problem, from_request = load_request(problem_or_request)
    return problem, options or from_request


def plan(
    problem_or_request: PlanningProblem | RequestLike,
    options: PlanOptions | None = None,
    *,
    cancel: CancelFlag | None = None,
    progress: ProgressSink | None = None,
) -> PlanResult:
    """Plan a minimum-time trajectory and verify it.

    ``problem_or_request``: a :class:`PlanningProblem`, or a plan request (a JSON file's path, its content as a
    mapping, or a ``PlanRequestModel``). ``options``: the plan options (default: the request's own, or the
    defaults for a problem). ``cancel``: a flag polled by every stage; ``progress``: receives the stage events.
    Raises :class:`~kinopt.core.errors.InvalidRequestError` (naming the field) for a request that cannot be
    planned as posed; every other outcome is a status of the result."""
    problem, opts = _problem(problem_or_request, options)
    return run(problem, opts, cancel=cancel, progress=progress)


def replan(
    current: CurrentPlan | tuple[PlanningProblem, PlanResult],
    request: ReplanRequest,
    options: PlanOptions | None = None,
    *,
    cancel: CancelFlag | None = None,
) -> ReplanResult:
    """Replan on the fly from the state predicted ``request.start_delay_s`` ahead along the plan being flown.

    ``current``: the plan being flown (a :class:`CurrentPlan`, or the ``(problem, result)`` of a first plan);
    ``request``: now, the measured state and the updated obstacle predictions. The answer's ``current`` is the
    next replan's plan."""
    if not isinstance(current, CurrentPlan):
        problem, result = current
        current = current_plan(problem, result, options)
    return _replan(current, request, options, cancel)


def simulate(
    problem_or_request: PlanningProblem | RequestLike,
    deviations: tuple[Deviation, ...] = (),
    options: PlanOptions | None = None,
    sim: SimulationOptions | None = None,
) -> SimulationResult:
    """Plan, then fly the plan in closed loop through obstacle ``deviations``, replanning on each, and re-check
    the flown motion against the true obstacles (``kinopt simulate``)."""
    problem, opts = _problem(problem_or_request, options)
    return _simulate(problem, deviations, opts, sim)
