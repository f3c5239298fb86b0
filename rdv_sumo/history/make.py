"""Making a historical speed profile from the map's own SUMO traffic.

The paper takes θ̇_h(t) "from traffic data"; here SUMO makes the data.  `make_history` runs the
network and demand N times (`probes`), sends probe cars along the route, builds θ̇_h mean and
spread against time since departure and against θ, per time-of-day bin, and the regression
prior fitted to the probes (`fit`).  `store` writes and reads the Parquet file.  Which route and
which file a scenario means is the mission side's business (`rdv_sumo.mission.profiles`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pandas as pd

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.core.profile import HistoricalProfile
from rdv_sumo.core.regression import Basis, Posterior, Psi, make_psi
from rdv_sumo.errors import UserError
from rdv_sumo.history.fit import (
    DEFAULT_MIN_FRACTION,
    DEFAULT_THETA_STEP_M,
    basis_descriptor,
    build_profile,
    fit_prior,
    tabulated,
    time_bins,
)
from rdv_sumo.history.probes import ProbeSetup, collect_traces, plan_runs
from rdv_sumo.history.spread_fit import Replay, SpreadFit, fit_process_spread, replay_trace
from rdv_sumo.history.store import FORMAT, History
from rdv_sumo.worlds.sumo.config import SumoWorldConfig
from rdv_sumo.worlds.sumo.install import sumo_version

_STREAM_SPREAD = 21  # the replays' measurement noise: a random stream of its own


class HistoryError(UserError):
    """A history cannot be made from this traffic; the message says what to change."""


DEFAULT_RUNS = 20
DEFAULT_PROBES_PER_RUN = 5
DEFAULT_PROBE_SPACING_S = 60.0


# ----------------------------------------------------------------------------------------------
# Making a history
# ----------------------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class HistoryRequest:
    """What a history is made for: the SUMO world, the route the missions drive, the step, how
    long a probe is followed (s) and the regression basis the prior is fitted with.  The
    caller (a scenario) picks the route; nothing here knows scenario files."""

    name: str
    sumo: SumoWorldConfig
    route_edges: tuple[str, ...]
    network_path: pathlib.Path
    route_length_m: float
    time_step_s: float
    max_trace_s: float
    basis: Basis
    # What the missions' predictor is, for fitting the process spread on replays: its prior,
    # its measurement noise, and the profile it predicts with (None: the history's own, then
    # cross-fitted on the other half of the runs).
    prior: Posterior | None = None
    measurement: MeasurementModel | None = None
    mission_profile: HistoricalProfile | None = None


def make_history(
    request: HistoryRequest,
    runs: int = DEFAULT_RUNS,
    seed: int = 0,
    workers: int | None = None,
    probes_per_run: int = DEFAULT_PROBES_PER_RUN,
    probe_spacing_s: float = DEFAULT_PROBE_SPACING_S,
    progress: bool = True,
) -> History:
    """Run SUMO `runs` times (seeded from `seed`), send probes along the route, and build the
    profile and the prior (see `rdv_sumo.history.store` for writing it)."""
    cfg, route, step = request.sumo, request.route_edges, request.time_step_s
    bins, plan = plan_runs(
        time_bins(cfg.demand.periods, cfg.demand.scale),
        cfg.warmup_s,
        runs,
        seed,
        probes_per_run,
        probe_spacing_s,
        step,
    )
    setup = ProbeSetup(cfg, route, step, request.max_trace_s)
    traces = collect_traces(setup, plan, workers=workers, progress=progress)
    if traces.empty:
        raise HistoryError(
            f"{request.name}: no probe car could enter the route's first edge "
            f"{route[0]!r} in any run; reduce [sumo.demand] or choose another "
            "origin"
        )
    profile = build_profile(traces, DEFAULT_MIN_FRACTION, DEFAULT_THETA_STEP_M)
    basis = request.basis
    bin_meta = []
    for b, time_bin in enumerate(bins):
        n_probes = traces[traces["bin"] == b].groupby(["run", "probe"]).ngroups
        try:
            prior = fit_prior(traces, profile, basis, b)
        except ValueError as err:
            raise HistoryError(
                f"{request.name}: time-of-day bin {time_bin.label()}: {err}; use more runs"
            ) from None
        bin_meta.append(
            {
                **time_bin.to_json(),
                "probes": n_probes,
                "prior_mean": prior.mean.tolist(),
                "prior_cov": prior.cov.tolist(),
            }
        )
    meta = {
        "format": FORMAT,
        "scenario": request.name,
        "network": cfg.network,
        "network_file": request.network_path.name,
        "network_sha256": network_sha256(request.network_path),
        "route_edges": list(route),
        "route_length_m": request.route_length_m,
        "runs": runs,
        "probes_per_run": probes_per_run,
        "probe_spacing_s": probe_spacing_s,
        "probes": int(traces.groupby(["run", "probe"]).ngroups),
        "seed": seed,
        "run_seeds": [r.seed for r in plan],
        "run_bins": [r.bin for r in plan],
        "run_depart_s": [list(r.depart_s) for r in plan],
        "time_step_s": step,
        "max_trace_s": request.max_trace_s,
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
    if request.prior is not None and request.measurement is not None:
        try:
            fit = fit_spread(request, [traces], [request.mission_profile], seed)
        except ValueError:  # too few probes for a spread: the file has none (the paper model)
            fit = None
        if fit is not None:
            meta["spread"] = spread_meta(fit, "route", held_out="2-fold by run")
    return History(profile, traces, meta)


def spread_meta(fit: SpreadFit, scope: str, held_out: str) -> dict:
    """The fitted spread as it is stored (profile file metadata, network spread file)."""
    return {
        "speed_var_m2ps2": fit.spread.speed_var_m2ps2,
        "correlation_time_s": fit.spread.correlation_time_s,
        "scope": scope,
        "held_out": held_out,
        "bin_horizon_s": fit.bin_horizon_s.tolist(),
        "bin_extra_var_m2": fit.bin_extra_var_m2.tolist(),
        "bin_pairs": fit.bin_count.tolist(),
    }


def fit_spread(
    request: HistoryRequest,
    trace_sets: list[pd.DataFrame],
    profiles: list[HistoricalProfile | None],
    seed: int,
) -> SpreadFit:
    """Replay the missions' predictor on every probe trace and fit σ²_proc(T) to the pooled
    residuals.  A set with a profile (speed limits: not learned from the traces) replays on
    all its traces; one without is cross-fitted: the profile of the even runs predicts the
    odd runs' traces and the other way round, so no trace is scored by its own mean."""
    assert request.prior is not None and request.measurement is not None
    rng = np.random.default_rng([seed, _STREAM_SPREAD])
    horizon = request.max_trace_s + 120.0
    replays = []
    for traces, profile in zip(trace_sets, profiles, strict=True):
        folds = (
            [(traces, traces)]
            if profile is not None
            else [(traces[traces["run"] % 2 == k], traces[traces["run"] % 2 != k]) for k in (0, 1)]
        )
        for learn, score in folds:
            if learn.empty or score.empty:
                continue
            learned = None if profile is not None else build_profile(learn)
            tables: dict[int, tuple[HistoricalProfile, Psi] | None] = {}  # per bin: profile, ψ
            for _, g in score.groupby(["run", "probe"], sort=True):
                b = int(g["bin"].iloc[0])
                if b not in tables:
                    try:
                        prof = profile if learned is None else tabulated(learned, b)
                    except ValueError:  # too few probes of this bin in the other fold
                        tables[b] = None
                        continue
                    tables[b] = (prof, make_psi(request.basis, prof, horizon, request.time_step_s))
                if tables[b] is None:
                    continue
                prof, psi = tables[b]
                replays.append(
                    replay_trace(
                        g["t_s"].to_numpy(),
                        g["theta_m"].to_numpy(),
                        g["theta_dot_mps"].to_numpy(),
                        request.basis,
                        request.prior,
                        request.measurement.speed_noise_std_mps,
                        request.measurement.position_noise_std_m,
                        prof.mean,
                        psi.cumulative,
                        rng,
                    )
                )
    return fit_process_spread(Replay.concat(replays))


