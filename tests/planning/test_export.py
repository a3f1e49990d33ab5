"""Export: the setpoints fly back onto the verified trajectory (within 1 cm, clear of every obstacle), and every
format carries the same numbers (MAVLink decoded by pymavlink against the CSV, PX4 lines, ROS-shaped JSON)."""

from __future__ import annotations

import copy
import io
import json
import math
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink_common

from kinopt.core.errors import ErrorCode, InvalidRequestError
from kinopt.core.frames import Frame, FrameTransform
from kinopt.core.setpoints import Setpoints, sample
from kinopt.core.trajectory import Trajectory
from kinopt.core.verify import Verifier
from kinopt.planning import mavlink
from kinopt.planning.export import (
    CHUNK_ROWS,
    CSV_COLUMNS,
    MissingPartError,
    csv_chunks,
    json_chunks,
    px4_chunks,
    quaternions,
    ros_chunks,
    ros_document,
    setpoints,
)
from kinopt.planning.format import load_request, to_trajectory, trajectory_model
from kinopt.planning.replan import CurrentPlan, committed_prefix
from tests.conftest import ROOT

ROPE_PLAN: dict[str, Any] = json.loads((ROOT / "tests" / "service" / "data" / "rope_plan.json").read_text())
PROBLEM, OPTIONS = load_request(ROPE_PLAN["request"])


def fly_back(sp: Setpoints, part: str) -> tuple[float, Any]:
    """Fly the sampled controls (held as the plan held its own) from the first setpoint's state through the
    model; the largest distance [m] from the verified flight on a 1 kHz grid, and the verifier's certificate
    of the re-flown motion against every obstacle."""
    back = Trajectory(sp.times - sp.times[0], sp.lab_states(), sp.controls, sp.hold, sp.sign)
    verified = setpoints(ROPE_PLAN, 1000.0, part=part)
    again = sample(back, 1000.0, PROBLEM.vehicle, t0_s=float(sp.times[0]))
    np.testing.assert_allclose(again.times, verified.times, atol=1e-9)
    deviation = float(np.max(np.linalg.norm(again.position - verified.position, axis=1)))
    verifier = Verifier(PROBLEM, required_clearance_m=OPTIONS.ocp.clearance_margin_m)
    cert = verifier.verify(back, start=sp.lab_states()[0], require_goal=False)
    return deviation, cert


def exported(rate: float, part: str, frame: str = "ned") -> Setpoints:
    return setpoints(ROPE_PLAN, rate, frame, part=part)


@pytest.mark.parametrize("rate", [50.0, 250.0])
@pytest.mark.parametrize("part", ["trajectory", "intact", "plus", "minus"])
def test_setpoints_fly_back_onto_the_verified_trajectory(rate: float, part: str) -> None:
    sp = exported(rate, part)  # NED, as PX4 takes them: flown back from the lab states they convert back to
    deviation, cert = fly_back(sp, part)
    assert deviation <= 0.01, f"{part} at {rate} Hz deviates {deviation:.4f} m"
    assert cert.collision_free and cert.passed, cert.reason
    assert cert.min_clearance_m >= OPTIONS.ocp.clearance_margin_m
    if rate == 250.0:
        assert deviation <= 1e-3  # and it converges with the rate


def test_the_seed_flies_back_too_at_250_hz() -> None:
    # A zero-order hold switches between samples: at 50 Hz that costs up to 9 mm here, at 250 Hz 2 mm.
    sp = exported(250.0, "seed")
    assert sp.hold == "zero_order"
    deviation, cert = fly_back(sp, "seed")
    assert deviation <= 0.005 and cert.collision_free, (deviation, cert.reason)


def test_an_unverified_part_is_refused() -> None:
    doc = copy.deepcopy(ROPE_PLAN)
    doc["contingency"]["branches"][1]["certificate"]["passed"] = False
    with pytest.raises(MissingPartError) as e:
        setpoints(doc, part="plus")
    assert e.value.field == "part" and "verification" in e.value.message
    setpoints(doc, part="minus")  # the others still export


