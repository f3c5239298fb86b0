"""The network registry: shipped networks, generated (cached) networks, user paths, errors."""

from __future__ import annotations

import gzip
import os
import pathlib
import shutil
import subprocess
import sys

import pytest
import sumo
import sumolib

from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo import networks
from rdv_sumo.worlds.sumo.networks import list_networks, resolve_network

REPO = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture
def cache(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> pathlib.Path:
    """An empty network cache for one test."""
    monkeypatch.setenv("RDV_SUMO_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "networks"  # each kind of cached file has its own folder


def test_registry_lists_the_networks() -> None:
    assert {"berlin_adlershof", "braunschweig", "ingolstadt", "grid", "spider"} <= set(
        list_networks()
    )
    assert list_networks() == sorted(list_networks())


@pytest.mark.parametrize(
    "name, relative",
    [
        ("berlin_adlershof", "tools/game/DRT/osm.net.xml"),
        ("braunschweig", "tools/game/bs3d/bs.net.xml"),
        ("ingolstadt", "tools/game/fkk_in/ingolstadt.net.xml.gz"),
    ],
)
def test_shipped_networks_resolve_inside_the_sumo_package(name: str, relative: str) -> None:
    path = resolve_network(name)
    assert path == pathlib.Path(sumo.SUMO_HOME) / relative  # used in place, not copied
    assert path.is_file()


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(WorldError) as err:
        resolve_network("atlantis")
    message = str(err.value)
    assert "'atlantis'" in message and "berlin_adlershof" in message and "grid" in message
    assert ".net.xml" in message  # says that a path works too


def test_missing_file_names_the_path(tmp_path: pathlib.Path) -> None:
    missing = tmp_path / "nowhere" / "city.net.xml"
    with pytest.raises(WorldError, match=r"city\.net\.xml.*does not exist; check the path"):
        resolve_network(str(missing))


def test_shipped_network_missing_from_the_install(
    monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path
) -> None:
    monkeypatch.setattr(networks, "sumo_home", lambda: tmp_path)
    with pytest.raises(WorldError, match=r"osm\.net\.xml.*missing; reinstall"):
        resolve_network("berlin_adlershof")


def test_a_users_own_network_file(tmp_path: pathlib.Path) -> None:
    source = resolve_network("ingolstadt")
    mine = tmp_path / "my town.net.xml.gz"
    shutil.copy(source, mine)
    assert resolve_network(str(mine)) == mine.resolve()
    plain = tmp_path / "plain.net.xml"
    with gzip.open(source, "rb") as fh:
        plain.write_bytes(fh.read())
    assert resolve_network(str(plain)) == plain.resolve()


def test_default_cache_directory(monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path) -> None:
    monkeypatch.delenv("RDV_SUMO_CACHE", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert networks.cache_dir() == pathlib.Path.home() / ".cache" / "rdv-sumo" / "networks"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert networks.cache_dir() == tmp_path / "rdv-sumo" / "networks"


@pytest.mark.sumo
def test_generated_network_is_built_once(
    cache: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = resolve_network("grid")
    assert path.parent == cache and path.name.startswith("grid-") and path.is_file()
    net = sumolib.net.readNet(str(path))
    assert len(net.getNodes()) == 36  # the registry's 6 x 6 grid
    assert {e.getSpeed() for e in net.getEdges()} == {13.89}
    assert list(cache.iterdir()) == [path]  # no temporary files left behind

    def fail(*args, **kwargs):
        raise AssertionError("netgenerate ran again although the network is cached")

    monkeypatch.setattr(networks, "run_sumo_tool", fail)
    mtime = path.stat().st_mtime_ns
    assert resolve_network("grid") == path
    assert path.stat().st_mtime_ns == mtime


@pytest.mark.sumo
def test_concurrent_processes_share_the_cache(cache: pathlib.Path) -> None:
    code = "from rdv_sumo.worlds.sumo.networks import resolve_network; print(resolve_network('spider'))"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ),
        )
        for _ in range(3)
    ]
    outputs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), outputs
    paths = {out.strip() for out, _ in outputs}
    assert len(paths) == 1
    path = pathlib.Path(paths.pop())
    assert sorted(cache.iterdir()) == [path]  # one network, no half-written leftovers
    assert len(sumolib.net.readNet(str(path)).getEdges()) > 50


@pytest.mark.sumo
def test_netgenerate_failure_is_a_clear_error(
    cache: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    broken = networks.NetworkEntry(
        name="broken", kind="netgenerate", options=("--grid", "--grid.number", "-3")
    )
    monkeypatch.setitem(networks._registry(), "broken", broken)
    with pytest.raises(WorldError, match="netgenerate for network 'broken' failed"):
        resolve_network("broken")
    assert not any(cache.iterdir())  # the temporary file was removed