def _route_seed(seed: int, route: int) -> int:
    """The probe runs' base seed for one route of a network spread (a stream of its own)."""
    return int(
        np.random.SeedSequence([int(seed), _STREAM_SPREAD, route]).generate_state(1)[0] % 2**31
    )


def make_network_spread(
    requests: list[HistoryRequest],
    runs_per_route: int = 2,
    seed: int = 0,
    workers: int | None = None,
    probes_per_run: int = DEFAULT_PROBES_PER_RUN,
    probe_spacing_s: float = DEFAULT_PROBE_SPACING_S,
    progress: bool = True,
) -> tuple[SpreadFit, int]:
    """σ²_proc(T) of a whole network: probes on every route of `requests` (routes drawn by
    seed), each replayed with the profile its missions predict with.  Returns the fit and the
    number of probe traces."""
    trace_sets, profiles = [], []
    for k, req in enumerate(requests):
        cfg = req.sumo
        _, plan = plan_runs(
            time_bins(cfg.demand.periods, cfg.demand.scale),
            cfg.warmup_s,
            runs_per_route,
            seed + 1000 * k,
            probes_per_run,
            probe_spacing_s,
            req.time_step_s,
        )
        setup = ProbeSetup(cfg, req.route_edges, req.time_step_s, req.max_trace_s)
        traces = collect_traces(setup, plan, workers=workers, progress=progress)
        if not traces.empty:
            trace_sets.append(traces)
            profiles.append(req.mission_profile)
    if not trace_sets:
        raise HistoryError("no probe car entered any of the routes; reduce the demand")
    n = sum(int(t.groupby(["run", "probe"]).ngroups) for t in trace_sets)
    return fit_spread(requests[0], trace_sets, profiles, seed), n
