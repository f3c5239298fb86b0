"""Probe traces from SUMO: the scenario's traffic, run many times, with probe cars on the route.

Each run is one SUMO simulation (a SumoWorld without its target car) with its own seed: the
seed fixes the background trips, the driver population and SUMO's own randomness.  After the
warm-up, `probes_per_run` probe cars are put on the scenario's target route `probe_spacing_s`
apart, inserted as the mission's target car is (from rest, at the start of the first edge); each
probe's driver is drawn from the run's population (the scenario's vType distribution; the
target car's fixed speed factor, sigma and tau, if any, are not applied).  Each probe is
followed with libsumo getters until it arrives, is teleported, or `max_trace_s` have passed,
and its θ and θ̇ are located on the route exactly as the mission's car is (RouteTracker).

When does a run depart?  With one time-of-day bin (demand that does not vary), at the mission's
departure time `warmup_s` plus a uniform offset in [0, probe_spacing_s).  With several bins
(demand periods of different rates) the runs take the bins in turn, and run i departs uniformly
within its bin, not before min(warmup_s, end of the first bin) (the network has filled by
then; a first bin that is over by then is not sampled).  A run's probes all depart within its
bin where the bin is long enough.  Departures lie on the step grid.

Runs go to a pool of processes (one libsumo per process, "spawn" start) with a progress bar on
stderr; their results are put together in run order, so the traces do not depend on the
number of workers.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.history.fit import TRACE_COLUMNS, TimeBin
from rdv_sumo.pool import process_pool, progress_bar, usable_cpus
from rdv_sumo.worlds.base import WorldError
from rdv_sumo.worlds.sumo.config import DemandConfig, SumoWorldConfig

_PROBE_PREFIX = "rdv_probe_"
_NOISE = MeasurementModel(speed_noise_std_mps=1.0)  # a world needs one; probes are noise-free
_STREAM_DEPART, _STREAM_PROBE_DRIVERS = 11, 12


@dataclass(frozen=True)
class ProbeRun:
    """One SUMO run of the history: its index, seed, time-of-day bin and the probes' scheduled
    departures (SUMO time, s)."""

    index: int
    seed: int
    bin: int
    depart_s: tuple[float, ...]


@dataclass(frozen=True)
class ProbeSetup:
    """What every run shares: the scenario's SUMO world, the route, the step and how long a
    probe is followed (s)."""

    config: SumoWorldConfig
    route_edges: tuple[str, ...]
    time_step_s: float
    max_trace_s: float


def run_seeds(seed: int, runs: int) -> list[int]:
    """The SUMO seed of each run, derived from the base seed (independent streams)."""
    return [
        int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0] % 2**31)
        for i in range(runs)
    ]


def plan_runs(
    bins: tuple[TimeBin, ...],
    warmup_s: float,
    runs: int,
    seed: int,
    probes_per_run: int,
    probe_spacing_s: float,
    time_step_s: float,
) -> tuple[tuple[TimeBin, ...], list[ProbeRun]]:
    """The bins that are sampled and every run's seed, bin and probe departures."""
    if runs < 1 or probes_per_run < 1:
        raise ValueError("the history needs at least one run and one probe per run")
    if probe_spacing_s < 0:
        raise ValueError("probe_spacing_s must not be negative")
    tail = (probes_per_run - 1) * probe_spacing_s
    if len(bins) == 1:
        sampled = bins
        windows = [(warmup_s, warmup_s + probe_spacing_s)]
    else:
        earliest = min(warmup_s, bins[0].end_s)
        sampled = tuple(b for b in bins if b.end_s > earliest)
        windows = []
        for b in sampled:
            lo = max(b.begin_s, earliest)
            windows.append((lo, max(lo, b.end_s - tail)))
    plan = []
    for i, run_seed in enumerate(run_seeds(seed, runs)):
        b = i % len(sampled)
        lo, hi = windows[b]
        u = float(np.random.default_rng([run_seed, _STREAM_DEPART]).random())
        first = _on_grid(lo + u * (hi - lo), time_step_s)
        departs = tuple(
            _on_grid(first + k * probe_spacing_s, time_step_s) for k in range(probes_per_run)
        )
        plan.append(ProbeRun(i, run_seed, b, departs))
    return sampled, plan


def _on_grid(time_s: float, step_s: float) -> float:
    """The next SUMO step at or after `time_s` (ms precision)."""
    return round(math.ceil(time_s / step_s - 1e-9) * step_s, 3)


def _demand_until(demand: DemandConfig, end_s: float) -> DemandConfig:
    """The demand without the trips that would start after `end_s` (nothing could meet them)."""
    periods = tuple((b, min(e, end_s), r) for b, e, r in demand.periods if b < end_s)
    return dataclasses.replace(demand, periods=periods)


