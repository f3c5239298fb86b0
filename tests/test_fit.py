"""`rdv-sumo fit`: one calibration file for a network and its traffic, that missions find by
themselves, refused for other traffic; the fit's stages resume where they stopped."""

from __future__ import annotations

import json
import pathlib
import shutil

import pandas as pd
import pytest

import rdv_sumo as rs
from rdv_sumo.batch.fit import _world
from rdv_sumo.cli.main import main
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.mission.calibration import (
    Calibration,
    CalibrationFileError,
    cache_path,
    calibration_key,
    write_calibration,
)
from rdv_sumo.mission.profiles import shape_for_mission, spread_for_mission
from rdv_sumo.mission.scenario import ScenarioError
from rdv_sumo.worlds.sumo.networks import resolve_network

from conftest import fails


@pytest.fixture(autouse=True)
def _own_cache(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RDV_SUMO_CACHE", str(tmp_path / "cache"))


def _scenario(name: str = "berlin_adlershof", **overrides):
    return rs.load_scenario(name, **overrides)


def _file_for(scenario, path: pathlib.Path, q: float = 12.0) -> pathlib.Path:
    world = _world(scenario)
    key = calibration_key(scenario, world)
    meta = {"key": key, "network": scenario.world_config.network, "network_file": "x.net.xml"}
    write_calibration(path, Calibration(ProcessSpread(q, 20.0), None, meta))
    return path


def test_a_calibration_file_for_other_traffic_is_refused(tmp_path: pathlib.Path) -> None:
    """Made for Berlin at its demand: refused by Berlin at twice the demand and by the grid,
    each naming the fit that makes the right file; read by the traffic it was made for."""
    f = _file_for(_scenario(), tmp_path / "berlin.json")
    same = _scenario(**{"regression.calibration": str(f)})
    assert spread_for_mission(same, _world(same)) == ProcessSpread(12.0, 20.0)
    assert shape_for_mission(same, _world(same)) is None  # fitted without one: a Gaussian
    for other in (
        _scenario(**{"regression.calibration": str(f), "sumo.demand.scale": 2.0}),
        _scenario("grid", **{"regression.calibration": str(f)}),
    ):
        with pytest.raises(CalibrationFileError) as err:
            spread_for_mission(other, _world(other))
        text = str(err.value)
        assert "was fitted for network 'berlin_adlershof'" in text
        assert f"`rdv-sumo fit {other.source} --out {f}`" in text


def test_a_missing_or_broken_calibration_file_names_the_fit(tmp_path: pathlib.Path) -> None:
    missing = _scenario(**{"regression.calibration": str(tmp_path / "none.json")})
    with pytest.raises(CalibrationFileError, match=r"does not exist; make it with `rdv-sumo fit"):
        spread_for_mission(missing, _world(missing))
    (tmp_path / "bad.json").write_text("{not json")
    bad = _scenario(**{"regression.calibration": str(tmp_path / "bad.json")})
    with pytest.raises(CalibrationFileError, match=r"cannot be read .*rdv-sumo fit"):
        spread_for_mission(bad, _world(bad))


def test_the_cache_file_is_found_and_a_new_network_without_one_names_the_fit(
    tmp_path: pathlib.Path,
) -> None:
    """A network the registry does not know (Berlin's file under another name): no spread
    anywhere names `rdv-sumo fit`; once its file is in the cache, missions read it."""
    net = tmp_path / "my_city.net.xml"
    shutil.copy(resolve_network("berlin_adlershof"), net)
    s = _scenario(**{"sumo.network": str(net)})
    with pytest.raises(ScenarioError, match=r"none is fitted; fit it with `rdv-sumo fit "):
        spread_for_mission(s, _world(s))
    _file_for(s, cache_path(s, _world(s)), q=7.5)
    assert spread_for_mission(s, _world(s)).speed_var_m2ps2 == 7.5


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["grid", "--fit-seeds", "900:990", "--rounds", "2"], "fitting seeds lie below 1000"),
        (["grid", "--eval-seeds", "10:20"], "--eval-seeds must be seeds ≥ 1000"),
        (["grid", "--fit-seeds", "5"], "--fit-seeds takes a range A:B"),
        (["paper_high_risk"], "fits a SUMO network's traffic"),
    ],
)
def test_fit_refuses_settings_it_cannot_fit_with(argv, says, capsys) -> None:
    assert says in fails(["fit", *argv], capsys)