def test_missing_parts_name_the_field() -> None:
    doc = {k: v for k, v in ROPE_PLAN.items() if k != "contingency"}
    with pytest.raises(MissingPartError) as e:
        setpoints(doc, part="plus")
    assert e.value.field == "part"
    with pytest.raises(MissingPartError):
        setpoints(ROPE_PLAN, part="prefix")  # only a replan answer has one
    with pytest.raises(InvalidRequestError) as e2:
        setpoints(ROPE_PLAN, part="branch")
    assert e2.value.field == "part"


def test_branches_start_at_the_crossing_under_the_requests_vehicle() -> None:
    cont = ROPE_PLAN["contingency"]
    sp = setpoints(ROPE_PLAN, 50.0, part="plus")
    assert sp.times[0] == pytest.approx(cont["crossing_time_s"])
    np.testing.assert_allclose(sp.lab_states()[0, :3], cont["crossing_state"][:3], atol=1e-9)
    assert sp.sign == 1
    # the yaw drift of the broken motor is the request's eps_psi: yaw rate = omega + eps_psi
    eps = ROPE_PLAN["request"].get("vehicle", {}).get("broken", {}).get("eps_psi", 0.2)
    np.testing.assert_allclose(sp.yaw_rate, sp.controls[:, 0] + eps, atol=1e-12)


def test_a_replan_answers_prefix_exports_on_the_plan_clock() -> None:
    traj = to_trajectory(ROPE_PLAN["trajectory"])
    current = CurrentPlan(PROBLEM, traj)
    state = traj.state_at(np.array([2.0]))[0]
    prefix = committed_prefix(current, Verifier(PROBLEM), 2.0, state, 0.4)
    answer = {
        "time_s": 2.0,
        "start_time_s": 2.4,
        "prefix": trajectory_model(prefix).model_dump(mode="json"),
        "prefix_certificate": {"passed": True, "reason": ""},
        "plan": {k: v for k, v in ROPE_PLAN.items() if k != "request"},
    }
    sp = setpoints(answer, 50.0, part="prefix")
    np.testing.assert_allclose(sp.times, 2.0 + np.arange(21) / 50.0, atol=1e-12)
    np.testing.assert_allclose(sp.position[0], state[:3])
    np.testing.assert_allclose(sp.position[-1], prefix.states[-1, :3], atol=1e-9)
    # a job document (request + result) gives the same numbers as the plan file
    job = {"id": "x", "state": "succeeded", "request": ROPE_PLAN["request"], "result": answer["plan"]}
    np.testing.assert_array_equal(setpoints(job, 50.0).position, setpoints(ROPE_PLAN, 50.0).position)


def _csv(sp: Setpoints) -> tuple[list[str], np.ndarray]:
    text = "".join(csv_chunks(sp))
    header, _, body = text.partition("\n")
    return header.split(","), np.loadtxt(io.StringIO(body), delimiter=",")


def test_csv_names_units_and_is_in_the_frame() -> None:
    ned = exported(50.0, "trajectory")
    header, rows = _csv(ned)
    assert header == list(CSV_COLUMNS) and header[:4] == ["time_s", "x_m", "y_m", "z_m"]
    lab = exported(50.0, "trajectory", "lab")
    _, lab_rows = _csv(lab)
    np.testing.assert_allclose(rows[:, 1], lab_rows[:, 2], rtol=1e-8, atol=1e-9)  # north = lab y
    np.testing.assert_allclose(rows[:, 3], -lab_rows[:, 3], rtol=1e-8, atol=1e-9)  # down = -up
    np.testing.assert_allclose(
        rows[:, 10], (np.pi / 2 - lab_rows[:, 10] + np.pi) % (2 * np.pi) - np.pi, atol=1e-8
    )


