"""Fleet runs: many ride-share cars, depots of drones and orders in one real SUMO run on the
Berlin-Adlershof network (no mocks)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.batch.sweep import SweepError, load_sweep
from rdv_sumo.cli.main import main
from rdv_sumo.errors import UserError
from rdv_sumo.fleet.config import load_fleet_scenario, parse_fleet_scenario
from rdv_sumo.fleet.run import FleetRun, with_fleet
from rdv_sumo.mission.scenario import ScenarioError, read_toml, resolve_scenario_path
from rdv_sumo.outputs import atomic_path
from rdv_sumo.viz.rundata import RunData

SMALL = {
    "fleet.cars": 40,
    "fleet.route_pool": 80,
    "fleet.stagger_s": 40.0,
    "fleet.duration_s": 30.0,
    "fleet.drain_s": 100.0,
    "fleet.order_rate_per_h": 1200.0,
    "fleet.turnaround_s": 10.0,
}


def _small_file(tmp_path, name="small.toml"):
    """berlin_fleet.toml with a small fleet (2 drones per depot), written beside the test."""
    text = resolve_scenario_path("berlin_fleet").read_text()
    for dotted, value in SMALL.items():
        key = dotted.split(".")[1]
        text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {value!r} ", text)
        assert n == 1, key
    text = re.sub(r"(?m)^drones = \d+", "drones = 2", text)
    path = tmp_path / name
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory):
    """The command as run by hand, its progress bar on (stderr, captured): the batch test
    below finds the same bytes from a worker without one."""
    tmp = tmp_path_factory.mktemp("fleet")
    path = _small_file(tmp)
    out = tmp / "run"
    assert main(["fleet", str(path), "--seed", "3", "--out", str(out), "--strict"]) == 0
    return path, out


@pytest.mark.sumo
def test_a_fleet_run_writes_every_file_and_delivers(fleet_run):
    _, out = fleet_run
    for name in ("orders.parquet", "tracks.parquet", "summary.json", "map.png", "timeline.png"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    orders = pd.read_parquet(out / "orders.parquet")
    assert s["orders"] == len(orders) > 0
    counts = orders["outcome"].value_counts().to_dict()
    for k in ("delivered", "aborted", "missed", "failed", "open"):
        assert s[k] == counts.get(k, 0)
    assert s["delivered"] >= 1 and s["battery_failures"] == 0 and s["failed"] == 0
    assert s["mission_errors"] == 0
    done = orders[orders["outcome"] == "delivered"]
    assert (done["release_time_s"] <= done["drop_time_s"]).all()
    assert (done["drop_time_s"] < done["delivery_time_s"]).all()
    assert (done["energy_J"] > 0).all() and done["car"].str.startswith("ride_").all()
    assert done["dispatch"].str.startswith("cheapest acceptable plan").all()
    assert s["deliveries_per_hour"] == pytest.approx(s["delivered"] * 3600 / s["duration_s"])
    # one planner built per size of the route and ψ tables, forked onto every other route
    assert 1 <= s["planner_builds"] <= 3 < orders["car"].nunique()


@pytest.mark.sumo
def test_tracks_hold_every_drone_at_every_step_and_all_land(fleet_run):
    _, out = fleet_run
    s = json.loads((out / "summary.json").read_text())
    tracks = pd.read_parquet(out / "tracks.parquet")
    steps = tracks["time_s"].nunique()
    assert len(tracks) == steps * s["drones"] and tracks["drone"].nunique() == s["drones"]
    assert (tracks["energy_J"] >= 0).all()
    last = tracks[tracks["time_s"] == tracks["time_s"].max()]
    assert last["phase"].isin(["landed", "turnaround"]).all()  # nobody left in the air
    airborne = tracks[~tracks["phase"].isin(["landed", "turnaround"])].groupby("time_s").size()
    assert int(airborne.max()) == s["concurrent_missions_max"] >= 1
    # every drone is back at its own depot (each drone's planner is a fork for its depot)
    depots = {d["name"]: d["position_m"] for d in read_toml(fleet_run[0])["fleet"]["depots"]}
    for _, row in last.iterrows():
        depot = depots[row["drone"].rsplit("-", 1)[0]]
        assert math.hypot(row["x_m"] - depot[0], row["y_m"] - depot[1]) < 1.5, row["drone"]


@pytest.mark.sumo
def test_every_fleet_mission_has_a_run_folder_that_calibrate_reads(fleet_run, capsys):
    _, out = fleet_run
    s = json.loads((out / "summary.json").read_text())
    folders = sorted(p for p in (out / "missions").iterdir() if p.is_dir())
    assert len(folders) == s["missions_flown"]
    one = json.loads((folders[0] / "summary.json").read_text())
    assert one["car"].startswith("ride_") and one["scenario"] == "berlin_fleet"
    assert one["residual_shape"]["decision"]  # the city default: the calibrated model
    log = pd.read_parquet(folders[0] / "log.parquet")
    assert {"pred_theta_lo_m", "pred_theta_var_paper_m2", "car_theta_true_m"} <= set(log)
    run = RunData.load(folders[0])  # a whole run folder: animate and export read it as it is
    assert run.network_file().is_file() and len(run.route) >= 2
    flown = json.loads((out / "scenario.json").read_text())
    assert flown["resolved"]["depots"]["west"] == [700.0, 1600.0]
    assert Path(flown["resolved"]["network_file"]).is_file()
    capsys.readouterr()
    assert main(["calibrate", str(out), "--no-figures", "--out", str(out.parent / "cal")]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-2])
    assert 1 <= report["runs"] <= len(folders)
    assert report["all_plans"]["forecasts"] >= report["runs"]


@pytest.mark.sumo
def test_a_batch_of_fleets_gives_the_same_files_as_the_fleet_command(fleet_run, tmp_path):
    """`rdv-sumo batch` sweeps fleet scenarios, one fleet run per task in a worker process:
    the same seed gives the same files as `rdv-sumo fleet` (in and across processes), the
    row holds the fleet's summary, and the report sums the runs."""
    path, out = fleet_run
    sweep = tmp_path / "fleets.toml"
    sweep.write_text(f'name = "fleets"\nbase = "{path}"\n[grid]\nseed = [3]\n')
    batch = tmp_path / "batch"
    args = ["batch", str(sweep), "--out", str(batch), "--workers", "1", "--keep-logs"]
    assert main([*args, "--no-progress"]) == 0
    again = batch / "runs" / "berlin_fleet-3"
    assert (again / "summary.json").read_bytes() == (out / "summary.json").read_bytes()
    for name in ("orders.parquet", "tracks.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(again / name), pd.read_parquet(out / name))
    rows = pd.read_parquet(batch / "rows")
    summary = json.loads((out / "summary.json").read_text())
    assert len(rows) == 1 and rows["outcome"][0] == "done"
    keys = ("orders", "delivered", "battery_failures", "mission_errors", "concurrent_missions_max")
    for key in keys:
        assert rows[key][0] == summary[key], key
    assert json.loads(rows["extra_json"][0])["world"] == summary["world"]
    assert main(["report", str(batch), "--no-figures"]) == 0
    report = (batch / "report" / "report.txt").read_text()
    assert "1 of 1 fleet runs" in report and "battery failures" in report
    assert "mission errors" in report
    groups = pd.read_csv(batch / "report" / "groups.csv")
    assert groups["delivered"][0] == summary["delivered"]
    assert groups["mission_errors"][0] == summary["mission_errors"] == 0
    assert groups["deliveries_per_hour"][0] == pytest.approx(summary["deliveries_per_hour"])


def test_a_sweep_runs_fleets_or_missions_not_both(tmp_path):
    fleet = resolve_scenario_path("berlin_fleet")
    plain = resolve_scenario_path("berlin_adlershof")
    sweep = tmp_path / "mixed.toml"
    sweep.write_text(f'base = ["{fleet}", "{plain}"]\n')
    with pytest.raises(SweepError, match="fleets or missions, not both"):
        load_sweep(sweep)
    sweep.write_text(f'base = "{fleet}"\n[grid]\n"fleet.order_rate_per_h" = [60.0, 120.0]\n')
    fleets = load_sweep(sweep)
    assert fleets.is_fleet and len(fleets.tasks) == 2
    assert ("deliveries_per_hour", "float64") in fleets.columns()
    assert ("rho_at_decision_J", "float64") not in fleets.columns()


@pytest.mark.sumo
def test_a_car_removed_sends_its_drone_home_and_the_others_fly_on(tmp_path):
    fs = load_fleet_scenario(_small_file(tmp_path), {})
    fs = with_fleet(fs, duration_s=20.0, drain_s=60.0)
    removed: dict[str, str] = {}

    def remove_first_target(run: FleetRun) -> None:
        if removed:
            return
        for d in run.drones:
            if d.mission is not None and d.mission.phase == "deciding" and run.t >= 3.0:
                run.world.remove_car(d.car)
                removed[d.drone_id] = d.car
                return

    run = FleetRun(fs, 3, on_step=remove_first_target, strict=True)
    result = run.run()
    assert removed, "no drone was flying towards a car"
    ((drone, car),) = removed.items()
    assert result.summary.world["car_events"]["removed"] >= 1
    mine = [t for t in result.tracks if t.drone == drone and t.car == car]
    assert mine[-1].phase == "aborting"  # it flew its abort path home ...
    assert result.summary.battery_failures == 0  # ... and landed, as did every other drone
    others = [o for o in result.orders if o.car != car]
    assert any(math.isfinite(o.drop_time_s) for o in others)  # the others flew on


def _break_one_mission(target: dict[str, int], *, home_too: bool = False):
    """An on_step hook: once at t >= 3 s, the first drone deciding on its car gets a mission
    whose next step raises (a defect in one drone's mission), and, with `home_too`, whose
    flight home raises as well; `target` learns the drone, its order and when it raises."""

    def boom() -> bool:
        raise RuntimeError("injected defect")

    def hook(run: FleetRun) -> None:
        if target or run.t < 3.0:
            return
        for d in run.drones:
            if d.mission is not None and d.mission.phase == "deciding":
                d.mission.step = boom  # this mission object only: the other drones' are intact
                if home_too:
                    d.mission.fly_home_step = boom
                target.update(drone=d.drone_id, order=d.order.order_id, raised_at=run.t + run.ts)
                return

    return hook


@pytest.mark.sumo
def test_a_mission_that_raises_is_a_mission_error_not_a_battery_failure(tmp_path, capsys):
    fs = with_fleet(load_fleet_scenario(_small_file(tmp_path), {}), duration_s=20.0, drain_s=60.0)
    target: dict = {}
    result = FleetRun(fs, 3, on_step=_break_one_mission(target), progress=True).run()
    assert target, "no drone was deciding on a car"
    s = result.summary
    assert s.mission_errors == 1 and s.battery_failures == 0 and s.failed == 1
    (error,) = result.mission_errors
    assert error.startswith(f"t = {target['raised_at']:g} s, {target['drone']}, ")
    assert error.endswith("mission raised RuntimeError: injected defect")
    (order,) = [o for o in result.orders if o.order_id == target["order"]]
    assert order.outcome == "failed"
    assert order.reason == f"{target['drone']}: mission raised RuntimeError: injected defect"
    assert order.energy_J > 0  # its flight out and home, charged on landing
    (log,) = [m for m in result.missions if m.summary["outcome"] == "error"]
    assert log.summary["drone"] == target["drone"] and log.summary["order_id"] == order.order_id
    assert log.summary["reason"] == "mission raised RuntimeError: injected defect"
    # from the step it raised in: flying home, then landed (energy left) and out of service
    mine = [t for t in result.tracks if t.drone == target["drone"]]
    after = [t for t in mine if t.time_s >= target["raised_at"] - 1e-9]
    assert after[0].phase == "returning" and after[-1].phase == "retired"
    assert {t.phase for t in after} == {"returning", "retired"}
    assert 0 < after[-1].energy_J < after[0].energy_J
    flying = ("deciding", "committed", "landing", "aborting")
    others = {
        t.drone for t in result.tracks if t.time_s > target["raised_at"] and t.phase in flying
    }
    assert others and target["drone"] not in others  # the others flew on
    bar = capsys.readouterr().err  # the progress bar's last state: the whole run
    last = bar.replace("\r", "\n").strip().splitlines()[-1]
    end = f"{result.summary.fleet_time_s:.0f}/{result.summary.fleet_time_s:.0f} s simulated"
    assert last.startswith("berlin_fleet: 100%|") and end in last
    assert f"airborne=0, delivered={s.delivered}]" in last


@pytest.mark.sumo
def test_a_drone_that_cannot_be_flown_home_after_its_mission_raised_is_a_battery_failure(
    tmp_path,
):
    fs = with_fleet(load_fleet_scenario(_small_file(tmp_path), {}), duration_s=20.0, drain_s=60.0)
    target: dict = {}
    result = FleetRun(fs, 3, on_step=_break_one_mission(target, home_too=True)).run()
    assert target, "no drone was deciding on a car"
    s = result.summary
    assert s.mission_errors == 1 and s.battery_failures == 1  # one defect; its drone is lost
    assert result.mission_errors[0].startswith(f"t = {target['raised_at']:g} s, ")
    mine = [t for t in result.tracks if t.drone == target["drone"]]
    after = [t.phase for t in mine if t.time_s >= target["raised_at"] - 1e-9]
    assert after[:2] == ["returning", "retired"] and set(after) == {"returning", "retired"}


@pytest.mark.sumo
def test_a_strict_fleet_raises_a_missions_error_with_where_it_happened(tmp_path):
    fs = with_fleet(load_fleet_scenario(_small_file(tmp_path), {}), duration_s=20.0, drain_s=60.0)
    target: dict = {}
    run = FleetRun(fs, 3, on_step=_break_one_mission(target), strict=True)
    with pytest.raises(RuntimeError, match="injected defect") as err:
        run.run()
    where = f"t = {target['raised_at']:g} s, {target['drone']}, order {target['order']}"
    assert any(
        note.startswith(f"raised by a fleet mission ({where}, car ride_")
        for note in err.value.__notes__
    )
    assert run.mission_errors == [] and run.battery_failures == 0


def test_the_fleet_report_sums_mission_errors_apart_from_battery_failures():
    from rdv_sumo.batch.report import fleet_group_table

    counts = dict(orders=4, delivered=2, aborted=1, missed=0, failed=1, open=0)
    run = dict(outcome="done", deliveries_per_hour=120.0, energy_per_delivery_J=9e3, **counts)
    run.update(concurrent_missions_max=3, battery_failures=1)
    rows = pd.DataFrame(
        [
            {**run, "size": "s", "mission_errors": 2},
            {**run, "size": "s", "mission_errors": 0},
            {**run, "size": "l", "mission_errors": 1},
            {**run, "size": "l"},  # a row written before fleets counted mission errors
            {"outcome": "error", "size": "l"},  # a fleet that could not run
        ]
    )
    small, large = fleet_group_table(rows, ["size"], None).to_dict("records")
    assert (small["runs"], small["battery_failures"], small["mission_errors"]) == (2, 2, 2)
    assert (large["runs"], large["errors"], large["battery_failures"]) == (2, 1, 2)
    assert math.isnan(large["mission_errors"])  # unknown, not 1: the old row's are unknown


def _fleet_data(**fleet):
    data = read_toml(resolve_scenario_path("berlin_fleet"))
    data["fleet"].update(fleet)
    return data


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"radius_m": 400.0}, "radius_m must lie in [1, 300]"),
        ({"colour": "red"}, "unknown key 'colour'"),
        ({"depots": []}, "at least one depot"),
        ({"order_rate_per_h": 0.0}, "no orders"),
        (
            {"orders": [{"release_s": 1.0, "depot": "east", "destination_m": [1.0, 2.0]}]},
            "names depot 'east'",
        ),
        ({"cars": "many"}, "'cars' must be an integer"),
    ],
)
def test_bad_fleet_tables_are_one_line_errors(change, words):
    with pytest.raises(ScenarioError) as err:
        parse_fleet_scenario(_fleet_data(**change), "x.toml")
    assert words in str(err.value) and "\n" not in str(err.value)
    assert str(err.value).startswith("x.toml")


