"""AssetStore: uploaded meshes, clouds and OctoMaps, stored by their content's SHA-256 beside the job store.

An asset is checked when it is uploaded (read with the planner's own readers: a file it cannot plan with is
refused then, 422, not at plan time) and limited in bytes (413) and in triangles or points (422
``resource_limit``). Files are ``<dir>/<sha256>.<type>`` with a ``<sha256>.json`` of their metadata; the
planner's workers find them by id through ``KINOPT_ASSET_STORE`` (``core.geometry.asset``). The same bytes
uploaded twice are one asset.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from kinopt.core.errors import InvalidAssetError, InvalidRequestError, KinoptError, ResourceLimitError
from kinopt.core.geometry.asset import CLOUD_TYPES, MESH_TYPES, OCTOMAP_TYPES, read_octomap
from kinopt.core.geometry.mesh import read_mesh
from kinopt.core.geometry.pointcloud import read_points

TYPES = tuple(dict.fromkeys(MESH_TYPES + CLOUD_TYPES + OCTOMAP_TYPES))
MAX_HEADER_BYTES = 1 << 20
"""A PLY header (up to ``end_header``) longer than this is refused: comments do not need a megabyte."""


def ply_elements(data: bytes, where: str) -> dict[str, int]:
    """The element counts a PLY header declares (``element vertex 50`` -> {"vertex": 50}), read up to its
    ``end_header`` line whatever its length (at most :data:`MAX_HEADER_BYTES`); a typed error for a file that
    is no PLY header."""
    end = data.find(b"end_header", 0, MAX_HEADER_BYTES)
    if not data.startswith(b"ply") or end < 0:
        raise InvalidAssetError(
            f"{where} is no PLY file (no 'ply' ... 'end_header' header within {MAX_HEADER_BYTES} bytes)",
            field="file",
        )
    counts: dict[str, int] = {}
    for line in data[:end].splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == b"element":
            try:
                counts[words[1].decode("ascii", "replace")] = int(words[2])
            except ValueError:
                raise InvalidAssetError(
                    f"{where}: the PLY header's element {words[1].decode('ascii', 'replace')!r} has no count",
                    field="file",
                ) from None
    return counts


def _off_counts(data: bytes) -> tuple[int, int] | None:
    """(vertices, faces) of an OFF file's counts line (after the ``OFF`` keyword, on its line or the next
    line that is no comment), or None when the head is not that (the reader then says why)."""
    words: list[bytes] = []
    for line in data[:65536].splitlines()[:64]:
        words += line.split(b"#", 1)[0].split()
        if len(words) >= 3 and words[0].upper().endswith(b"OFF"):
            break
    if len(words) < 3 or not words[0].upper().endswith(b"OFF"):
        return None
    try:
        return int(words[1]), int(words[2])
    except ValueError:
        return None


def _stl_triangles(data: bytes) -> int | None:
    """The triangle count a binary STL declares after its 80-byte header (None for an ASCII STL)."""
    if len(data) < 84:
        return None
    (count,) = struct.unpack_from("<I", data, 80)
    if data.lstrip()[:5].lower() == b"solid" and len(data) != 84 + 50 * count:
        return None  # ASCII ("solid name ..."); a binary STL may also begin so, and then its size matches
    return int(count)


def _npy_points(data: bytes) -> int | None:
    """Rows of an ``.npy`` array from its header (None when the header is not readable: the reader says why)."""
    try:
        fh = io.BytesIO(data)
        version = np.lib.format.read_magic(fh)
        read = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape = read(fh)[0]
    except Exception:  # a bad header is the full reader's to describe
        return None
    return int(shape[0]) if shape else None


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
        """(triangles, points) of an upload; typed errors for an unreadable file or one over the limits. The
        counts a header declares (binary STL, OFF, PLY, NPY) are checked before the file is parsed."""
        triangles = points = 0
        try:
            mesh = kind in MESH_TYPES and kind != "ply"
            if kind == "ply":
                declared = ply_elements(data, filename)
                mesh = declared.get("face", 0) > 0  # faces make a PLY a mesh; vertices alone a cloud
                self._check(declared.get("face", 0), declared.get("vertex", 0) if not mesh else 0, filename)
            elif kind == "stl":
                self._check(_stl_triangles(data) or 0, 0, filename)
            elif kind == "off":
                self._check((_off_counts(data) or (0, 0))[1], 0, filename)
            elif kind == "npy":
                self._check(0, _npy_points(data) or 0, filename)
            if kind in OCTOMAP_TYPES:
                with tempfile.NamedTemporaryFile(suffix=".bt") as fh:  # octomap reads files only
                    fh.write(data)
                    fh.flush()
                    points = len(read_octomap(fh.name, filename)[1])
            elif mesh:
                triangles = len(read_mesh(data, kind, filename)[1])
            else:
                points = len(read_points(data, kind, filename))
        except ResourceLimitError:
            raise
        except KinoptError as exc:
            raise InvalidRequestError(exc.message, field="file", code=exc.code) from None
        self._check(triangles, points, filename)
        return triangles, points

    def _check(self, triangles: int, points: int, filename: str) -> None:
        if triangles > self.max_triangles:
            raise ResourceLimitError(
                f"{filename} has {triangles} triangles, over the limit of {self.max_triangles}", field="file"
            )
        if points > self.max_points:
            raise ResourceLimitError(
                f"{filename} has {points} points, over the limit of {self.max_points}", field="file"
            )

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
