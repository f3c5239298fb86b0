"""The driver changes route: the world follows the car onto its new route (θ running on), the
mission re-plans on it, and `reroute = "abort"` aborts safely.  Real SUMO on Berlin; the
route change is a scripted detour through SUMO's own router (`[[sumo.target.detour]]`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.core.profile import TabulatedProfile, splice_profiles
from rdv_sumo.mission.build import make_world, run_scenario
from rdv_sumo.mission.scenario import ScenarioError, load_scenario

BERLIN = Path(__file__).resolve().parents[1] / "scenarios" / "berlin_adlershof.toml"
# Seed 0's route passes edge 143308542#8 at θ ≈ 570 m; from there this edge leaves it (and
# SUMO's router turns back onto the route further on).  The car gets the detour 40 s after
# its departure, 10 s into the mission: before the decision (25 s on the unchanged route).
DETOUR = {"at_s": 40.0, "via_edge": "52081075#0"}


def _scenario(**overrides):
    return load_scenario(BERLIN, {"sumo.target.detour": [DETOUR], **overrides})


def test_splice_keeps_the_history_before_the_change_and_the_new_one_after():
    before = TabulatedProfile(np.arange(0.0, 10.0), np.full(10, 5.0), np.full(10, 1.0))
    after = TabulatedProfile(np.arange(4.0, 20.0), np.full(16, 9.0), np.full(16, 2.0))
    spliced = splice_profiles(before, after, 4.5)
    t = np.array([0.0, 3.0, 4.0, 4.5, 5.0, 19.0])
    np.testing.assert_allclose(spliced.mean(t), [5, 5, 5, 9, 9, 9])
    np.testing.assert_allclose(spliced.std(t), [1, 1, 1, 2, 2, 2])


@pytest.mark.sumo
def test_the_world_follows_the_car_onto_its_new_route():
    scenario = _scenario()
    world = make_world(scenario, 0)
    try:
        old = world.route_edges
        observations = [world.reset()] + [world.step() for _ in range(120)]
    finally:
        world.close()
    versions = [o.route_version for o in observations]
    k = versions.index(1)  # the first observation on the new route
    assert versions[:k] == [0] * k and set(versions[k:]) == {1}
    # the detour comes 40 s after the departure, as the scenario says (one step to show)
    assert 40.0 <= observations[k].car_time_s <= 42.0
    # θ runs on across the change: one step's driving, at most the car's speed
    jump = observations[k].theta_true_m - observations[k - 1].theta_true_m
    assert 0.0 <= jump <= max(o.theta_dot_true_mps for o in observations[k - 1 : k + 1]) + 1.0
    ahead = observations[k].route_ahead
    assert DETOUR["via_edge"] in ahead and ahead[0] in old
    new = world.route_edges
    assert new[: new.index(ahead[0])] == old[: old.index(ahead[0])]  # the edges driven
    assert world.summary().reroutes == 1
    # the car is located on the new path: SUMO's x/y lies on it
    last = observations[-1]
    assert np.hypot(*(world.path.position(last.theta_true_m) - last.car_xy_m)) < 5.0
    assert last.route_ahead == new[new.index(last.route_ahead[0]) :]


def _capture_edge(world_net, x: float, y: float) -> str:
    lanes = world_net.getNeighboringLanes(x, y, 10.0)
    lane, _ = min(lanes, key=lambda pair: pair[1])
    return lane.getEdge().getID()


@pytest.fixture(scope="module")
def detoured():
    """Seed 0 with DETOUR, re-planning (the default): the run, and the old route's edges."""
    import rdv_sumo as rs

    scenario = _scenario()
    world = make_world(scenario, 0)
    old, net = world.route_edges, world.network.net
    world.close()
    return rs.run(scenario, seed=0, progress=False), old, net


@pytest.mark.sumo
def test_a_detour_before_the_decision_is_replanned_and_met_on_the_new_route(detoured):
    run, old, net = detoured
    s, log = run.summary, run.log
    assert s["outcome"] == "rendezvous", s["reason"]
    assert s["reroutes"] == 1
    changed = float(log.time_s[log.route_version == 1].min())
    assert s["route_changed_s"] == changed
    assert changed < s["decision_time_s"]  # decided on the new route
    # every deciding step planned, after the change too (the planner moved to the new route)
    deciding = log[log.phase == "deciding"]
    assert deciding.plan_ok.all() and (deciding.time_s > changed).sum() >= 5
    capture = log[log.time_s == s["rendezvous_time_s"]].iloc[0]
    edge = _capture_edge(net, capture.car_x_m, capture.car_y_m)
    # scenario.json's route is the one driven, the new one
    new = run.result.run_files["scenario.json"]["resolved"]["route_edges"]
    assert DETOUR["via_edge"] in new
    assert edge in new and edge not in old, f"captured on {edge}"
    assert s["safety_violations"] == 0


@pytest.mark.sumo
def test_calibrate_scores_only_the_missions_that_decided_on_a_changed_route(detoured, tmp_path):
    import rdv_sumo as rs

    run, _, _ = detoured
    run.save(tmp_path / "detoured", figures=False)
    rs.run(BERLIN, seed=0, progress=False).save(tmp_path / "unchanged", figures=False)
    every = rs.calibrate(tmp_path, figures=False)
    changed = rs.calibrate(tmp_path, figures=False, route_changed=True)
    assert set(every.forecasts["run"]) == {"detoured", "unchanged"}
    assert set(changed.forecasts["run"]) == {"detoured"}
    assert changed.forecasts["at_decision"].sum() == 1


