"""Named SUMO road networks and where each comes from.

The registry (networks/registry.toml) lists two kinds of network:

* ``sumo_home``: a real OpenStreetMap network shipped inside the installed eclipse-sumo package,
  resolved against SUMO_HOME (never copied);
* ``netgenerate``: a synthetic network (grid, spider) built with SUMO's netgenerate on first use
  and cached.  The cache directory is ``~/.cache/rdv-sumo/networks`` unless the environment
  variable ``RDV_SUMO_CACHE`` names another; files are written to a temporary name and moved in
  place with ``os.replace``, so concurrent processes never read a half-written network.

Anything else is taken as a path to the user's own ``.net.xml`` / ``.net.xml.gz``.

SUMO_HOME and the binaries come from the ``sumo`` Python package (eclipse-sumo), so the user
never sets SUMO_HOME.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import pathlib
import subprocess
import tempfile
import tomllib
from dataclasses import dataclass
from functools import lru_cache

import sumo
import sumolib

from .worlds.base import WorldError

REGISTRY_FILE = pathlib.Path(__file__).resolve().parent.parent / "networks" / "registry.toml"
CACHE_ENV_VAR = "RDV_SUMO_CACHE"
_NET_SUFFIXES = (".net.xml", ".net.xml.gz")


# --- the SUMO installation -------------------------------------------------------------------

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
        raise WorldError(f"SUMO executable {name!r} not found in {sumo_home() / 'bin'}; "
                         "reinstall SUMO with `pip install --force-reinstall eclipse-sumo`")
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


def run_sumo_tool(args: list[str], what: str, cwd: pathlib.Path | None = None,
                  timeout_s: float = 600.0, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run a SUMO program quietly (output captured); with `check`, a failure raises WorldError
    quoting the tool's own error lines."""
    try:
        proc = subprocess.run(args, cwd=cwd, env=sumo_env(), capture_output=True, text=True,
                              timeout=timeout_s, check=False)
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


# --- the registry ----------------------------------------------------------------------------

@dataclass(frozen=True)
class NetworkEntry:
    """One registry entry: `path` relative to SUMO_HOME, or netgenerate `options`."""

    name: str
    kind: str
    description: str = ""
    path: str = ""
    options: tuple[str, ...] = ()


@lru_cache(maxsize=1)
def _registry() -> dict[str, NetworkEntry]:
    try:
        raw = tomllib.loads(REGISTRY_FILE.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise WorldError(f"network registry {REGISTRY_FILE} is missing; restore it from the "
                         "repository or give a path to a .net.xml file") from None
    entries = {}
    for name, table in raw.items():
        kind = table.get("kind", "")
        if kind not in ("sumo_home", "netgenerate"):
            raise WorldError(f"{REGISTRY_FILE}: network {name!r} has kind {kind!r}; "
                             "use 'sumo_home' or 'netgenerate'")
        entries[name] = NetworkEntry(name=name, kind=kind,
                                     description=str(table.get("description", "")),
                                     path=str(table.get("path", "")),
                                     options=tuple(str(o) for o in table.get("options", ())))
    return entries


def list_networks() -> list[str]:
    """Names of the registered networks, sorted."""
    return sorted(_registry())


def network_description(name: str) -> str:
    """The registry's one-line description of a named network."""
    return _registry()[name].description if name in _registry() else ""


def cache_dir() -> pathlib.Path:
    """Where generated networks are kept: $RDV_SUMO_CACHE or ~/.cache/rdv-sumo/networks."""
    override = os.environ.get(CACHE_ENV_VAR)
    return pathlib.Path(override).expanduser() if override else (
        pathlib.Path.home() / ".cache" / "rdv-sumo" / "networks")


def resolve_network(name_or_path: str) -> pathlib.Path:
    """The .net.xml(.gz) file for a registry name or a path; generated networks are built once.

    Raises WorldError for an unknown name (listing the known ones) or a missing file.
    """
    entries = _registry()
    if name_or_path in entries:
        entry = entries[name_or_path]
        if entry.kind == "sumo_home":
            return _shipped_network(entry)
        return _generated_network(entry)
    if _looks_like_path(name_or_path):
        path = pathlib.Path(name_or_path).expanduser()
        if not path.is_file():
            raise WorldError(f"network file {str(path)!r} does not exist; check the path "
                             f"(relative paths start at {os.getcwd()}) or use a named network: "
                             f"{', '.join(list_networks())}")
        return path.resolve()
    raise WorldError(f"unknown network {name_or_path!r}; known networks: "
                     f"{', '.join(list_networks())} — a path to a .net.xml or .net.xml.gz "
                     "file works too")


def _looks_like_path(text: str) -> bool:
    return (text.endswith(_NET_SUFFIXES) or text.endswith((".xml", ".gz"))
            or os.sep in text or "/" in text or pathlib.Path(text).expanduser().is_file())


def _shipped_network(entry: NetworkEntry) -> pathlib.Path:
    path = sumo_home() / entry.path
    if not path.is_file():
        raise WorldError(f"network {entry.name!r} should be shipped with SUMO at {path}, but the "
                         "file is missing; reinstall it with `pip install --force-reinstall "
                         "eclipse-sumo` or give a path to your own .net.xml")
    return path


def _generated_network(entry: NetworkEntry) -> pathlib.Path:
    """Build the network with netgenerate unless the cache already holds it."""
    # The key covers the options and the SUMO version: another netgenerate may build another net.
    key = hashlib.sha256(json.dumps([list(entry.options), sumo_version()]).encode()).hexdigest()
    target = cache_dir() / f"{entry.name}-{key[:12]}.net.xml"
    if target.is_file():
        return target
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WorldError(f"cannot create the network cache {target.parent}: {exc}; set "
                         f"{CACHE_ENV_VAR} to a writable directory") from None
    fd, tmp_name = tempfile.mkstemp(prefix=f".{entry.name}-", suffix=".net.xml",
                                    dir=target.parent)
    os.close(fd)
    tmp = pathlib.Path(tmp_name)
    try:
        run_sumo_tool([sumo_binary("netgenerate"), *entry.options, "--output-file", str(tmp),
                       "--no-warnings", "true"],
                      what=f"netgenerate for network {entry.name!r}")
        tmp.chmod(0o644)  # mkstemp makes it private; the cache is shared like any other file
        os.replace(tmp, target)  # atomic: readers see no file or the whole file
    finally:
        tmp.unlink(missing_ok=True)
    return target
