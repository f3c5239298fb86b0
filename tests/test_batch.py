"""Batch experiments: sweep expansion, resume after a killed batch, the Dask engine giving the
process pool's rows, missions that raise or kill their worker, and the report's numbers.

Missions are the synthetic paper scenarios (0.05-1 s each); one Berlin mission per engine in
the Dask comparison.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from rdv_sumo.batch import engines
from rdv_sumo.batch import rows as batch_rows
from rdv_sumo.batch.engines import LocalEngine, run_task
from rdv_sumo.batch.report import build_report, newcombe_interval, wilson_interval
from rdv_sumo.batch.rows import make_row, read_rows, write_row
from rdv_sumo.batch.run import run_batch, write_sweep_json
from rdv_sumo.batch.sweep import SweepError, Task, load_sweep, task_id_for
from rdv_sumo.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "scenarios"
HIGH = SCEN / "paper_high_risk.toml"
LOW = SCEN / "paper_low_risk.toml"
BERLIN = SCEN / "berlin_adlershof.toml"


def _sweep(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _compare(rows: pd.DataFrame) -> pd.DataFrame:
    return rows.drop(columns=list(batch_rows.TIMING_COLUMNS)).sort_values(
        "task_id", ignore_index=True
    )


# ----------------------------------------------------------------------------------------------
# Sweep expansion
# ----------------------------------------------------------------------------------------------


def test_example_sweep_expands_to_the_grid():
    sweep = load_sweep(ROOT / "sweeps" / "example.toml")
    assert sweep.name == "example"
    assert len(sweep.tasks) == 6
    assert [(t.params["planner.kind"], t.seed) for t in sweep.tasks] == [
        (k, s) for k in ("risk_aware", "risk_neutral") for s in (0, 1, 2)
    ]
    assert all(Path(t.source) == HIGH for t in sweep.tasks)
    assert sweep.parameters == {"base": "string", "seed": "int64", "planner.kind": "string"}
    assert sweep.tasks[3].overrides == {"planner.kind": "risk_neutral"}
    assert sweep.tasks[3].scenario["planner"]["kind"] == "risk_neutral"
    ids = [t.task_id for t in sweep.tasks]
    assert len(set(ids)) == 6
    assert ids == [t.task_id for t in load_sweep(ROOT / "sweeps" / "example.toml").tasks]


def test_baselines_sweep_covers_kinds_scenarios_and_seeds():
    sweep = load_sweep(ROOT / "sweeps" / "baselines.toml")
    combos = {(Path(t.base).stem, t.params["planner.kind"], t.seed) for t in sweep.tasks}
    assert len(sweep.tasks) == len(combos) == 5 * 2 * 20
    assert {c[1] for c in combos} == {
        "risk_aware",
        "risk_neutral",
        "robust",
        "prior_only",
        "pursuit",
    }
    assert {c[0] for c in combos} == {"paper_high_risk", "berlin_adlershof"}
    assert {c[2] for c in combos} == set(range(20))


def test_sweep_forms_tables_ranges_cases_and_fixed(tmp_path):
    text = f"""
