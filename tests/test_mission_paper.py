"""The paper's two missions end to end, their safety invariants, and the written outputs."""

from __future__ import annotations

import json
import os
import pathlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdv_sumo import outputs
from rdv_sumo.cli.main import main
from rdv_sumo.mission.build import run_scenario
from rdv_sumo.mission.loop import _closest_approach
from rdv_sumo.mission.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
LOW = ROOT / "scenarios" / "paper_low_risk.toml"
HIGH = ROOT / "scenarios" / "paper_high_risk.toml"
SEEDS = range(5)

LOG_COLUMNS = [
    "time_s",
    "uas_x_m",
    "energy_J",
    "car_theta_true_m",
    "car_theta_meas_m",
    "pred_theta_mean_m",
    "pred_theta_var_m2",
    "t1_s",
    "t2_s",
    "t3_s",
    "t4_s",
    "E1_J",
    "E2_J",
    "E3_J",
    "E4_J",
    "rho_J",
    "solver_status",
    "solve_time_ms",
]
SUMMARY_KEYS = [
    "outcome",
    "decision",
    "decision_time_s",
    "rho_at_decision_J",
    "energy_left_J",
    "min_energy_J",
    "seed",
    "scenario",
]


@pytest.fixture(scope="module")
def missions():
    out = {}
    for name, path in (("low", LOW), ("high", HIGH)):
        sc = load_scenario(path)
        for seed in SEEDS:
            out[name, seed] = run_scenario(sc, seed)
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_low_risk_proceeds_and_meets_the_car(missions, seed):
    s = missions["low", seed].summary
    assert s["decision"] == "proceed", s["reason"]
    assert s["outcome"] == "rendezvous", s["reason"]
    assert 15.0 <= s["decision_time_s"] <= 30.0
    assert 0.0 <= s["rho_at_decision_J"] < 200.0
    assert s["rendezvous_time_s"] is not None and s["rendezvous_time_s"] > s["decision_time_s"]
    assert s["scenario"] == "paper_low_risk" and s["seed"] == seed


@pytest.mark.parametrize("seed", SEEDS)
def test_high_risk_aborts(missions, seed):
    s = missions["high", seed].summary
    assert s["decision"] == "abort", s["reason"]
    assert s["outcome"] == "abort", s["reason"]
    assert s["rho_at_decision_J"] > 200.0
    assert "threshold" in s["reason"]
    assert s["rendezvous_time_s"] is None


@pytest.mark.parametrize("name", ["low", "high"])
@pytest.mark.parametrize("seed", SEEDS)
def test_persistent_safety(missions, name, seed):
    res = missions[name, seed]
    reserve = 100.0
    log = pd.DataFrame(res.log)
    deciding = log[(log["phase"] == "deciding") & log["plan_ok"]]
    assert len(deciding) >= 10
    # the abort path of every deciding plan fits the energy above the reserve; energy_J is
    # the energy at the start of the step, when the plan was made.
    margin = deciding["energy_J"] - reserve - (deciding["E1_J"] + deciding["E4_J"])
    assert (margin >= -1e-6).all(), deciding.loc[margin < -1e-6, ["time_s", "energy_J"]]
    assert log["energy_J"].iloc[0] == 8000.0
    assert np.all(np.diff(log["energy_J"]) < 0)  # every step costs energy, hovering included
    s = res.summary
    assert s["safety_violations"] == 0
    assert s["min_energy_J"] >= 0.0
    # the summary holds the energy after the last step, below every row's
    assert s["energy_left_J"] == pytest.approx(s["min_energy_J"])
    assert s["energy_left_J"] < log["energy_J"].min()
    # landed where it should, within the tolerance
    # the last row is the step flown home, in the phase that flew it
    assert log.iloc[-1]["phase"] == {"rendezvous": "landing", "abort": "aborting"}[s["outcome"]]
    x, y = s["final_position_m"]
    assert np.hypot(x - 500.0, y - 0.0) <= 1.0 + 1e-9


