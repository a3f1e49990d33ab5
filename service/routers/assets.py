"""``/v1/assets``: upload a mesh, cloud or OctoMap once (``POST``, the file as the raw body and its name in
``?filename=``), reference it by id in plan requests (``"asset_id"``), read its metadata (``GET``) or delete it
(``DELETE``). 413 for a body over ``KINOPT_MAX_ASSET_BYTES``, 422 for a file the planner cannot read or one
over the triangle or point limits."""

from __future__ import annotations

import json
from typing import Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from kinopt.core.errors import ErrorDetail, KinoptError
from kinopt.service.assets import AssetInfo, AssetStore
from kinopt.service.deps import ManagerDep
from kinopt.service.errors import ServiceError, ServiceErrorCode, error_response
from kinopt.service.job import JobState
from kinopt.service.models import AssetModel, ErrorResponse
from kinopt.service.routers.openapi import ERRORS
from kinopt.service.store import JobStore

router = APIRouter(tags=["assets"])
_NOT_FOUND = {"model": ErrorResponse, "description": "no such asset"}


def _model(info: AssetInfo) -> AssetModel:
    return AssetModel(**info.__dict__)


def _store(request: Request) -> AssetStore:
    store: AssetStore = request.app.state.assets
    return store


def _missing(asset_id: str) -> ServiceError:
    return ServiceError(404, ErrorDetail(ServiceErrorCode.NOT_FOUND, f"no asset {asset_id}", "asset_id"))


@router.post(
    "/v1/assets",
    operation_id="upload_asset",
    status_code=201,
    response_model=AssetModel,
    responses={
        200: {"model": AssetModel, "description": "already stored"},
        401: ERRORS[401],
        413: ERRORS[413],
        422: ERRORS[422],
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def upload_asset(
    request: Request,
    filename: str = Query(
        min_length=1, max_length=255, description="file name; its extension names the format"
    ),
) -> JSONResponse:
    """Store a mesh (STL, OBJ, PLY, glTF/GLB, OFF), point cloud (PLY, XYZ, TXT, CSV, NPY) or OctoMap (BT):
    201 with its id, or 200 when the same bytes are already stored."""
    data = await request.body()
    try:
        # Parsed in a worker thread: a large file takes seconds, which the event loop (every other request,
        # /healthz too) must not wait for.
        info, created = await run_in_threadpool(_store(request).put, data, filename)
    except KinoptError as exc:
        return error_response(422, exc.detail)
    return JSONResponse(_model(info).model_dump(mode="json"), status_code=201 if created else 200)


@router.get(
    "/v1/assets/{asset_id}",
    operation_id="get_asset",
    response_model=AssetModel,
    responses={401: ERRORS[401], 404: _NOT_FOUND},
)
async def get_asset(asset_id: str, request: Request) -> AssetModel:
    info = _store(request).get(asset_id)
    if info is None:
        raise _missing(asset_id)
    return _model(info)


@router.delete(
    "/v1/assets/{asset_id}",
    operation_id="delete_asset",
    status_code=204,
    responses={
        401: ERRORS[401],
        404: _NOT_FOUND,
        409: {"model": ErrorResponse, "description": "a queued or running job references the asset"},
    },
)
async def delete_asset(asset_id: str, request: Request, manager: ManagerDep) -> Response:
    """Delete an asset (plans that reference it afterwards are refused: 422 naming ``asset_id``); 409
    ``asset_in_use`` while a queued or running job, or a synchronous plan, replan or strike not yet answered,
    references it (finished jobs do not hold it)."""
    store = _store(request)
    if store.get(asset_id) is None:
        raise _missing(asset_id)
    users = await manager.io(_jobs_using, manager.store, asset_id)
    users += [tid for tid, req in manager.open_sync_requests() if _names(req, asset_id)]
    if users:
        shown = ", ".join(users[:5]) + (", ..." if len(users) > 5 else "")
        raise ServiceError(
            409,
            ErrorDetail(
                ServiceErrorCode.ASSET_IN_USE,
                f"asset {asset_id} is referenced by {len(users)} queued or running job(s) or synchronous "
                f"plan(s) ({shown}): delete it when they have finished, or cancel them first",
                "asset_id",
            ),
        )
    if not store.delete(asset_id):
        raise _missing(asset_id)
    return Response(status_code=204)


def _jobs_using(jobs: JobStore, asset_id: str) -> list[str]:
    """Ids of the queued and running jobs whose request names ``asset_id`` (anywhere in it)."""
    found: list[str] = []
    for state in (JobState.RUNNING, JobState.QUEUED):
        limit = jobs.count(state)
        # The listing is of summaries (no request): each job's request is read on its own.
        for summary in jobs.list_jobs(limit, state=state) if limit else []:
            record = jobs.get(summary.id)
            if record is not None and _names(record.full_request(), asset_id):
                found.append(record.id)
    return found


def _names(request: dict[str, Any], asset_id: str) -> bool:
    return f'"{asset_id}"' in json.dumps(request)
