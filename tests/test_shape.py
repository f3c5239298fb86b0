"""The residual shape (conformal correction) of the calibrated model: fit, quantiles, CDF, the
CasADi twin, the bound it gives and the non-receding slow end of the risk check."""

from __future__ import annotations

import tomllib
from dataclasses import replace
from statistics import NormalDist

import casadi as ca
import numpy as np
import pytest
from test_calibrate import _synthetic_run

from rdv_sumo.batch.calibrate import (
    calibration_report,
    collect,
    fit_shape,
    forecasts_of_run,
    shape_toml,
)
from rdv_sumo.core.prediction import Prediction
from rdv_sumo.core.regression import PolynomialBasis, make_psi
from rdv_sumo.core.shape import LEVELS, ResidualShape
from rdv_sumo.core.spread import ProcessSpread

from conftest import PROFILE, paper_regression


def _skewed(rng: np.random.Generator, n: int) -> np.ndarray:
    """Left-skewed residuals, as a car that may stop but hardly outrun its prediction: a
    standard normal mirrored into a long left tail and a short right one."""
    x = rng.standard_normal(n)
    return np.where(x < 0, 2.0 * x, 0.5 * x)


def test_the_fit_gives_the_empirical_quantiles_of_each_horizon_bin():
    rng = np.random.default_rng(1)
    h = rng.uniform(0.0, 30.0, 6000)
    u = _skewed(rng, h.size) * (1.0 + h / 30.0)  # wider with the horizon
    shape = ResidualShape.fit(u, h, bins=3)
    assert len(shape.horizon_s) == 3 and shape.samples == 6000
    edges = np.quantile(h, [0, 1 / 3, 2 / 3, 1])
    for b in range(3):
        sel = (h >= edges[b]) & ((h < edges[b + 1]) if b < 2 else (h <= edges[b + 1]))
        assert shape.horizon_s[b] == pytest.approx(np.median(h[sel]), abs=5e-4)  # to 1 ms
        np.testing.assert_allclose(shape.quantiles[b], np.quantile(u[sel], LEVELS))
    # the bound's factors at z = 1.96 are the 2.5 % and 97.5 % quantiles, asymmetric here
    lo, hi = shape.factors(1.96, np.array(shape.horizon_s))
    # (Φ(−1.96) = 0.02500, to 2e-6)
    np.testing.assert_allclose(lo, [r[LEVELS.index(0.025)] for r in shape.quantiles], atol=1e-3)
    np.testing.assert_allclose(hi, [r[LEVELS.index(0.975)] for r in shape.quantiles], atol=1e-3)
    assert np.all(-lo > 2.5 * hi)


def test_horizons_a_millisecond_apart_make_one_bin_that_survives_the_file():
    """Plans that keep their rendezvous the same time ahead (a drone waiting on a long
    deciding phase) have horizons that differ below the file's 1 ms: one bin, not six bins
    that the file would round onto one horizon."""
    rng = np.random.default_rng(2)
    h = 25.299 + rng.uniform(0.0, 4e-4, 600)
    u = rng.normal(size=h.size)
    shape = ResidualShape.fit(u, h, bins=6)
    assert shape.horizon_s == (25.299,)
    assert ResidualShape.from_dict(shape.to_dict()).to_dict() == shape.to_dict()
    np.testing.assert_allclose(shape.quantiles[0], np.quantile(u, LEVELS))


def test_the_cdf_inverts_the_quantiles_and_the_casadi_twin_agrees():
    rng = np.random.default_rng(2)
    h = rng.uniform(2.0, 40.0, 4000)
    shape = ResidualShape.fit(_skewed(rng, h.size), h, bins=4)
    T = np.array([0.0, 3.0, 11.5, 25.0, 60.0])  # before, between and past the bin centres
    for level in (0.025, 0.3, 0.5, 0.975):
        q = shape.quantile(level, T)
        np.testing.assert_allclose(shape.cdf(q, T), level, atol=1e-9)
        x = ca.SX.sym("T")
        f = ca.Function("q", [x], [shape.quantile_ca(level, x)])
        np.testing.assert_allclose([float(f(t)) for t in T], q, rtol=1e-12, atol=1e-12)
    # constant beyond the outermost centres
    assert shape.quantile(0.5, 0.0)[0] == shape.quantile(0.5, shape.horizon_s[0])[0]
    assert shape.quantile(0.5, 1e3)[0] == shape.quantile(0.5, shape.horizon_s[-1])[0]


