"""The options of the sampling planners: one frozen dataclass tree, importable without scipy (the request format
and the SDK read it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from kinopt.core.vehicle import Array


class Steering(StrEnum):
    """``control``: extend by propagating sampled controls (best of k); ``state``: extend by exact
    state-based steering towards the sample where it is admissible, and rewire new nodes through it."""

    CONTROL = "control"
    STATE = "state"


@dataclass(frozen=True)
class StateMetric:
    """Weights of the state metric: yaw [m/rad-chord], pitch [m/rad], speed [m per m/s]."""

    w_psi: float = 0.2
    w_theta: float = 0.1
    w_v: float = 0.2

    def embed(self, states: Array, position_only: bool = False) -> Array:
        """(..., 6) -> (..., 7) embedding (or (..., 3) positions with ``position_only``)."""
        s = np.asarray(states, dtype=float)
        if position_only:
            return s[..., :3]
        return np.concatenate(
            [
                s[..., :3],
                self.w_psi * np.cos(s[..., 3:4]),
                self.w_psi * np.sin(s[..., 3:4]),
                self.w_theta * s[..., 4:5],
                self.w_v * s[..., 5:6],
            ],
            axis=-1,
        )

    def distance(self, a: Array, b: Array, position_only: bool = False) -> Array:
        return np.linalg.norm(self.embed(a, position_only) - self.embed(b, position_only), axis=-1)


@dataclass(frozen=True)
class GuideOptions:
    """resolution_m: grid step [m]; margin_m: clearance demanded of the body at a free cell's centre [m];
    jitter_m: standard deviation of the samples around the guide path [m]."""

    resolution_m: float = 0.2
    margin_m: float = 0.03
    jitter_m: float = 0.35


@dataclass(frozen=True)
class TreeOptions:
    """The tree planners' options (RRT, BiRRT, EST; see ``core.planners.tree``).

    goal_bias: probability of a goal sample
    guide_bias: probability of a sample near the guide path (0 disables the guide)
    guide_flight_after: iterations after which an RRT search that has found nothing flies the guide path
        stop-turn-go (``core.planners.flight``) and returns that flight when every piece of it is valid (0: at
        once; -1: never; static scenes only, not in ``improve``'s restarts). A count, not a time, so that the
        same request and seed give the same seed
    greedy_bias: probability of a guided extension (cost-to-go-weighted node, headed down the guide)
    greedy_lambda_m: length scale of the guided extension's node weight [m]
    k_controls: candidate controls per extension (best of k)
    step_s: RK4 step of the propagation [s]
    steps_min: shortest extension [steps]
    steps_max: longest extension [steps]
    clearance_margin_m: extra clearance of the seed over the body [m] (covers the gaps between checked samples)
    goal_steer_radius_m: nodes this close to the goal (cost-to-go) try exact steering into the goal ball [m]
    shortcut: rewire the solution path through exact steering (always on with ``improve``)
    shortcut_budget: share of the search time spent on the shortcut (at least 50 ms)
    steering: the extension, ``control`` or ``state`` (see :class:`Steering`)
    rewire_k: neighbours re-chosen through steering per new node with ``state`` steering
    improve: after the first seed, keep searching (restarts pruned by the best arrival) and keep the shortest
    improve_fraction: share of the time left spent improving
    max_nodes: most nodes per tree
    wait_bias: probability of a wait (hover) extension per iteration, under moving obstacles only
    wait_s_min: shortest wait, under moving obstacles only [s]
    wait_s_max: longest wait, under moving obstacles only [s]
    time_weight: weight of the arrival time in the state x time index, under moving obstacles only [m/s]
    metric: the state metric's weights (see :class:`StateMetric`)
    guide: the guide path's grid (see :class:`GuideOptions`)

    ``shortcut`` is off by default: on the benchmark it shortened seeds by under 2 % for 40-60 % more time. The
    guided extension is ``RRTPlanner._greedy``; the seed margin matters because the verifier checks every 10 ms.
    """

    goal_bias: float = 0.1
    guide_bias: float = 0.3
    guide_flight_after: int = 400
    greedy_bias: float = 0.7
    greedy_lambda_m: float = 0.5
    k_controls: int = 16
    step_s: float = 0.1
    steps_min: int = 3
    steps_max: int = 10
    clearance_margin_m: float = 0.03
    goal_steer_radius_m: float = 3.0
    shortcut: bool = False
    shortcut_budget: float = 0.5
    steering: Steering = Steering.CONTROL
    rewire_k: int = 6
    improve: bool = False
    improve_fraction: float = 0.5
    max_nodes: int = 200_000
    wait_bias: float = 0.1
    wait_s_min: float = 0.5
    wait_s_max: float = 3.0
    time_weight: float = 0.3
    metric: StateMetric = field(default_factory=StateMetric)
    guide: GuideOptions = field(default_factory=GuideOptions)


RRTOptions = TreeOptions  # the RRT's options are the shared tree options
