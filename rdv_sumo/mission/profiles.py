"""The mission's side of the historical profiles: which file a scenario means, making it when
asked, and loading the profile and prior of the car's departure bin.

A mission whose scenario says `[history] kind = "file"` loads the profile of the bin its car
departs in (the bin containing `sumo.warmup_s`, else the nearest one); with
`[regression] prior_source = "history"` its prior is that bin's (μ₀, Σ_m).  A missing file is an
error that says how to make it (or it is made, with `make_if_missing = true`); a file made for
another network or route is refused.
"""

from __future__ import annotations

import pathlib
import sys
from typing import Any

from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.core.regression import Basis, Posterior
from rdv_sumo.history.fit import basis_descriptor, fit_prior
from rdv_sumo.history.make import (
    DEFAULT_RUNS,
    HistoryError,
    HistoryRequest,
    make_history,
    network_sha256,
)
from rdv_sumo.history.store import (
    History,
    HistoryFileError,
    read_history,
    write_history,
)
from rdv_sumo.mission.scenario import Scenario, ScenarioError
from rdv_sumo.shipped import cache_dir, is_shipped
from rdv_sumo.worlds.registry import WORLDS


def _sumo_scenario(scenario: Scenario) -> None:
    if scenario.world != "sumo":
        raise ScenarioError(
            f"{scenario.source}: a history profile (`rdv-sumo history`, "
            "[history] kind = 'file') is learned from SUMO traffic on the "
            f"scenario's route; it needs world = 'sumo', not {scenario.world!r}"
        )


def default_output_path(scenario: Scenario) -> pathlib.Path:
    """Where `rdv-sumo history` writes without --out: the scenario's own `[history] file` when
    it names one, else profiles/<name>.parquet beside the scenarios/ directory the scenario is
    in (in the scenario's directory when that is not called scenarios; in the user cache for a
    scenario shipped with the package)."""
    if scenario.history.kind == "file":
        return history_file(scenario)
    if is_shipped(scenario.source):
        return cache_dir("profiles") / f"{scenario.name}.parquet"
    folder = pathlib.Path(scenario.source).resolve().parent
    if folder.name == "scenarios":
        folder = folder.parent
    return folder / "profiles" / f"{scenario.name}.parquet"


def history_file(scenario: Scenario) -> pathlib.Path:
    """`[history] file`: relative paths are taken from the scenario file's directory, except
    for a scenario shipped with the package, whose profiles live in the user cache
    (`$RDV_SUMO_CACHE/profiles` or ~/.cache/rdv-sumo/profiles): nothing is written beside a
    shipped file."""
    path = pathlib.Path(scenario.history.file).expanduser()
    if not path.is_absolute():
        if is_shipped(scenario.source):
            return cache_dir("profiles") / path.name
        path = pathlib.Path(scenario.source).resolve().parent / path
    return path.resolve()


def history_request(scenario: Scenario) -> HistoryRequest:
    """The route, network and step of the scenario's missions, as a history needs them (the
    route is the one the scenario's own seed draws; no SUMO is started here)."""
    _sumo_scenario(scenario)
    step = scenario.mission.time_step_s
    world = WORLDS[scenario.world].make(
        scenario.world_config, scenario.seed, step, scenario.measurement, profile=None
    )
    return HistoryRequest(
        name=scenario.name,
        sumo=scenario.world_config,
        route_edges=tuple(world.route_edges),
        network_path=world.network_path,
        route_length_m=world.geometry.length_m,
        time_step_s=step,
        max_trace_s=scenario.mission.max_duration_s + scenario.mission.warmup_steps * step,
        basis=scenario.regression.make_basis(),
    )


def make_and_write(
    scenario: Scenario,
    out: pathlib.Path,
    runs: int = DEFAULT_RUNS,
    seed: int | None = None,
    **options,
) -> History:
    """Make the scenario's history (seeded by `seed`, default the scenario's) and write it to
    `out` (its figure is the caller's: `rdv_sumo.viz.history`)."""
    try:
        history = make_history(
            history_request(scenario),
            runs=runs,
            seed=scenario.seed if seed is None else int(seed),
            **options,
        )
    except HistoryError as err:
        raise ScenarioError(f"{scenario.source}: {err}") from None
    write_history(out, history)
    return history


def _how_to_make(scenario: Scenario, path: pathlib.Path) -> str:
    out = "" if path == default_output_path(scenario) else f" --out {path}"
    return f"rdv-sumo history {scenario.source}{out}"


def _mission_history(scenario: Scenario, world: Any) -> tuple[History, int]:
    """The scenario's history file, checked against the world, and the bin of its departure."""
    if scenario.history.kind != "file":
        raise ScenarioError(
            f"{scenario.source}: [regression] prior_source = 'history' needs "
            "[history] kind = 'file' (the profile the prior comes from)"
        )
    _sumo_scenario(scenario)
    path = history_file(scenario)
    if not path.is_file():
        if not scenario.history.make_if_missing:
            raise ScenarioError(
                f"{scenario.source} [history]: the profile {path} does not exist; make it with "
                f"`{_how_to_make(scenario, path)}` (or set make_if_missing = true to have "
                "`rdv-sumo run` make it)"
            )
        print(
            f"rdv-sumo: the history profile {path} is missing; making it from "
            f"{DEFAULT_RUNS} SUMO runs",
            file=sys.stderr,
        )
        make_and_write(scenario, path, runs=DEFAULT_RUNS)
    try:
        history = read_history(path)
    except HistoryFileError as err:
        raise ScenarioError(f"{scenario.source} [history]: {err}") from None
    _check_matches(scenario, world, history, path)
    return history, history.bin_for(float(scenario.world_config.warmup_s))


def _check_matches(scenario: Scenario, world: Any, history: History, path: pathlib.Path) -> None:
    """Refuse a profile made on another network or for another route."""
    meta = history.meta
    again = f"make one for this scenario with `{_how_to_make(scenario, path)}`"
    if meta["network_sha256"] != network_sha256(world.network_path):
        same_name = meta["network"] == scenario.world_config.network
        changed = ", whose file has changed since" if same_name else ""
        raise ScenarioError(
            f"{scenario.source} [history]: {path} was made on network {meta['network']!r} "
            f"({meta['network_file']}), but this scenario drives on {scenario.world_config.network!r} "
            f"({world.network_path.name}){changed}; {again}"
        )
    route = tuple(world.route_edges)
    theirs = tuple(meta["route_edges"])
    if theirs != route:
        raise ScenarioError(
            f"{scenario.source} [history]: {path} was made for another route ({len(theirs)} "
            f"edges, {theirs[0]} → {theirs[-1]}) than this scenario's ({len(route)} edges, "
            f"{route[0]} → {route[-1]}); {again}"
        )


def profile_for_mission(scenario: Scenario, world: Any) -> TabulatedProfile:
    """θ̇_h(t) of the scenario's history file for its car's departure bin."""
    history, b = _mission_history(scenario, world)
    return history.tabulated(b)


def prior_for_mission(scenario: Scenario, world: Any, basis: Basis) -> Posterior:
    """(μ₀, Σ_m) of the departure bin: the stored prior when the file was made with this basis,
    else fitted again from the stored traces with it."""
    history, b = _mission_history(scenario, world)
    if history.meta.get("basis") == basis_descriptor(basis):
        return history.prior(b)
    return fit_prior(history.traces, history.profile, basis, b)
