"""An interactive 3-D view of a plan as one self-contained HTML page (plotly, with plotly.js inlined: the page
fetches nothing at run time).

It shows the room, the obstacles, start and goal ball, the rope plane and the contingency branches (dotted) when
the scene has them, the seed (dashed) and the trajectory, and the vehicle
moving along the trajectory with a time slider and play/pause; moving obstacles move with the slider, posed at
the same time (the plan clock: a replan's trajectory starts at its ``start_time_s``). Served by ``GET /v1/jobs/{id}/view`` and
written by ``kinopt plot plan.json --html view.html``. Kept apart from the algorithms (which never plot).
"""

from __future__ import annotations

import base64
import hashlib
import html
import re
from typing import Any

import numpy as np
import plotly.graph_objects as go

from kinopt.core.geometry.mesh import MeshObstacle
from kinopt.core.geometry.moving import MovingObstacle
from kinopt.core.geometry.scene import Box, Cylinder, Sphere
from kinopt.planning.format import PlanRequestModel, PlanResponseModel, TrajectoryModel, to_scene

DIV_ID = "kinopt-view"
MAX_FRAMES = 150
MAX_MESH_TRIANGLES = 20_000  # a mesh drawn with more is decimated (largest triangles kept)
MAX_CLOUD_POINTS = 30_000  # a cloud drawn with more is thinned
_SEED_COLOR, _TRAJ_COLOR, _OBST_COLOR = "#ff7f0e", "#1f77b4", "#8c8c8c"
_BRANCH_COLORS = {0: "#2ca02c", 1: "#9467bd", -1: "#8c564b"}  # intact, motor sign +1, -1


