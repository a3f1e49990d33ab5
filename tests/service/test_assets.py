"""``/v1/assets``: upload by content hash, limits (413, 422), metadata and delete; plan requests that reference
an asset by id (and never by a server-side file); the SDK's ``upload_asset`` against a live server planning the
mesh lab to optimal."""

from __future__ import annotations

import asyncio
import copy
import hashlib
import io
import json
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from kinopt.service.app import create_app
from kinopt.service.assets import AssetStore
from kinopt.service.client import InvalidRequestError, KinoptClient
from kinopt.service.settings import Settings
from kinopt.service.store import SqliteJobStore
from tests.service.fakes import CANNED, AnsweringExecutor

ROOT = Path(__file__).resolve().parents[2]
STL = (ROOT / "examples" / "mesh_lab.stl").read_bytes()


def _app(tmp_path: Path, **settings: Any) -> Any:
    s = Settings(db_path=tmp_path / "jobs.db", workers=1, **settings)
    return create_app(s, SqliteJobStore(tmp_path / "jobs.db"), AnsweringExecutor())


def _mesh_request(asset_id: str) -> dict[str, Any]:
    body = json.loads((ROOT / "examples" / "mesh_lab.json").read_text())
    ob = body["scene"]["obstacles"][0]
    del ob["file"]
    ob["asset_id"] = asset_id
    body["options"]["budget_s"] = 5.0
    return body


def test_upload_get_and_delete_by_content_hash(tmp_path):
    with TestClient(_app(tmp_path)) as c:
        r = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL)
        assert r.status_code == 201, r.text
        info = r.json()
        assert info["id"] == hashlib.sha256(STL).hexdigest()
        assert (info["triangles"], info["points"], info["file_type"], info["bytes"]) == (
            72,
            0,
            "stl",
            len(STL),
        )
        again = c.post("/v1/assets", params={"filename": "other-name.stl"}, content=STL)
        assert again.status_code == 200 and again.json()["id"] == info["id"]
        assert c.get(f"/v1/assets/{info['id']}").json()["filename"] == "lab.stl"
        assert (tmp_path / "assets" / f"{info['id']}.stl").read_bytes() == STL
        assert c.delete(f"/v1/assets/{info['id']}").status_code == 204
        r = c.get(f"/v1/assets/{info['id']}")
        assert r.status_code == 404 and r.json()["error"]["field"] == "asset_id"
        assert c.delete(f"/v1/assets/{info['id']}").status_code == 404


@pytest.mark.parametrize("index", [7, -9])
def test_a_ply_face_past_its_vertices_is_refused_by_name(tmp_path, index):
    ply = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
        f"3 0 1 {index}\n"
    ).encode()
    with TestClient(_app(tmp_path)) as c:
        r = c.post("/v1/assets", params={"filename": "bad.ply"}, content=ply)
        assert r.status_code == 422, r.text
        error = r.json()["error"]
        assert (error["code"], error["field"]) == ("invalid_asset", "file")
        assert f"refers to vertex {index}" in error["message"] and "3 vertices" in error["message"]


def test_a_cloud_upload_counts_its_points(tmp_path):
    data = (ROOT / "examples" / "mesh_lab_cloud.xyz").read_bytes()
    with TestClient(_app(tmp_path)) as c:
        r = c.post("/v1/assets", params={"filename": "scan.xyz"}, content=data)
        assert r.status_code == 201 and r.json()["points"] == len(data.splitlines())


def test_limits_and_bad_files(tmp_path):
    with TestClient(_app(tmp_path, max_asset_bytes=2048, max_triangles=50)) as c:
        r = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL)
        assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
    with TestClient(_app(tmp_path, max_triangles=50)) as c:
        r = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL)
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "resource_limit" and r.json()["error"]["field"] == "file"
        assert "72 triangles" in r.json()["error"]["message"]
        r = c.post("/v1/assets", params={"filename": "lab.dwg"}, content=b"x" * 100)
        assert r.status_code == 422 and r.json()["error"]["field"] == "filename"
        r = c.post("/v1/assets", params={"filename": "broken.obj"}, content=b"this is no mesh")
        assert r.status_code == 422 and "broken.obj" in r.json()["error"]["message"]
        r = c.post("/v1/assets", params={"filename": "empty.xyz"}, content=b"# nothing\n")
        assert r.status_code == 422 and "no points" in r.json()["error"]["message"]
        assert not list((tmp_path / "assets").glob("*.obj"))  # nothing refused is stored


