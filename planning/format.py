"""The request and answer format: pydantic models of a plan request (the body of ``POST /v1/plan``, exactly the
content of a request file such as ``examples/lab.json``) and of its answer, with conversions both ways between
them and the core types.

Depends on ``kinopt.core`` and the option modules only (no casadi, scipy or FCL), so the SDK and the front door
import it cheaply. Conversions raise :class:`~kinopt.core.errors.InvalidRequestError` naming the field.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from os import PathLike
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError, PydanticKnownError

from kinopt.core.certificate import Certificate
from kinopt.core.errors import InvalidAssetError, InvalidRequestError, KinoptError
from kinopt.core.geometry.asset import AssetSource, load_cloud, load_mesh, load_octomap
from kinopt.core.geometry.mesh import MeshMode, MeshObstacle, extent_hint, posed_mesh, unit_scale
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.pointcloud import PointCloudObstacle, posed_cloud
from kinopt.core.geometry.scene import Box, Cylinder, Obstacle, Room, RopePlane, Scene, Sphere
from kinopt.core.planners.options import RRTOptions, Steering
from kinopt.core.problem import GoalRegion, Objective, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import ControlHold, Trajectory
from kinopt.core.vehicle import CONTROL_NAMES, STATE_NAMES, Body, Bounds, BrokenMotor, Vehicle
from kinopt.ocp.options import ContingencyMethod, ContingencyMode, ContingencyOptions, OCPOptions, OCPSolver
from kinopt.planning.options import PlannerKind, PlanOptions
from kinopt.planning.result import OCPStage, SeedStage, StageTiming

if TYPE_CHECKING:
    from kinopt.ocp.contingency import ContingencyPlan
    from kinopt.planning.result import PlanResult

State6 = tuple[float, float, float, float, float, float]

MAX_OBSTACLES = 500
MAX_MOVING = 32
MAX_WAYPOINTS = 64
# Most homotopy classes the guide starts may cover: each is one more OCP start (0.1 - 1 s on the bench scenes),
# and the grid's search for them makes at most OTHER_CLASS_SEARCHES shortest-path searches in all
# (kinopt.core.geometry.grid).
GUIDE_CLASSES_MAX = 4
NAME_MAX_LENGTH = 64
"""Longest obstacle name: a name is a label a person gives an obstacle so that replans and simulation events
can address it, and errors and logs quote it; 64 characters hold any such label (``cart``, ``drone-2``,
``shelf-left-3``) and bound what names add to a request (500 obstacles: at most 32 000 characters)."""


def _not_text_or_bool(value: object) -> object:
    """A JSON number, never a string or a boolean (which lax validation would turn into one). Integral floats
    such as ``2.0`` stay accepted: JSON Schema counts them as integers, and so did the format before."""
    if isinstance(value, str | bytes | bytearray | bool):
        raise PydanticKnownError("int_type")
    return value


MAX_MAGNITUDE = 1e6
"""Largest magnitude of any number in a request, in its SI unit (m, s, rad, m/s, m/s^2, rad/s). No quantity of an
indoor flight comes near it (a room side is metres, a flight minutes, a speed metres per second); beyond it the
geometry's derived values (rotated bounding volumes, positions along a motion, squared distances) stop being
exact to a micrometre in float64 and, near 1e308, overflow: FCL then crashes the worker. The JSON Schema says
so (minimum/maximum)."""

Num = Annotated[float, Strict(), Field(ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE)]
"""A JSON number [unit of the field] of magnitude at most :data:`MAX_MAGNITUDE`: ints are fine where floats
belong; strings and booleans are errors."""
NO_TEXT_OR_BOOL = BeforeValidator(_not_text_or_bool)
"""Last in an ``Annotated`` integer (after its ``Field`` bounds, so that they reach the JSON Schema): a JSON
integer (``2.0`` too, as JSON Schema has it); strings, booleans and fractions are errors."""
Bool = StrictBool
"""``true`` or ``false`` only (no ``1``, ``"yes"`` or ``"true"``)."""
Name = Annotated[
    str,
    Field(
        max_length=NAME_MAX_LENGTH,
        description=f"label that replans and simulation events address the obstacle by (at most "
        f"{NAME_MAX_LENGTH} characters; empty: unnamed)",
    ),
]

Vec3 = tuple[Num, Num, Num]
Vec2 = tuple[Num, Num]
Positive = Annotated[float, Strict(), Field(gt=0, le=MAX_MAGNITUDE)]

RULES_BEYOND_SCHEMA: dict[str, str] = {
    "room_order": "scene.room: max exceeds min in every component",
    "cylinder_height": "a cylinder's z_max exceeds its z_min",
    "waypoint_order": "waypoint times strictly increase (a deviation's: all after its time_s)",
    "until_order": "until_s is later than the motion's t0 (a deviation's: than its time_s)",
    "rope_points": "the rope plane's two points differ",
    "asset_source": "a mesh, cloud or OctoMap gives exactly one of file, asset_id and its inline arrays",
    "cloud_shape": "a point cloud gives exactly one of radius and voxel_size",
}
"""The request rules JSON Schema cannot express (they relate two fields), by the pydantic error type a
violation raises: the published schemas accept such requests, the models refuse them with these types, and
each rule is stated in its field's description. Every other refusal of a schema-valid request is the
planner's (start or goal outside the room or in collision, the start beyond the bounds) or a server's limit,
each with its own error code."""


def _beyond_schema(kind: str, message: str) -> PydanticCustomError:
    """The error of a rule the schema cannot express (``kind`` in :data:`RULES_BEYOND_SCHEMA`)."""
    if kind not in RULES_BEYOND_SCHEMA:
        raise KeyError(kind)
    return PydanticCustomError(kind, message)


def _one_of(*fields: str) -> dict[str, Any]:
    """JSON Schema for "exactly one of ``fields`` is given (not null)": each branch requires one of them with a
    value (null for the others stays allowed, as model dumps carry it)."""
    return {
        "oneOf": [{"required": [name], "properties": {name: {"not": {"type": "null"}}}} for name in fields]
    }


class _Model(BaseModel):
    """A request model: unknown fields and non-finite numbers are errors, and so are strings or booleans where
    numbers belong (fields typed :data:`Num`, ``Strict``, :data:`NO_TEXT_OR_BOOL`) and anything but a boolean
    where one belongs (:data:`Bool`). Validators are built on first use (``defer_build``), so importing the
    format stays cheap for the SDK."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, defer_build=True)


