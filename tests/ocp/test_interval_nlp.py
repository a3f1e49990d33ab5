"""The interval-mapped NLP (``kinopt.ocp.interval_nlp``): its assembled gradient, Jacobian and Hessian equal
CasADi's own derivatives of the same NLP, and the minimum-time NLP built on it solves as the unrolled one."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import pytest

from kinopt.ocp.interval_nlp import IntervalNLP, Stage, interval_nlp


def _chain(n: int) -> IntervalNLP:
    """A chain NLP: interval k couples variables k and k+1 (neighbouring blocks overlap in the Hessian) and
    a shared variable 0 (in every block); per-interval parameters from p; a final stage on the last variable."""
    v, q, p = ca.SX.sym("v", 3), ca.SX.sym("q", 2), ca.SX.sym("p", 2)
    shared, a, b = v[0], v[1], v[2]
    g = ca.vertcat(
        ca.sin(a * b) + q[0] * shared**2,
        a**2 * b - p[0] * ca.exp(0.3 * b) + q[1],
        shared * a * b,
    )
    ell = p[1] * (b - a) ** 2 + shared * q[0] * a**3
    interval = ca.Function("chain", [v, q, p], [g, ell])
    k = np.arange(n, dtype=np.intp)
    index = np.vstack([np.zeros(n, dtype=np.intp), 1 + k, 2 + k])

    def params(pp: Any) -> Any:
        ramp = ca.DM(np.linspace(0.5, 1.5, n)).T
        return ca.vertcat(pp[0] * ramp, ca.cumsum(ramp.T).T)

    vf, pf = ca.SX.sym("vf", 2), ca.SX.sym("pf", 2)
    final = ca.Function(
        "end", [vf, ca.SX.sym("qf", 0), pf], [ca.vertcat(vf[1] ** 3 - vf[0]), vf[0] * vf[1] ** 2]
    )
    end_index = np.array([[0], [n + 1]], dtype=np.intp)
    return interval_nlp(n + 2, 2, [Stage(interval, index, params), Stage(final, end_index)])


def _reference(nlp: dict[str, Any]) -> tuple[Any, Any, Any]:
    """CasADi's own derivatives of ``nlp`` (MX, differentiated as a whole)."""
    w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
    lam_f, lam_g = ca.MX.sym("lf"), ca.MX.sym("lg", g.shape[0])
    grad = ca.Function("ref_grad", [w, p], [ca.gradient(f, w)])
    jac = ca.Function("ref_jac", [w, p], [ca.jacobian(g, w)])
    hess = ca.Function(
        "ref_hess", [w, p, lam_f, lam_g], [ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), w)[0])]
    )
    return grad, jac, hess


@pytest.mark.parametrize("n", [1, 2, 7])
def test_assembled_derivatives_equal_casadis_own(n: int) -> None:
    built = _chain(n)
    grad_ref, jac_ref, hess_ref = _reference(built.nlp)
    rng = np.random.default_rng(n)
    for _ in range(3):
        w = rng.uniform(-1.5, 1.5, built.n_w)
        p = rng.uniform(0.2, 2.0, 2)
        lf = rng.uniform(0.5, 2.0)
        lg = rng.uniform(-2.0, 2.0, built.n_g)
        f, grad = built.options["grad_f"](w, p)
        g, jac = built.options["jac_g"](w, p)
        hess = built.options["hess_lag"](w, p, lf, lg)
        assert float(f) == pytest.approx(
            float(ca.Function("f", [built.nlp["x"], built.nlp["p"]], [built.nlp["f"]])(w, p))
        )
        np.testing.assert_allclose(
            np.asarray(grad).ravel(), np.asarray(grad_ref(w, p)).ravel(), rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(ca.DM(jac).full(), ca.DM(jac_ref(w, p)).full(), rtol=1e-12, atol=1e-12)
        # Blocks of neighbouring intervals overlap (variables k + 1) and all share variable 0: summed.
        np.testing.assert_allclose(
            ca.DM(hess).full(), ca.DM(hess_ref(w, p, lf, lg)).full(), rtol=1e-12, atol=1e-12
        )
        g_ref = ca.Function("g", [built.nlp["x"], built.nlp["p"]], [built.nlp["g"]])(w, p)
        np.testing.assert_allclose(np.asarray(g).ravel(), np.asarray(g_ref).ravel(), rtol=1e-14)


def test_the_hessian_is_the_upper_triangle_ipopt_reads() -> None:
    built = _chain(5)
    sp = built.options["hess_lag"].sparsity_out(0)
    assert sp.is_triu() and sp.size1() == sp.size2() == built.n_w
    # Variable 0 is in every interval: its row of the upper triangle is full.
    dense = ca.DM(sp, 1).full() != 0
    assert dense[0, :].all()


def test_a_stage_with_a_wrong_variable_count_is_refused() -> None:
    v, q, p = ca.SX.sym("v", 2), ca.SX.sym("q", 0), ca.SX.sym("p", 1)
    fn = ca.Function("bad", [v, q, p], [v[0], v[1]])
    with pytest.raises(ValueError, match="3 local variables"):
        interval_nlp(4, 1, [Stage(fn, np.zeros((3, 2), dtype=np.intp))])


def test_an_nlp_of_the_assembled_derivatives_solves_like_casadis_own() -> None:
    built = _chain(6)
    lbg = np.concatenate([np.tile([-0.5, -1.0, -2.0], 6), [-1.0]])
    ubg = np.concatenate([np.tile([0.5, 1.0, 2.0], 6), [1.0]])
    args = {"x0": np.full(built.n_w, 0.3), "lbx": -1.0, "ubx": 1.0, "lbg": lbg, "ubg": ubg, "p": [1.0, 0.7]}
    quiet = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}}
    mine = ca.nlpsol("mine", "ipopt", built.nlp, {**built.options, **quiet})(**args)
    theirs = ca.nlpsol("theirs", "ipopt", built.nlp, quiet)(**args)
    np.testing.assert_allclose(np.asarray(mine["x"]).ravel(), np.asarray(theirs["x"]).ravel(), atol=1e-7)
    assert float(mine["f"]) == pytest.approx(float(theirs["f"]), abs=1e-9)
