"""The waiting course after proceeding (`core.hold`) against brute force and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rdv_sumo.core.hold import arrival_times_s, hold_course
from rdv_sumo.core.path import LinePath
from rdv_sumo.core.prediction import Prediction
from rdv_sumo.core.profile import LinearDecayProfile
from rdv_sumo.core.regression import ClosedFormPsi, PolynomialBasis, Posterior
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.core.uas import UASConfig

ROAD = LinePath((0.0, 0.0), (1.0, 0.0), 5000.0)  # the x axis, θ in metres
UAS = UASConfig(start_m=(600.0, 300.0), landing_m=(600.0, 300.0), abort_m=(600.0, 300.0))


def _car(speed_mps: float, spread: ProcessSpread | None = None) -> Prediction:
    """A car at θ = 0 driving at `speed_mps` (w = [v, 0]: φ = [1, h]), known exactly unless
    `spread` widens it."""
    basis = PolynomialBasis(1)
    psi = ClosedFormPsi(basis, LinearDecayProfile(10.0, 1e6))
    post = Posterior(np.array([speed_mps, 0.0]), np.zeros((2, 2)), 30)
    return Prediction(0.0, 0.0, post, psi, 0.0, 1.0, spread or ProcessSpread())


def _brute(uas_xy, theta_at, tau_lo_at, T, energy_J=None, uas=UAS):
    """Every candidate's cost, written out one by one (J), and its margin above the loaded
    flight home on arrival."""
    m, me, a, vmax = uas.loaded_mass_kg, uas.unloaded_mass_kg, 1.0, uas.max_speed_mps
    econ = math.sqrt(2 * a)
    out = []
    for t in T:
        p = np.array([theta_at(t), 0.0])
        d = float(np.hypot(*(p - uas_xy)))
        if d > vmax * t:
            out.append((math.inf, -math.inf))
            continue
        land = me * float(np.hypot(*(np.array(uas.landing_m) - p))) * (econ / 2 + a / econ)
        cost = m * d * d / (2 * t) + a * m * tau_lo_at(t) + land
        home = m * float(np.hypot(*(np.array(uas.abort_m) - p))) * (econ / 2 + a / econ)
        margin = (energy_J - (m * d * d / (2 * t) + a * m * t) - home) if energy_J else math.inf
        out.append((cost, margin))
    return np.array(out)


def test_a_known_car_is_met_where_it_will_be_at_the_cheapest_time():
    """No spread: both ends are the car itself, the course arrives exactly when it does, and
    its choice is the brute-force minimum over the same meeting times."""
    car = _car(10.0)
    x0 = np.array([400.0, 150.0])
    c = hold_course(x0, car, 1.96, ROAD, np.zeros(2), UAS, 200.0, 1.0)
    assert c is not None
    T = arrival_times_s(1.0, 200.0)
    costs = _brute(x0, lambda t: 10.0 * t, lambda t: t, T)[:, 0]
    k = int(np.argmin(costs))
    assert c.arrive_s == pytest.approx(T[k])
    assert c.theta_m == pytest.approx(10.0 * T[k])
    assert c.energy_J == pytest.approx(costs[k], rel=1e-12)
    np.testing.assert_allclose(c.point_m, [10.0 * T[k], 0.0], atol=1e-9)
    # the velocity gets there at that time, within v_max
    np.testing.assert_allclose(x0 + c.velocity_mps * c.arrive_s, c.point_m, atol=1e-9)
    assert np.hypot(*c.velocity_mps) <= UAS.max_speed_mps
    # and no finer meeting time is much cheaper (the 0.5 s grid costs little)
    fine = np.arange(1.0, 200.0, 0.01)
    assert c.energy_J <= _brute(x0, lambda t: 10.0 * t, lambda t: t, fine)[:, 0].min() + 1.0


def test_with_a_spread_it_waits_ahead_of_the_fast_end_until_the_slow_end():
    """The waiting point is the fast end's position at the arrival time; the course pays the
    hover until the slow end reaches it."""
    car = _car(10.0, ProcessSpread(4.0, 20.0))
    x0 = np.array([400.0, 150.0])
    c = hold_course(x0, car, 1.96, ROAD, np.zeros(2), UAS, 200.0, 1.0)
    T = arrival_times_s(1.0, 200.0)
    _, lo, hi = car.end_trajectories_m(T, 1.96)
    k = int(np.argmin(np.abs(T - c.arrive_s)))
    assert c.theta_m == pytest.approx(hi[k])
    first_lo = T[np.argmax(lo >= hi[k])]  # when the slow car gets there
    assert first_lo > c.arrive_s
    m = UAS.loaded_mass_kg
    d = float(np.hypot(*(c.point_m - x0)))
    assert c.wait_J == pytest.approx(m * d * d / (2 * c.arrive_s) + 1.0 * m * first_lo)
    costs = _brute(
        x0,
        lambda t: float(np.interp(t, T, hi)),
        lambda t: float(T[np.argmax(lo >= np.interp(t, T, hi))]),
        T,
    )[:, 0]
    assert c.energy_J == pytest.approx(costs.min(), rel=1e-9)


def test_a_car_that_cannot_be_reached_gives_no_course():
    """The car far ahead and faster than v_max: no point of its bound can be reached."""
    car = _car(30.0)
    far = hold_course(np.array([-3000.0, 2000.0]), car, 1.96, ROAD, np.zeros(2), UAS, 100.0, 1.0)
    assert far is None


def test_it_keeps_the_way_home_where_a_point_allows_and_reports_the_best_margin():
    """With the battery given, the course is the cheapest point from which the loaded flight
    home still fits on arrival; its margin is the largest any reachable point leaves.  S_L far
    down the road pulls the cheapest meeting away from S_A, so keeping the way home changes
    the choice at some budgets."""
    uas = UASConfig(start_m=(300.0, 300.0), landing_m=(2500.0, 0.0), abort_m=(300.0, 300.0))
    car = _car(10.0)
    x0 = np.array([400.0, 150.0])
    T = arrival_times_s(1.0, 200.0)
    free = hold_course(x0, car, 1.96, ROAD, np.zeros(2), uas, 200.0, 1.0)
    assert free.home_margin_J == math.inf  # no battery given: nothing to keep
    seen = set()
    for energy in (300.0, 800.0, 5000.0):
        brute = _brute(x0, lambda t: 10.0 * t, lambda t: t, T, energy, uas)
        c = hold_course(x0, car, 1.96, ROAD, np.zeros(2), uas, 200.0, 1.0, energy)
        keeps = brute[:, 1] >= 0
        assert c.home_margin_J == pytest.approx(brute[np.isfinite(brute[:, 0]), 1].max())
        if keeps.any():
            assert c.energy_J == pytest.approx(brute[keeps, 0].min(), rel=1e-12)
            assert c.home_margin_J >= 0
            seen.add("kept" if c.arrive_s == free.arrive_s else "moved")
        else:
            assert c.energy_J == pytest.approx(free.energy_J)
            assert c.home_margin_J < 0
            seen.add("none")
    assert seen == {"kept", "moved", "none"}
