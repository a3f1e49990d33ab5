"""Property-based requests from the OpenAPI document (schemathesis) against a live server: no 5xx, and every
answer matches the documented status codes, content types and schemas. Bounded: a fixed number of examples
per operation, and a server whose caps keep each plan short."""

from __future__ import annotations

from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.service.conftest import LiveServer

EXAMPLES_PER_OPERATION = 40


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    d = tmp_path_factory.mktemp("fuzz")
    srv = LiveServer(
        d / "jobs.db",
        d / "server.log",
        workers=1,
        KINOPT_MAX_SYNC_BUDGET_S="1",
        KINOPT_MAX_JOB_BUDGET_S="1",
        KINOPT_MAX_QUEUE="4",
        KINOPT_MAX_OBSTACLES="20",
        KINOPT_MAX_OCP_INTERVALS="40",
    )
    srv.start()
    yield srv
    srv.stop()


def test_api_conforms_and_never_5xx(fuzz_server: LiveServer) -> None:
    # The operations are driven one by one with their hypothesis strategies (schemathesis' pytest plugin,
    # ``from_fixture``, does not run under pytest 9).
    schema = schemathesis.openapi.from_url(f"{fuzz_server.url}/openapi.json")
    checks = [
        not_a_server_error,
        status_code_conformance,
        content_type_conformance,
        response_schema_conformance,
    ]
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10  # every route of the document is fuzzed, whatever was added since
    tried: dict[str, int] = {}
    for operation in operations:
        _fuzz(operation, checks, tried)
    assert all(n >= 1 for n in tried.values()), tried


def _fuzz(operation: Any, checks: list[Any], tried: dict[str, int]) -> None:
    label = f"{operation.method.upper()} {operation.path}"
    tried[label] = 0

    @given(case=operation.as_strategy())
    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def run(case: Any) -> None:
        tried[label] += 1
        case.call_and_validate(checks=checks, timeout=60)

    run()
