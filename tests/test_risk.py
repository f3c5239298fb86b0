"""Downside potential and the proceed/abort rule, against hand computations on a real plan."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rdv_sumo.core.path import LinePath
from rdv_sumo.core.planner import PlanInputs
from rdv_sumo.core.risk import (
    RiskConfig,
    confidence_bound_m,
    decide,
    downside_potential,
    worst_case_mission_energy_J,
)
from rdv_sumo.core.uas import UASConfig

from conftest import PROFILE, paper_planner, paper_regression

UAS_CFG = UASConfig()
ROAD = LinePath()
Z = 1.96


def _solve(n_samples: int = 30, noise: float = 3.0, steps: int = 0, seed: int = 0):
    """A plan of the paper scenario after the warm-up (and optionally some receding steps)."""
    blr, rng = paper_regression(seed, n_samples, noise)
    planner = paper_planner(uas=UAS_CFG)
    x, e, theta, tc = np.array([500.0, 0.0]), 8000.0, 0.0, 0.0
    for _ in range(steps + 1):
        inputs = PlanInputs(tuple(x), e - 100.0, theta, tc, blr.posterior)
        plan = planner.solve(inputs)
        assert plan.ok, plan.status
        v = plan.velocities_mps[0]
        x, e = x + v, e - (v @ v / 2 + 1.0)
        theta += 1.1 * float(PROFILE.mean(tc))
        tc += 1.0
        blr.update(float(PROFILE.mean(tc)), 1.1 * float(PROFILE.mean(tc)) + rng.normal(0, noise))
    return plan, inputs


@pytest.fixture(scope="module")
def plan():
    p, _ = _solve(steps=18)  # close to the decision: t₁ ≈ 5–6 s
    return p


def _legs23_by_hand(plan, theta):
    """Energy of PNR → p(θ) → S_L flown straight in t₂ and t₃ with masses 1 and 0.5 kg."""
    x1 = np.asarray(plan.waypoints_m[0])
    rdv = np.array([theta, theta])  # p(θ) = (θ, θ)
    t2, t3 = plan.durations_s[1], plan.durations_s[2]
    d2 = np.hypot(*(rdv - x1))
    d3 = np.hypot(*(np.array([500.0, 0.0]) - rdv))
    e2 = (1.0 * (d2 / t2) ** 2 / 2 + 1.0 * 1.0) * t2
    e3 = (0.5 * (d3 / t3) ** 2 / 2 + 1.0 * 0.5) * t3
    return e2 + e3


def test_downside_potential_by_hand(plan):
    sd = np.sqrt(plan.rendezvous_var_m2)
    assert sd > 0.5
    lo, hi = plan.rendezvous_theta_m - Z * sd, plan.rendezvous_theta_m + Z * sd
    assert confidence_bound_m(plan, Z) == pytest.approx((lo, hi), rel=1e-12)
    nominal = plan.energies_J[1] + plan.energies_J[2]
    # the plan's own legs 2+3 are the straight legs to the nominal point
    assert _legs23_by_hand(plan, plan.rendezvous_theta_m) == pytest.approx(nominal, rel=1e-7)
    worse = max(_legs23_by_hand(plan, lo), _legs23_by_hand(plan, hi))
    rho = downside_potential(plan, ROAD, UAS_CFG, Z)
    assert rho == pytest.approx(worse - nominal, rel=1e-9)
    assert rho > 0.0
    assert worst_case_mission_energy_J(plan, ROAD, UAS_CFG, Z) == pytest.approx(
        plan.energies_J[0] + worse, rel=1e-12
    )


def test_zero_variance_gives_zero_risk(plan):
    flat = dataclasses.replace(plan, rendezvous_var_m2=0.0)
    assert downside_potential(flat, ROAD, UAS_CFG, Z) == pytest.approx(0.0, abs=1e-6)
    # a slightly negative variance from round-off is treated as zero
    neg = dataclasses.replace(plan, rendezvous_var_m2=-1e-12)
    assert downside_potential(neg, ROAD, UAS_CFG, Z) == pytest.approx(0.0, abs=1e-6)
    assert worst_case_mission_energy_J(flat, ROAD, UAS_CFG, Z) == pytest.approx(
        plan.mission_energy_J, rel=1e-7
    )


def test_risk_grows_with_variance(plan):
    variances = np.array([0.0, 1.0, 10.0, 100.0, 1000.0, 1e4])
    rho = [
        downside_potential(dataclasses.replace(plan, rendezvous_var_m2=v), ROAD, UAS_CFG, Z)
        for v in variances
    ]
    assert np.all(np.diff(rho) > 0.0)
    # and with z at fixed variance
    rz = [downside_potential(plan, ROAD, UAS_CFG, z) for z in (0.5, 1.0, 1.96, 3.0)]
    assert np.all(np.diff(rz) > 0.0)


def test_more_data_means_less_risk():
    """Fewer samples (a wider posterior) at the same point of the approach gives a larger ρ."""
    few, _ = _solve(n_samples=5, steps=2)
    many, _ = _solve(n_samples=30, steps=2)
    assert few.rendezvous_var_m2 > many.rendezvous_var_m2
    assert downside_potential(few, ROAD, UAS_CFG, Z) > downside_potential(many, ROAD, UAS_CFG, Z)


def test_decide_abort_above_threshold(plan):
    rho = downside_potential(plan, ROAD, UAS_CFG, Z)
    d = decide(plan, ROAD, UAS_CFG, RiskConfig(max_risk_J=rho * 0.99), 7000.0)
    assert d.action == "abort"
    assert "threshold" in d.reason
    assert d.rho_J == pytest.approx(rho)
    # at the threshold exactly: ρ ≤ E_risk^max proceeds
    d = decide(plan, ROAD, UAS_CFG, RiskConfig(max_risk_J=rho), 7000.0)
    assert d.action == "proceed"


def test_decide_abort_when_the_worst_case_exceeds_the_energy(plan):
    worst = worst_case_mission_energy_J(plan, ROAD, UAS_CFG, Z)
    assert worst > plan.mission_energy_J
    cfg = RiskConfig(max_risk_J=1e9)
    # the nominal mission fits but the worst case inside the bound does not
    between = 0.5 * (worst + plan.mission_energy_J)
    d = decide(plan, ROAD, UAS_CFG, cfg, between)
    assert d.action == "abort"
    assert "worst case" in d.reason
    assert d.worst_case_energy_J == pytest.approx(worst)
    assert decide(plan, ROAD, UAS_CFG, cfg, worst).action == "proceed"


def test_decide_proceeds_otherwise(plan):
    d = decide(plan, ROAD, UAS_CFG, RiskConfig(max_risk_J=1e6), 7800.0)
    assert d.action == "proceed"
    assert d.rho_J == pytest.approx(downside_potential(plan, ROAD, UAS_CFG, Z))


def test_decide_without_risk_check_uses_only_the_nominal_plan(plan):
    strict = RiskConfig(max_risk_J=0.0)
    worst = worst_case_mission_energy_J(plan, ROAD, UAS_CFG, Z)
    between = 0.5 * (worst + plan.mission_energy_J)
    assert decide(plan, ROAD, UAS_CFG, strict, between).action == "abort"
    d = decide(plan, ROAD, UAS_CFG, strict, between, rule="nominal")
    assert d.action == "proceed" and "nominal" in d.reason
    d = decide(plan, ROAD, UAS_CFG, strict, plan.mission_energy_J * 0.99, rule="nominal")
    assert d.action == "abort" and "exceeds" in d.reason


def test_variance_is_not_a_decision_measure(plan):
    # ρ_R is in m² and E_risk^max in J: comparing them would be a unit error.
    with pytest.raises(ValueError, match="downside_potential"):
        RiskConfig(measure="variance")


@pytest.mark.parametrize(
    "kwargs", [dict(measure="cvar"), dict(confidence_z=0.0), dict(max_risk_J=-1.0)]
)
def test_risk_config_validation(kwargs):
    with pytest.raises(ValueError):
        RiskConfig(**kwargs)
