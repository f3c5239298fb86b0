"""The scripts in examples/ run clean, as a user runs them (`python examples/NAME.py`), and
make what they say: each is run here as a subprocess into a temporary folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG"


def _example(name: str, out: Path, *args: str) -> str:
    """Run examples/NAME.py with this interpreter from the repository's root; its stdout."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / f"{name}.py"), "--out", str(out), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Traceback" not in done.stderr
    return done.stdout


def test_one_mission(tmp_path):
    stdout = _example("one_mission", tmp_path)
    run = tmp_path / "run"
    summary = json.loads((run / "summary.json").read_text())
    # paper_high_risk, seed 1, with a 600 J threshold: ρ at the decision is below it
    assert summary["outcome"] == "rendezvous" and summary["decision"] == "proceed"
    assert summary["rho_at_decision_J"] < 600.0
    log = pd.read_parquet(run / "log.parquet")
    assert f"{len(log)} steps of 1 s" in stdout
    assert set(log["phase"]) == {"deciding", "committed", "landing"}
    for name in ("energy.png", "distance.png", "fit.png", "map.png"):
        assert (run / name).read_bytes()[:4] == PNG
    for name in ("energy_by_phase.png", "map.png"):
        assert (tmp_path / name).read_bytes()[:4] == PNG
    assert f"written    {run}/: summary.json, log.parquet" in stdout


def test_sweep_and_its_report(tmp_path):
    stdout = _example("sweep", tmp_path, "--workers", "2")
    batch = tmp_path / "batch"
    rows = pd.concat(pd.read_parquet(p) for p in sorted((batch / "rows").glob("*.parquet")))
    assert len(rows) == 6 and set(rows["seed"]) == {0, 1, 2}
    outcomes = rows.groupby("planner.kind")["outcome"].agg(lambda s: sorted(set(s)))
    # the high-risk road: the risk check aborts every seed, the risk-neutral planner flies on
    assert outcomes.to_dict() == {"risk_aware": ["abort"], "risk_neutral": ["rendezvous"]}
    report = (batch / "report" / "report.txt").read_text()
    assert "example: 6 of 6 missions" in report and report in stdout
    groups = pd.read_csv(batch / "report" / "groups.csv")
    assert sorted(groups["planner.kind"]) == ["risk_aware", "risk_neutral"]
    assert (batch / "report" / "rates_by_planner_kind.png").read_bytes()[:4] == PNG
    # a second run resumes: every mission is already done
    again = _example("sweep", tmp_path, "--workers", "1")
    assert "0 missions run, 6 already done" in again


@pytest.mark.sumo
def test_fleet(tmp_path):
    stdout = _example("fleet", tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["cars"] == 40 and s["drones"] == 4 and s["depots"] == 2
    assert s["orders"] > 0
    assert s["orders"] == s["delivered"] + s["aborted"] + s["missed"] + s["failed"] + s["open"]
    assert s["battery_failures"] == 0
    orders = pd.read_parquet(tmp_path / "orders.parquet")
    assert len(orders) == s["orders"]
    assert len(list((tmp_path / "missions").iterdir())) == s["missions_flown"] > 0
    for name in ("map.png", "timeline.png"):
        assert (tmp_path / name).read_bytes()[:4] == PNG
    assert f"{s['orders']}: {s['delivered']} delivered" in stdout
