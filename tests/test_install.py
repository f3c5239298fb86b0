"""Installed like a user installs it: the built wheel in a fresh virtual environment, run from
an empty folder, finds its shipped scenarios and network registry and flies the default map."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, str]]:
    """(the fresh venv, an empty working folder, the environment to run it in)."""
    base = tmp_path_factory.mktemp("install")
    dist = base / "dist"
    # Build from a copy of the checkout (its files, not what git ignores): setuptools builds
    # in the source tree.
    source = base / "source"
    tracked = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    )
    for name in tracked.stdout.decode().split("\0"):
        if name and (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    build = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(dist),
            str(source),
        ],
        base,
        dict(os.environ),
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = dist.glob("rdv_sumo-*.whl")
    target = base / "venv"
    venv.create(target, with_pip=True)
    python = str(target / "bin" / "python")
    site = Path(
        _run(
            [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            base,
            dict(os.environ),
        ).stdout.strip()
    )
    # The dependencies are this environment's (a plain path: its .pth files, among them the
    # editable install of the checkout, are not read); the package itself is the wheel's.
    (site / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    install = _run(
        [python, "-m", "pip", "install", "--no-deps", "--no-index", str(wheel)],
        base,
        dict(os.environ),
    )
    assert install.returncode == 0, install.stderr[-2000:]
    empty = base / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["RDV_SUMO_CACHE"] = str(base / "cache")
    return target, empty, env


def test_the_wheel_ships_scenarios_and_the_registry(installed):
    target, empty, env = installed
    code = (
        "import rdv_sumo, rdv_sumo.shipped as s; print(rdv_sumo.__file__); "
        "print(s.shipped_dir('networks')); print(sorted(s.shipped_scenarios())); "
        "print(s.shipped_sweeps()['example']); "
        "print(rdv_sumo.load_sweep('example').tasks[0].source)"
    )
    out = _run([str(target / "bin" / "python"), "-c", code], empty, env)
    assert out.returncode == 0, out.stderr
    package, networks, names, sweep, base = out.stdout.splitlines()
    assert Path(package).resolve().is_relative_to(target.resolve())
    assert Path(networks).resolve().is_relative_to(target.resolve())
    assert "berlin_adlershof" in names and "paper_low_risk" in names
    # a shipped scenario's base is found among the wheel's own shipped scenarios
    code = (
        "import rdv_sumo.shipped as s; from rdv_sumo.mission.scenario import load_scenario; "
        "sc = load_scenario(s.shipped_scenarios()['paper_high_risk']); "
        "print(sc.world_config.driver_speed_factor, sc.planner.horizon_s)"
    )
    out = _run([str(target / "bin" / "python"), "-c", code], empty, env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1.3", "200.0"]
    # the example sweeps ship too, and their bases (shipped scenarios by name) resolve there
    assert Path(sweep).resolve().is_relative_to(target.resolve())
    assert Path(base).name == "paper_high_risk.toml"
    assert Path(base).resolve().is_relative_to(target.resolve())


@pytest.mark.sumo
def test_commands_run_from_an_empty_folder(installed):
    target, empty, env = installed
    rdv = str(target / "bin" / "rdv-sumo")
    scenarios = _run([rdv, "scenarios"], empty, env)
    assert scenarios.returncode == 0, scenarios.stderr
    lines = scenarios.stdout.splitlines()
    assert any(line.startswith("paper_low_risk ") for line in lines)
    assert all(len(line.split(None, 1)) == 2 for line in lines)  # a name and a description
    networks = _run([rdv, "networks"], empty, env)
    assert networks.returncode == 0 and "berlin_adlershof" in networks.stdout, networks.stderr
    paper = _run([rdv, "run", "paper_low_risk", "--no-figures"], empty, env)
    assert paper.returncode == 0, paper.stderr
    summary = json.loads((empty / "runs" / "paper_low_risk-seed0" / "summary.json").read_text())
    assert summary["outcome"] == "rendezvous"
    city = _run([rdv, "run"], empty, env)
    assert city.returncode == 0, city.stderr
    summary = json.loads((empty / "runs" / "berlin_adlershof-seed0" / "summary.json").read_text())
    assert summary["network"] == "berlin_adlershof" and summary["outcome"] != "error"
    assert sorted(p.name for p in empty.iterdir()) == ["runs"]  # nothing else written here
