"""The ``kinopt`` command: ``plan`` a request file, ``export`` its setpoints, ``simulate`` a flight with
replanning, ``serve`` the HTTP API, print the JSON ``schema``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from kinopt.core.errors import InvalidRequestError, KinoptError
from kinopt.service.cli_io import PICTURE_SUFFIXES, read_object, say, writable, write_text

log = logging.getLogger("kinopt")


def _summary(resp: dict) -> str:
    st = resp["stages"]
    lines = [
        f"status        {resp['status']}" + (f"  ({resp['reason']})" if resp["reason"] else ""),
    ]
    if resp["duration_s"] is not None:
        lines.append(f"duration      {resp['duration_s']:.3f} s")
    lines.append(f"lower bound   {resp['lower_bound_s']:.3f} s")
    if resp["gap"] is not None:
        lines.append(f"gap           {100 * resp['gap']:.2f} %")
    lines.append(
        f"stage times   lower bound {st['lower_bound']['time_s']:.3f} s, "
        + (
            f"seed skipped ({st['seed']['skipped']})"
            if st["seed"].get("skipped")
            else f"seed {st['seed']['time_s']:.3f} s ({st['seed']['planner']}, {st['seed']['nodes']} nodes)"
        )
        + (
            f", OCP build {st['ocp']['build_time_s']:.3f} s + solve {st['ocp']['solve_time_s']:.3f} s "
            f"({st['ocp']['status']}, {st['ocp']['iterations']} it)"
            if st["ocp"]
            else ""
        )
    )
    if resp["seed"] is not None and st["seed"]["duration_s"] is not None:
        lines.append(f"seed duration {st['seed']['duration_s']:.3f} s")
    if st["seed"].get("not_refined"):
        lines.append(f"seed kept     not refined: {st['seed']['not_refined']}")
    c = resp["certificate"]
    if c is not None:
        lines.append(
            f"verification  {'PASSED' if c['passed'] else 'FAILED'}: collision-free {c['collision_free']}, "
            f"min clearance {c['min_clearance_m']:.3f} m, max bound violation {c['max_bound_violation']:.2e}, "
            f"goal error {c['goal_error_m']:.2e} m, RK4 step {1000 * c['step_s']:.0f} ms ({c['samples']} samples)"
        )
    cont = resp.get("contingency")
    if cont:
        xc = cont["crossing_state"]
        lines.append(
            f"contingency   {cont['mode']} ({cont.get('method', 'coupled')}): {'verified' if cont['verified'] else 'NOT verified'}, crossing at "
            f"t = {cont['crossing_time_s']:.2f} s, ({xc[0]:.2f}, {xc[1]:.2f}, {xc[2]:.2f}) m, {xc[5]:.2f} m/s; "
            f"price of robustness {cont['price_of_robustness_s']:+.2f} s against the plain {cont['plain_duration_s']:.2f} s"
        )
        for b in cont["branches"]:
            lines.append(
                f"  branch {b['name']:<7} s = {b['sign']:+d}: arrival {b['arrival_s']:.2f} s "
                f"({b['duration_s']:.2f} s after the crossing), verification "
                f"{'PASSED' if b['certificate']['passed'] else 'FAILED: ' + b['certificate']['reason']}"
            )
    lines.append(f"total         {resp['total_time_s']:.3f} s")
    return "\n".join(lines)


def _input_error(exc: ValidationError | KinoptError, what: str) -> int:
    """Report a bad input on stderr, naming the field; the exit code 2."""
    if isinstance(exc, ValidationError):
        err = exc.errors()[0]
        sys.stderr.write(f"kinopt: invalid {what}: {'.'.join(map(str, err['loc']))}: {err['msg']}\n")
    else:
        sys.stderr.write(f"kinopt: {exc}\n")
    return 2


def _cmd_plan(args: argparse.Namespace) -> int:
    from kinopt.planning.format import PlanRequestModel, response_model, to_problem
    from kinopt.planning.pipeline import plan

    raw = read_object(args.request)
    if raw is None:
        return 2
    # The outputs before the work: a typo in a path must not cost the plan.
    if not (writable(args.out, "--out") and writable(args.plot, "--plot", PICTURE_SUFFIXES)):
        return 2
    base = Path(args.request).resolve().parent
    scene = raw.get("scene")
    for ob in (scene.get("obstacles") or []) if isinstance(scene, dict) else []:
        # Asset files are relative to the request; the answer file keeps them absolute (`kinopt plot`).
        if isinstance(ob, dict) and isinstance(ob.get("file"), str):
            ob["file"] = str(base / ob["file"])
    if args.seed is not None or args.budget is not None:
        options_raw = raw.get("options", {})
        if not isinstance(options_raw, dict):
            say(f"{args.request}: options must be an object")
            return 2
        if args.seed is not None:
            options_raw["seed"] = args.seed
        if args.budget is not None:
            options_raw["budget_s"] = args.budget
        raw["options"] = options_raw
    try:
        req = PlanRequestModel.model_validate(raw)
        problem, options = to_problem(req, str(base))
        result = plan(problem, options)
    except (ValidationError, KinoptError) as exc:
        return _input_error(exc, "request")
    resp = response_model(result).model_dump(mode="json")
    sys.stdout.write(_summary(resp) + "\n")
    if args.out:
        # The answer, plus the request it answers (so that `kinopt plot` can draw the scene from the file alone).
        answer = json.dumps({**resp, "request": req.model_dump(mode="json")}, indent=1)
        if not write_text(args.out, answer, "--out"):
            return 2
        sys.stdout.write(f"wrote {args.out}\n")
    if args.plot:
        from kinopt.service.plot import plot_plan

        title = f"{Path(args.request).name}: {resp['status']}"
        if result.duration_s is not None:
            title += f", {result.duration_s:.2f} s (bound {result.lower_bound.time_s:.2f} s)"
        branches = [(b.name, b.trajectory) for b in result.contingency.branches] if result.contingency else []
        try:
            plot_plan(problem, result.trajectory, result.seed, args.plot, title, branches)
        except OSError as exc:
            say(f"--plot {args.plot}: cannot write: {exc}")
            return 2
        sys.stdout.write(f"wrote {args.plot}\n")
    return 0 if result.status.has_trajectory else 1


def _cmd_plot(args: argparse.Namespace) -> int:
    """Draw a saved answer: ``kinopt plan --out`` files (answer + request), or a job document
    (``GET /v1/jobs/{id}``: request + result); ``--request`` supplies the request for a bare answer."""
    from kinopt.planning.format import PlanRequestModel, PlanResponseModel

    doc = read_object(args.plan, "plan file")
    if doc is None:
        return 2
    raw_request = read_object(args.request) if args.request else doc.get("request")
    if args.request and raw_request is None:
        return 2
    if not (
        writable(args.html, "--html", (".html", ".htm")) and writable(args.png, "--png", PICTURE_SUFFIXES)
    ):
        return 2
    if raw_request is None:
        sys.stderr.write(f"kinopt: {args.plan} holds no request; pass --request REQUEST.json\n")
        return 2
    # a job document carries the answer as "result" (null until it has one); a plan file is the answer
    answer = doc.get("result") if "state" in doc else {k: v for k, v in doc.items() if k != "request"}
    try:
        request = PlanRequestModel.model_validate(raw_request)
        response = PlanResponseModel.model_validate(answer) if answer is not None else None
    except ValidationError as exc:
        err = exc.errors()[0]
        sys.stderr.write(f"kinopt: invalid file: {'.'.join(map(str, err['loc']))}: {err['msg']}\n")
        return 2
    if not args.html and not args.png:
        sys.stderr.write("kinopt: nothing to write: give --html and/or --png\n")
        return 2
    if args.html:
        from kinopt.service.viewer import render_html

        if not write_text(args.html, render_html(request, response), "--html"):
            return 2
        sys.stdout.write(f"wrote {args.html}\n")
    if args.png:
        import numpy as np

        from kinopt.core.trajectory import ControlHold, Trajectory
        from kinopt.planning.format import TrajectoryModel, to_problem
        from kinopt.service.plot import plot_plan

        def traj(model: TrajectoryModel | None) -> Trajectory | None:
            if model is None:
                return None
            return Trajectory(
                np.asarray(model.times),
                np.asarray(model.states),
                np.asarray(model.controls),
                ControlHold(model.control_hold),
            )

        problem, _ = to_problem(request)
        try:
            plot_plan(
                problem,
                traj(response.trajectory if response else None),
                traj(response.seed if response else None),
                args.png,
                f"{Path(args.plan).name}: {response.status if response else 'no plan'}",
            )
        except OSError as exc:
            say(f"--png {args.png}: cannot write: {exc}")
            return 2
        sys.stdout.write(f"wrote {args.png}\n")
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    """Fly a plan through obstacle deviations, replanning on each (``planning.simulation``)."""
    import dataclasses

    from kinopt.planning.format import PlanRequestModel, to_problem
    from kinopt.planning.simulation import SimulationOptions, simulate
    from kinopt.planning.simulation_format import EventsModel, to_deviations

    raw = read_object(args.scene)
    events_raw = read_object(args.events, "events file") if args.events else {}
    if raw is None or events_raw is None:
        return 2
    if not (writable(args.out, "--out") and writable(args.gif, "--gif", (".gif",))):
        return 2
    if args.seed is not None:
        options_raw = raw.get("options", {})
        if not isinstance(options_raw, dict):
            say(f"{args.scene}: options must be an object")
            return 2
        raw["options"] = {**options_raw, "seed": args.seed}
    try:
        req = PlanRequestModel.model_validate(raw)
        ev = EventsModel.model_validate(events_raw)
        problem, options = to_problem(req)
        deviations = to_deviations(ev, problem.scene)
    except (ValidationError, KinoptError) as exc:
        return _input_error(exc, "input")
    sim = SimulationOptions(ev.start_delay_s, ev.deadline_s, ev.retry_s)
    try:
        res = simulate(problem, deviations, options, sim)
    except InvalidRequestError as exc:  # refused as posed (over the resource limits too): bad input, exit 2
        return _input_error(exc, "input")
    except (RuntimeError, KinoptError) as exc:
        sys.stderr.write(f"kinopt: {exc}\n")
        return 1
    lat = np.asarray(res.latencies_s) if res.replans else np.zeros(0)
    lines = [
        f"first plan    {res.first.status}, {res.first.duration_s or float('nan'):.2f} s",
        f"replans       {len(res.replans)} ({sum(r.adopted for r in res.replans)} adopted, "
        f"{sum(not r.on_time for r in res.replans)} late, "
        f"{sum(r.status == 'escape' for r in res.replans)} escapes)",
    ]
    if lat.size:
        lines.append(
            f"latency       p50 {np.percentile(lat, 50):.3f} s, p95 {np.percentile(lat, 95):.3f} s, "
            f"max {lat.max():.3f} s (start delay {sim.start_delay_s:.2f} s)"
        )
    for r in res.replans:
        lines.append(
            f"  t = {r.time_s:6.2f} s  {r.cause:<9} {r.status:<10} latency {r.latency_s:.3f} s"
            f"{'' if r.on_time else '  LATE'}{'  adopted' if r.adopted else ''}"
        )
    lines += [
        f"collisions    {res.collisions} (min clearance {res.min_clearance_m:.3f} m against the truth)",
        f"bounds        max violation {res.max_bound_violation:.2e}",
        "arrival       " + (f"{res.arrival_s:.2f} s" if res.arrival_s is not None else "goal NOT reached"),
    ]
    sys.stdout.write("\n".join(lines) + "\n")
    if args.out:
        report = {
            "first_plan": {"status": str(res.first.status), "duration_s": res.first.duration_s},
            "replans": [dataclasses.asdict(r) for r in res.replans],
            "collisions": res.collisions,
            "min_clearance_m": res.min_clearance_m,
            "max_bound_violation": res.max_bound_violation,
            "arrival_s": res.arrival_s,
            "times": res.times.tolist(),
            "states": res.states.tolist(),
        }
        if not write_text(args.out, json.dumps(report, indent=1), "--out"):
            return 2
        sys.stdout.write(f"wrote {args.out}\n")
    if args.gif:
        from kinopt.service.animate import animate_simulation

        try:
            frames = animate_simulation(res, args.gif)
        except OSError as exc:
            say(f"--gif {args.gif}: cannot write: {exc}")
            return 2
        sys.stdout.write(f"wrote {args.gif} ({frames} frames)\n")
    return 0 if res.collisions == 0 and res.arrival_s is not None else 1


def _origin(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("give x,y,z in metres, e.g. 1.5,0,0")
    try:
        x, y, z = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError("give x,y,z in metres, e.g. 1.5,0,0") from None
    return x, y, z


def _port(text: str) -> int:
    """A TCP port, 1 - 65535 (uvicorn would take 99999 modulo 65536 and say it listens on 99999)."""
    if not text.isdigit() or not 0 < int(text) < 65536:
        raise argparse.ArgumentTypeError(f"must be a TCP port, 1 - 65535, got {text!r}")
    return int(text)


def _rotation_deg(text: str) -> float:
    """An angle in [-360, 360] degrees, as ``GET /v1/jobs/{id}/setpoints`` takes it."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of degrees, got {text!r}") from None
    if not -360.0 <= value <= 360.0:  # NaN fails both comparisons
        raise argparse.ArgumentTypeError(f"must be in [-360, 360] degrees, got {text!r}")
    return value


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError("give HOST:PORT, e.g. 127.0.0.1:14540")
    return host, int(port)


