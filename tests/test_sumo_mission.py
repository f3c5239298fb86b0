"""Whole missions on real SUMO networks: lockstep, the adapter against the Path, determinism,
faults recorded in summary.json.  No mock of SUMO anywhere."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.cli.main import main
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.mission.build import build_mission, load_profile, make_world, run_scenario
from rdv_sumo.mission.scenario import load_scenario
from rdv_sumo.outputs import summary_json

pytestmark = pytest.mark.sumo

ROOT = Path(__file__).resolve().parents[1]
BERLIN = ROOT / "scenarios" / "berlin_adlershof.toml"
GRID = ROOT / "scenarios" / "grid.toml"
SUMMARY_KEYS = {
    "outcome",
    "decision",
    "decision_time_s",
    "rho_at_decision_J",
    "energy_left_J",
    "min_energy_J",
    "seed",
    "scenario",
    "network",
    "sumo_time_s",
}
LANE_HALF_WIDTH_M = 3.2 / 2


@pytest.fixture(scope="module")
def berlin():
    return load_scenario(BERLIN)


def _route_path(scenario, seed):
    world = make_world(scenario, seed)
    try:
        return world.path
    finally:
        world.close()


def _check_log(log: pd.DataFrame, path, lanes_across: int) -> None:
    # Lockstep: SUMO advanced exactly one step per mission step, every row.
    sumo_elapsed = log["world_time_s"] - log["world_time_s"].iloc[0]
    np.testing.assert_allclose(sumo_elapsed, log["time_s"], atol=1e-9)
    assert np.all(np.diff(log["time_s"]) == pytest.approx(1.0))
    # The adapter and the Path agree: SUMO's position projects onto p(θ_true).
    active = log[log["car_active"]]
    assert len(active) > 0
    xy = active[["car_x_m", "car_y_m"]].to_numpy()
    along, across = np.array([path.project(p) for p in xy]).T
    assert np.max(np.abs(along - active["car_theta_true_m"].to_numpy())) < 1.0
    assert np.max(np.abs(across)) < lanes_across * 2 * LANE_HALF_WIDTH_M
    direct = np.hypot(*(path.position(active["car_theta_true_m"].to_numpy()) - xy).T)
    assert np.max(direct) < lanes_across * 2 * LANE_HALF_WIDTH_M + 1.0


@pytest.mark.parametrize("seed", range(10))
def test_berlin_missions_decide_in_lockstep(berlin, seed):
    result = run_scenario(berlin, seed)
    s = result.summary
    assert SUMMARY_KEYS <= set(s)
    assert s["outcome"] in ("rendezvous", "abort"), s["reason"]
    assert s["decision"] in ("proceed", "abort")
    assert s["network"] == "berlin_adlershof"
    assert s["safety_violations"] == 0 and s["min_energy_J"] >= 0.0
    log = pd.DataFrame(result.log)
    assert s["sumo_time_s"] == pytest.approx(log["world_time_s"].iloc[-1])
    _check_log(log, _route_path(berlin, seed), lanes_across=3)
    _check_bounds(log, s)
    _check_way_home(log, berlin)


def _check_way_home(log: pd.DataFrame, scenario) -> None:
    """The waiting course (Berlin's commit) solves no OCP after the decision, and on every
    committed step the UAS could still fly home with the parcel at the economical speed
    √(2α): m·d·(v/2 + α/v) with v = √(2α) is m·d·√(2α) (J)."""
    assert scenario.mission.commit_course == "hold"
    u = scenario.uas
    committed = log[log["phase"] == "committed"]
    decided = committed["time_s"] == committed["time_s"].min()
    assert (committed.loc[~decided, "solver_status"].fillna("") == "").all()  # no re-solve
    d = np.hypot(*(committed[["uas_x_m", "uas_y_m"]].to_numpy() - np.asarray(u.abort_m)).T)
    need = u.loaded_mass_kg * d * np.sqrt(2.0 * u.hover_coeff_W_per_kg)
    assert np.all(committed["energy_J"].to_numpy() >= need - 1e-6)


def _check_bounds(log: pd.DataFrame, summary: dict) -> None:
    """The logged bound is the shaped one the risk check used: the plans' shape on every
    deciding row, the decision plans' own at the decision; the paper model's variance of the
    same forecast lies below the calibrated one (no process term)."""
    shape = ResidualShape.from_dict(summary["residual_shape"])
    assert shape.decision is not None  # Berlin's registry entry has one
    decided = log["time_s"] == summary["decision_time_s"]  # that row is flown committed
    rows = log[log["plan_ok"] & ((log["phase"] == "deciding") | decided)]
    horizon = rows["t1_s"] + rows["t2_s"]
    sd = np.sqrt(rows["pred_theta_var_m2"])
    at = (rows["time_s"] == summary["decision_time_s"]).to_numpy()
    for sel, which in ((~at, shape), (at, shape.decision)):
        lo, hi = which.factors(1.96, horizon[sel].to_numpy())
        mean = rows["pred_theta_mean_m"][sel]
        np.testing.assert_allclose(rows["pred_theta_lo_m"][sel], mean + lo * sd[sel], rtol=1e-9)
        np.testing.assert_allclose(rows["pred_theta_hi_m"][sel], mean + hi * sd[sel], rtol=1e-9)
    assert at.sum() == 1
    paper = rows["pred_theta_var_paper_m2"]
    assert np.all((paper > 0) & (paper < rows["pred_theta_var_m2"]))


def test_same_seed_gives_identical_summary_in_and_across_processes(berlin, tmp_path):
    texts = [summary_json(run_scenario(berlin, 3).summary) for _ in range(2)]
    assert texts[0] == texts[1]
    for i in range(2):
        subprocess.run(
            [
                sys.executable,
                "-m",
                "rdv_sumo.cli",
                "run",
                str(BERLIN),
                "--seed",
                "3",
                "--out",
                str(tmp_path / f"p{i}"),
                "--no-figures",
            ],
            check=True,
            capture_output=True,
            cwd=tmp_path,
        )
    files = [(tmp_path / f"p{i}" / "summary.json").read_bytes() for i in range(2)]
    assert files[0] == files[1]
    assert json.loads(files[0]) == json.loads(texts[0])
    other = summary_json(run_scenario(berlin, 4).summary)
    assert other != texts[0]


def test_grid_mission_with_cli_outputs(tmp_path):
    code = main(["run", str(GRID), "--seed", "1", "--out", str(tmp_path)])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary) and summary["network"] == "grid"
    log = pd.read_parquet(tmp_path / "log.parquet")
    _check_log(log, _route_path(load_scenario(GRID), 1), lanes_across=2)
    assert {"energy.png", "distance.png", "fit.png"} <= {p.name for p in tmp_path.iterdir()}


def test_car_arriving_before_the_rendezvous_is_a_safe_abort(berlin):
    # A short route: the car reaches its destination long before the UAS could decide.
    short = load_scenario(
        BERLIN,
        {
            "sumo.target.origin_edge": "-143308562#6",
            "sumo.target.destination_edge": "46039050#4",
            "mission.warmup_steps": 5,
        },
    )
    s = run_scenario(short, 0).summary
    assert s["outcome"] == "abort"
    assert "arrived" in s["reason"]
    assert s["min_energy_J"] >= 0.0


@pytest.mark.parametrize(
    "overrides, words",
    [
        ({"sumo.target.origin_edge": "no_such_edge"}, ["no_such_edge"]),
        ({"uas.start_m": [-1.0e6, 0.0]}, ["start_m", "outside the network"]),
        ({"sumo.network": "atlantis"}, ["atlantis"]),
    ],
)
def test_bad_city_input_is_an_error_outcome_with_a_reason(overrides, words):
    scenario = load_scenario(BERLIN, overrides)
    s = run_scenario(scenario, 0).summary
    assert s["outcome"] == "error"
    for w in words:
        assert w in s["reason"]


def test_cli_writes_the_error_summary_and_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        BERLIN.read_text().replace('origin_edge = "-143308562#6"', 'origin_edge = "no_such_edge"')
    )
    code = main(["run", str(bad), "--out", str(tmp_path / "out")])
    err = capsys.readouterr()
    assert code == 2
    assert "Traceback" not in err.out + err.err
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["outcome"] == "error" and "no_such_edge" in summary["reason"]
    assert not (tmp_path / "out" / "log.parquet").exists()


def test_uas_positions_may_be_given_as_lon_lat(berlin):
    lon, lat = 13.5292053, 52.4336258  # the depot (1220, 1040) of the Berlin scenario
    geo = load_scenario(
        BERLIN,
        {
            "uas.start_lonlat": [lon, lat],
            "uas.landing_lonlat": [lon, lat],
            "uas.abort_lonlat": [lon, lat],
        },
    )
    world = make_world(geo, 0)
    try:
        x, y = world.lonlat_to_xy(lon, lat)
    finally:
        world.close()
    assert np.hypot(x - 1220.0, y - 1040.0) < 1.0
    s_geo = run_scenario(geo, 0).summary
    s_xy = run_scenario(berlin, 0).summary
    assert s_geo["outcome"] == s_xy["outcome"] and s_geo["decision"] == s_xy["decision"]
    assert s_geo["final_position_m"] == pytest.approx([x, y], abs=1.0)


def _flown_step_by_step(scenario, seed, before_each_step):
    """Fly one mission as the fleet's clock does, calling `before_each_step(mission)` before
    every step; the mission, ended."""
    world = make_world(scenario, seed)
    try:
        mission = build_mission(scenario, world, load_profile(scenario, world))
        obs = world.reset()
        for _ in range(scenario.mission.warmup_steps):
            obs = world.step()
            mission._learn(obs)
        mission.start(obs)
        while True:
            before_each_step(mission)
            if not mission.step():
                return mission
            mission.observe(world.step())
    finally:
        world.close()


def test_the_risk_known_before_planning_is_the_one_the_step_logs(berlin):
    """Before a deciding step plans, its ρ is known (the flyable worst case reads no plan): the
    very number the step then logs, on the bound's shape or, when it decides, the decision
    plans' own.  The robust variant's ρ reads its plan's recourse: not known before."""
    assert berlin.risk.worst_case == "flyable"
    seen: list[tuple[tuple[float, ...] | None, str]] = []

    def note(mission):
        seen.append((mission.risk_before_planning_J(), mission.phase))

    checked = decided = 0
    for seed in (0, 1):
        seen.clear()
        mission = _flown_step_by_step(berlin, seed, note)
        for (before, phase), row in zip(seen, mission.result().log, strict=True):
            if phase != "deciding":
                assert before is None
                continue
            assert before is not None and len(before) == 2  # the calibrated shape has both
            if not row.plan_ok:
                continue
            if row.rho_J == before[0]:
                checked += 1
            else:
                assert row.rho_J == before[1], (row.time_s, row.rho_J, before)
                decided += 1
    assert checked >= 20 and decided >= 1

    robust = dataclasses.replace(berlin, planner=dataclasses.replace(berlin.planner, kind="robust"))
    answers = []
    _flown_step_by_step(robust, 0, lambda m: answers.append(m.risk_before_planning_J()))
    assert answers and all(a is None for a in answers)
