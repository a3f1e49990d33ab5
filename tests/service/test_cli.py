"""The ``kinopt`` command in-process: plan a request file (JSON answer, PNG), errors, JSON Schema output."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kinopt.planning.format import PlanRequestModel, SceneModel
from kinopt.service.cli import main
from tests.conftest import LAB_JSON, lab_request, walker_request

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _write(path: Path, body: dict) -> Path:
    path.write_text(json.dumps(body))
    return path


@pytest.mark.slow
def test_plan_lab_writes_answer_and_picture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, png = tmp_path / "plan.json", tmp_path / "plan.png"
    code = main(["plan", str(LAB_JSON), "--out", str(out), "--plot", str(png), "--budget", "10"])
    captured = capsys.readouterr()
    assert code == 0, captured.err

    answer = json.loads(out.read_text())
    assert answer["status"] == "optimal", answer["reason"]
    assert answer["certificate"]["passed"] is True
    assert answer["duration_s"] >= answer["lower_bound_s"] > 0.0
    assert len(answer["trajectory"]["times"]) == len(answer["trajectory"]["states"])

    data = png.read_bytes()
    assert data.startswith(PNG_MAGIC)
    assert len(data) > 10_000

    assert "status        optimal" in captured.out
    assert "verification  PASSED" in captured.out
    assert f"wrote {out}" in captured.out
    assert f"wrote {png}" in captured.out


def test_plan_start_in_collision(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body = lab_request()
    body["start"]["position"] = [2.5, 2.0, 1.0]  # inside pillar-a
    out = tmp_path / "plan.json"
    code = main(["plan", str(_write(tmp_path / "bad.json", body)), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    assert "start_in_collision" in captured.err
    assert "start.position" in captured.err
    assert not out.exists()


def test_plan_invalid_request_names_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body = lab_request()
    body["vehicle"] = {"bounds": {"speed_max": -1}}
    code = main(["plan", str(_write(tmp_path / "bad.json", body))])
    captured = capsys.readouterr()
    assert code == 2
    assert "invalid request: vehicle.bounds.speed_max" in captured.err


def test_plan_unreadable_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "broken.json").write_text("{not json")
    assert main(["plan", str(tmp_path / "broken.json")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["plan", str(tmp_path / "missing.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_schema_scene(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["schema", "scene"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert {"room", "obstacles"} <= set(schema["properties"])
    assert schema["required"] == ["room"]
    assert schema == SceneModel.model_json_schema()


def test_schema_request(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["schema", "request"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert set(schema["properties"]) == {"scene", "start", "goal", "vehicle", "objective", "options"}
    assert schema == PlanRequestModel.model_json_schema()


def test_unknown_schema_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["schema", "vehicle"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.slow
def test_simulate_replans_reports_and_animates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = walker_request()
    scene["options"]["budget_s"] = 20.0
    events = {
        "deadline_s": 5.0,
        "events": [{"time_s": 2.0, "obstacle": "walker", "velocity": [0.6, -0.6, 0]}],
    }
    out, gif = tmp_path / "sim.json", tmp_path / "sim.gif"
    args = [
        "simulate",
        str(_write(tmp_path / "s.json", scene)),
        "--events",
        str(_write(tmp_path / "e.json", events)),
    ]
    code = main([*args, "--out", str(out), "--gif", str(gif)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "collisions    0" in text and "arrival" in text and "NOT reached" not in text
    report = json.loads(out.read_text())
    assert report["collisions"] == 0 and report["arrival_s"] > 8.0
    assert report["replans"][0]["cause"] == "deviation" and report["replans"][0]["adopted"]
    assert gif.read_bytes()[:6] == b"GIF89a" and gif.stat().st_size > 10_000
    # An event naming an unknown obstacle is refused with its field.
    bad = {"events": [{"time_s": 1.0, "obstacle": "nobody", "velocity": [0, 0, 0]}]}
    assert main(["simulate", args[1], "--events", str(_write(tmp_path / "b.json", bad))]) == 2
    assert "events.0.obstacle" in capsys.readouterr().err


# --- export ---------------------------------------------------------------------------------------------------
ROPE_PLAN = Path(__file__).resolve().parent / "data" / "rope_plan.json"


def test_export_prints_px4_setpoints_of_the_library(capsys: pytest.CaptureFixture[str]) -> None:
    from kinopt.planning.export import setpoints

    assert main(["export", str(ROPE_PLAN), "--format", "px4", "--frame", "ned"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    lib = setpoints(json.loads(ROPE_PLAN.read_text()), 50.0, "ned")
    assert len(lines) == len(lib) == 541
    assert [m["position"] for m in lines] == lib.position.tolist()
    assert [m["yaw"] for m in lines] == lib.yaw.tolist()


def test_export_formats_origin_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from kinopt.planning import mavlink

    out = tmp_path / "branch.csv"
    argv = ["export", str(ROPE_PLAN), "--format", "csv", "--part", "minus", "--rate", "10", "--out", str(out)]
    assert main([*argv, "--frame", "ned", "--origin", "1,2,0", "--rotation-deg", "90"]) == 0
    assert "wrote 83 setpoints (minus, ned, 10 Hz" in capsys.readouterr().err
    rows = out.read_text().splitlines()
    assert rows[0].startswith("time_s,x_m,y_m,z_m,") and len(rows) == 84
    assert main([*argv, "--frame", "lab"]) == 0
    lab = out.read_text().splitlines()
    # lab x points north and the origin is at lab (1, 2, 0): north = x - 1, east = -(y - 2), down = -z
    (t, n, e, d), (_, x, y, z) = ([float(v) for v in r.split(",")[:4]] for r in (rows[1], lab[1]))
    assert (n, e, d) == pytest.approx((x - 1.0, -(y - 2.0), -z), abs=1e-8)
    assert t == pytest.approx(json.loads(ROPE_PLAN.read_text())["contingency"]["crossing_time_s"])
    capsys.readouterr()

    tlog = tmp_path / "plan.tlog"
    assert main(["export", str(ROPE_PLAN), "--format", "mavlink", "--out", str(tlog)]) == 0
    assert len(mavlink.read_tlog(tlog)) == 541
    assert main(["export", str(ROPE_PLAN), "--format", "mavlink"]) == 2  # binary: a file or a socket
    assert "--out" in capsys.readouterr().err
    assert main(["export", str(ROPE_PLAN), "--format", "px4", "--frame", "lab"]) == 2
    assert "unsupported_frame" in capsys.readouterr().err
    assert main(["export", str(ROPE_PLAN), "--rate", "0"]) == 2
    assert "(rate_hz)" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_plan_summary_says_why_a_seed_was_not_refined(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bench.scenes import trap  # out of a U: this seed leaves by its opening, as the guide's answer does

    request = trap()
    request["options"] = {"seed": 1, "guide_classes": 1}  # the guide's class alone: the seed search runs
    code = main(["plan", str(_write(tmp_path / "t.json", request)), "--out", str(tmp_path / "t_plan.json")])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    answer = json.loads((tmp_path / "t_plan.json").read_text())
    assert "homotopic" in answer["stages"]["seed"]["not_refined"]
    assert f"seed kept     not refined: {answer['stages']['seed']['not_refined']}" in captured.out


@pytest.mark.parametrize(
    "content, expected",
    [(b"\xff\xfe\x00bad", "cannot read"), (b"[1, 2]", "must be a JSON object"), (b'"hello"', "not a str")],
)
@pytest.mark.parametrize(
    "command", [["plan", "--seed", "1"], ["plan", "--budget", "1"], ["simulate"], ["plot"]]
)
def test_a_file_that_is_no_json_object_is_a_message_not_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes, expected: str, command: list[str]
) -> None:
    bad = tmp_path / "bad.json"
    bad.write_bytes(content)
    argv = [command[0], str(bad), *command[1:]] + (
        ["--html", str(tmp_path / "x.html")] if command == ["plot"] else []
    )
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("kinopt: ") and expected in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["plan", str(LAB_JSON), "--out", "{tmp}/missing/plan.json"], "does not exist"),
        (["plan", str(LAB_JSON), "--plot", "{tmp}/plan.txt"], "give one of .png"),
        (["plan", str(LAB_JSON), "--out", "{tmp}"], "is a folder"),
        (["plan", str(LAB_JSON), "--plot", "/proc/kinopt-test.png"], "not writable"),
        (["batch", str(LAB_JSON), "--out", "{tmp}/results.txt"], "give one of .jsonl, .csv"),
        (["batch", str(LAB_JSON), "--out", "/proc/kinopt-test.csv"], "not writable"),
    ],
)
def test_an_output_that_cannot_be_written_is_refused_before_the_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    # Before the plan: its summary is never printed, so no work is lost to a typo in a path.
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    captured = capsys.readouterr()
    assert expected in captured.err and "Traceback" not in captured.err
    assert "status" not in captured.out
    assert list(tmp_path.iterdir()) == []  # the probe leaves nothing behind


def test_verbose_may_follow_the_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["schema", "scene", "-v"]) == 0
    assert main(["-v", "schema", "scene"]) == 0


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["serve", "--port", "99999"], "must be a TCP port, 1 - 65535, got '99999'"),
        (["serve", "--port", "0"], "must be a TCP port"),
        (["export", "plan.json", "--rotation-deg", "1e308"], "must be in [-360, 360] degrees"),
        (["export", "plan.json", "--rotation-deg", "nan"], "must be in [-360, 360] degrees"),
    ],
)
def test_a_port_or_an_angle_out_of_range_is_refused(
    capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    # uvicorn took 99999 modulo 65536 (34463) while the log said 99999; HTTP caps the rotation at 360 degrees.
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert expected in capsys.readouterr().err