def _cmd_export(args: argparse.Namespace) -> int:
    """Setpoints of a saved plan in a flight stack's format (``planning.export``)."""
    import math

    from kinopt.planning.export import FORMAT_FRAMES, ExportFormat, check_frame, setpoints, text_chunks

    fmt = ExportFormat(args.format)
    frame = args.frame or FORMAT_FRAMES.get(fmt, ("lab",))[-1]
    if not writable(args.out, "--out"):
        return 2
    try:
        check_frame(fmt, frame)
        sp = setpoints(
            args.plan,
            args.rate,
            frame,
            part=args.part,
            origin_m=args.origin,
            rotation_rad=math.radians(args.rotation_deg),
        )
    except KinoptError as exc:
        return _input_error(exc, "input")
    what = f"{len(sp)} setpoints ({args.part}, {sp.frame}, {sp.rate_hz:g} Hz, t = {sp.times[0]:.3f}..{sp.times[-1]:.3f} s)"
    if fmt is ExportFormat.MAVLINK:
        from kinopt.planning import mavlink

        if not args.out and not args.send:
            sys.stderr.write("kinopt: mavlink is binary: give --out FILE.tlog and/or --send HOST:PORT\n")
            return 2
        msgs = mavlink.messages(sp, waypoints=args.waypoints)
        if args.out:
            try:
                mavlink.write_tlog(msgs, args.out)
            except OSError as exc:
                say(f"--out {args.out}: cannot write: {exc}")
                return 2
            sys.stderr.write(f"wrote {len(msgs)} MAVLink messages of {what} to {args.out}\n")
        if args.send:
            host, port = args.send
            n = mavlink.send_udp(msgs, host, port, realtime=not args.burst)
            sys.stderr.write(f"sent {n} MAVLink messages to {host}:{port}\n")
        return 0
    if args.send or args.waypoints:
        sys.stderr.write("kinopt: --send and --waypoints are for --format mavlink\n")
        return 2
    chunks = text_chunks(sp, fmt)
    if args.out:
        try:
            with open(args.out, "w", encoding="utf-8") as fh:
                fh.writelines(chunks)
        except OSError as exc:
            say(f"--out {args.out}: cannot write: {exc}")
            return 2
        sys.stderr.write(f"wrote {what} to {args.out}\n")
    else:
        try:
            sys.stdout.writelines(chunks)
            sys.stdout.flush()
        except BrokenPipeError:  # `kinopt export ... | head`: the reader has what it wanted
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from kinopt.service.app import create_app
    from kinopt.service.logs import configure_logging
    from kinopt.service.settings import Settings

    # The flags override the KINOPT_* environment through Settings' own arguments (nothing is written back).
    overrides = {"workers": args.workers} if args.workers is not None else {}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        return _input_error(exc, "settings")
    configure_logging(settings.log_level, settings.log_format)
    apps: list[Any] = []

    def factory() -> Any:
        app = create_app(settings)
        apps.append(app)
        return app

    class DrainingServer(uvicorn.Server):
        """uvicorn's server, telling the app when it begins to stop: its long polls and event streams then
        answer and end at once, instead of holding the stop up to the graceful timeout and being cut off."""

        async def shutdown(self, sockets: Any = None) -> None:
            for app in apps:
                manager = getattr(app.state, "manager", None)
                if manager is not None:
                    manager.begin_drain()
            await super().shutdown(sockets)

    # A factory, so the app is built here with these settings (in the process uvicorn serves it from);
    # log_config=None keeps kinopt's structured logging; the graceful timeout bounds how long open requests
    # can hold up a shutdown (running jobs are then re-queued by the app's lifespan).
    config = uvicorn.Config(
        factory,
        factory=True,
        host=args.host,
        port=args.port,
        log_config=None,
        log_level=settings.log_level.lower(),
        timeout_graceful_shutdown=5,
    )
    server = DrainingServer(config)
    server.run()
    return 0 if server.started else 1


