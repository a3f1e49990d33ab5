"""Export: a verified plan as setpoints a flight stack consumes, and the text formats they are written in.

:func:`setpoints` is the one library function behind ``kinopt export``, ``GET /v1/jobs/{id}/setpoints`` and the
SDK's ``setpoints``: it takes a plan (a :class:`PlanResult`, an answer as JSON data or a file, a job document, a
replan answer), picks a part of it (``trajectory``, ``seed``, a contingency branch ``intact`` / ``plus`` /
``minus`` from the crossing, or a replan's committed ``prefix``), refuses one that did not pass verification,
and samples it (:func:`kinopt.core.setpoints.sample`) on the plan clock, in a frame.

Writers (each yields text chunks, so that a long stream is never held whole): :func:`csv_chunks` (a header
naming units), :func:`px4_chunks` (JSON lines of PX4 ``TrajectorySetpoint``, NED), :func:`ros_chunks` (JSON
shaped like ROS ``trajectory_msgs/MultiDOFJointTrajectory`` and ``nav_msgs/Path``, ENU), :func:`json_chunks`
(the arrays of :meth:`Setpoints.to_dict`). MAVLink is binary: ``kinopt.planning.mavlink``.
"""

from __future__ import annotations

import functools
import io
import json
import math
from collections.abc import Callable, Iterator, Mapping
from enum import StrEnum
from os import PathLike
from typing import Any

import numpy as np

from kinopt.core.errors import ErrorCode, InvalidRequestError, KinoptError
from kinopt.core.frames import Frame, FrameTransform
from kinopt.core.setpoints import ARRAY_FIELDS, DEFAULT_MAX_SAMPLES, DEFAULT_RATE_HZ, Setpoints, sample
from kinopt.core.trajectory import Trajectory
from kinopt.core.vehicle import Array, Vehicle
from kinopt.planning.format import VehicleModel, to_trajectory, to_vehicle
from kinopt.planning.result import PlanResult


class ExportFormat(StrEnum):
    """``json``: the arrays; ``csv``: one row per sample; ``px4``: JSON lines of TrajectorySetpoint (NED);
    ``ros``: MultiDOFJointTrajectory and Path as JSON (ENU); ``mavlink``: SET_POSITION_TARGET_LOCAL_NED (NED),
    as a telemetry log (``.tlog``)."""

    JSON = "json"
    CSV = "csv"
    PX4 = "px4"
    ROS = "ros"
    MAVLINK = "mavlink"


class Part(StrEnum):
    """Which trajectory of a plan: the answer's ``trajectory``, its ``seed``, a contingency branch from the
    crossing (``intact``, ``plus``, ``minus``), or a replan answer's committed ``prefix``."""

    TRAJECTORY = "trajectory"
    SEED = "seed"
    INTACT = "intact"
    PLUS = "plus"
    MINUS = "minus"
    PREFIX = "prefix"


BRANCH_PARTS = (Part.INTACT, Part.PLUS, Part.MINUS)
# The frame each message format is defined in (PX4 and MAVLink local frames are NED; ROS is ENU, REP 103).
FORMAT_FRAMES: dict[ExportFormat, tuple[Frame, ...]] = {
    ExportFormat.PX4: (Frame.NED,),
    ExportFormat.MAVLINK: (Frame.NED,),
    ExportFormat.ROS: (Frame.LAB, Frame.ENU),
}


class MissingPartError(KinoptError):
    """The plan has no such trajectory, or it did not pass verification (HTTP 409)."""

    code = ErrorCode.VALIDATION_ERROR


def check_frame(fmt: ExportFormat | str, frame: Frame | str) -> tuple[ExportFormat, Frame]:
    """The format and frame, if the format is defined in that frame; else ``InvalidRequestError`` (code
    ``unsupported_frame``, field ``frame``)."""
    try:
        f = ExportFormat(fmt)
    except ValueError:
        raise InvalidRequestError(
            f"must be one of {', '.join(e.value for e in ExportFormat)}", field="format"
        ) from None
    try:
        fr = Frame(frame)
    except ValueError:
        raise InvalidRequestError(
            f"must be one of {', '.join(e.value for e in Frame)}", field="frame"
        ) from None
    allowed = FORMAT_FRAMES.get(f)
    if allowed is not None and fr not in allowed:
        raise InvalidRequestError(
            f"{f} setpoints are defined in {' or '.join(a.value for a in allowed)}, not {fr}",
            field="frame",
            code=ErrorCode.UNSUPPORTED_FRAME,
        )
    return f, fr


