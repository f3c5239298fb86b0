"""The mission's side of the network speed table (`[history] kind = "network"`): which table a
scenario means, making it on first use, and composing a route's θ̇_h(t) from it.

Which table.  `[history] file`, when given, names it (relative to the scenario file; made there
only with `make_if_missing = true`).  Otherwise a table shipped with the package for the
scenario's network (networks/history/<network>.parquet) is used when it was made from the same
traffic (its key matches), else the user cache's (`<cache>/history/<key>/table.parquet`, made on
first use: `rdv_sumo.history.network_make`, with a progress bar, resumable by run and under a
lock that concurrent batch workers wait on).  A table made on another network, or from other
traffic, is refused with the command that makes the right one; a table made with another SUMO
version is used with a warning.

Which profile.  The route's cells read the time bins of a car departing at `[sumo] warmup_s`
(the missions' departure; as `kind = "file"` picks its bin), and the start-up, the fallback and
the clock are the world's (`SumoWorld.default_profile`).
"""

from __future__ import annotations

import pathlib
import sys
import warnings
from functools import lru_cache
from typing import Any

from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.history.make import network_sha256
from rdv_sumo.history.network import (
    NetworkTable,
    NetworkTableError,
    compose_route_profile,
    read_table,
    write_table,
)
from rdv_sumo.history.network_make import (
    TABLE_FILE,
    TableRequest,
    demand_time_bins,
    make_table,
    table_key,
)
from rdv_sumo.mission.scenario import Scenario, ScenarioError, file_of_scenario
from rdv_sumo.shipped import cache_dir, shipped_dir
from rdv_sumo.worlds.base import Observation
from rdv_sumo.worlds.sumo.install import sumo_version


def table_request(scenario: Scenario, world: Any) -> TableRequest:
    """The table a scenario's missions read: its world's network and traffic, its step and the
    `[history]` time bins (default: the demand's) and runs."""
    h = scenario.history
    cfg = scenario.world_config
    try:
        return TableRequest(
            sumo=cfg,
            route_edges=tuple(world.route_edges),
            network_path=world.network_path,
            time_step_s=scenario.mission.time_step_s,
            time_bins_s=h.time_bins_s or demand_time_bins(cfg),
            runs=h.runs,
        )
    except ValueError as err:
        raise ScenarioError(f"{scenario.source} [history]: {err}") from None


def shipped_table_path(network: str) -> pathlib.Path:
    """Where a table for a registry network would ship: networks/history/<network>.parquet."""
    return shipped_dir("networks") / "history" / f"{network}.parquet"


def cache_folder(request: TableRequest) -> pathlib.Path:
    """The user cache's folder of a table: <cache>/history/<key>/."""
    return cache_dir("history") / table_key(request)


def explicit_table_path(scenario: Scenario) -> pathlib.Path | None:
    """`[history] file` as a path (relative to the scenario file), None when not given."""
    text = scenario.history.file
    return file_of_scenario(scenario, text, "history") if text else None


def how_to_make(scenario: Scenario, out: pathlib.Path | None = None) -> str:
    where = f" --out {out}" if out is not None else ""
    return f"rdv-sumo history {scenario.source} --network-table{where}"


@lru_cache(maxsize=8)
def _read(path: pathlib.Path, mtime_ns: int, size: int) -> NetworkTable:
    return read_table(path)


def _read_cached(path: pathlib.Path) -> NetworkTable:
    """A table read once per process and file version (batch workers fly many missions)."""
    st = path.stat()
    return _read(path, st.st_mtime_ns, st.st_size)


def check_table(
    scenario: Scenario, request: TableRequest, table: NetworkTable, path: pathlib.Path
) -> None:
    """Refuse a table of another network or other traffic; warn about another SUMO version."""
    meta = table.meta
    explicit = explicit_table_path(scenario)
    again = f"make one for this scenario with `{how_to_make(scenario, explicit)}`"
    if meta.get("network_sha256") != network_sha256(request.network_path):
        raise ScenarioError(
            f"{scenario.source} [history]: the network table {path} was made on network "
            f"{meta.get('network')!r} ({meta.get('network_file')}), not on this scenario's "
            f"{request.network_path.name} as it is now; {again}"
        )
    if meta.get("key") != table_key(request):
        raise ScenarioError(
            f"{scenario.source} [history]: the network table {path} was made from other "
            "traffic (demand, drivers, step, time bins or runs differ from this scenario's, "
            f"or an older table model); {again}"
        )
    if meta.get("sumo_version") != sumo_version():
        warnings.warn(
            f"the network table {path} was made with SUMO {meta.get('sumo_version')}, this is "
            f"SUMO {sumo_version()}; its speeds may differ from this SUMO's ({again})",
            stacklevel=2,
        )