name = "forms"
base = "{HIGH}"
[fixed]
"mission.max_duration_s" = 400.0
[grid.planner]
kind = ["risk_aware", "prior_only"]
[grid]
seed = {{ start = 5, count = 2 }}
[[cases]]
"measurement.speed_noise_std_mps" = 3.0
[[cases]]
base = "{LOW}"
"risk.max_risk_J" = 300
"""
    sweep = load_sweep(_sweep(tmp_path, text))
    assert len(sweep.tasks) == 2 * 2 * 2
    assert list(sweep.parameters) == [
        "base",
        "seed",
        "planner.kind",
        "measurement.speed_noise_std_mps",
        "risk.max_risk_J",
    ]
    assert sweep.parameters["risk.max_risk_J"] == "int64"
    first, last = sweep.tasks[0], sweep.tasks[-1]
    assert first.params == {
        "base": str(HIGH),
        "seed": 5,
        "planner.kind": "risk_aware",
        "measurement.speed_noise_std_mps": 3.0,
        "risk.max_risk_J": None,
    }
    assert first.scenario["mission"]["max_duration_s"] == 400.0
    assert first.scenario["measurement"]["speed_noise_std_mps"] == 3.0
    assert last.params["base"] == str(LOW) and last.seed == 6
    assert last.scenario["risk"]["max_risk_J"] == 300
    assert last.scenario["name"] == "paper_low_risk"
    # without a seed anywhere, the base scenario's seed
    plain = load_sweep(
        _sweep(tmp_path, f'base = "{HIGH}"\n[grid]\n"risk.max_risk_J" = [100.0]\n', "plain.toml")
    )
    assert [t.seed for t in plain.tasks] == [0]


def test_base_relative_to_the_sweep_file_and_ids_follow_content(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sc").mkdir()
    # the same scenario with other comments and key order: the same missions
    lines = [
        line.split("#")[0].rstrip()
        for line in LOW.read_text().splitlines()
        if not line.lstrip().startswith("#")
    ]
    top = [line for line in lines[:6] if line and not line.startswith("[")]
    assert [line.split(" =")[0] for line in top] == ["name", "description", "world", "seed"]
    shuffled = "\n".join(top[::-1] + lines[len(top) :])
    (tmp_path / "sc" / "copy.toml").write_text(shuffled + "\n")
    grid = '[grid]\n"planner.kind" = ["risk_aware", "risk_neutral"]\nseed = [0, 1]\n'
    a = load_sweep(_sweep(tmp_path / "sub", 'base = "../sc/copy.toml"\n' + grid))
    b = load_sweep(_sweep(tmp_path, f'base = "{LOW}"\n' + grid))
    assert [t.task_id for t in a.tasks] == [t.task_id for t in b.tasks]
    # setting a key to the base's value is the same mission; another value is another one
    same = load_sweep(
        _sweep(
            tmp_path,
            f'base = "{LOW}"\n[grid]\n"risk.max_risk_J" = [200.0, 250.0]'
            f'\n"planner.kind" = ["risk_aware"]\nseed = [0]\n',
            "same.toml",
        )
    )
    assert same.tasks[0].task_id == b.tasks[0].task_id
    assert same.tasks[1].task_id not in {t.task_id for t in b.tasks}
    assert task_id_for({"name": "x", "description": "a"}, 1) == task_id_for({"name": "x"}, 1)
    assert task_id_for({"name": "x"}, 1) != task_id_for({"name": "x"}, 2)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[grid]\nseed = [0]\n", "no base scenario"),
        ('base = "missing.toml"\n', "not found"),
        ('base = "{HIGH}"\n[grid]\n"planner.kind" = "risk_aware"\n', "non-empty list"),
        ('base = "{HIGH}"\n[grid]\n"planner.knd" = ["a"]\n', "unknown key 'knd'"),
        ('base = "{HIGH}"\n[grid]\n"planner.kind" = ["risk_aware", "bogus"]\n', "'bogus'"),
        ('base = "{HIGH}"\n[grid]\nseed = [0, -1]\n', "seed must be an integer >= 0"),
        ('base = "{HIGH}"\n[grid]\nseed = {{ start = 0 }}\n', "seed range"),
        ('base = "{HIGH}"\n[fixed]\nseed = 1\n[grid]\nseed = [0]\n', "in [fixed] and swept"),
        ('base = "{HIGH}"\n[[cases]]\nseed = 1\n[[cases]]\nseed = 1\n', "same mission"),
        ('base = "{HIGH}"\nbogus = 1\n', "unknown key or table 'bogus'"),
        ('base = "{HIGH}"\n[grid]\nseed = [0]\n[[cases]]\nseed = 1\n', "also swept"),
        ('base = ["{HIGH}"]\n[grid]\nbase = ["{LOW}"]\n', "give it once"),
    ],
)
def test_sweep_errors_name_the_problem(tmp_path, text, message):
    with pytest.raises(SweepError, match=None) as err:
        load_sweep(_sweep(tmp_path, text.format(HIGH=HIGH, LOW=LOW)))
    assert message in str(err.value)


def test_invalid_point_is_named(tmp_path):
    text = f'base = "{HIGH}"\n[grid]\n"planner.decision_time_s" = [5.0, 0.5]\n'
    with pytest.raises(SweepError, match=r"planner.decision_time_s = 0.5.*dwell_time_s"):
        load_sweep(_sweep(tmp_path, text))


# ----------------------------------------------------------------------------------------------
# Running: resume after a kill, errors, Dask
# ----------------------------------------------------------------------------------------------


def test_killed_batch_resumes_with_one_row_per_mission(tmp_path, capsys):
    sweep_file = _sweep(
        tmp_path,
        f"""