# --- picking the part of a plan --------------------------------------------------------------------------------
def _certified(cert: Mapping[str, Any] | None, what: str) -> None:
    if cert is not None and not cert.get("passed", False):
        raise MissingPartError(
            f"the {what} did not pass verification: {cert.get('reason', '')}", field="part"
        )


def _from_answer(
    answer: Mapping[str, Any], part: Part, replan: Mapping[str, Any] | None
) -> tuple[Trajectory, float]:
    """The part's trajectory and where its t = 0 lies on the plan clock [s], from an answer's JSON form."""
    start = float(answer.get("start_time_s") or 0.0)
    if part is Part.PREFIX:
        if replan is None:
            raise MissingPartError("only a replan answer has a committed prefix", field="part")
        _certified(replan.get("prefix_certificate"), "committed prefix")
        return to_trajectory(replan["prefix"]), float(replan["time_s"])
    if part in (Part.TRAJECTORY, Part.SEED):
        traj = answer.get(part.value)
        if traj is None:
            skipped = ((answer.get("stages") or {}).get("seed") or {}).get("skipped", "")
            raise MissingPartError(_missing(str(answer.get("status")), part, skipped), field="part")
        cert_key = "certificate" if part is Part.TRAJECTORY else "seed_certificate"
        _certified(answer.get(cert_key), part.value)
        return to_trajectory(traj), start
    cont = answer.get("contingency")
    branch = None if not cont else next((b for b in cont["branches"] if b["name"] == part.value), None)
    if cont is None or branch is None:
        raise MissingPartError(f"the plan has no contingency branch {part.value!r}", field="part")
    _certified(branch.get("certificate"), f"{part.value} branch")
    return to_trajectory(branch["trajectory"]), start + float(cont["crossing_time_s"])


def _missing(status: str, part: Part, skipped: str) -> str:
    """Why a plan has no ``part``: a skipped seed search says how to get one."""
    why = f"the plan ({status}) has no {part.value}"
    if part is Part.SEED and skipped:
        why += f": its seed search was skipped ({skipped}); plan with options.seed_skip_gap = null for one"
    return why


def _from_result(result: PlanResult, part: Part) -> tuple[Trajectory, float]:
    if part is Part.PREFIX:
        raise MissingPartError("only a replan answer has a committed prefix", field="part")
    if part in (Part.TRAJECTORY, Part.SEED):
        traj = result.trajectory if part is Part.TRAJECTORY else result.seed
        cert = result.certificate if part is Part.TRAJECTORY else result.seed_certificate
        if traj is None:
            raise MissingPartError(
                _missing(str(result.status), part, result.seed_stage.skipped), field="part"
            )
        _certified(None if cert is None else cert.to_dict(), part.value)
        return traj, 0.0
    cont = result.contingency
    branch = None if cont is None else next((b for b in cont.branches if b.name == part.value), None)
    if cont is None or branch is None:
        raise MissingPartError(f"the plan has no contingency branch {part.value!r}", field="part")
    _certified(branch.certificate.to_dict(), f"{part.value} branch")
    return branch.trajectory, cont.crossing_time_s


def read_plan(path: str | PathLike[str]) -> dict[str, Any]:
    """A plan document from a JSON file (``kinopt plan --out``, a job, an answer or a replan answer)."""
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except (OSError, ValueError) as exc:
        raise InvalidRequestError(f"cannot read {path}: {exc}", field="file") from None
    if not isinstance(doc, dict):
        raise InvalidRequestError(f"{path} holds no JSON object", field="file")
    return doc


