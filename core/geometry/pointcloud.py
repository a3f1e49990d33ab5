"""PointCloudObstacle: points from a depth camera or a LiDAR sweep (or an OctoMap's occupied leaves) as an
obstacle: a ball of ``radius`` around every point, or an axis-aligned cube of ``voxel_size`` (per point, in the
cloud's own frame) around every point.

Points are stored in the world frame after units, scale and pose; cubes keep the cloud frame's orientation
(``rotation``). Distances are exact (nearest neighbours on a KD-tree, ``core.geometry.cloudquery``, loaded on
first use: the request format imports this module and must stay free of scipy).
"""

from __future__ import annotations

import hashlib
import importlib
import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from kinopt.core.errors import InvalidAssetError
from kinopt.core.geometry.mesh import pose_matrix, unit_scale
from kinopt.core.vehicle import Array

if TYPE_CHECKING:
    from kinopt.core.geometry.cloudquery import CloudQuery

MAX_POINTS = 20_000_000  # a hard guard; the resource model (planning.resources) sets the served limit


@dataclass(frozen=True, eq=False)
class PointCloudObstacle:
    """Points (n, 3) [m] in the world frame, each a ball of ``radius`` [m] or, with ``voxel_sizes`` (n,) [m],
    a cube of that side aligned with ``rotation`` (3, 3) (cloud-to-world). ``kind`` is "point_cloud" or
    "octomap" (where it came from); ``source`` the file or asset (quoted in errors). Equal by digest."""

    points: Array
    radius: float = 0.0
    voxel_sizes: Array | None = None
    rotation: Array = field(default_factory=lambda: np.eye(3))
    name: str = ""
    source: str = ""
    kind: str = "point_cloud"
    digest: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        where = self.source or self.kind
        p = np.ascontiguousarray(np.asarray(self.points, dtype=float).reshape(-1, 3))
        if len(p) == 0:
            raise InvalidAssetError(f"{where}: the cloud has no points", field="points")
        if len(p) > MAX_POINTS:
            raise InvalidAssetError(f"{where}: more than {MAX_POINTS} points", field="points")
        if not np.all(np.isfinite(p)):
            raise InvalidAssetError(f"{where}: every point must be finite", field="points")
        sizes = None
        if self.voxel_sizes is not None:
            sizes = np.broadcast_to(np.asarray(self.voxel_sizes, dtype=float), (len(p),)).copy()
            if not (np.all(np.isfinite(sizes)) and np.all(sizes > 0)):
                raise InvalidAssetError(f"{where}: voxel sizes must be positive", field="voxel_size")
            sizes.setflags(write=False)
        elif not (math.isfinite(self.radius) and self.radius > 0):
            raise InvalidAssetError(f"{where}: give a positive radius or voxel_size", field="radius")
        R = np.asarray(self.rotation, dtype=float).reshape(3, 3)
        p.setflags(write=False)
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "voxel_sizes", sizes)
        object.__setattr__(self, "rotation", R)
        h = hashlib.sha256(p.tobytes())
        h.update(np.float64(self.radius).tobytes())
        h.update(R.tobytes())
        if sizes is not None:
            h.update(sizes.tobytes())
        object.__setattr__(self, "digest", h.hexdigest()[:32])

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PointCloudObstacle) and other.digest == self.digest

    def __hash__(self) -> int:
        return hash(("cloud", self.digest))

    def __reduce__(self) -> tuple[Any, ...]:
        return (
            PointCloudObstacle,
            (self.points, self.radius, self.voxel_sizes, self.rotation, self.name, self.source, self.kind),
        )

    @property
    def voxels(self) -> bool:
        return self.voxel_sizes is not None

    def half_reach(self) -> Array:
        """(n,) [m]: how far each point's shape reaches from it at most (radius, or half a cube diagonal)."""
        if self.voxel_sizes is None:
            return np.full(len(self.points), self.radius)
        return 0.5 * math.sqrt(3.0) * self.voxel_sizes

    def display(self, max_points: int = 20000) -> Array:
        """Points (m, 3) to draw: every k-th so that at most ``max_points`` (pictures only)."""
        step = max(1, -(-len(self.points) // max_points))
        return self.points[::step]

    def aabb(self) -> tuple[Array, Array]:
        r = float(self.half_reach().max())
        return self.points.min(axis=0) - r, self.points.max(axis=0) + r

    def query(self) -> CloudQuery:
        mod = importlib.import_module("kinopt.core.geometry.cloudquery")
        q: CloudQuery = mod.cloud_query(self)
        return q

    def signed_distance(self, p: Array, cap_m: float | None = None) -> Array:
        """p: (..., 3) [m] -> (...) [m], exact; negative inside a ball or cube (the deepest of them). With
        ``cap_m``, ``min(distance, cap_m)`` for balls (enough for a threshold below the cap, and cheaper)."""
        return self.query().signed_distance(p, cap_m)


def posed_cloud(
    points: Array,
    *,
    radius: float | None = None,
    voxel_size: float | Array | None = None,
    position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
    scale: float = 1.0,
    units: str = "m",
    name: str = "",
    source: str = "",
    kind: str = "point_cloud",
) -> PointCloudObstacle:
    """A cloud given in its own frame and unit: ``p_world = R (s p) + position``; radius and voxel size are in
    metres (after the pose, not scaled)."""
    s = unit_scale(units, scale, "")
    R, t = pose_matrix(position, rpy)
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if (radius is None) == (voxel_size is None):
        raise InvalidAssetError("give exactly one of radius and voxel_size", field="radius")
    sizes = None if voxel_size is None else np.asarray(voxel_size, dtype=float)
    return PointCloudObstacle((s * p) @ R.T + t, radius or 0.0, sizes, R, name, source, kind)


def read_points(data: bytes | str, file_type: str | None = None, source: str = "") -> Array:
    """Points (n, 3) of a cloud file: PLY (vertices), ``.xyz``/``.txt``/``.csv`` (three numbers a row; more
    columns are ignored), ``.npy``. By path or bytes (``file_type`` names the format)."""
    import io

    where = source or (data if isinstance(data, str) else "point cloud")
    kind = (file_type or (data.rsplit(".", 1)[-1] if isinstance(data, str) else "")).lower().lstrip(".")
    try:
        if kind == "npy":
            arr = np.load(data if isinstance(data, str) else io.BytesIO(data), allow_pickle=False)
        elif kind in ("xyz", "txt", "csv", "pts"):
            if isinstance(data, str):
                with open(data, "rb") as fh:
                    text = fh.read()
            else:
                text = data
            delim = "," if kind == "csv" else None
            with warnings.catch_warnings():  # an empty file is refused below, with the source named
                warnings.simplefilter("ignore", UserWarning)
                arr = np.loadtxt(io.BytesIO(text), delimiter=delim, ndmin=2, comments="#")
            arr = arr[:, :3] if arr.size else np.zeros((0, 3))
        else:
            import trimesh  # lazy: PLY and other point formats

            src = data if isinstance(data, str) else io.BytesIO(data)
            loaded = trimesh.load(src, file_type=None if isinstance(data, str) else kind, process=False)
            arr = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))))
    except Exception as exc:  # the readers raise many types for a bad file
        raise InvalidAssetError(f"cannot read point cloud {where}: {exc}", field="file") from None
    if not isinstance(arr, np.ndarray):  # np.load of a .npz (a zip of arrays) gives an archive
        raise InvalidAssetError(
            f"{where} is no .npy array (an .npz archive?): save one (n, 3) array with numpy.save",
            field="file",
        )
    if arr.dtype.kind not in "iuf":  # complex (its imaginary part would be dropped), structured, text, bool
        raise InvalidAssetError(
            f"{where} holds {arr.dtype} values: points must be real numbers (an (n, 3) float array)",
            field="file",
        )
    arr = np.asarray(arr, dtype=float)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InvalidAssetError(f"{where} holds no (n, 3) points", field="file")
    if len(arr) == 0:
        raise InvalidAssetError(f"{where}: the cloud has no points", field="file")
    arr = arr[:, :3]
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InvalidAssetError(
            f"{where}: point {row} is {arr[row].tolist()}: every point must be finite "
            f"({int(bad.sum())} of {len(arr)} are not)",
            field="file",
        )
    return arr