base = "{HIGH}"
[grid]
"planner.kind" = ["risk_aware", "risk_neutral", "prior_only"]
seed = {{ start = 0, count = 12 }}
""",
    )
    out = tmp_path / "out"
    rows_dir = out / "rows"
    cmd = [
        sys.executable,
        "-m",
        "rdv_sumo.cli",
        "batch",
        str(sweep_file),
        "--workers",
        "2",
        "--out",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if len(batch_rows.done_task_ids(rows_dir)) >= 4:
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the batch and its pool, mid-way
        proc.wait()
        proc.stderr.close()
    first = {p.name: p.stat().st_mtime_ns for p in rows_dir.glob("*.parquet")}
    total = 36
    assert 4 <= len(first) < total
    assert (
        main(["batch", str(sweep_file), "--workers", "2", "--out", str(out), "--no-progress"]) == 0
    )
    printed = capsys.readouterr().out
    assert f"{total - len(first)} missions run" in printed
    assert f"{len(first)} skipped as done" in printed
    # the rows of the killed run were kept, not redone
    assert all((rows_dir / n).stat().st_mtime_ns == t for n, t in first.items())
    rows = pd.read_parquet(rows_dir)
    ids = {t.task_id for t in load_sweep(sweep_file).tasks}
    assert len(rows) == total and set(rows["task_id"]) == ids
    assert rows["task_id"].is_unique
    assert set(rows["outcome"]) <= {"rendezvous", "abort", "failure"}
    assert not list(rows_dir.glob(".*"))  # no temporary file left
    # a third run has nothing to do
    assert main(["batch", str(sweep_file), "--out", str(out), "--no-progress"]) == 0
    assert "0 missions run" in capsys.readouterr().out
    assert len(pd.read_parquet(rows_dir)) == total


def exploding_runner(task: Task) -> dict:
    """A mission runner for the tests: seed 1 raises, risk_neutral seed 2 kills its process."""
    if task.seed == 1:
        raise RuntimeError("boom in the planner")
    if task.seed == 2 and task.params.get("planner.kind") == "risk_neutral":
        os._exit(3)
    return engines.run_mission(task)


def test_mission_that_raises_or_kills_its_worker_becomes_an_error_row(tmp_path):
    sweep = load_sweep(ROOT / "sweeps" / "example.toml")
    out = tmp_path / "out"
    engine = LocalEngine(2, functools.partial(run_task, runner=exploding_runner))
    stats = run_batch(sweep, out, engine=engine, progress=False)
    assert stats.ran == 6 and stats.outcomes["error"] == 3
    rows = read_rows(out).set_index(["planner.kind", "seed"])
    for kind in ("risk_aware", "risk_neutral"):
        row = rows.loc[(kind, 1)]
        assert row["outcome"] == "error"
        assert row["error"] == "RuntimeError: boom in the planner"
        assert "exploding_runner" in row["traceback"]
        assert row["planner_kind"] == kind and row["scenario"] == "paper_high_risk"
    died = rows.loc[("risk_neutral", 2)]
    assert died["outcome"] == "error" and "worker process died" in died["error"]
    for key in [("risk_aware", 0), ("risk_aware", 2), ("risk_neutral", 0)]:
        assert rows.loc[key, "outcome"] in ("rendezvous", "abort")
        assert pd.isna(rows.loc[key, "error"])
    # plain re-run: nothing to do; --retry-errors re-runs the three
    assert run_batch(sweep, out, workers=2, progress=False).ran == 0
    stats = run_batch(sweep, out, workers=2, progress=False, retry_errors=True)
    assert stats.ran == 3 and not stats.outcomes["error"]
    rows = read_rows(out)
    assert len(rows) == 6 and rows["error"].isna().all()


@pytest.mark.sumo
def test_dask_local_cluster_gives_the_process_pool_rows(tmp_path):
    distributed = pytest.importorskip("distributed")
    sweep_file = _sweep(
        tmp_path,
        f"""
