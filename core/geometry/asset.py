"""Where a mesh, cloud or OctoMap's data comes from: a file (relative to the request file) or an uploaded asset
(by its content's SHA-256, in the asset directory), read once and cached per process.

The asset directory is the service's (``service.assets``), told to every process through the environment
(:data:`ASSETS_DIR_ENV`); a server refuses ``file`` references (:data:`FILES_ENV` = "deny"), which would read
its own disk. File reading is lazy (trimesh, octomap-python): the request format imports this module.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import ErrorCode, InvalidAssetError, InvalidRequestError
from kinopt.core.geometry.mesh import read_mesh
from kinopt.core.geometry.pointcloud import read_points
from kinopt.core.memo import Memo
from kinopt.core.vehicle import Array

ASSETS_DIR_ENV = "KINOPT_ASSET_STORE"  # set by the service for its workers (not a setting)
FILES_ENV = "KINOPT_ASSET_FILES"
MESH_TYPES = ("stl", "obj", "ply", "glb", "gltf", "off")
CLOUD_TYPES = ("ply", "xyz", "txt", "csv", "pts", "npy")
OCTOMAP_TYPES = ("bt",)
_CACHED = 8
_T = TypeVar("_T")
_CACHE: Memo[tuple[str, ...], tuple[NDArray[Any], ...]] = Memo(_CACHED)


@dataclass(frozen=True)
class AssetSource:
    """Exactly one of a file path and an uploaded asset's id."""

    file: str | None = None
    asset_id: str | None = None


def asset_path(asset_id: str, directory: str | None = None) -> str | None:
    """The stored file of an uploaded asset (``<dir>/<id>.<type>``), or None when there is none."""
    root = directory or os.environ.get(ASSETS_DIR_ENV)
    if not root or not all(c in "0123456789abcdef" for c in asset_id) or len(asset_id) != 64:
        return None
    hits = [p for p in glob.glob(os.path.join(root, asset_id + ".*")) if not p.endswith(".json")]
    return hits[0] if hits else None


def _resolve(source: AssetSource, base_dir: str | None, kinds: tuple[str, ...]) -> tuple[str, str, str]:
    """(path, file type, name for messages) of a source; typed errors naming the field."""
    if source.asset_id is not None:
        path = asset_path(source.asset_id)
        if path is None:
            raise InvalidRequestError(
                f"no uploaded asset {source.asset_id}", field="asset_id", code=ErrorCode.ASSET_NOT_FOUND
            )
        where = f"asset {source.asset_id[:12]}"
    else:
        assert source.file is not None
        if os.environ.get(FILES_ENV) == "deny":
            raise InvalidRequestError(
                "this server reads no files: upload the asset (POST /v1/assets) and give asset_id",
                field="file",
                code=ErrorCode.FILE_NOT_ALLOWED,
            )
        path = source.file if base_dir is None else os.path.join(base_dir, source.file)
        if not os.path.isfile(path):
            raise InvalidRequestError(f"no file {source.file}", field="file", code=ErrorCode.ASSET_NOT_FOUND)
        where = os.path.basename(source.file)
    kind = path.rsplit(".", 1)[-1].lower() if "." in os.path.basename(path) else ""
    if kind not in kinds:
        raise InvalidAssetError(
            f"{where}: unsupported file type {kind!r} (one of {', '.join(kinds)})", field=_field(source)
        )
    return path, kind, where


def _field(source: AssetSource) -> str:
    """The field a request gave the source in: what errors about its content name."""
    return "asset_id" if source.asset_id is not None else "file"


def _read(source: AssetSource, read: Callable[[], _T]) -> _T:
    """``read()``, its errors about the file naming the field the source was given in (``asset_id``)."""
    try:
        return read()
    except InvalidAssetError as exc:
        if exc.field == "file" and source.asset_id is not None:
            raise InvalidAssetError(exc.message, field="asset_id") from None
        raise


def _cached(key: tuple[str, ...], load: object) -> tuple[NDArray[Any], ...]:
    assert callable(load)
    return _CACHE.get_or_build(key, load)


def _key(path: str, what: str) -> tuple[str, ...]:
    st = os.stat(path)
    return (what, os.path.abspath(path), str(st.st_mtime_ns), str(st.st_size))


def load_mesh(source: AssetSource, base_dir: str | None = None) -> tuple[Array, NDArray[Any], str]:
    """(vertices (n, 3), faces (k, 3), name) of a mesh source, in the file's own frame and unit."""
    path, kind, where = _resolve(source, base_dir, MESH_TYPES)
    v, f = _read(source, lambda: _cached(_key(path, "mesh"), lambda: read_mesh(path, kind, where)))
    return v, f, where


def load_cloud(source: AssetSource, base_dir: str | None = None) -> tuple[Array, str]:
    """(points (n, 3), name) of a point-cloud source, in the file's own frame and unit."""
    path, kind, where = _resolve(source, base_dir, CLOUD_TYPES)
    with open(path, "rb") as fh:
        data = fh.read() if kind != "ply" else b""
    loaded = _read(
        source,
        lambda: _cached(
            _key(path, "cloud"), lambda: (read_points(path if kind == "ply" else data, kind, where),)
        ),
    )
    return loaded[0], where


def read_octomap(path: str, where: str) -> tuple[Array, Array]:
    """(centres (n, 3), sizes (n,)) of the occupied leaves of a binary OctoMap (``.bt``)."""
    try:
        import octomap  # lazy, optional: octomap-python
    except ImportError:
        raise InvalidAssetError(
            f"{where}: reading OctoMaps needs octomap-python (pip install octomap-python)", field="file"
        ) from None
    tree = octomap.OcTree(0.1)
    if not tree.readBinary(path.encode()):
        raise InvalidAssetError(f"cannot read OctoMap {where} (a binary .bt)", field="file")
    centers, sizes = [], []
    for leaf in tree.begin_leafs():
        if tree.isNodeOccupied(leaf):
            centers.append(leaf.getCoordinate())
            sizes.append(leaf.getSize())
    if not centers:
        raise InvalidAssetError(f"{where}: the OctoMap has no occupied leaves", field="file")
    return np.asarray(centers, dtype=float), np.asarray(sizes, dtype=float)


def load_octomap(source: AssetSource, base_dir: str | None = None) -> tuple[Array, Array, str]:
    """(leaf centres (n, 3), leaf sizes (n,), name) of an OctoMap source."""
    path, _, where = _resolve(source, base_dir, OCTOMAP_TYPES)
    c, s = _read(source, lambda: _cached(_key(path, "octomap"), lambda: read_octomap(path, where)))
    return c, s, where
