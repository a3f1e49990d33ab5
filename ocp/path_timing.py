"""PathTiming: the fastest timing of a fixed path among moving obstacles (a path-velocity decomposition).

Kant and Zucker's decomposition: the path's geometry is fixed (a taut grid path, static obstacles already
avoided) and only the arc length s(t) is planned, on a lattice of constant-acceleration steps of ``dt``:

- speed levels ``k * a * dt`` for 0 <= k <= K (``a``: the acceleration bound, K a * dt <= v_max); one step
  changes k by -1, 0 or +1 and advances s by ``(k + k') * q`` with ``q = a dt^2 / 2``, so s stays on the
  lattice of q exactly;
- a state (s, k) at step j is kept when the body's bounding sphere at the path's point s, padded by what the
  lattice does not see, clears every moving obstacle at time ``j dt``;
- a breadth-first sweep over the steps (one boolean array per step, a shift per speed and acceleration) finds
  the first step at which the end of the path is reached at an allowed final speed; backtracking gives s(t).

Waiting is a speed of 0: a plan that must let an obstacle pass, or wait for a gate to open, is found as
such. The answer is a warm start, not a certificate: the OCP makes it dynamically feasible and the verifier
checks it. The padding is the most the drone and the fastest obstacle move towards each other in half a step.
The horizon is the scene's last obstacle motion plus the path's time from rest: after it nothing moves, so a
path that is free then is reached by then or never on this path.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kinopt.core.geometry.grid import min_time_1d
from kinopt.core.geometry.moving import AfterLast, MovingObstacle
from kinopt.core.termination import Termination
from kinopt.core.vehicle import Array

log = logging.getLogger(__name__)

# Speed levels of the lattice (at least; fewer steps of dt when the acceleration is high) and its longest step [s].
SPEED_LEVELS = 10
MAX_STEP_S = 0.2
# Spacing of the clearance samples along the path [m] (each fine lattice cell is covered by the nearest one).
SAMPLE_SPACING_M = 0.05
# The largest lattice (steps x arc-length cells x speed levels) a timing may allocate [booleans], and its most
# steps (10 min of scene time at 0.2 s: each step costs a few hundred microseconds of NumPy calls).
MAX_LATTICE_CELLS = 40_000_000
MAX_LATTICE_STEPS = 3000


@dataclass(frozen=True)
class PathTiming:
    """s(t) along a path: ``times`` (n,) [s] from 0, ``arc`` (n,) arc length [m] (non-decreasing, ending at
    the timed length), ``speed`` (n,) [m/s] >= 0, sampled at the lattice's steps."""

    times: Array
    arc: Array
    speed: Array

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def sample(self, step_s: float) -> tuple[Array, Array, Array]:
        """(t, s, v) at about ``step_s`` [s]: the lattice's constant acceleration within each step."""
        n = max(int(math.ceil(self.duration / step_s)), 1)
        t = np.linspace(0.0, self.duration, n + 1)
        j = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        dt = self.times[j + 1] - self.times[j]
        acc = (self.speed[j + 1] - self.speed[j]) / np.where(dt > 0, dt, 1.0)
        tau = t - self.times[j]
        s = self.arc[j] + self.speed[j] * tau + 0.5 * acc * tau**2
        v = self.speed[j] + acc * tau
        return t, np.clip(s, 0.0, self.arc[-1]), np.maximum(v, 0.0)


def _points_at(path: Array, cum: Array, s: Array) -> Array:
    """Points (m, 3) of the polyline ``path`` (k, 3) at arc lengths ``s`` (m,) [m] (``cum``: its vertices')."""
    return np.stack([np.interp(s, cum, path[:, d]) for d in range(3)], axis=-1)


