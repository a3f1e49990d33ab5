"""``/v1/assets``: upload by content hash, limits (413, 422), metadata and delete; plan requests that reference
an asset by id (and never by a server-side file); the SDK's ``upload_asset`` against a live server planning the
mesh lab to optimal."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from kinopt.service.app import create_app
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