def plan_part(
    source: PlanResult | Mapping[str, Any], part: Part | str = Part.TRAJECTORY
) -> tuple[Trajectory, float, Vehicle | None]:
    """The trajectory of ``part`` in a plan, where its t = 0 lies on the plan clock [s], and the vehicle of the
    plan's request when the document carries one. ``source``: a :class:`PlanResult`, or the JSON form of an
    answer, a ``kinopt plan --out`` file (answer and request), a job (request and result) or a replan answer
    (prefix and plan)."""
    try:
        p = Part(part)
    except ValueError:
        raise InvalidRequestError(
            f"must be one of {', '.join(e.value for e in Part)}", field="part"
        ) from None
    if isinstance(source, PlanResult):
        traj, t0 = _from_result(source, p)
        return traj, t0, None
    doc: Mapping[str, Any] = source
    replan = None
    if "state" in doc and "result" in doc:  # a job document
        if doc["result"] is None:
            raise MissingPartError(f"the job is {doc['state']} and has no result yet", field="job_id")
        answer = doc["result"]
    elif "prefix" in doc and "plan" in doc:  # a replan answer
        answer, replan = doc["plan"], doc
    else:
        answer = doc
    request = doc.get("request")
    vehicle = None
    if isinstance(request, Mapping) and "vehicle" in request:
        vehicle = to_vehicle(VehicleModel.model_validate(request["vehicle"]))
    try:
        traj, t0 = _from_answer(answer, p, replan)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, KinoptError):
            raise
        raise InvalidRequestError(f"not a kinopt plan: {exc}", field="file") from None
    return traj, t0, vehicle


