"""A job as the service keeps it: its state (:class:`JobState`), its stored record and its event-log entries;
a batch's entries and stored record (jobs grouped by a batch id).

Plain dataclasses with no storage behind them: the store (``service.store``), the HTTP models and the SDK share
them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class JobState(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self in (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


STATE_EVENT = "state"  # the kind of the events the store writes itself (alongside core.progress.EventKind)


@dataclass(frozen=True)
class JobRecord:
    """One job. Times are ``time.time()`` [s]; ``result`` is the plan answer (JSON), ``error`` as stored
    (``ErrorDetail.to_dict()``: read it back with ``ErrorDetail.from_dict``); ``result`` is only loaded by
    :meth:`JobStore.get`; ``request`` is None in a summary (``JobStore.list_jobs``, a batch without results),
    which never reads it."""

    seq: int
    id: str
    state: JobState
    request: dict[str, Any] | None
    budget_s: float
    created_at: float
    started_at: float | None
    finished_at: float | None
    attempts: int
    plan_status: str | None
    error: dict[str, Any] | None
    result: dict[str, Any] | None

    def full_request(self) -> dict[str, Any]:
        """The request of a full record (:meth:`JobStore.get`, a claimed job); a summary has none."""
        if self.request is None:
            raise LookupError(f"job {self.id}: a summary record carries no request")
        return self.request


@dataclass(frozen=True)
class EventRecord:
    """One progress or state event of a job; ``seq`` counts from 1 per job (the SSE ``id``)."""

    seq: int
    kind: str
    stage: str
    data: dict[str, Any]
    wall_time: float


@dataclass(frozen=True)
class BatchEntry:
    """One request of a batch to store: the sweep's values for it, the request, its budget [s]."""

    params: dict[str, Any]
    request: dict[str, Any]
    budget_s: float


@dataclass(frozen=True)
class BatchRecord:
    """A stored batch: its jobs in the batch's order, each with its sweep values (``params``) and its place in
    the batch as submitted (``indices``: a deleted job leaves its index out, the others keep theirs)."""

    id: str
    created_at: float
    params: list[dict[str, Any]]
    jobs: list[JobRecord]
    indices: list[int] = field(default_factory=list)
