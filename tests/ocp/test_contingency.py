"""The switched-dynamics contingency plan for a rope plane."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from kinopt.core.geometry.scene import Room, RopePlane, Scene
from kinopt.core.problem import GoalRegion, PlanningProblem
from kinopt.core.status import PlanStatus
from kinopt.core.vehicle import BrokenMotor, Vehicle
from kinopt.core.verify import Verifier
from kinopt.ocp import contingency
from kinopt.ocp.contingency import (
    ContingencyOCP,
    ContingencyPlan,
    crossing_count,
    first_crossing_time,
)
from kinopt.ocp.options import (
    BranchWarmStart,
    ContingencyMethod,
    ContingencyMode,
    ContingencyOptions,
    OCPOptions,
)
from kinopt.planning.contingency import contingency_stage, sampler_seeds
from kinopt.planning.options import PlanOptions
from kinopt.planning.pipeline import plan
from kinopt.planning.recovery import recover
from tests.conftest import assert_verified


def rope_problem(vehicle: Vehicle | None = None) -> PlanningProblem:
    scene = Scene(Room((0, 0, 0), (10, 6, 3)), (), RopePlane((5.0, 0.0), (5.0, 6.0)))
    return PlanningProblem(
        scene, (1.0, 3.0, 1.5, 0, 0, 0), GoalRegion((9.0, 3.0, 1.5), 0.3), vehicle or Vehicle()
    )


@pytest.fixture(scope="module")
def plain():
    pb = rope_problem()
    res = plan(pb, PlanOptions(seed=0, budget_s=30, seed_budget_after_ocp_s=0.5))
    assert res.status is PlanStatus.OPTIMAL and res.contingency is None
    return pb, res.trajectory


def _verified_plan(plain, staged: bool) -> ContingencyPlan:
    """The nominal-mode plan from the plain plan, by the coupled NLP or the staged solve; verified."""
    pb, traj = plain
    ocp = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions())
    c = ocp.solve_staged(traj) if staged else ocp.solve(traj)
    assert c.verified, c.reason
    return c


@pytest.fixture(scope="module")
def nominal(plain) -> ContingencyPlan:
    return _verified_plan(plain, staged=False)


def test_branches_start_exactly_at_the_crossing_state_on_the_plane(plain, nominal):
    pb, _ = plain
    xc = np.asarray(nominal.crossing_state)
    assert abs(pb.scene.rope_plane.side(xc)) < 1e-6
    assert abs(xc[5]) <= pb.vehicle.speed_max(1) + 1e-9
    for b in nominal.branches:
        np.testing.assert_array_equal(b.trajectory.states[0], xc)
        assert b.arrival_s == pytest.approx(nominal.crossing_time_s + b.duration_s)
    # The nominal trajectory passes through the crossing state at the crossing time, and crosses once.
    k = int(np.argmin(np.abs(nominal.nominal.times - nominal.crossing_time_s)))
    np.testing.assert_allclose(nominal.nominal.states[k], xc, atol=1e-12)
    assert nominal.crossings == 1


def test_broken_branches_respect_the_reduced_speed_and_carry_the_yaw_bias(plain, nominal):
    pb, _ = plain
    verifier = Verifier(pb)
    for sign in (1, -1):
        b = nominal.branch(sign)
        assert b.certificate.passed and b.certificate.sign == sign
        flown = verifier.fly(b.trajectory, start=b.trajectory.states[0])
        assert np.max(np.abs(flown.states[:, 5])) <= 0.6 + 1e-6
        # psi' = omega + s * eps: integrate omega alone and compare with the yaw actually flown.
        omega = b.trajectory.control_at(flown.times)[:, 0]
        integral = np.concatenate([[0.0], np.cumsum(0.5 * (omega[1:] + omega[:-1]) * np.diff(flown.times))])
        drift = (flown.states[-1, 3] - flown.states[0, 3]) - integral[-1]
        assert drift == pytest.approx(sign * 0.2 * b.duration_s, abs=1e-3)


def test_without_a_motor_penalty_the_three_branches_coincide():
    veh = Vehicle(broken=BrokenMotor(kappa=1.0, eps_psi=0.0))
    pb = rope_problem(veh)
    base = plan(pb, PlanOptions(seed=0, budget_s=30, seed_budget_after_ocp_s=0.5)).trajectory
    c = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.WORST_CASE), OCPOptions()).solve(base)
    assert c.verified, c.reason
    arrivals = [b.arrival_s for b in c.branches]
    assert max(arrivals) - min(arrivals) < 1e-3
    ref = c.branches[0].trajectory.states
    for b in c.branches[1:]:
        np.testing.assert_allclose(b.trajectory.states[:, :3], ref[:, :3], atol=5e-3)
    # And nothing is lost against the plain plan.
    assert c.price_of_robustness_s == pytest.approx(0.0, abs=0.02)


def test_the_plain_plan_is_unrecoverable_where_the_contingency_plan_is_not(plain, nominal):
    """The plain plan crosses at full speed: after a strike its state already breaks the broken speed bound."""
    pb, traj = plain
    flown = Verifier(pb).fly(traj)
    tc = first_crossing_time(pb.scene.rope_plane, flown.times, flown.states)
    v_cross = traj.state_at(np.array([tc]))[0, 5]
    assert v_cross > pb.vehicle.speed_max(1) + 0.2
    assert all(b.certificate.passed for b in nominal.branches)
    assert nominal.price_of_robustness_s > 0.0


def test_modes_trade_nominal_time_against_the_worst_case(plain, nominal):
    pb, traj = plain
    worst = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.WORST_CASE), OCPOptions()).solve(traj)
    assert worst.verified, worst.reason
    assert max(b.arrival_s for b in worst.branches) <= max(b.arrival_s for b in nominal.branches) + 1e-2
    assert nominal.branch(0).arrival_s <= worst.branch(0).arrival_s + 1e-2


def test_strike_recovery_returns_the_stored_branch_or_resolves(plain, nominal):
    pb, _ = plain
    for sign in (1, -1):
        rec = recover(pb, nominal, sign)
        assert rec.source == "stored" and rec.trajectory is nominal.branch(sign).trajectory
    # A measured state 10 cm off the plan, a little after the crossing.
    x = np.asarray(nominal.crossing_state).copy()
    x[0] += 0.2
    x[1] += 0.1
    rec = recover(pb, nominal, -1, measured_state=x, measured_time_s=nominal.crossing_time_s + 0.3)
    assert rec.source == "resolved", rec.solver_status
    np.testing.assert_array_equal(rec.trajectory.states[0], x)
    assert rec.certificate.passed, rec.certificate.reason
    assert rec.trajectory.sign == -1
    with pytest.raises(ValueError):
        recover(pb, nominal, 0)


def test_pipeline_returns_the_contingency_plan_with_its_branches():
    pb = rope_problem()
    opts = PlanOptions(
        seed=1,
        budget_s=60,
        seed_budget_after_ocp_s=0.5,
        contingency=ContingencyOptions(ContingencyMode.EXPECTED, 0.3),
    )
    res = plan(pb, opts)
    assert res.status is PlanStatus.OPTIMAL, res.reason
    assert res.contingency is not None and res.contingency.verified
    assert res.trajectory is res.contingency.nominal
    assert_verified(pb, res.trajectory)
    assert crossing_count(pb.scene.rope_plane, Verifier(pb).fly(res.trajectory).states) == 1
    assert {b.name for b in res.contingency.branches} == {"intact", "plus", "minus"}
    same_side = dataclasses.replace(pb, goal=GoalRegion((3.0, 3.0, 1.5), 0.3))
    plain_res = plan(same_side, opts)
    assert plain_res.status is PlanStatus.OPTIMAL and plain_res.contingency is None


def test_branches_can_start_from_given_sampler_seeds_under_broken_dynamics(plain):
    pb, traj = plain
    # Sampling under the broken dynamics from the crossing takes 0.02 - 0.1 s a sign here (the steering cancels
    # the yaw drift): the budget only keeps a loaded machine from deciding the outcome.
    opts = ContingencyOptions(ContingencyMode.NOMINAL, branch_warm_start="sampler", sampler_budget_s=30.0)
    assert opts.branch_warm_start is BranchWarmStart.SAMPLER  # names become enums
    ocp = ContingencyOCP(pb, opts, OCPOptions())
    tc, xc = ocp.branch_start(traj)
    assert abs(pb.scene.rope_plane.side(xc)) < 1e-6 and abs(xc[5]) <= pb.vehicle.speed_max(1) + 1e-12
    # Where the NLP's warm start crosses: the plain plan slowed to the broken bound crosses later than it.
    assert tc > ocp._crossing(traj, Verifier(pb))[0] + 0.1
    seeds = sampler_seeds(ocp, traj, seed=0)
    assert set(seeds) == {1, -1}
    for sign, seed in seeds.items():
        assert seed.sign == sign
        np.testing.assert_allclose(seed.states[0], xc)
        # The seed follows the broken dynamics: the verifier, flying it with its sign, accepts it.
        sub = PlanningProblem(pb.scene, tuple(xc), pb.goal, pb.vehicle)
        cert = Verifier(sub).verify(seed)
        assert cert.passed, cert.reason
    c = ocp.solve(traj, branch_warm_starts=seeds)
    assert c.verified, c.reason
    assert all(b.certificate.passed for b in c.branches)


def test_the_warm_start_is_slowed_to_cross_at_the_broken_bound(plain):
    """The plain plan crosses at up to v_max and the NLP's crossing bound is kappa * v_max: split as it is, the
    warm start starts infeasible there. Slowed along its own path (braking to the bound at accel_max and
    accelerating after it), it crosses at the bound and still flies as planned (a time-scaling)."""
    pb, traj = plain
    ocp = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions())
    verifier = Verifier(pb)
    tc_plain, xc_plain = ocp._crossing(traj, verifier)
    assert xc_plain[5] > 0.9  # the plain plan crosses fast: the case this is for
    slowed, tc = ocp._slowed_to_cross(traj, tc_plain)
    xc = slowed.state_at(np.array([tc]))[0]
    assert abs(pb.scene.rope_plane.side(xc)) < 1e-3
    assert abs(xc[5]) <= pb.vehicle.speed_max(1) + 0.01
    assert np.max(np.abs(slowed.controls[:, 2])) <= pb.vehicle.bounds.accel_max * 1.01
    # The same path, later: every position of the slowed plan is one of the plain plan's.
    dense = traj.state_at(np.linspace(0.0, traj.duration, 4001))[:, :3]
    gaps = np.min(np.linalg.norm(slowed.states[:, None, :3] - dense[None], axis=2), axis=1)
    assert np.max(gaps) < 0.01 and slowed.duration > traj.duration + 0.2
    flown = verifier.fly(slowed)
    drift = np.linalg.norm(flown.states[:, :3] - slowed.state_at(flown.times)[:, :3], axis=1)
    assert np.max(drift) < 0.05


@pytest.mark.parametrize("sign", [1, -1])
def test_the_broken_warm_start_flies_its_path_under_the_broken_dynamics(plain, sign):
    """The ``plain`` branch warm start (the default): the slowed plan after the crossing at kappa * v_max with
    the yaw drift taken out of its turn rate, so that flown under the broken dynamics it stays on its path."""
    pb, traj = plain
    ocp = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions())
    assert ocp.options.branch_warm_start is BranchWarmStart.PLAIN
    slowed, tc = ocp._slowed_to_cross(traj, ocp._crossing(traj, Verifier(pb))[0])
    rest = ocp._slowed_remainder(slowed, tc, sign)
    assert rest.sign == sign and rest.times[0] == 0.0
    np.testing.assert_allclose(rest.states[0, :3], slowed.state_at(np.array([tc]))[0, :3], atol=1e-9)
    assert np.max(np.abs(rest.states[:, 5])) <= pb.vehicle.speed_max(1) + 1e-9
    flown = Verifier(pb).fly(rest, start=rest.states[0])
    off = np.linalg.norm(flown.states[:, :3] - rest.state_at(flown.times)[:, :3], axis=1)
    assert np.max(off) < 0.05
    assert np.linalg.norm(rest.states[-1, :3] - pb.goal.center_array) <= pb.goal.radius


def test_the_crossings_guide_is_built_only_for_a_branch_that_starts_from_it(plain, monkeypatch):
    """The guide from the crossing costs a grid search and its smoothing (50 - 80 ms in clutter, the largest part
    of the contingency stage's own work there): with the default ``plain`` branch warm start it is not built,
    and the broken branches' bounds template is the longer of their warm starts."""
    pb, traj = plain
    verifier = Verifier(pb)
    built: list[float] = []
    real = ContingencyOCP._guide

    def counted(self, *args):
        guide = real(self, *args)
        built.append(guide.duration)
        return guide

    monkeypatch.setattr(ContingencyOCP, "_guide", counted)
    ocp = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions())
    warm = ocp._warm_start(traj, verifier, {})
    assert built == []
    assert warm.template.duration == max(w[2] for w in warm.broken.values())
    np.testing.assert_allclose(warm.template.states[0, :3], warm.xc[:3], atol=1e-9)
    guided = ContingencyOCP(
        pb, ContingencyOptions(ContingencyMode.NOMINAL, branch_warm_start="guide"), OCPOptions()
    )
    warm = guided._warm_start(traj, verifier, {})
    assert len(built) == 1  # one guide serves both signs
    assert warm.template.duration == built[0] == warm.broken[1][2] == warm.broken[-1][2]
    c = guided.solve(traj)
    assert c.verified, c.reason


