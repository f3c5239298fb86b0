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

from rdv_sumo.core.regression import Basis
from rdv_sumo.errors import UserError
from rdv_sumo.history.fit import (
    DEFAULT_MIN_FRACTION,
    DEFAULT_THETA_STEP_M,
    basis_descriptor,
    build_profile,
    fit_prior,
    time_bins,
)
from rdv_sumo.history.probes import ProbeSetup, collect_traces, plan_runs
from rdv_sumo.history.store import FORMAT, History
from rdv_sumo.worlds.sumo.config import SumoWorldConfig
from rdv_sumo.worlds.sumo.install import sumo_version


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
    return History(profile, traces, meta)