@pytest.mark.sumo
def test_fit_makes_a_file_the_missions_read_and_resumes(tmp_path: pathlib.Path, capsys) -> None:
    work = tmp_path / "work"
    argv = ["fit", "grid", "--routes", "2", "--runs", "1", "--fit-seeds", "200:206"]
    argv += ["--rounds", "2", "--eval-seeds", "1000:1002", "--work", str(work), "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    report = json.loads(out.strip().splitlines()[-1])
    assert set(report["stages"]) == {"history", "spread", "round_1", "round_2", "evaluate"}
    assert [r["seeds"] for r in report["rounds"]] == ["200:206", "206:212"]
    assert report["evaluation"]["runs"] == 2 and report["evaluation_seeds"] == "1000:1002"
    s = _scenario("grid")
    file = cache_path(s, _world(s))
    assert f"file       {file}" in out
    stored = json.loads(file.read_text())
    spread = json.loads((work / "spread.json").read_text())
    assert stored["spread"]["speed_var_m2ps2"] == spread["speed_var_m2ps2"] > 0
    # round 1's shape, the one measured on held-out seeds (round 2's block), is the file's
    assert report["rounds"][0]["chosen"] and "chosen" not in report["rounds"][1]
    assert (
        report["rounds"][0]["held_out_coverage_95"] == report["rounds"][1]["coverage_95_all_plans"]
    )
    assert stored["shape"] == json.loads((work / "round-1.json").read_text())["shape"]
    assert stored["key"] == calibration_key(s, _world(s))
    # the missions of the scenario read it, and say so in their summary
    assert shape_for_mission(s, _world(s)).to_dict() == stored["shape"]
    # run again: every stage is read back, no mission is flown again
    flown = sorted(p.name for p in work.rglob("summary.json"))
    assert main(argv) == 0
    again = capsys.readouterr().out
    for stage in ("history   ", "spread    ", "round-1   ", "round-2   ", "evaluate-"):
        assert f"{stage}" in again and again.count("done before") == 5
    assert sorted(p.name for p in work.rglob("summary.json")) == flown
    assert json.loads(file.read_text())["shape"] == stored["shape"]
    # other settings never read these stages back
    other = [*argv[:3], "3", *argv[4:]]  # --routes 3
    assert "holds a fit with other traffic, settings" in fails(other, capsys)


@pytest.mark.sumo
def test_a_mission_cut_once_scored_makes_the_same_forecasts() -> None:
    """`[mission] end_when_scored`: the fit's rounds fly only until every deciding plan can be
    scored; the forecasts are those of the whole mission, the flight a fraction of it."""
    from rdv_sumo.batch.calibrate import forecasts_of_run

    whole = rs.run("berlin_adlershof", seed=7, progress=False)
    scenario = rs.load_scenario("berlin_adlershof", **{"mission.end_when_scored": True})
    cut = rs.run(scenario, seed=7, progress=False)
    assert cut.outcome == "cut" and whole.outcome in ("rendezvous", "abort")
    assert cut.summary["decision_time_s"] == whole.summary["decision_time_s"]
    assert cut.summary["mission_time_s"] < 0.5 * whole.summary["mission_time_s"]
    a = forecasts_of_run("whole", whole.summary, whole.log)
    b = forecasts_of_run("cut", cut.summary, cut.log)
    assert len(a) >= 10
    pd.testing.assert_frame_equal(a.drop(columns="run"), b.drop(columns="run"))


def test_berlin_with_its_network_history_reads_the_shipped_calibration() -> None:
    """networks/calibration/ holds files `rdv-sumo fit` made (each names its command); the
    scenario whose traffic and history a file was fitted for finds it by its key."""
    from rdv_sumo.shipped import shipped_dir

    shipped = json.loads(
        (shipped_dir("networks") / "calibration" / "berlin_adlershof-network.json").read_text()
    )
    assert shipped["command"] == "rdv-sumo fit berlin_adlershof --set history.kind=network"
    s = _scenario(**{"history.kind": "network"})
    assert shipped["key"] == calibration_key(s, _world(s))
    assert spread_for_mission(s, _world(s)).speed_var_m2ps2 == shipped["spread"]["speed_var_m2ps2"]
    assert shape_for_mission(s, _world(s)).to_dict() == shipped["shape"]
    # the default Berlin scenario (speed limits) is other traffic for it: not read
    plain = _scenario()
    assert (
        spread_for_mission(plain, _world(plain)).speed_var_m2ps2
        != shipped["spread"]["speed_var_m2ps2"]
    )
