"""``GET /v1/jobs/{id}/setpoints``: the numbers of the library function, through HTTP and the SDK, in every
format; 404, 409 and 422 naming the field (no planning: a stored finished job, an executor without processes)."""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from kinopt.core.errors import InvalidRequestError
from kinopt.core.frames import FrameTransform
from kinopt.core.setpoints import ARRAY_FIELDS, Setpoints
from kinopt.planning import mavlink
from kinopt.planning.export import CSV_COLUMNS, ExportFormat, ros_document, setpoints
from kinopt.service.app import create_app
from kinopt.service.client import ApiError, KinoptClient
from kinopt.service.settings import Settings
from kinopt.service.store import SqliteJobStore
from tests.service.fakes import AnsweringExecutor

ROPE_PLAN: dict[str, Any] = json.loads(
    (Path(__file__).resolve().parent / "data" / "rope_plan.json").read_text()
)
ROPE_ANSWER = {k: v for k, v in ROPE_PLAN.items() if k != "request"}


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, str, SqliteJobStore]]:
    """A test client of an app holding the rope plan as a finished job (at most 5000 setpoints a request)."""
    db = tmp_path_factory.mktemp("setpoints") / "jobs.db"
    store = SqliteJobStore(db)
    done = store.create_finished(ROPE_PLAN["request"], 5.0, "optimal", ROPE_ANSWER)
    app = create_app(Settings(db_path=db, workers=1, max_setpoints=5000), store, AnsweringExecutor())
    with TestClient(app) as client:
        yield client, done.id, store


def test_http_sdk_and_library_give_the_same_numbers(served: tuple[TestClient, str, SqliteJobStore]) -> None:
    client, job_id, _ = served
    params = {"rate_hz": 200, "frame": "ned", "origin_x_m": 1.0, "origin_y_m": -0.5, "rotation_deg": 30.0}
    r = client.get(f"/v1/jobs/{job_id}/setpoints", params={**params, "part": "plus"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/json")
    http = Setpoints.from_dict(r.json())
    with KinoptClient("http://testserver", transport=client._transport, max_retries=0) as kc:
        sdk = kc.setpoints(job_id, 200, "ned", part="plus", origin_m=(1.0, -0.5, 0.0), rotation_deg=30.0)
    lib = setpoints(
        ROPE_PLAN, 200, "ned", part="plus", origin_m=(1.0, -0.5, 0.0), rotation_rad=math.radians(30)
    )
    assert (
        http.transform
        == sdk.transform
        == lib.transform
        == FrameTransform("ned", (1.0, -0.5, 0.0), lib.transform.rotation_rad)
    )
    assert len(lib) == 1624 and lib.sign == 1
    for name in ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(http, name), getattr(lib, name), err_msg=name)
        np.testing.assert_array_equal(getattr(sdk, name), getattr(lib, name), err_msg=name)
        assert isinstance(getattr(sdk, name), np.ndarray)


def test_every_format_streams_the_same_numbers(served: tuple[TestClient, str, SqliteJobStore]) -> None:
    client, job_id, store = served
    url = f"/v1/jobs/{job_id}/setpoints"
    lib = setpoints(ROPE_PLAN, 50, "ned")
    csv = client.get(url, params={"format": "csv", "frame": "ned"})
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    header, _, body = csv.text.partition("\n")
    assert header.split(",") == list(CSV_COLUMNS)
    rows = np.loadtxt(io.StringIO(body), delimiter=",")
    np.testing.assert_allclose(rows[:, 1:4], lib.position, rtol=1e-8, atol=1e-9)

    px4 = client.get(url, params={"format": "px4"})  # NED by default
    assert px4.headers["content-type"].startswith("application/x-ndjson")
    lines = [json.loads(x) for x in px4.text.splitlines()]
    assert len(lines) == len(lib) and lines[1]["timestamp"] == 20_000
    np.testing.assert_array_equal([m["position"] for m in lines], lib.position)

    ros = client.get(url, params={"format": "ros"})  # ENU by default, streamed in chunks: the same text
    enu = setpoints(ROPE_PLAN, 50, "enu")
    assert ros.content == json.dumps(ros_document(enu)).encode()
    assert len(ros.json()["path"]["poses"]) == len(lib)
    arrays = client.get(url, params={"format": "json", "frame": "ned"})
    assert arrays.json() == json.loads(json.dumps(lib.to_dict()))

    tlog = client.get(url, params={"format": "mavlink"})
    assert tlog.headers["content-type"] == "application/octet-stream"
    assert tlog.headers["content-disposition"].endswith('.tlog"')
    path = store.path.with_suffix(".tlog")
    path.write_bytes(tlog.content)
    msgs = mavlink.read_tlog(path)
    assert len(msgs) == len(lib)
    np.testing.assert_allclose([m.z for m in msgs], lib.position[:, 2], rtol=1e-6, atol=1e-6)


def test_the_body_is_written_only_as_it_streams() -> None:
    """``body_chunks`` does no work when called (the route calls it on the event loop); Starlette pulls each
    chunk in its thread pool. A ROS body of NED setpoints fails only at its first chunk, not before."""
    from kinopt.service.setpoints import body_chunks

    ned = setpoints(ROPE_PLAN, 50, "ned")
    for fmt in ExportFormat:
        chunks = body_chunks(ned, fmt)  # no error, no work yet
        if fmt is ExportFormat.ROS:
            with pytest.raises(InvalidRequestError, match="ros setpoints are defined in"):
                next(chunks)


def _error(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    return dict(r.json()["error"])


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"rate_hz": 0}, "rate_hz"),
        ({"rate_hz": 1001}, "rate_hz"),
        ({"rate_hz": "nan"}, "rate_hz"),
        ({"rotation_deg": "inf"}, "rotation_deg"),
        ({"origin_x_m": "nan"}, "origin_x_m"),
        ({"format": "bag"}, "format"),
        ({"frame": "ecef"}, "frame"),
        ({"part": "branch"}, "part"),
        ({"rotation_deg": 720}, "rotation_deg"),
    ],
)
def test_bad_parameters_are_422_naming_the_field(
    served: tuple[TestClient, str, SqliteJobStore], params: dict[str, Any], field: str
) -> None:
    client, job_id, _ = served
    error = _error(client.get(f"/v1/jobs/{job_id}/setpoints", params=params), 422)
    assert error["field"] == field and error["code"] == "validation_error"
    if params.get(field) in (
        "nan",
        "inf",
    ):  # the reason is the value's, not a bound it cannot be compared with
        assert "finite" in error["message"], error["message"]


