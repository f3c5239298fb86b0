"""Scenario files: the paper scenarios load, and every kind of mistake is reported clearly."""

from __future__ import annotations

import copy
import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from rdv_sumo.cli.main import main
from rdv_sumo.core.uas import UASConfig
from rdv_sumo.mission.scenario import (
    ScenarioError,
    apply_overrides,
    from_table,
    load_scenario,
    parse_scenario,
    read_scenario,
    read_toml,
)

ROOT = Path(__file__).resolve().parents[1]
LOW = ROOT / "scenarios" / "paper_low_risk.toml"
HIGH = ROOT / "scenarios" / "paper_high_risk.toml"
LOW_TEXT = LOW.read_text()


def _write(tmp_path: Path, text: str, name: str = "broken.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _edit(pattern: str, repl: str, text: str = LOW_TEXT) -> str:
    new, n = re.subn(pattern, repl, text, count=1, flags=re.MULTILINE)
    assert n == 1, f"pattern {pattern!r} not found in the scenario text"
    return new


def _error(path: Path) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    return str(info.value)


# ----------------------------------------------------------------------------------------------
# The paper scenarios
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path, factor, noise", [(LOW, 1.1, 3.0), (HIGH, 1.3, 6.0)])
def test_paper_scenarios_load(path, factor, noise):
    sc = load_scenario(path)
    assert sc.name == path.stem
    assert sc.source == str(path)
    assert sc.world == "synthetic"
    assert sc.seed == 0
    assert sc.world_config.driver_speed_factor == factor
    assert sc.world_config.road_direction == (1.0, 1.0)
    assert sc.measurement.speed_noise_std_mps == noise
    assert sc.uas == UASConfig()  # the paper's values are the defaults
    assert sc.uas.max_speed_mps == pytest.approx(10.0 * 2**0.5, rel=1e-15)
    assert sc.planner.horizon_s == 200.0 and sc.planner.dwell_time_s == 1.0
    assert sc.planner.decision_time_s == 5.0
    assert sc.risk.max_risk_J == 200.0 and sc.risk.confidence_z == 1.96
    assert sc.regression.prior_mean == () and sc.regression.prior_variance == 200.0
    assert sc.history.kind == "linear_decay" and sc.history.decay_time_s == 200.0
    assert sc.mission.warmup_steps == 30 and sc.mission.time_step_s == 1.0
    assert sc.uas_lonlat == ()


def test_integers_are_accepted_for_numbers(tmp_path):
    p = _write(tmp_path, _edit(r"^initial_energy_J = 8000\.0", "initial_energy_J = 8000"))
    sc = load_scenario(p)
    assert sc.uas.initial_energy_J == 8000.0 and isinstance(sc.uas.initial_energy_J, float)


def test_prior_mean_list_is_converted(tmp_path):
    p = _write(tmp_path, _edit(r"^prior_mean = \[\]", "prior_mean = [0.0, 1]"))
    assert load_scenario(p).regression.prior_mean == (0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# Validation errors, from broken files
# ----------------------------------------------------------------------------------------------


def test_unknown_key(tmp_path):
    p = _write(tmp_path, _edit(r"^max_speed_mps = .*$", r"\g<0>\ncolour = 'red'"))
    msg = _error(p)
    assert "broken.toml" in msg
    assert "[uas]" in msg and "'colour'" in msg
    # it lists what is allowed
    for key in ("start_m", "max_speed_mps", "reserve_energy_J"):
        assert key in msg


def test_unknown_top_level_table(tmp_path):
    p = _write(tmp_path, LOW_TEXT + "\n[weather]\nwind_mps = 3.0\n")
    msg = _error(p)
    assert "broken.toml" in msg and "'weather'" in msg
    assert "planner" in msg and "synthetic" in msg  # the allowed tables are named


def test_missing_key(tmp_path):
    p = _write(tmp_path, _edit(r"^reserve_energy_J = .*\n", ""))
    msg = _error(p)
    assert "broken.toml" in msg and "[uas]" in msg
    assert "missing key 'reserve_energy_J'" in msg


def test_missing_top_level_key(tmp_path):
    p = _write(tmp_path, _edit(r"^name = .*\n", ""))
    msg = _error(p)
    assert "broken.toml" in msg and "'name'" in msg


@pytest.mark.parametrize(
    "pattern, repl, key",
    [
        (r"^initial_energy_J = 8000\.0", 'initial_energy_J = "8000"', "initial_energy_J"),
        (r"^initial_energy_J = 8000\.0", "initial_energy_J = true", "initial_energy_J"),
        (r"^initial_energy_J = 8000\.0", "initial_energy_J = nan", "initial_energy_J"),
        (r"^max_risk_J = 200\.0", "max_risk_J = inf", "max_risk_J"),
        (r"^warmup_steps = 30", "warmup_steps = 30.5", "warmup_steps"),
        (r"^start_m = \[500\.0, 0\.0\]", "start_m = [500.0]", "start_m"),
        (r"^start_m = \[500\.0, 0\.0\]", 'start_m = [500.0, "north"]', "start_m"),
        (r"^kind = \"risk_aware\"", 'kind = "greedy"', "kind"),
        (r"^seed = 0", 'seed = "zero"', "seed"),
        (r"^prior_mean = \[\]", "prior_mean = 0.0", "prior_mean"),
    ],
)
def test_wrong_type(tmp_path, pattern, repl, key):
    msg = _error(_write(tmp_path, _edit(pattern, repl)))
    assert "broken.toml" in msg
    assert f"'{key}" in msg  # 'start_m[1]' names the element
    assert "must be" in msg


def test_wrong_type_names_what_is_allowed(tmp_path):
    msg = _error(_write(tmp_path, _edit(r"^kind = \"risk_aware\"", 'kind = "greedy"')))
    assert "[planner]" in msg
    assert "'risk_aware'" in msg and "'prior_only'" in msg and "'greedy'" in msg


# Out-of-range values: each should name the file and the offending key.
OUT_OF_RANGE = [
    ("uas", r"^initial_energy_J = 8000\.0", "initial_energy_J = -5.0", "initial_energy_J"),
    ("uas", r"^reserve_energy_J = 100\.0", "reserve_energy_J = -1.0", "reserve_energy_J"),
    ("uas", r"^max_speed_mps = .*$", "max_speed_mps = 0.0", "max_speed_mps"),
    ("planner", r"^dwell_time_s = 1\.0", "dwell_time_s = -1.0", "dwell_time_s"),
    ("planner", r"^max_iterations = 100", "max_iterations = 0", "max_iterations"),
    ("risk", r"^max_risk_J = 200\.0", "max_risk_J = -200.0", "max_risk_J"),
    ("risk", r"^confidence_z = 1\.96", "confidence_z = 0.0", "confidence_z"),
    ("mission", r"^time_step_s = 1\.0", "time_step_s = 0.0", "time_step_s"),
    ("mission", r"^warmup_steps = 30", "warmup_steps = -1", "warmup_steps"),
    ("mission", r'^commit_course = "replan"', 'commit_course = "chase"', "commit_course"),
    ("regression", r"^prior_variance = 200\.0", "prior_variance = -3.0", "prior_variance"),
    ("regression", r"^prior_mean = \[\]", "prior_mean = [1.0]", "prior_mean"),
    ("history", r"^decay_time_s = 200\.0", "decay_time_s = -200.0", "decay_time_s"),
    ("synthetic", r"^road_length_m = 1000\.0", "road_length_m = -1.0", "road_length_m"),
    (
        "synthetic",
        r"^driver_speed_factor = 1\.1",
        "driver_speed_factor = 0.0",
        "driver_speed_factor",
    ),
    pytest.param(
        "measurement",
        r"^speed_noise_std_mps = 3\.0",
        "speed_noise_std_mps = -3.0",
        "speed_noise_std_mps",
    ),
    pytest.param(
        "planner", r"^variance_weight = 1\.0", "variance_weight = -1.0", "variance_weight"
    ),
    pytest.param("uas", r"^loaded_mass_kg = 1\.0", "loaded_mass_kg = 0.0", "loaded_mass_kg"),
    pytest.param(
        "uas",
        r"^hover_coeff_W_per_kg = 1\.0",
        "hover_coeff_W_per_kg = -1.0",
        "hover_coeff_W_per_kg",
    ),
]


@pytest.mark.parametrize("section, pattern, repl, key", OUT_OF_RANGE)
def test_out_of_range_value(tmp_path, section, pattern, repl, key):
    msg = _error(_write(tmp_path, _edit(pattern, repl)))
    assert "broken.toml" in msg
    assert f"[{section}]" in msg
    assert key in msg


def test_unknown_world(tmp_path):
    msg = _error(_write(tmp_path, _edit(r'^world = "synthetic"', 'world = "carla"')))
    assert "broken.toml" in msg and "'world'" in msg and "'carla'" in msg
    assert "synthetic" in msg and "sumo" in msg


def test_missing_world_key(tmp_path):
    msg = _error(_write(tmp_path, _edit(r'^world = "synthetic"\n', "")))
    assert "broken.toml" in msg and "'world'" in msg


@pytest.mark.parametrize("section", ["risk", "uas", "mission", "regression"])
def test_missing_table(tmp_path, section):
    data = tomllib.loads(LOW_TEXT)
    del data[section]
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, str(tmp_path / "broken.toml"))
    msg = str(info.value)
    assert "broken.toml" in msg and f"[{section}]" in msg and "missing table" in msg


def test_missing_table_from_text(tmp_path):
    # cut the [risk] table and its five keys
    text = re.sub(r"^\[risk\]\n(?:.*\n){5}", "", LOW_TEXT, flags=re.MULTILINE)
    assert "[risk]" not in text
    msg = _error(_write(tmp_path, text))
    assert "broken.toml" in msg and "[risk]" in msg


def test_missing_world_table(tmp_path):
    data = tomllib.loads(LOW_TEXT)
    del data["synthetic"]
    with pytest.raises(ScenarioError, match=r"broken\.toml.*\[synthetic\]"):
        parse_scenario(data, str(tmp_path / "broken.toml"))


def test_table_given_as_a_value(tmp_path):
    data = tomllib.loads(LOW_TEXT)
    data["risk"] = 3
    with pytest.raises(ScenarioError, match=r"broken\.toml.*\[risk\]"):
        parse_scenario(data, str(tmp_path / "broken.toml"))


def test_bad_toml_syntax(tmp_path):
    p = _write(tmp_path, _edit(r"^max_risk_J = 200\.0", "max_risk_J = = 200.0"))
    msg = _error(p)
    assert "broken.toml" in msg and "not valid TOML" in msg
    assert re.search(r"line \d+", msg)  # where the syntax error is


def test_nonexistent_file(tmp_path):
    p = tmp_path / "nowhere.toml"
    msg = _error(p)
    assert "nowhere.toml" in msg and "does not exist" in msg
    with pytest.raises(ScenarioError):
        read_toml(tmp_path)  # a directory is not a scenario file


def test_lonlat_on_the_synthetic_road_is_rejected(tmp_path):
    data = tomllib.loads(LOW_TEXT)
    data["uas"]["start_lonlat"] = [13.5, 52.4]
    with pytest.raises(ScenarioError, match=r"lon/lat"):
        parse_scenario(data, str(tmp_path / "broken.toml"))


def test_speed_limit_history_needs_sumo(tmp_path):
    data = tomllib.loads(LOW_TEXT)
    data["history"] = {"kind": "speed_limits"}
    with pytest.raises(ScenarioError, match=r"speed_limits"):
        parse_scenario(data, str(tmp_path / "broken.toml"))


def test_from_table_strict_and_lenient():
    full = {f: getattr(UASConfig(), f) for f in UASConfig.__dataclass_fields__}
    assert from_table(UASConfig, full, "x") == UASConfig()
    partial = {"max_speed_mps": 5.0}
    with pytest.raises(ScenarioError, match="missing key"):
        from_table(UASConfig, partial, "x")
    assert from_table(UASConfig, partial, "x", strict=False).max_speed_mps == 5.0


# ----------------------------------------------------------------------------------------------
# Overrides
# ----------------------------------------------------------------------------------------------


def test_apply_overrides_with_dotted_keys():
    data = tomllib.loads(LOW_TEXT)
    before = copy.deepcopy(data)
    out = apply_overrides(
        data,
        {
            "planner.kind": "risk_neutral",
            "seed": 7,
            "sumo.demand.scale": 2.0,
            "risk.max_risk_J": 50.0,
        },
    )
    assert data == before  # the input is not modified
    assert out["planner"]["kind"] == "risk_neutral"
    assert out["seed"] == 7
    assert out["sumo"] == {"demand": {"scale": 2.0}}
    assert out["risk"]["max_risk_J"] == 50.0
    assert out["risk"]["confidence_z"] == 1.96  # siblings kept
    with pytest.raises(ScenarioError, match="'name' is not a table"):
        apply_overrides(data, {"name.first": "x"})


def test_load_scenario_with_overrides():
    sc = load_scenario(LOW, {"risk.max_risk_J": 50.0, "uas.initial_energy_J": 9000.0})
    assert sc.risk.max_risk_J == 50.0
    assert sc.uas.initial_energy_J == 9000.0
    with pytest.raises(ScenarioError, match="max_risk_J"):
        load_scenario(LOW, {"risk.max_risk_J": "high"})
    with pytest.raises(ScenarioError, match="'bogus'"):
        load_scenario(LOW, {"risk.bogus": 1.0})


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "edit, fragments",
    [
        ((r"^max_speed_mps = .*$", r"\g<0>\ncolour = 'red'"), ["broken.toml", "colour"]),
        (
            (r"^initial_energy_J = 8000\.0", 'initial_energy_J = "8000"'),
            ["broken.toml", "initial_energy_J"],
        ),
        ((r"^max_risk_J = 200\.0", "max_risk_J = = 200.0"), ["broken.toml", "not valid TOML"]),
    ],
)
def test_cli_run_bad_file_exits_2_without_traceback(tmp_path, monkeypatch, capsys, edit, fragments):
    monkeypatch.chdir(tmp_path)
    p = _write(tmp_path, _edit(*edit))
    code = main(["run", str(p)])
    out, err = capsys.readouterr()
    assert code == 2
    assert err.startswith("rdv-sumo: error:")
    for f in fragments:
        assert f in err
    assert "Traceback" not in out + err
    assert not (tmp_path / "runs").exists()  # nothing was written