def test_plan_requests_reference_assets_by_id_only(tmp_path):
    with TestClient(_app(tmp_path)) as c:
        asset_id = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL).json()["id"]
        assert c.post("/v1/plan", json=_mesh_request(asset_id)).json() == CANNED
        r = c.post("/v1/plan", json=_mesh_request("0" * 64))
        assert r.status_code == 422 and r.json()["error"]["field"] == "scene.obstacles.0.asset_id"
        assert r.json()["error"]["code"] == "asset_not_found"
        with_file = json.loads((ROOT / "examples" / "mesh_lab.json").read_text())
        r = c.post("/v1/plan", json=with_file)
        assert r.status_code == 422 and r.json()["error"]["field"] == "scene.obstacles.0.file"
        assert r.json()["error"]["code"] == "file_not_allowed"
        # Start inside the table: 422 with the planner's code and field (jobs are checked before queuing).
        inside = copy.deepcopy(_mesh_request(asset_id))
        inside["start"]["position"] = [6.0, 3.5, 0.4]
        r = c.post("/v1/jobs", json=inside)
        assert r.status_code == 422 and r.json()["error"]["code"] == "start_in_collision"


def test_a_millimetre_upload_gets_the_unit_hint(tmp_path):
    big = trimesh.creation.box(extents=(800.0, 600.0, 300.0))
    big.apply_translation((4000.0, 3000.0, 1500.0))
    data = trimesh.exchange.stl.export_stl(big)
    with TestClient(_app(tmp_path)) as c:
        asset_id = c.post("/v1/assets", params={"filename": "crate.stl"}, content=data).json()["id"]
        body = _mesh_request(asset_id)
        r = c.post("/v1/plan", json=body)
        assert r.status_code == 422 and r.json()["error"]["field"] == "scene.obstacles.0.units"
        body["scene"]["obstacles"][0]["units"] = "mm"
        assert c.post("/v1/plan", json=body).json() == CANNED


@pytest.mark.slow
def test_the_sdk_uploads_and_a_live_server_plans_the_mesh_lab(make_server):
    srv = make_server(workers=1).start()
    with KinoptClient(srv.url, timeout_s=120.0) as client:
        asset = client.upload_asset(ROOT / "examples" / "mesh_lab.stl")
        assert asset.triangles == 72
        body = _mesh_request(asset.id)
        body["options"]["budget_s"] = 30.0  # the first plan in a lab builds its distance field
        resp = client.plan(body)
        assert resp.status == "optimal", resp.reason
        assert resp.certificate is not None and resp.certificate.passed
        assert np.isclose(resp.duration_s, 7.0, atol=0.2)
        client.delete_asset(asset.id)
        with pytest.raises(InvalidRequestError):
            client.plan(body)


# --- header limits before parsing, the parse off the event loop, readers' refusals (probe D01, D02, D07, D15) --
def _ply(elements: str, body: str, comment: str = "") -> bytes:
    head = f"ply\nformat ascii 1.0\n{comment}{elements}end_header\n"
    return (head + body).encode()


_VERTEX = "element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
_FACE = "element face {n}\nproperty list uchar int vertex_indices\n"


def _npy_header(shape: tuple[int, ...]) -> bytes:
    fh = io.BytesIO()
    np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return fh.getvalue()