def setpoints(
    source: PlanResult | Trajectory | Mapping[str, Any] | str | PathLike[str],
    rate_hz: float = DEFAULT_RATE_HZ,
    frame: Frame | str = Frame.LAB,
    *,
    part: Part | str = Part.TRAJECTORY,
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rotation_rad: float = 0.0,
    vehicle: Vehicle | None = None,
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> Setpoints:
    """The setpoints of a verified plan's ``part`` at ``rate_hz`` (default 50 Hz, at most 1 kHz) in ``frame``
    (``lab``, ``enu`` or ``ned``, with the local frame's ``origin_m`` in lab coordinates [m] and
    ``rotation_rad`` from its east axis to the lab's x axis: :mod:`kinopt.core.frames`); times on the plan
    clock [s]. ``source``: a plan (see :func:`plan_part`), its JSON file's path, or a bare trajectory.
    ``vehicle``: the dynamics (default: the plan request's, else the defaults; it matters for the broken-motor
    branches). Raises ``InvalidRequestError`` naming the field, :class:`MissingPartError` (field ``part``)."""
    transform = FrameTransform(Frame(frame), origin_m, rotation_rad)
    if isinstance(source, Trajectory):
        traj, t0, own = source, 0.0, None
    else:
        doc = read_plan(source) if isinstance(source, str | PathLike) else source
        traj, t0, own = plan_part(doc, part)
    sp = sample(traj, rate_hz, vehicle or own, t0_s=t0, max_samples=max_samples)
    return sp.in_frame(transform)


# --- writers ---------------------------------------------------------------------------------------------------
CHUNK_ROWS = 2000
CSV_COLUMNS = (
    "time_s",
    "x_m",
    "y_m",
    "z_m",
    "vx_m_s",
    "vy_m_s",
    "vz_m_s",
    "ax_m_s2",
    "ay_m_s2",
    "az_m_s2",
    "yaw_rad",
    "yaw_rate_rad_s",
    "pitch_rad",
    "speed_m_s",
    "omega_rad_s",
    "alpha_rad_s",
    "accel_m_s2",
)
"""The CSV header: x, y, z and yaw in the setpoints' frame (NED: x north, y east, z down, yaw from north
clockwise); pitch, speed and the model's controls (omega, alpha, a) as the model has them."""


def table(sp: Setpoints) -> Array:
    """The samples as rows (m, 17) in :data:`CSV_COLUMNS` order (-0.0 written as 0)."""
    return 0.0 + np.column_stack(
        [
            sp.times,
            sp.position,
            sp.velocity,
            sp.acceleration,
            sp.yaw,
            sp.yaw_rate,
            sp.pitch,
            sp.speed,
            sp.controls,
        ]
    )


def csv_chunks(sp: Setpoints) -> Iterator[str]:
    """CSV text: the header line, then one row per sample (``%.9g``)."""
    yield ",".join(CSV_COLUMNS) + "\n"
    rows = table(sp)
    for lo in range(0, len(rows), CHUNK_ROWS):
        buf = io.StringIO()
        np.savetxt(buf, rows[lo : lo + CHUNK_ROWS], fmt="%.9g", delimiter=",")
        yield buf.getvalue()


def _need(sp: Setpoints, fmt: ExportFormat) -> None:
    check_frame(fmt, sp.frame)


def px4_messages(sp: Setpoints) -> Iterator[dict[str, Any]]:
    """PX4 ``TrajectorySetpoint`` fields per sample (NED): ``timestamp`` [us, plan clock], ``position`` [m],
    ``velocity`` [m/s], ``acceleration`` [m/s^2], ``jerk`` (NaN: not given), ``yaw`` [rad], ``yawspeed``
    [rad/s]."""
    _need(sp, ExportFormat.PX4)
    stamps = np.rint(sp.times * 1e6).astype(np.int64)
    nan3 = [math.nan] * 3
    for i in range(len(sp)):
        yield {
            "timestamp": int(stamps[i]),
            "position": sp.position[i].tolist(),
            "velocity": sp.velocity[i].tolist(),
            "acceleration": sp.acceleration[i].tolist(),
            "jerk": nan3,
            "yaw": float(sp.yaw[i]),
            "yawspeed": float(sp.yaw_rate[i]),
        }


def px4_chunks(sp: Setpoints) -> Iterator[str]:
    """JSON lines of :func:`px4_messages` (``NaN`` as Python's and JavaScript's literal, as PX4 means it)."""
    lines: list[str] = []
    for msg in px4_messages(sp):
        lines.append(json.dumps(msg))
        if len(lines) == CHUNK_ROWS:
            yield "\n".join(lines) + "\n"
            lines = []
    if lines:
        yield "\n".join(lines) + "\n"


def _stamp(t: float) -> dict[str, int]:
    sec = math.floor(t)
    return {"sec": int(sec), "nanosec": int(round((t - sec) * 1e9)) % 1_000_000_000}


def quaternions(yaw: Array, pitch: Array) -> Array:
    """Orientation quaternions (m, 4) (x, y, z, w) of a body (x forward, y left, z up) at ``yaw`` about z and
    nose-up ``pitch`` (the model's theta, a rotation of -theta about the body's y): Rz(yaw) Ry(-pitch)."""
    cz, sz = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    cy, sy = np.cos(-0.5 * pitch), np.sin(-0.5 * pitch)
    return np.column_stack([-sz * sy, cz * sy, sz * cy, cz * cy])


def _ros_parts(sp: Setpoints) -> tuple[Array, Array, float]:
    """Per sample: the orientation quaternions, the world-frame angular velocity; the first sample's time."""
    _need(sp, ExportFormat.ROS)
    q = quaternions(sp.yaw, sp.pitch)
    pitch_rate = sp.controls[:, 1]  # theta' = alpha
    left = np.column_stack([-np.sin(sp.yaw), np.cos(sp.yaw), np.zeros(len(sp))])
    angular = -pitch_rate[:, None] * left
    angular[:, 2] += sp.yaw_rate
    return q, angular, float(sp.times[0]) if len(sp) else 0.0


def _vec(v: list[float]) -> dict[str, float]:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _quat(r: list[float]) -> dict[str, float]:
    return {"x": r[0], "y": r[1], "z": r[2], "w": r[3]}


def _ros_points(sp: Setpoints, q: Array, angular: Array, t0: float, lo: int, hi: int) -> list[dict[str, Any]]:
    """The MultiDOFJointTrajectory points of samples ``lo`` to ``hi``."""
    pos, vel, acc = sp.position[lo:hi].tolist(), sp.velocity[lo:hi].tolist(), sp.acceleration[lo:hi].tolist()
    quats, ang, times = q[lo:hi].tolist(), angular[lo:hi].tolist(), sp.times[lo:hi].tolist()
    return [
        {
            "transforms": [{"translation": _vec(pos[i]), "rotation": _quat(quats[i])}],
            "velocities": [{"linear": _vec(vel[i]), "angular": _vec(ang[i])}],
            "accelerations": [{"linear": _vec(acc[i]), "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}],
            "time_from_start": _stamp(times[i] - t0),
        }
        for i in range(hi - lo)
    ]


def _ros_poses(sp: Setpoints, q: Array, frame_id: str, lo: int, hi: int) -> list[dict[str, Any]]:
    """The nav_msgs/Path poses of samples ``lo`` to ``hi``."""
    pos, quats, times = sp.position[lo:hi].tolist(), q[lo:hi].tolist(), sp.times[lo:hi].tolist()
    return [
        {
            "header": {"stamp": _stamp(times[i]), "frame_id": frame_id},
            "pose": {"position": _vec(pos[i]), "orientation": _quat(quats[i])},
        }
        for i in range(hi - lo)
    ]


def ros_document(sp: Setpoints, frame_id: str = "map", child_frame_id: str = "base_link") -> dict[str, Any]:
    """``{"multi_dof_joint_trajectory": ..., "path": ...}``: the fields of ROS ``MultiDOFJointTrajectory`` and
    ``nav_msgs/Path`` (ENU). ``header.stamp`` is the first sample's time on the plan clock and each point's
    ``time_from_start`` is relative to it; transforms carry position and orientation, velocities the linear
    velocity and the angular velocity in the world frame (yaw rate about z, pitch rate about the heading's left
    axis), accelerations the linear acceleration (angular: zero, not given). :func:`ros_chunks` writes it as
    JSON a chunk at a time."""
    q, angular, t0 = _ros_parts(sp)
    header = {"stamp": _stamp(t0), "frame_id": frame_id}
    points = _ros_points(sp, q, angular, t0, 0, len(sp))
    poses = _ros_poses(sp, q, frame_id, 0, len(sp))
    return {
        "multi_dof_joint_trajectory": {"header": header, "joint_names": [child_frame_id], "points": points},
        "path": {"header": header, "poses": poses},
    }


def _list_chunks(n: int, rows: Callable[[int, int], list[Any]]) -> Iterator[str]:
    """``json.dumps`` of a list of ``n`` items, :data:`CHUNK_ROWS` items at a time (``rows(lo, hi)``)."""
    yield "["
    for lo in range(0, n, CHUNK_ROWS):
        text = json.dumps(rows(lo, min(lo + CHUNK_ROWS, n)))[1:-1]
        yield (", " if lo else "") + text
    yield "]"


def ros_chunks(sp: Setpoints, frame_id: str = "map", child_frame_id: str = "base_link") -> Iterator[str]:
    """``json.dumps(ros_document(sp))``, the same text, :data:`CHUNK_ROWS` samples at a time: no chunk (nor the
    work of one) grows with the trajectory."""
    q, angular, t0 = _ros_parts(sp)
    header = json.dumps({"stamp": _stamp(t0), "frame_id": frame_id})
    n = len(sp)
    yield f'{{"multi_dof_joint_trajectory": {{"header": {header}, "joint_names": {json.dumps([child_frame_id])}'
    yield ', "points": '
    yield from _list_chunks(n, lambda lo, hi: _ros_points(sp, q, angular, t0, lo, hi))
    yield f'}}, "path": {{"header": {header}, "poses": '
    yield from _list_chunks(n, lambda lo, hi: _ros_poses(sp, q, frame_id, lo, hi))
    yield "}}"


def _rows(array: Array, lo: int, hi: int) -> list[Any]:
    return list(array[lo:hi].tolist())


def json_chunks(sp: Setpoints) -> Iterator[str]:
    """:meth:`Setpoints.to_dict` as JSON text (``json.dumps`` of it without separators' spaces changed), one
    scalar at a time and each array :data:`CHUNK_ROWS` rows at a time."""
    yield "{"
    for n, (key, value) in enumerate(sp.header_dict().items()):
        yield ("," if n else "") + json.dumps(key) + ":" + json.dumps(value)
    for key in ARRAY_FIELDS:
        array = getattr(sp, key)
        yield "," + json.dumps(key) + ":"
        yield from _list_chunks(len(array), functools.partial(_rows, array))
    yield "}"


def text_chunks(sp: Setpoints, fmt: ExportFormat | str) -> Iterator[str]:
    """The setpoints in a text format (``json``, ``csv``, ``px4``, ``ros``)."""
    f, _ = check_frame(fmt, sp.frame)
    if f is ExportFormat.CSV:
        return csv_chunks(sp)
    if f is ExportFormat.PX4:
        return px4_chunks(sp)
    if f is ExportFormat.ROS:
        return ros_chunks(sp)
    if f is ExportFormat.JSON:
        return json_chunks(sp)
    raise InvalidRequestError("mavlink is binary: see kinopt.planning.mavlink", field="format")