def test_an_unweighted_epigraph_variable_is_fixed_and_a_weighted_one_free(plain):
    """With no weight on the latest arrival (nominal, expected) the epigraph variable is free above and the
    barrier chases it to infinity; it is fixed where its rows cannot bind. The worst case keeps it free,
    started at the warm start's latest arrival."""
    pb, traj = plain
    verifier = Verifier(pb)
    for mode in (ContingencyMode.NOMINAL, ContingencyMode.EXPECTED, ContingencyMode.WORST_CASE):
        ocp = ContingencyOCP(pb, ContingencyOptions(mode, 0.2), OCPOptions())
        warm = ocp._warm_start(traj, verifier, {})
        limits = ocp._limits(warm)
        lbx, ubx, w0 = ocp._variables(warm, limits, False)
        latest = warm.tc + max(warm.intact_s, *(w[2] for w in warm.broken.values()))
        if mode is ContingencyMode.WORST_CASE:
            assert (lbx[-1], ubx[-1]) == (0.0, np.inf) and w0[-1] == pytest.approx(latest)
        else:
            # At least T0's and a branch's upper bounds together: z >= T0 + T_b never binds.
            t_max_b = np.max(ubx[1 + 9 * (warm.n0 + 1) :: 1 + 9 * warm.nb][:3])
            assert lbx[-1] == ubx[-1] == w0[-1] >= ubx[0] + t_max_b - 1e-9