def clear_cells(
    path: Array,
    arc: Array,
    times: Array,
    moving: tuple[MovingObstacle, ...],
    clearance_m: float,
    settled_path: bool = False,
) -> NDArray[np.bool_]:
    """(len(times), len(arc)) bool: whether the point of the polyline ``path`` (k, 3) [m] at each arc length
    ``arc`` (n,) [m] (increasing, evenly spaced) is at least ``clearance_m`` [m] off every moving obstacle at
    each of ``times`` (m,) [s]. The distances are taken at samples every ``SAMPLE_SPACING_M`` or so; a point
    takes its nearest sample's less the arc between them (the path is 1-Lipschitz in its arc length).
    ``settled_path``: as :func:`time_path` (an obstacle that holds is asked only until a step after it stops)."""
    pts = np.asarray(path, dtype=float)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    n = len(arc)
    spacing = float(arc[1] - arc[0]) if n > 1 else SAMPLE_SPACING_M
    stride = max(int(round(SAMPLE_SPACING_M / spacing)), 1)
    coarse = np.arange(0, n - 1 + stride, stride)  # the last at or past the last point
    sc = np.minimum(arc[0] + coarse * spacing, arc[-1])
    p = np.broadcast_to(_points_at(pts, cum, sc)[None, :, :], (len(times), len(sc), 3))
    step = float(times[1] - times[0]) if len(times) > 1 else 0.0
    d = np.full(p.shape[:2], np.inf)  # (m, n_coarse)
    for ob in moving:
        d_ob = ob.signed_distance(p, times[:, None])
        if settled_path and ob.after is AfterLast.HOLD:
            d_ob[times > ob.end_time + step] = np.inf
        d = np.minimum(d, d_ob)
    nearest = np.minimum((np.arange(n) + stride // 2) // stride, len(coarse) - 1)
    gap = np.abs(arc - sc[nearest])  # arc from each point to its sample
    return d[:, nearest] - gap[None, :] >= clearance_m


def time_path(
    path: Array,
    length_m: float,
    moving: tuple[MovingObstacle, ...],
    radius_m: float,
    v0: float,
    v_final_max: float | None,
    v_max: float,
    a_max: float,
    settled_path: bool = False,
    termination: Termination | None = None,
) -> PathTiming | None:
    """The fastest timing of the first ``length_m`` [m] of the polyline ``path`` (k, 3) [m] from speed ``v0``
    [m/s], arriving at most at ``v_final_max`` (None: any speed), under ``v_max`` [m/s] and ``a_max``
    [m/s^2], with a body sphere of ``radius_m`` [m] (clearance included) kept off ``moving`` (module
    docstring); None when the path is blocked until the horizon or the lattice would be too large.
    ``settled_path``: the path already keeps off every obstacle where it holds after its last waypoint
    (``Scene.settled``), so each such obstacle is checked only until a step after it stops. ``termination``:
    the sweep gives up (None) when it says stop."""
    pts = np.asarray(path, dtype=float)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    length = float(min(length_m, cum[-1]))
    dt = min(MAX_STEP_S, v_max / (SPEED_LEVELS * a_max))
    dv = a_max * dt
    levels = int(math.floor(v_max / dv + 1e-9))
    q = 0.5 * a_max * dt**2
    n_s = int(math.ceil(length / q)) + 1  # cells 0 .. n_s - 1; the last is the end of the path
    horizon = max((ob.end_time for ob in moving), default=0.0)
    horizon += min_time_1d(length, 0.0, v_final_max, v_max, a_max) + 2 * dt
    steps = int(math.ceil(horizon / dt))
    if steps > MAX_LATTICE_STEPS or steps * n_s * (levels + 1) > MAX_LATTICE_CELLS:
        log.info("path timing: a %d x %d x %d lattice is too large", steps, n_s, levels + 1)
        return None

    times = dt * np.arange(steps + 1, dtype=float)
    fastest = max((ob.max_speed + ob.max_growth_speed for ob in moving), default=0.0)
    free = clear_cells(
        pts,
        q * np.arange(n_s, dtype=float),
        times,
        moving,
        radius_m + 0.5 * dt * (v_max + fastest),
        settled_path,
    )

    k0 = min(int(round(abs(v0) / dv)), levels)
    k_final = levels if v_final_max is None else min(int(math.floor(v_final_max / dv + 1e-9)), levels)
    reach = np.zeros((levels + 1, n_s), dtype=bool)
    reach[k0, 0] = True  # the start is where the drone is, clear or not
    history = [reach]
    end = n_s - 1
    for j in range(steps):
        if termination is not None and j % 32 == 0 and termination.should_stop():
            log.info("path timing: stopped at step %d of %d", j, steps)
            return None
        new = np.zeros_like(reach)
        for k in range(levels + 1):
            row = reach[k]
            if not row.any():
                continue
            for k2 in (k - 1, k, k + 1):
                if not 0 <= k2 <= levels:
                    continue
                shift = k + k2
                if shift == 0:
                    new[k2] |= row
                    continue
                if shift < n_s:
                    new[k2, shift:] |= row[: n_s - shift]
                if k2 <= k_final and row[max(end - shift, 0) :].any():
                    new[k2, end] = True  # passes the end within the step, slowly enough to stop there
        new[k_final + 1 :, end] = False  # too fast to end the path here
        new &= free[j + 1][None, :]
        history.append(new)
        reach = new
        arrived = np.flatnonzero(new[: k_final + 1, end])
        if arrived.size:
            return _backtrack(history, int(arrived[0]), end, dt, dv, q, length)
        if not new.any():
            break
    log.info("path timing: the path is blocked until the horizon (%.1f s)", horizon)
    return None


def _backtrack(
    history: list[np.ndarray], k: int, end: int, dt: float, dv: float, q: float, length: float
) -> PathTiming:
    """s(t) back from the end state (``end``, speed level ``k``) reached at the last step of ``history``."""
    n = len(history) - 1
    ks = [k]
    ss = [end]
    s = end
    for j in range(n, 0, -1):
        prev = history[j - 1]
        found = False
        for k1 in (k - 1, k, k + 1):  # the speed level one step earlier
            if not 0 <= k1 < prev.shape[0]:
                continue
            shift = k1 + k
            if s == end:  # the end cell is reached from anywhere within a step's advance of it
                lo = max(end - shift, 0)
                cand = np.flatnonzero(prev[k1, lo : end + 1])
                if cand.size:
                    s1 = lo + int(cand[0])
                    found = True
            elif s - shift >= 0 and prev[k1, s - shift]:
                s1 = s - shift
                found = True
            if found:
                k, s = k1, s1
                break
        if not found:  # cannot happen: every kept state has a kept predecessor
            raise AssertionError("path timing: broken lattice history")
        ks.append(k)
        ss.append(s)
    ks.reverse()
    ss.reverse()
    arc = np.minimum(np.asarray(ss, dtype=float) * q, length)
    arc[-1] = length
    return PathTiming(dt * np.arange(n + 1, dtype=float), arc, np.asarray(ks, dtype=float) * dv)