def test_a_fleet_needs_a_fleet_table_and_a_depot_on_the_map(tmp_path):
    data = read_toml(resolve_scenario_path("berlin_adlershof"))
    with pytest.raises(ScenarioError, match=r"missing table \[fleet\]"):
        parse_fleet_scenario(data, "plain.toml")
    assert isinstance(ScenarioError("x"), UserError)
    fs = parse_fleet_scenario(_fleet_data(), "ok.toml")
    assert fs.fleet.drones == 90 and fs.fleet.radius_m <= 300


def test_a_fleet_scenario_given_to_run_says_to_use_fleet(capsys):
    assert main(["run", "berlin_fleet"]) == 2
    assert "run it with `rdv-sumo fleet" in capsys.readouterr().err


def test_orders_are_listed_ones_and_seeded_poisson_ones_in_release_order():
    import numpy as np

    from rdv_sumo.fleet.orders import order_schedule, poisson_bound

    listed = [{"release_s": 5.0, "depot": "south", "destination_m": [100.0, 200.0]}]
    fs = parse_fleet_scenario(_fleet_data(orders=listed, duration_s=600.0), "x.toml")
    points = np.arange(2 * poisson_bound(fs.fleet), dtype=float).reshape(-1, 2)

    def draw(seed):
        return order_schedule(fs.fleet, np.random.default_rng(seed), points)

    a, b, c = draw(1), draw(1), draw(2)
    assert [(o.release_time_s, o.depot, o.destination_m) for o in a] == [
        (o.release_time_s, o.depot, o.destination_m) for o in b
    ]
    assert [o.release_time_s for o in a] != [o.release_time_s for o in c]
    times = [o.release_time_s for o in a]
    assert times == sorted(times) and max(times) < 600.0
    assert [o.order_id for o in a] == list(range(len(a)))
    assert any(o.release_time_s == 5.0 and o.depot == "south" for o in a)
    expected = fs.fleet.order_rate_per_h * 600.0 / 3600.0  # 667 at 4000/h
    assert abs((len(a) - 1) - expected) < 4 * expected**0.5
    assert {o.depot for o in a} == {"north", "south", "west"}