def table_for_mission(
    scenario: Scenario, world: Any, *, progress: bool = True
) -> tuple[NetworkTable, pathlib.Path]:
    """The scenario's network table (see the module docstring) and the file it came from."""
    request = table_request(scenario, world)
    explicit = explicit_table_path(scenario)
    if explicit is not None:
        if not explicit.is_file():
            if not scenario.history.make_if_missing:
                raise ScenarioError(
                    f"{scenario.source} [history]: the network table {explicit} does not exist; "
                    f"make it with `{how_to_make(scenario, explicit)}` (or set "
                    "make_if_missing = true to have `rdv-sumo run` make it)"
                )
            make_and_write_table(scenario, world, explicit, progress=progress)
        path = explicit
    else:
        shipped = shipped_table_path(scenario.world_config.network)
        path = cache_folder(request) / TABLE_FILE
        if shipped.is_file() and _read_cached(shipped).meta.get("key") == table_key(request):
            path = shipped
        elif not path.is_file():
            if progress:
                print(
                    f"rdv-sumo: making the network table of {request.network_path.name} for "
                    f"this traffic ({request.runs} SUMO runs) into {path.parent}",
                    file=sys.stderr,
                )
            make_table(request, path.parent, progress=progress)
    try:
        table = _read_cached(path)
    except NetworkTableError as err:
        raise ScenarioError(f"{scenario.source} [history]: {err}") from None
    check_table(scenario, request, table, path)
    return table, path


def make_and_write_table(
    scenario: Scenario,
    world: Any,
    out: pathlib.Path | None = None,
    *,
    workers: int = 1,
    progress: bool = True,
) -> tuple[NetworkTable, pathlib.Path]:
    """Make the scenario's table in the user cache (resuming what is there) and copy it to
    `out` when given; returns it and where it is."""
    request = table_request(scenario, world)
    folder = cache_folder(request)
    table = make_table(request, folder, workers=workers, progress=progress)
    if out is None:
        return table, folder / TABLE_FILE
    write_table(out, table)
    return table, out


def limits_under_way(world: Any, obs: Observation, geometry: Any = None) -> TabulatedProfile:
    """The speed-limit walk of the world's route (or `geometry`) from where `obs` has the car:
    its measured θ and speed, at its car time."""
    return world.default_profile(
        geometry,
        from_theta_m=obs.theta_meas_m,
        speed_mps=max(obs.theta_dot_meas_mps, 0.0),
        car_time_s=obs.car_time_s,
    )


def compose_for_world(
    scenario: Scenario,
    world: Any,
    table: NetworkTable,
    geometry: Any = None,
    depart_time_s: float | None = None,
    *,
    under_way: Observation | None = None,
) -> TabulatedProfile:
    """θ̇_h(t) of the world's route (or `geometry`) from the table, for a car departing at
    `depart_time_s` (default the missions' `[sumo] warmup_s`); or, given `under_way`, from
    where that observation has the car (measured θ and speed, its clocks)."""
    from rdv_sumo.worlds.sumo.world import depart_theta_m

    geometry = world.geometry if geometry is None else geometry
    cfg = scenario.world_config
    if under_way is None:
        start = dict(
            depart_time_s=float(cfg.warmup_s if depart_time_s is None else depart_time_s),
            depart_theta_m=depart_theta_m(geometry),
            fallback=world.default_profile(geometry),
            depart_speed_mps=cfg.target.depart_speed_mps,
            clock_offset_s=world.time_step_s,
        )
    else:
        start = dict(
            depart_time_s=under_way.world_time_s,
            depart_theta_m=under_way.theta_meas_m,
            fallback=limits_under_way(world, under_way, geometry),
            depart_speed_mps=max(under_way.theta_dot_meas_mps, 0.0),
            clock_offset_s=under_way.car_time_s,
        )
    composed = compose_route_profile(geometry, table, accel_mps2=cfg.drivers.accel_mps2, **start)
    return composed.profile


def network_profile_for_mission(scenario: Scenario, world: Any) -> TabulatedProfile:
    """The mission's θ̇_h(t) composed from the scenario's network table."""
    table, _ = table_for_mission(scenario, world)
    return compose_for_world(scenario, world, table)
