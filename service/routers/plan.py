"""``POST /v1/plan``: a synchronous plan, waiting in the same queue as the jobs."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Body

from kinopt.planning.format import PlanRequestModel, PlanResponseModel
from kinopt.service.deps import ManagerDep, SettingsDep
from kinopt.service.errors import outcome_response
from kinopt.service.limits import check_limits
from kinopt.service.routers.openapi import ERRORS, PLAN_EXAMPLES, TIMEOUT
from kinopt.service.tasks import PlanTask

router = APIRouter(tags=["planning"])


@router.post(
    "/v1/plan",
    operation_id="plan",
    response_model=PlanResponseModel,
    responses={**ERRORS, **TIMEOUT},
)
async def plan(
    request: Annotated[PlanRequestModel, Body(openapi_examples=PLAN_EXAMPLES)],
    settings: SettingsDep,
    manager: ManagerDep,
) -> Any:
    """Plan synchronously (budget capped by ``KINOPT_MAX_SYNC_BUDGET_S``); waits in the same queue as jobs."""
    # In a thread: the limits read and convert the request's assets (seconds for a large mesh).
    await asyncio.to_thread(check_limits, request, settings, settings.max_sync_budget_s, "synchronous plans")
    task = PlanTask(request.model_dump(mode="json"))
    return outcome_response(await manager.run_sync(task, request.options.budget_s))
