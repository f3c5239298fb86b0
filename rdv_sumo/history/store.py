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

import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.core.regression import Posterior
from rdv_sumo.errors import UserError
from rdv_sumo.history.fit import (
    PROFILE_COLUMNS,
    TRACE_COLUMNS,
    TimeBin,
    bin_for,
    tabulated,
)
from rdv_sumo.outputs import read_parquet_with_header, write_parquet_with_header

FORMAT = "rdv_sumo.history/1"
METADATA_KEY = b"rdv_sumo.history"
_COLUMNS = (
    "kind",
    "bin",
    "run",
    "probe",
    "depart_s",
    "speed_factor",
    "event",
    "t_s",
    "theta_m",
    "theta_dot_mps",
    "mean_mps",
    "std_mps",
    "count",
)
_SCHEMA = pa.schema(
    [
        ("kind", pa.string()),
        ("bin", pa.int32()),
        ("run", pa.int32()),
        ("probe", pa.int32()),
        ("depart_s", pa.float64()),
        ("speed_factor", pa.float64()),
        ("event", pa.string()),
        ("t_s", pa.float64()),
        ("theta_m", pa.float64()),
        ("theta_dot_mps", pa.float64()),
        ("mean_mps", pa.float64()),
        ("std_mps", pa.float64()),
        ("count", pa.int32()),
    ]
)


class HistoryFileError(UserError):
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
        object.__setattr__(
            self, "bins", tuple(TimeBin.from_json(b) for b in self.meta.get("bins", []))
        )

    def bin_for(self, time_s: float) -> int:
        """The bin of a departure at SUMO time `time_s` (containing it, else the nearest)."""
        return bin_for(self.bins, time_s)

    def tabulated(self, bin_index: int) -> TabulatedProfile:
        """θ̇_h(t) of one bin, for the mission."""
        return tabulated(self.profile, bin_index)

    def prior(self, bin_index: int) -> Posterior:
        """The stored regression prior of one bin (fitted with meta["basis"])."""
        entry = self.meta["bins"][bin_index]
        return Posterior(
            np.asarray(entry["prior_mean"], dtype=float),
            np.asarray(entry["prior_cov"], dtype=float),
            0,
        )


def write_history(path: pathlib.Path, history: History) -> None:
    """The Parquet file, atomically."""
    profile = history.profile[list(PROFILE_COLUMNS)]
    traces = history.traces[list(TRACE_COLUMNS)].assign(kind="trace")
    frame = pd.concat([profile, traces], ignore_index=True).reindex(columns=list(_COLUMNS))
    write_parquet_with_header(pathlib.Path(path), frame, _SCHEMA, history.meta, METADATA_KEY)


def read_history(path: pathlib.Path) -> History:
    """A history written by write_history; HistoryFileError when it is not one."""
    path = pathlib.Path(path)
    try:
        table, meta = read_parquet_with_header(path, METADATA_KEY)
    except (OSError, pa.ArrowException) as exc:
        raise HistoryFileError(f"{path} is not a readable Parquet file: {exc}") from None
    if meta is None:
        raise HistoryFileError(
            f"{path} is not a history profile (no {METADATA_KEY.decode()} "
            "metadata); make one with `rdv-sumo history SCENARIO`"
        )
    if meta.get("format") != FORMAT:
        raise HistoryFileError(
            f"{path} has history format {meta.get('format')!r}; this "
            f"version reads {FORMAT!r} — make it again with "
            "`rdv-sumo history SCENARIO`"
        )
    frame = table.to_pandas()
    kind = frame["kind"]
    profile = frame[kind.isin(["time", "theta"])][list(PROFILE_COLUMNS)]
    profile = profile.astype({"bin": "int32", "count": "int32"}).reset_index(drop=True)
    traces = frame[kind == "trace"][list(TRACE_COLUMNS)]
    traces = traces.astype({"run": "int32", "probe": "int32", "bin": "int32"})
    return History(profile, traces.reset_index(drop=True), meta)
