"""``/v1/jobs``: submit, list, get, cancel and delete asynchronous plans; follow their events (SSE); view them.

Every store call goes through the job manager's store threads (``JobManager.io``), never the event loop."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Body, Header, Query, Response
from fastapi.responses import HTMLResponse, JSONResponse, StreamingResponse

from kinopt.core.errors import ErrorCode, ErrorDetail, KinoptError
from kinopt.core.frames import Frame
from kinopt.planning.export import ExportFormat, Part
from kinopt.planning.format import MAX_MAGNITUDE, PlanRequestModel
from kinopt.service.deps import ManagerDep, SettingsDep
from kinopt.service.errors import ServiceError, ServiceErrorCode
from kinopt.service.job import STATE_EVENT, JobState
from kinopt.service.jobs import JobManager, not_found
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
from kinopt.service.setpoints import MEDIA_TYPES, body_chunks, job_setpoints, resolve_frame
from kinopt.service.store import StoreUnavailable

log = logging.getLogger(__name__)

router = APIRouter(tags=["jobs"])

SSE_KEEPALIVE_S = 15.0
# The longest long poll (GET /v1/jobs/{id}?wait_s=): below the idle timeout of common proxies (60 s).
MAX_JOB_WAIT_S = 50.0
MAX_EVENT_ID = 2**62  # the largest cursor (``after`` / ``Last-Event-ID``): far above any job's event count
# RFC 9745: when DELETE stopped being the way to cancel (2026-12-15T00:00:00Z)
DELETE_CANCEL_DEPRECATED = "@1797292800"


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
    # The limits and the planner's own checks now, so that a job that cannot be planned is a 422 rather than
    # an accepted job that fails; in a thread: they read and convert the request's assets (seconds for a large
    # mesh) and build the scene's collision objects.
    await asyncio.to_thread(check_limits, request, settings, settings.max_job_budget_s, "jobs")
    await asyncio.to_thread(validate_problem, request)
    rec = await manager.submit_job(request.model_dump(mode="json"), request.options.budget_s)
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
    recs = await manager.list_jobs(limit + 1, int(cursor) if cursor else None, state)
    more = len(recs) > limit
    recs = recs[:limit]
    return JobPageModel(
        items=[job_summary_model(r) for r in recs],
        next_cursor=str(recs[-1].seq) if more and recs else None,
    )


@router.get("/v1/jobs/{job_id}", operation_id="get_job", response_model=JobModel, responses=JOB_ERRORS)
async def get_job(
    job_id: str,
    manager: ManagerDep,
    wait_s: Annotated[
        float,
        Query(
            ge=0,
            le=MAX_JOB_WAIT_S,
            allow_inf_nan=False,
            description="long poll: answer once the job is finished, or after this many seconds (or when the "
            "server begins to stop), whichever is first; the job as it is then. 0: at once",
        ),
    ] = 0.0,
) -> JobModel:
    """The job: its state, and its result once it has succeeded. With ``wait_s``, a long poll: one request
    that answers when the job finishes (what the SDK's ``wait`` uses when nothing follows the progress)."""
    if wait_s <= 0:
        return job_model(await manager.job(job_id))
    rec = await manager.wait_terminal(job_id, wait_s, until_stop=True)
    if rec is None:
        raise not_found(job_id)
    return job_model(rec)


@router.post(
    "/v1/jobs/{job_id}/cancel",
    operation_id="cancel_job_v2",
    response_model=JobModel,
    responses={
        **JOB_ERRORS,
        409: {"model": ErrorResponse, "description": "the job already succeeded or failed"},
    },
)
async def cancel_job_v2(job_id: str, manager: ManagerDep) -> JobModel:
    """Cancel: answers once the planner has stopped (within ``KINOPT_CANCEL_GRACE_S``, else its worker is
    killed). State ``cancelled``, or what it reached first if it finished meanwhile; cancelling a cancelled
    job answers it as it is."""
    return job_model(await manager.cancel_job(job_id))


@router.delete(
    "/v1/jobs/{job_id}",
    operation_id="cancel_job",  # its id since 0.1, when DELETE cancelled: kept stable
    status_code=204,
    response_class=Response,
    responses={
        200: {
            "model": JobModel,
            "description": "deprecated: the job was queued or running and has been cancelled instead "
            "(``Deprecation`` header; use ``POST /v1/jobs/{job_id}/cancel``)",
        },
        204: {"description": "the finished job and its events are deleted"},
        **JOB_ERRORS,
        409: {
            "model": ErrorResponse,
            "description": "the job is queued or running (when the server no longer cancels on DELETE)",
        },
    },
)
async def delete_job(job_id: str, settings: SettingsDep, manager: ManagerDep) -> Response:
    """Delete a finished job (succeeded, failed or cancelled) and its event log: 204, then 404. A queued or
    running job is cancelled instead, as before (deprecated: answered 200 with the job, a ``Deprecation``
    header and a ``Link`` to the cancel route), unless ``KINOPT_LEGACY_DELETE_CANCELS`` is off: then 409
    ``job_not_finished``."""
    active = await manager.delete_job(job_id)
    if active is None:
        return Response(status_code=204)
    if not settings.legacy_delete_cancels:
        message = (
            f"job {job_id} is {active.state}: cancel it (POST /v1/jobs/{job_id}/cancel) before deleting it"
        )
        raise ServiceError(409, ErrorDetail(ServiceErrorCode.JOB_NOT_FINISHED, message, "job_id"))
    job = job_model(await manager.cancel_job(job_id))
    headers = {
        "Deprecation": DELETE_CANCEL_DEPRECATED,
        "Link": f'</v1/jobs/{job_id}/cancel>; rel="successor-version"',
    }
    return JSONResponse(job.model_dump(mode="json"), headers=headers)


def _sse(ev: JobEventModel) -> bytes:
    return f"id: {ev.seq}\nevent: {ev.kind}\ndata: {ev.model_dump_json()}\n\n".encode()


async def _event_stream(manager: JobManager, job_id: str, after: int) -> AsyncIterator[bytes]:
    """The job's events after seq ``after``, then each new one as it is stored, until the job is finished and
    every event after the cursor is sent (at once if the cursor is at or past its last event), the job is
    deleted, or the server stops. A comment line now and then keeps idle proxies from closing it. A store
    fault ends the stream (the client resumes with ``Last-Event-ID``): nothing can be answered mid-stream."""
    seen = after
    last_sent = time.monotonic()
    try:
        async with manager.subscribe(job_id) as ev:
            while True:
                for rec in await manager.events(job_id, seen):
                    seen = rec.seq
                    yield _sse(job_event_model(rec))
                    last_sent = time.monotonic()
                    if rec.kind == STATE_EVENT and JobState(rec.data["state"]).terminal:
                        return
                state = await manager.state(job_id)
                if state is None or state.terminal:
                    # Its terminal event was written with the state: either it is at or before the cursor, or
                    # it was stored since the read above.
                    for rec in await manager.events(job_id, seen):
                        yield _sse(job_event_model(rec))
                    return
                if manager.stopping or manager.draining:
                    return
                if time.monotonic() - last_sent >= SSE_KEEPALIVE_S:
                    yield b": keep-alive\n\n"
                    last_sent = time.monotonic()
                # woken by every stored event of the job; else the keep-alive is due
                await manager.wait_for(ev, max(0.0, SSE_KEEPALIVE_S - (time.monotonic() - last_sent)))
    except StoreUnavailable as exc:
        log.warning("event stream of job %s ended: %s (%s)", job_id, exc.reason, exc.__cause__)


def _cursor(last_event_id: str | None, after: int) -> int:
    """Where a stream resumes: ``Last-Event-ID`` (a decimal seq, 0 to ``MAX_EVENT_ID``) if sent, else
    ``after``. A malformed header is a 422 naming it."""
    if last_event_id is None:
        return after
    value = last_event_id.strip()
    if not (value.isascii() and value.isdigit()) or len(value) > 19 or int(value) > MAX_EVENT_ID:
        message = f"Last-Event-ID must be an event seq, a whole number from 0 to {MAX_EVENT_ID}"
        raise ServiceError(422, ErrorDetail(ErrorCode.VALIDATION_ERROR, message, "Last-Event-ID"))
    return int(value)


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
    after: Annotated[int, Query(ge=0, le=MAX_EVENT_ID, description="only events after this seq")] = 0,
    last_event_id: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> StreamingResponse:
    """The job's event log as it grows; the stream ends after the event announcing a terminal state, or at
    once, after what follows the cursor, for a finished job. Reconnect with ``Last-Event-ID`` (or ``after``)
    to resume; a malformed cursor is a 422."""
    start = _cursor(last_event_id, after)
    await manager.job(job_id)  # 404 before the stream starts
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
    from kinopt.service.viewer import content_security_policy, render_html  # plotly: on the first view only

    job = job_model(await manager.job(job_id))
    title = f"kinopt job {job.id}: {job.state}"
    if job.result is not None:
        title += f", {job.result.status}"
        if job.result.duration_s is not None:
            title += f" {job.result.duration_s:.2f} s (lower bound {job.result.lower_bound_s:.2f} s)"
    try:
        page = await asyncio.to_thread(render_html, job.request, job.result, title)
    except KinoptError as exc:  # the scene no longer converts: an asset deleted since (as a replan answers)
        raise ServiceError(422, exc.detail) from None
    return HTMLResponse(page, headers={"Content-Security-Policy": content_security_policy(page)})


# allow_inf_nan=False: a NaN fails every bound, and the bound's message would then be the reason given.
Coordinate = Annotated[float, Query(ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE, allow_inf_nan=False)]


@router.get(
    "/v1/jobs/{job_id}/setpoints",
    operation_id="job_setpoints",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {media: {} for media in dict.fromkeys(MEDIA_TYPES.values())},
            "description": "the setpoints: json (arrays), csv, px4 (JSON lines of TrajectorySetpoint), ros "
            "(MultiDOFJointTrajectory and Path as JSON), mavlink (a .tlog of SET_POSITION_TARGET_LOCAL_NED)",
        },
        **TEXT_ROUTE_ERRORS,
        409: {
            "description": "the job has no plan yet, or no verified trajectory of that part",
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}},
        },
    },
)
async def job_setpoints_route(
    job_id: str,
    manager: ManagerDep,
    settings: SettingsDep,
    rate_hz: Annotated[
        float, Query(gt=0, le=1000, allow_inf_nan=False, description="samples per second [Hz]")
    ] = 50.0,
    frame: Annotated[
        Frame | None,
        Query(description="lab, enu or ned (default: the format's own; px4 and mavlink are ned, ros enu)"),
    ] = None,
    export_format: Annotated[ExportFormat, Query(alias="format")] = ExportFormat.JSON,
    part: Annotated[Part, Query(description="trajectory, seed, or a contingency branch")] = Part.TRAJECTORY,
    origin_x_m: Coordinate = 0.0,
    origin_y_m: Coordinate = 0.0,
    origin_z_m: Coordinate = 0.0,
    rotation_deg: Annotated[
        float,
        Query(
            ge=-360,
            le=360,
            allow_inf_nan=False,
            description="local east axis -> lab x axis, counter-clockwise [deg]",
        ),
    ] = 0.0,
) -> StreamingResponse:
    """The job's verified trajectory sampled at ``rate_hz`` in ``frame`` (the autopilot's local origin at
    ``origin_*_m`` in lab coordinates), written in ``format`` as it streams: the numbers of ``kinopt export``
    and of ``kinopt.planning.export.setpoints``. 422 ``resource_limit`` when duration x rate exceeds the
    server's ``max_setpoints``; 422 ``unsupported_frame`` for px4 or mavlink outside ned, ros in ned."""
    chosen = resolve_frame(export_format, frame)
    job = await manager.job(job_id)
    origin = (origin_x_m, origin_y_m, origin_z_m)
    sp = await asyncio.to_thread(
        job_setpoints, job, rate_hz, chosen, part, origin, rotation_deg, settings.max_setpoints
    )
    headers = {}
    if export_format is ExportFormat.MAVLINK:
        headers["Content-Disposition"] = f'attachment; filename="{job.id}-{part}.tlog"'
    return StreamingResponse(
        body_chunks(sp, export_format), media_type=MEDIA_TYPES[export_format], headers=headers
    )
