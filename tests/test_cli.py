"""Every command-line input that can be wrong: one line on stderr, exit code 2, no traceback;
and what the commands say they made, and where."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from rdv_sumo.cli.main import main
from rdv_sumo.shipped import shipped_scenarios, shipped_sweeps

from conftest import fails

ROOT = Path(__file__).resolve().parents[1]


def test_a_scenario_that_is_not_utf8(tmp_path, capsys):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('name = "Müller"\n'.encode("latin-1"))
    msg = fails(["run", str(bad)], capsys)
    assert "not UTF-8" in msg and "latin1.toml" in msg


@pytest.mark.parametrize("seed", ["-1", "2147483648", "seven", "1.5"])
def test_a_seed_out_of_range_or_not_a_number(seed, capsys):
    msg = fails(["run", "paper_low_risk", "--seed", seed], capsys)
    assert "--seed" in msg


def test_a_seed_out_of_range_in_the_file(tmp_path, capsys):
    text = (ROOT / "scenarios" / "paper_low_risk.toml").read_text().replace("seed = 0", "seed = -3")
    (tmp_path / "neg.toml").write_text(text)
    assert "'seed' must lie in [0," in fails(["run", str(tmp_path / "neg.toml")], capsys)


def test_an_unknown_scenario_name_lists_the_shipped_ones(capsys):
    msg = fails(["run", "paper_medium_risk"], capsys)
    assert "paper_low_risk" in msg and "rdv-sumo scenarios" in msg


def test_a_folder_given_as_scenario(capsys):
    assert "does not exist" in fails(["run", str(ROOT / "scenarios") + "/"], capsys)


def test_an_unknown_command_and_an_unknown_flag(capsys):
    assert "invalid choice" in fails(["fly"], capsys)
    assert "unrecognized arguments" in fails(["run", "--sed", "3"], capsys)


def test_batch_with_no_workers(capsys):
    assert "--workers must be at least 1" in fails(
        ["batch", str(ROOT / "sweeps" / "example.toml"), "--workers", "0"], capsys
    )


def test_history_of_a_synthetic_scenario(capsys):
    assert "needs world = 'sumo'" in fails(["history", "paper_low_risk"], capsys)


def test_scenarios_lists_every_shipped_scenario_with_its_description(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(shipped_scenarios())
    assert all(len(line.split(None, 1)) == 2 for line in lines)


def test_scenarios_prints_where_each_scenario_is(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    for line, (name, path) in zip(lines, shipped_scenarios().items(), strict=True):
        assert line.startswith(name) and line.endswith(f"({path})") and path.is_file()


def test_sweeps_lists_the_shipped_sweeps_with_their_paths(capsys):
    assert main(["sweeps"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(shipped_sweeps())
    assert "example" in shipped_sweeps()
    for line, path in zip(lines, shipped_sweeps().values(), strict=True):
        assert line.endswith(f"({path})") and path.is_file()
        assert len(line.split()) > 2  # a description between name and path


def test_batch_takes_a_shipped_sweep_by_name(tmp_path, capsys):
    assert main(["batch", "example", "--dry-run", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split("\t") == ["task_id", "base", "seed", "planner.kind", "done"]
    assert len(out) == 7 and all(line.split("\t")[1] == "paper_high_risk" for line in out[1:])


def test_an_unknown_sweep_name_lists_the_shipped_ones(capsys):
    msg = fails(["batch", "exampel"], capsys)
    assert "'exampel' is neither a sweep file nor a shipped sweep" in msg
    assert "example" in msg and "rdv-sumo sweeps" in msg


def test_report_errors_have_the_common_prefix(tmp_path, capsys):
    msg = fails(["report", str(tmp_path)], capsys)
    assert msg.startswith("rdv-sumo: error: no result rows in") and "rdv-sumo batch" in msg
    msg = fails(["report", str(tmp_path), "--reference", "planner.kind"], capsys)
    assert msg.startswith("rdv-sumo: error: --reference takes KEY=VALUE")


def test_a_bad_set_is_a_one_line_error(capsys):
    msg = fails(["run", "paper_low_risk", "--set", "planner.kind"], capsys)
    assert "--set takes KEY=VALUE" in msg
    msg = fails(["run", "paper_low_risk", "--set", "planner.knd=robust"], capsys)
    assert "unknown key 'knd'" in msg and "[planner]" in msg


def test_animate_on_a_folder_that_is_not_a_run(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not a run")
    msg = fails(["animate", str(tmp_path)], capsys)
    assert f"{tmp_path} is not a run folder" in msg
    assert "summary.json, log.parquet, scenario.json, route.parquet" in msg
    assert "re-run" not in msg  # nothing was ever run here: nothing to re-run
    (tmp_path / "rows").mkdir()  # a batch folder: its missions' folders are under runs/
    msg = fails(["animate", str(tmp_path)], capsys)
    assert "is a batch folder" in msg and str(tmp_path / "runs") in msg


def test_calibrate_on_a_batch_without_logs_names_keep_logs(tmp_path, capsys):
    (tmp_path / "rows").mkdir()
    (tmp_path / "rows" / "0123456789abcdef.parquet").write_bytes(b"")
    msg = fails(["calibrate", str(tmp_path), "--no-figures"], capsys)
    assert msg.startswith("rdv-sumo: error:") and "--keep-logs" in msg
    assert "no scoreable plan" not in msg


def test_fit_shape_on_evaluation_seeds_is_refused(capsys):
    msg = fails(["calibrate", "paper_low_risk", "--fit-shape", "--seeds", "1000:1002"], capsys)
    assert msg.startswith("rdv-sumo: error: --fit-shape") and "--seeds 200:400" in msg


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("paper") / "run"
    assert main(["run", "paper_low_risk", "--out", str(out), "--no-figures"]) == 0
    return out


def test_animate_says_the_video_its_length_and_the_wall_time(paper_run, capsys):
    capsys.readouterr()
    video = paper_run / "short.gif"
    assert main(["animate", str(paper_run), "--out", str(video), "--fps", "25"]) == 0
    captured = capsys.readouterr()
    frames = len(pd.read_parquet(paper_run / "log.parquet"))
    last = captured.out.strip().splitlines()[-1]
    assert last.startswith(f"animation  {video}: {frames / 25:.1f} s of video ({frames} frames")
    assert last.endswith(" s wall time") and video.is_file()
    assert f"{frames}/{frames}" in captured.err  # the progress bar reached the last frame
