"""An animated top view (GIF) of a simulated flight: the drone, its trail, the true moving obstacles, and each
adopted plan from the time it was adopted. matplotlib's Agg backend and its Pillow writer: no display needed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from kinopt.core.verify import Verifier  # noqa: E402
from kinopt.planning.simulation import SimulationResult  # noqa: E402
from kinopt.service.plot import _draw_scene_top, moving_patch  # noqa: E402


def animate_simulation(
    result: SimulationResult, path: str | Path, frame_s: float = 0.2, fps: int = 10
) -> int:
    """Write the GIF; one frame every ``frame_s`` of simulated time. Returns the number of frames."""
    problem = result.truth_problem
    times, states = result.times, result.states
    verifier = Verifier(problem)
    plans = []
    for t0, traj, status in result.plans:
        fl = verifier.fly(traj, start=traj.states[0])
        plans.append((t0, fl.states[:, :2], status))
    fig, ax = plt.subplots(figsize=(8, 8 * problem.scene.room.size[1] / problem.scene.room.size[0] + 0.6))
    _draw_scene_top(ax, problem)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    room = problem.scene.room
    ax.set_xlim(room.lo[0] - 0.2, room.hi[0] + 0.2)
    ax.set_ylim(room.lo[1] - 0.2, room.hi[1] + 0.2)
    (trail,) = ax.plot([], [], "-", color="tab:blue", lw=1.5, label="flown")
    (planned,) = ax.plot([], [], "--", color="tab:orange", lw=1, label="current plan")
    drone = Circle(tuple(states[0, :2]), problem.vehicle.body.bounding_radius, fc="tab:blue", ec="k")
    ax.add_patch(drone)
    title = ax.set_title("")
    ax.legend(loc="upper left", fontsize=8)
    frame_times = np.arange(0.0, float(times[-1]) + 1e-9, frame_s)
    if frame_times[-1] < times[-1]:
        frame_times = np.append(frame_times, times[-1])
    dynamic: list[Any] = []
    replan_times = [r.time_s for r in result.replans]

    def draw(i: int) -> list[Any]:
        t = float(frame_times[i])
        for artist in dynamic:
            artist.remove()
        dynamic.clear()
        k = int(np.searchsorted(times, t, side="right")) - 1
        trail.set_data(states[: k + 1, 0], states[: k + 1, 1])
        drone.center = (float(states[k, 0]), float(states[k, 1]))
        current = [p for p in plans if p[0] <= t + 1e-9][-1]
        planned.set_data(current[1][:, 0], current[1][:, 1])
        for j, ob in enumerate(result.truth):
            patch = moving_patch(ob, t, fc=plt.get_cmap("tab10")((j + 3) % 10), ec="k", alpha=0.6)
            if patch is not None:
                dynamic.append(ax.add_patch(patch))
        n_replans = sum(1 for r in replan_times if r <= t + 1e-9)
        title.set_text(f"t = {t:5.1f} s   replans {n_replans}   plan: {current[2]}")
        return [trail, planned, drone, title, *dynamic]

    anim = FuncAnimation(fig, draw, frames=len(frame_times), blit=False)
    anim.save(str(path), writer=PillowWriter(fps=fps), dpi=70)
    plt.close(fig)
    return len(frame_times)
