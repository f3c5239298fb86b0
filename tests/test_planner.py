"""The rendezvous OCP on the paper's scenario, checked independently in numpy."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rdv_sumo.core.planner import (
    PlanInputs,
    PlannerConfig,
    RendezvousPlanner,
    constraints_hold,
    make_solver,
)
from rdv_sumo.core.regression import (
    BayesianLinearRegression,
    psi,
)

from conftest import PROFILE, paper_planner, paper_regression

SIGMA = 3.0
TOL = 1e-6
make_planner = paper_planner


def warm_regression(seed: int = 0) -> tuple[BayesianLinearRegression, np.random.Generator]:
    """Prior N(0, 200 I) and 30 samples of 1.1·θ̇_h(t) + N(0, 3²) at t = −30 … −1."""
    return paper_regression(seed, 30, SIGMA)


def first_inputs(blr: BayesianLinearRegression) -> PlanInputs:
    return PlanInputs(
        uas_xy_m=(500.0, 0.0),
        energy_available_J=7900.0,
        theta0_m=0.0,
        car_time_s=0.0,
        posterior=blr.posterior,
    )


def energy(v: np.ndarray, t: float, m: float, alpha: float = 1.0) -> float:
    return (m * float(v @ v) / 2.0 + alpha * m) * t


def check_plan(
    planner: RendezvousPlanner, inputs: PlanInputs, plan, committed: bool = False, tol: float = TOL
) -> None:
    """Every constraint of the OCP, recomputed from the plan's velocities and durations."""
    assert plan.ok, plan.status
    uas, cfg = planner.uas, planner.config
    v = np.asarray(plan.velocities_mps, dtype=float)
    t = np.asarray(plan.durations_s, dtype=float)
    x0 = np.asarray(inputs.uas_xy_m, dtype=float)
    np.testing.assert_array_equal(plan.start_m, x0)
    x1 = x0 + v[0] * t[0]
    x2 = x1 + v[1] * t[1]
    x3 = x2 + v[2] * t[2]
    x4 = x1 + v[3] * t[3]
    np.testing.assert_allclose(plan.waypoints_m, np.array([x1, x2, x3, x4]), rtol=0, atol=1e-9)

    # rendezvous: θ_R = θ₀ + μᵀψ(t₀, t₀ + t₁ + t₂), and p(θ_R) = x₁ + v₂t₂
    ps = psi(planner.psi, inputs.car_time_s, inputs.car_time_s + t[0] + t[1])[0]
    theta_r = inputs.theta0_m + inputs.posterior.mean @ ps
    assert plan.rendezvous_theta_m == pytest.approx(theta_r, rel=1e-9, abs=1e-9)
    var = ps @ inputs.posterior.cov @ ps
    assert plan.rendezvous_var_m2 == pytest.approx(var, rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(x2, planner.path.position(theta_r), rtol=0, atol=tol)
    # landing and abort endpoints
    np.testing.assert_allclose(x3, uas.landing_m, rtol=0, atol=tol)
    np.testing.assert_allclose(x4, uas.abort_m, rtol=0, atol=tol)
    # ‖vᵢ‖ ≤ v_max (the OCP bounds ‖v‖², so allow tol on the square)
    assert np.all(np.einsum("ij,ij->i", v, v) <= uas.max_speed_mps**2 + tol)
    # dwell and horizon
    if committed:
        assert t[0] == 0.0
        np.testing.assert_array_equal(v[0], [0.0, 0.0])
        assert np.all(t[1:] >= cfg.dwell_time_s - tol)
    else:
        assert np.all(t >= cfg.dwell_time_s - tol)
    assert np.all(t <= cfg.horizon_s + tol * cfg.horizon_s)
    assert t[0] + t[1] + t[2] <= cfg.horizon_s * (1 + tol)
    if not committed:
        assert t[0] + t[3] <= cfg.horizon_s * (1 + tol)
    # energies: the formula, and the budget
    m = uas.segment_masses_kg
    a = uas.hover_coeff_W_per_kg
    e = np.array([energy(v[i], t[i], m[i], a) for i in range(4)])
    np.testing.assert_allclose(plan.energies_J, e, rtol=1e-12, atol=1e-9)
    budget = inputs.energy_available_J
    assert e[0] + e[1] + e[2] <= budget + tol * max(1.0, abs(budget))
    if not committed:
        assert e[0] + e[3] <= budget + tol * max(1.0, abs(budget))
    assert plan.mission_energy_J == pytest.approx(e[:3].sum(), rel=1e-12)
    # cost: w_var·Var + t₂ + t₃ − w_t₁·t₁ (+ the small weight that makes the abort leg unique)
    w_var = 0.0 if cfg.kind == "risk_neutral" else cfg.variance_weight
    f = w_var * var + t[1] + t[2] - cfg.decision_time_weight * t[0] + cfg.abort_time_weight * t[3]
    if committed:  # (+ the weight on the meeting's and the landing's energy, after the commit)
        f += cfg.commit_energy_weight * (e[1] + e[2])
    assert plan.objective == pytest.approx(f, rel=1e-9, abs=1e-9)
    assert plan.decision_time_s == t[0]
    assert plan.rendezvous_time_s == pytest.approx(t[0] + t[1])


@pytest.fixture(scope="module")
def planner():
    return make_planner()


@pytest.fixture
def fresh_planner(planner):
    planner.reset()
    return planner


def test_first_plan_satisfies_every_constraint(fresh_planner):
    blr, _ = warm_regression(0)
    inputs = first_inputs(blr)
    plan = fresh_planner.solve(inputs)
    check_plan(fresh_planner, inputs, plan)
    # the shape of the paper's solution: a long t₁ to learn, meeting the car ahead of it
    assert plan.decision_time_s > 10.0
    assert plan.rendezvous_theta_m > 0.0
    assert not plan.committed
    for arr in (plan.velocities_mps, plan.durations_s, plan.energies_J, plan.waypoints_m):
        assert not arr.flags.writeable


def test_problem_layout(planner):
    blr, _ = warm_regression(0)
    inputs = first_inputs(blr)
    p = planner.parameters(inputs)
    assert p.shape == (planner.problem.params.size,)
    assert planner.problem.params.unpack(p)["theta0"] == inputs.theta0_m
    assert p.size == 2 + 3 + 2 + 2 + 4 + 2 + 2 + 2 + 3 + 1 + 1  # … lane offset, weights, Var[θ₀], c
    assert planner.problem.params.unpack(p)["w_energy"] == 0.0  # weighed after the commit only
    lbx, ubx, lbg, ubg = planner.bounds(False)
    vmax = planner.uas.max_speed_mps
    np.testing.assert_array_equal(lbx, [-vmax] * 8 + [1.0] * 4)
    np.testing.assert_array_equal(ubx, [vmax] * 8 + [200.0] * 4)
    assert lbg.shape == ubg.shape == (14,)
    lbx_c, ubx_c, _, ubg_c = planner.bounds(True)
    assert lbx_c[0] == ubx_c[0] == lbx_c[1] == ubx_c[1] == lbx_c[8] == ubx_c[8] == 0.0
    assert np.all(np.isinf(ubg_c[planner.problem.abort_rows]))
    np.testing.assert_array_equal(ubg[planner.problem.abort_rows], [200.0, 0.0])
    # the bounds of the built problem are not modified by commit mode
    np.testing.assert_array_equal(planner.bounds(False)[3], ubg)


def test_initial_guess_is_within_the_box(planner):
    blr, _ = warm_regression(0)
    inputs = first_inputs(blr)
    for committed in (False, True):
        z = planner.initial_guess(inputs, committed)
        lbx, ubx, _, _ = planner.bounds(committed)
        assert z.shape == (12,)
        assert np.all(np.isfinite(z))
        assert np.all(z[8:] >= lbx[8:]) and np.all(z[8:] <= ubx[8:])


def _step(x, e, theta, t, plan, blr, rng):
    """The UAS flies v₁ for 1 s, the car advances (Euler), a noisy speed is learned."""
    v = np.asarray(plan.velocities_mps[0])
    x = x + v * 1.0
    e = e - energy(v, 1.0, 1.0)
    theta = theta + 1.1 * float(PROFILE.mean(t)) * 1.0
    t = t + 1.0
    h = float(PROFILE.mean(t))
    blr.update(h, 1.1 * h + rng.normal(0.0, SIGMA))
    return x, e, theta, t


def _cold_ipopt(planner, inputs, committed=False):
    solver = make_solver(planner.problem, "ipopt")
    lbx, ubx, lbg, ubg = planner.bounds(committed)
    sol = solver(
        x0=planner.initial_guess(inputs, committed),
        p=planner.parameters(inputs),
        lbx=lbx,
        ubx=ubx,
        lbg=lbg,
        ubg=ubg,
    )
    assert solver.stats()["success"], solver.stats()["return_status"]
    return np.array(sol["x"]).ravel(), float(sol["f"])


def test_warm_started_plan_matches_a_cold_ipopt_solve(fresh_planner):
    planner = fresh_planner
    blr, rng = warm_regression(0)
    x, e, theta, t = np.array([500.0, 0.0]), 8000.0, 0.0, 0.0
    checked = 0
    for _ in range(10):
        inputs = PlanInputs(tuple(x), e - 100.0, theta, t, blr.posterior)
        plan = planner.solve(inputs)  # warm after the first step
        check_plan(planner, inputs, plan)
        z_cold, f_cold = _cold_ipopt(planner, inputs)
        z = np.concatenate([plan.velocities_mps.ravel(), plan.durations_s])
        assert plan.objective == pytest.approx(f_cold, rel=1e-6)
        # The small weight on t₄ makes the abort leg unique too, so every variable must agree.
        np.testing.assert_allclose(z, z_cold, rtol=0, atol=1e-4)
        checked += plan.status.startswith("sqp")
        x, e, theta, t = _step(x, e, theta, t, plan, blr, rng)
    assert checked >= 1  # the fast warm solver was exercised at least once


def test_receding_horizon_sequence_stays_feasible(fresh_planner):
    planner = fresh_planner
    blr, rng = warm_regression(1)
    x, e, theta, t = np.array([500.0, 0.0]), 8000.0, 0.0, 0.0
    t1 = []
    for _ in range(15):
        inputs = PlanInputs(tuple(x), e - 100.0, theta, t, blr.posterior)
        plan = planner.solve(inputs)
        check_plan(planner, inputs, plan)
        # what the UAS will fly next step is within its limits
        assert np.hypot(*plan.velocities_mps[0]) <= planner.uas.max_speed_mps + 1e-6
        t1.append(plan.decision_time_s)
        x, e, theta, t = _step(x, e, theta, t, plan, blr, rng)
    # t₁ shrinks about one second per second as the UAS closes in (Algorithm 1's stop rule)
    assert t1[-1] < t1[0] - 10.0
    assert np.all(np.diff(t1) < 0.5)


def test_commit_mode_pins_t1_and_v1_to_zero(fresh_planner):
    planner = fresh_planner
    blr, rng = warm_regression(2)
    x, e, theta, t = np.array([500.0, 0.0]), 8000.0, 0.0, 0.0
    for _ in range(5):
        inputs = PlanInputs(tuple(x), e - 100.0, theta, t, blr.posterior)
        plan = planner.solve(inputs)
        x, e, theta, t = _step(x, e, theta, t, plan, blr, rng)
    inputs = PlanInputs(tuple(x), e - 100.0, theta, t, blr.posterior)
    plan = planner.solve(inputs, committed=True)
    assert plan.committed
    assert plan.durations_s[0] == 0.0
    np.testing.assert_array_equal(plan.velocities_mps[0], [0.0, 0.0])
    assert plan.energies_J[0] == 0.0
    np.testing.assert_array_equal(plan.waypoints_m[0], x)
    check_plan(planner, inputs, plan, committed=True)
    # a second committed solve (warm from the committed one) agrees with cold Ipopt
    plan2 = planner.solve(inputs, committed=True)
    check_plan(planner, inputs, plan2, committed=True)
    _, f_cold = _cold_ipopt(planner, inputs, committed=True)
    assert plan2.objective == pytest.approx(f_cold, rel=1e-6)
    # going back to deciding mode does not reuse the committed warm start
    plan3 = planner.solve(inputs)
    check_plan(planner, inputs, plan3)


def test_infeasible_problem_returns_not_ok_without_raising(fresh_planner):
    planner = fresh_planner
    blr, _ = warm_regression(0)
    inputs = dataclasses.replace(first_inputs(blr), energy_available_J=1.0)
    plan = planner.solve(inputs)
    assert plan.ok is False
    assert isinstance(plan.status, str) and plan.status
    # the planner is still usable afterwards
    good = first_inputs(blr)
    check_plan(planner, good, planner.solve(good))
    # also with a warm start in place
    assert planner.solve(inputs).ok is False
    check_plan(planner, good, planner.solve(good))


def test_unreachable_car_is_infeasible(fresh_planner):
    """The car far beyond what 200 s at v_max can reach: no plan, no exception."""
    blr, _ = warm_regression(0)
    inputs = dataclasses.replace(first_inputs(blr), uas_xy_m=(5000.0, -4000.0))
    assert fresh_planner.solve(inputs).ok is False


def test_ipopt_only_planner_gives_the_same_plan():
    blr, _ = warm_regression(0)
    inputs = first_inputs(blr)
    a = make_planner(PlannerConfig(solver="ipopt"))
    b = make_planner()
    pa, pb = a.solve(inputs), b.solve(inputs)
    check_plan(a, inputs, pa)
    assert pa.status.startswith("ipopt")
    assert pa.objective == pytest.approx(pb.objective, rel=1e-6)
    pa2 = a.solve(inputs)  # warm, still Ipopt
    assert pa2.status.startswith("ipopt")
    assert pa2.objective == pytest.approx(pa.objective, rel=1e-6)


def test_risk_neutral_ignores_the_variance():
    blr, _ = warm_regression(0)
    inputs = first_inputs(blr)
    planner = make_planner(PlannerConfig(kind="risk_neutral"))
    p = planner.parameters(inputs)
    assert p[planner.problem.params["w_var"]] == 0.0
    plan = planner.solve(inputs)
    check_plan(planner, inputs, plan)
    t = plan.durations_s
    assert plan.objective == pytest.approx(t[1] + t[2] - t[0] + 1e-3 * t[3], rel=1e-9)


def test_rendezvous_variance_includes_theta0_variance(fresh_planner):
    blr, _ = warm_regression(0)
    base = first_inputs(blr)
    noisy = dataclasses.replace(base, theta0_var_m2=25.0)
    p0 = fresh_planner.solve(base)
    fresh_planner.reset()
    p1 = fresh_planner.solve(noisy)
    # a constant in the cost: same plan, variance larger by Var(θ₀)
    np.testing.assert_allclose(p1.durations_s[:3], p0.durations_s[:3], atol=1e-6)
    assert p1.rendezvous_var_m2 == pytest.approx(p0.rendezvous_var_m2 + 25.0, rel=1e-9)


# ----------------------------------------------------------------------------------------------
# constraints_hold and configuration
# ----------------------------------------------------------------------------------------------


def test_constraints_hold_tolerance_is_relative_above_one():
    bounds = dict(
        lbx=np.array([0.0, -np.inf]),
        ubx=np.array([1.0, np.inf]),
        lbg=np.array([-np.inf, 0.0]),
        ubg=np.array([1000.0, 0.0]),
    )
    z = np.array([0.5, 3.0])
    assert constraints_hold(z, np.array([1000.0, 0.0]), bounds, 1e-6)
    assert constraints_hold(z, np.array([1000.0009, 0.0]), bounds, 1e-6)  # 1e-6·1000
    assert not constraints_hold(z, np.array([1000.0011, 0.0]), bounds, 1e-6)
    assert constraints_hold(z, np.array([0.0, 9e-7]), bounds, 1e-6)  # absolute below 1
    assert not constraints_hold(z, np.array([0.0, 1.1e-6]), bounds, 1e-6)
    assert not constraints_hold(np.array([1.0000011, 0.0]), np.zeros(2), bounds, 1e-6)
    assert not constraints_hold(np.array([np.nan, 0.0]), np.zeros(2), bounds, 1e-6)
    assert not constraints_hold(z, np.array([np.nan, 0.0]), bounds, 1e-6)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(dwell_time_s=0.0),
        dict(dwell_time_s=300.0),
        dict(decision_time_s=0.5),
        dict(variance_weight=-1.0),
        dict(decision_time_weight=-0.1),
        dict(max_iterations=0),
    ],
)
def test_planner_config_validation(kwargs):
    with pytest.raises(ValueError):
        PlannerConfig(**kwargs)