@pytest.mark.sumo
def test_a_fleet_folder_animates_and_exports(fleet_run, tmp_path, capsys):
    """`rdv-sumo animate` and `export` on a fleet run's folder: one frame per fleet step,
    every drone flight and mission car as trips inside the network's lon/lat bounds."""
    from test_viz import _frames

    from rdv_sumo.viz.fleetdata import FleetRunData
    from rdv_sumo.viz.network import load_network_view

    _, out = fleet_run
    video = tmp_path / "fleet.mp4"
    assert main(["animate", str(out), "--out", str(video)]) == 0
    fleet = FleetRunData.load(out)
    count, first, last = _frames(video)
    assert count == len(fleet.times) and not np.array_equal(first, last)
    geo = tmp_path / "fleet.geojson"
    assert main(["export", str(out), "--geojson", "--out", str(geo)]) == 0
    data = json.loads(geo.read_text())
    kinds = [f["properties"]["kind"] for f in data["features"]]
    assert kinds.count("depot") == 3 and kinds.count("destination") == len(fleet.orders)
    assert kinds.count("uas") == len([f for f in fleet.flights() if len(f[2]) >= 2])
    assert kinds.count("car") >= 1
    lon0, lat0, lon1, lat1 = load_network_view(fleet.network_file()).lonlat_bounds()
    for f in data["features"]:
        geom = f["geometry"]
        coords = geom["coordinates"] if geom["type"] == "LineString" else [geom["coordinates"]]
        for c in coords:
            assert lon0 <= c[0] <= lon1 and lat0 <= c[1] <= lat1, c
        if f["properties"]["kind"] in ("uas", "car"):
            assert np.all(np.diff([c[3] for c in coords]) > 0)
    assert "frames" in capsys.readouterr().out


@pytest.mark.sumo
def test_fleet_cars_predict_from_the_network_table(tmp_path):
    """`[history] kind = "network"`: every car's profile is composed from the shipped Berlin
    table (made from this traffic), slower than its speed-limit walk, and the fleet delivers."""
    fs = load_fleet_scenario(_small_file(tmp_path), {"history.kind": "network"})
    fs = with_fleet(fs, duration_s=20.0, drain_s=60.0)
    seen: dict[str, tuple] = {}

    def compare(run: FleetRun) -> None:
        for car_id, model in run.models.models.items():
            if car_id not in seen:
                seen[car_id] = (model.profile, run.world.default_profile(car_id))

    result = FleetRun(fs, 3, on_step=compare).run()
    assert len(seen) >= 5
    for composed, limits in seen.values():
        assert composed.t_s[-1] > limits.t_s[-1]  # the lights and the traffic cost time
    assert any(math.isfinite(o.drop_time_s) for o in result.orders)