@pytest.mark.parametrize(
    "bad",
    [
        dict(horizon_s=(5.0, 5.0)),
        dict(levels=(0.5, 0.4)),
        dict(quantiles=((1.0, 0.0), (0.0, 1.0))),
    ],
)
def test_a_malformed_shape_is_refused(bad):
    good = dict(horizon_s=(5.0, 10.0), levels=(0.4, 0.5), quantiles=((0.0, 1.0), (0.0, 1.0)))
    with pytest.raises(ValueError, match="shape"):
        ResidualShape(**{**good, **bad})


def _paper_posterior_psi_and_shape(seed: int):
    """The paper regression's posterior, ψ on the paper profile, and a skewed residual shape
    fitted on 3,000 draws of `seed`."""
    blr, _ = paper_regression(0)
    psi = make_psi(PolynomialBasis(1), PROFILE, horizon_s=300.0)
    rng = np.random.default_rng(seed)
    h = rng.uniform(0.0, 40.0, 3000)
    return blr, psi, ResidualShape.fit(_skewed(rng, h.size), h, bins=3)


def test_a_shaped_prediction_reads_its_bound_from_the_quantiles():
    blr, psi, shape = _paper_posterior_psi_and_shape(3)
    gauss = Prediction(0.0, 0.0, blr.posterior, psi, 4.0, 1.0, ProcessSpread(20.0, 15.0))
    shaped = Prediction(0.0, 0.0, blr.posterior, psi, 4.0, 1.0, ProcessSpread(20.0, 15.0), shape)
    T = np.array([5.0, 20.0, 35.0])
    mean, var = gauss.mean_var(T)
    lo_g, hi_g = gauss.bound_m(T, 1.96)
    np.testing.assert_allclose(lo_g, mean - 1.96 * np.sqrt(var))
    lo, hi = shaped.bound_m(T, 1.96)
    qlo, qhi = shape.factors(1.96, T)
    np.testing.assert_allclose(lo, mean + qlo * np.sqrt(var))
    np.testing.assert_allclose(hi, mean + qhi * np.sqrt(var))


def test_the_slow_end_of_the_risk_check_never_recedes():
    """A car does not reverse: where mean − z·sd falls with the horizon (sd growing faster than
    the mean) the slow car keeps the furthest point it reached; elsewhere it is untouched."""
    basis = PolynomialBasis(1)
    blr, _ = paper_regression(0)
    psi = make_psi(basis, PROFILE, horizon_s=300.0)
    wide = Prediction(0.0, 0.0, blr.posterior, psi, 4.0, 1.0, ProcessSpread(400.0, 30.0))
    T = np.linspace(0.0, 120.0, 241)
    mean, lo_star, hi = wide.end_trajectories_m(T, 1.96)
    lo, hi_b = wide.bound_m(T, 1.96)
    assert np.any(np.diff(lo) < 0)  # the Gaussian low end does recede here
    assert np.all(np.diff(lo_star) >= -1e-9) and np.all(lo_star >= lo)
    np.testing.assert_array_equal(hi, hi_b)
    narrow = Prediction(0.0, 0.0, blr.posterior, psi, 4.0, 1.0)
    moving = T[(T > 2.0) & (T < 50.0)]  # the paper's profile still drives the car on here
    _, lo_n, _ = narrow.end_trajectories_m(moving, 1.96)
    np.testing.assert_array_equal(lo_n, narrow.bound_m(moving, 1.96)[0])


