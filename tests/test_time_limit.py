"""The mission's time limit is kept like the battery: a car that SUMO holds still for longer
than the mission lasts never keeps a drone airborne past `max_duration_s` less its reserve,
whatever the planner kind.  Real SUMO on Berlin; the hold is SUMO's own (a speed of 0 set
through libsumo on the target car, teleporting off)."""

from __future__ import annotations

from pathlib import Path

import libsumo
import pandas as pd
import pytest

from rdv_sumo.mission.build import build_mission, load_profile, make_world
from rdv_sumo.mission.scenario import load_scenario
from rdv_sumo.worlds.sumo.world import TARGET_ID

pytestmark = pytest.mark.sumo

BERLIN = Path(__file__).resolve().parents[1] / "scenarios" / "berlin_adlershof.toml"
MAX_S, RESERVE_S = 300.0, 10.0
HOLD_AFTER_STEPS = 40  # the car drives through the warm-up (30 steps) and 10 mission steps


def _fly_with_car_held(overrides: dict, seed: int = 1003):
    """One Berlin mission whose car SUMO holds still from HOLD_AFTER_STEPS steps after its
    departure until the mission's end."""
    scenario = load_scenario(
        BERLIN,
        {
            "mission.max_duration_s": MAX_S,
            "mission.time_reserve_s": RESERVE_S,
            "sumo.time_to_teleport_s": -1.0,  # held, not teleported out of the jam it makes
            **overrides,
        },
    )
    world = make_world(scenario, seed)
    try:
        mission = build_mission(scenario, world, load_profile(scenario, world))
        step, steps = world.step, [0]

        def held_step():
            steps[0] += 1
            if steps[0] == HOLD_AFTER_STEPS:
                libsumo.vehicle.setSpeed(TARGET_ID, 0.0)
            return step()

        world.step = held_step
        result = mission.run()
    finally:
        world.close()
    return result.summary, pd.DataFrame(result.log)


@pytest.mark.parametrize(
    "overrides",
    [
        {"planner.kind": "risk_aware"},
        {"planner.kind": "risk_aware", "regression.model": "paper"},
        {"planner.kind": "risk_neutral"},
        {"planner.kind": "robust"},
        {"planner.kind": "prior_only"},
        {"planner.kind": "pursuit"},
    ],
    ids=lambda o: "-".join(str(v) for v in o.values()),
)
def test_a_car_held_still_never_keeps_the_drone_past_the_limit(overrides):
    s, log = _fly_with_car_held(overrides)
    # the car really stood still from the hold on (SUMO kept it there)
    held = log[log["time_s"] >= HOLD_AFTER_STEPS - 30 + 1]
    assert held["car_theta_true_m"].max() - held["car_theta_true_m"].min() < 0.5
    assert s["outcome"] in ("rendezvous", "abort"), s["reason"]
    # landed, with the reserve kept: the landing step ends by the limit less the reserve
    assert s["mission_time_s"] <= MAX_S - RESERVE_S + 1e-9, s["reason"]
    assert s["min_energy_J"] >= 0.0 and s["safety_violations"] == 0
    assert s["decision"] in ("proceed", "abort")
    if s["decision"] == "proceed" and s["outcome"] == "abort":
        # a committed drone with energy to spare gives up for time, and says so
        assert s["reason"].startswith("time limit:"), s["reason"]


def test_a_waiting_drone_is_forced_to_decide_by_the_time_left():
    """The deciding phase maximises t₁ within t_max; near the end t_max is the time left, so
    t₁ shrinks to ε and the decision comes in time.  Without that, the rolling horizon would
    postpone it past the limit."""
    s, log = _fly_with_car_held({"planner.kind": "risk_aware", "regression.model": "paper"})
    deciding = log[log["phase"] == "deciding"]
    # every plan's abort path (t₁ + t₄) and rendezvous flight (t₁ + t₂ + t₃) land in time
    left = MAX_S - RESERVE_S - deciding["time_s"]
    assert (deciding["t1_s"] + deciding["t4_s"] <= left + 1e-3).all()
    assert (deciding["t1_s"] + deciding["t2_s"] + deciding["t3_s"] <= left + 1e-3).all()
    assert s["decision_time_s"] is not None
    assert s["decision_time_s"] <= MAX_S - RESERVE_S


def test_the_time_reserve_is_checked():
    with pytest.raises(ValueError, match="time_reserve_s must lie in"):
        load_scenario(BERLIN, {"mission.time_reserve_s": 700.0})
