"""API keys: off by default; when configured, 401 without a valid key on every route but /healthz (and the
OpenAPI document); CORS headers only for configured origins."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from kinopt.service.app import create_app
from kinopt.service.middleware import ApiKeyMiddleware
from kinopt.service.settings import Settings

KEYS = "alpha-key-1,beta-key-2"


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    db = tmp_path_factory.mktemp("auth") / "jobs.db"
    settings = Settings(workers=1, db_path=db, api_keys=KEYS, cors_origins="https://ops.example")
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/v1/version"),
        ("GET", "/metrics"),
        ("GET", "/v1/jobs"),
        ("GET", "/v1/jobs/x"),
        ("DELETE", "/v1/jobs/x"),
        ("POST", "/v1/jobs/x/cancel"),
        ("GET", "/v1/jobs/x/events"),
        ("GET", "/v1/jobs/x/view"),
        ("POST", "/v1/plan"),
        ("POST", "/v1/jobs"),
        ("GET", "/no/such/route"),
    ],
)
def test_no_key_is_401(secured: TestClient, method: str, path: str) -> None:
    r = secured.request(method, path)
    assert r.status_code == 401, r.text
    assert r.json()["error"]["code"] == "unauthorized"
    assert r.json()["error"]["field"] == "authorization"
    assert r.headers["www-authenticate"].startswith("Bearer")


@pytest.mark.parametrize(
    "headers",
    [
        {"Authorization": "Bearer alpha-key-"},  # a prefix of a key
        {"Authorization": "Bearer alpha-key-1x"},
        {"Authorization": "Basic alpha-key-1"},
        {"X-API-Key": ""},
        {"X-API-Key": "alpha-key-1,beta-key-2"},  # the whole setting is not a key
    ],
)
def test_wrong_key_is_401(secured: TestClient, headers: dict[str, str]) -> None:
    assert secured.get("/v1/jobs", headers=headers).status_code == 401


@pytest.mark.parametrize(
    "headers",
    [
        {"Authorization": "Bearer alpha-key-1"},
        {"authorization": "bearer beta-key-2"},
        {"X-API-Key": "beta-key-2"},
    ],
)
def test_valid_key_passes(secured: TestClient, headers: dict[str, str]) -> None:
    r = secured.get("/v1/jobs", headers=headers)
    assert r.status_code == 200, r.text
    assert r.json() == {"items": [], "next_cursor": None}
    assert secured.get("/v1/jobs/nope", headers=headers).status_code == 404


def test_health_and_openapi_are_public(secured: TestClient) -> None:
    assert secured.get("/healthz").status_code == 200
    ready = secured.get("/readyz")  # load balancers probe without a key (503 while the worker starts)
    assert ready.status_code in (200, 503) and ready.json()["status"] in ("ready", "not_ready")
    assert secured.get("/openapi.json").status_code == 200
    assert secured.get("/docs").status_code == 200
    assert secured.get("/docs/static/swagger-ui-bundle.js").status_code == 200


def test_key_checked_before_the_body_is_read(secured: TestClient) -> None:
    r = secured.post("/v1/plan", content=b"x" * 2_000_000, headers={"content-type": "application/json"})
    assert r.status_code == 401  # not 413: unauthenticated clients learn nothing about limits


def test_cors_for_configured_origin_only(secured: TestClient) -> None:
    pre = {"Access-Control-Request-Method": "POST"}
    ok = secured.options("/v1/jobs", headers={"Origin": "https://ops.example", **pre})
    assert ok.status_code == 200
    assert ok.headers["access-control-allow-origin"] == "https://ops.example"
    other = secured.options("/v1/jobs", headers={"Origin": "https://evil.example", **pre})
    assert "access-control-allow-origin" not in other.headers


def test_comparison_checks_every_key() -> None:
    # constant-time: hmac.compare_digest against each configured key, no early exit on the first match
    mw = ApiKeyMiddleware(app=lambda *a: None, keys=["k1", "k2", "k3"])  # type: ignore[arg-type]
    assert mw._valid(b"k3") and mw._valid(b"k1") and not mw._valid(b"k") and not mw._valid(b"")


def test_settings_parse_key_lists(tmp_path: Path) -> None:
    s = Settings(api_keys=" a , b,,c ", cors_origins="", db_path=tmp_path / "x.db")
    assert s.api_key_list == ["a", "b", "c"]
    assert s.cors_origin_list == []
