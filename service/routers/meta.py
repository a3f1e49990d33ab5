"""``/healthz``, ``/v1/version`` and ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Response

from kinopt import __version__
from kinopt.service.deps import MetricsDep
from kinopt.service.routers.openapi import ERRORS

router = APIRouter(tags=["meta"])


@router.get("/healthz", operation_id="healthz")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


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
    return Response(metrics.render(), media_type=metrics.content_type)
