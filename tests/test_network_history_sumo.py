"""The network speed table with real SUMO, on the generated `grid` (300 m blocks, traffic
lights): what it measures, the mission that flies on it, the cache key and the refusals; and,
without SUMO, resuming and the lock.

One small table is made per module (2 runs of 400 s of traffic) in a temporary user cache.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re
import shutil
import threading
import time

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.cli import main as cli
from rdv_sumo.history import network_make
from rdv_sumo.history.network import FORMAT, NetworkTable, read_table, write_table
from rdv_sumo.history.network_make import (
    TableRequest,
    locked,
    make_table,
    table_key,
    validate_table,
    validation_summary,
)
from rdv_sumo.mission.build import load_profile, make_world, run_scenario
from rdv_sumo.mission.network_profiles import table_for_mission, table_request
from rdv_sumo.mission.scenario import ScenarioError, load_scenario
from rdv_sumo.worlds.sumo.config import SumoWorldConfig

REPO = pathlib.Path(__file__).resolve().parent.parent
GRID = REPO / "scenarios" / "grid.toml"
SMALL = {
    "history": {"kind": "network", "runs": 2},
    "sumo.demand.periods": [[0.0, 700.0, 600.0]],
    "regression.model": "paper",
    "planner.variance_weight": 1.0,
    "mission.max_duration_s": 400.0,
}


@pytest.fixture(scope="module", autouse=True)
def user_cache(tmp_path_factory: pytest.TempPathFactory):
    """Tables, networks and demand go to a temporary user cache."""
    with pytest.MonkeyPatch.context() as mp:
        root = tmp_path_factory.mktemp("cache")
        mp.setenv("RDV_SUMO_CACHE", str(root))
        yield root


def small_scenario(**extra):
    return load_scenario(GRID, {**SMALL, **extra})


@pytest.fixture(scope="module")
def made(user_cache):
    """The small scenario's table, made on first use as a mission would make it."""
    scenario = small_scenario()
    world = make_world(scenario, 0)
    table, path = table_for_mission(scenario, world, progress=False)
    return scenario, world, table, path


@pytest.mark.sumo
def test_the_table_has_fine_bins_and_a_queue_before_each_light(made) -> None:
    import sumolib

    scenario, world, table, path = made
    assert path.name == "table.parquet" and path.parent.name == table_key(
        table_request(scenario, world)
    )
    assert table.bin_m <= 25.0 and table.meta["format"] == FORMAT
    net = sumolib.net.readNet(str(world.network_path))
    approach, middle = [], []  # count-weighted speeds of the last bin and of the mid-edge bins
    for edge in net.getEdges():
        if edge.getToNode().getType() != "traffic_light" or edge.getLength() < 200.0:
            continue
        rows = table.frame[table.frame["edge"] == edge.getID()]
        last = math.ceil(edge.getLength() / table.bin_m) - 1
        assert rows["bin"].max() <= last
        end, mid = rows[rows["bin"] == last], rows[rows["bin"].between(last // 2 - 1, last // 2)]
        if end["count"].sum() >= 30 and mid["count"].sum() >= 30:
            approach.append(np.average(end["mean_mps"], weights=end["count"]))
            middle.append(np.average(mid["mean_mps"], weights=mid["count"]))
    assert len(approach) >= 10
    # cars queue at the stop line: the last 20 m are driven at well under mid-block speed
    assert np.mean(approach) < 0.6 * np.mean(middle)
    assert np.mean(middle) > 8.0


@pytest.mark.sumo
def test_the_composed_profile_flies_the_paper_model(made) -> None:
    scenario, world, _, _ = made
    profile = load_profile(scenario, world)
    limits = world.default_profile()
    # the lights and the traffic make the composed car slower than the limit walk
    assert profile.t_s[-1] > 1.15 * limits.t_s[-1]
    assert profile.t_s[0] == pytest.approx(scenario.mission.time_step_s)
    result = run_scenario(scenario)
    assert result.record.outcome == "rendezvous", result.record.reason
    assert result.record.decision == "proceed" and result.record.decision_time_s > 5.0


@pytest.mark.sumo
def test_composed_travel_times_hold_on_held_out_routes(made) -> None:
    scenario, world, table, _ = made
    results = validate_table(table_request(scenario, world), table, routes=5, probes_per_route=2)
    summary = validation_summary(results)
    assert summary["arrived"] >= 8
    # stated bound: the composed travel time is within 20 % of a probe's on average (drivers
    # differ by ±10 % in speed factor and meet the lights at any phase), and it beats the
    # speed-limit walk, which ignores the lights
    assert summary["mape"] < 0.20
    assert summary["mae_s"] < 0.6 * summary["limits_mae_s"]


@pytest.mark.sumo
def test_the_key_follows_the_network_bytes_and_the_demand(made, tmp_path) -> None:
    scenario, world, _, _ = made
    request = table_request(scenario, world)
    copy = tmp_path / "grid.net.xml"
    shutil.copy(world.network_path, copy)
    assert table_key(dataclasses.replace(request, network_path=copy)) == table_key(request)
    with open(copy, "a") as fh:
        fh.write("<!-- edited -->\n")
    assert table_key(dataclasses.replace(request, network_path=copy)) != table_key(request)
    busier = dataclasses.replace(
        request.sumo, demand=dataclasses.replace(request.sumo.demand, scale=1.5)
    )
    assert table_key(dataclasses.replace(request, sumo=busier)) != table_key(request)
    assert table_key(small_scenario_request(runs=3)) != table_key(request)


def small_scenario_request(**history) -> TableRequest:
    scenario = small_scenario(history={**SMALL["history"], **history})
    with make_world(scenario, 0) as world:
        return table_request(scenario, world)


@pytest.mark.sumo
def test_another_networks_or_other_traffics_table_is_refused(made, tmp_path) -> None:
    scenario, world, table, _ = made
    foreign = NetworkTable(table.frame, {**table.meta, "network_sha256": "0" * 64})
    write_table(tmp_path / "foreign.parquet", foreign)
    other = small_scenario(
        history={"kind": "network", "runs": 2, "file": str(tmp_path / "foreign.parquet")}
    )
    with pytest.raises(
        ScenarioError, match=r"made on network .*`rdv-sumo history .* --network-table --out "
    ):
        load_profile(other, world)
    busier = small_scenario(
        history={"kind": "network", "runs": 2, "file": str(tmp_path / "made.parquet")},
        **{"sumo.demand.scale": 2.0},
    )
    write_table(tmp_path / "made.parquet", table)
    with pytest.raises(ScenarioError, match=r"other traffic.*--network-table"):
        load_profile(busier, world)
    missing = small_scenario(history={"kind": "network", "file": str(tmp_path / "none.parquet")})
    with pytest.raises(ScenarioError, match=r"does not exist; make it with `rdv-sumo history"):
        load_profile(missing, world)


@pytest.mark.sumo
def test_cli_makes_and_validates(made, tmp_path, capsys) -> None:
    scenario, _, _, _ = made
    text = GRID.read_text()
    text = text.replace('kind = "speed_limits"', 'kind = "network"\nruns = 2', 1)
    text = re.sub(r"periods = \[\[.*\]\]", "periods = [[0.0, 700.0, 600.0]]", text, count=1)
    path = tmp_path / "grid_small.toml"
    path.write_text(text)
    out = tmp_path / "grid_table.parquet"
    code = cli.main(
        ["history", str(path), "--network-table", "--out", str(out), "--validate-routes", "2"]
        + ["--no-progress"]
    )
    printed = capsys.readouterr().out
    assert code == 0
    assert read_table(out).meta["key"] == table_key(
        table_request(scenario, make_world(scenario, 0))
    )
    assert re.search(r"^table      grid: \d+ bins \(20 m × 1 time bins\)", printed, re.M)
    assert re.search(r"^validation \d+/4 probes on 2 held-out routes", printed, re.M)


# --- without SUMO: resuming and the lock ------------------------------------------------------


def _fake_request(tmp_path: pathlib.Path) -> TableRequest:
    net = tmp_path / "fake.net.xml"
    net.write_text("<net/>\n")
    return TableRequest(SumoWorldConfig(), ("e",), net, 1.0, (0.0,), runs=3)


def _fake_frame(seed: int) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "edge": ["a", "a"],
            "bin": np.array([0, 1], dtype=np.int32),
            "time_bin": np.zeros(2, dtype=np.int32),
            "count": np.array([10, 20]),
            "mean_mps": [5.0 + seed % 3, 9.0],
            "std_mps": [1.0, 2.0],
        }
    )


