"""Downside potential and the proceed/abort rule, against hand computations on a real plan."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rdv_sumo.core.path import LinePath
from rdv_sumo.core.planner import PlanInputs
from rdv_sumo.core.risk import (
    RiskConfig,
    RiskInputs,
    assess,
    confidence_bound_m,
    decide,
    look_ahead_fires,
    meeting_energies_J,
    meeting_energy_J,
    worst_case,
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
def solved():
    return _solve(steps=18)  # close to the decision: t₁ ≈ 5–6 s


@pytest.fixture(scope="module")
def plan(solved):
    return solved[0]


PLANNER = paper_planner(uas=UAS_CFG)
SAME = RiskConfig(worst_case="same_times")  # the paper's reading, checked by hand below


def _ctx(plan, inputs=None):
    inputs = inputs or PlanInputs((500.0, 0.0), 7900.0, 0.0, 0.0, paper_regression(0)[0].posterior)
    return RiskInputs(plan, PLANNER.prediction(inputs), ROAD, UAS_CFG, 200.0, 1.0)


def downside_potential(plan, road=None, uas=None, z=Z):
    return assess(_ctx(plan), dataclasses.replace(SAME, confidence_z=z))[1]


def worst_case_mission_energy_J(plan, road=None, uas=None, z=Z):
    return worst_case(_ctx(plan), z, "same_times").mission_J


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
    d = decide(_ctx(plan), dataclasses.replace(SAME, max_risk_J=rho * 0.99), 7000.0)
    assert d.action == "abort"
    assert "threshold" in d.reason
    assert d.rho_J == pytest.approx(rho)
    # at the threshold exactly: ρ ≤ E_risk^max proceeds
    d = decide(_ctx(plan), dataclasses.replace(SAME, max_risk_J=rho), 7000.0)
    assert d.action == "proceed"


def test_decide_abort_when_the_worst_case_exceeds_the_energy(plan):
    worst = worst_case_mission_energy_J(plan, ROAD, UAS_CFG, Z)
    assert worst > plan.mission_energy_J
    cfg = dataclasses.replace(SAME, max_risk_J=1e9)
    # the nominal mission fits but the worst case inside the bound does not
    between = 0.5 * (worst + plan.mission_energy_J)
    d = decide(_ctx(plan), cfg, between)
    assert d.action == "abort"
    assert "worst case" in d.reason
    assert d.worst_case_energy_J == pytest.approx(worst)
    assert decide(_ctx(plan), cfg, worst).action == "proceed"


def test_decide_proceeds_otherwise(plan):
    d = decide(_ctx(plan), dataclasses.replace(SAME, max_risk_J=1e6), 7800.0)
    assert d.action == "proceed"
    assert d.rho_J == pytest.approx(downside_potential(plan, ROAD, UAS_CFG, Z))


def test_decide_without_risk_check_uses_only_the_nominal_plan(plan):
    strict = dataclasses.replace(SAME, max_risk_J=0.0)
    worst = worst_case_mission_energy_J(plan, ROAD, UAS_CFG, Z)
    between = 0.5 * (worst + plan.mission_energy_J)
    assert decide(_ctx(plan), strict, between).action == "abort"
    d = decide(_ctx(plan), strict, between, rule="nominal")
    assert d.action == "proceed" and "nominal" in d.reason
    d = decide(_ctx(plan), strict, plan.mission_energy_J * 0.99, rule="nominal")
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


# --- the flyable worst case ------------------------------------------------------------------


def _brute_meeting_J(x1, t1, theta_at, horizon=200.0, dwell=1.0):
    """Every meeting time on a 0.01 s grid and every leg-3 time on a 0.05 s grid."""
    best = np.inf
    land = np.asarray(UAS_CFG.landing_m)
    for T in np.arange(t1 + dwell, horizon - dwell, 0.01):
        pos = ROAD.position(theta_at(np.array([T]))[0])
        d2, tau2 = np.hypot(*(pos - x1)), T - t1
        if d2 > UAS_CFG.max_speed_mps * tau2:
            continue
        d3 = np.hypot(*(land - pos))
        t3 = np.arange(max(dwell, d3 / UAS_CFG.max_speed_mps), horizon - T, 0.05)
        if t3.size == 0:
            continue
        e = 1.0 * d2**2 / (2 * tau2) + tau2 + (0.5 * d3**2 / (2 * t3) + 0.5 * t3).min()
        best = min(best, e)
    return best


@pytest.mark.parametrize("speed", [6.0, 9.0])
def test_meeting_energy_is_the_cheapest_flyable_meeting(speed):
    """Against brute force over the meeting time and the landing leg's duration."""
    x1, t1 = np.array([420.0, 30.0]), 5.0

    def theta_at(T):
        return 40.0 + speed * np.asarray(T)

    got = meeting_energy_J(x1, t1, theta_at, np.zeros(2), ROAD, UAS_CFG, 200.0, 1.0)
    want = _brute_meeting_J(x1, t1, theta_at)
    assert got == pytest.approx(want, rel=2e-3)
    assert got <= want * (1 + 1e-9) + 0.5  # never cheaper than a flyable meeting by more