def test_mavlink_log_decodes_to_the_csv(tmp_path: Path) -> None:
    sp = exported(50.0, "trajectory")
    _, rows = _csv(sp)
    path = tmp_path / "setpoints.tlog"
    assert mavlink.write_tlog(mavlink.position_targets(sp), path) == len(sp)
    conn = mavutil.mavlink_connection(str(path))  # pymavlink's own log reader
    decoded = []
    while (msg := conn.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        decoded.append(msg)
    conn.close()
    assert len(decoded) == len(rows)
    assert {m.type_mask for m in decoded} == {0} and {m.coordinate_frame for m in decoded} == {1}
    assert mavlink.TYPE_MASK & mavlink.IGNORED == 0  # nothing of position ... yaw rate is ignored
    got = np.array(
        [[m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate] for m in decoded]
    )
    np.testing.assert_allclose(got, rows[:, 1:12], rtol=1e-6, atol=2e-7)  # float32 on the wire
    np.testing.assert_array_equal([m.time_boot_ms for m in decoded], np.rint(rows[:, 0] * 1000))
    # our reader agrees with pymavlink's
    ours = mavlink.read_tlog(path)
    assert [m.x for m in ours] == [m.x for m in decoded]


def test_mavlink_over_udp_to_loopback() -> None:
    # 10 Hz: 83 datagrams, well inside a socket's receive queue (a burst of hundreds can overflow it: a real
    # stream is paced, realtime=True)
    sp = exported(10.0, "plus")
    msgs = mavlink.messages(sp)
    assert len(msgs) < 100
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(10.0)
        port = rx.getsockname()[1]
        assert mavlink.send_udp(msgs, "127.0.0.1", port, realtime=False) == len(msgs)
        parser = mavlink_common.MAVLink(None)
        got: list[Any] = []
        while len(got) < len(msgs):
            got += parser.parse_buffer(rx.recv(4096)) or []
    assert [m.get_type() for m in got] == ["SET_POSITION_TARGET_LOCAL_NED"] * len(msgs)
    assert got[0].get_srcSystem() == mavlink.SOURCE_SYSTEM
    np.testing.assert_allclose([m.x for m in got], sp.position[:, 0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose([m.yaw_rate for m in got], sp.yaw_rate, rtol=1e-6, atol=1e-6)


def test_mavlink_waypoints_come_five_at_a_time() -> None:
    sp = exported(50.0, "minus")
    chunks = list(mavlink.trajectory_waypoints(sp))
    assert len(chunks) == math.ceil(len(sp) / 5)
    assert [c.valid_points for c in chunks[:-1]] == [5] * (len(chunks) - 1)
    assert chunks[-1].valid_points == len(sp) - 5 * (len(chunks) - 1)
    xs = np.concatenate([c.pos_x[: c.valid_points] for c in chunks])
    np.testing.assert_allclose(xs, sp.position[:, 0])
    assert chunks[-1].valid_points == 2  # 407 samples
    assert all(math.isnan(v) for v in chunks[-1].pos_x[2:])
    # and they survive packing and decoding
    mav = mavlink_common.MAVLink(None)
    packed = b"".join(c.pack(mav) for c in chunks[:2])
    decoded = mavlink_common.MAVLink(None).parse_buffer(packed)
    np.testing.assert_allclose(decoded[1].vel_y, sp.velocity[5:10, 1], rtol=1e-6, atol=1e-7)


def test_px4_lines_are_trajectory_setpoints_in_ned() -> None:
    sp = exported(50.0, "trajectory")
    lines = "".join(px4_chunks(sp)).splitlines()
    assert len(lines) == len(sp)
    msgs = [json.loads(line) for line in lines]  # NaN: Python's json reads it
    assert set(msgs[0]) == {"timestamp", "position", "velocity", "acceleration", "jerk", "yaw", "yawspeed"}
    assert [m["timestamp"] for m in msgs[:3]] == [0, 20_000, 40_000]
    assert all(math.isnan(v) for v in msgs[7]["jerk"])
    np.testing.assert_array_equal([m["position"] for m in msgs], sp.position)
    np.testing.assert_array_equal([m["yawspeed"] for m in msgs], sp.yaw_rate)
    with pytest.raises(InvalidRequestError) as e:
        "".join(px4_chunks(exported(50.0, "trajectory", "lab")))
    assert e.value.field == "frame" and e.value.code is ErrorCode.UNSUPPORTED_FRAME


def test_ros_document_is_shaped_like_the_messages() -> None:
    sp = exported(50.0, "trajectory", "enu")
    doc = json.loads(json.dumps(ros_document(sp)))
    traj, path = doc["multi_dof_joint_trajectory"], doc["path"]
    assert traj["joint_names"] == ["base_link"] and traj["header"]["frame_id"] == "map"
    assert len(traj["points"]) == len(path["poses"]) == len(sp)
    p = traj["points"][50]
    assert p["time_from_start"] == {"sec": 1, "nanosec": 0}
    t = p["transforms"][0]["translation"]
    np.testing.assert_allclose([t["x"], t["y"], t["z"]], sp.position[50])
    assert path["poses"][50]["pose"]["position"] == t
    # the orientation turns the body's x axis onto the heading (cos psi cos theta, sin psi cos theta, sin theta)
    q = quaternions(sp.yaw, sp.pitch)
    x, y, z, w = q.T
    fwd = np.column_stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    heading = np.column_stack(
        [np.cos(sp.yaw) * np.cos(sp.pitch), np.sin(sp.yaw) * np.cos(sp.pitch), np.sin(sp.pitch)]
    )
    np.testing.assert_allclose(fwd, heading, atol=1e-12)
    assert np.max(np.abs(sp.pitch)) > 0.01  # the pitch term is exercised
    with pytest.raises(InvalidRequestError):
        ros_document(sp.in_frame(FrameTransform(Frame.NED)))


@pytest.mark.slow
def test_a_fresh_plan_exports_from_the_result() -> None:
    import kinopt

    problem, options = kinopt.load_request(ROOT / "examples" / "lab.json")
    result = kinopt.plan(problem, options)
    assert result.trajectory is not None and result.certificate is not None and result.certificate.passed
    for rate in (50.0, 250.0):
        sp = kinopt.setpoints(result, rate, "ned", vehicle=problem.vehicle)
        back = Trajectory(sp.times, sp.lab_states(), sp.controls, sp.hold, sp.sign)
        ref = sample(result.trajectory, 1000.0, problem.vehicle)
        again = sample(back, 1000.0, problem.vehicle)
        assert np.max(np.linalg.norm(again.position - ref.position, axis=1)) <= 0.01
        verifier = Verifier(problem, required_clearance_m=options.ocp.clearance_margin_m)
        cert = verifier.verify(back, require_goal=False)
        assert cert.collision_free and cert.min_clearance_m >= options.ocp.clearance_margin_m, cert.reason


def test_a_plan_whose_seed_search_was_skipped_says_how_to_get_a_seed() -> None:
    import kinopt

    problem, options = kinopt.load_request(ROOT / "examples" / "lab.json")
    result = kinopt.plan(problem, options)  # the guide's answer is 0.46 % above the bound: no seed search
    assert result.seed is None and result.seed_stage.skipped
    from kinopt.planning.format import response_model

    answer = response_model(result).model_dump(mode="json")
    for plan_doc in (result, answer):
        with pytest.raises(MissingPartError) as e:
            kinopt.setpoints(plan_doc, 50.0, part="seed", vehicle=problem.vehicle)
        assert e.value.field == "part" and "seed_skip_gap = null" in e.value.message


def test_the_ros_and_json_writers_chunk_the_whole_documents_text() -> None:
    """Written a few thousand samples at a time, the text is the one ``json.dumps`` of the whole document
    gives; no chunk grows with the trajectory (a 490 s plan at 1 kHz was one 468 MB string)."""
    sp = exported(1000.0, "trajectory", "enu")
    assert len(sp) > 2 * CHUNK_ROWS  # several chunks, and a last partial one
    ros = list(ros_chunks(sp))
    assert "".join(ros) == json.dumps(ros_document(sp))
    assert max(len(c) for c in ros) < CHUNK_ROWS * 1000  # at most about 500 bytes a sample per chunk
    data = sp.to_dict()
    whole = "{" + ",".join(json.dumps(k) + ":" + json.dumps(v) for k, v in data.items()) + "}"
    arrays = list(json_chunks(sp))
    assert "".join(arrays) == whole and json.loads("".join(arrays)) == data
    assert max(len(c) for c in arrays) < CHUNK_ROWS * 100
    empty = Setpoints.from_dict(
        {**data, **{k: [] for k in data if isinstance(data[k], list) and k != "origin_m"}}
    )
    assert "".join(ros_chunks(empty)) == json.dumps(ros_document(empty))
    ned = sp.in_frame(FrameTransform(Frame.NED))
    blocks = list(mavlink.tlog_blocks(mavlink.position_targets(ned)))
    assert b"".join(blocks) == b"".join(mavlink.tlog_chunks(mavlink.position_targets(ned)))
    assert len(blocks) == -(-len(sp) // mavlink.ROWS_PER_STEP)