def _cmd_schema(args: argparse.Namespace) -> int:
    from kinopt.planning.format import PlanRequestModel, SceneModel

    model = SceneModel if args.which == "scene" else PlanRequestModel
    sys.stdout.write(json.dumps(model.model_json_schema(), indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="kinopt", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plan", help="plan a request file (the body of POST /v1/plan)")
    p.add_argument("request", help="JSON plan request, e.g. examples/lab.json")
    p.add_argument("--seed", type=int, default=None, help="random seed (overrides options.seed)")
    p.add_argument(
        "--budget", type=float, default=None, help="time budget in seconds (overrides options.budget_s)"
    )
    p.add_argument("--out", default=None, help="write the answer as JSON here")
    p.add_argument("--plot", default=None, help="write a PNG picture here")
    p.set_defaults(func=_cmd_plan)
    v = sub.add_parser("plot", help="draw a saved plan: interactive 3-D HTML and/or PNG")
    v.add_argument("plan", help="a `kinopt plan --out` file, or a job document from GET /v1/jobs/{id}")
    v.add_argument("--request", default=None, help="the request, if the plan file does not carry it")
    v.add_argument("--html", default=None, help="write a self-contained interactive 3-D page here")
    v.add_argument("--png", default=None, help="write a PNG picture here")
    v.set_defaults(func=_cmd_plot)
    m = sub.add_parser("simulate", help="fly a plan through obstacle deviations, replanning on each")
    m.add_argument("scene", help="JSON plan request with moving obstacles, e.g. examples/traffic.json")
    m.add_argument("--events", default=None, help="JSON deviations and replanning settings")
    m.add_argument("--seed", type=int, default=None, help="random seed (overrides options.seed)")
    m.add_argument("--out", default=None, help="write a JSON report (replans, flight) here")
    m.add_argument("--gif", default=None, help="write an animated top view (GIF) here")
    m.set_defaults(func=_cmd_simulate)
    e = sub.add_parser("export", help="setpoints of a saved plan for a flight stack (PX4, MAVLink, ROS, CSV)")
    e.add_argument("plan", help="a `kinopt plan --out` file, a job document, an answer or a replan answer")
    e.add_argument("--format", default="px4", choices=["px4", "csv", "mavlink", "ros", "json"])
    e.add_argument("--rate", type=float, default=50.0, help="samples per second, at most 1000 (default 50)")
    e.add_argument(
        "--frame",
        default=None,
        choices=["lab", "enu", "ned"],
        help="default: the format's own (px4, mavlink: ned; ros: enu; csv, json: lab)",
    )
    e.add_argument(
        "--part",
        default="trajectory",
        choices=["trajectory", "seed", "intact", "plus", "minus", "prefix"],
        help="which trajectory: the answer's, its seed, a contingency branch, a replan's committed prefix",
    )
    e.add_argument(
        "--origin",
        type=_origin,
        default=(0.0, 0.0, 0.0),
        metavar="X,Y,Z",
        help="the autopilot's local origin in lab coordinates [m] (default 0,0,0)",
    )
    e.add_argument(
        "--rotation-deg",
        type=_rotation_deg,
        default=0.0,
        help="angle from the local frame's east axis to the lab's x axis, counter-clockwise [deg]",
    )
    e.add_argument("--out", default=None, help="write here (default: standard output; mavlink: a .tlog)")
    e.add_argument(
        "--send", type=_host_port, default=None, metavar="HOST:PORT", help="mavlink: send over UDP"
    )
    e.add_argument("--burst", action="store_true", help="mavlink --send: all at once, not at the rate")
    e.add_argument(
        "--waypoints",
        action="store_true",
        help="mavlink: TRAJECTORY_REPRESENTATION_WAYPOINTS (5 per message) instead of position targets",
    )
    e.set_defaults(func=_cmd_export)
    s = sub.add_parser("serve", help="run the HTTP service")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=_port, default=8000)
    s.add_argument("--workers", type=int, default=None, help="planning worker processes")
    s.set_defaults(func=_cmd_serve)
    from kinopt.service.batch_cli import add_parser as add_batch_parser

    add_batch_parser(sub)
    c = sub.add_parser("schema", help="print the JSON Schema of a scene or a plan request")
    c.add_argument("which", choices=["scene", "request"])
    c.set_defaults(func=_cmd_schema)
    for command in sub.choices.values():  # -v after the command too (``kinopt plan lab.json -v``)
        command.add_argument(
            "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log progress to stderr"
        )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
