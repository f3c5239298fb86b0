"""Named SUMO road networks and where each comes from.

The registry (networks/registry.toml) lists two kinds of network:

* ``sumo_home``: a real OpenStreetMap network shipped inside the installed eclipse-sumo package,
  resolved against SUMO_HOME (never copied);
* ``netgenerate``: a synthetic network (grid, spider) built with SUMO's netgenerate on first use
  and cached.  The cache directory is ``~/.cache/rdv-sumo/networks`` (``$RDV_SUMO_CACHE/networks`` when that
  variable is set); files are written to a temporary name and moved in
  place with ``os.replace``, so concurrent processes never read a half-written network.

Anything else is taken as a path to the user's own ``.net.xml`` / ``.net.xml.gz``.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import tempfile
import tomllib
from dataclasses import dataclass
from functools import lru_cache

from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.shipped import cache_dir as shipped_cache_dir
from rdv_sumo.shipped import shipped_dir
from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.install import (
    run_sumo_tool,
    sumo_binary,
    sumo_home,
    sumo_version,
)

REGISTRY_FILE = shipped_dir("networks") / "registry.toml"
CACHE_ENV_VAR = "RDV_SUMO_CACHE"
_NET_SUFFIXES = (".net.xml", ".net.xml.gz")


# --- the registry ----------------------------------------------------------------------------


@dataclass(frozen=True)
class NetworkEntry:
    """One registry entry: `path` relative to SUMO_HOME, or netgenerate `options`."""

    name: str
    kind: str
    description: str = ""
    path: str = ""
    options: tuple[str, ...] = ()
    spread: tuple[float, float] | None = None  # the fitted (q (m/s)², τ s) of its traffic
    shape: ResidualShape | None = None  # the calibrated model's measured residual quantiles


@lru_cache(maxsize=1)
def _registry() -> dict[str, NetworkEntry]:
    try:
        raw = tomllib.loads(REGISTRY_FILE.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise WorldError(
            f"network registry {REGISTRY_FILE} is missing; restore it from the "
            "repository or give a path to a .net.xml file"
        ) from None
    entries = {}
    for name, table in raw.items():
        kind = table.get("kind", "")
        if kind not in ("sumo_home", "netgenerate"):
            raise WorldError(
                f"{REGISTRY_FILE}: network {name!r} has kind {kind!r}; "
                "use 'sumo_home' or 'netgenerate'"
            )
        entries[name] = NetworkEntry(
            name=name,
            kind=kind,
            description=str(table.get("description", "")),
            path=str(table.get("path", "")),
            options=tuple(str(o) for o in table.get("options", ())),
            spread=_spread_of(name, table.get("spread")),
            shape=_shape_of(name, table.get("shape")),
        )
    return entries


def list_networks() -> list[str]:
    """Names of the registered networks, sorted."""
    return sorted(_registry())


def network_description(name: str) -> str:
    """The registry's one-line description of a named network."""
    return _registry()[name].description if name in _registry() else ""


def cache_dir() -> pathlib.Path:
    """Where generated networks are kept: the user cache's networks/ (`rdv_sumo.shipped.cache_dir`)."""
    return shipped_cache_dir("networks")


def _spread_of(name: str, table: object) -> tuple[float, float] | None:
    if table is None:
        return None
    if not (isinstance(table, dict) and {"speed_var_m2ps2", "correlation_time_s"} <= set(table)):
        raise WorldError(
            f"{REGISTRY_FILE}: network {name!r}: spread needs speed_var_m2ps2 and "
            "correlation_time_s (as `rdv-sumo history --network-spread` prints)"
        )
    return (float(table["speed_var_m2ps2"]), float(table["correlation_time_s"]))


def _shape_of(name: str, table: object) -> ResidualShape | None:
    if table is None:
        return None
    try:
        return ResidualShape.from_dict(table)  # type: ignore[arg-type]
    except (KeyError, TypeError, ValueError) as e:
        raise WorldError(
            f"{REGISTRY_FILE}: network {name!r}: shape is not valid ({e}); paste it as "
            "`rdv-sumo calibrate SCENARIO --seeds A:B --fit-shape` prints it"
        ) from None


def network_shape(name: str) -> ResidualShape | None:
    """The residual shape measured for a registered network, None for others."""
    entry = _registry().get(name)
    return entry.shape if entry is not None else None


def network_spread(name: str) -> ProcessSpread | None:
    """The process spread fitted for a registered network, None for others."""
    entry = _registry().get(name)
    return ProcessSpread(*entry.spread) if entry is not None and entry.spread else None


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
            raise WorldError(
                f"network file {str(path)!r} does not exist; check the path "
                f"(relative paths start at {os.getcwd()}) or use a named network: "
                f"{', '.join(list_networks())}"
            )
        return path.resolve()
    raise WorldError(
        f"unknown network {name_or_path!r}; known networks: "
        f"{', '.join(list_networks())} — a path to a .net.xml or .net.xml.gz "
        "file works too"
    )


def _looks_like_path(text: str) -> bool:
    return (
        text.endswith(_NET_SUFFIXES)
        or text.endswith((".xml", ".gz"))
        or os.sep in text
        or "/" in text
        or pathlib.Path(text).expanduser().is_file()
    )


def _shipped_network(entry: NetworkEntry) -> pathlib.Path:
    path = sumo_home() / entry.path
    if not path.is_file():
        raise WorldError(
            f"network {entry.name!r} should be shipped with SUMO at {path}, but the "
            "file is missing; reinstall it with `pip install --force-reinstall "
            "eclipse-sumo` or give a path to your own .net.xml"
        )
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
        raise WorldError(
            f"cannot create the network cache {target.parent}: {exc}; set "
            f"{CACHE_ENV_VAR} to a writable directory"
        ) from None
    fd, tmp_name = tempfile.mkstemp(prefix=f".{entry.name}-", suffix=".net.xml", dir=target.parent)
    os.close(fd)
    tmp = pathlib.Path(tmp_name)
    try:
        run_sumo_tool(
            [
                sumo_binary("netgenerate"),
                *entry.options,
                "--output-file",
                str(tmp),
                "--no-warnings",
                "true",
            ],
            what=f"netgenerate for network {entry.name!r}",
        )
        tmp.chmod(0o644)  # mkstemp makes it private; the cache is shared like any other file
        os.replace(tmp, target)  # atomic: readers see no file or the whole file
    finally:
        tmp.unlink(missing_ok=True)
    return target