def test_make_resumes_from_the_saved_runs(tmp_path, monkeypatch) -> None:
    calls = []

    def fake_measure(request, run_seed):
        calls.append(run_seed)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed during the second run
        return _fake_frame(run_seed)

    monkeypatch.setattr(network_make, "measure_run", fake_measure)
    request, folder = _fake_request(tmp_path), tmp_path / "table"
    with pytest.raises(KeyboardInterrupt):
        make_table(request, folder, progress=False)
    assert sorted(p.name for p in folder.glob("run-*.parquet")) == ["run-000.parquet"]
    first = calls[0]
    calls.clear()
    monkeypatch.setattr(network_make, "measure_run", lambda r, s: calls.append(s) or _fake_frame(s))
    table = make_table(request, folder, progress=False)
    assert len(calls) == 2 and first not in calls  # runs 1 and 2 only
    assert table.meta["run_seeds"][0] == first
    assert table.cell("a", 1, 0)[0] == 60 and not list(folder.glob("run-*.parquet"))


def test_a_second_maker_waits_for_the_first(tmp_path, monkeypatch) -> None:
    request, folder = _fake_request(tmp_path), tmp_path / "table"
    monkeypatch.setattr(network_make, "measure_run", lambda r, s: pytest.fail("made twice"))
    holding = threading.Event()

    def first_maker() -> None:
        with locked(folder, progress=False):
            holding.set()
            time.sleep(0.5)
            frame = _fake_frame(0)
            write_table(
                folder / "table.parquet",
                NetworkTable(
                    frame, {"format": FORMAT, "bin_m": 20.0, "time_bins_s": [0.0], "mark": 1}
                ),
            )

    thread = threading.Thread(target=first_maker)
    thread.start()
    holding.wait()
    start = time.perf_counter()
    table = make_table(request, folder, progress=False)
    thread.join()
    assert time.perf_counter() - start > 0.3 and table.meta["mark"] == 1


def test_a_network_alone_takes_the_default_scenarios_traffic() -> None:
    from rdv_sumo.cli.history import _table_scenario

    scenario = _table_scenario("corridor")
    default = load_scenario(REPO / "scenarios" / "berlin_adlershof.toml")
    assert scenario.world_config.network == "corridor" and scenario.name == "corridor"
    assert scenario.world_config.demand == default.world_config.demand
    assert not scenario.world_config.target.has_origin
    with pytest.raises(ScenarioError, match="neither a scenario file nor a shipped scenario"):
        _table_scenario("no_such_map")
