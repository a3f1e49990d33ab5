"""MAVLink setpoint streams through pymavlink (MAVLink 2, the ``common`` dialect).

:func:`position_targets`: one ``SET_POSITION_TARGET_LOCAL_NED`` per sample (``MAV_FRAME_LOCAL_NED``; type mask
:data:`TYPE_MASK`: position, velocity, acceleration, yaw and yaw rate all used, ``FORCE_SET`` off so the
accelerations are accelerations); :func:`trajectory_waypoints`: ``TRAJECTORY_REPRESENTATION_WAYPOINTS`` in
chunks of 5 samples. :func:`write_tlog` writes them as a telemetry log (each packet after its 8-byte big-endian
timestamp in microseconds, on the plan clock: what QGroundControl, MAVProxy and ``mavutil`` read), and
:func:`send_udp` sends them to a ``host:port``, paced at the setpoints' times or all at once.

``time_boot_ms`` and ``time_usec`` are the plan clock (the sample's time); a sender that streams to a running
autopilot adds its boot time.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterable, Iterator
from os import PathLike
from typing import BinaryIO

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.dialects.v20.common import MAVLink_message as Message

from kinopt.core.setpoints import Setpoints
from kinopt.planning.export import ExportFormat, check_frame

# Nothing ignored: every bit of POSITION_TARGET_TYPEMASK set would make the autopilot ignore that field.
TYPE_MASK = 0
IGNORED = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
"""The bits a setpoint would set to leave out a field: :data:`TYPE_MASK` has none of them (nor FORCE_SET)."""
WAYPOINTS_PER_MESSAGE = 5
ROWS_PER_STEP = 2000  # samples converted at once, and telemetry-log records per chunk of tlog_chunks
SOURCE_SYSTEM = 255  # a ground station's id, as MAVROS and QGroundControl use
SOURCE_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER


def _ned(sp: Setpoints) -> None:
    check_frame(ExportFormat.MAVLINK, sp.frame)


def position_targets(
    sp: Setpoints, target_system: int = 1, target_component: int = 1
) -> Iterator[mavlink.MAVLink_set_position_target_local_ned_message]:
    """One ``SET_POSITION_TARGET_LOCAL_NED`` per sample (the setpoints must be NED)."""
    _ned(sp)
    ms = np.rint(sp.times * 1e3).astype(np.int64)
    columns = np.column_stack([sp.position, sp.velocity, sp.acceleration, sp.yaw, sp.yaw_rate])
    for lo in range(0, len(sp), ROWS_PER_STEP):  # a slice at a time: no step grows with the trajectory
        stamps = ms[lo : lo + ROWS_PER_STEP].tolist()
        for t_ms, r in zip(stamps, columns[lo : lo + ROWS_PER_STEP].tolist(), strict=True):
            yield mavlink.MAVLink_set_position_target_local_ned_message(
                t_ms,
                target_system,
                target_component,
                mavlink.MAV_FRAME_LOCAL_NED,
                TYPE_MASK,
                *r,
            )


def trajectory_waypoints(
    sp: Setpoints,
) -> Iterator[mavlink.MAVLink_trajectory_representation_waypoints_message]:
    """``TRAJECTORY_REPRESENTATION_WAYPOINTS`` with up to 5 samples each (``time_usec``: the first's time;
    unused slots NaN, as the message defines), in NED."""
    _ned(sp)
    nan = float("nan")
    n = len(sp)
    for lo in range(0, n, WAYPOINTS_PER_MESSAGE):
        sl = slice(lo, min(lo + WAYPOINTS_PER_MESSAGE, n))
        k = sl.stop - sl.start

        def pad(values: np.ndarray, k: int = k) -> list[float]:
            return [float(v) for v in values] + [nan] * (WAYPOINTS_PER_MESSAGE - k)

        p, v, a = sp.position[sl], sp.velocity[sl], sp.acceleration[sl]
        yield mavlink.MAVLink_trajectory_representation_waypoints_message(
            int(round(float(sp.times[lo]) * 1e6)),
            k,
            pad(p[:, 0]),
            pad(p[:, 1]),
            pad(p[:, 2]),
            pad(v[:, 0]),
            pad(v[:, 1]),
            pad(v[:, 2]),
            pad(a[:, 0]),
            pad(a[:, 1]),
            pad(a[:, 2]),
            pad(sp.yaw[sl]),
            pad(sp.yaw_rate[sl]),
            [mavlink.MAV_CMD_NAV_WAYPOINT] * k + [0] * (WAYPOINTS_PER_MESSAGE - k),
        )


def messages(sp: Setpoints, waypoints: bool = False) -> list[Message]:
    """The stream: the position targets, or (``waypoints``) the waypoint chunks."""
    return list(trajectory_waypoints(sp) if waypoints else position_targets(sp))


def _packer() -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=SOURCE_SYSTEM, srcComponent=SOURCE_COMPONENT)


def _stamp_us(msg: Message) -> int:
    if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
        return int(msg.time_boot_ms) * 1000
    return int(msg.time_usec)


def tlog_chunks(msgs: Iterable[Message]) -> Iterator[bytes]:
    """Telemetry-log records: an 8-byte big-endian timestamp [us] then the MAVLink 2 packet."""
    mav = _packer()
    for msg in msgs:
        yield struct.pack(">Q", _stamp_us(msg)) + msg.pack(mav)


def tlog_blocks(msgs: Iterable[Message], records: int = ROWS_PER_STEP) -> Iterator[bytes]:
    """:func:`tlog_chunks` joined ``records`` at a time (what a stream writes: few, bounded chunks)."""
    block: list[bytes] = []
    for rec in tlog_chunks(msgs):
        block.append(rec)
        if len(block) == records:
            yield b"".join(block)
            block = []
    if block:
        yield b"".join(block)


def write_tlog(msgs: Iterable[Message], out: str | PathLike[str] | BinaryIO) -> int:
    """Write a telemetry log to a path or binary file; returns the number of messages."""
    count = 0
    if isinstance(out, str | PathLike):
        with open(out, "wb") as fh:
            return write_tlog(msgs, fh)
    for rec in tlog_chunks(msgs):
        out.write(rec)
        count += 1
    return count


def send_udp(msgs: Iterable[Message], host: str, port: int, realtime: bool = True) -> int:
    """Send the packets to ``host:port`` over UDP (as ``mavutil``'s ``udpout:``); ``realtime``: each at its
    time after the first (a flight stack follows them as they come), else all at once. Returns the count."""
    mav = _packer()
    count = 0
    t_first: float | None = None
    wall0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for msg in msgs:
            if realtime:
                t = _stamp_us(msg) * 1e-6
                t_first = t if t_first is None else t_first
                delay = (t - t_first) - (time.monotonic() - wall0)
                if delay > 0:
                    time.sleep(delay)
            sock.sendto(msg.pack(mav), (host, port))
            count += 1
    return count


def read_tlog(path: str | PathLike[str]) -> list[Message]:
    """The messages of a telemetry log (as :func:`write_tlog` writes it), decoded by pymavlink."""
    with open(path, "rb") as fh:
        data = fh.read()
    parser = mavlink.MAVLink(None)
    out: list[Message] = []
    pos = 0
    while pos + 8 < len(data):
        pos += 8
        # MAVLink 2: magic, payload length, incompat flags (bit 0: signed) ... 10-byte header, 2-byte CRC.
        length = 12 + data[pos + 1] + (13 if data[pos + 2] & 1 else 0)
        msg = parser.decode(bytearray(data[pos : pos + length]))
        out.append(msg)
        pos += length
    return out
