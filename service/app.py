"""The HTTP service: FastAPI app; planning runs in worker processes (``service.executor``), never on the event
loop; jobs persist in the job store (``service.store``), scheduled by ``service.jobs.JobManager``.

Errors are ``{"error": {"code", "message", "field"}}``: 401 no or bad API key, 404 unknown job, 409 job
already finished, 413 body too large, 422 bad input, 429 queue full (Retry-After), 503 shutting down or a
worker died, 504 no answer in time.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import multiprocessing
import time
import uuid
from collections.abc import AsyncIterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import Body, FastAPI, Header, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import HTMLResponse, JSONResponse, StreamingResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from kinopt import __version__
from kinopt.core.errors import ErrorCode, KinoptError
from kinopt.planning.format import PlanRequestModel, PlanResponseModel, to_problem
from kinopt.service.errors import ServiceError, ServiceErrorCode, error_response
from kinopt.service.executor import Executor, LocalProcessExecutor
from kinopt.service.job import STATE_EVENT, JobState
from kinopt.service.jobs import JobManager
from kinopt.service.logs import request_id_var
from kinopt.service.metrics import Metrics
from kinopt.service.models import (
    ErrorResponse,
    JobEventModel,
    JobModel,
    JobPageModel,
    ReplanRequestModel,
    ReplanResponseModel,
    StrikeRequest,
    StrikeResponse,
    job_event_model,
    job_model,
    job_summary_model,
)
from kinopt.service.replanning import REPLAN_TASK
from kinopt.service.settings import Settings
from kinopt.service.store import JobStore, SqliteJobStore
from kinopt.service.strike import NoContingency, resolve_answer, stored_answer

log = logging.getLogger(__name__)
access_log = logging.getLogger("kinopt.access")

_EXAMPLE_PATH = Path(__file__).resolve().parent.parent / "examples" / "lab.json"
PUBLIC_PATHS = frozenset({"/healthz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})
SSE_KEEPALIVE_S = 15.0


def _example() -> dict[str, Any]:
    try:
        return dict(json.loads(_EXAMPLE_PATH.read_text()))
    except OSError:
        return {
            "scene": {"room": {"min": [0, 0, 0], "max": [10, 6, 3]}, "obstacles": []},
            "start": {"position": [0.6, 0.6, 1.0]},
            "goal": {"position": [9.4, 5.4, 1.5], "radius": 0.3},
        }


# --- middleware (pure ASGI: they also see 404s and bodies before routing) -----------------------------------
class RequestContextMiddleware:
    """Request id (``X-Request-ID`` in, or generated; always echoed), access log line, request metrics."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        given = headers.get(b"x-request-id", b"").decode("latin-1")
        rid = given if 0 < len(given) <= 128 and given.isprintable() else uuid.uuid4().hex
        token = request_id_var.set(rid)
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(route, method, str(status)).inc()
            self.metrics.latency.labels(route, method).observe(elapsed)
            access_log.info(
                "%s %s %d %.1f ms",
                method,
                scope.get("path", ""),
                status,
                1000 * elapsed,
                extra={"route": route, "status": status, "duration_ms": round(1000 * elapsed, 2)},
            )
            request_id_var.reset(token)