class _Answer(BaseModel):
    """An answer model (built on first use, as :class:`_Model`)."""

    model_config = ConfigDict(defer_build=True)


# --- scene ---------------------------------------------------------------------------------------------------
class RoomModel(_Model):
    """The flight volume: an axis-aligned box [m]."""

    min: Vec3 = Field(description="lowest corner [m]")
    max: Vec3 = Field(
        description="highest corner [m]: above min in every component (not expressible in JSON Schema)"
    )

    @model_validator(mode="after")
    def _ordered(self) -> RoomModel:
        if any(hi <= lo for lo, hi in zip(self.min, self.max, strict=True)):
            raise _beyond_schema("room_order", "room.max must exceed room.min in every component")
        return self


class BoxModel(_Model):
    """A box: centre [m], full size [m], roll-pitch-yaw [rad] (omit for axis-aligned)."""

    type: Literal["box"]
    name: Name = ""
    center: Vec3
    size: tuple[Positive, Positive, Positive]
    rpy: Vec3 = (0.0, 0.0, 0.0)


class SphereModel(_Model):
    type: Literal["sphere"]
    name: Name = ""
    center: Vec3
    radius: Positive


class CylinderModel(_Model):
    """A vertical cylinder from z_min to z_max [m]."""

    type: Literal["cylinder"]
    name: Name = ""
    center_xy: Vec2
    radius: Positive
    z_min: Num
    z_max: Num = Field(description="top [m]: above z_min (not expressible in JSON Schema)")

    @model_validator(mode="after")
    def _height(self) -> CylinderModel:
        if self.z_max <= self.z_min:
            raise _beyond_schema("cylinder_height", "z_max must exceed z_min")
        return self


MAX_INLINE_TRIANGLES = 20_000
MAX_INLINE_POINTS = 50_000
Units = Literal["m", "cm", "mm", "in", "ft"]
Index = Annotated[int, Field(ge=0, le=2**31 - 1), NO_TEXT_OR_BOOL]


class _AssetModel(_Model):
    """Common to meshes, clouds and OctoMaps: where the geometry comes from (exactly one of ``file``,
    ``asset_id`` or the inline arrays), and how it is posed: ``p_world = R(rpy) (scale * unit * p) +
    position``."""

    name: Name = ""
    file: str | None = Field(
        default=None,
        max_length=4096,
        description="path of the file, relative to the request file (CLI and library only; a server refuses "
        "it); exactly one of file, asset_id and the inline arrays is given (not expressible in JSON Schema)",
    )
    asset_id: str | None = Field(
        default=None,
        pattern=r"^[0-9a-f]{64}$",
        description="id of an asset uploaded with POST /v1/assets (its content's SHA-256)",
    )
    position: Vec3 = Field(default=(0.0, 0.0, 0.0), description="translation of the asset's origin [m]")
    rpy: Vec3 = Field(default=(0.0, 0.0, 0.0), description="roll, pitch, yaw of the asset's frame [rad]")
    scale: Positive = Field(default=1.0, description="uniform scale applied after the unit")
    units: Units = Field(default="m", description="length unit of the file's coordinates")

    def _sources(self, inline: bool) -> int:
        return sum(x for x in (self.file is not None, self.asset_id is not None, inline))

    def source(self) -> AssetSource:
        return AssetSource(file=self.file, asset_id=self.asset_id)


class MeshModel(_AssetModel):
    """A triangle mesh (STL, OBJ, PLY, glTF/GLB, OFF): a watertight ``solid`` or thin ``surface`` sheets, chosen
    explicitly."""

    type: Literal["mesh"]
    mode: MeshMode = Field(
        description="solid: watertight, its inside is an obstacle; surface: only the triangles are (open meshes)"
    )
    vertices: list[Vec3] | None = Field(default=None, max_length=3 * MAX_INLINE_TRIANGLES)
    faces: list[tuple[Index, Index, Index]] | None = Field(default=None, max_length=MAX_INLINE_TRIANGLES)

    @model_validator(mode="after")
    def _one_source(self) -> MeshModel:
        if (self.vertices is None) != (self.faces is None):
            raise _beyond_schema("asset_source", "give both vertices and faces, or neither")
        if self._sources(self.vertices is not None) != 1:
            raise _beyond_schema("asset_source", "give exactly one of file, asset_id and vertices/faces")
        return self


class PointCloudModel(_AssetModel):
    """Points (PLY, XYZ/TXT/CSV, NPY, or inline), each a ball of ``radius`` or a cube of ``voxel_size`` [m]."""

    type: Literal["point_cloud"]
    points: list[Vec3] | None = Field(default=None, max_length=MAX_INLINE_POINTS)
    radius: Positive | None = Field(
        default=None,
        description="ball around every point [m]; exactly one of radius and voxel_size is given (not "
        "expressible in JSON Schema)",
    )
    voxel_size: Positive | None = Field(default=None, description="cube side around every point [m]")

    @model_validator(mode="after")
    def _one_source(self) -> PointCloudModel:
        if self._sources(self.points is not None) != 1:
            raise _beyond_schema("asset_source", "give exactly one of file, asset_id and points")
        if (self.radius is None) == (self.voxel_size is None):
            raise _beyond_schema("cloud_shape", "give exactly one of radius and voxel_size")
        return self


