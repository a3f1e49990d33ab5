"""MeshObstacle: a triangle mesh (a CAD export: STL, OBJ, PLY, glTF) as an obstacle, posed in the room.

A mesh is either a **solid** (it must be watertight and consistently oriented: the inside is an obstacle, so a
body inside it is in collision) or a set of thin **surfaces** (walls, a ceiling, any open sheet: only the
triangles themselves are obstacles), chosen explicitly. The vertices are stored after units, scale and pose
(world frame, metres), so every consumer sees one set of arrays.

Distances are exact within :data:`EXACT_BAND_M` of the mesh (or a smaller cap a caller gives) and a lower
bound beyond it, computed by ``core.geometry.meshquery`` (loaded on first use: this module is
imported by the request format, which must stay free of scipy). File reading (trimesh) is lazy for the same
reason.
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from kinopt.core.errors import InvalidAssetError
from kinopt.core.vehicle import Array

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from kinopt.core.geometry.meshquery import MeshQuery

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}
"""Length units a mesh or cloud file may be in, as metres per unit."""

EXACT_BAND_M = 1.0
"""Within this distance of a mesh its distance is exact by default; farther, a lower bound at least this
(``core.geometry.meshquery``)."""

MAX_TRIANGLES = 2_000_000  # a hard guard; the resource model (planning.resources) sets the served limit


class MeshMode(StrEnum):
    SOLID = "solid"  # watertight: inside is an obstacle
    SURFACE = "surface"  # thin sheets: only the triangles are


def pose_matrix(position: tuple[float, float, float], rpy: tuple[float, float, float]) -> tuple[Array, Array]:
    """(R (3, 3), t (3,)) of a pose: rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` [rad], translation [m]."""
    from kinopt.core.geometry.scene import rotation_rpy  # scene imports this module

    return rotation_rpy(*rpy), np.asarray(position, dtype=float)


def unit_scale(units: str, scale: float, fieldname: str) -> float:
    """Metres per file unit times ``scale``; a typed error naming the field for an unknown unit."""
    if units not in UNITS:
        raise InvalidAssetError(
            f"unknown unit {units!r}: one of {', '.join(UNITS)}", field=f"{fieldname}.units"
        )
    if not (math.isfinite(scale) and scale > 0):
        raise InvalidAssetError("must be positive", field=f"{fieldname}.scale")
    return UNITS[units] * scale


def edge_keys(faces: NDArray[Any]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(directed, undirected) keys (3k,) of the faces' edges ab, bc, ca (face by face within each): one int64 an
    edge (a * n + b, n vertices: below 2^63 for any mesh within MAX_TRIANGLES), so that a 1-D sort groups them
    (np.unique(axis=0) sorted rows as records: 5 s for 327 680 triangles, 0.1 s so)."""
    f = np.asarray(faces, dtype=np.int64)
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    n = int(max(a.max(), b.max())) + 1
    return a * n + b, np.minimum(a, b) * n + np.maximum(a, b)


def _edge_check(faces: NDArray[Any]) -> tuple[bool, bool]:
    """(watertight, consistently oriented): every undirected edge in exactly two faces, and each directed
    edge once (the two faces traverse it in opposite directions)."""
    directed, undirected = edge_keys(faces)
    _, counts = np.unique(undirected, return_counts=True)
    _, dcounts = np.unique(directed, return_counts=True)
    return bool(np.all(counts == 2)), bool(np.all(dcounts == 1))


@dataclass(frozen=True, eq=False)
class MeshObstacle:
    """A triangle mesh in the world frame: ``vertices`` (n, 3) [m], ``faces`` (k, 3) vertex indices, ``mode``
    solid or surface, ``name`` a label, ``source`` where it came from (file or asset id, quoted in errors).

    Equality and hashing go by :attr:`digest` (the posed geometry and mode), so scenes with the same mesh share
    cached grids, fields and NLPs."""

    vertices: Array
    faces: NDArray[Any]
    mode: MeshMode = MeshMode.SOLID
    name: str = ""
    source: str = ""
    digest: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        where = self.source or "mesh"
        v = np.ascontiguousarray(np.asarray(self.vertices, dtype=float))
        try:
            f = np.ascontiguousarray(np.asarray(self.faces, dtype=np.int64))
        except (TypeError, ValueError):
            raise InvalidAssetError(f"{where}: faces must be integer vertex indices", field="faces") from None
        if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
            raise InvalidAssetError(f"{where}: vertices must be (n, 3) finite numbers", field="vertices")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InvalidAssetError(f"{where}: faces must be (k >= 1, 3) vertex indices", field="faces")
        if len(f) > MAX_TRIANGLES:
            raise InvalidAssetError(f"{where}: more than {MAX_TRIANGLES} triangles", field="faces")
        if f.min() < 0 or f.max() >= len(v):
            raise InvalidAssetError(f"{where}: a face indexes a vertex that does not exist", field="faces")
        if len(v) < 3:  # fewer than three distinct corners (a file's coincident ones are merged)
            raise InvalidAssetError(
                f"{where} has no triangle of non-zero area (only {len(v)} distinct vertices)", field="faces"
            )
        mode = MeshMode(self.mode)
        # Degenerate faces (zero area) carry no geometry; dropping them keeps the edge test meaningful.
        tri = v[f]
        area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        f = f[area2 > 1e-14]
        if len(f) == 0:
            raise InvalidAssetError(f"{where} has no triangle of non-zero area", field="faces")
        if mode is MeshMode.SOLID:
            watertight, oriented = _edge_check(f)
            if not watertight:
                raise InvalidAssetError(
                    f"{where} is not watertight (some edges do not join exactly two faces), so it has no "
                    "inside: repair it, or give mode 'surface' to treat its triangles as thin sheets",
                    field="mode",
                )
            if not oriented:
                raise InvalidAssetError(
                    f"{where} is not consistently oriented (non-manifold or flipped faces): repair it, or "
                    "give mode 'surface'",
                    field="mode",
                )
            # Consistently oriented but inside out (normals inward: some exporters write them so): the
            # enclosed volume is the same, so its faces are turned round rather than the room made the inside.
            tri = v[f]
            signed_volume = (
                float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0
            )
            if signed_volume < 0.0:
                log.info("%s: normals point inward (volume %.4g), faces turned round", where, signed_volume)
                f = np.ascontiguousarray(f[:, [0, 2, 1]])
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "mode", mode)
        h = hashlib.sha256()
        h.update(mode.value.encode())
        h.update(v.tobytes())
        h.update(f.tobytes())
        object.__setattr__(self, "digest", h.hexdigest()[:32])

    def __eq__(self, other: object) -> bool:
        return isinstance(other, MeshObstacle) and other.digest == self.digest

    def __hash__(self) -> int:
        return hash(("mesh", self.digest))

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled as its arrays (worker processes rebuild the digest and their own query structures).
        return (MeshObstacle, (self.vertices, self.faces, self.mode, self.name, self.source))

    @property
    def triangles(self) -> Array:
        """(k, 3, 3) corner positions [m]."""
        return self.vertices[self.faces]

    @property
    def solid(self) -> bool:
        return self.mode is MeshMode.SOLID

    def aabb(self) -> tuple[Array, Array]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def display(self, max_triangles: int = 5000) -> tuple[Array, NDArray[Any]]:
        """(vertices, faces) to draw: at most ``max_triangles``, the largest kept (walls before bolts); only
        for pictures, never for planning."""
        faces = self.faces
        if len(faces) > max_triangles:
            tri = self.triangles
            area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            faces = faces[np.sort(np.argsort(-area, kind="stable")[:max_triangles])]
        used, inverse = np.unique(faces, return_inverse=True)
        return self.vertices[used], inverse.reshape(faces.shape)

    def query(self) -> MeshQuery:
        """The exact distance structure of this mesh (built once per process and digest, then cached)."""
        mod = importlib.import_module("kinopt.core.geometry.meshquery")
        q: MeshQuery = mod.mesh_query(self)
        return q

    def signed_distance(self, p: Array, cap_m: float | None = None) -> Array:
        """p: (..., 3) [m] -> (...) [m]: signed for a solid (negative inside), unsigned for surfaces; exact
        within ``cap_m`` (default :data:`EXACT_BAND_M`) outside and near the surface inside, never above
        the truth (``core.geometry.meshquery.MeshQuery.signed_distance``)."""
        return self.query().signed_distance(p, cap_m)


def posed_mesh(
    vertices: Array,
    faces: NDArray[Any] | list[list[int]],
    *,
    position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
    scale: float = 1.0,
    units: str = "m",
    mode: MeshMode | str = MeshMode.SOLID,
    name: str = "",
    source: str = "",
) -> MeshObstacle:
    """A mesh given in its own frame and unit, scaled (``units`` then ``scale``), rotated by ``rpy`` and moved
    to ``position``: ``p_world = R (s p) + position``."""
    s = unit_scale(units, scale, "")
    R, t = pose_matrix(position, rpy)
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[-1] != 3:
        raise InvalidAssetError(f"{source or 'mesh'}: vertices must be (n, 3)", field="vertices")
    return MeshObstacle((s * v) @ R.T + t, np.asarray(faces), MeshMode(mode), name, source)


def read_mesh(
    data: bytes | str, file_type: str | None = None, source: str = ""
) -> tuple[Array, NDArray[Any]]:
    """(vertices (n, 3), faces (k, 3)) of a mesh file (STL, OBJ, PLY, glTF/GLB, OFF), by path or bytes
    (``file_type`` then names the format). Scenes of several parts are concatenated. Raises
    ``InvalidAssetError`` naming the source when it cannot be read or holds no triangles."""
    import io

    import trimesh  # lazy: the request format imports this module

    where = source or (data if isinstance(data, str) else "mesh")
    try:
        if isinstance(data, str):
            loaded = trimesh.load(data, force="mesh", process=False)
        else:
            loaded = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for a bad file
        raise InvalidAssetError(f"cannot read mesh {where}: {exc}", field="file") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=float)
    if faces.size == 0:
        raise InvalidAssetError(f"{where} holds no triangles", field="file")
    # trimesh passes a PLY's face indices through unchecked (OBJ and OFF readers drop or refuse them).
    bad = (faces < 0) | (faces >= len(vertices))
    if bad.any():
        index = int(faces[bad][0])
        raise InvalidAssetError(
            f"{where}: face {int(np.flatnonzero(bad.any(axis=1))[0])} refers to vertex {index}, "
            f"but the file has {len(vertices)} vertices (0 - {len(vertices) - 1})",
            field="file",
        )
    used = np.zeros(len(vertices), dtype=bool)  # a mask, not np.unique: 0.7 s for 983 040 corners
    used[faces.reshape(-1)] = True
    nonfinite = np.flatnonzero(used & ~np.isfinite(vertices).all(axis=1))
    if len(nonfinite):
        first = int(nonfinite[0])
        raise InvalidAssetError(
            f"{where}: vertex {first} is {vertices[first].tolist()}: every vertex a face uses must be "
            f"finite ({len(nonfinite)} are not)",
            field="file",
        )
    # Merge coincident vertices: STL stores every triangle's corners apart, which would make every edge look
    # open to the watertightness test.
    vertices, faces = merge_vertices(vertices, faces)
    tri = vertices[faces]
    if not np.any(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])):
        raise InvalidAssetError(
            f"{where} has no triangle of non-zero area (all {len(faces)} are points or lines)", field="file"
        )
    return vertices, faces


def merge_vertices(vertices: Array, faces: NDArray[Any], tol: float = 1e-9) -> tuple[Array, NDArray[Any]]:
    """Vertices closer than ``tol`` [unit of the file] merged (faces re-indexed)."""
    v = np.asarray(vertices, dtype=float)
    key = np.round(v / tol).astype(np.int64)
    # Rows in lexicographic order by three stable 1-D sorts, as np.unique(axis=0) orders them; its record sort
    # took 2 s for a 327 680-triangle STL, holding the interpreter's lock (the server's event loop with it).
    order = np.lexsort((key[:, 2], key[:, 1], key[:, 0]))
    ordered = key[order]
    new = np.ones(len(ordered), dtype=bool)
    new[1:] = np.any(ordered[1:] != ordered[:-1], axis=1)
    inverse = np.empty(len(key), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return v[order[new]], inverse[np.asarray(faces)]


def extent_hint(extent_m: float, room_size_m: float) -> str:
    """A hint on a likely unit mistake, from an object's largest extent and the room's largest side [m]:
    empty when they are plausible together."""
    if extent_m > 20.0 * room_size_m:
        for unit in ("mm", "cm", "in"):
            if extent_m * UNITS[unit] <= 2.0 * room_size_m:
                return f"it spans {extent_m:.4g} m in a room of {room_size_m:.3g} m: is the file in {unit}? set units: '{unit}'"
        return f"it spans {extent_m:.4g} m in a room of {room_size_m:.3g} m: check its units and scale"
    if 0.0 < extent_m < 1e-3 * room_size_m:
        return f"it spans only {extent_m:.3g} m in a room of {room_size_m:.3g} m: is the file in metres while units says otherwise?"
    return ""
