"""``/v1/plans/{plan_id}``: replan along a stored plan, answer a rope strike. A plan id is a job id (or an earlier
replan's ``plan_id``); both go through the job manager's queue to a planning worker."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter

from kinopt.core.errors import ErrorDetail
from kinopt.service.deps import ManagerDep, SettingsDep
from kinopt.service.errors import ServiceError, ServiceErrorCode, outcome_response
from kinopt.service.limits import check_replan_limits, check_strike_limits
from kinopt.service.models import (
    ErrorResponse,
    ReplanRequestModel,
    ReplanResponseModel,
    StrikeRequest,
    StrikeResponse,
)
from kinopt.service.routers.openapi import ERRORS, JOB_ERRORS, TIMEOUT
from kinopt.service.strike import NoContingency, stored_answer
from kinopt.service.tasks import ReplanTask, StrikeTask

router = APIRouter(tags=["planning"])


def _no_contingency(message: str) -> ServiceError:
    return ServiceError(409, ErrorDetail(ServiceErrorCode.NO_CONTINGENCY, message, "plan_id"))


@router.post(
    "/v1/plans/{plan_id}/strike",
    operation_id="strike",
    response_model=StrikeResponse,
    responses={
        **JOB_ERRORS,
        409: {
            "model": ErrorResponse,
            "description": "the plan has no verified contingency branches (``no_contingency``), or is still "
            "queued or running (``job_not_finished``)",
        },
        # a re-solve (with a state) waits in the plans' queue and runs in a worker, like a synchronous plan
        429: ERRORS[429],
        503: ERRORS[503],
        **TIMEOUT,
    },
)
async def strike(plan_id: str, body: StrikeRequest, settings: SettingsDep, manager: ManagerDep) -> Any:
    """A rope struck: the stored branch for the motor ``sign`` at once, or, given the measured ``state``, the
    broken-motor plan re-solved from it (in a worker process, queued with the plans: 429 when the queue is
    full) and verified. The plan id is the job id of a contingency plan (``options.contingency``)."""
    rec = await manager.job(plan_id)
    if not rec.state.terminal:  # as the setpoints say it: the plan is not there yet, not missing its branches
        message = f"job {plan_id} is {rec.state}: strike once it has succeeded"
        raise ServiceError(409, ErrorDetail(ServiceErrorCode.JOB_NOT_FINISHED, message, "plan_id"))
    if rec.result is None:
        raise _no_contingency("the plan has no result (it did not succeed)")
    try:
        stored = stored_answer(plan_id, rec.result, body.sign)  # also refuses early when there is no branch
    except NoContingency as exc:
        raise _no_contingency(str(exc)) from None
    if body.state is None:
        return stored
    # Before it is queued (service.limits), in a thread: it converts the plan's assets.
    await asyncio.to_thread(check_strike_limits, rec.full_request(), body, settings)
    task = StrikeTask(plan_id, rec.full_request(), rec.result, body.model_dump(mode="json"))
    # A re-solve is one OCP from a warm start: bounded like a synchronous plan.
    outcome = await manager.run_sync(task, settings.max_sync_budget_s)
    if outcome.response is None:
        return outcome_response(outcome)
    return StrikeResponse.model_validate(outcome.response)


@router.post(
    "/v1/plans/{plan_id}/replan",
    operation_id="replan",
    response_model=ReplanResponseModel,
    responses={
        **ERRORS,
        404: {"model": ErrorResponse, "description": "no such plan"},
        409: {"model": ErrorResponse, "description": "the plan has no trajectory to replan from"},
        **TIMEOUT,
    },
)
async def replan(plan_id: str, body: ReplanRequestModel, settings: SettingsDep, manager: ManagerDep) -> Any:
    """Replan on the fly: from the state predicted ``start_delay_s`` ahead along the plan ``plan_id`` (a job
    id or an earlier replan's ``plan_id``), which the drone keeps flying meanwhile, with the updated
    obstacle predictions, within ``deadline_s``. Without a plan to the goal by then the answer is a verified
    escape motion (status ``escape``). The new plan is stored (a finished job): replan from its id next."""
    rec = await manager.job(plan_id)
    result = rec.result
    if result is None or result.get("trajectory") is None:
        message = "the plan has no trajectory to replan from"
        raise ServiceError(409, ErrorDetail(ServiceErrorCode.NO_TRAJECTORY, message, "plan_id"))
    # Before it is queued (service.limits), in a thread: it converts the plan's assets.
    await asyncio.to_thread(check_replan_limits, rec.full_request(), result, body, settings)
    budget = body.deadline_s if body.deadline_s is not None else body.start_delay_s
    outcome = await manager.run_sync(
        ReplanTask(rec.full_request(), result, body.model_dump(mode="json")), budget
    )
    if outcome.response is None:
        return outcome_response(outcome)
    out = outcome.response
    plan = out["replan"]["plan"]
    new = await manager.create_finished(out["request"], budget, str(out["status"]), plan)
    return ReplanResponseModel.model_validate({**out["replan"], "plan_id": new.id, "parent_id": plan_id})
