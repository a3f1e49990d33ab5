"""Setpoint export: how far flying the exported setpoints strays from the verified trajectory, and what an
export costs.

    python -m bench.export            # plans examples/lab.json and examples/rope_lab.json, then times a 60 s export

Round trip: each part of a plan (the answer's trajectory, its seed, the contingency branches) is exported at 50
and 250 Hz in NED, converted back to the lab frame, and its sampled controls are flown through the model (held
as the plan holds its own: linear for OCP answers, zero-order for seeds) from the first setpoint; the table
gives the largest distance from the verified flight on a 1 kHz grid and the re-flown motion's clearance (FCL and
analytic, every 10 ms). Export time: a 60 s trajectory (knots every 0.25 s, linearly held random controls
within the bounds) sampled at 1 kHz and written in each format, the median of 5 runs.
"""

from __future__ import annotations

import io
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path.cwd()))


def round_trip(path: str) -> list[tuple[str, str, float, float, float]]:
    import kinopt
    from kinopt.core.setpoints import sample
    from kinopt.core.trajectory import Trajectory
    from kinopt.core.verify import Verifier
    from kinopt.planning.export import MissingPartError

    problem, options = kinopt.load_request(path)
    result = kinopt.plan(problem, options)
    rows = []
    verifier = Verifier(problem, required_clearance_m=options.ocp.clearance_margin_m)
    for part in ("trajectory", "seed", "intact", "plus", "minus"):
        for rate in (50.0, 250.0):
            try:
                sp = kinopt.setpoints(result, rate, "ned", part=part, vehicle=problem.vehicle)
            except MissingPartError:
                break
            back = Trajectory(sp.times - sp.times[0], sp.lab_states(), sp.controls, sp.hold, sp.sign)
            ref = kinopt.setpoints(result, 1000.0, part=part, vehicle=problem.vehicle)
            again = sample(back, 1000.0, problem.vehicle, t0_s=float(sp.times[0]))
            dev = float(np.max(np.linalg.norm(again.position - ref.position, axis=1)))
            cert = verifier.verify(back, start=sp.lab_states()[0], require_goal=False)
            clear = cert.min_clearance_m if cert.collision_free else -1.0
            rows.append((Path(path).name, f"{part} ({sp.hold})", rate, dev, clear))
    return rows


def long_trajectory(duration_s: float = 60.0) -> Any:
    from kinopt.core.trajectory import ControlHold, Trajectory

    rng = np.random.default_rng(0)
    times = np.arange(0.0, duration_s + 1e-9, 0.25)
    controls = rng.uniform(-1.0, 1.0, (len(times), 3)) * [np.pi / 6, 0.2, 0.5]
    states = np.tile([0.0, 0.0, 1.5, 0.0, 0.0, 0.5], (len(times), 1))
    return Trajectory(times, states, controls, ControlHold.LINEAR)


def export_times(runs: int = 5) -> list[tuple[str, float, int]]:
    from kinopt.core.frames import Frame, FrameTransform
    from kinopt.core.setpoints import sample
    from kinopt.planning import mavlink
    from kinopt.planning.export import text_chunks

    traj = long_trajectory()

    def timed(fn: Any) -> tuple[float, Any]:
        times, out = [], None
        for _ in range(runs):
            t0 = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t0)
        return statistics.median(times), out

    t_sample, sp = timed(lambda: sample(traj, 1000.0).in_frame(FrameTransform(Frame.NED)))
    rows = [("sample (RK4 flight + 1 kHz samples)", t_sample, len(sp))]
    lab = sp.in_frame(FrameTransform(Frame.ENU))
    for fmt, s in (("json", sp), ("csv", sp), ("px4", sp), ("ros", lab)):
        t, text = timed(lambda fmt=fmt, s=s: "".join(text_chunks(s, fmt)))
        rows.append((f"write {fmt}", t, len(text)))

    def tlog() -> int:
        buf = io.BytesIO()
        mavlink.write_tlog(mavlink.position_targets(sp), buf)
        return len(buf.getvalue())

    t, size = timed(tlog)
    rows.append(("write mavlink (.tlog)", t, size))
    return rows


def out(line: str = "") -> None:
    sys.stdout.write(line + "\n")


def main() -> None:
    out("round trip: fly the exported setpoints' controls back through the model")
    out(f"{'plan':<15} {'part':<24} {'rate':>6} {'max deviation':>14} {'min clearance':>14}")
    for path in ("examples/lab.json", "examples/rope_lab.json"):
        for name, part, rate, dev, clear in round_trip(path):
            out(f"{name:<15} {part:<24} {rate:>4.0f} Hz {1000 * dev:>11.3f} mm {clear:>12.4f} m")
    out()
    out("export of a 60 s trajectory at 1 kHz (60 001 samples), median of 5")
    for what, t, size in export_times():
        out(f"{what:<38} {t:>7.3f} s   {size:>10} {'samples' if what.startswith('sample') else 'bytes'}")


if __name__ == "__main__":
    main()