[[cases]]
base = "{HIGH}"
"planner.kind" = "risk_aware"
seed = 0
[[cases]]
base = "{HIGH}"
"planner.kind" = "risk_neutral"
seed = 1
[[cases]]
base = "{LOW}"
"planner.kind" = "prior_only"
seed = 2
[[cases]]
base = "{BERLIN}"
"planner.kind" = "risk_aware"
seed = 0
""",
    )
    sweep = load_sweep(sweep_file)
    pool = run_batch(sweep, tmp_path / "pool", workers=2, progress=False)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        dask = run_batch(
            sweep, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False
        )
    assert pool.ran == dask.ran == 4
    a, b = read_rows(tmp_path / "pool"), read_rows(tmp_path / "dask")
    pd.testing.assert_frame_equal(_compare(a), _compare(b))
    assert set(a["outcome"]) <= {"rendezvous", "abort", "failure"}
    berlin = a[a["base"] == str(BERLIN)].iloc[0]
    assert berlin["network"] == "berlin_adlershof" and berlin["sumo_time_s"] > 0
    assert a[a["base"] != str(BERLIN)]["network"].isna().all()


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------


def test_wilson_and_newcombe_intervals():
    lo, hi = wilson_interval(7, 10)
    assert lo == pytest.approx(0.3968, abs=1e-4) and hi == pytest.approx(0.8922, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    assert wilson_interval(20, 20)[1] == 1.0
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    # Newcombe (1998), Table II, example (a): 56/70 − 48/80
    d, lo, hi = newcombe_interval(56, 70, 48, 80)
    assert d == pytest.approx(0.2) and lo == pytest.approx(0.0524, abs=1e-4)
    assert hi == pytest.approx(0.3339, abs=1e-4)


def _hand_made_dataset(tmp_path: Path) -> Path:
    """10 seeds x 2 planners on one base: known outcomes, energies and decision times."""
    sweep = load_sweep(
        _sweep(
            tmp_path,
            f"""
