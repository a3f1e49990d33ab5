"""Work done in the planning worker processes: run one task (``service.tasks``), all as plain JSON-able data.

Planning is CPU-bound; the server hands a task to a worker process (``service.executor``) and receives the
outcome. The cancel flag and the progress sink come from the executor, the settings (``replan_warm_up``) too:
this module reads no environment.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import uuid
from typing import assert_never

from kinopt.core.errors import ErrorCode, ErrorDetail, KinoptError
from kinopt.core.progress import ProgressSink
from kinopt.core.termination import CancelFlag
from kinopt.ocp.cache import CacheStats, configure_nlp_cache, nlp_cache_stats
from kinopt.planning.format import PlanRequestModel, response_model, to_problem
from kinopt.planning.pipeline import plan
from kinopt.planning.replan import warm_up as warm_up_replans
from kinopt.planning.resources import ResourceLimits, within_limits
from kinopt.service.replanning import current_plan, run_replan
from kinopt.service.strike import resolve_answer
from kinopt.service.tasks import PlanTask, ReplanTask, StrikeTask, Task, TaskOutcome

log = logging.getLogger(__name__)

_CANCELLED_BEFORE = ErrorDetail(ErrorCode.CANCELLED, "cancelled before it started")


def warm_up(nlp_cache_entries: int | None = None, nlp_cache_bytes: int | None = None) -> None:
    """Import the heavy modules (casadi, fcl) once per worker process, before the first request, and bound its
    NLP cache (``ocp.cache``; None keeps the library's bound)."""
    import casadi  # noqa: F401
    import fcl  # noqa: F401

    stats = nlp_cache_stats()
    configure_nlp_cache(nlp_cache_entries or stats.max_entries, nlp_cache_bytes or stats.max_bytes)


def cache_stats() -> CacheStats:
    """This process's NLP cache (entries, estimated bytes, hits, misses, evictions), for ``/metrics``."""
    return nlp_cache_stats()


def run_task(
    task: Task, cancel: CancelFlag, progress: ProgressSink | None, limits: ResourceLimits | None = None
) -> TaskOutcome:
    """Run one task: plan a request (already schema-checked by the server, checked again here), replan along a
    stored plan (``service.replanning``) or re-solve after a strike (``service.strike``). ``limits``: the
    server's resource limits (``planning.resources``; None: the library's). Never raises: bad input (a request
    over the limits too) is a 422 outcome naming the field, a bug a 500."""
    t0 = time.perf_counter()
    if cancel.is_set():
        return TaskOutcome(None, _CANCELLED_BEFORE, 499, 0.0, cancelled=True)
    try:
        match task:
            case PlanTask(request=request):
                problem, options = to_problem(PlanRequestModel.model_validate(request))
                if limits is not None:
                    options = within_limits(dataclasses.replace(options, resources=limits), limits)
                result = plan(problem, options, cancel=cancel, progress=progress)
                response = response_model(result).model_dump(mode="json")
            case ReplanTask():
                response = run_replan(task, limits)
            case StrikeTask(plan_id=plan_id, plan_request=request, plan_result=result_, strike=strike):
                response = resolve_answer(plan_id, request, result_, strike)
            case _:
                assert_never(task)
    except KinoptError as exc:
        return TaskOutcome(None, exc.detail, 422, time.perf_counter() - t0)
    except Exception:  # a bug, not bad input: log it, answer a typed error rather than a dead worker
        # the client gets a reference to this log line, not the exception (its text may be huge or internal)
        ref = uuid.uuid4().hex[:12]
        log.exception("task failed (error reference %s)", ref, extra={"error_ref": ref})
        err = ErrorDetail(ErrorCode.INTERNAL, f"internal error (reference {ref}); details in the server log")
        return TaskOutcome(None, err, 500, time.perf_counter() - t0)
    return TaskOutcome(response, None, 200, time.perf_counter() - t0, cancelled=cancel.is_set())


def after_task(task: Task, outcome: TaskOutcome, replan_warm_up: bool = True) -> float | None:
    """Idle-time work once the answer has been sent: after a plan among moving obstacles, build (in this
    process's cache) the NLP its replans will use, by replanning once at its start with a generous deadline
    (``planning.replan.warm_up``), so that the flight's first replan meets its start delay. Returns the time it
    took [s], or None when there was nothing to do. Off with ``replan_warm_up=False`` (``Settings``, passed
    down by the executor). Never raises: a failure here is logged and costs only the first replan's latency."""
    if not replan_warm_up or not isinstance(task, PlanTask):
        return None
    request, response = task.request, outcome.response
    if response is None or response.get("trajectory") is None:
        return None
    if not (request.get("scene") or {}).get("moving_obstacles"):
        return None
    try:
        _, options = to_problem(PlanRequestModel.model_validate(request))
        took = warm_up_replans(current_plan(request, response), options)
    except Exception:  # idle-time optimisation only
        log.exception("replan warm-up failed")
        return None
    log.info("replans warmed up in %.2f s", took)
    return took