@pytest.mark.parametrize(
    ("filename", "data", "says"),
    [
        ("big.stl", b"\0" * 80 + struct.pack("<I", 3_000_000) + b"garbage", "3000000 triangles"),
        ("big.off", b"OFF\n# a comment\n10 2000000 0\nnot numbers at all\n", "2000000 triangles"),
        ("big.ply", _ply(_VERTEX.format(n=3) + _FACE.format(n=5000), "garbage"), "5000 triangles"),
        ("big.ply", _ply(_VERTEX.format(n=9000), "garbage"), "9000 points"),
        ("big.npy", _npy_header((9000, 3)) + b"short", "9000 points"),
    ],
)
def test_counts_a_header_declares_are_refused_before_parsing(tmp_path, filename, data, says):
    # The bodies are garbage: a parse would say "cannot read"; the header's count is refused first.
    with TestClient(_app(tmp_path, max_triangles=1000, max_points=1000)) as c:
        r = c.post("/v1/assets", params={"filename": filename}, content=data)
        assert r.status_code == 422, r.text
        error = r.json()["error"]
        assert (error["code"], error["field"]) == ("resource_limit", "file")
        assert says in error["message"] and filename in error["message"]


def test_the_upload_is_parsed_off_the_event_loop(tmp_path, monkeypatch):
    loops: list[bool] = []
    inspect = AssetStore._inspect

    def spy(self: AssetStore, *args: Any) -> tuple[int, int]:
        try:
            asyncio.get_running_loop()
            loops.append(True)
        except RuntimeError:  # no loop in this thread: a worker thread
            loops.append(False)
        return inspect(self, *args)

    monkeypatch.setattr(AssetStore, "_inspect", spy)
    with TestClient(_app(tmp_path)) as c:
        assert c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL).status_code == 201
    assert loops == [False]


def _npy(array: Any) -> bytes:
    fh = io.BytesIO()
    np.save(fh, array)
    return fh.getvalue()


def _stl(*corners: tuple[float, float, float]) -> bytes:
    return b"\0" * 80 + struct.pack("<I", 1) + struct.pack("<12fH", 0, 0, 0, *sum(corners, ()), 0)


def _npz() -> bytes:
    fh = io.BytesIO()
    np.savez(fh, a=np.zeros((5, 3)))
    return fh.getvalue()


@pytest.mark.parametrize(
    ("filename", "data", "says"),
    [
        ("cloud.npy", _npz(), "no .npy array"),
        ("rec.npy", _npy(np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])), "real numbers"),
        ("cplx.npy", _npy(np.ones((5, 3), dtype=complex) * (1 + 2j)), "complex128"),
        ("nan.npy", _npy(np.array([[0.0, 0, 0], [1, np.nan, 1], [2, 2, 2]])), "point 1 is [1.0, nan, 1.0]"),
        ("nan.stl", _stl((float("nan"), 0, 0), (1, 0, 0), (0, 1, 0)), "must be finite"),
        ("zero.stl", _stl((0, 0, 0), (0, 0, 0), (0, 0, 0)), "no triangle of non-zero area"),
        ("line.stl", _stl((0, 0, 0), (1, 0, 0), (2, 0, 0)), "no triangle of non-zero area"),
    ],
)
def test_files_the_planner_cannot_use_are_refused_at_upload_with_the_reason(tmp_path, filename, data, says):
    with TestClient(_app(tmp_path)) as c:
        r = c.post("/v1/assets", params={"filename": filename}, content=data)
        assert r.status_code == 422, r.text
        error = r.json()["error"]
        assert (error["code"], error["field"]) == ("invalid_asset", "file")
        assert says in error["message"], error["message"]


def test_a_ply_is_a_mesh_by_its_face_element_whatever_its_header_says_or_its_length(tmp_path):
    rng = np.random.default_rng(0)
    pts = "".join(f"{x} {y} {z}\n" for x, y, z in rng.uniform(1, 3, (50, 3)))
    cloud = _ply(_VERTEX.format(n=50), pts, comment="comment a scan of the surface of a wall\n")
    long = "".join(f"comment {'x' * 70} {k}\n" for k in range(80))  # a header of 6 KB
    tetra = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
    mesh = _ply(_VERTEX.format(n=4) + _FACE.format(n=4), tetra, comment=long)
    assert mesh.index(b"element face") > 4096
    with TestClient(_app(tmp_path, max_triangles=3)) as c:
        r = c.post("/v1/assets", params={"filename": "wall.ply"}, content=cloud)
        assert r.status_code == 201, r.text
        assert (r.json()["triangles"], r.json()["points"]) == (0, 50)
        r = c.post("/v1/assets", params={"filename": "tetra.ply"}, content=mesh)
        assert r.status_code == 422 and r.json()["error"]["code"] == "resource_limit", r.text
        assert "4 triangles" in r.json()["error"]["message"]
    with TestClient(_app(tmp_path)) as c:
        r = c.post("/v1/assets", params={"filename": "tetra.ply"}, content=mesh)
        assert r.status_code == 201, r.text
        assert (r.json()["triangles"], r.json()["points"]) == (4, 0)