class OctoMapModel(_AssetModel):
    """An OctoMap (``.bt``, binary): its occupied leaves, each a cube of the leaf's size."""

    type: Literal["octomap"]

    @model_validator(mode="after")
    def _one_source(self) -> OctoMapModel:
        if self._sources(False) != 1:
            raise _beyond_schema("asset_source", "give exactly one of file and asset_id")
        return self


ObstacleModel = Annotated[
    BoxModel | SphereModel | CylinderModel | MeshModel | PointCloudModel | OctoMapModel,
    Field(discriminator="type"),
]


class RopePlaneModel(_Model):
    """The vertical plane through two x-y points [m], full height; ropes hang somewhere on it."""

    a: Vec2
    b: Vec2 = Field(description="second point [m]: not a (not expressible in JSON Schema)")

    @model_validator(mode="after")
    def _distinct(self) -> RopePlaneModel:
        if math.dist(self.a, self.b) < 1e-6:  # the core's own tolerance (RopePlane)
            raise _beyond_schema("rope_points", "the rope plane's points a and b must differ")
        return self


class WaypointModel(_Model):
    """Where a moving obstacle's centre is [m] at time t [s] (the plan's clock: the start is t = 0)."""

    t: Num
    position: Vec3


def _increasing(times: list[float]) -> bool:
    return all(b > a for a, b in zip(times, times[1:], strict=False))


WAYPOINTS_DESCRIPTION = (
    "the centre's positions in time, times strictly increasing (not expressible in JSON Schema); give exactly "
    "one of waypoints and motion"
)


class VelocityModel(_Model):
    """Constant-velocity shorthand: at ``position`` at time ``t0``, moving at ``velocity`` [m/s]; without
    ``until_s`` it moves until it has left the room (``after`` is then ``leave``), with it it stops there."""

    position: Vec3
    velocity: Vec3
    t0: Num = 0.0
    until_s: Num | None = Field(
        default=None, description="when it stops [s]: later than t0 (not expressible in JSON Schema)"
    )

    @model_validator(mode="after")
    def _until_later(self) -> VelocityModel:
        if self.until_s is not None and not self.until_s > self.t0:
            raise _beyond_schema("until_order", "until_s must be later than t0")
        return self


class _MovingModel(_Model):
    """What moving spheres and boxes share: the path (``waypoints`` or ``motion``, exactly one), growth, and what
    happens after the last waypoint."""

    # Exactly one of waypoints and motion: the JSON Schema says so too (oneOf).
    model_config = ConfigDict(json_schema_extra=_one_of("waypoints", "motion"))

    name: Name = ""
    waypoints: list[WaypointModel] | None = Field(
        default=None, min_length=1, max_length=MAX_WAYPOINTS, description=WAYPOINTS_DESCRIPTION
    )
    motion: VelocityModel | None = None
    growth_rate: Annotated[float, Strict(), Field(ge=0.0, le=10.0)] = 0.0
    after: Literal["hold", "leave"] = "hold"

    @model_validator(mode="after")
    def _path(self) -> _MovingModel:
        if (self.waypoints is None) == (self.motion is None):
            raise ValueError("give exactly one of waypoints or motion")
        if self.waypoints is not None and not _increasing([w.t for w in self.waypoints]):
            raise _beyond_schema("waypoint_order", "waypoint times must be strictly increasing")
        return self


class MovingSphereModel(_MovingModel):
    """A sphere of ``radius`` [m] on known piecewise-linear waypoints in time, or on the constant-velocity
    shorthand ``motion``. It waits at its first waypoint before it, then ``hold``s at the last one for ever or
    ``leave``s the room. ``growth_rate`` xi grows it by xi * (path length covered since its first waypoint),
    i.e. xi * speed * t at constant velocity (Hsu et al. 7.2)."""

    type: Literal["sphere"]
    radius: Positive
    size: None = Field(default=None, description="a sphere has none (null is accepted)")
    rpy: Vec3 = Field(default=(0.0, 0.0, 0.0), description="unused for a sphere")


class MovingBoxModel(_MovingModel):
    """A box of full ``size`` [m] at fixed roll-pitch-yaw ``rpy`` [rad] on known piecewise-linear waypoints in
    time, or on the constant-velocity shorthand ``motion``; otherwise as :class:`MovingSphereModel`."""

    type: Literal["box"]
    size: tuple[Positive, Positive, Positive]
    radius: None = Field(default=None, description="a box has none (null is accepted)")
    rpy: Vec3 = (0.0, 0.0, 0.0)


MovingObstacleModel = Annotated[MovingSphereModel | MovingBoxModel, Field(discriminator="type")]
"""A moving obstacle: a sphere (``radius``) or a box (``size``), told apart by ``type``."""


class SceneModel(_Model):
    """A room, its static obstacles, moving obstacles with known trajectories and an optional rope plane."""

    room: RoomModel
    obstacles: list[ObstacleModel] = Field(
        default_factory=list,
        max_length=MAX_OBSTACLES,
        description=f"static obstacles (at most {MAX_OBSTACLES}; a server may plan with fewer: 422 "
        "too_many_obstacles)",
    )
    moving_obstacles: list[MovingObstacleModel] = Field(default_factory=list, max_length=MAX_MOVING)
    rope_plane: RopePlaneModel | None = None


