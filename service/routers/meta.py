"""``/healthz`` (liveness), ``/readyz`` (readiness), ``/v1/version`` and ``/metrics``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse

from kinopt import __version__
from kinopt.service.deps import ManagerDep, MetricsDep
from kinopt.service.models import ReadinessModel
from kinopt.service.routers.openapi import ERRORS

router = APIRouter(tags=["meta"])


@router.get("/healthz", operation_id="healthz")
@router.head("/healthz", include_in_schema=False)  # probes that ask HEAD (RFC 9110 9.3.2): the status only
async def healthz() -> dict[str, str]:
    """Liveness: the process answers HTTP. Touches nothing else (no store, no workers), so a broken store or
    worker never gets a healthy server restarted; for whether it can take work, see ``/readyz``."""
    return {"status": "ok"}


@router.get(
    "/readyz",
    operation_id="readyz",
    response_model=ReadinessModel,
    responses={503: {"model": ReadinessModel, "description": "not ready: the store or the workers are not"}},
)
@router.head("/readyz", include_in_schema=False)
async def readyz(manager: ManagerDep) -> JSONResponse:
    """Readiness: the job store answers a read and a write (within ``KINOPT_STORE_BUSY_TIMEOUT_S``) and a
    planning worker is up; 503 says which is not. For load balancers (take the server out of rotation), not
    for restarts (``/healthz``)."""
    r = await manager.readiness()
    body = ReadinessModel(
        status="ready" if r.ready else "not_ready",
        store=r.store,
        workers=r.workers,
        workers_up=r.workers_up,
        workers_expected=r.workers_expected,
    )
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if r.ready else 503)


@router.get("/v1/version", operation_id="version", responses={401: ERRORS[401]})
async def version() -> dict[str, str]:
    """kinopt's version (package metadata) and the CasADi it solves with."""
    import casadi  # only here: the server process itself never solves

    return {"kinopt": __version__, "casadi": str(getattr(casadi, "__version__", "unknown"))}


@router.get(
    "/metrics",
    operation_id="metrics",
    response_class=Response,
    responses={
        200: {"content": {"text/plain": {}}, "description": "Prometheus text format"},
        401: ERRORS[401],
    },
)
async def get_metrics(metrics: MetricsDep) -> Response:
    # in a thread: the queue-depth gauge counts the queued jobs in the store
    return Response(await asyncio.to_thread(metrics.render), media_type=metrics.content_type)