def test_planner_config_flags():
    assert PlannerConfig().variant.learns and PlannerConfig().variant.decision_rule == "risk"
    assert not PlannerConfig(kind="prior_only").variant.learns
    assert PlannerConfig(kind="prior_only").variant.decision_rule == "nominal"
    assert PlannerConfig(kind="risk_neutral").variant.decision_rule == "nominal"
    assert PlannerConfig(kind="robust").variant.decision_rule == "worst_case"


def test_an_unreachable_rendezvous_is_called_infeasible():
    blr, _ = warm_regression(0)
    planner = make_planner()
    inputs = dataclasses.replace(first_inputs(blr), energy_available_J=50.0)  # 50 J: hover 50 s
    plan = planner.solve(inputs)  # a cold start: turned away before any solve (`core.reach`)
    assert not plan.ok and plan.failure == "infeasible", plan.status
    assert plan.status.startswith("infeasible: out of reach: every meeting on the predicted")
    assert planner.solve(first_inputs(blr)).ok  # warm now: the solvers, then phase 1, judge
    plan = planner.solve(inputs)
    assert not plan.ok and plan.failure == "infeasible", plan.status
    assert plan.status.startswith("infeasible: rows violated by")


def test_a_solver_that_fails_on_a_feasible_problem_is_called_a_solver_failure(monkeypatch):
    blr, _ = warm_regression(0)
    planner = make_planner()

    def broken(*args, **kwargs):
        raise RuntimeError("qpsol failed")  # as CasADi raises from deep inside

    monkeypatch.setattr(planner._interp, "solver", lambda name: broken)
    monkeypatch.setattr(planner, "_solve_sqp", broken)
    # phase 1's point would still be flown (next test); here it fails its check too
    monkeypatch.setattr(planner, "_from_feasible_point", lambda *a: None)
    plan = planner.solve(first_inputs(blr))
    assert not plan.ok and plan.failure == "solver", plan.status
    assert plan.status.startswith("solver failure: a feasible point exists")


