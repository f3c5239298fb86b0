"""The calibrated predictive model: learned noise scale, process spread, and their fit."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from rdv_sumo.core.planner import PlanInputs
from rdv_sumo.core.regression import BayesianLinearRegression, PolynomialBasis, Posterior, make_psi
from rdv_sumo.core.spread import NoiseScale, ProcessSpread, innovation
from rdv_sumo.history.spread_fit import (
    Replay,
    fit_process_spread,
    replay_trace,
    required_extra_variance,
)

from conftest import BASIS, PROFILE, paper_planner, paper_regression


def test_the_spread_is_the_integrated_ou_variance():
    """σ²_proc(T) against a Monte Carlo of the integrated Ornstein-Uhlenbeck speed error."""
    q, tau, dt = 9.0, 5.0, 0.01
    spread = ProcessSpread(q, tau)
    rng = np.random.default_rng(0)
    n, steps = 4000, 1500
    v = rng.normal(0.0, np.sqrt(q), n)  # stationary start
    x = np.zeros(n)
    a = np.exp(-dt / tau)
    for _ in range(steps):
        x += v * dt
        v = a * v + np.sqrt(q * (1 - a * a)) * rng.standard_normal(n)
    assert spread.var_m2(steps * dt) == pytest.approx(np.var(x), rel=0.06)
    # the two regimes: q·T² for T ≪ τ, 2qτ·T for T ≫ τ
    assert spread.var_m2(0.01) == pytest.approx(q * 0.01**2, rel=1e-2)
    assert spread.var_m2(1e4) == pytest.approx(2 * q * tau * 1e4, rel=1e-3)


def test_the_spread_is_the_same_in_casadi():
    spread = ProcessSpread(33.0, 15.0)
    T = ca.SX.sym("T")
    f = ca.Function("s", [T], [spread.var_ca(T)])
    for t in (0.0, 0.5, 5.0, 40.0, 300.0):
        assert float(f(t)) == pytest.approx(float(spread.var_m2(t)), rel=1e-12, abs=1e-12)
    assert ProcessSpread().is_zero and float(ProcessSpread().var_ca(T)) == 0.0


def test_the_noise_scale_learns_the_noise_of_the_data():
    """The NIG estimate σ̂² against the noise the samples were drawn with (σ₀ = 3 assumed)."""
    rng = np.random.default_rng(1)
    blr = BayesianLinearRegression(BASIS, Posterior(np.zeros(2), 200.0 * np.eye(2), 0), 3.0)
    scale = NoiseScale.prior(3.0, 10.0)
    for t in range(2000):
        h = float(PROFILE.mean(t % 150))
        y = 1.1 * h + rng.normal(0.0, 5.0)
        scale = scale.update(*innovation(BASIS, blr.posterior, blr.noise_var, h, y))
        blr.update(h, y)
    assert np.sqrt(scale.noise_var) == pytest.approx(5.0, rel=0.05)
    assert scale.scale == pytest.approx(25.0 / 9.0, rel=0.1)
    assert NoiseScale.prior(3.0).scale == pytest.approx(1.0)


def test_the_planner_writes_the_calibrated_variance_in_closed_form():
    """The OCP's Var[θ_d(T_R)] equals the numpy prediction at the plan's own T_R."""
    spread = ProcessSpread(20.0, 12.0)
    planner = paper_planner(spread=spread)
    blr, _ = paper_regression(0)
    inputs = PlanInputs(
        (500.0, 0.0), 7900.0, 0.0, 0.0, blr.posterior, theta0_var_m2=4.0, parameter_var_scale=2.5
    )
    plan = planner.solve(inputs)
    assert plan.ok, plan.status
    mean, var = planner.prediction(inputs).mean_var(plan.rendezvous_time_s)
    assert plan.rendezvous_theta_m == pytest.approx(mean[0], rel=1e-9)
    assert plan.rendezvous_var_m2 == pytest.approx(var[0], rel=1e-9)
    expected_spread = float(spread.var_m2(plan.rendezvous_time_s))
    assert var[0] > expected_spread + 4.0  # the spread and Var θ₀ are both in it


def test_required_extra_variance_reaches_the_coverage():
    rng = np.random.default_rng(2)
    r = rng.normal(0.0, 10.0, 20000)
    c = required_extra_variance(r, np.full(r.size, 36.0), 0.95)
    assert c == pytest.approx(100.0 - 36.0, rel=0.05)
    assert np.mean(np.abs(r) <= 1.96 * np.sqrt(36.0 + c)) >= 0.95
    assert required_extra_variance(r, np.full(r.size, 400.0), 0.95) == 0.0


def test_the_fit_recovers_a_known_spread_from_replays():
    """Residuals drawn with a known σ²_proc: the fit finds its q and τ."""
    truth = ProcessSpread(30.0, 15.0)
    rng = np.random.default_rng(3)
    T = np.tile(np.arange(1.0, 91.0), 400)
    r = rng.normal(0.0, np.sqrt(truth.var_m2(T) + 4.0))
    replay = Replay(T, r, np.zeros_like(T), np.zeros_like(T), np.ones_like(T), 4.0)
    fit = fit_process_spread(replay)
    assert fit.spread.speed_var_m2ps2 == pytest.approx(30.0, rel=0.2)
    assert fit.spread.correlation_time_s == pytest.approx(15.0, rel=0.3)


def test_a_replay_on_a_driver_like_history_needs_no_spread():
    """A car that drives exactly the profile: the replayed residuals are measurement noise
    only, inside the paper's own variance."""
    t = np.arange(0.0, 150.0)
    speed = np.asarray(PROFILE.mean(t))
    theta = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    psi = make_psi(PolynomialBasis(1), PROFILE, 400.0)
    rep = replay_trace(
        t,
        theta,
        speed,
        BASIS,
        Posterior(np.array([0.0, 1.0]), np.eye(2), 0),
        3.0,
        0.0,
        PROFILE.mean,
        psi.cumulative,
        np.random.default_rng(4),
    )
    assert rep.horizon_s.size > 1000
    u = rep.residual_m / np.sqrt(rep.base_var_m2)
    assert np.mean(np.abs(u) <= 1.96) > 0.9


