"""Historical speed profiles learned from each map's own SUMO traffic: `rdv-sumo history`.

The paper takes θ̇_h(t) "from traffic data"; here SUMO makes the data.  `make_history` runs the
scenario's network and demand N times (history_sumo), sends probe cars along the scenario's
target route, builds θ̇_h mean and spread against time since departure and against θ, per
time-of-day bin, and the regression prior fitted to the probes (history_profile), and writes one
Parquet file with its metadata and a plot (history_io).

A mission whose scenario says `[history] kind = "file"` loads the profile of the bin its car
departs in (the bin containing `sumo.warmup_s`, else the nearest one); with
`[regression] prior_source = "history"` its prior is that bin's (μ₀, Σ_m).  A missing file is an
error that says how to make it (or it is made, with `make_if_missing = true`); a file made for
another network or route is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import pathlib
import sys
import time
from functools import lru_cache
from typing import Any

import numpy as np

from .history_io import (FORMAT, History, HistoryFileError, plot_history, read_history,
                         write_history, write_plot)
from .history_profile import (DEFAULT_MIN_FRACTION, DEFAULT_THETA_STEP_M, basis_descriptor,
                              build_profile, fit_prior, prior_from_fits, probe_fits, time_bins)
from .history_sumo import (ProbeRun, ProbeSetup, collect_traces, default_workers, plan_runs,
                           run_probes)
from .profile import TabulatedProfile
from .regression import Basis, Posterior
from .scenario import Scenario, ScenarioError

__all__ = ["DEFAULT_PROBES_PER_RUN", "DEFAULT_PROBE_SPACING_S", "DEFAULT_RUNS", "History",
           "HistoryFileError", "ProbeRun", "ProbeSetup", "add_cli", "build_profile",
           "collect_traces", "default_output_path", "fit_prior", "make_history", "plan_runs",
           "plot_history", "prior_for_mission", "prior_from_fits", "probe_fits",
           "profile_for_mission", "read_history", "run_probes", "write_history"]

DEFAULT_RUNS = 20
DEFAULT_PROBES_PER_RUN = 5
DEFAULT_PROBE_SPACING_S = 60.0


# ----------------------------------------------------------------------------------------------
# Making a history
# ----------------------------------------------------------------------------------------------


def _sumo_scenario(scenario: Scenario) -> None:
    if scenario.world != "sumo" or scenario.sumo is None:
        raise ScenarioError(f"{scenario.source}: a history profile (`rdv-sumo history`, "
                            "[history] kind = 'file') is learned from SUMO traffic on the "
                            f"scenario's route; it needs world = 'sumo', not {scenario.world!r}")


def default_output_path(scenario: Scenario) -> pathlib.Path:
    """Where `rdv-sumo history` writes without --out: the scenario's own `[history] file` when
    it names one, else profiles/<name>.parquet beside the scenarios/ directory the scenario is
    in (in the scenario's directory when that is not called scenarios)."""
    if scenario.history.kind == "file":
        return history_file(scenario)
    folder = pathlib.Path(scenario.source).resolve().parent
    if folder.name == "scenarios":
        folder = folder.parent
    return folder / "profiles" / f"{scenario.name}.parquet"


def history_file(scenario: Scenario) -> pathlib.Path:
    """`[history] file`, relative paths taken from the scenario file's directory."""
    path = pathlib.Path(scenario.history.file).expanduser()
    if not path.is_absolute():
        path = pathlib.Path(scenario.source).resolve().parent / path
    return path.resolve()


@lru_cache(maxsize=8)
def _sha256(path: pathlib.Path, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def network_sha256(path: pathlib.Path) -> str:
    """SHA-256 of a network file (cached per file version)."""
    st = pathlib.Path(path).stat()
    return _sha256(pathlib.Path(path), st.st_size, st.st_mtime_ns)


def make_history(scenario: Scenario, runs: int = DEFAULT_RUNS, seed: int | None = None,
                 out: pathlib.Path | None = None, workers: int | None = None,
                 probes_per_run: int = DEFAULT_PROBES_PER_RUN,
                 probe_spacing_s: float = DEFAULT_PROBE_SPACING_S, progress: bool = True,
                 plot: bool = True) -> History:
    """Run SUMO `runs` times, build the profile and the prior, and (with `out`) write the
    Parquet file and, with `plot`, its figure beside it (same name, .png).

    The route is the one the scenario's own seed gives; `seed` (default: the scenario's seed)
    seeds the runs.  The prior is fitted with the scenario's regression basis.
    """
    from .networks import sumo_version
    from .worlds.sumo import SumoWorld

    _sumo_scenario(scenario)
    seed = scenario.seed if seed is None else int(seed)
    cfg = scenario.sumo
    step = scenario.mission.time_step_s
    # The route and the network as the mission will see them (no SUMO is started here).
    world = SumoWorld(cfg, scenario.seed, step, scenario.measurement)
    route, network_path = world.route_edges, world.network_path
    max_trace_s = scenario.mission.max_duration_s + scenario.mission.warmup_steps * step
    bins, plan = plan_runs(time_bins(cfg.demand.periods, cfg.demand.scale), cfg.warmup_s, runs,
                           seed, probes_per_run, probe_spacing_s, step)
    setup = ProbeSetup(cfg, route, step, max_trace_s)
    traces = collect_traces(setup, plan, workers=workers, progress=progress)
    if traces.empty:
        raise ScenarioError(f"{scenario.source}: no probe car could enter the route's first edge "
                            f"{route[0]!r} in any run; reduce [sumo.demand] or choose another "
                            "origin")
    profile = build_profile(traces, DEFAULT_MIN_FRACTION, DEFAULT_THETA_STEP_M)
    basis = scenario.regression.make_basis()
    bin_meta = []
    for b, time_bin in enumerate(bins):
        n_probes = traces[traces["bin"] == b].groupby(["run", "probe"]).ngroups
        try:
            prior = fit_prior(traces, profile, basis, b)
        except ValueError as err:
            raise ScenarioError(f"{scenario.source}: time-of-day bin {time_bin.label()}: {err}; "
                                "use more runs") from None
        bin_meta.append({**time_bin.to_json(), "probes": n_probes,
                         "prior_mean": prior.mean.tolist(), "prior_cov": prior.cov.tolist()})
    meta = {
        "format": FORMAT,
        "scenario": scenario.name,
        "network": cfg.network,
        "network_file": network_path.name,
        "network_sha256": network_sha256(network_path),
        "route_edges": list(route),
        "route_length_m": world.geometry.length_m,
        "runs": runs,
        "probes_per_run": probes_per_run,
        "probe_spacing_s": probe_spacing_s,
        "probes": int(traces.groupby(["run", "probe"]).ngroups),
        "seed": seed,
        "run_seeds": [r.seed for r in plan],
        "run_bins": [r.bin for r in plan],
        "run_depart_s": [list(r.depart_s) for r in plan],
        "time_step_s": step,
        "max_trace_s": max_trace_s,
        "sumo_version": sumo_version(),
        "bins": bin_meta,
        "basis": basis_descriptor(basis),
        "min_fraction": DEFAULT_MIN_FRACTION,
        "theta_step_m": DEFAULT_THETA_STEP_M,
        "demand": dataclasses.asdict(cfg.demand),
        "drivers": dataclasses.asdict(cfg.drivers),
        "warmup_s": cfg.warmup_s,
        "time_to_teleport_s": cfg.time_to_teleport_s,
    }
    history = History(profile, traces, meta)
    if out is not None:
        write_history(out, history)
        if plot:
            write_plot(pathlib.Path(out).with_suffix(".png"), history)
    return history


# ----------------------------------------------------------------------------------------------
# The mission's side
# ----------------------------------------------------------------------------------------------


def _how_to_make(scenario: Scenario, path: pathlib.Path) -> str:
    out = "" if path == default_output_path(scenario) else f" --out {path}"
    return f"rdv-sumo history {scenario.source}{out}"


def _mission_history(scenario: Scenario, world: Any) -> tuple[History, int]:
    """The scenario's history file, checked against the world, and the bin of its departure."""
    if scenario.history.kind != "file":
        raise ScenarioError(f"{scenario.source}: [regression] prior_source = 'history' needs "
                            "[history] kind = 'file' (the profile the prior comes from)")
    _sumo_scenario(scenario)
    path = history_file(scenario)
    if not path.is_file():
        if not scenario.history.make_if_missing:
            raise ScenarioError(
                f"{scenario.source} [history]: the profile {path} does not exist; make it with "
                f"`{_how_to_make(scenario, path)}` (or set make_if_missing = true to have "
                "`rdv-sumo run` make it)")
        print(f"rdv-sumo: the history profile {path} is missing; making it from "
              f"{DEFAULT_RUNS} SUMO runs", file=sys.stderr)
        make_history(scenario, runs=DEFAULT_RUNS, out=path)
    try:
        history = read_history(path)
    except HistoryFileError as err:
        raise ScenarioError(f"{scenario.source} [history]: {err}") from None
    _check_matches(scenario, world, history, path)
    return history, history.bin_for(float(scenario.sumo.warmup_s))


def _check_matches(scenario: Scenario, world: Any, history: History, path: pathlib.Path) -> None:
    """Refuse a profile made on another network or for another route."""
    meta = history.meta
    again = f"make one for this scenario with `{_how_to_make(scenario, path)}`"
    if meta["network_sha256"] != network_sha256(world.network_path):
        same_name = meta["network"] == scenario.sumo.network
        changed = ", whose file has changed since" if same_name else ""
        raise ScenarioError(
            f"{scenario.source} [history]: {path} was made on network {meta['network']!r} "
            f"({meta['network_file']}), but this scenario drives on {scenario.sumo.network!r} "
            f"({world.network_path.name}){changed}; {again}")
    route = tuple(world.route_edges)
    theirs = tuple(meta["route_edges"])
    if theirs != route:
        raise ScenarioError(
            f"{scenario.source} [history]: {path} was made for another route ({len(theirs)} "
            f"edges, {theirs[0]} → {theirs[-1]}) than this scenario's ({len(route)} edges, "
            f"{route[0]} → {route[-1]}); {again}")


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


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------


def _summary_lines(history: History, out: pathlib.Path | None, plot: bool, seconds: float,
                   workers: int) -> list[str]:
    meta = history.meta
    lines = [f"history    {meta['scenario']}: {meta['runs']} runs × {meta['probes_per_run']} "
             f"probes on {meta['network']} (route {meta['route_length_m']:.0f} m, "
             f"{len(meta['route_edges'])} edges), SUMO {meta['sumo_version']}, seed "
             f"{meta['seed']}"]
    for b, time_bin in enumerate(history.bins):
        traces = history.traces[history.traces["bin"] == b]
        ends = traces.groupby(["run", "probe"]).agg(t=("t_s", "last"), event=("event", "first"))
        arrived = ends[ends["event"] == "arrived"]["t"]
        travel = (f"travel time {arrived.mean():.0f} ± {arrived.std():.0f} s"
                  if len(arrived) > 1 else "too few arrivals for a travel time")
        prof = history.tabulated(b)
        prior = history.prior(b)
        lines.append(f"bin {b}      departures {time_bin.label()}: {len(ends)} probes, "
                     f"{len(arrived)} arrived, {travel}, mean θ̇_h {prof.mean_mps.mean():.1f} m/s")
        lines.append(f"prior {b}    μ₀ = {np.array2string(prior.mean, precision=3)}, "
                     f"sd = {np.array2string(np.sqrt(np.diag(prior.cov)), precision=3)}")
    if out is not None:
        files = f"{out}" + (f", {out.with_suffix('.png')}" if plot else "")
        lines.append(f"files      {files}")
    lines.append(f"time       {seconds:.1f} s ({workers} worker{'s' if workers > 1 else ''})")
    return lines


def cmd_history(args: argparse.Namespace) -> int:
    from .scenario import load_scenario

    scenario = load_scenario(pathlib.Path(args.scenario))
    out = pathlib.Path(args.out) if args.out else default_output_path(scenario)
    workers = default_workers(args.runs) if args.workers is None else args.workers
    for name, value, low in (("--runs", args.runs, 1), ("--workers", workers, 1),
                             ("--probes", args.probes, 1)):
        if value < low:
            raise ScenarioError(f"{name} must be at least {low}, got {value}")
    if not (args.probe_spacing >= 0 and math.isfinite(args.probe_spacing)):
        raise ScenarioError(f"--probe-spacing must be a non-negative number of seconds, got "
                            f"{args.probe_spacing}")
    start = time.perf_counter()
    history = make_history(scenario, runs=args.runs, seed=args.seed, out=out, workers=workers,
                           probes_per_run=args.probes, probe_spacing_s=args.probe_spacing,
                           progress=not args.no_progress, plot=not args.no_plot)
    seconds = time.perf_counter() - start
    print("\n".join(_summary_lines(history, out, not args.no_plot, seconds, workers)))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register the `history` subcommand."""
    p = sub.add_parser(
        "history", help="learn the historical speed profile of a scenario's route from SUMO",
        description="Run the scenario's SUMO network and demand N times with probe cars on its "
                    "target route, and write the historical speed profile θ̇_h (mean and "
                    "standard deviation against time since departure and against θ, per "
                    "time-of-day bin), the regression prior fitted to the probes, and the probe "
                    "traces, as one Parquet file with a plot beside it (same name, .png).  Use "
                    "it in a scenario with [history] kind = \"file\", file = \"PATH\".")
    p.add_argument("scenario", help="scenario TOML (world = 'sumo')")
    p.add_argument("--runs", type=int, default=DEFAULT_RUNS,
                   help=f"SUMO runs, each with its own seed and departure time "
                        f"(default {DEFAULT_RUNS})")
    p.add_argument("--seed", type=int, default=None,
                   help="base seed of the runs (default: the scenario's seed)")
    p.add_argument("--out", default=None,
                   help="output Parquet file (default: the scenario's [history] file when it "
                        "has kind = 'file', else profiles/NAME.parquet beside the scenarios/ "
                        "directory holding the scenario, or in the scenario's directory)")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel SUMO processes (default: one per CPU, at most one per run)")
    p.add_argument("--probes", type=int, default=DEFAULT_PROBES_PER_RUN,
                   help=f"probe cars per run (default {DEFAULT_PROBES_PER_RUN})")
    p.add_argument("--probe-spacing", type=float, default=DEFAULT_PROBE_SPACING_S,
                   help=f"seconds between the probes' departures in a run "
                        f"(default {DEFAULT_PROBE_SPACING_S:g})")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG figure")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_history)
