"""Meshes and clouds in the 3-D viewer and the PNG, decimated for display."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from kinopt.core.geometry.mesh import posed_mesh
from kinopt.planning.format import PlanRequestModel, load_request
from kinopt.service.plot import plot_plan
from kinopt.service.viewer import MAX_MESH_TRIANGLES, build_figure

ROOT = Path(__file__).resolve().parents[2]


def _request(name: str) -> PlanRequestModel:
    raw = json.loads((ROOT / "examples" / name).read_text())
    for ob in raw["scene"]["obstacles"]:
        ob["file"] = str(ROOT / "examples" / ob["file"])
    return PlanRequestModel.model_validate(raw)


def test_the_viewer_draws_the_mesh_and_the_cloud():
    fig = build_figure(_request("mesh_lab.json"), None)
    (lab,) = [t for t in fig.data if t.name == "lab"]
    assert lab.type == "mesh3d" and len(lab.i) == 72
    fig = build_figure(_request("mesh_lab_cloud.json"), None)
    (scan,) = [t for t in fig.data if t.name == "lab-scan"]
    problem, _ = load_request(ROOT / "examples" / "mesh_lab_cloud.json")
    assert scan.type == "scatter3d" and 0 < len(scan.x) <= len(problem.scene.obstacles[0].points)


def test_a_large_mesh_is_decimated_for_display_keeping_the_largest_triangles():
    s = trimesh.creation.icosphere(subdivisions=6)  # 81 920 triangles
    ob = posed_mesh(
        np.vstack([s.vertices, [[5, 0, 0], [6, 0, 0], [5, 1, 0]]]),
        np.vstack([s.faces, [[len(s.vertices), len(s.vertices) + 1, len(s.vertices) + 2]]]),
        mode="surface",
    )
    v, f = ob.display(MAX_MESH_TRIANGLES)
    assert len(f) == MAX_MESH_TRIANGLES and f.max() < len(v)
    assert np.any(np.all(np.isclose(v[f], [[5, 0, 0], [6, 0, 0], [5, 1, 0]]), axis=(1, 2)))  # the big one


def test_the_png_draws_mesh_and_cloud_scenes(tmp_path):
    for name in ("mesh_lab.json", "mesh_lab_cloud.json"):
        problem, _ = load_request(ROOT / "examples" / name)
        png = tmp_path / f"{name}.png"
        plot_plan(problem, None, None, png, title=name)
        assert png.stat().st_size > 20_000
