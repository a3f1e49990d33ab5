"""Meshes, clouds and OctoMaps in the request format: files relative to the request, inline arrays, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from kinopt.core.errors import InvalidRequestError
from kinopt.core.geometry.asset import FILES_ENV
from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.pointcloud import PointCloudObstacle
from kinopt.planning.format import load_request, parse_request, request_model, to_problem

ROOT = Path(__file__).resolve().parents[2]


def _request(obstacle: dict) -> dict:
    return {
        "scene": {"room": {"min": [0, 0, 0], "max": [8, 6, 3]}, "obstacles": [obstacle]},
        "start": {"position": [1.0, 1.0, 1.0]},
        "goal": {"position": [7.0, 5.0, 1.5], "radius": 0.3},
    }


def _write(tmp_path: Path, name: str, obstacle: dict, mesh: trimesh.Trimesh | None = None) -> Path:
    if mesh is not None:
        mesh.export(tmp_path / obstacle["file"])
    path = tmp_path / name
    path.write_text(json.dumps(_request(obstacle)))
    return path


def test_the_mesh_lab_loads_with_its_file_relative_to_the_request():
    problem, _ = load_request(ROOT / "examples" / "mesh_lab.json")
    (ob,) = problem.scene.obstacles
    assert isinstance(ob, MeshObstacle) and ob.solid and len(ob.faces) == 6 * 12
    assert ob.aabb()[1] == pytest.approx([7.3, 6.0, 3.0])


def test_the_cloud_lab_loads():
    problem, _ = load_request(ROOT / "examples" / "mesh_lab_cloud.json")
    (ob,) = problem.scene.obstacles
    assert isinstance(ob, PointCloudObstacle) and len(ob.points) > 10000 and ob.radius == 0.06


def test_pose_scale_and_units_apply(tmp_path):
    box = trimesh.creation.box(extents=(400.0, 400.0, 400.0))  # millimetres
    ob = {
        "type": "mesh",
        "file": "crate.stl",
        "mode": "solid",
        "units": "mm",
        "position": [4, 3, 1],
        "rpy": [0, 0, 0.3],
        "scale": 2.0,
    }
    problem, _ = load_request(_write(tmp_path, "r.json", ob, box))
    lo, hi = problem.scene.obstacles[0].aabb()
    ext = 0.8 * (np.cos(0.3) + np.sin(0.3))
    assert hi - lo == pytest.approx([ext, ext, 0.8])
    assert (lo + hi) / 2 == pytest.approx([4, 3, 1])


def test_a_millimetre_mesh_in_a_metre_room_gets_a_hint(tmp_path):
    box = trimesh.creation.box(extents=(800.0, 500.0, 300.0))
    ob = {"type": "mesh", "file": "crate.stl", "mode": "solid", "position": [4, 3, 1]}
    with pytest.raises(InvalidRequestError) as err:
        load_request(_write(tmp_path, "r.json", ob, box))
    assert err.value.field == "scene.obstacles.0.units" and "'mm'" in err.value.message


def test_an_open_mesh_as_a_solid_names_the_asset_and_the_field(tmp_path):
    sheet = trimesh.Trimesh([[0, 0, 2.0], [8, 0, 2], [8, 6, 2], [0, 6, 2]], [[0, 1, 2], [0, 2, 3]])
    ob = {"type": "mesh", "file": "ceiling.stl", "mode": "solid"}
    with pytest.raises(InvalidRequestError) as err:
        load_request(_write(tmp_path, "r.json", ob, sheet))
    assert err.value.field == "scene.obstacles.0.mode" and "ceiling.stl" in err.value.message
    assert err.value.code == "invalid_asset"  # content no schema can tell: not a format error
    ob["mode"] = "surface"
    problem, _ = load_request(_write(tmp_path, "r.json", ob, sheet))
    assert problem.scene.clearance(np.array([4.0, 3.0, 1.5])) == pytest.approx(0.5)


def test_missing_file_unknown_type_and_two_sources_are_refused(tmp_path):
    with pytest.raises(InvalidRequestError) as err:
        load_request(_write(tmp_path, "r.json", {"type": "mesh", "file": "none.stl", "mode": "solid"}))
    assert err.value.field == "scene.obstacles.0.file" and err.value.code == "asset_not_found"
    (tmp_path / "x.dwg").write_bytes(b"nope")
    with pytest.raises(InvalidRequestError) as err:
        load_request(_write(tmp_path, "r.json", {"type": "mesh", "file": "x.dwg", "mode": "solid"}))
    assert "unsupported" in err.value.message
    both = {"type": "mesh", "file": "a.stl", "mode": "solid", "vertices": [[0, 0, 0]], "faces": [[0, 0, 0]]}
    with pytest.raises(InvalidRequestError) as err:
        parse_request(_request(both))
    assert err.value.field == "scene.obstacles.0"
    with pytest.raises(InvalidRequestError):
        parse_request(
            _request({"type": "point_cloud", "points": [[1, 1, 1]], "radius": 0.1, "voxel_size": 0.1})
        )
    with pytest.raises(InvalidRequestError) as err:
        parse_request(_request({"type": "mesh", "file": "a.stl"}))
    assert err.value.field == "scene.obstacles.0.mode"


def test_an_empty_cloud_file_is_refused(tmp_path):
    (tmp_path / "scan.xyz").write_text("# nothing\n")
    with pytest.raises(InvalidRequestError) as err:
        load_request(_write(tmp_path, "r.json", {"type": "point_cloud", "file": "scan.xyz", "radius": 0.05}))
    assert err.value.field == "scene.obstacles.0.file"


def test_inline_mesh_and_cloud_round_trip():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    mesh = {
        "type": "mesh",
        "mode": "solid",
        "vertices": (box.vertices + [4, 3, 1.5]).tolist(),
        "faces": box.faces.tolist(),
    }
    body = _request(mesh)
    body["scene"]["obstacles"].append(
        {"type": "point_cloud", "points": [[2, 4, 1], [2.1, 4, 1]], "voxel_size": 0.1}
    )
    problem, options = to_problem(parse_request(body))
    again, _ = to_problem(request_model(problem, options))
    assert again.scene.obstacles == problem.scene.obstacles
    assert again.scene.clearance(np.array([4.0, 3.0, 2.5])) == pytest.approx(0.5)


def test_a_server_refuses_file_references(tmp_path, monkeypatch):
    monkeypatch.setenv(FILES_ENV, "deny")
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    with pytest.raises(InvalidRequestError) as err:
        load_request(_write(tmp_path, "r.json", {"type": "mesh", "file": "c.stl", "mode": "solid"}, box))
    assert err.value.field == "scene.obstacles.0.file" and "asset_id" in err.value.message
    assert err.value.code == "file_not_allowed"


def test_octomap_leaves_become_voxels(tmp_path):
    octomap = pytest.importorskip("octomap")
    tree = octomap.OcTree(0.1)
    pts = np.array([[4.05, 3.05, 1.05], [4.15, 3.05, 1.05], [2.05, 2.05, 0.55]])
    for p in pts:
        tree.updateNode(p, True)
    tree.updateInnerOccupancy()
    tree.writeBinary(str(tmp_path / "lab.bt").encode())
    problem, _ = load_request(_write(tmp_path, "r.json", {"type": "octomap", "file": "lab.bt"}))
    (ob,) = problem.scene.obstacles
    assert isinstance(ob, PointCloudObstacle) and ob.kind == "octomap" and len(ob.points) == 3
    assert ob.voxel_sizes == pytest.approx([0.1] * 3)
    # 0.3 m above the top of the voxel at (4.05, 3.05, 1.05): its top is at 1.1.
    assert problem.scene.obstacle_distance(np.array([4.05, 3.05, 1.4])) == pytest.approx(
        0.3, abs=1e-6
    )  # float32 leaves


def test_the_resource_model_counts_triangles_and_points():
    import dataclasses

    from kinopt.core.errors import ResourceLimitError
    from kinopt.planning.resources import ResourceLimits, check_resources

    problem, options = load_request(ROOT / "examples" / "mesh_lab.json")
    assert check_resources(problem, options)["triangles"].amount == 72
    with pytest.raises(ResourceLimitError) as err:
        check_resources(problem, options, dataclasses.replace(ResourceLimits(), max_triangles=71))
    assert err.value.field == "scene.obstacles.0" and "72" in err.value.message
    cloud, options = load_request(ROOT / "examples" / "mesh_lab_cloud.json")
    n = len(cloud.scene.obstacles[0].points)
    assert check_resources(cloud, options)["points"].amount == n
    with pytest.raises(ResourceLimitError):
        check_resources(cloud, options, dataclasses.replace(ResourceLimits(), max_points=n - 1))