def test_the_contingency_nlps_midpoints_are_lifted_onto_each_phases_interpolant():
    """With static obstacles every phase's midpoint positions are variables of their own, before the epigraph
    variable: three equality rows per interval, zero at the warm start (its midpoints on each phase's Hermite
    interpolant), and moving the midpoints moves exactly those rows. Without obstacles nothing is lifted."""
    from kinopt.core.geometry.scene import Cylinder
    from kinopt.ocp import contingency

    base = rope_problem()
    pb = dataclasses.replace(
        base, scene=dataclasses.replace(base.scene, obstacles=(Cylinder((7.0, 1.0), 0.3, 0.0, 3.0),))
    )
    res = plan(pb, PlanOptions(seed=0, budget_s=30, starts=("guide",), seed_budget_after_ocp_s=0.0))
    assert res.status is PlanStatus.OPTIMAL and res.trajectory is not None, res.reason
    ocp = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions())
    warm = ocp._warm_start(res.trajectory, Verifier(pb), {})
    limits = ocp._limits(warm)
    key = contingency._Key(warm.n0, warm.nb, (0, 0, 1), pb.vehicle.body, 100, 1e-6)
    assert key.lifted and not dataclasses.replace(key, counts=(0, 0, 0)).lifted
    built, _ = contingency._get(key)
    lbx, ubx, w0 = ocp._variables(warm, limits, True)
    assert len(w0) == built.n_w
    lbg, ubg = contingency._constraint_limits(built, limits)
    p = ocp._parameters(warm, limits, contingency.moving_shape(pb.scene), None)
    g_fn = built.solver.get_function("nlp_g")
    rows = built.midpoint_rows
    intervals = warm.n0 + 3 * warm.nb
    assert len(rows) == 3 * intervals
    assert np.all(lbg[rows] == 0.0) and np.all(ubg[rows] == 0.0)
    g0 = np.asarray(g_fn(w0, p)).ravel()
    assert np.max(np.abs(g0[rows])) < 1e-9
    w = w0.copy()
    block = slice(len(w) - 1 - 3 * intervals, len(w) - 1)  # every midpoint position, phase by phase
    w[block] += np.tile([0.1, -0.2, 0.0], intervals)
    g = np.asarray(g_fn(w, p)).ravel()
    np.testing.assert_allclose(g[rows] - g0[rows], np.tile([0.1, -0.2, 0.0], intervals), atol=1e-12)
    unlifted, _ = contingency._get(dataclasses.replace(key, counts=(0, 0, 0)))
    assert len(unlifted.midpoint_rows) == 0 and unlifted.n_w == built.n_w - 3 * intervals