def test_cli_run_missing_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code = main(["run", str(tmp_path / "nowhere.toml")])
    _, err = capsys.readouterr()
    assert code == 2
    assert "nowhere.toml" in err and "does not exist" in err and "Traceback" not in err


def test_cli_run_with_a_missing_history_file_exits_2(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    p = _write(
        tmp_path, _edit(r'^kind = "linear_decay".*$', 'kind = "file"\nfile = "nowhere.parquet"')
    )
    assert load_scenario(p).history.file == "nowhere.parquet"  # the file itself validates
    code = main(["run", str(p), "--no-figures", "--out", str(tmp_path / "out")])
    _, err = capsys.readouterr()
    assert code == 2
    assert "nowhere.parquet" in err or "history" in err


def test_time_step_longer_than_the_dwell_time_is_refused():
    with pytest.raises(
        ScenarioError, match="time_step_s = 2 is longer than \\[planner\\] dwell_time_s"
    ):
        load_scenario(ROOT / "scenarios" / "paper_low_risk.toml", {"mission.time_step_s": 2.0})


def test_profiles_of_shipped_scenarios_go_to_the_user_cache(tmp_path, monkeypatch):
    """Nothing is written beside a shipped file: a shipped scenario's relative profile path
    (and the default output of `rdv-sumo history`) is in the user cache."""
    from rdv_sumo.mission.profiles import default_output_path, history_file
    from rdv_sumo.shipped import shipped_scenarios

    monkeypatch.setenv("RDV_SUMO_CACHE", str(tmp_path / "cache"))
    shipped = load_scenario(shipped_scenarios()["berlin_adlershof_history"])
    assert history_file(shipped) == tmp_path / "cache" / "profiles" / "berlin_adlershof.parquet"
    assert default_output_path(shipped) == history_file(shipped)
    plain = load_scenario(shipped_scenarios()["berlin_adlershof"])
    assert default_output_path(plain).parent == tmp_path / "cache" / "profiles"
    # a user's own scenario keeps its profile beside it
    own = tmp_path / "mine" / "city.toml"
    own.parent.mkdir()
    own.write_text(shipped_scenarios()["berlin_adlershof_history"].read_text())
    assert history_file(load_scenario(own)) == (tmp_path / "profiles" / "berlin_adlershof.parquet")


# ----------------------------------------------------------------------------------------------
# base = "...": a scenario that starts from another
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper_high_risk", "berlin_adlershof_history"])
def test_a_shipped_scenario_with_a_base_is_the_spelled_out_file_it_replaces(name):
    """paper_high_risk.toml names paper_low_risk as its base and gives the values that differ
    (berlin_adlershof_history likewise); each loads to exactly the scenario its spelled-out
    predecessor (kept as test data) gave."""
    path = ROOT / "scenarios" / f"{name}.toml"
    spelled_out = ROOT / "tests" / "data" / f"{name}_spelled_out.toml"
    assert "base" in read_toml(path) and len(path.read_text().splitlines()) < 20
    assert load_scenario(path) == dataclasses.replace(load_scenario(spelled_out), source=str(path))
    assert read_scenario(path) == read_toml(spelled_out)


def test_base_chain_and_relative_path(tmp_path):
    """A chain of bases, each relative to the file naming it; tables merge key by key, the
    child's values win, and arrays are replaced whole."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _write(
        tmp_path / "a",
        'base = "paper_low_risk"\nname = "mid"\n[uas]\nmax_speed_mps = 12.0\n',
        "mid.toml",
    )
    leaf = _write(
        tmp_path / "b",
        'base = "../a/mid.toml"\nname = "leaf"\n[uas]\nstart_m = [1.0, 2.0]\n'
        "[planner]\nhorizon_s = 150.0\n",
        "leaf.toml",
    )
    sc = load_scenario(leaf)
    low = load_scenario(LOW)
    assert sc.name == "leaf" and sc.source == str(leaf)
    assert sc.uas == dataclasses.replace(low.uas, max_speed_mps=12.0, start_m=(1.0, 2.0))
    assert sc.planner == dataclasses.replace(low.planner, horizon_s=150.0)
    assert (sc.risk, sc.mission, sc.world_config) == (low.risk, low.mission, low.world_config)
    assert "base" not in read_scenario(leaf)
    # overrides apply on top of the resolved chain
    assert load_scenario(leaf, {"uas.max_speed_mps": 9.0}).uas.max_speed_mps == 9.0


def test_base_cycle_is_refused_with_the_chain(tmp_path):
    a = _write(tmp_path, 'base = "b.toml"\nname = "a"\n', "a.toml")
    _write(tmp_path, 'base = "c.toml"\nname = "b"\n', "b.toml")
    _write(tmp_path, 'base = "a.toml"\nname = "c"\n', "c.toml")
    message = _error(a)
    assert "cycle" in message
    assert f"{a} -> {tmp_path / 'b.toml'} -> {tmp_path / 'c.toml'} -> {tmp_path / 'a.toml'}" in (
        message
    )
    self_based = _write(tmp_path, 'base = "self.toml"\nname = "s"\n', "self.toml")
    assert f"{self_based} -> {self_based}" in _error(self_based)


def test_missing_base_names_what_was_looked_for(tmp_path):
    p = _write(tmp_path, 'base = "nowhere/else.toml"\nname = "x"\n')
    assert str(tmp_path / "nowhere" / "else.toml") in _error(p)
    p = _write(tmp_path, 'base = "paper_medium_risk"\nname = "x"\n')
    message = _error(p)
    assert "'paper_medium_risk' is not a shipped scenario" in message
    assert "paper_low_risk" in message and 'base = "paper_medium_risk.toml"' in message
    p = _write(tmp_path, "base = 3\nname = 'x'\n")
    assert "'base' must be the name of a shipped scenario" in _error(p)


def test_a_fleet_scenario_and_a_sweep_start_from_a_base(tmp_path):
    """`base` works wherever a scenario file is read: fleets, the bases of a sweep and the
    descriptions `rdv-sumo scenarios` prints."""
    from rdv_sumo.batch.sweep import load_sweep
    from rdv_sumo.fleet.config import load_fleet_scenario
    from rdv_sumo.mission.scenario import scenario_description

    small = _write(tmp_path, 'base = "berlin_fleet"\nname = "small"\n[fleet]\ncars = 7\n', "s.toml")
    fleet = load_fleet_scenario(small)
    assert fleet.name == "small" and fleet.fleet.cars == 7
    assert [d.name for d in fleet.fleet.depots] == [
        d["name"] for d in read_toml(ROOT / "scenarios" / "berlin_fleet.toml")["fleet"]["depots"]
    ]
    sweep = _write(tmp_path, 'base = "s.toml"\n[grid]\nseed = [0, 1]\n', "sweep.toml")
    assert [t.scenario["fleet"]["cars"] for t in load_sweep(sweep).tasks] == [7, 7]
    assert (
        scenario_description(HIGH) == "Paper road p(θ) = (θ, θ), driver a = 1.3, speed noise σ = 6"
    )
