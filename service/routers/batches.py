"""``/v1/batches``: many plans at once, listed or swept from a base request (``service.batch``); their
progress; their results as JSON lines or CSV. A batch's plans are ordinary jobs (``/v1/jobs/{id}`` works on
each), stored together before the 202."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError

from kinopt.core.errors import ErrorCode, ErrorDetail, KinoptError
from kinopt.planning.format import NO_TEXT_OR_BOOL, GoalModel, PlanRequestModel, StartModel, field_path
from kinopt.service.batch import MAX_BATCH, BatchItem, expand, listed, result_row, to_csv, to_jsonl
from kinopt.service.deps import ManagerDep, SettingsDep
from kinopt.service.errors import ServiceError, ServiceErrorCode
from kinopt.service.job import JobRecord, JobState
from kinopt.service.limits import check_limits, validate_problem
from kinopt.service.models import ErrorResponse
from kinopt.service.routers.openapi import ERRORS
from kinopt.service.settings import Settings
from kinopt.service.store import BatchEntry, BatchRecord

router = APIRouter(tags=["batches"])


class SweepModel(BaseModel):
    """A sweep over a base request: the batch is the product of the lists given (each key optional): seeds
    (``options.seed``), start states, goal regions, and ``grid``: dotted request paths to lists of values."""

    model_config = ConfigDict(extra="forbid")

    seeds: list[Annotated[int, Field(ge=0, le=2**32 - 1), NO_TEXT_OR_BOOL]] | None = Field(
        default=None, min_length=1, max_length=MAX_BATCH
    )
    starts: list[StartModel] | None = Field(default=None, min_length=1, max_length=MAX_BATCH)
    goals: list[GoalModel] | None = Field(default=None, min_length=1, max_length=MAX_BATCH)
    grid: dict[str, Annotated[list[Any], Field(min_length=1, max_length=MAX_BATCH)]] | None = Field(
        default=None,
        description='dotted request paths to lists of values, e.g. {"options.ocp_intervals": [20, 40]}; a '
        "request a value makes invalid is refused with code invalid_sweep",
    )


# Listed requests per batch: what a request body can carry (``KINOPT_MAX_BODY_BYTES``, 1 MiB by default, holds
# about 100 requests of a furnished lab); larger batches are sweeps, or several batches.
MAX_LISTED = 100


class BatchListModel(BaseModel):
    """The plan requests of the batch, listed (each as for ``POST /v1/jobs``; at most :data:`MAX_LISTED`)."""

    model_config = ConfigDict(extra="forbid")

    requests: list[PlanRequestModel] = Field(min_length=1, max_length=MAX_LISTED)


class BatchSweepModel(BaseModel):
    """A ``base`` request and a ``sweep`` over it."""

    model_config = ConfigDict(extra="forbid")

    base: PlanRequestModel
    sweep: SweepModel = Field(default_factory=SweepModel)


def _batch_kind(body: Any) -> str:
    """The body's kind, by the key it carries (the tag names no field: ``service.handlers`` drops it)."""
    return "listed" if isinstance(body, dict) and "requests" in body else "swept"


# Listed requests, or a base and a sweep: exclusive (each model forbids the other's keys), one schema each.
BatchRequestModel = Annotated[
    Annotated[BatchListModel, Tag("listed")] | Annotated[BatchSweepModel, Tag("swept")],
    Discriminator(_batch_kind),
]
BATCH_ERRORS = {**ERRORS, 404: {"model": ErrorResponse, "description": "no such batch"}}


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


def _items(body: BatchListModel | BatchSweepModel, settings: Settings) -> list[BatchItem]:
    if isinstance(body, BatchListModel):
        return listed([r.model_dump(mode="json") for r in body.requests])
    try:
        return expand(
            body.base.model_dump(mode="json"),
            body.sweep.model_dump(mode="json", exclude_none=True),
            max_bytes=settings.max_batch_bytes,
        )
    except KinoptError as exc:
        raise ServiceError(422, exc.detail) from None


def _validated(items: list[BatchItem], settings: Settings) -> list[BatchEntry]:
    """Every request checked as ``POST /v1/jobs`` checks one; a 422 names it (``requests.<i>.<field>``). A
    request the sweep's grid made invalid is refused with ``invalid_sweep`` (the schema cannot say which values
    a dotted path takes)."""
    entries = []
    for item in items:
        prefix = f"requests.{item.index}"
        try:
            model = PlanRequestModel.model_validate(item.request)
        except ValidationError as exc:  # only a grid value can do this: listed and base requests are typed
            first = exc.errors()[0]
            where = field_path(first["loc"])
            message = f"{first['msg']} (request {item.index}, params {item.params})"
            raise ServiceError(
                422, ErrorDetail(ServiceErrorCode.INVALID_SWEEP, message, f"{prefix}.{where}")
            ) from None
        try:
            check_limits(model, settings, settings.max_job_budget_s, "jobs")
            validate_problem(model)
        except ServiceError as exc:
            field = f"{prefix}.{exc.error.field}" if exc.error.field else prefix
            raise ServiceError(exc.status, ErrorDetail(exc.error.code, exc.error.message, field)) from None
        entries.append(BatchEntry(item.params, model.model_dump(mode="json"), model.options.budget_s))
    return entries


def _elapsed_s(job: JobRecord) -> float | None:
    """The job's wall time in its planner [s], from its (last) start to its end; None until it has both."""
    if job.started_at is None or job.finished_at is None:
        return None
    return max(job.finished_at - job.started_at, 0.0)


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
    # The sweep's expansion too (thousands of request copies): off the event loop, which answers /healthz.
    entries = await asyncio.to_thread(lambda: _validated(_items(body, settings), settings))
    rec = await manager.submit_batch(entries)
    response.headers["Location"] = f"/v1/batches/{rec.id}"
    return batch_model(rec)


@router.post(
    "/v1/batches/{batch_id}/cancel",
    operation_id="cancel_batch",
    response_model=BatchModel,
    responses=BATCH_ERRORS,
)
async def cancel_batch(batch_id: str, manager: ManagerDep) -> BatchModel:
    """Cancel every job of the batch that has not finished (queued ones at once, running ones once their
    planner has stopped); finished jobs keep their answers. The batch as it is then."""
    return batch_model(await manager.cancel_batch(batch_id))


@router.get(
    "/v1/batches/{batch_id}", operation_id="get_batch", response_model=BatchModel, responses=BATCH_ERRORS
)
async def get_batch(batch_id: str, manager: ManagerDep) -> BatchModel:
    """The batch's progress: counts by state."""
    return batch_model(await manager.batch(batch_id, with_results=False))


@router.get(
    "/v1/batches/{batch_id}/results",
    operation_id="batch_results",
    response_class=Response,
    responses={
        200: {"content": {"application/x-ndjson": {}, "text/csv": {}}, "description": "one line per plan"},
        **BATCH_ERRORS,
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
        result_row(i, params, str(job.state), job.result, job.error, job.id, _elapsed_s(job))
        for i, params, job in zip(rec.indices, rec.params, rec.jobs, strict=True)
    ]
    if format == "csv":
        return Response(to_csv(rows), media_type="text/csv")
    return Response(to_jsonl(rows), media_type="application/x-ndjson")
