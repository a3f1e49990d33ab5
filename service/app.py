"""The HTTP service: FastAPI app; planning runs in a pool of worker processes, never on the event loop.

Routes: ``POST /v1/plan`` (synchronous, budget capped by ``KINOPT_MAX_SYNC_BUDGET_S``), ``GET /healthz``,
``GET /v1/version``. Errors are ``{"error": {"code", "message", "field"}}`` with HTTP 422 for bad input.
"""

from __future__ import annotations

import asyncio
import json
import logging
import multiprocessing
from collections.abc import AsyncIterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Body, FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from core.errors import ErrorCode
from service import __version__
from service.schemas import ErrorResponse, PlanRequestModel, PlanResponseModel
from service.settings import Settings
from service.worker import run_plan, warm_up

log = logging.getLogger(__name__)

_EXAMPLE_PATH = Path(__file__).resolve().parent.parent / "examples" / "lab.json"


def _example() -> dict[str, Any]:
    try:
        return dict(json.loads(_EXAMPLE_PATH.read_text()))
    except OSError:
        return {
            "scene": {"room": {"min": [0, 0, 0], "max": [10, 6, 3]}, "obstacles": []},
            "start": {"position": [0.6, 0.6, 1.0]},
            "goal": {"position": [9.4, 5.4, 1.5], "radius": 0.3},
        }


def _error(status: int, code: str, message: str, field: str | None, detail: Any = None) -> JSONResponse:
    body: dict[str, Any] = {"error": {"code": code, "message": message, "field": field}}
    if detail is not None:
        body["detail"] = detail
    return JSONResponse(status_code=status, content=jsonable_encoder(body))


def _make_pool(settings: Settings) -> ProcessPoolExecutor:
    # spawn: workers must not inherit the event loop's threads and locks.
    return ProcessPoolExecutor(
        max_workers=settings.workers, mp_context=multiprocessing.get_context("spawn"), initializer=warm_up
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.pool = _make_pool(settings)
        log.info("kinopt %s: %d planning workers", __version__, settings.workers)
        try:
            yield
        finally:
            # Wait: uvicorn re-raises SIGTERM after the lifespan ends, which would orphan the workers.
            app.state.pool.shutdown(wait=True, cancel_futures=True)

    app = FastAPI(
        title="kinopt",
        version=__version__,
        description="Minimum-time, verified kinodynamic trajectories for a drone in a known lab.",
        lifespan=lifespan,
    )
    app.state.settings = settings

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        # Only loc/msg/type go back: the offending input may be NaN or huge, which JSON cannot carry.
        errors = [
            {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
            for e in exc.errors()
        ]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request", "type": ""}
        loc = [str(p) for p in first["loc"] if p != "body"]
        field = None if first["type"] == "json_invalid" else (".".join(loc) or None)
        return _error(422, str(ErrorCode.VALIDATION_ERROR), str(first["msg"]), field, errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400:  # an undecodable body: bad input like any other
            return _error(422, str(ErrorCode.VALIDATION_ERROR), str(exc.detail), "body")
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, f"http_{exc.status_code}")
        return _error(exc.status_code, code, str(exc.detail), None)

    @app.get("/healthz", operation_id="healthz", tags=["meta"])
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/v1/version", operation_id="version", tags=["meta"])
    async def version() -> dict[str, str]:
        import casadi

        return {"kinopt": __version__, "casadi": str(getattr(casadi, "__version__", "unknown"))}

    @app.post(
        "/v1/plan",
        operation_id="plan",
        tags=["planning"],
        response_model=PlanResponseModel,
        responses={422: {"model": ErrorResponse, "description": "invalid request (code and field given)"}},
    )
    async def plan(
        request: PlanRequestModel = Body(
            ..., openapi_examples={"lab": {"summary": "examples/lab.json", "value": _example()}}
        ),
    ) -> Any:
        if request.options.budget_s > settings.max_sync_budget_s:
            return _error(
                422,
                str(ErrorCode.BUDGET_TOO_LARGE),
                f"synchronous plans are capped at {settings.max_sync_budget_s} s",
                "options.budget_s",
            )
        loop = asyncio.get_running_loop()
        try:
            answer = await loop.run_in_executor(app.state.pool, run_plan, request.model_dump(mode="json"))
        except BrokenProcessPool:
            log.exception("a planning worker died; restarting the pool")
            app.state.pool = _make_pool(settings)
            return _error(503, "worker_crashed", "the planning worker died; retry the request", None)
        if "error" in answer:
            e = answer["error"]
            return _error(int(answer.get("status", 422)), e["code"], e["message"], e["field"])
        return JSONResponse(answer["ok"])

    return app


app = create_app()
