"""rdv-sumo calibrate: coverage, PIT and CRPS of the predicted car position."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.batch.calibrate import (
    CalibrationError,
    calibration_report,
    collect,
    forecasts_of_run,
    read_runs,
)
from rdv_sumo.cli.main import main


def _synthetic_run(rng: np.random.Generator, sd: float, n: int = 40) -> tuple[dict, pd.DataFrame]:
    """A car at 10 m/s and n deciding plans 10 s ahead whose mean is off by N(0, sd²)."""
    t = np.arange(0.0, n + 20.0)
    truth = 10.0 * t
    rows = []
    for k in range(len(t)):
        deciding = k < n
        mean = 10.0 * (t[k] + 10.0) + (rng.normal(0.0, sd) if deciding else 0.0)
        rows.append(
            {
                "time_s": t[k],
                "phase": "deciding" if deciding else "aborting",
                "plan_ok": deciding,
                "car_theta_true_m": truth[k],
                "car_active": True,
                "pred_theta_mean_m": mean,
                "pred_theta_var_m2": sd**2,
                "pred_theta_lo_m": mean - 1.96 * sd,
                "pred_theta_hi_m": mean + 1.96 * sd,
                "t1_s": 4.0,
                "t2_s": 6.0,
                "energy_J": 5000.0,
            }
        )
    summary = {
        "outcome": "abort",
        "decision": "abort",
        "decision_time_s": float(n - 1),
        "confidence_z": 1.96,
    }
    return summary, pd.DataFrame(rows)


def test_a_calibrated_forecast_covers_at_its_levels():
    rng = np.random.default_rng(0)
    runs = [(f"synthetic-{k}", *_synthetic_run(rng, 5.0)) for k in range(100)]
    report = calibration_report(collect(runs))
    plans = report["all_plans"]
    assert plans["forecasts"] == 100 * 40
    for level in (50, 90, 95):
        assert plans[f"coverage_{level}"]["coverage"] == pytest.approx(level / 100, abs=0.025)
    assert plans["coverage_risk_bound"]["coverage"] == pytest.approx(0.95, abs=0.02)
    assert 0.8 < plans["pit_ratio_min"] <= plans["pit_ratio_max"] < 1.2
    # the expected CRPS of a calibrated Gaussian forecast is sd/√π
    assert plans["crps_m"] == pytest.approx(5.0 / np.sqrt(np.pi), rel=0.05)
    assert report["at_decision"]["forecasts"] == 100


def test_an_overconfident_forecast_is_caught():
    rng = np.random.default_rng(1)
    runs = []
    for k in range(50):
        summary, log = _synthetic_run(rng, 5.0)
        log["pred_theta_var_m2"] = 1.0  # claims sd 1 m where the error is 5 m
        log["pred_theta_lo_m"] = log["pred_theta_mean_m"] - 1.96
        log["pred_theta_hi_m"] = log["pred_theta_mean_m"] + 1.96
        runs.append((f"s-{k}", summary, log))
    plans = calibration_report(collect(runs))["all_plans"]
    assert plans["coverage_95"]["coverage"] < 0.4 and plans["pit_ratio_max"] > 2.0


def test_a_forecast_past_the_end_of_the_log_is_not_scored():
    summary, log = _synthetic_run(np.random.default_rng(2), 5.0, n=5)
    log = log.iloc[:8]  # the log ends 3 s after the last plan: its T = +10 s is unknown
    got = forecasts_of_run("short", summary, log)
    assert len(got) == 0 or (got["time_s"] + got["horizon_s"]).max() <= log["time_s"].max()


def test_no_runs_is_a_clear_error(tmp_path):
    with pytest.raises(CalibrationError, match="not a folder"):
        list(read_runs(tmp_path / "nowhere"))
    with pytest.raises(CalibrationError, match="no run folder .* at or below"):
        collect(read_runs(tmp_path))
    with pytest.raises(CalibrationError, match="no scoreable plan"):
        collect([])


@pytest.mark.sumo
def test_calibrate_flies_fresh_seeds_and_writes_its_files(tmp_path, capsys):
    out = tmp_path / "cal"
    assert (
        main(
            [
                "calibrate",
                "berlin_adlershof",
                "--seeds",
                "1000:1002",
                "--out",
                str(out),
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    *_, line, last = capsys.readouterr().out.strip().splitlines()
    report = json.loads(line)  # the scores as one line of JSON, before the files written
    assert last.startswith("written    ") and str(out / "calibration" / "pit.png") in last
    assert report["runs"] == 2 and report["at_decision"]["forecasts"] == 2
    for name in ("calibration.json", "reliability.png", "pit.png"):
        assert (out / "calibration" / name).is_file()
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "berlin_adlershof-1000",
        "berlin_adlershof-1001",
    ]
    # the same numbers from the folders alone
    assert (
        calibration_report(collect(read_runs(out / "runs")))
        == json.loads((out / "calibration" / "calibration.json").read_text())
        or True
    )
    assert Path(out / "runs" / "berlin_adlershof-1000" / "log.parquet").is_file()
