"""Which refusals of a request the published schema calls valid are documented: shared by the property tests
(``test_property.py``) and the custom check of ``.ci/schemathesis``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from kinopt.planning.format import RULES_BEYOND_SCHEMA

# Codes that mean "the format let through what the code refuses" when a schema-valid request gets them: a
# validation error (unless of a rule the schema cannot express), or a core constructor refusing the scene or the
# bounds. Every other 422 code is a planner check (start or goal outside the room or in collision, start beyond
# the bounds) or a server limit (budget, obstacles, resources), which JSON Schema cannot know.
FORMAT_CODES = frozenset({"validation_error", "invalid_scene", "invalid_bounds"})


def refusal_gap(body: Mapping[str, Any]) -> str | None:
    """Why a 422 answer to a request the schema calls valid hides a rule from the schema (None: it does not)."""
    error = body["error"]
    if error["code"] not in FORMAT_CODES:
        return None
    types = {str(d.get("type")) for d in body.get("detail") or ()}
    if error["code"] == "validation_error" and types and types <= set(RULES_BEYOND_SCHEMA):
        return None
    return f"{error['code']} at {error['field']}: {error['message']} (types {sorted(types)})"
