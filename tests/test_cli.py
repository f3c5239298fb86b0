"""Every command-line input that can be wrong: one line on stderr, exit code 2, no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from rdv_sumo.cli.main import main
from rdv_sumo.shipped import shipped_scenarios

ROOT = Path(__file__).resolve().parents[1]


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("rdv-sumo"), err
    assert "Traceback" not in err
    return lines[0]


def test_a_scenario_that_is_not_utf8(tmp_path, capsys):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('name = "Müller"\n'.encode("latin-1"))
    msg = _fails(["run", str(bad)], capsys)
    assert "not UTF-8" in msg and "latin1.toml" in msg


@pytest.mark.parametrize("seed", ["-1", "2147483648", "seven", "1.5"])
def test_a_seed_out_of_range_or_not_a_number(seed, capsys):
    msg = _fails(["run", "paper_low_risk", "--seed", seed], capsys)
    assert "--seed" in msg


def test_a_seed_out_of_range_in_the_file(tmp_path, capsys):
    text = (ROOT / "scenarios" / "paper_low_risk.toml").read_text().replace("seed = 0", "seed = -3")
    (tmp_path / "neg.toml").write_text(text)
    assert "'seed' must lie in [0," in _fails(["run", str(tmp_path / "neg.toml")], capsys)


def test_an_unknown_scenario_name_lists_the_shipped_ones(capsys):
    msg = _fails(["run", "paper_medium_risk"], capsys)
    assert "paper_low_risk" in msg and "rdv-sumo scenarios" in msg


def test_a_folder_given_as_scenario(capsys):
    assert "does not exist" in _fails(["run", str(ROOT / "scenarios") + "/"], capsys)


def test_an_unknown_command_and_an_unknown_flag(capsys):
    assert "invalid choice" in _fails(["fly"], capsys)
    assert "unrecognized arguments" in _fails(["run", "--sed", "3"], capsys)


def test_batch_with_no_workers(capsys):
    assert "--workers must be at least 1" in _fails(
        ["batch", str(ROOT / "sweeps" / "example.toml"), "--workers", "0"], capsys
    )


def test_history_of_a_synthetic_scenario(capsys):
    assert "needs world = 'sumo'" in _fails(["history", "paper_low_risk"], capsys)


def test_scenarios_lists_every_shipped_scenario_with_its_description(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(shipped_scenarios())
    assert all(len(line.split(None, 1)) == 2 for line in lines)
