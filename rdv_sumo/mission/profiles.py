"""The mission's side of the historical profiles: which file a scenario means, making it when
asked, and loading the profile and prior of the car's departure bin.

A mission whose scenario says `[history] kind = "file"` loads the profile of the bin its car
departs in (the bin containing `sumo.warmup_s`, else the nearest one); with
`[regression] prior_source = "history"` its prior is that bin's (μ₀, Σ_m).  A missing file is an
error that says how to make it (or it is made, with `make_if_missing = true`); a file made for
another network or route is refused.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
from collections.abc import Callable
from typing import Any

from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.core.regression import Basis, Posterior
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import ProcessSpread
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
from rdv_sumo.mission.calibration import calibration_for_mission, fit_command
from rdv_sumo.mission.scenario import Scenario, ScenarioError, file_of_scenario
from rdv_sumo.shipped import cache_dir, is_shipped
from rdv_sumo.worlds.registry import WORLDS
from rdv_sumo.worlds.sumo.networks import network_shape, network_spread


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
    return file_of_scenario(scenario, scenario.history.file, "profiles")


def history_request(
    scenario: Scenario,
    seed: int | None = None,
    profile: Callable[[Any], TabulatedProfile] | None = None,
) -> HistoryRequest:
    """The route, network and step of the scenario's missions, as a history needs them, and the
    predictor to replay for the spread (the route is the one `seed`, default the scenario's,
    draws; no SUMO is started here).  The profile the predictor replays with: `profile(world)`
    when given, else the route's speed limits with `[history] kind = "speed_limits"`, else
    none (the file's own, cross-fitted)."""
    _sumo_scenario(scenario)
    step = scenario.mission.time_step_s
    world = WORLDS[scenario.world].make(
        scenario.world_config,
        scenario.seed if seed is None else seed,
        step,
        scenario.measurement,
        profile=None,
    )
    reg = scenario.regression
    return HistoryRequest(
        name=scenario.name,
        sumo=scenario.world_config,
        route_edges=tuple(world.route_edges),
        network_path=world.network_path,
        route_length_m=world.geometry.length_m,
        time_step_s=step,
        max_trace_s=scenario.mission.max_duration_s + scenario.mission.warmup_steps * step,
        basis=reg.make_basis(),
        prior=reg.prior(),
        measurement=scenario.measurement,
        mission_profile=profile(world)
        if profile is not None
        else world.default_profile()
        if scenario.history.kind == "speed_limits"
        else None,
    )


def network_spread_requests(
    scenario: Scenario,
    routes: int,
    profile: Callable[[Scenario, Any], TabulatedProfile] | None = None,
) -> list[HistoryRequest]:
    """One request per route drawn by seeds 0 … routes − 1 on the scenario's network (its
    origin and destination let go), each predicted with that route's speed limits, or with
    `profile(scenario, world)` of the route's world when given (the network table's)."""
    _sumo_scenario(scenario)
    target = dataclasses.replace(
        scenario.world_config.target,
        origin_edge=None,
        destination_edge=None,
        via_edges=(),
        origin_lonlat=None,
        destination_lonlat=None,
    )
    free = dataclasses.replace(
        scenario,
        world_config=dataclasses.replace(scenario.world_config, target=target),
        history=scenario.history
        if profile is not None
        else dataclasses.replace(scenario.history, kind="speed_limits"),
    )
    on_route = (lambda world: profile(free, world)) if profile is not None else None
    return [history_request(free, seed=k, profile=on_route) for k in range(routes)]


def network_spread_path(network_path: pathlib.Path) -> pathlib.Path:
    """Where a network's fitted spread is kept: the user cache, by the network file's hash."""
    stem = network_path.name.split(".")[0]
    return cache_dir("spreads") / f"{stem}-{network_sha256(network_path)[:12]}.json"


def spread_for_mission(scenario: Scenario, world: Any) -> ProcessSpread:
    """σ²_proc of the calibrated model: from the profile file ([regression] spread =
    "profile", fitted on its probes) or for the network ("network": the calibration file of
    `rdv-sumo fit` (`mission.calibration`), else a spread fitted with `rdv-sumo history
    SCENARIO --network-spread`, else the registry's); none for the paper's."""
    reg = scenario.regression
    if reg.model != "calibrated":
        return ProcessSpread()
    if reg.spread == "profile":
        history, _ = _mission_history(scenario, world)
        stored = history.meta.get("spread")
        if not stored:
            raise ScenarioError(
                f"{scenario.source} [regression]: spread = 'profile', but "
                f"{history_file(scenario)} holds no fitted spread; make it again with "
                f"`rdv-sumo history {scenario.source}`"
            )
        return ProcessSpread(stored["speed_var_m2ps2"], stored["correlation_time_s"])
    path = getattr(world, "network_path", None)
    fitted = calibration_for_mission(scenario, world) if path is not None else None
    if fitted is not None:
        return fitted.spread
    if path is not None and network_spread_path(path).is_file():
        stored = json.loads(network_spread_path(path).read_text())
        return ProcessSpread(stored["speed_var_m2ps2"], stored["correlation_time_s"])
    shipped = network_spread(scenario.world_config.network) if path is not None else None
    if shipped is None:
        raise ScenarioError(
            f"{scenario.source} [regression]: model = 'calibrated' needs a calibration of "
            f"network {getattr(scenario.world_config, 'network', '?')!r} for this traffic, and "
            f"none is fitted; fit it with `{fit_command(scenario)}` (or fly the paper's "
            "model: --set regression.model=paper)"
        )
    return shipped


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
            # the file's missions predict with its own profile: the spread is cross-fitted
            dataclasses.replace(history_request(scenario), mission_profile=None),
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


def shape_for_mission(scenario: Scenario, world: Any) -> ResidualShape | None:
    """The residual shape of the calibrated model: the calibration file's
    (`mission.calibration`), else the registry's for the scenario's network; None (a
    Gaussian) for the paper's model, for `[regression] shape = "gaussian"`, for a calibration
    fitted without one and for networks without one."""
    reg = scenario.regression
    if reg.model != "calibrated" or reg.shape != "network":
        return None
    if getattr(world, "network_path", None) is None:
        return None
    fitted = calibration_for_mission(scenario, world)
    if fitted is not None:
        return fitted.shape
    return network_shape(getattr(scenario.world_config, "network", ""))