def _sphere_mesh(center: np.ndarray, radius: float, n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (m, 3) and triangles (k, 3) of a UV sphere."""
    theta = np.linspace(0.0, np.pi, n // 2 + 1)
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    rows, cols = len(theta), len(phi)
    tri = []
    for i in range(rows - 1):
        for j in range(cols):
            a, b = i * cols + j, i * cols + (j + 1) % cols
            c, d = a + cols, b + cols
            tri += [(a, b, d), (a, d, c)]
    return center + radius * v, np.asarray(tri)


def _cylinder_mesh(
    cx: float, cy: float, r: float, z0: float, z1: float, n: int = 24
) -> tuple[np.ndarray, np.ndarray]:
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([cx + r * np.cos(phi), cy + r * np.sin(phi)], axis=-1)
    v = np.vstack([np.c_[ring, np.full(n, z0)], np.c_[ring, np.full(n, z1)], [[cx, cy, z0], [cx, cy, z1]]])
    tri = []
    for j in range(n):
        k = (j + 1) % n
        tri += [(j, k, n + k), (j, n + k, n + j), (2 * n, k, j), (2 * n + 1, n + j, n + k)]
    return v, np.asarray(tri)


def _box_mesh(box: Box) -> tuple[np.ndarray, np.ndarray]:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    v = np.asarray(box.center) + (signs * box.half_extents) @ box.rotation.T
    # corner index = 4*ix + 2*iy + iz; two triangles per face
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tri = [t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))]
    return v, np.asarray(tri)


def _mesh(v: np.ndarray, tri: np.ndarray, name: str, color: str, opacity: float) -> go.Mesh3d:
    return go.Mesh3d(
        x=v[:, 0], y=v[:, 1], z=v[:, 2], i=tri[:, 0], j=tri[:, 1], k=tri[:, 2],
        color=color, opacity=opacity, name=name, hovertext=name, hoverinfo="text", flatshading=True,
    )  # fmt: skip


_MOVING_COLOR = "#d62728"


def _moving_mesh(ob: MovingObstacle, t: float, k: int) -> go.Mesh3d:
    """Moving obstacle k at time t (grown), or an empty mesh once it has left."""
    name = ob.name or f"moving {k}"
    snap = ob.snapshot(t)
    if snap is None:
        empty = np.zeros((0, 3))
        return _mesh(empty, np.zeros((0, 3), dtype=int), name, _MOVING_COLOR, 0.5)
    if isinstance(snap, Sphere):
        v, tri = _sphere_mesh(np.asarray(snap.center), snap.radius, n=10)
    else:
        v, tri = _box_mesh(snap)
    return _mesh(v, tri, name, _MOVING_COLOR, 0.5)


def _room_edges(lo: np.ndarray, hi: np.ndarray) -> go.Scatter3d:
    xs, ys, zs = [], [], []
    corners = [np.array([x, y, z]) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    for i in range(8):
        for j in range(i + 1, 8):
            if bin(i ^ j).count("1") == 1:
                for p in (corners[i], corners[j]):
                    xs.append(p[0])
                    ys.append(p[1])
                    zs.append(p[2])
                xs.append(None)
                ys.append(None)
                zs.append(None)
    return go.Scatter3d(
        x=xs, y=ys, z=zs, mode="lines", line={"color": "black", "width": 2}, name="room", hoverinfo="skip"
    )


def _path(traj: TrajectoryModel, name: str, color: str, dash: str) -> go.Scatter3d:
    x = np.asarray(traj.states)
    t = np.asarray(traj.times)
    return go.Scatter3d(
        x=x[:, 0], y=x[:, 1], z=x[:, 2], mode="lines", name=f"{name} ({t[-1]:.2f} s)",
        line={"color": color, "width": 5, "dash": dash},
        customdata=np.c_[t, x[:, 5], np.degrees(x[:, 4])],
        hovertemplate="t %{customdata[0]:.2f} s<br>v %{customdata[1]:.2f} m/s<br>pitch %{customdata[2]:.1f} deg<extra>"
        + name + "</extra>",
    )  # fmt: skip


def _position_at(traj: TrajectoryModel, t: np.ndarray) -> np.ndarray:
    times, states = np.asarray(traj.times), np.asarray(traj.states)
    return np.stack([np.interp(t, times, states[:, j]) for j in range(6)], axis=-1)


def build_figure(request: PlanRequestModel, response: PlanResponseModel | None, title: str = "") -> go.Figure:
    scene = to_scene(request.scene)
    traces: list[Any] = [_room_edges(np.asarray(scene.room.lo), np.asarray(scene.room.hi))]
    for k, ob in enumerate(scene.obstacles):
        name = ob.name or f"obstacle {k}"
        if isinstance(ob, Sphere):
            v, tri = _sphere_mesh(np.asarray(ob.center), ob.radius)
        elif isinstance(ob, Cylinder):
            v, tri = _cylinder_mesh(ob.center_xy[0], ob.center_xy[1], ob.radius, ob.z_min, ob.z_max)
        elif isinstance(ob, Box):
            v, tri = _box_mesh(ob)
        elif isinstance(ob, MeshObstacle):
            v, tri = ob.display(MAX_MESH_TRIANGLES)  # decimated for the page, not for planning
        else:
            pts = ob.display(MAX_CLOUD_POINTS)
            traces.append(
                go.Scatter3d(
                    x=pts[:, 0], y=pts[:, 1], z=pts[:, 2], mode="markers", name=name, hoverinfo="name",
                    marker={"size": 2, "color": _OBST_COLOR, "opacity": 0.6},
                )
            )  # fmt: skip
            continue
        traces.append(_mesh(v, tri, name, _OBST_COLOR, 0.55))
    rope = request.scene.rope_plane
    if rope is not None:  # the switching surface: a vertical plane through a-b, full height
        lo_z, hi_z = scene.room.lo[2], scene.room.hi[2]
        v = np.array([[*rope.a, lo_z], [*rope.b, lo_z], [*rope.b, hi_z], [*rope.a, hi_z]], dtype=float)
        traces.append(_mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), "rope plane", "#e6b800", 0.2))
    goal = request.goal
    v, tri = _sphere_mesh(np.asarray(goal.position), goal.radius)
    traces.append(_mesh(v, tri, "goal", "#2ca02c", 0.25))
    s = request.start.position
    traces.append(
        go.Scatter3d(
            x=[s[0]], y=[s[1]], z=[s[2]], mode="markers", marker={"size": 5, "color": "black"}, name="start"
        )
    )
    moving: TrajectoryModel | None = None
    if response is not None and response.seed is not None:
        traces.append(_path(response.seed, "seed", _SEED_COLOR, "dash"))
        moving = response.seed
    if response is not None and response.trajectory is not None:
        traces.append(_path(response.trajectory, "trajectory", _TRAJ_COLOR, "solid"))
        moving = response.trajectory
    if response is not None and response.contingency is not None:
        for branch in response.contingency.branches:  # from the crossing state; positions are absolute
            color = _BRANCH_COLORS.get(branch.sign, "#7f7f7f")
            traces.append(_path(branch.trajectory, f"branch {branch.name}", color, "dot"))

    t0 = response.start_time_s if response is not None else 0.0
    moving_index = list(range(len(traces), len(traces) + len(scene.moving)))
    traces += [_moving_mesh(ob, t0, k) for k, ob in enumerate(scene.moving)]

    fig = go.Figure(data=traces)
    if moving is not None:
        duration = float(moving.times[-1])
        ts = np.linspace(0.0, duration, min(MAX_FRAMES, max(2, int(duration / 0.1) + 1)))
        xs = _position_at(moving, ts)
        drone_index = len(traces)
        body = request.vehicle.body[0].radius if request.vehicle.body else 0.2

        def drone(i: int) -> go.Scatter3d:
            p = xs[i]
            head = p[:3] + 0.5 * np.array(
                [np.cos(p[3]) * np.cos(p[4]), np.sin(p[3]) * np.cos(p[4]), np.sin(p[4])]
            )
            return go.Scatter3d(
                x=[p[0], head[0]], y=[p[1], head[1]], z=[p[2], head[2]], mode="lines+markers", name="vehicle",
                marker={"size": [max(4.0, 40 * body), 1], "color": "crimson"}, line={"color": "crimson", "width": 4},
                hovertext=f"t {ts[i]:.2f} s, v {p[5]:.2f} m/s", hoverinfo="text",
            )  # fmt: skip

        fig.add_trace(drone(0))
        fig.frames = [
            go.Frame(
                data=[drone(i), *(_moving_mesh(ob, t0 + ts[i], k) for k, ob in enumerate(scene.moving))],
                traces=[drone_index, *moving_index],
                name=f"{ts[i]:.2f}",
            )
            for i in range(len(ts))
        ]
        step_args = {
            "mode": "immediate",
            "frame": {"duration": 0, "redraw": True},
            "transition": {"duration": 0},
        }
        fig.update_layout(
            sliders=[
                {
                    "active": 0,
                    "currentvalue": {"prefix": "t = ", "suffix": " s"},
                    "pad": {"t": 30},
                    "x": 0.1,
                    "len": 0.9,
                    "ticklen": 2,
                    "steps": [
                        {"label": f.name, "method": "animate", "args": [[f.name], step_args]}
                        for f in fig.frames
                    ],
                }
            ],
            updatemenus=[
                {
                    "type": "buttons",
                    "showactive": False,
                    "x": 0.0,
                    "y": 0.0,
                    "buttons": [
                        {
                            "label": "play",
                            "method": "animate",
                            "args": [None, {"frame": {"duration": 60, "redraw": True}, "fromcurrent": True}],
                        },
                        {"label": "pause", "method": "animate", "args": [[None], step_args]},
                    ],
                }
            ],
        )
    lo, hi = np.asarray(scene.room.lo), np.asarray(scene.room.hi)
    fig.update_layout(
        title=title,
        scene={
            "xaxis": {"title": "x [m]", "range": [lo[0], hi[0]]},
            "yaxis": {"title": "y [m]", "range": [lo[1], hi[1]]},
            "zaxis": {"title": "z [m]", "range": [lo[2], hi[2]]},
            "aspectmode": "data",
        },
        margin={"l": 0, "r": 0, "t": 40, "b": 0},
        legend={"x": 0.01, "y": 0.98},
    )
    return fig


def render_html(request: PlanRequestModel, response: PlanResponseModel | None, title: str = "") -> str:
    """The whole page, plotly.js included."""
    if not title:
        title = _title(response)
    fig = build_figure(request, response, html.escape(title))
    page = str(
        fig.to_html(
            include_plotlyjs=True,
            full_html=True,
            div_id=DIV_ID,
            auto_play=False,
            config={"displaylogo": False, "responsive": True},
            default_height="95vh",
        )
    )
    # an inline icon and title: the browser then asks the server for nothing (no /favicon.ico)
    head = f'<head>\n    <title>{html.escape(title)}</title>\n    <link rel="icon" href="data:," />'
    if "<head>" not in page:
        raise RuntimeError("plotly's page has no <head>")
    return page.replace("<head>", head, 1)


def _title(response: PlanResponseModel | None) -> str:
    if response is None:
        return "kinopt: no plan yet"
    t = f"kinopt: {response.status}"
    if response.duration_s is not None:
        t += f", {response.duration_s:.2f} s (lower bound {response.lower_bound_s:.2f} s)"
    if response.reason:
        t += f" - {response.reason}"
    return t


_INLINE_SCRIPT = re.compile(r"<script\b[^>]*>(.*?)</script>", re.DOTALL)


def content_security_policy(page: str) -> str:
    """The ``Content-Security-Policy`` of a :func:`render_html` page served over HTTP: only its own inline
    scripts run (each by its hash: an injected one does not), inline styles (plotly sets them) and data:/blob:
    images (its image export) are allowed, and nothing may be fetched, framed or submitted."""
    hashes = " ".join(
        "'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
        for body in _INLINE_SCRIPT.findall(page)
        if body.strip()
    )
    return (
        f"default-src 'none'; script-src {hashes}; style-src 'unsafe-inline'; img-src data: blob:; "
        "connect-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    )
