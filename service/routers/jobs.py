"""``/v1/jobs``: submit, list, get and cancel asynchronous plans; follow their events (SSE); view them."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Body, Header, Query, Response
from fastapi.responses import HTMLResponse, StreamingResponse

from kinopt.planning.format import PlanRequestModel
from kinopt.service.deps import ManagerDep, SettingsDep
from kinopt.service.job import STATE_EVENT, JobState
from kinopt.service.jobs import JobManager
from kinopt.service.limits import check_limits, validate_problem
from kinopt.service.models import (
    ErrorResponse,
    JobEventModel,
    JobModel,
    JobPageModel,
    job_event_model,
    job_model,
    job_summary_model,
)
from kinopt.service.routers.openapi import ERRORS, JOB_ERRORS, PLAN_EXAMPLES, TEXT_ROUTE_ERRORS

router = APIRouter(tags=["jobs"])

SSE_KEEPALIVE_S = 15.0


@router.post(
    "/v1/jobs", operation_id="submit_job", status_code=202, response_model=JobModel, responses=ERRORS
)
async def submit_job(
    response: Response,
    request: Annotated[PlanRequestModel, Body(openapi_examples=PLAN_EXAMPLES)],
    settings: SettingsDep,
    manager: ManagerDep,
) -> JobModel:
    """Accept a plan as a job: 202 with its Location. The job is stored before this answers."""
    check_limits(request, settings, settings.max_job_budget_s, "jobs")
    # The planner's own checks now, so that a job that cannot be planned is a 422 rather than an accepted job
    # that fails; in a thread: they build the scene's collision objects.
    await asyncio.to_thread(validate_problem, request)
    rec = manager.submit_job(request.model_dump(mode="json"), request.options.budget_s)
    response.headers["Location"] = f"/v1/jobs/{rec.id}"
    return job_model(rec)


@router.get(
    "/v1/jobs",
    operation_id="list_jobs",
    response_model=JobPageModel,
    responses={401: ERRORS[401], 422: ERRORS[422]},
)
async def list_jobs(
    manager: ManagerDep,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
    cursor: Annotated[
        str | None, Query(pattern=r"^[0-9]{1,18}$", description="next_cursor of the previous page")
    ] = None,
    state: JobState | None = None,
) -> JobPageModel:
    """Jobs newest first, ``limit`` per page."""
    recs = manager.store.list_jobs(limit + 1, int(cursor) if cursor else None, state)
    more = len(recs) > limit
    recs = recs[:limit]
    return JobPageModel(
        items=[job_summary_model(r) for r in recs],
        next_cursor=str(recs[-1].seq) if more and recs else None,
    )


@router.get("/v1/jobs/{job_id}", operation_id="get_job", response_model=JobModel, responses=JOB_ERRORS)
async def get_job(job_id: str, manager: ManagerDep) -> JobModel:
    return job_model(manager.job(job_id))


@router.delete(
    "/v1/jobs/{job_id}",
    operation_id="cancel_job",
    response_model=JobModel,
    responses={
        **JOB_ERRORS,
        409: {"model": ErrorResponse, "description": "the job already succeeded or failed"},
    },
)
async def cancel_job(job_id: str, manager: ManagerDep) -> JobModel:
    """Cancel: answers once the planner has stopped (within ``KINOPT_CANCEL_GRACE_S``, else its worker is
    killed). State ``cancelled``, or what it reached first if it finished meanwhile."""
    return job_model(await manager.cancel_job(job_id))


def _sse(ev: JobEventModel) -> bytes:
    return f"id: {ev.seq}\nevent: {ev.kind}\ndata: {ev.model_dump_json()}\n\n".encode()


async def _event_stream(manager: JobManager, job_id: str, after: int) -> AsyncIterator[bytes]:
    """The job's events after seq ``after``, then each new one as it is stored, until the event announcing a
    terminal state (or the server stops); a comment line now and then keeps idle proxies from closing it."""
    seen = after
    last_sent = time.monotonic()
    async with manager.subscribe(job_id) as ev:
        while True:
            for rec in manager.store.events(job_id, seen):
                seen = rec.seq
                yield _sse(job_event_model(rec))
                last_sent = time.monotonic()
                if rec.kind == STATE_EVENT and JobState(rec.data["state"]).terminal:
                    return
            if manager.stopping:
                return
            if time.monotonic() - last_sent >= SSE_KEEPALIVE_S:
                yield b": keep-alive\n\n"
                last_sent = time.monotonic()
            await manager.wait_for(ev, 1.0)


@router.get(
    "/v1/jobs/{job_id}/events",
    operation_id="job_events",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "server-sent events, data: JobEventModel",
        },
        **TEXT_ROUTE_ERRORS,
    },
)
async def job_events(
    job_id: str,
    manager: ManagerDep,
    after: Annotated[int, Query(ge=0, le=2**62, description="only events after this seq")] = 0,
    last_event_id: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> StreamingResponse:
    """The job's event log as it grows; the stream ends after the event announcing a terminal state.
    Reconnect with ``Last-Event-ID`` (or ``after``) to resume."""
    manager.job(job_id)  # 404 before the stream starts
    start = int(last_event_id) if last_event_id and last_event_id.isdigit() else after
    return StreamingResponse(
        _event_stream(manager, job_id, start),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


@router.get(
    "/v1/jobs/{job_id}/view",
    operation_id="view_job",
    response_class=HTMLResponse,
    responses={
        200: {"content": {"text/html": {}}, "description": "self-contained 3-D viewer"},
        **TEXT_ROUTE_ERRORS,
    },
)
async def view_job(job_id: str, manager: ManagerDep) -> HTMLResponse:
    """An interactive 3-D page of the scene, seed and trajectory with a time slider (nothing fetched)."""
    from kinopt.service.viewer import render_html  # plotly: loaded on the first view only

    job = job_model(manager.job(job_id))
    title = f"kinopt job {job.id}: {job.state}"
    if job.result is not None:
        title += f", {job.result.status}"
        if job.result.duration_s is not None:
            title += f" {job.result.duration_s:.2f} s (lower bound {job.result.lower_bound_s:.2f} s)"
    page = await asyncio.to_thread(render_html, job.request, job.result, title)
    return HTMLResponse(page)
