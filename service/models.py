"""The service's own HTTP models: jobs and their events, replans, strikes and the error envelope.

The plan request and answer are the format's (``kinopt.planning.format``); these add what only the service has.
Light on purpose: the SDK imports this module (no casadi, FCL, scipy or sqlite3).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict

from kinopt.core.certificate import Certificate
from kinopt.core.errors import ErrorDetail
from kinopt.core.status import PlanStatus
from kinopt.planning.format import (
    MAX_MAGNITUDE,
    MAX_MOVING,
    NO_TEXT_OR_BOOL,
    MovingObstacleModel,
    PlanRequestModel,
    PlanResponseModel,
    StartModel,
    TrajectoryModel,
)
from kinopt.service.job import EventRecord, JobRecord, JobState


class _Answer(BaseModel):
    """An answer model; its validators are built on first use, so that importing the SDK stays fast."""

    model_config = ConfigDict(defer_build=True)


class ErrorResponse(_Answer):
    error: ErrorDetail
    detail: list[dict[str, Any]] | None = None


# --- jobs ----------------------------------------------------------------------------------------------------
class JobSummaryModel(_Answer):
    """A job without its request and result (as listed). Times are UTC; ``attempts`` counts starts."""

    id: str
    state: JobState
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int
    budget_s: float
    plan_status: PlanStatus | None
    error: ErrorDetail | None


class JobModel(JobSummaryModel):
    """A job: its request, and the plan answer once it has one (``succeeded``, or ``cancelled`` after the
    planner returned what it had)."""

    request: PlanRequestModel
    result: PlanResponseModel | None


class JobPageModel(_Answer):
    """Jobs newest first; pass ``next_cursor`` as ``cursor`` for the next page (null: no more)."""

    items: list[JobSummaryModel]
    next_cursor: str | None


class JobEventModel(_Answer):
    """One entry of a job's event log (the SSE ``data``). ``kind``: ``state`` (the job's state changed:
    ``data.state``), or the planner's ``stage_started``, ``stage_finished``, ``seed_found``, ``ocp_iteration``,
    ``final``. ``seq`` counts from 1 per job and is the SSE ``id``."""

    seq: int
    kind: str
    stage: str
    data: dict[str, Any]
    wall_time: float


def _utc(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, tz=UTC)


def job_summary_model(rec: JobRecord) -> JobSummaryModel:
    return JobSummaryModel(
        id=rec.id,
        state=rec.state,
        created_at=datetime.fromtimestamp(rec.created_at, tz=UTC),
        started_at=_utc(rec.started_at),
        finished_at=_utc(rec.finished_at),
        attempts=rec.attempts,
        budget_s=rec.budget_s,
        plan_status=PlanStatus(rec.plan_status) if rec.plan_status else None,
        error=ErrorDetail.from_dict(rec.error) if rec.error else None,
    )


def job_model(rec: JobRecord) -> JobModel:
    return JobModel(
        **job_summary_model(rec).model_dump(),
        request=PlanRequestModel.model_validate(rec.request),
        result=PlanResponseModel.model_validate(rec.result) if rec.result else None,
    )


def job_event_model(ev: EventRecord) -> JobEventModel:
    return JobEventModel(seq=ev.seq, kind=ev.kind, stage=ev.stage, data=ev.data, wall_time=ev.wall_time)


class ReadinessModel(_Answer):
    """``GET /readyz``: ``status`` ``ready`` (200) or ``not_ready`` (503); ``store`` and ``workers`` are "ok"
    or say what is wrong; ``workers_up`` of ``workers_expected`` planning workers are up."""

    status: Literal["ready", "not_ready"]
    store: str
    workers: str
    workers_up: int
    workers_expected: int


# --- replans and strikes ---------------------------------------------------------------------------------
class ReplanRequestModel(BaseModel):
    """time_s: now on the plan clock (t = 0 at the first plan's start) [s]; state: the measured state now;
    moving_obstacles: the updated predictions of every moving obstacle on the plan clock (omit to keep the
    current ones); start_delay_s: the new plan starts from the state predicted this far ahead along the current
    plan, which the drone keeps flying meanwhile [s]; deadline_s: planning budget (default: the start delay) [s];
    seed: random seed of the search. Numbers are strict as in the plan request (no strings or booleans)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, defer_build=True)

    time_s: Annotated[float, Strict(), Field(ge=0, le=MAX_MAGNITUDE)] = Field(
        description="now on the plan clock [s]: within the current plan (not expressible in JSON Schema: 422 "
        "naming time_s)"
    )
    state: StartModel
    moving_obstacles: list[MovingObstacleModel] | None = Field(default=None, max_length=MAX_MOVING)
    start_delay_s: Annotated[float, Strict(), Field(ge=0, le=10)] = 0.4
    deadline_s: Annotated[float, Strict(), Field(gt=0, le=60)] | None = None
    seed: Annotated[int, Field(ge=0, le=2**32 - 1), NO_TEXT_OR_BOOL] = 0


class ReplanResponseModel(_Answer):
    """plan_id: the new plan (replan from it next); start_time_s: where its trajectory begins on the plan clock;
    prefix: the committed motion from time_s to start_time_s (times from 0), flown from the measured state, and
    its certificate against the updated predictions; latency_s: planning wall time in the worker; on_time:
    latency within the start delay; plan: the new plan (its trajectory starts at the end of the prefix)."""

    plan_id: str
    parent_id: str
    time_s: float
    start_time_s: float
    start_delay_s: float
    latency_s: float
    on_time: bool
    prefix: TrajectoryModel
    prefix_certificate: Certificate
    plan: PlanResponseModel


class StrikeRequest(BaseModel):
    """sign: which motor went off (+1 or -1); state: the measured state, if the drone is off the plan;
    time_s: when the strike happened on the nominal plan's clock [s] (default: the planned crossing). Numbers are
    strict as in the plan request (``true`` is no sign)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, defer_build=True)

    sign: Annotated[Literal[1, -1], NO_TEXT_OR_BOOL]
    state: StartModel | None = None
    time_s: Annotated[float, Strict(), Field(ge=0, le=MAX_MAGNITUDE)] | None = None


class StrikeResponse(_Answer):
    """The plan after a strike (``planning.recovery``). ``status`` follows the certificate: ``optimal`` (verified,
    the solver converged), ``seed_only`` (verified, the solver stopped short), ``escape`` (no verified plan to
    the goal; a verified escape to hover instead) or ``no_solution`` (nothing verified: no trajectory);
    ``reason`` says why it is not ``optimal``. ``solver_status`` is the OCP's own status, reported as such.
    ``brake_s``: how long the drone brakes at full deceleration to come down to the broken bound [s];
    ``required_clearance_m``: the clearance the certificate demanded (less than the plan's margin only when
    the measured state was already closer to something) [m]."""

    plan_id: str
    sign: int
    source: Literal["stored", "resolved", "escape", "none"]
    status: PlanStatus
    reason: str = ""
    trajectory: TrajectoryModel | None
    certificate: Certificate | None
    solver_status: str
    solve_time_s: float
    iterations: int = 0
    brake_s: float = 0.0
    required_clearance_m: float = 0.0


class AssetModel(BaseModel):
    """An uploaded asset (``/v1/assets``): ``id`` (the SHA-256 of its bytes, what plan requests give as
    ``asset_id``), its file name and type, size [bytes], what it holds (triangles, points) and when it was
    stored (Unix time [s])."""

    id: str
    filename: str
    file_type: str
    bytes: int
    triangles: int
    points: int
    created: float