def test_a_belief_read_late_learns_what_one_read_every_step_learns():
    """A fleet's belief learns when it is read: the same samples in the same order, so the same
    posterior and noise scale, bit for bit, as learning at every observation."""
    from rdv_sumo.core.path import LinePath
    from rdv_sumo.mission.belief import CarBelief
    from rdv_sumo.worlds.base import Observation

    rng = np.random.default_rng(7)
    eager, lazy = (
        CarBelief(LinePath(), paper_regression(0)[0], PROFILE, True, NoiseScale.prior(3.0))
        for _ in range(2)
    )
    for k in range(40):
        speed = 10.0 + rng.normal(0.0, 3.0)
        obs = Observation(k, float(k), 10.0 * k, speed, 10.0 * k, speed, (10.0 * k, 0.0))
        eager.learn(obs)
        assert len(eager.samples) == k + 1  # read every step: learned at once
        lazy.learn(obs)
    assert lazy.samples == eager.samples and len(lazy.samples) == 40
    assert lazy.noise_scale == eager.noise_scale and lazy.noise_scale.samples == 40
    a, b = lazy.regression.posterior, eager.regression.posterior
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)
    assert a.samples == b.samples


def test_block_drawn_noise_is_the_generators_own_sequence():
    from rdv_sumo.core.measurement import BufferedNormals

    one_by_one = np.random.default_rng(11)
    buffered = BufferedNormals(np.random.default_rng(11), block=7)
    want = np.concatenate([one_by_one.standard_normal(2) for _ in range(20)])
    have = np.concatenate([buffered.standard_normal(2) for _ in range(20)])
    np.testing.assert_array_equal(have, want)
    assert buffered.standard_normal(9).size == 9  # more than a block at once
    # two at a time as floats, mixed with arrays: still the generator's own sequence
    mixed = BufferedNormals(np.random.default_rng(5), block=5)
    reference = np.random.default_rng(5).standard_normal(60)
    drawn: list[float] = []
    for k in range(20):
        drawn.extend(mixed.two() if k % 3 else mixed.standard_normal(1).tolist())
    assert all(type(v) is float for v in drawn)
    np.testing.assert_array_equal(drawn, reference[: len(drawn)])