# --- vehicle -------------------------------------------------------------------------------------------------
class BoundsModel(_Model):
    """Symmetric bounds; defaults as DESIGN section 1."""

    omega_max: Positive = math.pi / 6
    alpha_max: Positive = math.pi / 6
    accel_max: Positive = 0.5
    theta_max: Annotated[float, Strict(), Field(gt=0, lt=math.pi / 2)] = math.pi / 3
    speed_max: Positive = 1.0


class BodySphereModel(_Model):
    offset: Vec3 = (0.0, 0.0, 0.0)
    radius: Positive = 0.2


class BrokenMotorModel(_Model):
    kappa: Annotated[float, Strict(), Field(gt=0, le=1)] = 0.6
    eps_psi: Annotated[float, Strict(), Field(ge=0, le=MAX_MAGNITUDE)] = 0.2


class VehicleModel(_Model):
    bounds: BoundsModel = Field(default_factory=BoundsModel)
    body: list[BodySphereModel] = Field(
        default_factory=lambda: [BodySphereModel()], min_length=1, max_length=16
    )
    broken: BrokenMotorModel = Field(default_factory=BrokenMotorModel)


# --- request -------------------------------------------------------------------------------------------------
class StartModel(_Model):
    """Start state: position [m], yaw [rad], pitch [rad], speed along the heading [m/s]."""

    position: Vec3 = Field(
        description="[m]; a plan's start must lie in the room with the body clear of every obstacle at t = 0 "
        "(not expressible in JSON Schema: 422 start_out_of_bounds or start_in_collision)"
    )
    yaw: Num = 0.0
    pitch: Num = Field(
        default=0.0,
        description="[rad]; at most vehicle.bounds.theta_max in magnitude (not expressible in JSON Schema: 422 "
        "start_violates_bounds)",
    )
    speed: Num = Field(
        default=0.0,
        description="[m/s]; at most vehicle.bounds.speed_max in magnitude (not expressible in JSON Schema: 422 "
        "start_violates_bounds)",
    )


class GoalModel(_Model):
    """Goal region: a ball of positions; ``speed_max`` bounds the final speed (0 = land/hover); ``yaw`` and
    ``pitch`` [rad], when given, bound the final attitude within their tolerances [rad]."""

    position: Vec3 = Field(
        description="centre of the goal ball [m]: in the room, with a collision-free body position inside the "
        "ball (not expressible in JSON Schema: 422 goal_out_of_bounds or goal_in_collision)"
    )
    radius: Positive = 0.3
    speed_max: Annotated[float, Strict(), Field(ge=0, le=MAX_MAGNITUDE)] | None = None
    yaw: Num | None = None
    yaw_tolerance: Annotated[float, Strict(), Field(gt=0, le=math.pi)] = 0.1
    pitch: Num | None = None
    pitch_tolerance: Annotated[float, Strict(), Field(gt=0, le=math.pi)] = 0.1


class OptionsModel(_Model):
    planner: PlannerKind = PlannerKind.RRT
    steering: Steering = Steering.CONTROL
    improve: Bool = False
    seed: Annotated[int, Field(ge=0, le=2**32 - 1), NO_TEXT_OR_BOOL] = 0
    budget_s: Annotated[float, Strict(), Field(gt=0, le=600)] = Field(
        default=10.0,
        description="wall-clock budget of the whole pipeline [s]; a server caps it lower (synchronous plans and "
        "jobs each; not expressible in the schema: 422 budget_too_large)",
    )
    refine: Bool = True
    ocp_intervals: Annotated[int, Field(ge=4, le=400), NO_TEXT_OR_BOOL] | None = Field(
        default=None,
        description="OCP intervals (null: from the warm start's duration); a server may solve with fewer (422 "
        "ocp_resolution_too_large)",
    )
    clearance_margin_m: Annotated[float, Strict(), Field(ge=0, le=0.5)] = Field(
        default=0.01,
        description="clearance every answer keeps beyond the body, between the body's spheres and every "
        "obstacle and wall, on every 10 ms sample [m]; the certificate fails below it (required_clearance_m) "
        "and a start closer than it is refused (422 start_in_collision)",
    )
    ocp_solver: OCPSolver = OCPSolver.IPOPT
    contingency: ContingencyMode = ContingencyMode.NONE
    strike_probability: Annotated[float, Strict(), Field(ge=0, le=1)] = 0.1
    contingency_method: ContingencyMethod = Field(
        default=ContingencyMethod.STAGED,
        description="staged: the plain plan retimed to cross at the broken bound and each broken branch from "
        "there (the coupled NLP when that does not verify); coupled: one NLP of all phases",
    )
    escape: Bool | None = Field(
        default=None,
        description="compute a safe escape motion alongside the search, returned with status escape when no "
        "plan to the goal is found (default: when the scene has moving obstacles or the start moves)",
    )
    escape_horizon_s: Annotated[float, Strict(), Field(gt=0, le=60)] = 2.0
    escape_hold_s: Annotated[float, Strict(), Field(ge=0, le=60)] = Field(
        default=2.0, description="how long the escape's resting point must stay clear after it [s]"
    )
    seed_skip_gap: Annotated[float, Strict(), Field(ge=0, le=1)] | None = Field(
        default=0.02,
        description="no seed search once a verified refinement is within this fraction of the lower bound "
        "(the optimum lies between them); null: always search, so that the answer carries a seed",
    )
    refine_homotopic_seed: Bool = Field(
        default=False,
        description="search for a seed and refine it even when its path is, or can only be, homotopic to a "
        "verified refinement's (false: such a seed is not refined, since the OCP would end in the same class of "
        "paths, and where the free space has one class only no seed is searched for)",
    )
    guide_classes: Annotated[int, Field(ge=1, le=GUIDE_CLASSES_MAX), NO_TEXT_OR_BOOL] = Field(
        default=2,
        description="how many homotopy classes of paths the guide starts cover in a static scene whose free space "
        "has a loop around an obstacle, when the guide's answer is not near the bound: the shortest grid paths "
        "of other classes are refined too (starts guide2, guide3, ...); with one loop and no floating obstacle, "
        "once both classes' answers verify, no seed is searched for. 1: the shortest path only",
    )
    moving_first_answer: Bool = Field(
        default=True,
        description="among moving obstacles, answer with the first verified refinement, without a second warm "
        "start (the predictions age while it shaves a few per cent; every replan refines again)",
    )