def test_several_trajectories_at_once_are_each_alone_bit_for_bit():
    """The batched search (one coarse pass, every fine grid in one pass, each trajectory's
    least cost read from its own block) gives each trajectory what it gives alone; one that
    cannot be caught stays inf, and the one after it keeps its own block."""
    x1, t1 = np.array([420.0, 30.0]), 5.0
    starts = np.array([40.0, 100.0, 300.0, 60.0])
    speeds = np.array([6.0, 15.0, 2.0, 9.0])  # the second runs away on p(θ) = (θ, θ)

    def thetas_at(T):
        return starts[:, None] + speeds[:, None] * np.asarray(T)[None, :]

    together = meeting_energies_J(x1, t1, thetas_at, 4, np.zeros(2), ROAD, UAS_CFG, 200.0, 1.0)
    for w in range(4):
        alone = meeting_energy_J(
            x1,
            t1,
            lambda T, w=w: starts[w] + speeds[w] * np.asarray(T),
            np.zeros(2),
            ROAD,
            UAS_CFG,
            200.0,
            1.0,
        )
        assert together[w] == alone
    assert np.isinf(together[1]) and np.isfinite(together[[0, 2, 3]]).all()
    assert len(set(together[[0, 2, 3]].tolist())) == 3


def test_a_car_the_uas_cannot_catch_has_no_flyable_meeting():
    x1 = np.array([0.0, 0.0])  # behind the car on the road p(θ) = (θ, θ), car at √2·15 m/s

    def theta_at(T):
        return 100.0 + 15.0 * np.asarray(T)

    assert meeting_energy_J(x1, 1.0, theta_at, np.zeros(2), ROAD, UAS_CFG, 200.0, 1.0) == np.inf


def test_the_flyable_worst_case_bounds_the_nominal_one(solved):
    plan, inputs = solved
    wc = worst_case(_ctx(plan, inputs), Z, "flyable")
    assert np.isfinite(wc.low_J) and wc.nominal_J <= wc.worse_J
    assert wc.rho_J == pytest.approx(wc.worse_J - wc.nominal_J)
    # the nominal flyable meeting is never dearer than the plan's own legs 2 and 3
    assert wc.nominal_J <= plan.energies_J[1] + plan.energies_J[2] + 1e-6
    # the slow end is met nearer (cheaper), the fast one farther; a wider bound is worse
    narrow = worst_case(_ctx(plan, inputs), 0.5, "flyable")
    assert narrow.low_J >= wc.low_J and np.isfinite(narrow.high_J)
    assert narrow.worse_J <= wc.worse_J


def test_no_flyable_end_means_abort(solved):
    plan, inputs = solved
    # a UAS 10 km behind the car: no end of the bound can be met before t_max
    behind = dataclasses.replace(plan, start_m=np.array([-1e4, 0.0]))
    d = decide(_ctx(behind, inputs), RiskConfig(max_risk_J=1e9), 7800.0)
    assert d.action == "abort" and "no flight can meet" in d.reason


def test_the_flyable_worst_case_leaves_from_where_the_uas_decides(solved):
    """Proceeding flies from here, now (the commit pins t₁ = 0): the worst case is no dearer
    than flying leg 1 and then the cheapest meeting from the PNR, and it costs no E₁."""
    plan, inputs = solved
    ctx = _ctx(plan, inputs)
    wc = worst_case(ctx, Z, "flyable")
    assert wc.leg1_J == 0.0 and wc.mission_J == wc.worse_J
    pred = ctx.prediction
    for which, end_J in ((-1.0, wc.low_J), (0.0, wc.nominal_J), (1.0, wc.high_J)):

        def theta_at(T, which=which):
            mean, var = pred.mean_var(np.asarray(T))
            return mean + which * Z * np.sqrt(var)

        via_pnr = plan.energies_J[0] + meeting_energy_J(
            plan.waypoints_m[0],
            plan.decision_time_s,
            theta_at,
            plan.rendezvous_offset_m,
            ROAD,
            UAS_CFG,
            200.0,
            1.0,
        )
        from_here = meeting_energy_J(
            plan.start_m, 0.0, theta_at, plan.rendezvous_offset_m, ROAD, UAS_CFG, 200.0, 1.0
        )
        assert end_J == pytest.approx(from_here, rel=1e-12)
        assert end_J <= via_pnr + 1e-6


@pytest.mark.parametrize(
    "margin, previous, fires",
    [
        (40.0, 100.0, True),  # falling by 60 J a step: gone next step
        (70.0, 100.0, False),  # falling by 30: one more step fits
        (40.0, 30.0, False),  # rising
        (-5.0, 20.0, False),  # already too late: t₁ ≤ ε decides as the paper does
        (40.0, None, False),  # no history yet
        (40.0, float("inf"), False),
    ],
)
def test_look_ahead_fires_only_before_the_worst_case_stops_fitting(margin, previous, fires):
    assert look_ahead_fires(margin, previous) is fires