# --- an asset a job holds, a job's view without its asset, fields and headers (probe D03, D16, D15c-e) -----------
class _BusyExecutor(AnsweringExecutor):
    """No worker ever idle: every job stays queued."""

    def idle(self) -> int:
        return 0

    def busy(self) -> int:
        return 1


def test_an_asset_a_queued_job_references_is_not_deleted(tmp_path):
    s = Settings(db_path=tmp_path / "jobs.db", workers=1)
    app = create_app(s, SqliteJobStore(tmp_path / "jobs.db"), _BusyExecutor())
    with TestClient(app) as c:
        asset_id = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL).json()["id"]
        other = c.post("/v1/assets", params={"filename": "scan.xyz"}, content=b"1 1 1\n2 2 2\n").json()["id"]
        job = c.post("/v1/jobs", json=_mesh_request(asset_id))
        assert job.status_code == 202 and job.json()["state"] == "queued", job.text
        r = c.delete(f"/v1/assets/{asset_id}")
        assert r.status_code == 409, r.text
        error = r.json()["error"]
        assert (error["code"], error["field"]) == ("asset_in_use", "asset_id")
        assert job.json()["id"] in error["message"] and "1 queued or running job" in error["message"]
        assert c.get(f"/v1/assets/{asset_id}").status_code == 200
        assert c.delete(f"/v1/assets/{other}").status_code == 204  # one no job names goes
        assert c.post(f"/v1/jobs/{job.json()['id']}/cancel").json()["state"] == "cancelled"
        assert c.delete(f"/v1/assets/{asset_id}").status_code == 204  # a finished job holds nothing


def test_the_view_of_a_job_whose_asset_was_deleted_names_the_asset(tmp_path):
    plan = json.loads((ROOT / "tests" / "service" / "data" / "rope_plan.json").read_text())
    del plan["request"]
    s = Settings(db_path=tmp_path / "jobs.db", workers=1)
    store = SqliteJobStore(tmp_path / "jobs.db")
    with TestClient(create_app(s, store, AnsweringExecutor())) as c:
        asset_id = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL).json()["id"]
        job = store.create_finished(_mesh_request(asset_id), 5.0, "optimal", plan)
        assert c.delete(f"/v1/assets/{asset_id}").status_code == 204
        r = c.get(f"/v1/jobs/{job.id}/view")
        assert r.status_code == 422, r.text
        error = r.json()["error"]
        assert (error["code"], error["field"]) == ("asset_not_found", "scene.obstacles.0.asset_id")


def test_an_asset_of_the_wrong_kind_names_asset_id(tmp_path):
    with TestClient(_app(tmp_path)) as c:
        asset_id = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL).json()["id"]
        body = _mesh_request(asset_id)
        body["scene"]["obstacles"][0] = {"type": "point_cloud", "asset_id": asset_id, "radius": 0.05}
        r = c.post("/v1/plan", json=body)
        assert r.status_code == 422, r.text
        assert r.json()["error"]["field"] == "scene.obstacles.0.asset_id"
        assert "unsupported file type 'stl'" in r.json()["error"]["message"]


def test_json_under_another_content_type_names_the_header(tmp_path):
    body = json.dumps(_mesh_request("0" * 64))
    with TestClient(_app(tmp_path)) as c:
        r = c.post("/v1/plan", content=body, headers={"Content-Type": "text/plain"})
        assert r.status_code == 422, r.text
        error = r.json()["error"]
        assert (error["code"], error["field"]) == ("validation_error", "Content-Type")
        assert "application/json" in error["message"] and "text/plain" in error["message"]