# --- The staged solve (ContingencyMethod.STAGED, the default) ---------------------------------------------------


@pytest.fixture(scope="module")
def staged(plain) -> ContingencyPlan:
    return _verified_plan(plain, staged=True)


def test_the_staged_nominal_pays_the_closed_form_price_of_crossing_at_the_broken_bound(plain, staged):
    """On the straight line the plain plan cruises at v_max through the plane; braking to kappa v_max before it
    and accelerating after it at a costs (V - v)^2 / (a V) = 0.4^2 / 0.5 = 0.32 s, and nothing else changes."""
    pb, traj = plain
    V, v, a = pb.vehicle.bounds.speed_max, pb.vehicle.speed_max(1), pb.vehicle.bounds.accel_max
    assert staged.method is ContingencyMethod.STAGED
    # Plus the retiming's rounded corner: it aims 6 mm/s under the bound so that the flight does not exceed it
    # (about 15 ms).
    price = (V - v) ** 2 / (a * V)
    assert price <= staged.price_of_robustness_s <= price + 0.02
    assert staged.nominal.duration == pytest.approx(traj.duration + staged.price_of_robustness_s, abs=1e-9)
    # It crosses once, on the plane, at the broken bound as flown (not above it, and not needlessly below).
    xc = np.asarray(staged.crossing_state)
    assert staged.crossings == 1
    assert abs(pb.scene.rope_plane.side(xc)) < 1e-6
    assert v - 0.01 <= abs(xc[5]) <= v
    flown = Verifier(pb).fly(staged.nominal)
    np.testing.assert_allclose(
        [np.interp(staged.crossing_time_s, flown.times, flown.states[:, i]) for i in range(6)], xc, atol=1e-9
    )
    for b in staged.branches:
        np.testing.assert_array_equal(b.trajectory.states[0], xc)
        assert b.certificate.passed, b.certificate.reason


