"""What the OpenAPI document says beyond the types: the documented error answers and the request example."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from kinopt.service.models import ErrorResponse

# The repository's example (from a source checkout); an installed package falls back to a small one.
_EXAMPLE_PATH = Path(__file__).resolve().parents[2] / "examples" / "lab.json"


def _example() -> dict[str, Any]:
    try:
        return dict(json.loads(_EXAMPLE_PATH.read_text()))
    except OSError:
        return {
            "scene": {"room": {"min": [0, 0, 0], "max": [10, 6, 3]}, "obstacles": []},
            "start": {"position": [0.6, 0.6, 1.0]},
            "goal": {"position": [9.4, 5.4, 1.5], "radius": 0.3},
        }


PLAN_EXAMPLES: dict[str, Any] = {"lab": {"summary": "examples/lab.json", "value": _example()}}

Responses = dict[int | str, dict[str, Any]]

ERRORS: Responses = {
    code: {"model": ErrorResponse, "description": desc}
    for code, desc in {
        401: "no or bad API key (when keys are configured)",
        413: "body too large",
        422: "invalid request (code and field given)",
        429: "queue full: retry after the Retry-After header's seconds",
        503: "shutting down, or the planning worker died: retry",
    }.items()
}
TIMEOUT: Responses = {504: {"model": ErrorResponse, "description": "no answer in time"}}
JOB_ERRORS: Responses = {401: ERRORS[401], 404: {"model": ErrorResponse, "description": "no such job"}}
# Routes answering text (HTML, SSE, Prometheus) still answer errors as JSON: say so explicitly, or the error
# responses would be documented with the route's own media type.
TEXT_ROUTE_ERRORS: Responses = {
    code: {
        "description": desc,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}},
    }
    for code, desc in (
        (401, ERRORS[401]["description"]),
        (404, "no such job"),
        (422, "invalid parameter"),
    )
}