def test_when_every_solver_fails_the_phase_one_point_is_the_plan(monkeypatch):
    """Both solvers raise on a feasible problem: the least-violation point of phase 1 holds
    every row, so it is flown (feasible, not optimal) instead of giving up the mission."""
    blr, _ = warm_regression(0)
    planner = make_planner()

    def broken(*args, **kwargs):
        raise RuntimeError("qpsol failed")

    monkeypatch.setattr(planner._interp, "solver", lambda name: broken)
    monkeypatch.setattr(planner, "_solve_sqp", broken)
    inputs = first_inputs(blr)
    plan = planner.solve(inputs)
    assert plan.ok and plan.status.startswith("phase-1 point, feasible, not optimal"), plan.status
    check_plan(planner, inputs, plan)
    # and it is the next warm start
    assert planner._warm is not None and planner._warm_source == "phase1"


def test_the_robust_plan_keeps_a_flyable_meeting_at_both_ends_of_the_bound():
    """Robust with the flyable worst case: its recourse meets a car driving along each end of
    the bound, θ(T) = E ± z·sd, within v_max and the energy, checked here in numpy."""
    from rdv_sumo.core.path import LinePath
    from rdv_sumo.core.spread import ProcessSpread

    spread = ProcessSpread(4.0, 10.0)
    planner = make_planner(PlannerConfig(kind="robust"), spread=spread, worst_case="flyable")
    blr, _ = warm_regression(0)
    # the UAS waits ahead of the car on the road p(θ) = (θ, θ): both ends come towards it
    inputs = PlanInputs((250.0, 260.0), 7900.0, 0.0, 0.0, blr.posterior)
    plan = planner.solve(inputs)
    assert plan.ok, plan.status
    assert plan.recourse_s.shape == (4,)
    u = planner.uas
    x1, t1 = plan.waypoints_m[0], plan.decision_time_s
    for k, end in enumerate(planner.prediction(inputs).bound_m(plan.recourse_s[[0, 2]], 1.96)):
        meet, t3 = plan.recourse_s[2 * k], plan.recourse_s[2 * k + 1]
        pos = LinePath().position(end[k])
        d2, d3 = np.hypot(*(pos - x1)), np.hypot(*(np.asarray(u.landing_m) - pos))
        assert meet - t1 >= 1.0 - TOL and meet + t3 <= 200.0 + TOL
        assert d2 <= u.max_speed_mps * (meet - t1) * (1 + 1e-5)
        assert d3 <= u.max_speed_mps * t3 * (1 + 1e-5)
        e = (
            plan.energies_J[0]
            + d2**2 / (2 * (meet - t1))
            + (meet - t1)
            + 0.5 * (d3**2 / (2 * t3) + t3)
        )
        assert e <= inputs.energy_available_J * (1 + 1e-5)