@pytest.mark.parametrize("name", ["low", "high"])
def test_log_is_one_row_per_step(missions, name):
    res = missions[name, 0]
    log = pd.DataFrame(res.log)
    # mission_time_s is the end of the last step flown; a row starts each step
    n = int(round(res.summary["mission_time_s"]))
    assert len(log) == n
    np.testing.assert_array_equal(log["time_s"].to_numpy(), np.arange(n, dtype=float))
    # energy only goes down, and by no more than v_max flight costs per step
    de = np.diff(np.concatenate([[8000.0], log["energy_J"].to_numpy()]))
    assert np.all(de <= 1e-12)
    assert np.all(de >= -101.0 - 1e-6)
    # the car moves at 1.1·θ̇_h (Euler) in the low-risk world, measured with noise
    if name == "low":
        theta = log["car_theta_true_m"].to_numpy()
        t = log["car_time_s"].to_numpy()
        np.testing.assert_allclose(np.diff(theta), 1.1 * 10.0 * (1 - t[:-1] / 200.0), rtol=1e-9)


def test_decision_matches_the_log(missions):
    for (_name, _seed), res in missions.items():
        log = pd.DataFrame(res.log)
        s = res.summary
        row = log[log["time_s"] == s["decision_time_s"]].iloc[0]
        assert row["plan_ok"]
        assert row["t1_s"] <= 5.0 + 1e-9  # the stop rule t₁ ≤ ε
        assert row["rho_J"] == pytest.approx(s["rho_at_decision_J"], rel=1e-12)
        earlier = log[(log["time_s"] < s["decision_time_s"]) & log["plan_ok"]]
        assert (earlier["t1_s"] > 5.0).all()


def test_same_seed_is_deterministic(missions):
    sc = load_scenario(LOW)
    again = run_scenario(sc, 3)
    assert outputs.summary_json(again.summary) == outputs.summary_json(missions["low", 3].summary)
    a = pd.DataFrame(again.log).drop(columns=["solve_time_ms"])
    b = pd.DataFrame(missions["low", 3].log).drop(columns=["solve_time_ms"])
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.parametrize("name", ["low", "high"])
def test_different_seeds_differ(missions, name):
    rhos = [missions[name, s].summary["rho_at_decision_J"] for s in SEEDS]
    assert len(set(rhos)) == len(rhos)


def test_summary_json_is_canonical():
    text = outputs.summary_json(
        {"b": float("nan"), "a": np.float64(1.5), "c": np.int64(3), "d": None}
    )
    assert json.loads(text) == {"a": 1.5, "b": None, "c": 3, "d": None}
    assert text.index('"a"') < text.index('"b"') < text.index('"c"')
    assert text.endswith("\n")


def test_closest_approach():
    # a passes b head-on: they meet in the middle of the step
    d = _closest_approach(
        np.array([0.0, 0.0]), np.array([10.0, 0.0]), np.array([10.0, 1.0]), np.array([0.0, 1.0])
    )
    assert d == pytest.approx(1.0)
    # no relative motion
    assert _closest_approach(
        np.zeros(2), np.ones(2), np.array([3.0, 4.0]), np.array([4.0, 5.0])
    ) == pytest.approx(5.0)


# ----------------------------------------------------------------------------------------------
# The command line and the files it writes
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    code = main(["run", str(LOW), "--seed", "1", "--out", str(out)])
    return code, out


