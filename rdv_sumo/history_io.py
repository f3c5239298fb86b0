"""The history file: one Parquet table of profile rows and probe traces, with its metadata.

Rows (column `kind`):

* "time": the profile against time since departure, per time-of-day bin: t_s, mean_mps,
  std_mps (θ̇ over the probes, ddof = 1), count (probes), theta_m (their mean θ);
* "theta": the profile against θ: theta_m, mean_mps, std_mps, count, t_s (mean time to θ);
* "trace": the probes' own samples: run, probe, bin, depart_s (SUMO time), speed_factor,
  event (arrived | teleported | timeout), t_s, theta_m, theta_dot_mps.

Columns a kind does not use are null.  The schema metadata key ``rdv_sumo.history`` holds a JSON
object: format, scenario, network (as configured, file name and SHA-256 of the file), route edges
and length, runs, probes, seeds (base and per run), departures, time step, SUMO version,
time-of-day bins (begin_s, end_s or null when open, vehicles_per_hour, probes, and the
regression prior mean and covariance fitted with `basis`).  Nothing in it depends on when or
where the file was made, so the same scenario and seed give the same bytes.
"""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .history_profile import (PROFILE_COLUMNS, TRACE_COLUMNS, TimeBin, bin_for, tabulated)
from .outputs import atomic_path, write_figure
from .profile import TabulatedProfile
from .regression import Posterior

FORMAT = "rdv_sumo.history/1"
METADATA_KEY = b"rdv_sumo.history"
_COLUMNS = ("kind", "bin", "run", "probe", "depart_s", "speed_factor", "event", "t_s",
            "theta_m", "theta_dot_mps", "mean_mps", "std_mps", "count")
_SCHEMA = pa.schema([
    ("kind", pa.string()), ("bin", pa.int32()), ("run", pa.int32()), ("probe", pa.int32()),
    ("depart_s", pa.float64()), ("speed_factor", pa.float64()), ("event", pa.string()),
    ("t_s", pa.float64()), ("theta_m", pa.float64()), ("theta_dot_mps", pa.float64()),
    ("mean_mps", pa.float64()), ("std_mps", pa.float64()), ("count", pa.int32()),
])


class HistoryFileError(ValueError):
    """A file is not a history profile, or not a readable one."""


@dataclass(frozen=True, eq=False)
class History:
    """A historical profile in memory: profile rows (PROFILE_COLUMNS), the traces it was made
    from (TRACE_COLUMNS) and the metadata (see the module docstring)."""

    profile: pd.DataFrame
    traces: pd.DataFrame
    meta: dict[str, Any]
    bins: tuple[TimeBin, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "bins",
                           tuple(TimeBin.from_json(b) for b in self.meta.get("bins", [])))

    def bin_for(self, time_s: float) -> int:
        """The bin of a departure at SUMO time `time_s` (containing it, else the nearest)."""
        return bin_for(self.bins, time_s)

    def tabulated(self, bin_index: int) -> TabulatedProfile:
        """θ̇_h(t) of one bin, for the mission."""
        return tabulated(self.profile, bin_index)

    def prior(self, bin_index: int) -> Posterior:
        """The stored regression prior of one bin (fitted with meta["basis"])."""
        entry = self.meta["bins"][bin_index]
        return Posterior(np.asarray(entry["prior_mean"], dtype=float),
                         np.asarray(entry["prior_cov"], dtype=float), 0)


def write_history(path: pathlib.Path, history: History) -> None:
    """The Parquet file, atomically."""
    profile = history.profile[list(PROFILE_COLUMNS)]
    traces = history.traces[list(TRACE_COLUMNS)].assign(kind="trace")
    frame = pd.concat([profile, traces], ignore_index=True).reindex(columns=list(_COLUMNS))
    table = pa.Table.from_pandas(frame, schema=_SCHEMA, preserve_index=False)
    meta = json.dumps(history.meta, sort_keys=True, allow_nan=False)
    table = table.replace_schema_metadata({METADATA_KEY: meta.encode("utf-8")})
    with atomic_path(pathlib.Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_history(path: pathlib.Path) -> History:
    """A history written by write_history; HistoryFileError when it is not one."""
    path = pathlib.Path(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise HistoryFileError(f"{path} is not a readable Parquet file: {exc}") from None
    raw = (table.schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise HistoryFileError(f"{path} is not a history profile (no {METADATA_KEY.decode()} "
                               "metadata); make one with `rdv-sumo history SCENARIO`")
    meta = json.loads(raw)
    if meta.get("format") != FORMAT:
        raise HistoryFileError(f"{path} has history format {meta.get('format')!r}; this "
                               f"version reads {FORMAT!r} — make it again with "
                               "`rdv-sumo history SCENARIO`")
    frame = table.to_pandas()
    kind = frame["kind"]
    profile = frame[kind.isin(["time", "theta"])][list(PROFILE_COLUMNS)]
    profile = profile.astype({"bin": "int32", "count": "int32"}).reset_index(drop=True)
    traces = frame[kind == "trace"][list(TRACE_COLUMNS)]
    traces = traces.astype({"run": "int32", "probe": "int32", "bin": "int32"})
    return History(profile, traces.reset_index(drop=True), meta)


def plot_history(history: History) -> Any:
    """One column per bin: θ̇ against time since departure (top) and against θ (bottom), each
    probe's trace in grey under the mean ± one standard deviation band."""
    import matplotlib

    matplotlib.use("Agg")  # files only
    import matplotlib.pyplot as plt

    meta, bins = history.meta, history.bins
    fig, axes = plt.subplots(2, len(bins), figsize=(6.4 * len(bins), 6.4), squeeze=False)
    for b, time_bin in enumerate(bins):
        traces = history.traces[history.traces["bin"] == b]
        probes = traces.groupby(["run", "probe"], sort=True)
        alpha = min(0.5, 15.0 / max(probes.ngroups, 1))  # many traces: fainter
        for _, g in probes:
            axes[0, b].plot(g["t_s"], g["theta_dot_mps"], color="0.45", lw=0.5, alpha=alpha)
            axes[1, b].plot(g["theta_m"], g["theta_dot_mps"], color="0.45", lw=0.5, alpha=alpha)
        for row, (kind, x, label) in enumerate((("time", "t_s", "time since departure (s)"),
                                                ("theta", "theta_m", "θ along the route (m)"))):
            p = history.profile[(history.profile["kind"] == kind)
                                & (history.profile["bin"] == b)].sort_values(x)
            ax = axes[row, b]
            ax.fill_between(p[x], p["mean_mps"] - p["std_mps"], p["mean_mps"] + p["std_mps"],
                            color="tab:blue", alpha=0.3, lw=0, label="mean ± sd")
            ax.plot(p[x], p["mean_mps"], color="tab:blue", lw=1.8, label="mean θ̇_h")
            ax.set_xlabel(label)
            ax.set_ylabel("θ̇ (m/s)")
            ax.set_ylim(bottom=0.0)
        axes[0, b].set_title(f"departures {time_bin.label()}: {probes.ngroups} probes",
                             fontsize=9)
        axes[0, b].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{meta.get('scenario')}: {meta.get('network')}, route "
                 f"{meta.get('route_length_m', 0.0):.0f} m, {meta.get('runs')} runs "
                 f"(SUMO {meta.get('sumo_version')})", fontsize=10)
    fig.tight_layout()
    return fig


def write_plot(path: pathlib.Path, history: History) -> None:
    import matplotlib.pyplot as plt

    fig = plot_history(history)
    try:
        write_figure(pathlib.Path(path), fig)
    finally:
        plt.close(fig)
