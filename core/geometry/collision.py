"""CollisionWorld: the scene in python-fcl (broad phase + exact narrow phase) for exact clearance answers.

The room's walls are six slabs just outside the flight volume, so a body touching a wall collides like any
other obstacle. Used by the verifier; the sampler uses the analytic distances of ``core.geometry.scene``.
"""

from __future__ import annotations

import time

import fcl
import numpy as np

from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.pointcloud import PointCloudObstacle
from kinopt.core.geometry.scene import Box, Cylinder, Obstacle, Scene, Sphere
from kinopt.core.memo import Memo
from kinopt.core.vehicle import Array

_WALL_THICKNESS = 1.0
# A mesh's FCL BVH, by digest: every verifier of a plan builds a CollisionWorld, and the BVH costs about 6 us a
# triangle (2 s for 327 680), so it is built once per process. The objects of each world share it: python-fcl
# keeps the geometry alive for each object and never frees it through one.
_MESH_MODELS: Memo[str, fcl.BVHModel] = Memo(16)
# Learned per process from the last build of a mesh large enough to time (planning prices it before a plan).
_BUILD_S_PER_TRIANGLE = [6e-6]
_TIMED_TRIANGLES = 10_000


def _mesh_model(ob: MeshObstacle) -> fcl.BVHModel:
    t0 = time.perf_counter()
    bvh = fcl.BVHModel()
    bvh.beginModel(len(ob.vertices), len(ob.faces))
    bvh.addSubModel(np.asarray(ob.vertices), np.asarray(ob.faces, dtype=np.int32))
    bvh.endModel()
    if len(ob.faces) >= _TIMED_TRIANGLES:
        _BUILD_S_PER_TRIANGLE[0] = (time.perf_counter() - t0) / len(ob.faces)
    return bvh


def fcl_build_cost_s(meshes: list[MeshObstacle]) -> float:
    """Estimated time [s] to build the FCL models of ``meshes`` not yet built in this process (0 when all are)."""
    todo = {m.digest: m for m in meshes if m.digest not in _MESH_MODELS}
    return _BUILD_S_PER_TRIANGLE[0] * float(sum(len(m.faces) for m in todo.values()))


def _fcl_objects(ob: Obstacle) -> list[fcl.CollisionObject]:
    """FCL objects of an obstacle: one for a primitive, a BVH of its triangles for a mesh (its surface: FCL
    cannot tell a body wholly inside a solid, which the analytic distance, negative there, does), a sphere or a
    box per point of a cloud."""
    if isinstance(ob, MeshObstacle):
        model = _MESH_MODELS.get_or_build(ob.digest, lambda: _mesh_model(ob))
        return [fcl.CollisionObject(model, fcl.Transform())]
    if isinstance(ob, PointCloudObstacle):
        if ob.voxel_sizes is None:
            geom = fcl.Sphere(ob.radius)
            return [fcl.CollisionObject(geom, fcl.Transform(p)) for p in ob.points]
        R = ob.rotation
        boxes: dict[float, fcl.Box] = {}
        out = []
        for p, size in zip(ob.points, ob.voxel_sizes, strict=True):
            g = boxes.get(float(size))
            if g is None:
                g = boxes[float(size)] = fcl.Box(size, size, size)
            out.append(fcl.CollisionObject(g, fcl.Transform(R, p)))
        return out
    return [_fcl_object(ob)]


def _fcl_object(ob: Obstacle) -> fcl.CollisionObject:
    if isinstance(ob, Sphere):
        return fcl.CollisionObject(fcl.Sphere(ob.radius), fcl.Transform(np.asarray(ob.center)))
    if isinstance(ob, Box):
        return fcl.CollisionObject(fcl.Box(*ob.size), fcl.Transform(ob.rotation, np.asarray(ob.center)))
    if isinstance(ob, Cylinder):
        zc = 0.5 * (ob.z_min + ob.z_max)
        geom = fcl.Cylinder(ob.radius, ob.z_max - ob.z_min)  # FCL cylinders are centred, axis along z
        return fcl.CollisionObject(geom, fcl.Transform(np.array([*ob.center_xy, zc])))
    raise TypeError(f"unsupported obstacle {type(ob).__name__}")


def _wall_objects(scene: Scene) -> list[fcl.CollisionObject]:
    lo, hi = scene.room.lo_array, scene.room.hi_array
    size, mid = hi - lo, 0.5 * (lo + hi)
    t = _WALL_THICKNESS
    walls = []
    for axis in range(3):
        ext = size + 2 * t
        ext[axis] = t
        for side, face in ((-1, lo[axis]), (1, hi[axis])):
            c = mid.copy()
            c[axis] = face + side * 0.5 * t
            walls.append(fcl.CollisionObject(fcl.Box(*ext), fcl.Transform(c)))
    return walls


def _fcl_moving(ob: MovingObstacle) -> fcl.CollisionObject:
    """The ungrown shape at its first waypoint; its translation is set per query time."""
    if ob.radius is not None:
        geom = fcl.Sphere(ob.radius)
    else:
        assert ob.size is not None
        geom = fcl.Box(*ob.size)
    return fcl.CollisionObject(geom, fcl.Transform(ob.rotation, ob.positions_array[0]))


