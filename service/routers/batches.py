"""``/v1/batches``: many plans at once, listed or swept from a base request (``service.batch``); their
progress; their results as JSON lines or CSV. A batch's plans are ordinary jobs (``/v1/jobs/{id}`` works on
each), stored together before the 202."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from kinopt.core.errors import ErrorCode, ErrorDetail, KinoptError
from kinopt.planning.format import PlanRequestModel
from kinopt.service.batch import MAX_BATCH, BatchItem, expand, listed, result_row, to_csv, to_jsonl
from kinopt.service.deps import ManagerDep, SettingsDep
from kinopt.service.errors import ServiceError
from kinopt.service.job import JobState
from kinopt.service.limits import check_limits, validate_problem
from kinopt.service.routers.openapi import ERRORS
from kinopt.service.settings import Settings
from kinopt.service.store import BatchEntry, BatchRecord

router = APIRouter(tags=["batches"])


class BatchRequestModel(BaseModel):
    """Either ``requests`` (plan requests, as for ``POST /v1/jobs``) or a ``base`` request and a ``sweep``:
    ``{"seeds": [..], "starts": [..], "goals": [..], "grid": {"options.ocp_intervals": [..]}}`` (each key
    optional; the batch is the product of the lists)."""

    model_config = ConfigDict(extra="forbid")

    requests: list[dict[str, Any]] | None = Field(default=None, max_length=MAX_BATCH)
    base: dict[str, Any] | None = None
    sweep: dict[str, Any] | None = None


class BatchModel(BaseModel):
    """A batch and its progress: its jobs' count by state; ``finished`` once none is queued or running."""

    id: str
    created_at: float
    total: int
    counts: dict[str, int]
    finished: bool
    progress: float
    job_ids: list[str]


def _invalid(message: str, field: str) -> ServiceError:
    return ServiceError(422, ErrorDetail(ErrorCode.VALIDATION_ERROR, message, field))


def _items(body: BatchRequestModel) -> list[BatchItem]:
    if body.requests is not None:
        if body.base is not None or body.sweep is not None:
            raise _invalid("send either requests, or a base request and a sweep", "requests")
        if not body.requests:
            raise _invalid("a batch needs at least one request", "requests")
        return listed(body.requests)
    if body.base is None:
        raise _invalid("send requests, or a base request (and a sweep)", "base")
    try:
        return expand(body.base, body.sweep or {})
    except KinoptError as exc:
        raise ServiceError(422, exc.detail) from None


def _validated(items: list[BatchItem], settings: Settings) -> list[BatchEntry]:
    """Every request checked as ``POST /v1/jobs`` checks one; a 422 names it (``requests[i].<field>``)."""
    entries = []
    for item in items:
        prefix = f"requests[{item.index}]"
        try:
            model = PlanRequestModel.model_validate(item.request)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"])
            raise _invalid(
                f"{first['msg']} (request {item.index}, params {item.params})", f"{prefix}.{where}"
            ) from None
        try:
            check_limits(model, settings, settings.max_job_budget_s, "jobs")
            validate_problem(model)
        except ServiceError as exc:
            field = f"{prefix}.{exc.error.field}" if exc.error.field else prefix
            raise ServiceError(exc.status, ErrorDetail(exc.error.code, exc.error.message, field)) from None
        entries.append(BatchEntry(item.params, model.model_dump(mode="json"), model.options.budget_s))
    return entries


def batch_model(rec: BatchRecord) -> BatchModel:
    counts = {str(s): 0 for s in JobState}
    for job in rec.jobs:
        counts[str(job.state)] += 1
    done = sum(counts[str(s)] for s in JobState if s.terminal)
    return BatchModel(
        id=rec.id,
        created_at=rec.created_at,
        total=len(rec.jobs),
        counts=counts,
        finished=done == len(rec.jobs),
        progress=done / len(rec.jobs),
        job_ids=[j.id for j in rec.jobs],
    )


@router.post(
    "/v1/batches", operation_id="submit_batch", status_code=202, response_model=BatchModel, responses=ERRORS
)
async def submit_batch(
    response: Response, body: BatchRequestModel, settings: SettingsDep, manager: ManagerDep
) -> BatchModel:
    """Accept a batch: 202 with its Location. Every request is checked first (a 422 names the one at fault)
    and all are stored before this answers."""
    entries = await asyncio.to_thread(_validated, _items(body), settings)
    rec = await manager.submit_batch(entries)
    response.headers["Location"] = f"/v1/batches/{rec.id}"
    return batch_model(rec)


@router.get("/v1/batches/{batch_id}", operation_id="get_batch", response_model=BatchModel, responses=ERRORS)
async def get_batch(batch_id: str, manager: ManagerDep) -> BatchModel:
    """The batch's progress: counts by state."""
    return batch_model(await manager.batch(batch_id, with_results=False))


@router.get(
    "/v1/batches/{batch_id}/results",
    operation_id="batch_results",
    response_class=Response,
    responses={
        200: {"content": {"application/x-ndjson": {}, "text/csv": {}}, "description": "one line per plan"},
        **ERRORS,
    },
)
async def batch_results(
    batch_id: str,
    manager: ManagerDep,
    format: Annotated[
        Literal["jsonl", "csv"], Query(description="JSON lines (full answers) or CSV")
    ] = "jsonl",
) -> Response:
    """One line per plan, in the batch's order, finished or not (``state``): JSON lines with the full answer,
    or CSV with its main figures."""
    rec = await manager.batch(batch_id, with_results=True)
    rows = [
        result_row(i, params, str(job.state), job.result, job.error, job.id)
        for i, (params, job) in enumerate(zip(rec.params, rec.jobs, strict=True))
    ]
    if format == "csv":
        return Response(to_csv(rows), media_type="text/csv")
    return Response(to_jsonl(rows), media_type="application/x-ndjson")