class BodyLimitMiddleware:
    """413 for bodies over ``max_bytes`` (declared by Content-Length or streamed)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, receive, send)
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(scope, receive, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body, replayed = b"".join(chunks), False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = error_response(
            413,
            ServiceErrorCode.PAYLOAD_TOO_LARGE,
            f"request bodies are limited to {self.max_bytes} bytes",
            "body",
        )
        await response(scope, receive, send)


class ApiKeyMiddleware:
    """When keys are configured: 401 unless ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` matches one
    (``hmac.compare_digest`` against every key: the time taken does not tell how much of a key was right)."""

    def __init__(self, app: ASGIApp, keys: list[str]) -> None:
        self.app = app
        self.keys = [k.encode() for k in keys]

    def _valid(self, presented: bytes) -> bool:
        ok = False
        for key in self.keys:
            ok |= hmac.compare_digest(presented, key)
        return ok

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in PUBLIC_PATHS or scope.get("method") == "OPTIONS":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        presented = headers.get(b"x-api-key", b"")
        auth = headers.get(b"authorization", b"")
        if not presented and auth[:7].lower() == b"bearer ":
            presented = auth[7:].strip()
        if presented and self._valid(presented):
            await self.app(scope, receive, send)
            return
        response = error_response(
            401,
            ServiceErrorCode.UNAUTHORIZED,
            "a valid API key is required (Authorization: Bearer <key> or X-API-Key)",
            "authorization",
            headers={"WWW-Authenticate": 'Bearer realm="kinopt"'},
        )
        await response(scope, receive, send)


# --- limits --------------------------------------------------------------------------------------------------
def check_limits(req: PlanRequestModel, settings: Settings, budget_cap_s: float, what: str) -> None:
    """422 naming the field when a request is larger than this server plans."""
    if req.options.budget_s > budget_cap_s:
        raise ServiceError(
            422, ErrorCode.BUDGET_TOO_LARGE, f"{what} are capped at {budget_cap_s} s", "options.budget_s"
        )
    if len(req.scene.obstacles) > settings.max_obstacles:
        raise ServiceError(
            422,
            ServiceErrorCode.TOO_MANY_OBSTACLES,
            f"{len(req.scene.obstacles)} obstacles; this server plans with at most {settings.max_obstacles}",
            "scene.obstacles",
        )
    n = req.options.ocp_intervals
    if n is not None and n > settings.max_ocp_intervals:
        raise ServiceError(
            422,
            ServiceErrorCode.OCP_RESOLUTION_TOO_LARGE,
            f"{n} OCP intervals; this server solves with at most {settings.max_ocp_intervals}",
            "options.ocp_intervals",
        )


def _validate_problem(req: PlanRequestModel) -> None:
    problem, _ = to_problem(req)
    problem.validate()


def _outcome_response(outcome: Any) -> JSONResponse:
    if outcome.response is not None:
        return JSONResponse(outcome.response)
    e = outcome.error or {"code": "internal_error", "message": "no answer", "field": None}
    status = outcome.http_status if outcome.http_status in (422, 500, 503, 504) else 503
    headers = {"Retry-After": "5"} if status == 503 else None
    return error_response(status, str(e["code"]), str(e["message"]), e.get("field"), headers=headers)


def _sse(ev: JobEventModel) -> bytes:
    return f"id: {ev.seq}\nevent: {ev.kind}\ndata: {ev.model_dump_json()}\n\n".encode()


_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": desc}
    for code, desc in {
        401: "no or bad API key (when keys are configured)",
        413: "body too large",
        422: "invalid request (code and field given)",
        429: "queue full: retry after the Retry-After header's seconds",
        503: "shutting down, or the planning worker died: retry",
    }.items()
}


def create_app(
    settings: Settings | None = None, store: JobStore | None = None, executor: Executor | None = None
) -> FastAPI:
    """The app. ``store`` and ``executor`` default to SQLite at ``settings.db_path`` and a local process pool."""
    settings = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        job_store = store or SqliteJobStore(settings.db_path)
        pool = executor or LocalProcessExecutor(
            settings.workers, settings.cancel_grace_s, settings.log_level, settings.log_format
        )
        manager = JobManager(job_store, pool, settings, metrics)
        app.state.manager = manager
        await manager.start()
        log.info("kinopt %s: %d planning workers, jobs in %s", __version__, pool.workers, settings.db_path)
        try:
            yield
        finally:
            await manager.stop()
            job_store.close()
            log.info("kinopt stopped")

    app = FastAPI(
        title="kinopt",
        version=__version__,
        description="Minimum-time, verified kinodynamic trajectories for a drone in a known lab.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics

    def manager() -> JobManager:
        return app.state.manager

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return exc.response()

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        # Only loc/msg/type go back: the offending input may be NaN or huge, which JSON cannot carry.
        errors = [
            {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
            for e in exc.errors()
        ]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request", "type": ""}
        loc = [str(p) for p in first["loc"] if p not in ("body", "query", "path", "header")]
        field = None if first["type"] == "json_invalid" else (".".join(loc) or None)
        return error_response(422, str(ErrorCode.VALIDATION_ERROR), str(first["msg"]), field, errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400:  # an undecodable body: bad input like any other
            return error_response(422, str(ErrorCode.VALIDATION_ERROR), str(exc.detail), "body")
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, f"http_{exc.status_code}")
        return error_response(exc.status_code, code, str(exc.detail), None)

    @app.exception_handler(Exception)
    async def _bug(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return error_response(500, ServiceErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}", None)

    # --- meta --------------------------------------------------------------------------------------------
    @app.get("/healthz", operation_id="healthz", tags=["meta"])
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/v1/version", operation_id="version", tags=["meta"], responses={401: _ERRORS[401]})
    async def version() -> dict[str, str]:
        import casadi

        return {"kinopt": __version__, "casadi": str(getattr(casadi, "__version__", "unknown"))}

    @app.get(
        "/metrics",
        operation_id="metrics",
        tags=["meta"],
        response_class=Response,
        responses={
            200: {"content": {"text/plain": {}}, "description": "Prometheus text format"},
            401: _ERRORS[401],
        },
    )
    async def get_metrics() -> Response:
        return Response(metrics.render(), media_type=metrics.content_type)

    # --- planning ----------------------------------------------------------------------------------------
    example: dict[str, Any] = {"lab": {"summary": "examples/lab.json", "value": _example()}}

    @app.post(
        "/v1/plan",
        operation_id="plan",
        tags=["planning"],
        response_model=PlanResponseModel,
        responses={**_ERRORS, 504: {"model": ErrorResponse, "description": "no answer in time"}},
    )
    async def plan(request: PlanRequestModel = Body(..., openapi_examples=example)) -> Any:
        """Plan synchronously (budget capped by ``KINOPT_MAX_SYNC_BUDGET_S``); waits in the same queue as jobs."""
        check_limits(request, settings, settings.max_sync_budget_s, "synchronous plans")
        outcome = await manager().run_sync(request.model_dump(mode="json"), request.options.budget_s)
        return _outcome_response(outcome)

    @app.post(
        "/v1/jobs",
        operation_id="submit_job",
        tags=["jobs"],
        status_code=202,
        response_model=JobModel,
        responses=_ERRORS,
    )
    async def submit_job(
        response: Response, request: PlanRequestModel = Body(..., openapi_examples=example)
    ) -> JobModel:
        """Accept a plan as a job: 202 with its Location. The job is stored before this answers."""
        check_limits(request, settings, settings.max_job_budget_s, "jobs")
        # The planner's own checks (start and goal in the room, clear, within the bounds: about 1 ms) now,
        # so that a job that cannot be planned is a 422 rather than an accepted job that fails.
        try:
            await asyncio.to_thread(_validate_problem, request)
        except KinoptError as exc:
            raise ServiceError(422, str(exc.code), exc.message, exc.field) from None
        rec = manager().submit_job(request.model_dump(mode="json"), request.options.budget_s)
        response.headers["Location"] = f"/v1/jobs/{rec.id}"
        return job_model(rec)

    @app.get(
        "/v1/jobs",
        operation_id="list_jobs",
        tags=["jobs"],
        response_model=JobPageModel,
        responses={401: _ERRORS[401], 422: _ERRORS[422]},
    )
    async def list_jobs(
        limit: Annotated[int, Query(ge=1, le=100)] = 20,
        cursor: Annotated[
            str | None, Query(pattern=r"^[0-9]{1,18}$", description="next_cursor of the previous page")
        ] = None,
        state: JobState | None = None,
    ) -> JobPageModel:
        """Jobs newest first, ``limit`` per page."""
        recs = manager().store.list_jobs(limit + 1, int(cursor) if cursor else None, state)
        more = len(recs) > limit
        recs = recs[:limit]
        return JobPageModel(
            items=[job_summary_model(r) for r in recs],
            next_cursor=str(recs[-1].seq) if more and recs else None,
        )

    def _job(job_id: str) -> Any:
        rec = manager().store.get(job_id)
        if rec is None:
            raise ServiceError(404, ServiceErrorCode.NOT_FOUND, f"no job {job_id}", "job_id")
        return rec

    _job_errors: dict[int | str, dict[str, Any]] = {
        401: _ERRORS[401],
        404: {"model": ErrorResponse, "description": "no such job"},
    }
    # Routes answering text (HTML, SSE, Prometheus) still answer errors as JSON: say so explicitly, or the
    # error responses would be documented with the route's own media type.
    _text_route_errors: dict[int | str, dict[str, Any]] = {
        code: {
            "description": desc,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}},
        }
        for code, desc in (
            (401, _ERRORS[401]["description"]),
            (404, "no such job"),
            (422, "invalid parameter"),
        )
    }

    @app.get(
        "/v1/jobs/{job_id}",
        operation_id="get_job",
        tags=["jobs"],
        response_model=JobModel,
        responses=_job_errors,
    )
    async def get_job(job_id: str) -> JobModel:
        return job_model(_job(job_id))

    @app.delete(
        "/v1/jobs/{job_id}",
        operation_id="cancel_job",
        tags=["jobs"],
        response_model=JobModel,
        responses={
            **_job_errors,
            409: {"model": ErrorResponse, "description": "the job already succeeded or failed"},
        },
    )
    async def cancel_job(job_id: str) -> JobModel:
        """Cancel: answers once the planner has stopped (within ``KINOPT_CANCEL_GRACE_S``, else its worker is
        killed). State ``cancelled``, or what it reached first if it finished meanwhile."""
        return job_model(await manager().cancel_job(job_id))

    @app.get(
        "/v1/jobs/{job_id}/events",
        operation_id="job_events",
        tags=["jobs"],
        response_class=StreamingResponse,
        responses={
            200: {
                "content": {"text/event-stream": {}},
                "description": "server-sent events, data: JobEventModel",
            },
            **_text_route_errors,
        },
    )
    async def job_events(
        job_id: str,
        after: Annotated[int, Query(ge=0, le=2**62, description="only events after this seq")] = 0,
        last_event_id: Annotated[str | None, Header(include_in_schema=False)] = None,
    ) -> StreamingResponse:
        """The job's event log as it grows; the stream ends after the event announcing a terminal state.
        Reconnect with ``Last-Event-ID`` (or ``after``) to resume."""
        _job(job_id)
        start = int(last_event_id) if last_event_id and last_event_id.isdigit() else after
        mgr = manager()

        async def stream() -> AsyncIterator[bytes]:
            seen = start
            last_sent = time.monotonic()
            async with mgr.subscribe(job_id) as ev:
                while True:
                    for rec in mgr.store.events(job_id, seen):
                        seen = rec.seq
                        model = job_event_model(rec)
                        yield _sse(model)
                        last_sent = time.monotonic()
                        if rec.kind == STATE_EVENT and JobState(rec.data["state"]).terminal:
                            return
                    if mgr.stopping:
                        return
                    if time.monotonic() - last_sent >= SSE_KEEPALIVE_S:
                        yield b": keep-alive\n\n"
                        last_sent = time.monotonic()
                    await mgr.wait_for(ev, 1.0)

        return StreamingResponse(
            stream(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    @app.get(
        "/v1/jobs/{job_id}/view",
        operation_id="view_job",
        tags=["jobs"],
        response_class=HTMLResponse,
        responses={
            200: {"content": {"text/html": {}}, "description": "self-contained 3-D viewer"},
            **_text_route_errors,
        },
    )
    async def view_job(job_id: str) -> HTMLResponse:
        """An interactive 3-D page of the scene, seed and trajectory with a time slider (nothing fetched)."""
        from kinopt.service.viewer import render_html

        job = job_model(_job(job_id))
        title = f"kinopt job {job.id}: {job.state}"
        if job.result is not None:
            title += f", {job.result.status}"
            if job.result.duration_s is not None:
                title += f" {job.result.duration_s:.2f} s (lower bound {job.result.lower_bound_s:.2f} s)"
        page = await asyncio.to_thread(render_html, job.request, job.result, title)
        return HTMLResponse(page)

    @app.post(
        "/v1/plans/{plan_id}/strike",
        operation_id="strike",
        tags=["planning"],
        response_model=StrikeResponse,
        responses={
            **_job_errors,
            409: {"model": ErrorResponse, "description": "the plan has no verified contingency branches"},
        },
    )
    async def strike(plan_id: str, body: StrikeRequest) -> StrikeResponse:
        """A rope struck: the stored branch for the motor ``sign`` at once, or, given the measured ``state``, the
        broken-motor plan re-solved from it (in a worker process) and verified. The plan id is the job id of a
        contingency plan (``options.contingency``)."""
        rec = _job(plan_id)
        if rec.result is None:
            raise ServiceError(409, "no_contingency", "the plan has no result yet", "plan_id")
        try:
            if body.state is None:
                return stored_answer(plan_id, rec.result, body.sign)
            stored_answer(plan_id, rec.result, body.sign)  # refuse early when there is no branch
        except NoContingency as exc:
            raise ServiceError(409, "no_contingency", str(exc), "plan_id") from None
        ctx = multiprocessing.get_context("spawn")
        loop = asyncio.get_running_loop()
        with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            answer = await loop.run_in_executor(
                pool, resolve_answer, plan_id, rec.request, rec.result, body.model_dump(mode="json")
            )
        return StrikeResponse.model_validate(answer)

    @app.post(
        "/v1/plans/{plan_id}/replan",
        operation_id="replan",
        tags=["planning"],
        response_model=ReplanResponseModel,
        responses={
            **_ERRORS,
            404: {"model": ErrorResponse, "description": "no such plan"},
            409: {"model": ErrorResponse, "description": "the plan has no trajectory to replan from"},
            504: {"model": ErrorResponse, "description": "no answer in time"},
        },
    )
    async def replan(plan_id: str, body: ReplanRequestModel) -> Any:
        """Replan on the fly: from the state predicted ``start_delay_s`` ahead along the plan ``plan_id`` (a job
        id or an earlier replan's ``plan_id``), which the drone keeps flying meanwhile, with the updated
        obstacle predictions, within ``deadline_s``. Without a plan to the goal by then the answer is a verified
        escape motion (status ``escape``). The new plan is stored (a finished job): replan from its id next."""
        rec = _job(plan_id)
        result = rec.result
        if result is None or result.get("trajectory") is None:
            raise ServiceError(409, "no_trajectory", "the plan has no trajectory to replan from", "plan_id")
        task = {
            "task": REPLAN_TASK,
            "plan_request": rec.request,
            "plan_result": result,
            "replan": body.model_dump(mode="json"),
        }
        budget = body.deadline_s if body.deadline_s is not None else body.start_delay_s
        outcome = await manager().run_sync(task, budget)
        if outcome.response is None:
            return _outcome_response(outcome)
        out = outcome.response
        plan = out["replan"]["plan"]
        new = await asyncio.to_thread(
            manager().store.create_finished, out["request"], budget, str(out["status"]), plan
        )
        return ReplanResponseModel.model_validate({**out["replan"], "plan_id": new.id, "parent_id": plan_id})

    # Added innermost first. Request context (ids, logs, metrics) sees everything, then CORS, then the key
    # check (before any body is read), then the body limit.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    keys = settings.api_key_list
    if keys:
        app.add_middleware(ApiKeyMiddleware, keys=keys)
    origins = settings.cors_origin_list
    if origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["*"],
        )
    app.add_middleware(RequestContextMiddleware, metrics=metrics)
    return app


app = create_app()