@pytest.mark.sumo
def test_reroute_abort_aborts_at_the_change_and_lands_home():
    result = run_scenario(_scenario(**{"mission.reroute": "abort"}), 0)
    s, log = result.summary, pd.DataFrame(result.log)
    changed = float(log.time_s[log.route_version == 1].min())
    assert s["outcome"] == "abort"
    assert s["decision"] == "abort" and s["decision_time_s"] == changed
    assert s["reason"].startswith("route changed") and "reroute = 'abort'" in s["reason"]
    assert np.hypot(*(np.asarray(s["final_position_m"]) - scenario_abort_m())) <= 1.0


def scenario_abort_m() -> np.ndarray:
    return np.asarray(load_scenario(BERLIN).uas.abort_m)


def test_a_detour_needs_one_edge_and_times_in_order():
    with pytest.raises(ScenarioError, match="via_edge or to_edge"):
        load_scenario(BERLIN, {"sumo.target.detour": [{"at_s": 5.0}]})
    with pytest.raises(ScenarioError, match="order of their at_s"):
        load_scenario(
            BERLIN,
            {"sumo.target.detour": [DETOUR, {"at_s": 5.0, "to_edge": "52081075#0"}]},
        )


@pytest.mark.sumo
def test_a_detour_to_an_unknown_edge_is_refused_before_sumo_starts():
    scenario = load_scenario(BERLIN, {"sumo.target.detour": [{"at_s": 5.0, "to_edge": "nope"}]})
    s = run_scenario(scenario, 0).summary
    assert s["outcome"] == "error"
    assert "to_edge = 'nope' is not an edge of" in s["reason"]


@pytest.mark.sumo
def test_a_closure_ahead_sends_the_car_around_it_the_same_for_the_same_seed():
    scenario = load_scenario(
        BERLIN,
        {"sumo.closures": {"count": 1, "at_s": [30.0, 50.0], "ahead_m": [200.0, 600.0]}},
    )
    closed = []
    for _ in range(2):
        world = make_world(scenario, 0)
        try:
            old = world.route_edges
            observations = [world.reset()] + [world.step() for _ in range(60)]
            report = world.summary()
        finally:
            world.close()
        (edge,) = report.closed_edges
        assert report.reroutes == 1 and edge in old and edge not in world.route_edges
        k = [o.route_version for o in observations].index(1)
        assert 30.0 <= observations[k].car_time_s <= 51.0
        # the closed edge started 200-600 m ahead of the car when it closed: a route edge
        # beyond the next one
        assert old.index(edge) >= old.index(observations[k].route_ahead[0]) + 2
        closed.append((edge, world.route_edges))
    assert closed[0] == closed[1]


@pytest.mark.sumo
def test_the_periodic_rerouting_drops_a_slower_route_for_the_faster_one():
    # the route is forced out along DETOUR's edge and back; SUMO's router, asked every 10 s,
    # finds the way without the loop
    scenario = load_scenario(
        BERLIN,
        {"sumo.target.reroute_period_s": 10.0, "sumo.target.via_edges": [DETOUR["via_edge"]]},
    )
    world = make_world(scenario, 0)
    try:
        old = world.route_edges
        observations = [world.reset()] + [world.step() for _ in range(40)]
    finally:
        world.close()
    k = [o.route_version for o in observations].index(1)
    assert 10.0 <= observations[k].car_time_s <= 15.0
    assert observations[-1].route_version == 1  # later asks find the same way: no change
    assert DETOUR["via_edge"] in old and DETOUR["via_edge"] not in world.route_edges
    assert len(world.route_edges) < len(old)


def test_a_route_change_found_after_the_car_entered_its_next_edge_keeps_the_edges_driven():
    # SUMO reports the new route from the car's edge now; the tracker's last fix may be on
    # the edge before (the car crossed into the next edge in the step of the change)
    from types import SimpleNamespace

    from rdv_sumo.worlds.sumo.car import TrackedCar
    from rdv_sumo.worlds.sumo.route import RouteTracker

    old = SimpleNamespace(edges=("a", "b", "c", "d"))
    built = []

    def rebuild(edges):
        built.append(edges)
        return SimpleNamespace(edges=edges)

    car = TrackedCar.__new__(TrackedCar)
    car.vehicle_id, car.geometry, car.rebuild = "v", old, rebuild
    car.tracker, car.route_version, car._route_id = RouteTracker(old, 0), 0, "r0"
    sim = SimpleNamespace(
        vehicle=SimpleNamespace(getRoute=lambda vid: ("b", "x", "d"), getRouteIndex=lambda vid: 0)
    )
    car._follow_route(sim, "r1")
    assert built == [("a", "b", "x", "d")] and car.route_version == 1
    assert car.tracker.index == 1
    car._follow_route(sim, "r1")  # the same route id: nothing to follow
    assert car.route_version == 1


@pytest.mark.sumo
def test_a_detour_after_the_decision_is_followed_or_given_up():
    # 58 s after its departure the car is sent off along 142575691#0: after the decision
    # (25 s into the mission, the car 56 s out), before the capture
    late = {"sumo.target.detour": [{"at_s": 58.0, "via_edge": "142575691#0"}]}
    s = run_scenario(load_scenario(BERLIN, late), 0).summary
    assert s["decision"] == "proceed" and s["route_changed_s"] > s["decision_time_s"]
    assert s["outcome"] == "rendezvous" and s["safety_violations"] == 0
    s = run_scenario(load_scenario(BERLIN, {**late, "mission.reroute": "abort"}), 0).summary
    assert s["decision"] == "proceed" and s["outcome"] == "abort"
    assert s["reason"].startswith("route changed") and s["rendezvous_time_s"] is None
    assert np.hypot(*(np.asarray(s["final_position_m"]) - scenario_abort_m())) <= 1.0