def run_probes(setup: ProbeSetup, run: ProbeRun) -> pd.DataFrame:
    """One SUMO run: the probes' traces (TRACE_COLUMNS), ordered by probe and time."""
    from rdv_sumo.worlds.sumo.route import RouteTracker
    from rdv_sumo.worlds.sumo.world import SumoWorld

    cfg = setup.config
    wait_s = cfg.target.max_depart_wait_s
    end_s = run.depart_s[-1] + wait_s + setup.max_trace_s
    config = dataclasses.replace(
        cfg, warmup_s=run.depart_s[0], demand=_demand_until(cfg.demand, end_s)
    )
    rows: list[tuple] = []  # TRACE_COLUMNS but the event
    events: dict[int, str] = {}  # probe → how its trace ended
    with SumoWorld(
        config, run.seed, setup.time_step_s, _NOISE, route_edges=setup.route_edges
    ) as world:
        rng = np.random.default_rng([run.seed, _STREAM_PROBE_DRIVERS])
        drivers = [
            world.drivers[int(i)] for i in rng.integers(len(world.drivers), size=len(run.depart_s))
        ]
        sim = world.start()
        ids = [f"{_PROBE_PREFIX}{k}" for k in range(len(run.depart_s))]
        for vid, driver, depart in zip(ids, drivers, run.depart_s, strict=True):
            world.add_car(vid, driver.type_id, depart=f"{depart:.3f}")
        probe_of = {vid: k for k, vid in enumerate(ids)}
        waiting = set(ids)
        active: dict[str, tuple[RouteTracker, float]] = {}
        try:
            while (waiting or active) and sim.simulation.getTime() < end_s:
                sim.simulationStep()
                now = float(sim.simulation.getTime())
                for vid in sim.simulation.getDepartedIDList():
                    if vid in waiting:
                        waiting.discard(vid)
                        active[vid] = (
                            RouteTracker(world.geometry),
                            float(sim.vehicle.getDeparture(vid)),
                        )
                ended = {vid: "arrived" for vid in sim.simulation.getArrivedIDList()}
                ended.update(
                    (vid, "teleported") for vid in sim.simulation.getStartingTeleportIDList()
                )
                for vid in list(active):
                    tracker, departed = active[vid]
                    k = probe_of[vid]
                    if vid in ended:
                        events[k] = ended[vid]
                        del active[vid]
                        continue
                    theta, scale = tracker.locate(
                        sim.vehicle.getLaneID(vid),
                        sim.vehicle.getLanePosition(vid),
                        sim.vehicle.getDistance(vid),
                    )
                    rows.append(
                        (
                            run.index,
                            k,
                            run.bin,
                            departed,
                            drivers[k].speed_factor,
                            round(now - departed, 3),
                            float(theta),
                            float(sim.vehicle.getSpeed(vid)) * scale,
                        )
                    )
                    if now - departed >= setup.max_trace_s:
                        events[k] = "timeout"
                        sim.vehicle.remove(vid)
                        del active[vid]
                for vid in sorted(waiting):  # could not enter the first edge in time
                    if now > run.depart_s[probe_of[vid]] + wait_s:
                        waiting.discard(vid)
                        sim.vehicle.remove(vid)
        except WorldError:
            raise
        except Exception as exc:  # libsumo TraCIException: SUMO itself failed
            raise WorldError(
                f"SUMO failed in history run {run.index} (seed {run.seed}): {exc}"
            ) from None
    frame = pd.DataFrame(rows, columns=[c for c in TRACE_COLUMNS if c != "event"])
    frame = frame.astype({"run": "int32", "probe": "int32", "bin": "int32"})
    # Probes still driving when the run ended have timed out too.
    frame["event"] = frame["probe"].map(events).fillna("timeout").astype(object)
    frame = frame.sort_values(["probe", "t_s"], kind="stable").reset_index(drop=True)
    return frame[list(TRACE_COLUMNS)]


def _run_probes_job(args: tuple[ProbeSetup, ProbeRun]) -> tuple[int, pd.DataFrame]:
    setup, run = args
    return run.index, run_probes(setup, run)


def default_workers(runs: int) -> int:
    """One worker per CPU this process may use, at most one per run."""
    return max(1, min(usable_cpus(), runs))


def collect_traces(
    setup: ProbeSetup, runs: list[ProbeRun], workers: int | None = None, progress: bool = True
) -> pd.DataFrame:
    """Every run's traces, in run order; `workers` processes of the shared pool (default: one
    per CPU, at most one per run; 1 runs in this process).  A progress bar goes to stderr."""
    workers = default_workers(len(runs)) if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    workers = min(workers, len(runs))
    results: dict[int, pd.DataFrame] = {}
    bar = progress_bar(len(runs), "run", progress, desc="history runs")
    try:
        if workers == 1:
            for run in runs:
                results[run.index] = run_probes(setup, run)
                bar.update(1)
        else:
            with process_pool(workers) as pool:
                futures = [pool.submit(_run_probes_job, (setup, run)) for run in runs]
                try:
                    for future in concurrent.futures.as_completed(futures):
                        index, frame = future.result()
                        results[index] = frame
                        bar.update(1)
                except concurrent.futures.BrokenExecutor as exc:
                    raise WorldError(
                        f"a history worker process died ({exc}); a script that makes a "
                        "history with several workers must start from an "
                        "`if __name__ == '__main__':` block (the workers import it), or use "
                        "workers=1"
                    ) from None
                except BaseException:
                    for f in futures:
                        f.cancel()
                    raise
    finally:
        bar.close()
    frames = [results[run.index] for run in runs]
    return pd.concat(frames, ignore_index=True)[list(TRACE_COLUMNS)]
