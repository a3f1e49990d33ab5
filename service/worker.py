"""Work done in the planning worker processes: parse, plan, answer, all as plain JSON-able data.

Planning is CPU-bound; the HTTP event loop hands the request dict to a process pool and awaits the answer.
"""

from __future__ import annotations

import logging
from typing import Any

from core.errors import KinoptError
from ocp.pipeline import plan
from service.schemas import PlanRequestModel, response_model, to_problem

log = logging.getLogger(__name__)


def warm_up() -> None:
    """Import the heavy modules (casadi, fcl) once per worker process, before the first request."""
    import casadi  # noqa: F401
    import fcl  # noqa: F401


def run_plan(request: dict[str, Any]) -> dict[str, Any]:
    """Plan one request. Returns ``{"ok": response}`` or ``{"error": {code, message, field}}``."""
    try:
        req = PlanRequestModel.model_validate(request)
        problem, options = to_problem(req)
        result = plan(problem, options)
    except KinoptError as exc:
        return {"error": exc.to_dict()}
    except Exception as exc:  # a bug, not bad input: log it, answer a typed error rather than a dead worker
        log.exception("planning failed")
        return {
            "error": {"code": "internal_error", "message": f"{type(exc).__name__}: {exc}", "field": None},
            "status": 500,
        }
    return {"ok": response_model(result).model_dump(mode="json")}