def test_the_risk_aware_plan_arrives_before_the_fast_end_and_waits():
    """Risk-aware with the flyable worst case: leg 2 ends t_w before the mean car arrives, the
    UAS hovering at the point (E₂ has the hover), and it gets there before a car at the
    bound's fast end would pass; after the commit that row is the decision's, and is dropped."""
    from rdv_sumo.core.spread import ProcessSpread

    spread = ProcessSpread(4.0, 10.0)
    planner = make_planner(PlannerConfig(kind="risk_aware"), spread=spread, worst_case="flyable")
    assert planner.problem.decision.names == ("v", "t", "wait", "slack")
    blr, _ = warm_regression(0)
    inputs = PlanInputs((250.0, 260.0), 7900.0, 0.0, 0.0, blr.posterior)
    plan = planner.solve(inputs)
    assert plan.ok, plan.status
    slack = planner.problem.decision.unpack(plan.decision_z)["slack"][0]
    assert slack == pytest.approx(0.0, abs=1e-6)
    t, u = plan.durations_s, planner.uas
    assert plan.wait_s > 1.0  # it does wait: the bound's fast end is ahead of the mean
    assert plan.rendezvous_time_s == pytest.approx(t[0] + t[1] + plan.wait_s)
    assert plan.meeting_leg_s == pytest.approx(t[1] + plan.wait_s)
    pred = planner.prediction(inputs)
    mean, var = pred.mean_var(np.array([plan.rendezvous_time_s]))
    assert plan.rendezvous_theta_m == pytest.approx(mean[0], rel=1e-9)
    assert plan.rendezvous_var_m2 == pytest.approx(var[0], rel=1e-9)
    # the fast end at the arrival has not passed the point
    _, hi = pred.bound_m(np.array([t[0] + t[1]]), 1.96)
    assert hi[0] <= plan.rendezvous_theta_m + 1e-4
    # E₂: leg 2's flight, then the hover at the loaded mass
    m2 = u.segment_masses_kg[1]
    v2 = plan.velocities_mps[1]
    assert plan.energies_J[1] == pytest.approx(
        energy(v2, t[1], m2) + energy(np.zeros(2), plan.wait_s, m2), rel=1e-9
    )
    assert t[0] + t[1] + plan.wait_s + t[2] <= 200.0 + TOL
    assert plan.mission_energy_J <= inputs.energy_available_J * (1 + 1e-6)
    ahead = planner.problem.rows["ahead"]
    assert np.all(np.isinf(planner.bounds(True)[3][ahead]))
    assert np.all(planner.bounds(False)[3][ahead] == 0.0)