def test_horizons_on_the_lattice_are_read_with_the_numbers_they_would_be_computed_with():
    """On the 0.5 s lattice the trajectories come from the prediction's table, off it they are
    computed: either way the same bits as the formulas (mean, bound, running maximum), in any
    mixture, shaped or not."""
    blr, psi, shape = _paper_posterior_psi_and_shape(5)
    T = np.concatenate([np.arange(1.0, 90.0, 0.5), np.arange(3.02, 9.0, 0.05), [0.0, 120.0]])
    for pred in (
        Prediction(12.0, 3.3, blr.posterior, psi, 4.0, 1.0, ProcessSpread(400.0, 30.0)),
        Prediction(12.0, 3.3, blr.posterior, psi, 4.0, 1.0, ProcessSpread(20.0, 15.0), shape),
    ):
        grid = np.arange(0.0, 600.0 + 0.5, 0.5)
        g_lo = np.maximum.accumulate(pred.bound_m(grid, 1.96)[0])
        want_mean = pred.mean_var(T)[0]
        lo, hi = pred.bound_m(T, 1.96)
        k = np.clip(np.searchsorted(grid, T, side="right") - 1, 0, grid.size - 1)
        mean, lo_star, hi_star = pred.end_trajectories_m(T, 1.96)
        np.testing.assert_array_equal(mean, want_mean)
        np.testing.assert_array_equal(lo_star, np.maximum(lo, g_lo[k]))
        np.testing.assert_array_equal(hi_star, hi)
        on = T[::3][(T[::3] * 2) % 1 == 0]  # all on the lattice: read from it alone
        np.testing.assert_array_equal(pred.end_trajectories_m(on, 1.96)[0], pred.mean_var(on)[0])


def test_calibration_scores_a_shaped_forecast_by_its_own_cdf():
    """Forecasts whose errors follow the shape they carry: flat PIT and 95 % coverage, where
    the Gaussian reading of the same runs is off; CRPS from the shape is the lower."""
    rng = np.random.default_rng(4)
    u_fit = _skewed(rng, 20000)
    shape = ResidualShape.fit(
        u_fit, np.full(u_fit.size, 10.0) + rng.uniform(0, 1e-3, u_fit.size), 1
    )
    runs = []
    for k in range(100):
        summary, log = _synthetic_run(rng, 5.0)
        deciding = log["phase"] == "deciding"
        # re-draw the means so that truth − mean = sd·u with u from the skewed law
        truth_at = 10.0 * (log["time_s"] + 10.0)
        log.loc[deciding, "pred_theta_mean_m"] = truth_at[deciding] - 5.0 * _skewed(
            rng, int(deciding.sum())
        )
        gauss = (f"g-{k}", dict(summary), log.copy())
        shaped = (f"s-{k}", {**summary, "residual_shape": shape.to_dict()}, log)
        runs.append((gauss, shaped))
    g = calibration_report(collect([r[0] for r in runs]))["all_plans"]
    s = calibration_report(collect([r[1] for r in runs]))["all_plans"]
    assert 0.93 <= s["coverage_95"]["coverage"] <= 0.97
    assert 0.8 <= s["pit_ratio_min"] and s["pit_ratio_max"] <= 1.2
    assert g["pit_ratio_min"] < 0.5 or g["pit_ratio_max"] > 1.5
    assert s["crps_m"] < g["crps_m"]
    refit = fit_shape(collect([r[1] for r in runs]), bins=1)
    body = slice(LEVELS.index(0.1), LEVELS.index(0.9) + 1)  # sampling error grows in the tails
    np.testing.assert_allclose(refit.quantiles[0][body], shape.quantiles[0][body], atol=0.15)


def _decision_biased_runs(rng: np.random.Generator, count: int, shape: ResidualShape | None):
    """Runs whose plans err by N(0, 5²) but whose plan at the decision errs by 5·(2 + N(0,
    0.5²)): the decision comes at a moment the traffic chose, with a law of its own."""
    runs = []
    for k in range(count):
        summary, log = _synthetic_run(rng, 5.0)
        at = log["time_s"] == summary["decision_time_s"]
        truth_at = 10.0 * (log.loc[at, "time_s"] + 10.0)
        log.loc[at, "pred_theta_mean_m"] = truth_at - 5.0 * (2.0 + 0.5 * rng.standard_normal())
        if shape is not None:
            summary = {**summary, "residual_shape": shape.to_dict()}
        runs.append((f"d-{k}", summary, log))
    return runs


