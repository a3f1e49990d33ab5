"""IntervalNLP: an NLP written as small SX functions, each mapped over alike intervals, with exact first and
second derivatives assembled from each function's own.

Why: CasADi differentiates an unrolled SX NLP as a whole, and for this project's shapes that took 0.3 - 10 s per
shape (95 % of it inside ``nlpsol``), in proportion to the intervals and obstacles. Here each :class:`Stage` is
one interval's constraints and objective term, differentiated once (its Jacobian and the Hessian of its
Lagrangian, in SX) and mapped over its intervals; the NLP's Jacobian and Hessian are those mapped blocks placed
by constant index maps (the Hessian's overlapping blocks summed by one sparse product). The build costs what one
interval's derivatives cost; the evaluation is the SX virtual machine over each interval, as fast as the
unrolled graph. A plain MX graph of the same maps builds as fast but evaluates its derivatives 5 - 6 x slower
(measured on the pillar forest: Hessian 0.38 s against 0.065 s over 23 iterations), hence this assembler.

Layout: the variables ``w`` (n_w,) and parameters ``p`` (n_p,) are the NLP's own; each stage maps its local
variables to global indices (``index``: (nv, n), column k the interval k's); ``g`` stacks each stage's rows
interval by interval (stage 0's n intervals first), the objective is the sum of every stage's terms.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from kinopt.core.vehicle import IndexArray


@dataclass(frozen=True)
class Stage:
    """One group of alike intervals.

    ``fn(v (nv, 1), q (nq, 1), p (n_p, 1)) -> (g (ng, 1), l (1, 1))``: an SX function of one interval's local
    variables ``v``, its own parameters ``q`` and the NLP's parameters ``p``: its constraint rows and its term
    of the objective. ``index`` (nv, n): the global index of each local variable in each of the n intervals
    (distinct within a column). ``q``: the per-interval parameters (nq, n) as an MX expression of the NLP's
    parameter symbol (None when nq = 0); they are not differentiated."""

    fn: Any
    index: IndexArray
    q: Callable[[Any], Any] | None = None

    @property
    def intervals(self) -> int:
        return int(self.index.shape[1])

    @property
    def rows(self) -> int:
        """Constraint rows per interval."""
        return int(self.fn.size1_out(0))


@dataclass
class IntervalNLP:
    """The NLP of :func:`interval_nlp`: ``nlp`` for ``casadi.nlpsol`` ({x, p, f, g}, MX) and ``options``, the
    solver options that supply its assembled derivatives (``grad_f``, ``jac_g``, ``hess_lag``)."""

    nlp: dict[str, Any]
    options: dict[str, Any]
    n_w: int
    n_g: int


def _local_functions(fn: Any) -> tuple[Any, Any, Any, Any, Any]:
    """One interval's g and l apart (so that evaluating either skips the other), the gradient of l, the
    Jacobian of g and the Hessian of its Lagrangian: SX functions of (v, q, p), the last of
    (v, q, p, lam_f, lam_g)."""
    v = ca.SX.sym("v", fn.size1_in(0))
    q = ca.SX.sym("q", fn.size1_in(1))
    p = ca.SX.sym("p", fn.size1_in(2))
    g, ell = fn(v, q, p)
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", int(g.shape[0]))
    grad = ca.gradient(ell, v)
    jac = ca.jacobian(g, v)
    hess = ca.hessian(lam_f * ell + ca.dot(lam_g, g), v)[0]
    name = fn.name()
    return (
        ca.Function(f"{name}_g", [v, q, p], [g]),
        ca.Function(f"{name}_l", [v, q, p], [ell]),
        ca.Function(f"{name}_grad", [v, q, p], [ell, grad]),
        ca.Function(f"{name}_jac", [v, q, p], [g, jac]),
        ca.Function(f"{name}_hess", [v, q, p, lam_f, lam_g], [hess]),
    )


def _nonzeros(m: Any) -> Any:
    """The nonzeros of an MX matrix as a dense column, in its (column-major) order."""
    return ca.vec(m.nz[0 : m.nnz()]) if m.nnz() else ca.MX(0, 1)


def _triplet(m: Any) -> tuple[IndexArray, IndexArray]:
    """Row and column of each nonzero of ``m``, in its nonzero order."""
    r, c = m.sparsity().get_triplet()
    return np.asarray(r, dtype=np.intp), np.asarray(c, dtype=np.intp)


def interval_nlp(n_w: int, n_p: int, stages: list[Stage]) -> IntervalNLP:
    """Assemble the NLP of ``stages`` over ``n_w`` variables and ``n_p`` parameters (module docstring)."""
    w = ca.MX.sym("w", n_w)
    p = ca.MX.sym("p", n_p)
    n_g = sum(s.rows * s.intervals for s in stages)
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", n_g)

    g_parts: list[Any] = []
    f_terms: list[Any] = []
    g_with_jac: list[Any] = []  # g again, from the Jacobian's evaluation (one pass for both)
    f_with_grad: list[Any] = []
    grad_nz: list[Any] = []
    jac_nz: list[Any] = []
    hess_nz: list[Any] = []
    grad_at: list[IndexArray] = []  # global variable of each local gradient entry
    jac_rows: list[IndexArray] = []
    jac_cols: list[IndexArray] = []
    hess_rows: list[IndexArray] = []
    hess_cols: list[IndexArray] = []
    hess_keep: list[IndexArray] = []  # which local Hessian nonzeros fall in the global upper triangle
    hess_offset = 0
    row0 = 0
    for stage in stages:
        index = np.asarray(stage.index, dtype=np.intp)
        nv, n = index.shape
        if int(stage.fn.size1_in(0)) != nv:
            raise ValueError(
                f"stage {stage.fn.name()}: {nv} local variables, its function takes {stage.fn.size1_in(0)}"
            )
        if n == 0:
            continue
        V = ca.reshape(w[index.ravel(order="F").tolist()], nv, n)
        nq = int(stage.fn.size1_in(1))
        Q = stage.q(p) if stage.q is not None else ca.MX(nq, n)
        ng = stage.rows
        LAM = ca.reshape(lam_g[row0 : row0 + ng * n], ng, n) if ng else ca.MX(0, n)
        fg, fl, fgrad, fjac, fhess = _local_functions(stage.fn)
        g_parts.append(ca.vec(fg.map(n)(V, Q, p)))
        f_terms.append(ca.sum2(fl.map(n)(V, Q, p)))

        # Positions come from each mapped output's own sparsity (blocks side by side, one per interval):
        # column c of a block row is local variable c % nv of interval c // nv.
        L2, GR = fgrad.map(n)(V, Q, p)
        f_with_grad.append(ca.sum2(L2))
        grad_nz.append(_nonzeros(GR))
        gr, gc = _triplet(GR)
        grad_at.append(index[gr, gc])

        G2, JA = fjac.map(n)(V, Q, p)
        g_with_jac.append(ca.vec(G2))
        jac_nz.append(_nonzeros(JA))
        jr, jc = _triplet(JA)
        jac_rows.append(row0 + (jc // nv) * ng + jr)
        jac_cols.append(index[jc % nv, jc // nv])

        HE = fhess.map(n)(V, Q, p, lam_f, LAM)
        hess_nz.append(_nonzeros(HE))
        hr, hc = _triplet(HE)
        gi = index[hr, hc // nv]
        gj = index[hc % nv, hc // nv]
        keep = gi <= gj
        hess_rows.append(gi[keep])
        hess_cols.append(gj[keep])
        hess_keep.append(hess_offset + np.flatnonzero(keep))
        hess_offset += HE.nnz()
        row0 += ng * n

    g = ca.vertcat(*g_parts) if g_parts else ca.MX(0, 1)
    f = sum(f_terms[1:], f_terms[0]) if f_terms else ca.MX(0)

    # Gradient: local entries scattered (summed) into the dense gradient.
    at = np.concatenate(grad_at) if grad_at else np.zeros(0, dtype=np.intp)
    scatter = ca.DM(ca.Sparsity.triplet(n_w, len(at), at.tolist(), list(range(len(at)))), 1.0)
    grad = ca.densify(ca.mtimes(scatter, ca.vertcat(*grad_nz))) if len(at) else ca.MX(n_w, 1)

    # Jacobian: every local nonzero is one global nonzero (rows are the stage's own); reorder to the global
    # column-major order.
    rows = np.concatenate(jac_rows) if jac_rows else np.zeros(0, dtype=np.intp)
    cols = np.concatenate(jac_cols) if jac_cols else np.zeros(0, dtype=np.intp)
    order = np.argsort(cols * max(n_g, 1) + rows, kind="stable")
    jsp_global = ca.Sparsity.triplet(n_g, n_w, rows[order].tolist(), cols[order].tolist())
    if jsp_global.nnz() != len(rows):
        raise ValueError("two stages write the same constraint row and variable")
    jac = ca.MX(jsp_global, ca.vertcat(*jac_nz)[order.tolist()]) if len(rows) else ca.MX(n_g, n_w)

    # Hessian: the upper triangle; blocks of neighbouring intervals overlap and are summed.
    hi = np.concatenate(hess_rows) if hess_rows else np.zeros(0, dtype=np.intp)
    hj = np.concatenate(hess_cols) if hess_cols else np.zeros(0, dtype=np.intp)
    src = np.concatenate(hess_keep) if hess_keep else np.zeros(0, dtype=np.intp)
    key = hj * n_w + hi
    uniq, slot = np.unique(key, return_inverse=True)
    hsp_global = ca.Sparsity.triplet(n_w, n_w, (uniq % n_w).tolist(), (uniq // n_w).tolist())
    if len(uniq):
        sum_map = ca.DM(ca.Sparsity.triplet(len(uniq), hess_offset, slot.tolist(), src.tolist()), 1.0)
        hess = ca.MX(hsp_global, ca.mtimes(sum_map, ca.vertcat(*hess_nz)))
    else:
        hess = ca.MX(hsp_global)

    g2 = ca.vertcat(*g_with_jac) if g_with_jac else ca.MX(0, 1)
    f2 = sum(f_with_grad[1:], f_with_grad[0]) if f_with_grad else ca.MX(0)
    options = {
        "grad_f": ca.Function("nlp_grad_f", [w, p], [f2, grad]),
        "jac_g": ca.Function("nlp_jac_g", [w, p], [g2, jac]),
        "hess_lag": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess]),
    }
    return IntervalNLP({"x": w, "p": p, "f": f, "g": g}, options, n_w, n_g)
