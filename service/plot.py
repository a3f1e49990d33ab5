"""Pictures of a plan: 3-D view, top view, and speed / pitch / controls against time with their bounds.

Kept apart from the algorithms (which never plot). Uses matplotlib's Agg backend: no display needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from kinopt.core.geometry.mesh import MeshObstacle  # noqa: E402
from kinopt.core.geometry.moving import MovingObstacle  # noqa: E402
from kinopt.core.geometry.pointcloud import PointCloudObstacle  # noqa: E402
from kinopt.core.geometry.scene import Box, Cylinder, Sphere  # noqa: E402
from kinopt.core.problem import PlanningProblem  # noqa: E402
from kinopt.core.trajectory import Trajectory  # noqa: E402
from kinopt.core.verify import Verifier  # noqa: E402

MAX_PLOT_TRIANGLES = 4000  # meshes are drawn decimated (largest triangles kept)
MAX_PLOT_POINTS = 20000  # clouds thinned


def _box_corners(box: Box) -> np.ndarray:
    h = box.half_extents
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return np.asarray(box.center) + (signs * h) @ box.rotation.T


def _draw_scene_top(ax: plt.Axes, problem: PlanningProblem) -> None:
    room = problem.scene.room
    ax.add_patch(plt.Rectangle(room.lo[:2], *room.size[:2], fill=False, lw=1.5, ec="k"))
    for ob in problem.scene.obstacles:
        if isinstance(ob, Cylinder):
            ax.add_patch(Circle(ob.center_xy, ob.radius, fc="0.6", ec="k"))
        elif isinstance(ob, Sphere):
            ax.add_patch(Circle(ob.center[:2], ob.radius, fc="0.75", ec="k"))
        elif isinstance(ob, Box):
            c = _box_corners(ob)[:, :2]
            centre = c.mean(axis=0)
            order = np.argsort(np.arctan2(c[:, 1] - centre[1], c[:, 0] - centre[0]))
            from scipy.spatial import ConvexHull

            hull = ConvexHull(c[order])
            ax.add_patch(Polygon(c[order][hull.vertices], fc="0.5", ec="k", alpha=0.8))
        elif isinstance(ob, MeshObstacle):
            v, f = ob.display(MAX_PLOT_TRIANGLES)
            ax.add_collection(PolyCollection(v[f][:, :, :2], fc="0.55", ec="none", alpha=0.35))
        elif isinstance(ob, PointCloudObstacle):
            pts = ob.display(MAX_PLOT_POINTS)
            ax.scatter(pts[:, 0], pts[:, 1], s=0.5, c="0.4", alpha=0.4, linewidths=0)
    g = problem.goal
    ax.add_patch(Circle(g.center[:2], g.radius, fc="none", ec="g", lw=1.5, ls="--"))


def moving_patch(ob: MovingObstacle, t: float, **style: Any) -> Any:
    """The top-view patch of a moving obstacle at time t (grown), or None once it has left."""
    snap = ob.snapshot(t)
    if snap is None:
        return None
    if isinstance(snap, Sphere):
        return Circle(snap.center[:2], snap.radius, **style)
    c = _box_corners(snap)[:, :2]
    from scipy.spatial import ConvexHull

    hull = ConvexHull(c)
    return Polygon(c[hull.vertices], **style)


def _draw_moving_top(ax: plt.Axes, problem: PlanningProblem, times: np.ndarray, states: np.ndarray) -> None:
    """Each moving obstacle's path (dotted) and the obstacle where it comes closest to the flight, labelled
    with that time."""
    for k, ob in enumerate(problem.scene.moving):
        colour = plt.get_cmap("tab10")((k + 3) % 10)
        p = ob.positions_array
        t_end = max(ob.end_time, float(times[-1]) if len(times) else ob.end_time)
        if len(p) > 1 or t_end > ob.end_time:
            ax.plot(p[:, 0], p[:, 1], ":", color=colour, lw=1)
        if len(times) == 0:
            continue
        d = ob.signed_distance(states[:, :3], times)
        i = int(np.argmin(d))
        patch = moving_patch(ob, float(times[i]), fc=colour, ec="k", alpha=0.45)
        if patch is not None:
            ax.add_patch(patch)
            cx, cy = (float(v) for v in ob.center_at(times[i])[:2])
            ax.annotate(f"{ob.name or k} @ {times[i]:.1f} s", (cx, cy), fontsize=7)
            ax.plot(states[i, 0], states[i, 1], "x", color=colour)


def _draw_scene_3d(ax: Any, problem: PlanningProblem) -> None:  # a 3-D Axes
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 18), np.linspace(0, np.pi, 10))
    for ob in problem.scene.obstacles:
        if isinstance(ob, Sphere):
            c, r = np.asarray(ob.center), ob.radius
            ax.plot_surface(
                c[0] + r * np.cos(u) * np.sin(v),
                c[1] + r * np.sin(u) * np.sin(v),
                c[2] + r * np.cos(v),
                color="0.7",
                alpha=0.5,
                linewidth=0,
            )
        elif isinstance(ob, Cylinder):
            th, z = np.meshgrid(np.linspace(0, 2 * np.pi, 18), np.array([ob.z_min, ob.z_max]))
            ax.plot_surface(
                ob.center_xy[0] + ob.radius * np.cos(th),
                ob.center_xy[1] + ob.radius * np.sin(th),
                z,
                color="0.6",
                alpha=0.5,
                linewidth=0,
            )
        elif isinstance(ob, Box):
            c = _box_corners(ob)
            for i in range(8):
                for j in range(i + 1, 8):
                    if bin(i ^ j).count("1") == 1:
                        ax.plot(*zip(c[i], c[j], strict=True), color="0.3", lw=0.8)
        elif isinstance(ob, MeshObstacle):
            v, f = ob.display(MAX_PLOT_TRIANGLES)
            ax.add_collection3d(Poly3DCollection(v[f], facecolor="0.6", edgecolor="0.35", lw=0.2, alpha=0.25))
        elif isinstance(ob, PointCloudObstacle):
            pts = ob.display(MAX_PLOT_POINTS // 4)
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.5, c="0.4", alpha=0.3, linewidths=0)
    room = problem.scene.room
    ax.set_xlim(room.lo[0], room.hi[0])
    ax.set_ylim(room.lo[1], room.hi[1])
    ax.set_zlim(room.lo[2], room.hi[2])
    ax.set_box_aspect(tuple(room.size))


def _plane_ends(plane: Any, lo: np.ndarray, hi: np.ndarray) -> tuple[Any, Any] | None:
    """Where the rope plane's line meets the room's x-y rectangle."""
    a = np.asarray(plane.a, dtype=float)
    d = np.asarray(plane.b, dtype=float) - a
    ts = []
    for k in range(2):
        if abs(d[k]) > 1e-12:
            for bound in (lo[k], hi[k]):
                t = (bound - a[k]) / d[k]
                p = a + t * d
                if np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9):
                    ts.append(t)
    if len(ts) < 2:
        return None
    return tuple(a + min(ts) * d), tuple(a + max(ts) * d)


def plot_plan(
    problem: PlanningProblem,
    trajectory: Trajectory | None,
    seed: Trajectory | None,
    path: str | Path,
    title: str = "",
    branches: Sequence[tuple[str, Trajectory]] = (),
) -> None:
    """Write a PNG: 3-D and top views of the scene with the seed (dashed) and the trajectory (solid), and
    speed, pitch and the three controls against time with their bounds. With a rope plane: the plane, and the
    contingency ``branches`` (name, trajectory from the crossing state) in their own colours."""
    verifier = Verifier(problem)
    fig = plt.figure(figsize=(15, 9))
    grid = fig.add_gridspec(3, 4)
    ax3: Any = fig.add_subplot(grid[0:2, 0:2], projection="3d")
    axt = fig.add_subplot(grid[0:2, 2:4])
    panels = [fig.add_subplot(grid[2, i]) for i in range(4)]
    _draw_scene_3d(ax3, problem)
    _draw_scene_top(axt, problem)
    b = problem.vehicle.bounds
    plane = problem.scene.rope_plane
    if plane is not None:
        room = problem.scene.room
        ends = _plane_ends(plane, room.lo_array[:2], room.hi_array[:2])
        if ends is not None:
            (x0, y0), (x1, y1) = ends
            axt.plot([x0, x1], [y0, y1], color="tab:brown", lw=2, ls="-.", label="rope plane")
            zs = [room.lo[2], room.hi[2]]
            ax3.plot_surface(
                np.array([[x0, x1], [x0, x1]]),
                np.array([[y0, y1], [y0, y1]]),
                np.array([[zs[0], zs[0]], [zs[1], zs[1]]]),
                color="tab:brown",
                alpha=0.15,
            )
    colours = {"plus": "tab:red", "minus": "tab:purple", "intact": "tab:cyan"}
    for name, branch in branches:
        if name == "intact":
            continue  # the intact branch is the rest of the nominal trajectory
        bx = verifier.fly(branch, start=branch.states[0]).states
        c = colours.get(name, "tab:gray")
        label = f"branch {name} ({branch.duration:.2f} s after the strike)"
        axt.plot(bx[:, 0], bx[:, 1], "-", color=c, lw=1.2, label=label)
        ax3.plot(bx[:, 0], bx[:, 1], bx[:, 2], "-", color=c, lw=1.2)
    for traj, style, label in ((seed, "--", "seed"), (trajectory, "-", "trajectory")):
        if traj is None:
            continue
        flown = verifier.fly(traj)
        x = flown.states
        color = "tab:orange" if label == "seed" else "tab:blue"
        ax3.plot(x[:, 0], x[:, 1], x[:, 2], style, color=color, label=f"{label} ({traj.duration:.2f} s)")
        axt.plot(x[:, 0], x[:, 1], style, color=color, label=f"{label} ({traj.duration:.2f} s)")
        t = flown.times
        panels[0].plot(t, x[:, 5], style, color=color)
        panels[1].plot(t, np.degrees(x[:, 4]), style, color=color)
        u = traj.control_at(t)
        panels[2].plot(t, u[:, 0], style, color=color, label="omega" if label == "trajectory" else None)
        panels[2].plot(
            t,
            u[:, 1],
            style,
            color="tab:green" if label == "trajectory" else "tab:olive",
            label="alpha" if label == "trajectory" else None,
        )
        panels[3].plot(t, u[:, 2], style, color=color)
    if problem.scene.moving:
        main = trajectory if trajectory is not None else seed
        if main is not None:
            fl = verifier.fly(main)
            _draw_moving_top(axt, problem, fl.times, fl.states)
        else:
            _draw_moving_top(axt, problem, np.zeros(0), np.zeros((0, 6)))
    s = problem.start_array
    for ax in (axt,):
        ax.plot(*s[:2], "ko")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if ax.get_legend_handles_labels()[1]:  # nothing labelled without a trajectory (no_solution)
            ax.legend(loc="upper left", fontsize=8)
    ax3.scatter(*s[:3], color="k")
    ax3.scatter(*problem.goal.center, color="g")
    for ax, bound, name in (
        (panels[0], b.speed_max, "speed v [m/s]"),
        (panels[1], np.degrees(b.theta_max), "pitch theta [deg]"),
        (panels[2], max(b.omega_max, b.alpha_max), "omega, alpha [rad/s]"),
        (panels[3], b.accel_max, "acceleration a [m/s^2]"),
    ):
        ax.axhline(bound, color="r", ls=":", lw=1)
        ax.axhline(-bound, color="r", ls=":", lw=1)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("t [s]")
    if panels[2].get_legend_handles_labels()[1]:
        panels[2].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