class PlanRequestModel(_Model):
    scene: SceneModel
    start: StartModel
    goal: GoalModel
    vehicle: VehicleModel = Field(default_factory=VehicleModel)
    objective: Objective = Objective.MIN_TIME
    options: OptionsModel = Field(default_factory=OptionsModel)


# --- response ------------------------------------------------------------------------------------------------
class TrajectoryModel(_Answer):
    """times (n,) [s]; states (n, 6) as state_names; controls (n, 3) as control_names, held as control_hold."""

    times: list[float]
    states: list[list[float]]
    controls: list[list[float]]
    control_hold: ControlHold
    sign: int = 0
    state_names: list[str] = list(STATE_NAMES)
    control_names: list[str] = list(CONTROL_NAMES)


class LowerBoundStageModel(_Answer):
    """The lower bound stage: its time [s], the bound [s], the path it measured [m], the grid step [m] (0: the
    straight-line bound), and when it ran on the plan's clock [s] (0 = the call's start)."""

    time_s: float
    lower_bound_s: float
    path_length_m: float
    resolution_m: float
    started_s: float = 0.0
    finished_s: float = 0.0


class StagesModel(_Answer):
    """What each stage did. Every ``started_s`` / ``finished_s`` is on the plan's clock: seconds since the call
    started, the clock ``options.budget_s`` is counted on; ``timeline``: every stage that ran, in order."""

    lower_bound: LowerBoundStageModel
    seed: SeedStage
    ocp: OCPStage | None
    timeline: list[StageTiming] = Field(default_factory=list)


class BranchModel(_Answer):
    """One contingency branch from the crossing state (times from 0 at the crossing)."""

    name: str
    sign: int
    duration_s: float
    arrival_s: float
    trajectory: TrajectoryModel
    certificate: Certificate


class ContingencyModel(_Answer):
    """The contingency plan: where the nominal trajectory crosses the rope plane, the three branches from there,
    and the price of robustness (nominal arrival minus the plain minimum-time plan's duration)."""

    mode: ContingencyMode
    strike_probability: float
    verified: bool
    reason: str
    crossing_time_s: float
    crossing_state: list[float]
    crossings: int
    branches: list[BranchModel]
    plain_duration_s: float
    price_of_robustness_s: float
    method: ContingencyMethod = Field(
        default=ContingencyMethod.COUPLED, description="how it was solved: staged or coupled"
    )
    solver_status: str
    iterations: int
    solve_time_s: float
    build_time_s: float


class PlanResponseModel(_Answer):
    """The answer. The certificates and stage reports are the core's frozen dataclasses used as they are
    (pydantic serialises standard dataclasses), so the two layers cannot drift apart."""

    status: PlanStatus
    reason: str
    duration_s: float | None
    lower_bound_s: float
    gap: float | None
    trajectory: TrajectoryModel | None
    certificate: Certificate | None
    seed: TrajectoryModel | None
    seed_certificate: Certificate | None
    stages: StagesModel
    total_time_s: float
    contingency: ContingencyModel | None = None
    start_time_s: float = Field(
        default=0.0, description="when the trajectory's t = 0 is on the plan clock [s] (a replan's start)"
    )
    escape_time_s: float | None = Field(
        default=None, description="time spent computing the escape motion [s], when one was computed"
    )
    first_feasible_s: float | None = Field(
        default=None,
        description="when the first verified trajectory to the goal existed, on the plan's clock [s]: a "
        "verified OCP result or seed (null: none)",
    )


# --- conversions: scene ---------------------------------------------------------------------------------------
def _prefixed(exc: KinoptError, prefix: str) -> InvalidRequestError:
    field = f"{prefix}.{exc.field}" if exc.field else prefix
    return InvalidRequestError(exc.message, field=field, code=exc.code)


AssetObstacleModel = MeshModel | PointCloudModel | OctoMapModel
PrimitiveModel = BoxModel | SphereModel | CylinderModel


def to_asset_obstacle(model: AssetObstacleModel, base_dir: str | None = None) -> Obstacle:
    """The core mesh or cloud of a validated model: its file (relative to ``base_dir``), uploaded asset or
    inline arrays, posed (raises ``InvalidSceneError``/``InvalidRequestError`` naming the field)."""
    pose: dict[str, Any] = {
        "position": model.position,
        "rpy": model.rpy,
        "scale": model.scale,
        "units": model.units,
        "name": model.name,
    }
    if isinstance(model, MeshModel):
        if model.vertices is not None and model.faces is not None:
            v, f, where = np.asarray(model.vertices, dtype=float), np.asarray(model.faces), "inline mesh"
        else:
            v, f, where = load_mesh(model.source(), base_dir)
        return posed_mesh(v, f, mode=model.mode, source=where, **pose)
    if isinstance(model, PointCloudModel):
        if model.points is not None:
            pts, where = np.asarray(model.points, dtype=float).reshape(-1, 3), "inline cloud"
        else:
            pts, where = load_cloud(model.source(), base_dir)
        return posed_cloud(pts, radius=model.radius, voxel_size=model.voxel_size, source=where, **pose)
    centers, sizes, where = load_octomap(model.source(), base_dir)
    # Leaf sizes are in the file's unit, as its coordinates.
    sizes = sizes * unit_scale(model.units, model.scale, "")
    return posed_cloud(centers, voxel_size=sizes, source=where, kind="octomap", **pose)