name = "hand"
base = "{HIGH}"
[grid]
"planner.kind" = ["risk_aware", "risk_neutral"]
seed = {{ start = 0, count = 10 }}
""",
        )
    )
    out = tmp_path / "out"
    (out / "rows").mkdir(parents=True)
    write_sweep_json(out, sweep)
    outcomes = {
        "risk_aware": ["rendezvous"] * 7 + ["abort"] * 3,
        "risk_neutral": ["rendezvous"] * 8 + ["failure"] * 1 + ["error"],
    }
    for task in sweep.tasks:
        kind = task.params["planner.kind"]
        outcome = outcomes[kind][task.seed]
        summary = {
            "outcome": outcome,
            "decision": "proceed",
            "scenario": "paper_high_risk",
            "planner_kind": kind,
            "reason": "made by hand",
            "decision_time_s": 20.0 + task.seed,
            "rho_at_decision_J": 10.0 * task.seed,
            "energy_left_J": 1000.0 + 100 * task.seed,
            "min_energy_J": -50.0 if outcome == "failure" else 1000.0 + 100 * task.seed,
            "made_up_key": [1, 2],
        }
        if outcome == "error":
            summary = {"outcome": "error", "reason": "no"}
        row = make_row(task, summary, "no" if outcome == "error" else None, None, 0.1)
        write_row(out / "rows", row, sweep.columns())
    return out


def test_report_on_a_hand_made_dataset(tmp_path, capsys):
    out = _hand_made_dataset(tmp_path)
    report = build_report(out)
    g = report.groups.set_index("planner.kind")
    assert list(g.index) == ["risk_aware", "risk_neutral"]
    ra, rn = g.loc["risk_aware"], g.loc["risk_neutral"]
    assert (ra["n"], ra["ran"], ra["errors"]) == (10, 10, 0)
    assert (rn["n"], rn["ran"], rn["errors"]) == (10, 9, 1)
    assert ra["success_k"] == 7 and ra["success_rate"] == pytest.approx(0.7)
    assert (ra["success_lo"], ra["success_hi"]) == pytest.approx(wilson_interval(7, 10))
    assert ra["abort_k"] == 3 and ra["failure_k"] == 0
    assert rn["success_k"] == 8 and rn["failure_k"] == 1
    assert rn["failure_rate"] == pytest.approx(1 / 9)
    assert ra["decision_time_median_s"] == pytest.approx(24.5)
    assert ra["decision_time_q25_s"] == pytest.approx(22.25)
    assert ra["energy_left_median_J"] == pytest.approx(1450.0)
    assert ra["energy_min_J"] == pytest.approx(1000.0)
    assert rn["energy_min_J"] == pytest.approx(-50.0)  # the failed mission's battery
    assert rn["rho_median_J"] == pytest.approx(40.0)  # seeds 0..8

    c = report.comparison.iloc[0]
    assert c["alternative"] == "risk_neutral"
    assert c["success_diff"] == pytest.approx(0.7 - 8 / 9)
    d, lo, hi = newcombe_interval(0, 10, 1, 9)
    assert (c["failure_diff"], c["failure_diff_lo"], c["failure_diff_hi"]) == pytest.approx(
        (d, lo, hi)
    )
    # same-seed pairs 0-8 (seed 9 erred): seed 7 delivered by risk_neutral only, seed 8 failed
    assert c["pairs"] == 9
    assert c["only_reference_succeeds"] == 0 and c["only_alternative_succeeds"] == 1
    assert c["only_reference_fails"] == 0 and c["only_alternative_fails"] == 1

    assert "7/10 70% [40–89]" in report.text
    assert "1/9 11% [2–43]" in report.text
    assert "24.5 (22.2–26.8)" in report.text  # decision time: median (quartiles)
    assert "risk_neutral" in report.text and "Δ success" in report.text
    for name in (
        "report.txt",
        "groups.csv",
        "comparison.csv",
        "rates_by_planner_kind.png",
        "rho_at_decision.png",
    ):
        assert (out / "report" / name).stat().st_size > 0
    assert json.loads(read_rows(out)["extra_json"].dropna().iloc[0]) == {"made_up_key": [1, 2]}

    assert main(["report", str(out), "--no-figures", "--reference", "none"]) == 0
    printed = capsys.readouterr().out
    assert "hand: 20 of 20 missions" in printed and "Δ success" not in printed


def test_operating_curves_count_deliveries_misses_and_failures():
    from rdv_sumo.batch.report import operating_curve_data, safety_outcome

    rows = pd.DataFrame(
        [
            {
                "base": "b",
                "planner.kind": "risk_aware",
                "uas.initial_energy_J": 2000.0,
                "outcome": o,
                "decision": d,
            }
            for o, d in [
                ("rendezvous", "proceed"),
                ("abort", "proceed"),
                ("abort", "abort"),
                ("failure", "proceed"),
                ("error", None),
                ("rendezvous", "proceed"),
            ]
        ]
    )
    assert [safety_outcome(r) for _, r in rows.iterrows()] == [
        "delivered",
        "committed_miss",
        None,
        "battery_failure",
        None,
        "delivered",
    ]
    data = operating_curve_data(
        rows, ["base", "planner.kind", "uas.initial_energy_J"], {"base": {}, "planner.kind": {}}
    )
    (rec,) = data.to_dict("records")
    assert (rec["ran"], rec["delivered"], rec["committed_miss"], rec["battery_failure"]) == (
        5,
        2,
        1,
        1,
    )
    assert rec["budget_J"] == 2000.0 and rec["series"] == "risk_aware"


def test_route_changes_are_read_on_the_seeds_that_changed_before_the_decision():
    from rdv_sumo.batch.report import format_route_changes, route_change_table

    def row(case, seed, outcome, decision, decided_s, changed_s):
        return {
            "mission.reroute": case,
            "seed": seed,
            "outcome": outcome,
            "decision": decision,
            "decision_time_s": decided_s,
            "route_changed_s": changed_s,
        }

    rows = pd.DataFrame(
        [
            row("replan", 1, "rendezvous", "proceed", 20.0, 5.0),
            row("replan", 2, "abort", "proceed", 21.0, 9.0),  # a committed miss
            row("replan", 3, "rendezvous", "proceed", 20.0, 30.0),  # changed after deciding
            row("replan", 4, "error", None, None, None),
            row("abort", 1, "abort", "abort", 5.0, 5.0),
            row("abort", 2, "abort", "abort", 9.0, 9.0),
            row("abort", 3, "rendezvous", "proceed", 20.0, 30.0),
            row("none", 1, "rendezvous", "proceed", 20.0, None),
            row("none", 2, "failure", "proceed", 20.0, None),
            row("none", 3, "rendezvous", "proceed", 20.0, None),
        ]
    )
    table = route_change_table(rows, ["mission.reroute", "seed"])
    got = {
        r["mission.reroute"]: (r["n"], r["changed"], r["delivered_k"], r["committed_miss_k"])
        for r in table.to_dict("records")
    }
    assert got == {"replan": (2, 2, 1, 1), "abort": (2, 2, 0, 0), "none": (2, 0, 1, 0)}
    assert table.set_index("mission.reroute").loc["none", "battery_failure_k"] == 1
    text = format_route_changes(table, ["mission.reroute"], {"mission.reroute": {}})
    assert "1/2 50%" in text and text.startswith("route changes:")
    assert route_change_table(rows.assign(route_changed_s=None), ["mission.reroute"]).empty