def test_the_staged_broken_branches_keep_their_warm_start_near_the_straight_bound(plain, staged):
    """The open scene: each broken branch is the nominal's path after the crossing at 0.6 m/s, within 2 % of the
    straight-line bound from the crossing state, so no NLP runs; both arrive at the same time (the drift is
    cancelled by the yaw rate, on either sign)."""
    pb, _ = plain
    assert staged.iterations == 0
    assert "warm start kept" in staged.solver_status
    xc = np.asarray(staged.crossing_state)
    length = float(np.linalg.norm(pb.goal.center_array - xc[:3])) - pb.goal.radius
    for sign in (1, -1):
        b = staged.branch(sign)
        assert b.duration_s == pytest.approx(length / 0.6, rel=0.02)
        assert b.duration_s >= length / 0.6 - 1e-9
    assert staged.branch(1).arrival_s == pytest.approx(staged.branch(-1).arrival_s, abs=1e-9)


def test_the_staged_plan_is_no_later_than_the_coupled_nlp(plain, staged, nominal):
    """The staged nominal brakes exactly at the acceleration bound along the plain path; the coupled NLP's 20
    intervals a phase cannot, and it also weighs the broken branches: it arrives later (0.09 s here)."""
    assert nominal.method is ContingencyMethod.COUPLED
    assert staged.nominal.duration < nominal.nominal.duration - 0.05
    for sign in (1, -1):
        assert staged.branch(sign).arrival_s <= nominal.branch(sign).arrival_s + 1e-3