def test_limits_frames_parts_and_states(served: tuple[TestClient, str, str, SqliteJobStore]) -> None:
    client, job_id, store = served
    url = f"/v1/jobs/{job_id}/setpoints"
    # the server's max_setpoints (5000): 10.78 s at 250 Hz is 2698 samples, at 1 kHz 10 786
    assert client.get(url, params={"rate_hz": 250}).status_code == 200
    error = _error(client.get(url, params={"rate_hz": 1000}), 422)
    assert error["code"] == "resource_limit" and error["field"] == "rate_hz"
    assert "10786 samples" in error["message"]
    # a format in a frame it is not defined in
    error = _error(client.get(url, params={"format": "px4", "frame": "lab"}), 422)
    assert error == {"code": "unsupported_frame", "field": "frame", "message": error["message"]}
    assert (
        _error(client.get(url, params={"format": "ros", "frame": "ned"}), 422)["code"] == "unsupported_frame"
    )
    # unknown job, a job without a plan yet, a plan without that part
    assert _error(client.get("/v1/jobs/nope/setpoints"), 404)["code"] == "not_found"
    queued = store.create(ROPE_PLAN["request"], 5.0)  # stored behind the manager's back: stays queued
    assert _error(client.get(f"/v1/jobs/{queued.id}/setpoints"), 409)["code"] == "job_not_finished"
    failed = store.create_finished(
        ROPE_PLAN["request"], 5.0, "no_solution", {**ROPE_ANSWER, "trajectory": None}
    )
    error = _error(client.get(f"/v1/jobs/{failed.id}/setpoints"), 409)
    assert error["code"] == "no_trajectory" and error["field"] == "part"
    with KinoptClient("http://testserver", transport=client._transport, max_retries=0) as kc:
        with pytest.raises(ApiError) as e:
            kc.setpoints(failed.id)
        assert e.value.status == 409 and e.value.field == "part"
        # its seed is still there, verified
        assert len(kc.setpoints(failed.id, 10, part="seed")) == len(setpoints(ROPE_PLAN, 10, part="seed"))
