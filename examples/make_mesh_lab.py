"""Write the mesh lab: a room of 8 x 6 x 3 m split by a partition wall with a doorway, two shelves and a table,
as one triangle mesh (``mesh_lab.stl``, a watertight solid of disjoint boxes), as a point cloud sampled on
the same surfaces (``mesh_lab_cloud.xyz``), and the same boxes as primitives (``mesh_lab_primitives.json``,
for the benchmark). Reproducible (no randomness) and small; run from anywhere:

    python examples/make_mesh_lab.py

The request files ``mesh_lab.json`` and ``mesh_lab_cloud.json`` reference the generated files.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
ROOM = ((0.0, 0.0, 0.0), (8.0, 6.0, 3.0))
# (name, centre, size) [m]; disjoint (a solid mesh of overlapping parts would have faces inside it).
BOXES = [
    ("partition-south", (4.0, 1.25, 1.5), (0.2, 2.5, 3.0)),  # the wall at x = 4, doorway y in (2.5, 3.7)
    ("partition-north", (4.0, 4.85, 1.5), (0.2, 2.3, 3.0)),
    ("lintel", (4.0, 3.1, 2.65), (0.2, 1.18, 0.7)),  # above the doorway (2.3 m high)
    ("shelf-west", (1.5, 5.6, 1.0), (2.0, 0.5, 2.0)),
    ("shelf-east", (6.5, 0.4, 0.9), (1.6, 0.5, 1.8)),
    ("table", (6.0, 3.5, 0.4), (1.4, 0.9, 0.8)),
]
CLOUD_SPACING_M = 0.08
CLOUD_RADIUS_M = 0.06


def lab_mesh() -> trimesh.Trimesh:
    parts = [
        trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(c))
        for _, c, size in BOXES
    ]
    return trimesh.util.concatenate(parts)


def surface_points(spacing: float) -> np.ndarray:
    """Points on every box face on a square lattice of ``spacing`` [m] (edges included)."""
    pts = []
    for _, c, size in BOXES:
        lo, hi = np.asarray(c) - 0.5 * np.asarray(size), np.asarray(c) + 0.5 * np.asarray(size)
        axes = [
            np.linspace(lo[i], hi[i], max(int(np.ceil((hi[i] - lo[i]) / spacing)), 1) + 1) for i in range(3)
        ]
        for i in range(3):
            for side in (lo[i], hi[i]):
                a, b = (axes[j] for j in range(3) if j != i)
                g = np.stack(np.meshgrid(a, b, indexing="ij"), axis=-1).reshape(-1, 2)
                p = np.insert(g, i, side, axis=1)
                pts.append(p)
    return np.unique(np.round(np.concatenate(pts), 6), axis=0)


def request(obstacle: dict[str, object]) -> dict[str, object]:
    return {
        "scene": {"room": {"min": list(ROOM[0]), "max": list(ROOM[1])}, "obstacles": [obstacle]},
        "start": {"position": [1.2, 1.0, 1.2], "yaw": 0.0, "pitch": 0.0, "speed": 0.0},
        "goal": {"position": [6.8, 2.0, 1.4], "radius": 0.3},
        "options": {"seed": 0, "budget_s": 30.0},
    }


def main(out: Path = HERE) -> None:
    mesh = lab_mesh()
    mesh.export(out / "mesh_lab.stl")
    np.savetxt(out / "mesh_lab_cloud.xyz", surface_points(CLOUD_SPACING_M), fmt="%.3f")
    (out / "mesh_lab.json").write_text(
        json.dumps(
            request({"type": "mesh", "name": "lab", "file": "mesh_lab.stl", "mode": "solid"}), indent=2
        )
        + "\n"
    )
    cloud = {
        "type": "point_cloud",
        "name": "lab-scan",
        "file": "mesh_lab_cloud.xyz",
        "radius": CLOUD_RADIUS_M,
    }
    (out / "mesh_lab_cloud.json").write_text(json.dumps(request(cloud), indent=2) + "\n")
    prim = request({})
    prim["scene"]["obstacles"] = [  # type: ignore[index]
        {"type": "box", "name": n, "center": list(c), "size": list(s)} for n, c, s in BOXES
    ]
    (out / "mesh_lab_primitives.json").write_text(json.dumps(prim, indent=2) + "\n")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
