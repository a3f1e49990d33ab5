"""The distance field of a scene's meshes and clouds in the NLP: a CasADi quadratic B-spline of the field's
coefficients (``core.geometry.sdf``), one row per checked point and body sphere.

The row is ``s(p) - (required + e) >= 0`` with ``e`` the field's bound on how far the spline may exceed the
true distance (``DistanceField.error_bound_m``, a parameter per body sphere): a satisfied row is truly
``required`` clear. The spline is an MX function embedded in the SX graphs of ``ocp.collocation`` as a call
(``never_inline``: CasADi's B-spline node has no SX form), mapped over the points; its coefficients are
constants of the NLP, which is therefore cached per field (digest), as the field is per assets, pose and step.
"""

from __future__ import annotations

import threading
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.geometry.sdf import DistanceField, cached_field, cap_for, distance_field
from kinopt.core.problem import PlanningProblem
from kinopt.core.termination import Termination

_FUNCTIONS: dict[str, Any] = {}
_LOCK = threading.Lock()
# The first NLP built on a field also derives the spline (its gradient's and Hessian's coefficient grids, kept
# in the function's cache): about 2.5 us a coefficient on this machine (4.3 s for 1.76 million), against 0.02 s
# for every later NLP on the same function. Learned per process from the first such build.
_DERIVE_S_PER_COEFFICIENT = [2.5e-6]
_DERIVED: set[str] = set()


def derive_cost_s(digest: str) -> float:
    """The one-time cost [s] of deriving the field ``digest``'s spline in the next NLP built on it: 0 once an
    NLP was built on its (cached) function, or without a field."""
    if not digest:
        return 0.0
    with _LOCK:
        if digest in _DERIVED and digest in _FUNCTIONS:
            return 0.0
    field = cached_field(digest)
    return 0.0 if field is None else _DERIVE_S_PER_COEFFICIENT[0] * float(np.size(field.coefficients))


def note_built(digest: str, derive_s: float) -> None:
    """An NLP on field ``digest`` was built; ``derive_s``: the part of its build time [s] beyond the NLP's own
    (its first on this function: the spline's derivation, from which the rate is learned)."""
    if not digest:
        return
    field = cached_field(digest)
    with _LOCK:
        first = digest not in _DERIVED
        _DERIVED.add(digest)
    if first and field is not None and np.size(field.coefficients) > 0 and derive_s > 0.0:
        _DERIVE_S_PER_COEFFICIENT[0] = derive_s / float(np.size(field.coefficients))


def field_function(field: DistanceField) -> Any:
    """``sdf(p)`` for p (3, 1) [m]: the field's spline (cached per field digest)."""
    with _LOCK:
        hit = _FUNCTIONS.get(field.digest)
        if hit is not None:
            return hit
    # Coefficient i sits at origin + step * i (its Greville abscissa): in the spline's own coordinate
    # u = (p - origin) / step the uniform knots are at j - 3/2 (quadratic: n + 3 knots for n coefficients).
    knots = [list(np.arange(n + 3, dtype=float) - 1.5) for n in field.shape]
    coeffs = ca.DM(np.asarray(field.coefficients).ravel(order="F"))  # CasADi: first index fastest
    u = ca.MX.sym("u", 3)
    spline = ca.Function("field_spline", [u], [ca.bspline(u, coeffs, knots, [2, 2, 2], 1, {})])
    p = ca.MX.sym("p", 3)
    scaled = (p - ca.DM(field.origin)) / field.step_m
    fn = ca.Function(f"sdf_{field.digest[:8]}", [p], [spline(scaled)], {"never_inline": True})
    with _LOCK:
        _FUNCTIONS[field.digest] = fn
        while len(_FUNCTIONS) > 8:
            oldest = next(iter(_FUNCTIONS))
            del _FUNCTIONS[oldest]
            _DERIVED.discard(oldest)  # a new function derives its spline again
    return fn


def scene_field(
    problem: PlanningProblem, step_m: float, margin_m: float, termination: Termination | None = None
) -> DistanceField | None:
    """The distance field of the problem's meshes and clouds (None without any), built once per assets,
    pose, step and cap and cached; the cap from the body's largest required clearance (sphere radius plus
    ``margin_m``). A build that ``termination`` stops raises ``PlanningStopped`` and keeps nothing."""
    required = float(np.max(problem.vehicle.body.radii_array)) + margin_m
    stop = None if termination is None else termination.should_stop
    return distance_field(problem.scene, step_m, cap_for(required, step_m), stop)


def field_symbols(digest: str, n_sph: int) -> tuple[Any, Any]:
    """For an NLP keyed by a field ``digest`` ("" without one): the spline function (None without) and the
    SX parameter of its error bound per body sphere (size 0 without)."""
    extra = ca.SX.sym("field_extra", n_sph if digest else 0)
    if not digest:
        return None, extra
    field = cached_field(digest)
    if field is None:
        raise RuntimeError("the distance field of this NLP is no longer cached")
    return field_function(field), extra


def field_parameters(field: DistanceField | None, required: Any) -> list[float]:
    """The error-bound parameters (one per body sphere's required clearance [m]; empty without a field)."""
    return [] if field is None else [field.error_bound_m(float(r)) for r in required]


def field_rows(fn: Any, p: Any, need: Any) -> Any:
    """Row (1, M) >= 0 when each of the points p (3, M) is at least ``need`` (the required distance plus the
    error bound) [m] from the field's assets."""
    m = int(p.shape[1])
    return fn.map(m)(p) - need