def test_cli_run_writes_summary_log_and_figures(cli_run, missions):
    code, out = cli_run
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in summary
    assert summary["seed"] == 1 and summary["scenario"] == "paper_low_risk"
    assert summary["outcome"] == "rendezvous" and summary["decision"] == "proceed"
    # the same mission as run_scenario
    assert (out / "summary.json").read_text() == outputs.summary_json(missions["low", 1].summary)

    log = pd.read_parquet(out / "log.parquet")
    for col in LOG_COLUMNS:
        assert col in log.columns, col
    assert len(log) == int(round(summary["mission_time_s"]))  # a row per step flown
    np.testing.assert_array_equal(log["time_s"].to_numpy(), np.arange(len(log), dtype=float))
    ref = pd.DataFrame(missions["low", 1].log)
    np.testing.assert_allclose(log["energy_J"], ref["energy_J"], rtol=0, atol=0)
    np.testing.assert_allclose(log["E1_J"], ref["E1_J"], rtol=0, atol=0)
    for name in ("energy.png", "distance.png", "fit.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    # no temporary files left behind
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_cli_run_prints_a_human_summary(tmp_path, capsys):
    code = main(["run", str(HIGH), "--seed", "0", "--out", str(tmp_path), "--no-figures"])
    out, _ = capsys.readouterr()
    assert code == 0
    assert "outcome    abort" in out and "paper_high_risk" in out
    assert not list(tmp_path.glob("*.png"))
    assert (tmp_path / "summary.json").is_file() and (tmp_path / "log.parquet").is_file()


def test_output_files_have_ordinary_permissions(cli_run, tmp_path):
    _, out = cli_run
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert (os.stat(out / "summary.json").st_mode & 0o777) == (os.stat(plain).st_mode & 0o777)


# ----------------------------------------------------------------------------------------------
# Interrupted writes
# ----------------------------------------------------------------------------------------------


def _leftovers(directory: Path) -> list[str]:
    return sorted(
        p.name for p in directory.iterdir() if p.name.endswith(".tmp") or p.name.startswith(".")
    )


@pytest.mark.parametrize("exc", [OSError("disk full"), KeyboardInterrupt()])
def test_interrupted_parquet_write_keeps_the_old_file(tmp_path, monkeypatch, exc):
    target = tmp_path / "log.parquet"
    outputs.write_table(target, [{"a": 1.0}, {"a": 2.0}])
    old = target.read_bytes()

    def broken(self, path, *args, **kwargs):
        Path(path).write_bytes(b"PAR1 half a file")
        raise exc

    monkeypatch.setattr(pd.DataFrame, "to_parquet", broken)
    with pytest.raises(type(exc)):
        outputs.write_table(target, [{"a": 3.0}])
    assert target.read_bytes() == old
    assert _leftovers(tmp_path) == []
    monkeypatch.undo()
    assert pd.read_parquet(target)["a"].tolist() == [1.0, 2.0]


def test_interrupted_parquet_write_leaves_no_new_file(tmp_path, monkeypatch):
    def broken(self, path, *args, **kwargs):
        Path(path).write_bytes(b"PAR1 half")
        raise OSError("disk full")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", broken)
    with pytest.raises(OSError):
        outputs.write_table(tmp_path / "sub" / "log.parquet", [{"a": 1.0}])
    assert list((tmp_path / "sub").iterdir()) == []


def test_interrupted_summary_write_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "summary.json"
    outputs.write_summary(target, {"outcome": "abort"})
    old = target.read_text()
    real = pathlib.Path.write_text

    def broken(self, data, *args, **kwargs):
        real(self, data[: len(data) // 2], *args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(pathlib.Path, "write_text", broken)
    with pytest.raises(OSError):
        outputs.write_summary(target, {"outcome": "rendezvous", "x": list(range(100))})
    monkeypatch.undo()
    assert target.read_text() == old
    assert _leftovers(tmp_path) == []


def test_interrupted_cli_run_leaves_only_complete_files(tmp_path, monkeypatch, capsys):
    """Ctrl-C while the summary is written: exit 130, the log is whole, no summary, no temp."""
    real = pathlib.Path.write_text

    def broken(self, data, *args, **kwargs):
        if self.name.startswith(".summary.json."):
            real(self, data[:10], *args, **kwargs)
            raise KeyboardInterrupt
        return real(self, data, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "write_text", broken)
    code = main(["run", str(HIGH), "--seed", "2", "--out", str(tmp_path), "--no-figures"])
    _, err = capsys.readouterr()
    assert code == 130 and "interrupted" in err
    assert not (tmp_path / "summary.json").exists()
    assert _leftovers(tmp_path) == []
    log = pd.read_parquet(tmp_path / "log.parquet")
    assert len(log) > 20 and "rho_J" in log.columns


def test_summary_json_handles_nested_nan():
    text = outputs.summary_json({"bounds": [0.0, float("nan")], "nested": {"x": float("inf")}})
    assert json.loads(text) == {"bounds": [0.0, None], "nested": {"x": None}}


def test_the_first_plan_has_exactly_the_warmup_samples(missions):
    """The paper's initial data: 30 samples before the first plan, then one per step."""
    res = missions["low", 0]
    warmup = load_scenario(LOW).mission.warmup_steps
    assert warmup == 30
    assert len(res.samples) == warmup + len(res.log) - 1
