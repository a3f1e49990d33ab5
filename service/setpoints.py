"""``GET /v1/jobs/{id}/setpoints``: a finished job's plan as setpoints, streamed in a flight stack's format.

The numbers are :func:`kinopt.planning.export.setpoints`' (the library function behind ``kinopt export`` and the
SDK too); sampling runs in a thread, and the text is written chunk by chunk as the response streams (Starlette
iterates a plain iterator in its thread pool, one chunk per step), so a long trajectory at 1 kHz never sits in
memory as text nor holds the event loop: every format, ROS included, is written a few thousand samples at a
time."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

from kinopt.core.errors import ErrorDetail, InvalidRequestError
from kinopt.core.frames import Frame
from kinopt.core.setpoints import Setpoints
from kinopt.planning.export import (
    FORMAT_FRAMES,
    ExportFormat,
    MissingPartError,
    Part,
    check_frame,
    setpoints,
    text_chunks,
)
from kinopt.service.errors import ServiceError, ServiceErrorCode
from kinopt.service.job import JobRecord

MEDIA_TYPES: dict[ExportFormat, str] = {
    ExportFormat.JSON: "application/json",
    ExportFormat.CSV: "text/csv",
    ExportFormat.PX4: "application/x-ndjson",
    ExportFormat.ROS: "application/json",
    ExportFormat.MAVLINK: "application/octet-stream",
}


def default_frame(fmt: ExportFormat) -> Frame:
    """The frame a format is given in when none is asked: its own (PX4, MAVLink: NED; ROS: ENU), else lab."""
    return FORMAT_FRAMES.get(fmt, (Frame.LAB,))[-1]


def resolve_frame(fmt: ExportFormat, frame: Frame | None) -> Frame:
    """The frame to export in; 422 ``unsupported_frame`` for a format not defined in the frame asked."""
    chosen = default_frame(fmt) if frame is None else frame
    try:
        check_frame(fmt, chosen)
    except InvalidRequestError as exc:
        raise ServiceError(422, exc.detail) from None
    return chosen


def job_setpoints(
    job: JobRecord,
    rate_hz: float,
    frame: Frame,
    part: Part,
    origin_m: tuple[float, float, float],
    rotation_deg: float,
    max_samples: int,
) -> Setpoints:
    """The setpoints of a stored job (run in a thread): 409 when it has no result or no such verified part,
    422 naming the field for what the sampler refuses (the sample limit: ``resource_limit``)."""
    if job.result is None:
        message = f"job {job.id} is {job.state} and has no plan yet"
        raise ServiceError(409, ErrorDetail(ServiceErrorCode.JOB_NOT_FINISHED, message, "job_id"))
    doc: dict[str, Any] = {"request": job.request, **job.result}
    try:
        return setpoints(
            doc,
            rate_hz,
            frame,
            part=part,
            origin_m=origin_m,
            rotation_rad=math.radians(rotation_deg),
            max_samples=max_samples,
        )
    except MissingPartError as exc:
        raise ServiceError(409, ErrorDetail(ServiceErrorCode.NO_TRAJECTORY, exc.message, exc.field)) from None
    except InvalidRequestError as exc:
        raise ServiceError(422, exc.detail) from None


def body_chunks(sp: Setpoints, fmt: ExportFormat) -> Iterator[bytes]:
    """The response body in ``fmt``, a chunk of at most :data:`~kinopt.planning.export.CHUNK_ROWS` samples at a
    time. A generator: nothing is written until the stream asks, and Starlette asks in its thread pool, so the
    event loop never writes (it only sends), and each chunk is small enough that no single call holding the GIL
    (``json.dumps``, ``tolist``) keeps the loop from ``/healthz`` for long."""
    if fmt is ExportFormat.MAVLINK:
        from kinopt.planning import mavlink  # pymavlink: loaded by the first MAVLink export only

        yield from mavlink.tlog_blocks(mavlink.position_targets(sp))
        return
    for chunk in text_chunks(sp, fmt):
        yield chunk.encode()