def test_the_plan_at_the_decision_is_read_with_its_own_fitted_shape():
    rng = np.random.default_rng(6)
    fitted = fit_shape(collect(_decision_biased_runs(rng, 400, None)), bins=1, decision_bins=1)
    assert fitted.decision is not None and fitted.decision.samples == 400
    # the decision plans' median residual is +2 sd; every plan's about 0
    assert fitted.decision.quantile(0.5, 10.0)[0] == pytest.approx(2.0, abs=0.1)
    assert abs(fitted.quantile(0.5, 10.0)[0]) < 0.1
    assert fitted.for_decision is fitted.decision
    plain = replace(fitted, decision=None)
    assert plain.for_decision is plain
    # fresh runs: the decision shape covers the decision plans, the plans' shape cannot
    fresh = _decision_biased_runs(rng, 300, fitted)
    with_own = calibration_report(collect(fresh))["at_decision"]
    without = calibration_report(
        collect([(n, {**s, "residual_shape": plain.to_dict()}, log) for n, s, log in fresh])
    )["at_decision"]
    assert 0.92 <= with_own["coverage_95"]["coverage"] <= 0.99
    assert without["coverage_95"]["coverage"] < 0.7
    assert with_own["crps_m"] < without["crps_m"]


def test_a_decision_shape_round_trips_through_the_registry_table():
    rng = np.random.default_rng(7)
    fitted = fit_shape(collect(_decision_biased_runs(rng, 60, None)), bins=2, decision_bins=1)
    text = shape_toml(fitted, "somewhere")
    assert "[somewhere.shape.decision]" in text
    back = ResidualShape.from_dict(tomllib.loads(text)["somewhere"]["shape"])
    assert back.to_dict() == fitted.to_dict()
    assert back.decision is not None and len(back.decision.horizon_s) == 1
    with pytest.raises(ValueError, match="no decision shape of its own"):
        replace(fitted, decision=fitted)
    # too few decisions for a decision shape: none is fitted
    few = fit_shape(collect(_decision_biased_runs(rng, 10, None)), bins=1, decision_bins=1)
    assert few.decision is None


def test_the_paper_model_is_scored_on_the_same_forecasts():
    """The log's pred_theta_var_paper_m2 gives the paper model's Gaussian of the same plan;
    its CRPS is the closed form σ[z(2Φ(z) − 1) + 2φ(z) − 1/√π], z = (θ − mean)/σ."""
    rng = np.random.default_rng(8)
    runs = []
    for k in range(20):
        summary, log = _synthetic_run(rng, 5.0)
        log["pred_theta_var_paper_m2"] = 1.0  # sd 1 m where the error is 5 m
        runs.append((f"p-{k}", summary, log))
    fc = collect(runs)
    f = fc.table
    z = (f["truth_m"] - f["mean_m"]).to_numpy() / 1.0
    phi = np.exp(-0.5 * z**2) / np.sqrt(2 * np.pi)
    cdf = np.array([NormalDist().cdf(x) for x in z])
    closed = z * (2 * cdf - 1) + 2 * phi - 1 / np.sqrt(np.pi)
    np.testing.assert_allclose(f["crps_paper_m"], closed, rtol=1e-9, atol=1e-12)
    plans = calibration_report(fc)["all_plans"]
    assert plans["crps_paper_same_forecasts_m"] == pytest.approx(float(np.mean(closed)))
    assert plans["crps_m"] < plans["crps_paper_same_forecasts_m"]
    # a log without the column scores no paper model
    bare = [(n, s, log.drop(columns="pred_theta_var_paper_m2")) for n, s, log in runs]
    assert calibration_report(collect(bare))["all_plans"]["crps_paper_same_forecasts_m"] is None


def test_a_run_with_a_decision_shape_and_nothing_scoreable_is_skipped():
    """A short fleet mission can end before any plan's rendezvous time: no forecast, no error."""
    rng = np.random.default_rng(9)
    fitted = fit_shape(collect(_decision_biased_runs(rng, 60, None)), bins=1, decision_bins=1)
    summary, log = _synthetic_run(rng, 5.0, n=5)
    log = log.iloc[:6]  # every plan looks 10 s ahead, past the end of this log
    summary = {**summary, "residual_shape": fitted.to_dict()}
    assert forecasts_of_run("short", summary, log).empty