class CollisionWorld:
    """Exact clearance of spheres against the scene (obstacles and walls) through FCL; moving obstacles are
    posed at each query time (:meth:`moving_sphere_clearance`)."""

    def __init__(self, scene: Scene) -> None:
        self._moving = [(ob, _fcl_moving(ob)) for ob in scene.moving]
        self._objects = [o for ob in scene.obstacles for o in _fcl_objects(ob)] + _wall_objects(scene)
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        self._manager.registerObjects(self._objects)
        self._manager.setup()
        # Unsigned distances only: libccd's penetration (EPA) path under-reports small overlaps and can abort
        # the process near contact; overlaps are decided by ``collide`` instead.
        self._request = fcl.DistanceRequest(enable_signed_distance=False)
        self._probes: dict[float, fcl.CollisionObject] = {}

    def _probe(self, radius: float) -> fcl.CollisionObject:
        if radius not in self._probes:
            self._probes[radius] = fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform())
        return self._probes[radius]

    def sphere_clearance(self, centers: Array, radius: float) -> tuple[Array, Array]:
        """Spheres of the given radius at centers (m, 3) against the scene: (distance [m], collides (m,) bool).

        The distance is FCL's unsigned minimum distance, meaningful where the sphere does not collide (0 or
        negative otherwise)."""
        probe = self._probe(float(radius))
        pts = np.asarray(centers, dtype=float)
        dist = np.empty(len(pts))
        hit = np.zeros(len(pts), dtype=bool)
        creq = fcl.CollisionRequest()
        for i, c in enumerate(pts):
            probe.setTranslation(c)
            cdata = fcl.CollisionData(request=creq)
            self._manager.collide(probe, cdata, fcl.defaultCollisionCallback)
            if cdata.result.is_collision:
                hit[i] = True
                dist[i] = 0.0
                continue
            data = fcl.DistanceData(request=self._request)
            self._manager.distance(probe, data, fcl.defaultDistanceCallback)
            dist[i] = data.result.min_distance
        return dist, hit

    def sphere_clearance_along(
        self, centers: Array, radius: float, enough_m: float
    ) -> tuple[Array, Array, Array]:
        """Spheres of the given radius at the consecutive centers (m, 3) of a path against the scene, asking FCL
        only where its answers so far do not already prove a distance of at least ``enough_m`` [m]:
        (distance [m], collides (m,) bool, measured (m,) bool).

        A sphere's distance to the scene is 1-Lipschitz in its centre, so FCL's distance d_i at c_i proves
        d_j >= d_i - |c_j - c_i| at every other centre. After each answer the run of following centres within
        ``d_i - enough_m`` of c_i along the path (its length bounds every chord) is not asked again; their
        distance is that lower bound (at least ``enough_m``) and ``measured`` is False. Every other centre is
        measured exactly as in :meth:`sphere_clearance`."""
        pts = np.asarray(centers, dtype=float)
        m = len(pts)
        along = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
        dist = np.empty(m)
        hit = np.zeros(m, dtype=bool)
        measured = np.zeros(m, dtype=bool)
        i = 0
        while i < m:
            d, h = self.sphere_clearance(pts[i : i + 1], radius)
            dist[i], hit[i], measured[i] = d[0], h[0], True
            if h[0] or d[0] < enough_m:
                i += 1
                continue
            # The first centre past the proven run (at least i + 1: the slack d - enough_m is >= 0).
            j = int(np.searchsorted(along, along[i] + (d[0] - enough_m), side="right"))
            dist[i + 1 : j] = d[0] - np.linalg.norm(pts[i + 1 : j] - pts[i], axis=1)
            i = j
        return dist, hit, measured

    def collides(self, center: Array, radius: float) -> bool:
        """Exact boolean collision test of one sphere against the scene."""
        probe = self._probe(float(radius))
        probe.setTranslation(np.asarray(center, dtype=float))
        data = fcl.CollisionData(request=fcl.CollisionRequest())
        self._manager.collide(probe, data, fcl.defaultCollisionCallback)
        return bool(data.result.is_collision)

    def moving_sphere_clearance(
        self, centers: Array, radius: float, times: Array, near: Array | None = None
    ) -> tuple[Array, Array]:
        """Spheres of the given radius at centers (m, 3) at times (m,) [s] against the moving obstacles, each
        posed at its centre at that time: (distance [m], collides (m,) bool); +inf where none is present.

        A grown obstacle is its shape's Minkowski sum with a ball of radius g(t), so it is checked as the
        ungrown shape against a probe of radius + g(t) (exact for spheres and boxes). ``near`` (m,) bool limits
        the FCL queries to those samples (the others get +inf); the verifier passes the samples the analytic
        distance puts within reach."""
        pts = np.asarray(centers, dtype=float)
        times = np.asarray(times, dtype=float)
        dist = np.full(len(pts), np.inf)
        hit = np.zeros(len(pts), dtype=bool)
        idx = np.arange(len(pts)) if near is None else np.flatnonzero(near)
        if not self._moving or idx.size == 0:
            return dist, hit
        creq = fcl.CollisionRequest()
        for ob, obj in self._moving:
            present = ob.present(times[idx])
            sel = idx[present]
            if sel.size == 0:
                continue
            pos = ob.center_at(times[sel])
            grow = ob.growth_at(times[sel])
            probes: dict[float, fcl.CollisionObject] = {}
            for k, i in enumerate(sel):
                r = float(radius + grow[k])
                probe = probes.get(r)
                if probe is None:
                    probe = probes[r] = fcl.CollisionObject(fcl.Sphere(r), fcl.Transform())
                probe.setTranslation(pts[i])
                obj.setTranslation(pos[k])
                cres = fcl.CollisionResult()
                if fcl.collide(probe, obj, creq, cres):
                    hit[i] = True
                    dist[i] = min(dist[i], 0.0)
                    continue
                dres = fcl.DistanceResult()
                d = fcl.distance(probe, obj, self._request, dres)
                dist[i] = min(dist[i], float(d))
        return dist, hit