def test_a_forked_planner_plans_for_its_own_sites_on_buffers_of_its_own():
    """A fleet's drones share one built planner per route: a fork flies to its own depot,
    and a solve of one planner (committed bounds, say) never leaks into another's."""
    from rdv_sumo.core.uas import UASConfig

    depot = (300.0, 50.0)
    other = dataclasses.replace(UASConfig(), start_m=depot, landing_m=depot, abort_m=depot)
    base = make_planner()
    fork, fresh = base.fork(other), make_planner(uas=other)
    blr, _ = warm_regression()
    here = first_inputs(blr)
    there = dataclasses.replace(here, uas_xy_m=depot)
    for committed in (False, True, False):
        b = base.solve(here, committed=committed)
        f = fork.solve(there)
        r = fresh.solve(there)
        assert b.ok and f.ok and r.ok
        np.testing.assert_allclose(b.waypoints_m[2], UASConfig().landing_m, atol=1e-6)
        np.testing.assert_allclose(f.waypoints_m[2], depot, atol=1e-6)
        np.testing.assert_allclose(f.waypoints_m[3], depot, atol=1e-6)
        np.testing.assert_allclose(f.waypoints_m, r.waypoints_m, atol=1e-6)
        np.testing.assert_allclose(f.durations_s, r.durations_s, atol=1e-6)
    with pytest.raises(ValueError, match="one type"):
        base.fork(dataclasses.replace(other, max_speed_mps=10.0))


