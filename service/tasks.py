"""What the server hands a planning worker and what it gets back: one frozen dataclass per kind of task (the
:data:`Task` union) and the :class:`TaskOutcome`.

Every field is plain JSON data (the dicts are the requests, stored results and bodies as dumped by pydantic
with ``mode="json"``), so a task pickles across the worker pipes cheaply and the worker validates what it
receives again. The executor (``service.executor``) and the worker (``service.worker``) both import this module
and neither imports the other: light on purpose (no fastapi, casadi or fcl).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from kinopt.core.errors import ErrorDetail


@dataclass(frozen=True)
class PlanTask:
    """Plan one request. request: ``PlanRequestModel`` JSON (a synchronous plan or a job)."""

    request: dict[str, Any]


@dataclass(frozen=True)
class ReplanTask:
    """Replan along a stored plan (``service.replanning``). plan_request, plan_result: the stored job's request
    and result; replan: ``ReplanRequestModel`` JSON."""

    plan_request: dict[str, Any]
    plan_result: dict[str, Any]
    replan: dict[str, Any]


@dataclass(frozen=True)
class StrikeTask:
    """Re-solve the broken-motor plan from a measured state after a rope strike (``service.strike``).
    plan_id: the stored plan's id (echoed in the answer); plan_request, plan_result: its request and result;
    strike: ``StrikeRequest`` JSON, with a state."""

    plan_id: str
    plan_request: dict[str, Any]
    plan_result: dict[str, Any]
    strike: dict[str, Any]


Task = PlanTask | ReplanTask | StrikeTask


@dataclass(frozen=True)
class TaskOutcome:
    """How a task ended. ``response``: the task's answer (JSON) when it returned; otherwise ``error`` with the
    HTTP status it maps to (422 bad request, 499 cancelled, 500 bug, 503 crash or shutdown, 504 timeout);
    ``cancelled``: it was stopped by a cancel; ``killed``: its worker had to be killed (cancel grace or hard
    deadline passed)."""

    response: dict[str, Any] | None
    error: ErrorDetail | None
    http_status: int
    elapsed_s: float
    cancelled: bool = False
    killed: bool = False