def test_a_staged_branch_whose_warm_start_is_not_close_enough_is_solved_from_the_crossing(plain, staged):
    """With no gap allowed the branch NLPs run (``ocp.recovery`` from the crossing state) and keep the faster
    verified of NLP and warm start."""
    pb, traj = plain
    opts = ContingencyOptions(ContingencyMode.NOMINAL, branch_skip_gap=0.0)
    c = ContingencyOCP(pb, opts, OCPOptions()).solve_staged(traj)
    assert c.verified, c.reason
    assert c.iterations > 0 and c.solver_status.count("NLP") == 2
    for sign in (1, -1):
        assert c.branch(sign).duration_s <= staged.branch(sign).duration_s + 1e-9
        assert c.branch(sign).duration_s == pytest.approx(staged.branch(sign).duration_s, rel=0.02)
    np.testing.assert_array_equal(c.crossing_state, staged.crossing_state)


def test_a_staged_nominal_flown_above_the_broken_bound_is_not_verified(plain, monkeypatch):
    """One retiming aimed at the bound itself crosses 8.6 mm/s above it as flown (the rounded corner of the
    speed cap): the plan says so and is not verified; corrected by what they exceeded, later ones are."""
    pb, traj = plain
    monkeypatch.setattr(contingency, "CORNER_AIM", 0.0)
    monkeypatch.setattr(contingency, "CROSSING_SPEED_ROUNDS", 1)
    ocp = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions())
    c = ocp.solve_staged(traj)
    assert not c.verified
    assert "above the broken bound" in c.reason
    assert 0.6 < c.crossing_state[5] < 0.61
    monkeypatch.setattr(contingency, "CROSSING_SPEED_ROUNDS", 3)
    c = ocp.solve_staged(traj)
    assert c.verified, c.reason
    assert 0.599 < c.crossing_state[5] <= 0.6