def to_obstacle(model: PrimitiveModel | AssetObstacleModel, base_dir: str | None = None) -> Obstacle:
    """The core obstacle of a validated model (``base_dir``: where relative asset files are)."""
    if isinstance(model, MeshModel | PointCloudModel | OctoMapModel):
        return to_asset_obstacle(model, base_dir)
    if isinstance(model, BoxModel):
        return Box(model.center, model.size, model.rpy, model.name)
    if isinstance(model, SphereModel):
        return Sphere(model.center, model.radius, model.name)
    return Cylinder(model.center_xy, model.radius, model.z_min, model.z_max, model.name)


def obstacle_model(ob: Obstacle) -> PrimitiveModel | AssetObstacleModel:
    """The model of a core obstacle (a mesh or cloud inline, in the world frame)."""
    if isinstance(ob, MeshObstacle):
        return MeshModel(
            type="mesh",
            name=ob.name,
            mode=ob.mode,
            vertices=[tuple(map(float, v)) for v in ob.vertices],  # type: ignore[misc]
            faces=[tuple(map(int, f)) for f in ob.faces],  # type: ignore[misc]
        )
    if isinstance(ob, PointCloudObstacle):
        if ob.voxel_sizes is not None and not np.all(ob.voxel_sizes == ob.voxel_sizes[0]):
            raise InvalidRequestError(
                "a cloud of mixed voxel sizes has no inline form", field="scene.obstacles"
            )
        if ob.voxel_sizes is not None and not np.allclose(ob.rotation, np.eye(3)):
            raise InvalidRequestError("a rotated voxel cloud has no inline form", field="scene.obstacles")
        return PointCloudModel(
            type="point_cloud",
            name=ob.name,
            points=[tuple(map(float, p)) for p in ob.points],  # type: ignore[misc]
            radius=None if ob.voxel_sizes is not None else ob.radius,
            voxel_size=None if ob.voxel_sizes is None else float(ob.voxel_sizes[0]),
        )
    if isinstance(ob, Box):
        return BoxModel(type="box", name=ob.name, center=ob.center, size=ob.size, rpy=ob.rpy)
    if isinstance(ob, Sphere):
        return SphereModel(type="sphere", name=ob.name, center=ob.center, radius=ob.radius)
    return CylinderModel(
        type="cylinder",
        name=ob.name,
        center_xy=ob.center_xy,
        radius=ob.radius,
        z_min=ob.z_min,
        z_max=ob.z_max,
    )


def to_scene(model: SceneModel, base_dir: str | None = None) -> Scene:
    """The core scene of a validated model; ``base_dir``: the directory relative asset files are in."""
    room = Room(model.room.min, model.room.max)
    obstacles: list[Obstacle] = []
    for i, ob in enumerate(model.obstacles):
        try:
            core = to_obstacle(ob, base_dir)
        except KinoptError as exc:
            raise _prefixed(exc, f"scene.obstacles.{i}") from exc
        if isinstance(core, MeshObstacle | PointCloudObstacle):
            lo, hi = core.aabb()
            hint = extent_hint(float(np.max(hi - lo)), float(np.max(room.size)))
            if hint:
                raise InvalidAssetError(
                    f"{core.source or ob.type}: {hint}", field=f"scene.obstacles.{i}.units"
                )
        obstacles.append(core)
    rope = None if model.rope_plane is None else RopePlane(model.rope_plane.a, model.rope_plane.b)
    moving = tuple(
        to_moving(m, room, f"scene.moving_obstacles.{i}") for i, m in enumerate(model.moving_obstacles)
    )
    return Scene(room, tuple(obstacles), rope, moving)


def scene_model(scene: Scene) -> SceneModel:
    """The model of a core scene (moving obstacles in their waypoint form)."""
    rope = scene.rope_plane
    return SceneModel(
        room=RoomModel(min=scene.room.lo, max=scene.room.hi),
        obstacles=[obstacle_model(ob) for ob in scene.obstacles],
        moving_obstacles=[moving_model(m) for m in scene.moving],
        rope_plane=None if rope is None else RopePlaneModel(a=rope.a, b=rope.b),
    )


def to_moving(model: MovingSphereModel | MovingBoxModel, room: Room, prefix: str) -> MovingObstacle:
    """Core moving obstacle of a validated model (errors name the field under ``prefix``)."""
    shape: dict[str, Any] = {"radius": model.radius, "size": model.size, "rpy": model.rpy}
    shape.update(growth_rate=model.growth_rate, name=model.name)
    try:
        if model.motion is not None:
            mo = model.motion
            return MovingObstacle.constant_velocity(
                mo.position, mo.velocity, room, mo.t0, mo.until_s, **shape
            )
        assert model.waypoints is not None
        return MovingObstacle(
            tuple(w.t for w in model.waypoints),
            tuple(w.position for w in model.waypoints),
            after=AfterLast(model.after),
            **shape,
        )
    except KinoptError as exc:
        raise _prefixed(exc, prefix) from exc


def moving_model(ob: MovingObstacle) -> MovingSphereModel | MovingBoxModel:
    """The waypoint form of a core moving obstacle (what a replan response echoes)."""
    path: dict[str, Any] = {
        "name": ob.name,
        "rpy": ob.rpy,
        "waypoints": [WaypointModel(t=t, position=p) for t, p in zip(ob.times, ob.positions, strict=True)],
        "growth_rate": ob.growth_rate,
        "after": ob.after.value,
    }
    if ob.radius is not None:
        return MovingSphereModel(type="sphere", radius=ob.radius, **path)
    assert ob.size is not None  # the core obstacle has exactly one of radius and size
    return MovingBoxModel(type="box", size=ob.size, **path)


