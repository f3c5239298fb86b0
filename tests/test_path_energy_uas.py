"""Route geometry, the energy model, the simulated UAS and the flight-home speed."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from rdv_sumo.core.energy import fastest_speed_within_mps as home_speed_mps
from rdv_sumo.core.energy import power_W, segment_energy_J, straight_leg_energy_J
from rdv_sumo.core.path import LinePath, PolylinePath
from rdv_sumo.core.uas import UAS, UASConfig


def _ca_position(path, thetas):
    th = ca.SX.sym("th")
    fn = ca.Function("p", [th], [path.position_ca(th)])
    return np.array([np.array(fn(float(t))).ravel() for t in np.atleast_1d(thetas)])


# ----------------------------------------------------------------------------------------------
# LinePath
# ----------------------------------------------------------------------------------------------


def test_line_path_paper_road():
    road = LinePath()
    np.testing.assert_array_equal(road.position(0.0), [0.0, 0.0])
    np.testing.assert_array_equal(road.position(250.0), [250.0, 250.0])
    np.testing.assert_array_equal(road.position(np.array([1.0, 2.0])), [[1.0, 1.0], [2.0, 2.0]])
    assert road.position(np.zeros((3, 4))).shape == (3, 4, 2)
    h = 1.0 / math.sqrt(2.0)
    np.testing.assert_allclose(road.tangent(10.0), [h, h], rtol=1e-15)
    np.testing.assert_allclose(road.tangent(np.array([1.0, 5.0, 9.0])), [[h, h]] * 3, rtol=1e-15)
    assert road.length_m == 1000.0
    np.testing.assert_array_equal(
        _ca_position(road, [0.0, 17.5, 999.0]), [[0.0, 0.0], [17.5, 17.5], [999.0, 999.0]]
    )


def test_line_path_general_origin_and_direction():
    road = LinePath(origin_m=(10.0, -5.0), direction=(3.0, 4.0), length_m=50.0)
    np.testing.assert_allclose(road.position(2.0), [16.0, 3.0], rtol=1e-15)
    np.testing.assert_allclose(road.tangent(2.0), [0.6, 0.8], rtol=1e-15)
    np.testing.assert_allclose(_ca_position(road, [2.0])[0], [16.0, 3.0], rtol=1e-15)
    # tangent() returns a fresh writable array
    t = road.tangent(np.array([1.0, 2.0]))
    t[0, 0] = 99.0
    np.testing.assert_allclose(road.tangent(1.0), [0.6, 0.8])


# ----------------------------------------------------------------------------------------------
# PolylinePath
# ----------------------------------------------------------------------------------------------

# Segments of length 100 (east), 50 (north) and 100 (direction (−0.6, 0.8)).
POLY = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0], [40.0, 130.0]])


def test_polyline_positions_and_tangents_by_hand():
    p = PolylinePath(POLY)
    assert p.length_m == pytest.approx(250.0, rel=1e-15)
    np.testing.assert_allclose(p.arc_lengths_m, [0.0, 100.0, 150.0, 250.0], rtol=1e-15)
    cases = {
        0.0: [0.0, 0.0],
        50.0: [50.0, 0.0],
        100.0: [100.0, 0.0],
        125.0: [100.0, 25.0],
        150.0: [100.0, 50.0],
        200.0: [70.0, 90.0],
        250.0: [40.0, 130.0],
        -10.0: [-10.0, 0.0],  # extended linearly before the start
        260.0: [34.0, 138.0],  # and after the end
    }
    got = p.position(np.array(list(cases)))
    np.testing.assert_allclose(got, np.array(list(cases.values())), atol=1e-12)
    tangents = p.tangent(np.array([10.0, 99.9, 100.0, 149.0, 150.0, 240.0, 300.0, -5.0]))
    np.testing.assert_allclose(
        tangents,
        [[1, 0], [1, 0], [0, 1], [0, 1], [-0.6, 0.8], [-0.6, 0.8], [-0.6, 0.8], [1, 0]],
        atol=1e-15,
    )
    np.testing.assert_allclose(p.position(125.0), [100.0, 25.0])  # scalar input


def test_polyline_one_theta_is_the_array_formula_bit_for_bit():
    """One θ (a float) takes float arithmetic, the array form's operations in its order: the
    same position and tangent to the last bit, before, on, between and past the vertices."""
    rng = np.random.default_rng(3)
    for _ in range(100):
        path = PolylinePath(np.cumsum(rng.normal(0.0, 30.0, (int(rng.integers(2, 40)), 2)), 0))
        end = path.length_m
        thetas = [*rng.uniform(-40.0, end + 40.0, 30), *path.arc_lengths_m, math.inf, math.nan]
        for theta in thetas:
            one = float(theta)
            as_array = np.array(one)
            np.testing.assert_array_equal(path.position(one), path.position(as_array))
            np.testing.assert_array_equal(path.tangent(one), path.tangent(as_array))
            assert path.position(one).shape == path.tangent(one).shape == (2,)


def test_polyline_drops_repeated_points_and_validates():
    p = PolylinePath(np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0]]))
    assert len(p.points_m) == 3
    assert p.length_m == pytest.approx(11.0)
    np.testing.assert_allclose(p.position(7.0), [3.0, 6.0])
    with pytest.raises(ValueError):
        PolylinePath(np.array([[0.0, 0.0]]))
    with pytest.raises(ValueError):
        PolylinePath(np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(ValueError):
        PolylinePath(np.zeros((3, 3)))


def test_polyline_project():
    p = PolylinePath(POLY)
    theta, off = p.project(np.array([50.0, 7.0]))
    assert theta == pytest.approx(50.0) and off == pytest.approx(7.0)  # left of eastward
    theta, off = p.project(np.array([50.0, -3.0]))
    assert theta == pytest.approx(50.0) and off == pytest.approx(-3.0)
    theta, off = p.project(np.array([104.0, 30.0]))  # right of the northward leg
    assert theta == pytest.approx(130.0) and off == pytest.approx(-4.0)
    # on the third leg: the foot of (70, 90) + 5·(0.8, 0.6) (right normal of (−0.6, 0.8))
    theta, off = p.project(np.array([74.0, 93.0]))
    assert theta == pytest.approx(200.0) and off == pytest.approx(-5.0)
    # beyond the end: clamps to the last vertex
    theta, off = p.project(np.array([40.0, 140.0]))
    assert theta == pytest.approx(250.0) and abs(off) == pytest.approx(10.0)
    theta, off = p.project(np.array([-6.0, 8.0]))  # before the start: the first vertex
    assert theta == pytest.approx(0.0) and abs(off) == pytest.approx(10.0)
    # a point on the path projects onto itself, for many θ
    for th in np.linspace(0.0, 250.0, 37):
        t2, o2 = p.project(p.position(th))
        assert t2 == pytest.approx(th, abs=1e-9) and abs(o2) < 1e-9


# A route with a right angle, a sharp (~127°) turn and a gentle one.
ROUTE = np.array(
    [[0.0, 0.0], [300.0, 0.0], [300.0, 200.0], [60.0, 20.0], [60.0, -200.0], [200.0, -400.0]]
)


def test_polyline_spline_follows_the_polyline():
    p = PolylinePath(ROUTE, spline_spacing_m=5.0)
    th = np.linspace(0.0, p.length_m, 8001)
    err = np.linalg.norm(_ca_position(p, th) - p.position(th), axis=1)
    assert err.max() < 1.5
    # away from the corners it is exact (the spline's ripple decays by ~4 per knot)
    corners = p.arc_lengths_m[1:-1]
    far = np.min(np.abs(th[:, None] - corners[None, :]), axis=1) >= 60.0
    assert far.sum() > 1000
    assert err[far].max() < 1e-5
    # the end points are reproduced
    np.testing.assert_allclose(_ca_position(p, [0.0, p.length_m]), ROUTE[[0, -1]], atol=1e-9)


def test_polyline_spline_outside_the_route_matches_numpy():
    p = PolylinePath(POLY)
    th = np.array([-10.0, p.length_m + 10.0])
    np.testing.assert_allclose(_ca_position(p, th), p.position(th), atol=1.5)


# ----------------------------------------------------------------------------------------------
# Energy model
# ----------------------------------------------------------------------------------------------


def test_energy_formulas_by_hand():
    # power = m v²/2 + α m
    assert power_W(200.0, 1.0, 1.0) == pytest.approx(101.0)
    assert power_W(200.0, 0.5, 1.0) == pytest.approx(50.5)
    assert power_W(0.0, 2.0, 3.0) == pytest.approx(6.0)
    # E = (m v²/2 + α m) t
    assert segment_energy_J(9.0, 4.0, 2.0, 0.5) == pytest.approx((2 * 9 / 2 + 0.5 * 2) * 4)
    assert segment_energy_J(25.0, 0.0, 1.0, 1.0) == 0.0
    # a straight leg of 30 m in 3 s: v = 10, E = (1·100/2 + 1)·3 = 153
    assert straight_leg_energy_J(30.0, 3.0, 1.0, 1.0) == pytest.approx(153.0)
    d = np.array([0.0, 30.0, 60.0])
    np.testing.assert_allclose(
        straight_leg_energy_J(d, 3.0, 0.5, 2.0), (0.5 * (d / 3.0) ** 2 / 2 + 2.0 * 0.5) * 3.0
    )


def test_energy_formulas_accept_casadi_symbols():
    v2, t = ca.SX.sym("v2"), ca.SX.sym("t")
    f = ca.Function("E", [v2, t], [segment_energy_J(v2, t, 1.5, 2.0)])
    assert float(f(16.0, 3.0)) == pytest.approx((1.5 * 16 / 2 + 2 * 1.5) * 3)


# ----------------------------------------------------------------------------------------------
# Simulated UAS
# ----------------------------------------------------------------------------------------------


def test_uas_fly_saturates_and_accounts_energy_exactly():
    cfg = UASConfig()  # v_max = 10√2, 8000 J, α = 1, m = 1 loaded
    uas = UAS.at_start(cfg)
    assert uas.energy_J == 8000.0 and uas.min_energy_J == 8000.0 and uas.carrying_parcel
    flown = uas.fly(np.array([30.0, 40.0]), 2.0)  # 50 m/s requested
    np.testing.assert_allclose(flown, np.array([30.0, 40.0]) * cfg.max_speed_mps / 50.0, rtol=1e-15)
    assert np.hypot(*flown) == pytest.approx(cfg.max_speed_mps, rel=1e-15)
    np.testing.assert_allclose(uas.position_m, np.array([500.0, 0.0]) + flown * 2.0, rtol=1e-15)
    # ‖v‖² = 200: E = (200/2 + 1)·2 = 202
    assert uas.energy_J == pytest.approx(8000.0 - 202.0, abs=1e-9)
    # below the limit: flown as given
    flown = uas.fly(np.array([3.0, -4.0]), 1.5)
    np.testing.assert_array_equal(flown, [3.0, -4.0])
    assert uas.energy_J == pytest.approx(8000.0 - 202.0 - (25.0 / 2 + 1) * 1.5, abs=1e-9)
    # after the drop the mass is the unloaded one
    uas.carrying_parcel = False
    e = uas.energy_J
    uas.fly(np.array([0.0, 0.0]), 10.0)  # hover: α·m·t = 1·0.5·10
    assert uas.energy_J == pytest.approx(e - 5.0, abs=1e-12)
    assert uas.min_energy_J == uas.energy_J


def test_uas_min_energy_tracks_negatives():
    cfg = UASConfig(initial_energy_J=100.0, reserve_energy_J=10.0)
    uas = UAS.at_start(cfg)
    uas.fly(np.array([10.0, 0.0]), 3.0)  # (50 + 1)·3 = 153 J
    assert uas.energy_J == pytest.approx(-53.0)
    assert uas.min_energy_J == pytest.approx(-53.0)
    assert uas.depleted
    uas.energy_J += 500.0  # recharging does not erase the record
    uas.fly(np.zeros(2), 1.0)
    assert uas.min_energy_J == pytest.approx(-53.0)
    assert uas.depleted


def test_uas_fly_towards_stops_on_the_target():
    uas = UAS.at_start(UASConfig())
    target = np.array([500.0, 80.0])
    used = uas.fly_towards(target, 10.0, 5.0)  # 80 m at 10 m/s: not there after 5 s
    assert used == 5.0
    np.testing.assert_allclose(uas.position_m, [500.0, 50.0], atol=1e-12)
    assert uas.energy_J == pytest.approx(8000.0 - (100.0 / 2 + 1.0) * 5.0, abs=1e-9)
    used = uas.fly_towards(target, 10.0, 5.0)  # the last 30 m take 3 s
    assert used == pytest.approx(3.0)
    np.testing.assert_array_equal(uas.position_m, target)  # snapped exactly
    e = uas.energy_J
    assert e == pytest.approx(8000.0 - 51.0 * 8.0, abs=1e-9)
    assert uas.fly_towards(target, 10.0, 5.0) == 0.0 and uas.energy_J == e  # already there
    assert uas.fly_towards(np.array([0.0, 0.0]), 0.0, 5.0) == 0.0  # zero speed: no move
    used = uas.fly_towards(np.array([530.0, 120.0]), 25.0, 10.0)  # 50 m, capped at 10√2 m/s
    assert used == pytest.approx(50.0 / (10.0 * math.sqrt(2.0)))
    np.testing.assert_array_equal(uas.position_m, [530.0, 120.0])
    assert uas.energy_J == pytest.approx(e - 101.0 * used, rel=1e-12)


def test_uas_config_validation():
    for kwargs in [
        dict(max_speed_mps=0.0),
        dict(reserve_energy_J=-1.0),
        dict(reserve_energy_J=8000.0),
        dict(hover_coeff_W_per_kg=-0.1),
        dict(loaded_mass_kg=0.0),
        dict(unloaded_mass_kg=-1.0),
    ]:
        with pytest.raises(ValueError):
            UASConfig(**kwargs)
    cfg = UASConfig()
    assert cfg.segment_masses_kg == (1.0, 1.0, 0.5, 1.0)
    assert UAS.at_start(cfg).energy_above_reserve_J == 7900.0


# ----------------------------------------------------------------------------------------------
# Speed for the flight home
# ----------------------------------------------------------------------------------------------


def _leg_energy(d, v, m, a):
    return m * d * (v / 2.0 + a / v)  # (m v²/2 + α m)·(d / v)


@pytest.mark.parametrize(
    "d, energy, m, a, vmax",
    [
        (500.0, 2000.0, 1.0, 1.0, 10.0 * math.sqrt(2.0)),  # plenty: v_max
        (500.0, 3000.0, 0.5, 1.0, 14.142135623730951),
        (500.0, 2600.0, 1.0, 1.0, 100.0),  # the root lies below v_max
        (300.0, 500.0, 1.0, 0.5, 50.0),
        (1234.5, 5000.0, 0.7, 2.0, 30.0),
        (10.0, 20.0, 1.0, 1.0, 30.0),  # short and tight: v ≈ 3.41 m/s
        (400.0, 1000.0, 1.0, 0.0, 20.0),  # no hover cost
    ],
)
def test_home_speed_fits_the_energy(d, energy, m, a, vmax):
    v = home_speed_mps(d, energy, m, a, vmax)
    assert 0.0 < v <= vmax
    assert _leg_energy(d, v, m, a) <= energy * (1 + 1e-12)
    econ = math.sqrt(2 * a)
    if v < vmax:
        # the larger root of E(v) = energy: all of it used, at a speed above the economical one
        assert _leg_energy(d, v, m, a) == pytest.approx(energy, rel=1e-9)
        assert v >= econ - 1e-12
    else:
        assert _leg_energy(d, vmax, m, a) <= energy


def test_home_speed_when_nothing_fits_flies_the_economical_speed():
    # min over v of E(v) is m·d·√(2α) = 500·√2 ≈ 707 J > 600 J
    v = home_speed_mps(500.0, 600.0, 1.0, 1.0, 14.0)
    assert v == pytest.approx(math.sqrt(2.0))
    assert home_speed_mps(500.0, 600.0, 1.0, 1.0, 1.0) == 1.0  # capped by v_max


def test_home_speed_with_negative_energy_is_still_a_flying_speed():
    # Inside the reserve: energy_J − reserve < 0.  Any negative E makes disc = E² − 2(md)²α
    # positive for |E| large enough, and (E + √disc)/(md) is then ≤ 0: the UAS never moves.
    v = home_speed_mps(100.0, -500.0, 1.0, 1.0, 14.0)
    assert v > 0.0


def test_lateral_offset_is_the_distance_across_the_route():
    from rdv_sumo.core.path import lateral_offset_m, left_normal

    p = PolylinePath(np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]]))
    assert lateral_offset_m(p, 50.0, (50.0, 3.2)) == pytest.approx(3.2)  # left of eastward
    assert lateral_offset_m(p, 50.0, (53.0, -6.4)) == pytest.approx(-6.4)  # along: ignored
    assert lateral_offset_m(p, 150.0, (97.0, 150.0)) == pytest.approx(3.0)  # left of northward
    np.testing.assert_allclose(left_normal(p, 150.0), [-1.0, 0.0])


def test_economical_leg_energy_is_the_least_energy_without_a_time_limit():
    """m·d·(v/2 + α/v) at v = √(2α) = m·d·√(2α); it is what `least_leg_energy_J` gives with all
    the time it needs, and no speed does better (brute force over speeds)."""
    from rdv_sumo.core.energy import economical_leg_energy_J, least_leg_energy_J

    d = np.array([0.0, 10.0, 400.0])
    e = economical_leg_energy_J(d, 1.0, 1.0, 14.1)
    np.testing.assert_allclose(e, d * np.sqrt(2.0), rtol=1e-12)
    assert e[2] == pytest.approx(least_leg_energy_J(400.0, 1.0, 1.0, 14.1, 1e6), rel=1e-12)
    speeds = np.linspace(0.1, 14.1, 2000)
    assert e[2] <= np.min(straight_leg_energy_J(400.0, 400.0 / speeds, 1.0, 1.0)) + 1e-9
