"""The Python API (`import rdv_sumo as rs`): every entry point documented, overrides as the
command line's --set, results in memory until saved, and the same files as the command line."""

from __future__ import annotations

import inspect
import json
import subprocess
import sys
from pathlib import Path

import pytest

import rdv_sumo as rs
from rdv_sumo.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
ENTRY_POINTS = [
    name
    for name in rs.__all__
    if inspect.isfunction(getattr(rs, name)) and getattr(rs, name).__module__ == "rdv_sumo.api"
]


def test_every_name_in_all_resolves():
    for name in rs.__all__:
        assert getattr(rs, name) is not None, name
    assert {"load_scenario", "run", "run_fleet", "batch", "report", "calibrate"} <= set(
        ENTRY_POINTS
    )
    assert rs.PlannerConfig.__module__ == "rdv_sumo.core.planner"


@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_every_entry_point_has_args_returns_and_an_example(name):
    doc = inspect.getdoc(getattr(rs, name)) or ""
    assert "Returns:" in doc and "Example:" in doc and ">>> " in doc, name
    if inspect.signature(getattr(rs, name)).parameters:
        assert "Args:" in doc, name


def test_help_of_run_from_a_fresh_interpreter():
    code = "import rdv_sumo as rs; help(rs.run)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    for word in ("Args:", "seed:", "Returns:", "MissionRun", "Example:", "rs.run("):
        assert word in done.stdout


def test_importing_the_package_is_cheap():
    code = (
        "import sys, rdv_sumo as rs; rs.run; rs.batch; rs.history; "
        "print(sorted(m for m in ('numpy', 'casadi', 'pandas', 'matplotlib') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_the_subpackages_and_the_functions_of_the_same_name():
    from rdv_sumo.batch.run import run_batch  # noqa: F401
    from rdv_sumo.history.store import History  # noqa: F401

    assert inspect.isfunction(rs.batch) and inspect.isfunction(rs.history)


def test_overrides_are_dotted_keys_or_tables_like_set():
    dotted = rs.load_scenario(
        "paper_low_risk", **{"planner.kind": "robust", "risk.max_risk_J": 9.0}
    )
    nested = rs.load_scenario(
        "paper_low_risk", planner={"kind": "robust"}, risk={"max_risk_J": 9.0}
    )
    assert dotted == nested
    assert dotted.planner.kind == "robust" and dotted.risk.max_risk_J == 9.0
    assert rs.load_scenario("paper_low_risk", seed=7).seed == 7
    assert rs.parse_assignment("risk.max_risk_J=9.0") == ("risk.max_risk_J", 9.0)
    with pytest.raises(rs.UserError, match=r"\[planner\]: unknown key 'knd'"):
        rs.load_scenario("paper_low_risk", planner={"knd": "robust"})
    with pytest.raises(rs.UserError, match="is neither a scenario file nor a shipped scenario"):
        rs.load_scenario("paper_medium_risk")


def test_a_fleet_scenario_loads_as_one_and_is_refused_by_run():
    fs = rs.load_scenario("berlin_fleet", **{"fleet.cars": 12})
    assert isinstance(fs, rs.FleetScenario) and fs.fleet.cars == 12
    with pytest.raises(rs.UserError, match="rs.run_fleet"):
        rs.run(fs)
    with pytest.raises(rs.UserError, match=r"missing table \[fleet\]"):
        rs.run_fleet("paper_low_risk")


def test_shipped_scenarios_and_sweeps_by_name():
    assert rs.scenarios()["paper_low_risk"].is_file()
    sweep = rs.load_sweep("example")
    assert len(sweep.tasks) == 6
    assert {t.source for t in sweep.tasks} == {str(rs.scenarios()["paper_high_risk"].resolve())}


def test_a_run_stays_in_memory_and_saves_what_the_command_line_writes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = rs.run("paper_low_risk", seed=1)
    assert list(tmp_path.iterdir()) == []  # nothing written
    assert result.outcome == result.summary["outcome"] == "rendezvous"
    assert len(result.log) > 10 and result.log["time_s"].is_monotonic_increasing
    assert result.log["energy_J"].iloc[0] > result.log["energy_J"].iloc[-1]
    fig = result.plot_map()
    assert fig.axes and fig.axes[0].get_xlabel()
    written = result.save(tmp_path / "api")
    assert written[0] == "summary.json" and "map.png" in written and "log.parquet" in written
    assert main(["run", "paper_low_risk", "--seed", "1", "--out", str(tmp_path / "cli")]) == 0
    cli = sorted(p.name for p in (tmp_path / "cli").iterdir())
    assert sorted(p.name for p in (tmp_path / "api").iterdir()) == cli
    for name in ("summary.json", "scenario.json"):
        assert (tmp_path / "api" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes()
    assert json.loads((tmp_path / "api" / "summary.json").read_text())["seed"] == 1


def test_a_batch_without_a_folder_runs_in_a_temporary_one(tmp_path):
    data = {"base": "paper_low_risk", "grid": {"seed": [0, 1]}}
    from rdv_sumo.batch.sweep import parse_sweep

    done = rs.batch(parse_sweep(data, tmp_path), workers=1, progress=False)
    folder = done.out_dir
    assert folder.is_dir() and sorted(done.rows["seed"]) == [0, 1]
    assert set(done.rows["outcome"]) == {"rendezvous"}
    kept = done.save(tmp_path / "kept")
    assert sorted(p.name for p in (kept / "rows").iterdir()) == sorted(
        p.name for p in (folder / "rows").iterdir()
    )
    report = done.report(figures=False, reference=None)
    assert "2 of 2 missions" in report.text
    del done, report
    import gc

    gc.collect()
    assert not folder.exists()  # the temporary folder went with its result


def test_the_docstring_examples(tmp_path, monkeypatch):
    """The examples of every entry point's docstring run and give what they show (the long
    ones, a batch and a fleet, are marked to be skipped: examples/ runs those)."""
    import doctest

    import rdv_sumo.api

    monkeypatch.chdir(tmp_path)  # the examples that save write here
    failed, tried = doctest.testmod(rdv_sumo.api, optionflags=doctest.ELLIPSIS)
    assert failed == 0 and tried >= 15
    assert (tmp_path / "map.png").is_file()
    assert (tmp_path / "out" / "paper_low_risk" / "summary.json").is_file()
