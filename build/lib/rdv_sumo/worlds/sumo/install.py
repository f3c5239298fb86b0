"""The SUMO installation of the eclipse-sumo package: SUMO_HOME, version, binaries, tools.

SUMO_HOME and the binaries come from the ``sumo`` Python package (eclipse-sumo), so the user
never sets SUMO_HOME.
"""

from __future__ import annotations

import importlib.metadata
import os
import pathlib
import subprocess

import sumo
import sumolib

from rdv_sumo.worlds.base import WorldError


def sumo_home() -> pathlib.Path:
    """The SUMO installation of the eclipse-sumo Python package."""
    return pathlib.Path(sumo.SUMO_HOME)


def sumo_version() -> str:
    """Version of the installed eclipse-sumo package, e.g. '1.28.0'."""
    try:
        return importlib.metadata.version("eclipse-sumo")
    except importlib.metadata.PackageNotFoundError:  # a SUMO build outside pip
        return str(getattr(sumo, "__version__", "unknown"))


def sumo_binary(name: str) -> str:
    """Absolute path of a SUMO executable ('sumo', 'sumo-gui', 'netgenerate', 'duarouter')."""
    binary = sumolib.checkBinary(name, bindir=str(sumo_home() / "bin"))
    if not pathlib.Path(binary).is_file():
        raise WorldError(
            f"SUMO executable {name!r} not found in {sumo_home() / 'bin'}; "
            "reinstall SUMO with `pip install --force-reinstall eclipse-sumo`"
        )
    return binary


def _proj_data_env() -> dict[str, str]:
    """PROJ_LIB/PROJ_DATA for the sumo package's PROJ data, unless the user has chosen PROJ."""
    proj = sumo_home() / "data" / "proj"
    if proj.is_dir() and not (os.environ.get("PROJ_LIB") or os.environ.get("PROJ_DATA")):
        return {"PROJ_LIB": str(proj), "PROJ_DATA": str(proj)}
    return {}


def use_sumo_proj_data() -> None:
    """Point PROJ (used by libsumo for geo-referenced networks) at the sumo package's data in
    this process; without PROJ data, PROJ warns on every coordinate lookup."""
    os.environ.update(_proj_data_env())


def sumo_env() -> dict[str, str]:
    """Environment for SUMO subprocesses: SUMO_HOME (for XML validation and the python tools)
    and the PROJ data of the sumo package."""
    return {**os.environ, "SUMO_HOME": str(sumo_home()), **_proj_data_env()}


def run_sumo_tool(
    args: list[str],
    what: str,
    cwd: pathlib.Path | None = None,
    timeout_s: float = 600.0,
    check: bool = True,
) -> subprocess.CompletedProcess[str]:
    """Run a SUMO program quietly (output captured); with `check`, a failure raises WorldError
    quoting the tool's own error lines."""
    try:
        proc = subprocess.run(
            args,
            cwd=cwd,
            env=sumo_env(),
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise WorldError(f"{what} failed to run: {exc}") from None
    if check and proc.returncode != 0:
        raise WorldError(f"{what} failed (exit code {proc.returncode}): {tool_errors(proc)}")
    return proc


def tool_errors(proc: subprocess.CompletedProcess[str], max_lines: int = 5) -> str:
    """The 'Error:' lines of a SUMO tool's output (or its last lines when it printed none)."""
    lines = [ln.strip() for ln in (proc.stderr + "\n" + proc.stdout).splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln.lower()] or lines[-max_lines:]
    return " | ".join(errors[:max_lines]) or "no output"
