"""AssetStore: uploaded meshes, clouds and OctoMaps, stored by their content's SHA-256 beside the job store.

An asset is checked when it is uploaded (read with the planner's own readers: a file it cannot plan with is
refused then, 422, not at plan time) and limited in bytes (413) and in triangles or points (422
``resource_limit``). Files are ``<dir>/<sha256>.<type>`` with a ``<sha256>.json`` of their metadata; the
planner's workers find them by id through ``KINOPT_ASSET_STORE`` (``core.geometry.asset``). The same bytes
uploaded twice are one asset.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from kinopt.core.errors import InvalidAssetError, InvalidRequestError, KinoptError, ResourceLimitError
from kinopt.core.geometry.asset import CLOUD_TYPES, MESH_TYPES, OCTOMAP_TYPES, read_octomap
from kinopt.core.geometry.mesh import read_mesh
from kinopt.core.geometry.pointcloud import read_points

TYPES = tuple(dict.fromkeys(MESH_TYPES + CLOUD_TYPES + OCTOMAP_TYPES))


@dataclass(frozen=True)
class AssetInfo:
    """id: SHA-256 of the bytes; file_type: the format (file extension); bytes: size; triangles and points:
    what it holds (a PLY may hold both: faces make it a mesh); created: Unix time [s]."""

    id: str
    filename: str
    file_type: str
    bytes: int
    triangles: int
    points: int
    created: float


class AssetStore:
    """Assets in ``directory`` (created on first use)."""

    def __init__(self, directory: Path, max_triangles: int, max_points: int) -> None:
        self.directory = Path(directory)
        self.max_triangles, self.max_points = max_triangles, max_points

    def _path(self, asset_id: str, suffix: str) -> Path:
        return self.directory / f"{asset_id}.{suffix}"

    def put(self, data: bytes, filename: str) -> tuple[AssetInfo, bool]:
        """Store ``data`` (a file named ``filename``, whose extension names its format): (info, created)."""
        kind = filename.rsplit(".", 1)[-1].lower() if "." in filename else ""
        if kind not in TYPES:
            raise InvalidAssetError(
                f"unsupported file type {kind!r}: one of {', '.join(TYPES)}", field="filename"
            )
        asset_id = hashlib.sha256(data).hexdigest()
        known = self.get(asset_id)
        if known is not None:
            return known, False
        triangles, points = self._inspect(data, kind, filename)
        info = AssetInfo(asset_id, filename, kind, len(data), triangles, points, time.time())
        self.directory.mkdir(parents=True, exist_ok=True)
        # Written under a temporary name and renamed: a reader never sees half a file.
        for suffix, payload in ((kind, data), ("json", json.dumps(asdict(info)).encode())):
            fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".upload-")
            with os.fdopen(fd, "wb") as fh:
                fh.write(payload)
            os.replace(tmp, self._path(asset_id, suffix))
        return info, True

    def _inspect(self, data: bytes, kind: str, filename: str) -> tuple[int, int]:
        """(triangles, points) of an upload; typed errors for an unreadable file or one over the limits."""
        triangles = points = 0
        try:
            if kind in OCTOMAP_TYPES:
                with tempfile.NamedTemporaryFile(suffix=".bt") as fh:  # octomap reads files only
                    fh.write(data)
                    fh.flush()
                    points = len(read_octomap(fh.name, filename)[1])
            elif kind in MESH_TYPES and kind != "ply" or kind == "ply" and b"face" in data[:4096]:
                triangles = len(read_mesh(data, kind, filename)[1])
            else:
                points = len(read_points(data, kind, filename))
        except KinoptError as exc:
            raise InvalidRequestError(exc.message, field="file", code=exc.code) from None
        if triangles > self.max_triangles:
            raise ResourceLimitError(
                f"{filename} has {triangles} triangles, over the limit of {self.max_triangles}", field="file"
            )
        if points > self.max_points:
            raise ResourceLimitError(
                f"{filename} has {points} points, over the limit of {self.max_points}", field="file"
            )
        return triangles, points

    def get(self, asset_id: str) -> AssetInfo | None:
        if len(asset_id) != 64 or any(c not in "0123456789abcdef" for c in asset_id):
            return None
        try:
            meta = json.loads(self._path(asset_id, "json").read_text())
        except (OSError, ValueError):
            return None
        return AssetInfo(**meta)

    def delete(self, asset_id: str) -> bool:
        info = self.get(asset_id)
        if info is None:
            return False
        for suffix in (info.file_type, "json"):
            self._path(asset_id, suffix).unlink(missing_ok=True)
        return True
