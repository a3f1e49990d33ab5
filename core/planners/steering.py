"""StateSteering: exact state-to-state connections by interpolation in the flat outputs (Caron et al.).

The vehicle is differentially flat in the position ``p = (px, py, pz)``: with ``p' = v * d(psi, theta)``,
``d = (cos psi cos theta, sin psi cos theta, sin theta)``, the state is ``psi = atan2(py', px')``,
``theta = atan2(pz', |(px', py')|)``, ``v = |p'|`` and the controls are their time derivatives.

A connection ``x0 -> x1`` of duration ``T`` interpolates ``p`` by the quintic that matches both end
positions, velocities ``v_i d_i`` and accelerations ``A_i``. Where ``v_i > 0``, ``A_i`` is the end
acceleration of the cubic Hermite through the same end data, so for two moving end states the quintic *is*
that cubic: locally bounded and acceleration-compliant in Caron et al.'s sense (as the two states approach
each other along an admissible trajectory with ``T`` their time apart, the interpolant's controls converge to
the trajectory's). Where ``v_i = 0`` the heading is the direction of ``A_i``, so ``A_i = a_i d_i`` with
``a_i > 0`` at the start of a segment and ``< 0`` at its end: the interpolated heading then starts (ends) at
the state's own yaw and pitch.

The controls are piecewise constant on knots ``h <= step_s`` apart: ``omega_k = (psi_{k+1} - psi_k) / h``
and likewise for ``alpha`` (pitch) and ``a`` (speed), so yaw, pitch and speed are exact at every knot (they
are pure integrators) and only the position drifts from the polynomial, by ``O(h^2)``. A fixed-point
correction of the interpolated end position removes that drift: the RK4 re-integration of the returned
zero-order-hold controls ends at ``x1`` to ``tol`` (1e-9 m by default). A candidate is rejected when any
control, pitch or speed bound or the clearance (with ``clearance_margin_m``, on every knot) is violated;
several durations from the straight-line minimum time up are tried at once (vectorised) and the shortest
admissible one is kept.

Moving obstacles: ``steer(x0, x1, t0)`` checks every knot against them at its own scene time ``t0 + t_k``,
with :func:`moving_margin_m` extra clearance (the drone and the obstacles both move between knots). Without
moving obstacles ``t0`` is ignored and nothing else changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinopt.core.geometry.clearance import BatchedClearance
from kinopt.core.geometry.grid import min_time_1d
from kinopt.core.integrate import fly_steps
from kinopt.core.problem import PlanningProblem
from kinopt.core.vehicle import Array

_T_FACTORS = np.array([1.0, 1.12, 1.25, 1.4, 1.6, 1.85, 2.15, 2.5, 3.0, 3.6, 4.4, 5.5])
_A_SCALES = np.array([1.0, 0.5])
_V_EPS = 1e-9


def moving_margin_m(problem: PlanningProblem, step_s: float, drone_speed: float | None = None) -> float:
    """Extra clearance [m] against moving obstacles for samples ``step_s`` [s] apart: every instant between
    two samples is within step_s / 2 of one, over which the gap can close by at most (drone speed + obstacle
    speed + growth speed) per second. ``drone_speed`` defaults to the vehicle's bound; 0 without moving
    obstacles."""
    moving = problem.scene.moving
    if not moving:
        return 0.0
    v = problem.vehicle.speed_max() if drone_speed is None else drone_speed
    w = max(ob.max_speed + ob.max_growth_speed for ob in moving)
    return (v + w) * step_s / 2.0


def heading(psi: Array | float, theta: Array | float) -> Array:
    """Unit heading vectors. (...), (...) -> (..., 3)."""
    psi, theta = np.asarray(psi, dtype=float), np.asarray(theta, dtype=float)
    ct = np.cos(theta)
    return np.stack([np.cos(psi) * ct, np.sin(psi) * ct, np.sin(theta)], axis=-1)


def _wrap(a: Array) -> Array:
    return (a + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Segment:
    """A steered connection: knot times (n+1,) [s] from 0, states (n+1, 6) as re-integrated by RK4 from
    ``states[0]`` under zero-order-hold ``controls`` (n, 3); ``end_error``: distance of ``states[-1]`` from the
    requested end state (position [m], yaw on the circle, pitch, speed; the largest)."""

    times: Array
    states: Array
    controls: Array
    end_error: float

    @property
    def duration(self) -> float:
        return float(self.times[-1])


@dataclass(frozen=True)
class SteeringOptions:
    """step_s: largest knot spacing [s]; clearance_margin_m: extra clearance on top of the body [m];
    tol: accepted end error after correction; corrections: fixed-point iterations; max_duration_s: longest
    connection tried [s]."""

    step_s: float = 0.1
    clearance_margin_m: float = 0.03
    tol: float = 1e-9
    corrections: int = 6
    max_duration_s: float = 30.0


class StateSteering:
    """Steering by flat-output interpolation for one problem (bounds, body and scene)."""

    def __init__(
        self,
        problem: PlanningProblem,
        options: SteeringOptions | None = None,
        clearance: BatchedClearance | None = None,
    ) -> None:
        self.problem = problem
        self.options = options or SteeringOptions()
        self.clearance = clearance or BatchedClearance(problem.scene)
        self.calls = 0
        self.timed = bool(problem.scene.moving)
        self.moving_margin_m = moving_margin_m(problem, self.options.step_s)

    # -- interpolation --------------------------------------------------------------------------------------
    @staticmethod
    def _coefficients(p0: Array, V0: Array, A0: Array, p1: Array, V1: Array, A1: Array, T: Array) -> Array:
        """Quintic coefficients in s = t / T: (m, 6, 3) for m candidates (arrays (m, 3), T (m,))."""
        T1 = T[:, None]
        a0, a1, a2 = p0, T1 * V0, 0.5 * T1 * T1 * A0
        D = p1 - a0 - a1 - a2
        E = T1 * V1 - a1 - 2 * a2
        F = T1 * T1 * A1 - 2 * a2
        a3 = 10 * D - 4 * E + 0.5 * F
        a4 = -15 * D + 7 * E - F
        a5 = 6 * D - 3 * E + 0.5 * F
        return np.stack([a0, a1, a2, a3, a4, a5], axis=1)

    @staticmethod
    def _evaluate(c: Array, s: Array, T: Array) -> tuple[Array, Array]:
        """Position and velocity (m, n, 3) at s (n,) of candidates with coefficients c (m, 6, 3)."""
        pw = s[None, :, None] ** np.arange(6)[None, None, :]  # (1, n, 6)
        dpw = np.zeros_like(pw)
        dpw[..., 1:] = np.arange(1, 6) * pw[..., :-1]
        pos = np.einsum("ank,akd->and", np.broadcast_to(pw, (c.shape[0],) + pw.shape[1:]), c)
        vel = np.einsum("ank,akd->and", np.broadcast_to(dpw, (c.shape[0],) + pw.shape[1:]), c)
        return pos, vel / T[:, None, None]

    def _knots(self, x0: Array, x1: Array, c: Array, T: Array, n: int) -> tuple[Array, Array, Array]:
        """Knot positions (m, n+1, 3), flat states (m, n+1, 3: psi, theta, v) and controls (m, n, 3)."""
        s = np.linspace(0.0, 1.0, n + 1)
        pos, vel = self._evaluate(c, s, T)
        horiz = np.hypot(vel[..., 0], vel[..., 1])
        psi = np.arctan2(vel[..., 1], vel[..., 0])
        theta = np.arctan2(vel[..., 2], horiz)
        v = np.linalg.norm(vel, axis=-1)
        # The end states' own attitude (exact; undefined from the polynomial where the speed is zero).
        psi[:, 0], theta[:, 0], v[:, 0] = x0[3], x0[4], x0[5]
        psi[:, -1], theta[:, -1], v[:, -1] = x1[3], x1[4], x1[5]
        dpsi = _wrap(np.diff(psi, axis=1))
        h = (T / n)[:, None]
        # The yaw rate commanded is the path's less the broken motor's drift (psi' = omega + s eps_psi).
        omega = dpsi / h - self.problem.vehicle.yaw_bias()
        controls = np.stack([omega, np.diff(theta, axis=1) / h, np.diff(v, axis=1) / h], axis=-1)
        flat = np.stack(
            [x0[3] + np.concatenate([np.zeros((len(T), 1)), np.cumsum(dpsi, axis=1)], 1), theta, v], -1
        )
        return pos, flat, controls

    def _end_accels(self, x0: Array, x1: Array, T: Array, scale: Array) -> tuple[Array, Array]:
        """End accelerations (m, 3): the cubic Hermite's where the end moves, a_i d_i where it is at rest."""
        amax = self.problem.vehicle.bounds.accel_max
        p0, p1 = x0[:3], x1[:3]
        d0, d1 = heading(x0[3], x0[4]), heading(x1[3], x1[4])
        V0, V1 = x0[5] * d0, x1[5] * d1
        T1 = T[:, None]
        dp = (p1 - p0)[None, :]
        A0 = 6 * dp / T1**2 - (4 * V0 + 2 * V1) / T1
        A1 = -6 * dp / T1**2 + (2 * V0 + 4 * V1) / T1
        if x0[5] <= _V_EPS:
            a0 = np.clip(A0 @ d0 * scale, 0.1 * amax, amax)
            A0 = a0[:, None] * d0
        if x1[5] <= _V_EPS:
            a1 = np.clip(-(A1 @ d1) * scale, 0.1 * amax, amax)
            A1 = -a1[:, None] * d1
        return A0, A1

    # -- steering -------------------------------------------------------------------------------------------
    def steer(self, x0: Array, x1: Array, t0: float = 0.0) -> Segment | None:
        """An admissible connection from x0 to x1 (each (6,)), or None when none of the tried durations is.

        Both speeds must be >= 0 (the flat heading is the direction of motion). t0: the scene time [s] at x0
        (moving obstacles are checked at t0 + the knot times; ignored without them)."""
        self.calls += 1
        x0, x1 = np.asarray(x0, dtype=float), np.asarray(x1, dtype=float)
        veh, opt = self.problem.vehicle, self.options
        b = veh.bounds
        if x0[5] < 0 or x1[5] < 0 or abs(x0[4]) > b.theta_max or abs(x1[4]) > b.theta_max:
            return None
        if x0[5] > veh.speed_max() or x1[5] > veh.speed_max():
            return None
        L = float(np.linalg.norm(x1[:3] - x0[:3]))
        t_lo = max(
            min_time_1d(L, x0[5], x1[5], b.speed_max, b.accel_max),
            abs(x1[5] - x0[5]) / b.accel_max,
            1e-3,
        )
        # The durations tried: from the straight-line minimum time up, and around the time at the mean speed
        # (for two states on one smooth admissible flight that is their time apart to second order).
        base = t_lo * _T_FACTORS
        if x0[5] + x1[5] > 1e-6:
            base = np.concatenate([base, 2 * L / (x0[5] + x1[5]) * np.array([0.98, 1.0, 1.02])])
        base = np.sort(base[base >= t_lo])
        Ts = np.repeat(base, len(_A_SCALES))
        scales = np.tile(_A_SCALES, len(base))
        keep = Ts <= opt.max_duration_s
        Ts, scales = Ts[keep], scales[keep]
        if Ts.size == 0:
            return None
        # One knot count for all candidates: the longest needs h <= step_s.
        cand = self._admissible(x0, x1, x1[:3], Ts, scales, t0)
        for j in cand:
            seg = self._corrected(x0, x1, float(Ts[j]), float(scales[j]), t0)
            if seg is not None:
                return seg
        return None

    def _candidate_coefficients(self, x0: Array, x1: Array, p1: Array, Ts: Array, scales: Array) -> Array:
        """Polynomial coefficients of every candidate duration in ``Ts`` (ends matched in position, velocity
        and acceleration)."""
        d0, d1 = heading(x0[3], x0[4]), heading(x1[3], x1[4])
        A0, A1 = self._end_accels(x0, np.concatenate([p1, x1[3:]]), Ts, scales)
        m = len(Ts)
        return self._coefficients(
            np.broadcast_to(x0[:3], (m, 3)),
            np.broadcast_to(x0[5] * d0, (m, 3)),
            A0,
            np.broadcast_to(p1, (m, 3)),
            np.broadcast_to(x1[5] * d1, (m, 3)),
            A1,
            Ts,
        )

    def _candidate_data(
        self, x0: Array, x1: Array, p1: Array, Ts: Array, scales: Array, n: int
    ) -> tuple[Array, Array, Array]:
        return self._knots(x0, x1, self._candidate_coefficients(x0, x1, p1, Ts, scales), Ts, n)

    def _bounds_ok(
        self,
        flat: Array,
        controls: Array,
        pos: Array,
        v_interior_min: float = 1e-3,
        times: Array | None = None,
    ) -> np.ndarray:
        """(m,) admissible: control, pitch and speed bounds, positive interior speed, clearance at the knots.
        times: (m, n+1) scene times of the knots [s], for the moving obstacles (None: static only)."""
        veh = self.problem.vehicle
        b = veh.bounds
        ok = np.all(np.abs(controls) <= b.control_max * (1 - 1e-9), axis=(1, 2))
        ok &= np.all(np.abs(flat[..., 1]) <= b.theta_max, axis=1)
        ok &= np.all(flat[..., 2] <= veh.speed_max(), axis=1)
        if flat.shape[1] > 2:
            ok &= np.all(flat[:, 1:-1, 2] > v_interior_min, axis=1)
        if np.any(ok):
            states = np.concatenate([pos[ok], flat[ok]], axis=-1)
            margin = self.options.clearance_margin_m
            clear = self.clearance.body_clearance(self.problem, states[:, 1:], cap_m=margin)
            good = np.all(clear >= margin, axis=1)
            if times is not None and self.timed:
                mov = self._moving_body_clearance(states[:, 1:], times[ok][:, 1:])
                good &= np.all(mov >= self.options.clearance_margin_m + self.moving_margin_m, axis=1)
            ok[np.flatnonzero(ok)] = good
        return ok

    def _moving_body_clearance(self, states: Array, times: Array) -> Array:
        """Clearance [m] of the body to the moving obstacles only. states (..., 6), times (...) -> (...)."""
        body = self.problem.vehicle.body
        centers = body.sphere_centers(states)
        d = self.problem.scene.moving_distance(centers, np.asarray(times)[..., None])
        return np.min(d - body.radii_array, axis=-1)

    def _knot_count(self, T: float) -> int:
        return max(2, math.ceil(T / self.options.step_s - 1e-9))

    def _prefilter(self, x0: Array, x1: Array, p1: Array, Ts: Array, scales: Array) -> np.ndarray:
        """(m,) candidates whose analytic rates on a fixed grid stay within 1.1 x the bounds (a cheap,
        vectorised screen before the exact check on each candidate's own knots)."""
        veh = self.problem.vehicle
        b = veh.bounds
        c = self._candidate_coefficients(x0, x1, p1, Ts, scales)
        s = np.linspace(0.0, 1.0, 26)[1:-1]
        pw = s[:, None] ** np.arange(6)[None, :]
        k = np.arange(6)
        d1w = np.zeros_like(pw)
        d1w[:, 1:] = k[1:] * pw[:, :-1]
        d2w = np.zeros_like(pw)
        d2w[:, 2:] = (k[2:] * (k[2:] - 1)) * pw[:, :-2]
        T = Ts[:, None, None]
        vel = np.einsum("nk,akd->and", d1w, c) / T
        acc = np.einsum("nk,akd->and", d2w, c) / T**2
        h2 = vel[..., 0] ** 2 + vel[..., 1] ** 2
        v2 = h2 + vel[..., 2] ** 2
        v = np.sqrt(v2)
        hh = np.sqrt(h2)
        with np.errstate(divide="ignore", invalid="ignore"):
            omega = (vel[..., 0] * acc[..., 1] - vel[..., 1] * acc[..., 0]) / h2
            dh = (vel[..., 0] * acc[..., 0] + vel[..., 1] * acc[..., 1]) / hh
            alpha = (hh * acc[..., 2] - vel[..., 2] * dh) / v2
            a = np.sum(vel * acc, axis=-1) / v
            theta = np.arctan2(vel[..., 2], hh)
        ok = np.all(np.abs(omega - veh.yaw_bias()) <= 1.1 * b.omega_max, axis=1)
        ok &= np.all(np.abs(alpha) <= 1.1 * b.alpha_max, axis=1)
        ok &= np.all(np.abs(a) <= 1.1 * b.accel_max, axis=1)
        ok &= np.all(np.abs(theta) <= b.theta_max * 1.02, axis=1)
        ok &= np.all(v <= veh.speed_max() * 1.02, axis=1)
        return np.nan_to_num(ok.astype(float)) > 0

    def _knot_times(self, t0: float, Ts: Array, n: int) -> Array | None:
        """(m, n+1) scene times of the knots of candidates of durations Ts, or None without moving obstacles."""
        if not self.timed:
            return None
        return t0 + np.linspace(0.0, 1.0, n + 1)[None, :] * np.asarray(Ts)[:, None]

    def _admissible(
        self, x0: Array, x1: Array, p1: Array, Ts: Array, scales: Array, t0: float = 0.0
    ) -> Array:
        """Indices of admissible candidates, shortest first (each evaluated on its own knot count)."""
        out = []
        counts = np.array([self._knot_count(float(T)) for T in Ts])
        counts[~self._prefilter(x0, x1, p1, Ts, scales)] = -1
        for n in np.unique(counts[counts > 0]):
            idx = np.flatnonzero(counts == n)
            pos, flat, controls = self._candidate_data(x0, x1, p1, Ts[idx], scales[idx], int(n))
            times = self._knot_times(t0, Ts[idx], int(n))
            out.extend(idx[self._bounds_ok(flat, controls, pos, times=times)].tolist())
        return np.asarray(sorted(out, key=lambda j: (Ts[j], j)), dtype=int)

    def _integrate(self, x0: Array, controls: Array, h: float) -> Array:
        """RK4 from x0 (6,) under the zero-order held controls (n, 3), steps of h [s]: states (n + 1, 6)."""
        return fly_steps(self.problem.vehicle, x0, controls, controls, controls, np.full(len(controls), h))

    def _corrected(self, x0: Array, x1: Array, T: float, scale: float, t0: float = 0.0) -> Segment | None:
        """Integrate the candidate's controls and correct its end position until RK4 lands on x1."""
        n = self._knot_count(T)
        h = T / n
        p1 = x1[:3].copy()
        Ts, sc = np.array([T]), np.array([scale])
        for _ in range(self.options.corrections):
            pos, flat, controls = self._candidate_data(x0, x1, p1, Ts, sc, n)
            states = self._integrate(x0, controls[0], h)
            miss = x1[:3] - states[-1, :3]
            err = float(np.linalg.norm(miss))
            if err <= self.options.tol:
                times = self._knot_times(t0, Ts, n)
                if not self._bounds_ok(flat, controls, states[None, :, :3], times=times)[0]:
                    return None
                if np.all(np.abs(states[-1, 4:] - x1[4:]) <= 1e-12):
                    states[-1, 4:] = x1[4:]  # pitch and speed are pure integrators: remove the round-off
                yaw_err = abs(float(_wrap(np.asarray(states[-1, 3] - x1[3]))))
                other = float(np.max(np.abs(states[-1, 4:] - x1[4:])))
                return Segment(np.linspace(0.0, T, n + 1), states, controls[0], max(err, yaw_err, other))
            p1 = p1 + miss
        return None