# --- conversions: vehicle, start, goal, options ---------------------------------------------------------------
def to_vehicle(model: VehicleModel) -> Vehicle:
    b = model.bounds
    return Vehicle(
        bounds=Bounds(b.omega_max, b.alpha_max, b.accel_max, b.theta_max, b.speed_max),
        body=Body(tuple(s.offset for s in model.body), tuple(s.radius for s in model.body)),
        broken=BrokenMotor(model.broken.kappa, model.broken.eps_psi),
    )


def vehicle_model(vehicle: Vehicle) -> VehicleModel:
    b = vehicle.bounds
    return VehicleModel(
        bounds=BoundsModel(
            omega_max=b.omega_max,
            alpha_max=b.alpha_max,
            accel_max=b.accel_max,
            theta_max=b.theta_max,
            speed_max=b.speed_max,
        ),
        body=[
            BodySphereModel(offset=o, radius=r)
            for o, r in zip(vehicle.body.offsets, vehicle.body.radii, strict=True)
        ],
        broken=BrokenMotorModel(kappa=vehicle.broken.kappa, eps_psi=vehicle.broken.eps_psi),
    )


def to_state(model: StartModel) -> State6:
    """The state 6-tuple (px, py, pz, psi, theta, v) of a start (or measured state) model."""
    return (*model.position, model.yaw, model.pitch, model.speed)


def state_model(state: Any) -> StartModel:
    """The model of a state (any sequence of 6 numbers: px, py, pz, psi, theta, v)."""
    x = [float(v) for v in np.asarray(state, dtype=float).reshape(6)]
    return StartModel(position=(x[0], x[1], x[2]), yaw=x[3], pitch=x[4], speed=x[5])


def to_goal(model: GoalModel) -> GoalRegion:
    return GoalRegion(
        model.position,
        model.radius,
        model.speed_max,
        model.yaw,
        model.yaw_tolerance,
        model.pitch,
        model.pitch_tolerance,
    )


def goal_model(goal: GoalRegion) -> GoalModel:
    return GoalModel(
        position=goal.center,
        radius=goal.radius,
        speed_max=goal.speed_max,
        yaw=goal.yaw,
        yaw_tolerance=goal.yaw_tolerance,
        pitch=goal.pitch,
        pitch_tolerance=goal.pitch_tolerance,
    )


def to_options(model: OptionsModel) -> PlanOptions:
    """The plan options of a request's ``options`` (what the format does not carry keeps its default)."""
    o = model
    ocp = OCPOptions(intervals=o.ocp_intervals, clearance_margin_m=o.clearance_margin_m, solver=o.ocp_solver)
    return PlanOptions(
        planner=o.planner,
        steering=o.steering,
        improve=o.improve,
        seed=o.seed,
        budget_s=o.budget_s,
        refine=o.refine,
        rrt=RRTOptions(),
        ocp=ocp,
        contingency=ContingencyOptions(o.contingency, o.strike_probability, method=o.contingency_method),
        escape=o.escape,
        escape_horizon_s=o.escape_horizon_s,
        escape_hold_s=o.escape_hold_s,
        seed_skip_gap=o.seed_skip_gap,
        refine_homotopic_seed=o.refine_homotopic_seed,
        guide_classes=o.guide_classes,
        moving_first_answer=o.moving_first_answer,
    )


def options_model(options: PlanOptions) -> OptionsModel:
    """The ``options`` of a request for plan options (the fields the format carries)."""
    return OptionsModel(
        planner=options.planner,
        steering=options.steering,
        improve=options.improve,
        seed=options.seed,
        budget_s=options.budget_s,
        refine=options.refine,
        ocp_intervals=options.ocp.intervals,
        clearance_margin_m=options.ocp.clearance_margin_m,
        ocp_solver=options.ocp.solver,
        contingency=options.contingency.mode,
        strike_probability=options.contingency.strike_probability,
        contingency_method=options.contingency.method,
        escape=options.escape,
        escape_horizon_s=options.escape_horizon_s,
        escape_hold_s=options.escape_hold_s,
        seed_skip_gap=options.seed_skip_gap,
        refine_homotopic_seed=options.refine_homotopic_seed,
        guide_classes=options.guide_classes,
        moving_first_answer=options.moving_first_answer,
    )


# --- conversions: request --------------------------------------------------------------------------------------
def to_problem(req: PlanRequestModel, base_dir: str | None = None) -> tuple[PlanningProblem, PlanOptions]:
    """Core problem and options of a validated request (raises ``InvalidRequestError`` naming the field);
    ``base_dir``: the directory that relative asset files (``file``) are in (default: the working one)."""
    problem = PlanningProblem(
        scene=to_scene(req.scene, base_dir),
        start=to_state(req.start),
        goal=to_goal(req.goal),
        vehicle=to_vehicle(req.vehicle),
        objective=req.objective,
    )
    return problem, to_options(req.options)


def request_model(problem: PlanningProblem, options: PlanOptions | None = None) -> PlanRequestModel:
    """The request of a core problem and options: ``to_problem(request_model(p, o))`` gives ``p`` back."""
    return PlanRequestModel(
        scene=scene_model(problem.scene),
        start=state_model(problem.start),
        goal=goal_model(problem.goal),
        vehicle=vehicle_model(problem.vehicle),
        objective=problem.objective,
        options=options_model(options or PlanOptions()),
    )


# The ``type`` tags of the tagged unions (obstacles, moving obstacles): pydantic puts the chosen member's tag in
# an error's location, after the list index; the request has no such field, so the path leaves it out.
UNION_TAGS = frozenset({"box", "sphere", "cylinder", "mesh", "point_cloud", "octomap"})