def test_head_on_the_probes(tmp_path):
    with TestClient(_app(tmp_path)) as c:
        assert c.head("/healthz").status_code == 200
        assert c.head("/readyz").status_code in (200, 503)


@pytest.mark.parametrize(("module", "path"), [("jobs", "/v1/jobs"), ("plan", "/v1/plan")])
def test_a_submits_limits_convert_its_assets_off_the_event_loop(tmp_path, monkeypatch, module, path):
    """The limits read and convert the request's meshes (2.5 s for a 327 680-triangle one): on the event loop
    that held ``/healthz`` as long. They run in a worker thread, as the planner's own checks do."""
    import importlib

    route = importlib.import_module(f"kinopt.service.routers.{module}")
    loops: list[bool] = []
    check = route.check_limits

    def spy(*args: Any) -> None:
        try:
            asyncio.get_running_loop()
            loops.append(True)
        except RuntimeError:  # no loop in this thread: a worker thread
            loops.append(False)
        check(*args)

    monkeypatch.setattr(route, "check_limits", spy)
    with TestClient(_app(tmp_path)) as c:
        asset = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL).json()["id"]
        r = c.post(path, json=_mesh_request(asset))
        assert r.status_code in (200, 202), r.text
    assert loops == [False]


@pytest.mark.live
def test_the_asset_readers_are_imported_when_the_server_starts(tmp_path):
    """A fresh server imported trimesh on its first upload (about 1.5 s, much of it holding the interpreter's
    lock: /healthz waited 2.2 s); it imports the readers at start-up, in a fresh interpreter as in production."""
    import subprocess
    import sys

    code = (
        "import sys; from fastapi.testclient import TestClient; from kinopt.service.app import create_app; "
        "from kinopt.service.settings import Settings; from kinopt.service.store import SqliteJobStore; "
        "from tests.service.fakes import AnsweringExecutor; "
        f"db = {str(tmp_path / 'jobs.db')!r}; "
        "before = 'trimesh' in sys.modules; "
        "app = create_app(Settings(db_path=db, workers=1), SqliteJobStore(db), AnsweringExecutor()); "
        "c = TestClient(app); c.__enter__(); "
        "print(before, all(m in sys.modules for m in ('trimesh', 'fcl', 'scipy.sparse.csgraph'))); c.__exit__(None, None, None)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.stdout.split() == ["False", "True"], out.stderr[-2000:]


def test_an_asset_a_synchronous_plan_not_yet_answered_references_is_not_deleted(tmp_path):
    """The delete checked the stored jobs only: a ``POST /v1/plan`` waiting in the queue lost its asset (204)
    and answered 422 ``asset_not_found`` later."""
    import threading

    s = Settings(db_path=tmp_path / "jobs.db", workers=1, sync_timeout_grace_s=0.5)
    app = create_app(s, SqliteJobStore(tmp_path / "jobs.db"), _BusyExecutor())
    with TestClient(app) as c:
        asset_id = c.post("/v1/assets", params={"filename": "lab.stl"}, content=STL).json()["id"]
        body = _mesh_request(asset_id)
        body["options"] = {**body.get("options", {}), "budget_s": 1.0}
        answers: list[int] = []
        waiting = threading.Thread(target=lambda: answers.append(c.post("/v1/plan", json=body).status_code))
        waiting.start()
        manager = app.state.manager
        deadline = time.monotonic() + 30.0
        while not manager.open_sync_requests() and time.monotonic() < deadline:
            time.sleep(0.01)  # a state to wait for: the plan in the queue
        (task_id, _), *_ = manager.open_sync_requests()
        r = c.delete(f"/v1/assets/{asset_id}")
        assert r.status_code == 409 and task_id in r.json()["error"]["message"], r.text
        waiting.join(60.0)
        assert answers == [504]  # the busy executor never ran it; its client gave up
        assert manager.open_sync_requests() == []
        assert c.delete(f"/v1/assets/{asset_id}").status_code == 204
