"""Pydantic models of the HTTP and file formats, and their conversion to the core types.

Pydantic lives here only: requests are validated at the edge (HTTP body or JSON file) and turned into frozen
core dataclasses; answers are turned back into these models. A plan request file (``examples/lab.json``) is
exactly the body of ``POST /v1/plan``.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from kinopt.core.certificate import Certificate
from kinopt.core.errors import InvalidRequestError, KinoptError
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.geometry.scene import Box, Cylinder, Obstacle, Room, RopePlane, Scene, Sphere
from kinopt.core.planners.options import RRTOptions, Steering
from kinopt.core.problem import GoalRegion, Objective, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.trajectory import Trajectory
from kinopt.core.vehicle import STATE_NAMES, Body, Bounds, BrokenMotor, Vehicle
from kinopt.ocp.contingency import ContingencyPlan
from kinopt.ocp.options import ContingencyMode, ContingencyOptions, OCPOptions, OCPSolver
from kinopt.planning.options import PlannerKind, PlanOptions
from kinopt.planning.result import OCPStage, PlanResult, SeedStage
from kinopt.planning.simulation import Deviation
from kinopt.service.store import EventRecord, JobRecord, JobState

MAX_OBSTACLES = 500
MAX_MOVING = 32
MAX_WAYPOINTS = 64

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]
Positive = Annotated[float, Field(gt=0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# --- scene ---------------------------------------------------------------------------------------------------
class RoomModel(_Model):
    """The flight volume: an axis-aligned box [m]."""

    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> RoomModel:
        if any(hi <= lo for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError("room.max must exceed room.min in every component")
        return self


class BoxModel(_Model):
    """A box: centre [m], full size [m], roll-pitch-yaw [rad] (omit for axis-aligned)."""

    type: Literal["box"]
    name: str = ""
    center: Vec3
    size: tuple[Positive, Positive, Positive]
    rpy: Vec3 = (0.0, 0.0, 0.0)


class SphereModel(_Model):
    type: Literal["sphere"]
    name: str = ""
    center: Vec3
    radius: Positive


class CylinderModel(_Model):
    """A vertical cylinder from z_min to z_max [m]."""

    type: Literal["cylinder"]
    name: str = ""
    center_xy: Vec2
    radius: Positive
    z_min: float
    z_max: float

    @model_validator(mode="after")
    def _height(self) -> CylinderModel:
        if self.z_max <= self.z_min:
            raise ValueError("z_max must exceed z_min")
        return self


ObstacleModel = Annotated[BoxModel | SphereModel | CylinderModel, Field(discriminator="type")]


class RopePlaneModel(_Model):
    """The vertical plane through two x-y points [m], full height; ropes hang somewhere on it."""

    a: Vec2
    b: Vec2


class WaypointModel(_Model):
    """Where a moving obstacle's centre is [m] at time t [s] (the plan's clock: the start is t = 0)."""

    t: float
    position: Vec3


class VelocityModel(_Model):
    """Constant-velocity shorthand: at ``position`` at time ``t0``, moving at ``velocity`` [m/s]; without
    ``until_s`` it moves until it has left the room (``after`` is then ``leave``), with it it stops there."""

    position: Vec3
    velocity: Vec3
    t0: float = 0.0
    until_s: float | None = None


class MovingObstacleModel(_Model):
    """A sphere (``radius``) or box (``size``, fixed ``rpy``) on known piecewise-linear waypoints in time, or on
    the constant-velocity shorthand ``motion``. It waits at its first waypoint before it, then ``hold``s at
    the last one for ever or ``leave``s the room. ``growth_rate`` xi grows it by xi * (path length covered since
    its first waypoint), i.e. xi * speed * t at constant velocity (Hsu et al. 7.2)."""

    type: Literal["sphere", "box"]
    name: str = ""
    radius: Positive | None = None
    size: tuple[Positive, Positive, Positive] | None = None
    rpy: Vec3 = (0.0, 0.0, 0.0)
    waypoints: list[WaypointModel] | None = Field(default=None, min_length=1, max_length=MAX_WAYPOINTS)
    motion: VelocityModel | None = None
    growth_rate: float = Field(default=0.0, ge=0.0, le=10.0)
    after: Literal["hold", "leave"] = "hold"

    @model_validator(mode="after")
    def _shape_and_path(self) -> MovingObstacleModel:
        if self.type == "sphere" and (self.radius is None or self.size is not None):
            raise ValueError("a moving sphere needs radius (and no size)")
        if self.type == "box" and (self.size is None or self.radius is not None):
            raise ValueError("a moving box needs size (and no radius)")
        if (self.waypoints is None) == (self.motion is None):
            raise ValueError("give exactly one of waypoints or motion")
        if self.waypoints is not None:
            ts = [w.t for w in self.waypoints]
            if any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
                raise ValueError("waypoint times must be strictly increasing")
        return self


class SceneModel(_Model):
    """A room, its static obstacles, moving obstacles with known trajectories and an optional rope plane."""

    room: RoomModel
    obstacles: list[ObstacleModel] = Field(default_factory=list, max_length=MAX_OBSTACLES)
    moving_obstacles: list[MovingObstacleModel] = Field(default_factory=list, max_length=MAX_MOVING)
    rope_plane: RopePlaneModel | None = None


# --- vehicle -------------------------------------------------------------------------------------------------
class BoundsModel(_Model):
    """Symmetric bounds; defaults as DESIGN section 1."""

    omega_max: Positive = math.pi / 6
    alpha_max: Positive = math.pi / 6
    accel_max: Positive = 0.5
    theta_max: Annotated[float, Field(gt=0, lt=math.pi / 2)] = math.pi / 3
    speed_max: Positive = 1.0


class BodySphereModel(_Model):
    offset: Vec3 = (0.0, 0.0, 0.0)
    radius: Positive = 0.2


class BrokenMotorModel(_Model):
    kappa: Annotated[float, Field(gt=0, le=1)] = 0.6
    eps_psi: Annotated[float, Field(ge=0)] = 0.2


class VehicleModel(_Model):
    bounds: BoundsModel = Field(default_factory=BoundsModel)
    body: list[BodySphereModel] = Field(
        default_factory=lambda: [BodySphereModel()], min_length=1, max_length=16
    )
    broken: BrokenMotorModel = Field(default_factory=BrokenMotorModel)


# --- request -------------------------------------------------------------------------------------------------
class StartModel(_Model):
    """Start state: position [m], yaw [rad], pitch [rad], speed along the heading [m/s]."""

    position: Vec3
    yaw: float = 0.0
    pitch: float = 0.0
    speed: float = 0.0


class GoalModel(_Model):
    """Goal region: a ball of positions; ``speed_max`` bounds the final speed (0 = land/hover); ``yaw`` and
    ``pitch`` [rad], when given, bound the final attitude within their tolerances [rad]."""

    position: Vec3
    radius: Positive = 0.3
    speed_max: Annotated[float, Field(ge=0)] | None = None
    yaw: float | None = None
    yaw_tolerance: Annotated[float, Field(gt=0, le=math.pi)] = 0.1
    pitch: float | None = None
    pitch_tolerance: Annotated[float, Field(gt=0, le=math.pi)] = 0.1


class OptionsModel(_Model):
    planner: PlannerKind = PlannerKind.RRT
    steering: Steering = Steering.CONTROL
    improve: bool = False
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0
    budget_s: Annotated[float, Field(gt=0, le=600)] = 10.0
    refine: bool = True
    ocp_intervals: Annotated[int, Field(ge=4, le=400)] | None = None
    clearance_margin_m: Annotated[float, Field(ge=0, le=0.5)] = 0.01
    ocp_solver: OCPSolver = OCPSolver.IPOPT
    contingency: ContingencyMode = ContingencyMode.NONE
    strike_probability: Annotated[float, Field(ge=0, le=1)] = 0.1
    escape: bool | None = Field(
        default=None,
        description="compute a safe escape motion alongside the search, returned with status escape when no "
        "plan to the goal is found (default: when the scene has moving obstacles or the start moves)",
    )
    escape_horizon_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    escape_hold_s: Annotated[float, Field(ge=0, le=60)] = Field(
        default=2.0, description="how long the escape's resting point must stay clear after it [s]"
    )


class PlanRequestModel(_Model):
    scene: SceneModel
    start: StartModel
    goal: GoalModel
    vehicle: VehicleModel = Field(default_factory=VehicleModel)
    objective: Objective = Objective.MIN_TIME
    options: OptionsModel = Field(default_factory=OptionsModel)


# --- response ------------------------------------------------------------------------------------------------
class TrajectoryModel(BaseModel):
    """times (n,) [s]; states (n, 6) as state_names; controls (n, 3) as control_names, held as control_hold."""

    times: list[float]
    states: list[list[float]]
    controls: list[list[float]]
    control_hold: str
    sign: int = 0
    state_names: list[str] = list(STATE_NAMES)
    control_names: list[str] = ["omega", "alpha", "a"]


class LowerBoundStageModel(BaseModel):
    time_s: float
    lower_bound_s: float
    path_length_m: float
    resolution_m: float


class StagesModel(BaseModel):
    lower_bound: LowerBoundStageModel
    seed: SeedStage
    ocp: OCPStage | None


class BranchModel(BaseModel):
    """One contingency branch from the crossing state (times from 0 at the crossing)."""

    name: str
    sign: int
    duration_s: float
    arrival_s: float
    trajectory: TrajectoryModel
    certificate: Certificate


class ContingencyModel(BaseModel):
    """The contingency plan: where the nominal trajectory crosses the rope plane, the three branches from there,
    and the price of robustness (nominal arrival minus the plain minimum-time plan's duration)."""

    mode: str
    strike_probability: float
    verified: bool
    reason: str
    crossing_time_s: float
    crossing_state: list[float]
    crossings: int
    branches: list[BranchModel]
    plain_duration_s: float
    price_of_robustness_s: float
    solver_status: str
    iterations: int
    solve_time_s: float
    build_time_s: float


class PlanResponseModel(BaseModel):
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


class ErrorDetail(BaseModel):
    code: str
    message: str
    field: str | None = None


class ErrorResponse(BaseModel):
    error: ErrorDetail
    detail: list[dict[str, Any]] | None = None


# --- conversions ---------------------------------------------------------------------------------------------
def _prefixed(exc: KinoptError, prefix: str) -> InvalidRequestError:
    field = f"{prefix}.{exc.field}" if exc.field else prefix
    return InvalidRequestError(exc.message, field=field, code=exc.code)


def to_scene(model: SceneModel) -> Scene:
    obstacles: list[Obstacle] = []
    for i, ob in enumerate(model.obstacles):
        try:
            if isinstance(ob, BoxModel):
                obstacles.append(Box(ob.center, ob.size, ob.rpy, ob.name))
            elif isinstance(ob, SphereModel):
                obstacles.append(Sphere(ob.center, ob.radius, ob.name))
            else:
                obstacles.append(Cylinder(ob.center_xy, ob.radius, ob.z_min, ob.z_max, ob.name))
        except KinoptError as exc:
            raise _prefixed(exc, f"scene.obstacles.{i}") from exc
    rope = None if model.rope_plane is None else RopePlane(model.rope_plane.a, model.rope_plane.b)
    room = Room(model.room.min, model.room.max)
    moving = tuple(
        to_moving(m, room, f"scene.moving_obstacles.{i}") for i, m in enumerate(model.moving_obstacles)
    )
    return Scene(room, tuple(obstacles), rope, moving)


def to_moving(model: MovingObstacleModel, room: Room, prefix: str) -> MovingObstacle:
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


def moving_model(ob: MovingObstacle) -> MovingObstacleModel:
    """The waypoint form of a core moving obstacle (what a replan response echoes)."""
    return MovingObstacleModel(
        type="sphere" if ob.radius is not None else "box",
        name=ob.name,
        radius=ob.radius,
        size=ob.size,
        rpy=ob.rpy,
        waypoints=[WaypointModel(t=t, position=p) for t, p in zip(ob.times, ob.positions, strict=True)],
        growth_rate=ob.growth_rate,
        after=ob.after.value,
    )


def to_vehicle(model: VehicleModel) -> Vehicle:
    b = model.bounds
    return Vehicle(
        bounds=Bounds(b.omega_max, b.alpha_max, b.accel_max, b.theta_max, b.speed_max),
        body=Body(tuple(s.offset for s in model.body), tuple(s.radius for s in model.body)),
        broken=BrokenMotor(model.broken.kappa, model.broken.eps_psi),
    )


def to_problem(req: PlanRequestModel) -> tuple[PlanningProblem, PlanOptions]:
    """Core problem and options of a validated request (raises ``InvalidRequestError`` naming the field)."""
    s = req.start
    problem = PlanningProblem(
        scene=to_scene(req.scene),
        start=(*s.position, s.yaw, s.pitch, s.speed),
        goal=GoalRegion(
            req.goal.position,
            req.goal.radius,
            req.goal.speed_max,
            req.goal.yaw,
            req.goal.yaw_tolerance,
            req.goal.pitch,
            req.goal.pitch_tolerance,
        ),
        vehicle=to_vehicle(req.vehicle),
        objective=req.objective,
    )
    o = req.options
    ocp = OCPOptions(intervals=o.ocp_intervals, clearance_margin_m=o.clearance_margin_m, solver=o.ocp_solver)
    options = PlanOptions(
        planner=o.planner,
        steering=o.steering,
        improve=o.improve,
        seed=o.seed,
        budget_s=o.budget_s,
        refine=o.refine,
        rrt=RRTOptions(),
        ocp=ocp,
        contingency=ContingencyOptions(o.contingency, o.strike_probability, ocp=ocp),
        escape=o.escape,
        escape_horizon_s=o.escape_horizon_s,
        escape_hold_s=o.escape_hold_s,
    )
    return problem, options


def trajectory_model(traj: Trajectory | None) -> TrajectoryModel | None:
    if traj is None:
        return None
    return TrajectoryModel(
        times=traj.times.tolist(),
        states=traj.states.tolist(),
        controls=traj.controls.tolist(),
        control_hold=str(traj.hold),
        sign=traj.sign,
    )


def response_model(result: PlanResult, start_time_s: float = 0.0) -> PlanResponseModel:
    ocp = result.ocp_stage
    return PlanResponseModel(
        status=result.status,
        reason=result.reason,
        duration_s=result.duration_s,
        lower_bound_s=result.lower_bound.time_s,
        gap=result.gap,
        trajectory=trajectory_model(result.trajectory),
        certificate=result.certificate,
        seed=trajectory_model(result.seed),
        seed_certificate=result.seed_certificate,
        stages=StagesModel(
            lower_bound=LowerBoundStageModel(
                time_s=result.lower_bound_time_s,
                lower_bound_s=result.lower_bound.time_s,
                path_length_m=result.lower_bound.path_length_m,
                resolution_m=result.lower_bound.resolution_m,
            ),
            seed=result.seed_stage,
            ocp=ocp,
        ),
        total_time_s=result.total_time_s,
        contingency=contingency_model(result.contingency),
        start_time_s=start_time_s,
        escape_time_s=result.escape_time_s,
    )


# --- simulation events (``kinopt simulate --events``) ---------------------------------------------------------
class DeviationModel(_Model):
    """At ``time_s`` the moving obstacle named ``obstacle`` leaves its prediction: from where it truly is it
    moves at ``velocity`` [m/s] (until ``until_s``, then holds; without, until it has left the room), or along
    ``waypoints`` (all later than ``time_s``) and then ``after``."""

    time_s: float = Field(ge=0)
    obstacle: str
    velocity: Vec3 | None = None
    until_s: float | None = None
    waypoints: list[WaypointModel] | None = Field(default=None, min_length=1, max_length=MAX_WAYPOINTS)
    after: Literal["hold", "leave"] = "hold"

    @model_validator(mode="after")
    def _one_motion(self) -> DeviationModel:
        if (self.velocity is None) == (self.waypoints is None):
            raise ValueError("give exactly one of velocity or waypoints")
        if self.waypoints is not None:
            ts = [w.t for w in self.waypoints]
            if ts[0] <= self.time_s or any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
                raise ValueError("waypoint times must increase and follow time_s")
        if self.until_s is not None and self.until_s <= self.time_s:
            raise ValueError("until_s must follow time_s")
        return self


class EventsModel(_Model):
    """What happens during a simulated flight: obstacle deviations, and the replanning settings."""

    events: list[DeviationModel] = Field(default_factory=list, max_length=100)
    start_delay_s: float = Field(default=0.4, ge=0, le=10)
    deadline_s: float | None = Field(default=None, gt=0, le=60)
    retry_s: float = Field(default=1.0, gt=0, le=60)


def to_deviations(model: EventsModel, scene: Scene) -> tuple[Deviation, ...]:
    """Core deviations of a validated events file; an unknown obstacle name is an error naming the event."""
    names = {ob.name for ob in scene.moving}
    out = []
    for i, ev in enumerate(model.events):
        if ev.obstacle not in names:
            raise InvalidRequestError(
                f"no moving obstacle named {ev.obstacle!r} (names: {sorted(names)})", f"events.{i}.obstacle"
            )
        out.append(
            Deviation(
                ev.time_s,
                ev.obstacle,
                ev.velocity,
                ev.until_s,
                tuple((w.t, w.position) for w in ev.waypoints or ()),
                AfterLast(ev.after),
            )
        )
    return tuple(out)


# --- jobs ----------------------------------------------------------------------------------------------------
class JobSummaryModel(BaseModel):
    """A job without its request and result (as listed). Times are UTC; ``attempts`` counts starts."""

    id: str
    state: JobState
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int
    budget_s: float
    plan_status: PlanStatus | None
    error: ErrorDetail | None


class JobModel(JobSummaryModel):
    """A job: its request, and the plan answer once it has one (``succeeded``, or ``cancelled`` after the
    planner returned what it had)."""

    request: PlanRequestModel
    result: PlanResponseModel | None


class JobPageModel(BaseModel):
    """Jobs newest first; pass ``next_cursor`` as ``cursor`` for the next page (null: no more)."""

    items: list[JobSummaryModel]
    next_cursor: str | None


class JobEventModel(BaseModel):
    """One entry of a job's event log (the SSE ``data``). ``kind``: ``state`` (the job's state changed:
    ``data.state``), or the planner's ``stage_started``, ``stage_finished``, ``seed_found``, ``ocp_iteration``,
    ``final``. ``seq`` counts from 1 per job and is the SSE ``id``."""

    seq: int
    kind: str
    stage: str
    data: dict[str, Any]
    wall_time: float


def _utc(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, tz=UTC)


def job_summary_model(rec: JobRecord) -> JobSummaryModel:
    return JobSummaryModel(
        id=rec.id,
        state=rec.state,
        created_at=datetime.fromtimestamp(rec.created_at, tz=UTC),
        started_at=_utc(rec.started_at),
        finished_at=_utc(rec.finished_at),
        attempts=rec.attempts,
        budget_s=rec.budget_s,
        plan_status=PlanStatus(rec.plan_status) if rec.plan_status else None,
        error=ErrorDetail.model_validate(rec.error) if rec.error else None,
    )


def job_model(rec: JobRecord) -> JobModel:
    return JobModel(
        **job_summary_model(rec).model_dump(),
        request=PlanRequestModel.model_validate(rec.request),
        result=PlanResponseModel.model_validate(rec.result) if rec.result else None,
    )


def job_event_model(ev: EventRecord) -> JobEventModel:
    return JobEventModel(seq=ev.seq, kind=ev.kind, stage=ev.stage, data=ev.data, wall_time=ev.wall_time)


def contingency_model(plan: ContingencyPlan | None) -> ContingencyModel | None:
    if plan is None:
        return None
    return ContingencyModel(
        mode=str(plan.mode),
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
                trajectory=trajectory_model(b.trajectory),  # type: ignore[arg-type]
                certificate=b.certificate,
            )
            for b in plan.branches
        ],
        plain_duration_s=plan.plain_duration_s,
        price_of_robustness_s=plan.price_of_robustness_s,
        solver_status=plan.solver_status,
        iterations=plan.iterations,
        solve_time_s=plan.solve_time_s,
        build_time_s=plan.build_time_s,
    )