def field_path(loc: Sequence[str | int]) -> str:
    """The dotted request path of a pydantic error location (``scene.obstacles.6.radius``, not
    ``scene.obstacles.6.cylinder.radius``)."""
    parts: list[str] = []
    for i, part in enumerate(loc):
        if isinstance(part, str) and part in UNION_TAGS and i > 0 and isinstance(loc[i - 1], int):
            continue
        parts.append(str(part))
    return ".".join(parts)


def validation_error(exc: ValidationError, prefix: str = "") -> InvalidRequestError:
    """The first error of a pydantic validation as an ``InvalidRequestError`` naming the field."""
    err = exc.errors()[0]
    loc = field_path(err.get("loc", ()))
    field = f"{prefix}.{loc}" if prefix and loc else (loc or prefix or None)
    return InvalidRequestError(str(err.get("msg", "invalid request")), field=field)


def parse_request(data: Mapping[str, Any] | PlanRequestModel) -> PlanRequestModel:
    """A validated request model of a JSON-like mapping (raises ``InvalidRequestError`` naming the field)."""
    if isinstance(data, PlanRequestModel):
        return data
    try:
        return PlanRequestModel.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc) from None


def load_request(
    source: str | PathLike[str] | Mapping[str, Any] | PlanRequestModel,
) -> tuple[PlanningProblem, PlanOptions]:
    """Problem and options of a plan request: a path to a request file (JSON, as ``examples/lab.json``), a
    mapping of the same content, or a request model. Raises ``InvalidRequestError`` naming the field (the file
    itself when it cannot be read or is not JSON)."""
    if isinstance(source, (str, PathLike)):
        try:
            with open(source, encoding="utf-8") as fh:
                data = json.load(fh)
        except (OSError, ValueError) as exc:
            raise InvalidRequestError(f"cannot read {source}: {exc}", field="file") from None
        if not isinstance(data, dict):
            raise InvalidRequestError(f"{source} holds no JSON object", field="file")
        return to_problem(parse_request(data), os.path.dirname(os.path.abspath(source)))
    return to_problem(parse_request(source))


# --- conversions: trajectories and answers ---------------------------------------------------------------------
def trajectory_model(traj: Trajectory) -> TrajectoryModel:
    return TrajectoryModel(
        times=traj.times.tolist(),
        states=traj.states.tolist(),
        controls=traj.controls.tolist(),
        control_hold=traj.hold,
        sign=traj.sign,
    )


def to_trajectory(model: TrajectoryModel | Mapping[str, Any]) -> Trajectory:
    """The core trajectory of a model (or of its JSON form)."""
    m = model if isinstance(model, TrajectoryModel) else TrajectoryModel.model_validate(model)
    return Trajectory(
        np.asarray(m.times, dtype=float),
        np.asarray(m.states, dtype=float),
        np.asarray(m.controls, dtype=float),
        ControlHold(m.control_hold),
        int(m.sign),
    )


def _optional_trajectory(traj: Trajectory | None) -> TrajectoryModel | None:
    return None if traj is None else trajectory_model(traj)


def contingency_model(plan: ContingencyPlan | None) -> ContingencyModel | None:
    if plan is None:
        return None
    return ContingencyModel(
        mode=plan.mode,
        strike_probability=plan.strike_probability,
        verified=plan.verified,
        reason=plan.reason,
        crossing_time_s=plan.crossing_time_s,
        crossing_state=list(plan.crossing_state),
        crossings=plan.crossings,
        branches=[
            BranchModel(
                name=b.name,
                sign=b.sign,
                duration_s=b.duration_s,
                arrival_s=b.arrival_s,
                trajectory=trajectory_model(b.trajectory),
                certificate=b.certificate,
            )
            for b in plan.branches
        ],
        plain_duration_s=plan.plain_duration_s,
        price_of_robustness_s=plan.price_of_robustness_s,
        method=plan.method,
        solver_status=plan.solver_status,
        iterations=plan.iterations,
        solve_time_s=plan.solve_time_s,
        build_time_s=plan.build_time_s,
    )


def response_model(result: PlanResult, start_time_s: float = 0.0) -> PlanResponseModel:
    """The answer model of a pipeline result (``start_time_s``: where a replan's trajectory starts)."""
    return PlanResponseModel(
        status=result.status,
        reason=result.reason,
        duration_s=result.duration_s,
        lower_bound_s=result.lower_bound.time_s,
        gap=result.gap,
        trajectory=_optional_trajectory(result.trajectory),
        certificate=result.certificate,
        seed=_optional_trajectory(result.seed),
        seed_certificate=result.seed_certificate,
        stages=StagesModel(
            lower_bound=_bound_stage_model(result),
            seed=result.seed_stage,
            ocp=result.ocp_stage,
            timeline=list(result.timeline),
        ),
        total_time_s=result.total_time_s,
        contingency=contingency_model(result.contingency),
        start_time_s=start_time_s,
        escape_time_s=result.escape_time_s,
        first_feasible_s=result.first_feasible_s,
    )


def _bound_stage_model(result: PlanResult) -> LowerBoundStageModel:
    ran = next((t for t in result.timeline if t.stage == "lower_bound"), None)
    return LowerBoundStageModel(
        time_s=result.lower_bound_time_s,
        lower_bound_s=result.lower_bound.time_s,
        path_length_m=result.lower_bound.path_length_m,
        resolution_m=result.lower_bound.resolution_m,
        started_s=ran.started_s if ran is not None else 0.0,
        finished_s=ran.finished_s if ran is not None else 0.0,
    )


def dump_result(result: PlanResult, start_time_s: float = 0.0) -> dict[str, Any]:
    """The answer of a pipeline result as JSON-ready data (exactly the body ``POST /v1/plan`` answers)."""
    return response_model(result, start_time_s).model_dump(mode="json")
