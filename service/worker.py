"""Work done in the planning worker processes: parse, plan, answer, all as plain JSON-able data.

Planning is CPU-bound; the server hands the request dict to a worker process (``service.executor``) and
receives the outcome. The cancel flag and the progress sink come from the executor.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

from kinopt.core.errors import KinoptError
from kinopt.core.progress import ProgressSink
from kinopt.core.termination import CancelFlag
from kinopt.planning.format import PlanRequestModel, response_model, to_problem
from kinopt.planning.pipeline import plan
from kinopt.planning.replan import warm_up as warm_up_replans
from kinopt.service.executor import TaskOutcome
from kinopt.service.replanning import REPLAN_TASK, current_plan, run_replan

log = logging.getLogger(__name__)


def warm_up() -> None:
    """Import the heavy modules (casadi, fcl) once per worker process, before the first request."""
    import casadi  # noqa: F401
    import fcl  # noqa: F401


def run_task(request: dict[str, Any], cancel: CancelFlag, progress: ProgressSink | None) -> TaskOutcome:
    """Plan one request (already schema-checked by the server, checked again here), or run a replan task
    (``service.replanning``)."""
    t0 = time.perf_counter()
    try:
        if cancel.is_set():
            err = {"code": "cancelled", "message": "cancelled before it started", "field": None}
            return TaskOutcome(None, err, 499, 0.0, cancelled=True)
        if request.get("task") == REPLAN_TASK:
            return TaskOutcome(run_replan(request), None, 200, time.perf_counter() - t0)
        req = PlanRequestModel.model_validate(request)
        problem, options = to_problem(req)
        result = plan(problem, options, cancel=cancel, progress=progress)
    except KinoptError as exc:
        return TaskOutcome(None, exc.to_dict(), 422, time.perf_counter() - t0)
    except Exception as exc:  # a bug, not bad input: log it, answer a typed error rather than a dead worker
        log.exception("planning failed")
        err = {"code": "internal_error", "message": f"{type(exc).__name__}: {exc}", "field": None}
        return TaskOutcome(None, err, 500, time.perf_counter() - t0)
    response = response_model(result).model_dump(mode="json")
    return TaskOutcome(response, None, 200, time.perf_counter() - t0, cancelled=cancel.is_set())


def after_task(request: dict[str, Any], outcome: TaskOutcome) -> float | None:
    """Idle-time work once the answer has been sent: after a plan among moving obstacles, build (in this
    process's cache) the NLP its replans will use, by replanning once at its start with a generous deadline
    (``planning.replan.warm_up``), so that the flight's first replan meets its start delay. Returns the time it took
    [s], or None when there was nothing to do. Off with ``KINOPT_REPLAN_WARM_UP=0``. Never raises: a failure
    here is logged and costs only the first replan's latency."""
    if os.environ.get("KINOPT_REPLAN_WARM_UP", "1").lower() in ("0", "false", "no"):
        return None
    response = outcome.response
    if response is None or request.get("task") == REPLAN_TASK or response.get("trajectory") is None:
        return None
    if not (request.get("scene") or {}).get("moving_obstacles"):
        return None
    try:
        req = PlanRequestModel.model_validate(request)
        _, options = to_problem(req)
        took = warm_up_replans(current_plan(request, response), options)
    except Exception:  # idle-time optimisation only
        log.exception("replan warm-up failed")
        return None
    log.info("replans warmed up in %.2f s", took)
    return took