def test_the_stage_falls_back_to_the_coupled_nlp_when_the_staged_plan_fails(plain, monkeypatch):
    pb, traj = plain
    monkeypatch.setattr(contingency, "CORNER_AIM", 0.0)  # the staged plan fails, as above
    monkeypatch.setattr(contingency, "CROSSING_SPEED_ROUNDS", 1)
    opts = PlanOptions(seed=0, budget_s=30, contingency=ContingencyOptions(ContingencyMode.NOMINAL))
    rec = contingency_stage(pb, opts, traj, time.perf_counter(), None, None)
    assert rec.plan is not None and rec.plan.verified, rec.plan
    assert rec.plan.method is ContingencyMethod.COUPLED and rec.attempts == 2
    # The answer says why the staged plan was not taken; its reason is the coupled plan's (none: verified).
    assert rec.plan.solver_status.startswith("staged not verified (the nominal crosses at 0.60")
    assert "above the broken bound" in rec.plan.solver_status and rec.plan.reason == ""
    # Asked for the coupled NLP, the stage solves it once.
    coupled = dataclasses.replace(opts, contingency=ContingencyOptions("nominal", method="coupled"))
    rec = contingency_stage(pb, coupled, traj, time.perf_counter(), None, None)
    assert rec.plan is not None and rec.plan.method is ContingencyMethod.COUPLED and rec.attempts == 1


def test_the_staged_plan_is_the_same_in_every_mode(plain, staged):
    """Along the plain path, crossing at the broken bound is what every mode's objective wants (the nominal
    brakes least, the broken branches start fastest), and each branch is minimum-time from there."""
    pb, traj = plain
    for mode in (ContingencyMode.WORST_CASE, ContingencyMode.EXPECTED):
        c = ContingencyOCP(pb, ContingencyOptions(mode, 0.2), OCPOptions()).solve_staged(traj)
        assert c.mode is mode and c.verified
        assert [b.arrival_s for b in c.branches] == [b.arrival_s for b in staged.branches]


def test_a_staged_plan_that_lands_keeps_its_intact_branch_as_the_nominal_flies_it():
    """Landing (final speed 0): the intact branch is the nominal after the crossing, re-flown from the crossing
    state, which is the nominal's re-flight at a knot placed at the crossing: the two flights end in the same
    state (interpolated between two 10 ms samples, the branch's flight ended 1e-4 m/s over the landing bound
    where the nominal's did not). The retimed nominal itself may miss the 1e-6 m/s landing tolerance (its
    acceleration is the new speed's central difference): then the coupled NLP answers, verified, and says why."""
    pb = dataclasses.replace(rope_problem(), goal=GoalRegion((9.0, 3.0, 1.5), 0.3, speed_max=0.0))
    opts = PlanOptions(seed=0, budget_s=30, seed_budget_after_ocp_s=0.5)
    res = plan(pb, opts)
    assert res.status is PlanStatus.OPTIMAL, res.reason
    c = ContingencyOCP(pb, ContingencyOptions(ContingencyMode.NOMINAL), OCPOptions()).solve_staged(
        res.trajectory
    )
    verifier = Verifier(pb)
    nominal = verifier.fly(c.nominal)
    intact = verifier.fly(c.branch(0).trajectory, start=c.branch(0).trajectory.states[0])
    np.testing.assert_allclose(intact.states[-1], nominal.states[-1], atol=1e-9)
    assert c.branch(0).certificate.final_speed_error == pytest.approx(
        c.nominal_certificate.final_speed_error, abs=1e-9
    )
    assert abs(c.crossing_time_s + c.branch(0).duration_s - c.nominal.duration) < 1e-9
    assert abs(pb.scene.rope_plane.side(c.crossing_state)) < 1e-6
    landed = plan(pb, dataclasses.replace(opts, contingency=ContingencyOptions(ContingencyMode.NOMINAL)))
    assert landed.status is PlanStatus.OPTIMAL and landed.contingency is not None, landed.reason
    assert landed.contingency.verified
    assert (
        landed.contingency.method is ContingencyMethod.STAGED
        or landed.contingency.solver_status.startswith("staged not verified (")
    )