def test_after_the_commit_the_energy_weight_buys_a_cheaper_meeting():
    """commit_energy_weight (1/J) weighs E₂ + E₃ in the committed solves only: the same
    rendezvous problem, met on a cheaper (slower) flight that still satisfies every row."""
    blr, _ = warm_regression()
    inputs = first_inputs(blr)
    plain = make_planner()
    cheap = make_planner(dataclasses.replace(PlannerConfig(), commit_energy_weight=1.0))
    before = [pl.solve(inputs) for pl in (plain, cheap)]
    np.testing.assert_allclose(before[0].durations_s, before[1].durations_s, atol=1e-6)
    after = [pl.solve(inputs, committed=True) for pl in (plain, cheap)]
    assert all(a.ok for a in after)
    e_plain, e_cheap = (float(a.energies_J[1] + a.energies_J[2]) for a in after)
    assert e_cheap < 0.9 * e_plain
    assert float(after[1].durations_s[1] + after[1].durations_s[2]) > float(
        after[0].durations_s[1] + after[0].durations_s[2]
    )
    check_plan(cheap, inputs, after[1], committed=True)  # every row, recomputed in numpy


def test_a_failed_phase_one_solve_is_judged_by_its_rows_not_its_slacks():
    """Ipopt may stop (restoration failure) at a point whose slacks are zero while the rows are
    far off: the violation is the rows' own at that point, so it is not taken as feasible
    (Braunschweig, seed 1014, 2 kJ, risk_neutral: 'a feasible point exists' where the rows were
    off by 73 m)."""
    import casadi as ca

    from rdv_sumo.core.ocp import Feasibility

    def stopped(**kw):  # z kept, zero slacks, rows g = (3, −5) against g = 0
        z = np.asarray(kw["x0"], dtype=float)[:2]
        rows = np.array([3.0, -5.0])
        return {"x": ca.DM(np.concatenate([z, np.zeros(4)])), "g": ca.DM(np.r_[rows, rows])}

    feas = Feasibility(stopped, 2, 2)
    zeros = np.zeros(2)
    violation, z, slack = feas.violation(
        np.array([1.0, 2.0]), np.zeros(0), zeros, zeros + 9, zeros, zeros
    )
    assert violation == 5.0 and slack == 0.0 and z.tolist() == [1.0, 2.0]

    # and a phase-1 point that does hold its rows to slack s reports s
    def solved(**kw):
        z = np.asarray(kw["x0"], dtype=float)[:2]
        g = np.array([-0.25, 0.0])  # rows: g + s_lo with s_lo = (0.25, 0) on lbg = 0
        return {"x": ca.DM(np.r_[z, 0.25, 0.0, 0.0, 0.0]), "g": ca.DM(np.r_[g + [0.25, 0.0], g])}

    violation, _, slack = Feasibility(solved, 2, 2).violation(
        np.zeros(2), np.zeros(0), zeros, zeros + 9, zeros, zeros
    )
    assert violation == 0.25 and slack == 0.25
