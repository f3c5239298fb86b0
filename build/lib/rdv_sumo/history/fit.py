"""Historical speed profiles from probe traces: θ̇_h mean and spread, and the regression prior.

Pure numpy/pandas (no SUMO, no files), so every number here can be checked by hand.

A *trace* is one probe car's drive along the route: rows of TRACE_COLUMNS, one per SUMO step
from its departure, with t_s the time since departure (s, the mission profile's clock), θ (m)
and θ̇ (m/s).  Traces fall into *time-of-day bins*: the demand periods when their rates differ,
one bin otherwise.  From the traces of each bin:

* the profile in time (`kind` "time"): mean and standard deviation (ddof = 1) of θ̇ over the
  probes still on the route at t, kept while at least `min_fraction` of the bin's probes are
  (beyond that only the slowest drivers are left and the mean says little about a typical car);
* the profile in space (`kind` "theta"): per cell [θ, θ + step), the mean and standard
  deviation over the probes of their speed across it (step / the time taken, stops included),
  with the mean time they reach θ;
* the prior of the regression θ̇_d = wᵀφ(θ̇_h): w fitted by least squares to each probe
  (y = its θ̇, h = the bin's mean profile at its t), μ₀ = the mean of the fits, Σ_m = their
  covariance (ddof = 1) plus a tiny ridge so it can be inverted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.core.regression import Basis, Posterior

TRACE_COLUMNS = (
    "run",
    "probe",
    "bin",
    "depart_s",
    "speed_factor",
    "event",
    "t_s",
    "theta_m",
    "theta_dot_mps",
)
"""run, probe: indices; bin: time-of-day bin; depart_s: SUMO time the probe departed (s);
speed_factor: its driver's speedFactor; event: how the trace ended (arrived | teleported |
timeout); t_s: time since departure (s); theta_m: θ (m); theta_dot_mps: θ̇ (m/s)."""

PROFILE_COLUMNS = ("kind", "bin", "t_s", "theta_m", "mean_mps", "std_mps", "count")
"""kind "time": at time t_s since departure, θ̇ mean/std over `count` probes, theta_m their
mean θ; kind "theta": speed mean/std over `count` probes across the cell starting at theta_m,
t_s the mean time they reach theta_m."""

DEFAULT_MIN_FRACTION = 0.5
DEFAULT_THETA_STEP_M = 10.0
_PRIOR_RIDGE = 1e-9  # relative to the mean variance of the fits


@dataclass(frozen=True)
class TimeBin:
    """A time-of-day bin: departures in [begin_s, end_s) of simulation time (end may be inf)."""

    begin_s: float
    end_s: float
    vehicles_per_hour: float

    def contains(self, time_s: float) -> bool:
        return self.begin_s <= time_s < self.end_s

    def distance_s(self, time_s: float) -> float:
        """How far `time_s` lies outside the bin (0 inside), s."""
        return max(self.begin_s - time_s, time_s - self.end_s, 0.0)

    def label(self) -> str:
        end = "∞" if math.isinf(self.end_s) else f"{self.end_s:g} s"
        return f"[{self.begin_s:g} s, {end}) {self.vehicles_per_hour:g} veh/h"

    def to_json(self) -> dict[str, Any]:
        return {
            "begin_s": self.begin_s,
            "end_s": None if math.isinf(self.end_s) else self.end_s,
            "vehicles_per_hour": self.vehicles_per_hour,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TimeBin:
        end = data.get("end_s")
        return cls(
            float(data["begin_s"]),
            math.inf if end is None else float(end),
            float(data["vehicles_per_hour"]),
        )


def time_bins(
    periods: tuple[tuple[float, float, float], ...], scale: float = 1.0
) -> tuple[TimeBin, ...]:
    """The demand periods (begin_s, end_s, vehicles_per_hour) as bins, sorted by begin, when
    their rates differ; one bin over all of them when the demand does not vary (or is empty)."""
    if not periods:
        return (TimeBin(0.0, math.inf, 0.0),)
    rows = sorted((float(b), float(e), float(r) * scale) for b, e, r in periods)
    if len({r for _, _, r in rows}) == 1:
        return (TimeBin(rows[0][0], max(e for _, e, _ in rows), rows[0][2]),)
    return tuple(TimeBin(b, e, r) for b, e, r in rows)


def bin_for(bins: tuple[TimeBin, ...] | list[TimeBin], time_s: float) -> int:
    """Index of the bin containing `time_s`, else of the nearest one (the first on ties)."""
    for i, b in enumerate(bins):
        if b.contains(time_s):
            return i
    return int(np.argmin([b.distance_s(time_s) for b in bins]))


def probe_groups(traces: pd.DataFrame) -> list[tuple[tuple[int, int], pd.DataFrame]]:
    """The traces one probe at a time, ordered by (run, probe), each sorted by time."""
    ordered = traces.sort_values(["run", "probe", "t_s"], kind="stable")
    return [((int(r), int(p)), g) for (r, p), g in ordered.groupby(["run", "probe"], sort=True)]


def _rounded_time(t_s: pd.Series) -> np.ndarray:
    """Times on a millisecond grid (SUMO's clock), so equal steps group together."""
    return np.round(np.asarray(t_s, dtype=float) * 1000.0) / 1000.0


def profile_in_time(
    traces: pd.DataFrame, min_fraction: float = DEFAULT_MIN_FRACTION
) -> pd.DataFrame:
    """θ̇ mean/std over the probes at each time since departure, per bin (kind "time")."""
    frames = []
    for b, group in traces.groupby("bin", sort=True):
        n_probes = group.groupby(["run", "probe"]).ngroups
        needed = max(2, math.ceil(min_fraction * n_probes))
        stats = (
            group.assign(t_s=_rounded_time(group["t_s"]))
            .groupby("t_s", sort=True)
            .agg(
                mean_mps=("theta_dot_mps", "mean"),
                std_mps=("theta_dot_mps", "std"),
                count=("theta_dot_mps", "size"),
                theta_m=("theta_m", "mean"),
            )
            .reset_index()
        )
        # A probe's samples run from its first step to its end, so `count` never rises with t:
        # the rows kept are the start of the table.
        frames.append(stats[stats["count"] >= needed].assign(kind="time", bin=int(b)))
    return _profile_frame(frames)


def arrival_times(t_s: np.ndarray, theta_m: np.ndarray, grid_m: np.ndarray) -> np.ndarray:
    """When a probe first reaches each θ of `grid_m` (s), interpolated between its samples;
    NaN beyond its last θ.  Where it stood still (θ repeats) the step that leaves counts."""
    theta = np.maximum.accumulate(np.asarray(theta_m, dtype=float))
    t = np.asarray(t_s, dtype=float)
    after = np.searchsorted(theta, grid_m, side="left")  # first sample at or past θ
    before = np.clip(after - 1, 0, len(theta) - 1)  # last sample short of it
    after = np.minimum(after, len(theta) - 1)
    span = theta[after] - theta[before]
    frac = np.where(span > 0, (grid_m - theta[before]) / np.where(span > 0, span, 1.0), 0.0)
    out = t[before] + np.clip(frac, 0.0, 1.0) * (t[after] - t[before])
    return np.where((grid_m >= theta[0]) & (grid_m <= theta[-1]), out, np.nan)


def profile_in_space(
    traces: pd.DataFrame,
    theta_step_m: float = DEFAULT_THETA_STEP_M,
    min_fraction: float = DEFAULT_MIN_FRACTION,
) -> pd.DataFrame:
    """Per bin (kind "theta"), for cells [θ, θ + theta_step_m): the mean and std over probes of
    the speed across the cell (its length / the time the probe took, stops included), and the
    mean time the probes reach θ."""
    frames = []
    for b, group in traces.groupby("bin", sort=True):
        probes = probe_groups(group)
        lo = min(float(g["theta_m"].iloc[0]) for _, g in probes)
        hi = max(float(g["theta_m"].max()) for _, g in probes)
        grid = np.arange(math.ceil(lo / theta_step_m) * theta_step_m, hi + 1e-9, theta_step_m)
        arrive = np.array(
            [arrival_times(g["t_s"].to_numpy(), g["theta_m"].to_numpy(), grid) for _, g in probes]
        ).reshape(len(probes), len(grid))
        with np.errstate(invalid="ignore", divide="ignore"):
            speed = theta_step_m / np.diff(arrive, axis=1)  # NaN where a cell was not crossed
        count = np.sum(np.isfinite(speed), axis=0)
        keep = count >= max(2, math.ceil(min_fraction * len(probes)))
        with np.errstate(invalid="ignore"):
            frame = pd.DataFrame(
                {
                    "theta_m": grid[:-1][keep],
                    "mean_mps": np.nanmean(speed[:, keep], axis=0),
                    "std_mps": np.nanstd(speed[:, keep], axis=0, ddof=1),
                    "count": count[keep],
                    "t_s": np.nanmean(arrive[:, :-1][:, keep], axis=0),
                }
            )
        frames.append(frame.assign(kind="theta", bin=int(b)))
    return _profile_frame(frames)


def _profile_frame(frames: list[pd.DataFrame]) -> pd.DataFrame:
    if not frames:
        return pd.DataFrame({c: pd.Series(dtype=_PROFILE_DTYPES[c]) for c in PROFILE_COLUMNS})
    out = pd.concat(frames, ignore_index=True)[list(PROFILE_COLUMNS)]
    return out.astype(_PROFILE_DTYPES)


_PROFILE_DTYPES = {
    "kind": "object",
    "bin": "int32",
    "t_s": "float64",
    "theta_m": "float64",
    "mean_mps": "float64",
    "std_mps": "float64",
    "count": "int32",
}


def build_profile(
    traces: pd.DataFrame,
    min_fraction: float = DEFAULT_MIN_FRACTION,
    theta_step_m: float = DEFAULT_THETA_STEP_M,
) -> pd.DataFrame:
    """The profile rows of every bin, in time then in space (PROFILE_COLUMNS)."""
    if not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in (0, 1], got {min_fraction!r}")
    if theta_step_m <= 0.0:
        raise ValueError(f"theta_step_m must be positive, got {theta_step_m!r}")
    return pd.concat(
        [
            profile_in_time(traces, min_fraction),
            profile_in_space(traces, theta_step_m, min_fraction),
        ],
        ignore_index=True,
    )


def tabulated(profile: pd.DataFrame, bin_index: int) -> TabulatedProfile:
    """θ̇_h(t) of one bin as the mission uses it: mean and std against time since departure."""
    rows = profile[(profile["kind"] == "time") & (profile["bin"] == bin_index)]
    if len(rows) < 2:
        raise ValueError(
            f"bin {bin_index} has fewer than two profile samples; the history needs "
            "more probes (more runs) in that bin"
        )
    rows = rows.sort_values("t_s")
    return TabulatedProfile(
        rows["t_s"].to_numpy(), rows["mean_mps"].to_numpy(), rows["std_mps"].to_numpy()
    )


def basis_descriptor(basis: Basis) -> dict[str, Any]:
    """What identifies a basis: its class and its init fields (degree, RFF parameters)."""
    out: dict[str, Any] = {"type": type(basis).__name__}
    for f in fields(basis):  # type: ignore[arg-type]
        if f.init:
            value = getattr(basis, f.name)
            out[f.name] = value.item() if hasattr(value, "item") else value
    return out


def probe_fits(
    traces: pd.DataFrame, profiles: dict[int, TabulatedProfile], basis: Basis
) -> np.ndarray:
    """Least-squares w of each probe, y = θ̇ ≈ wᵀφ(θ̇_h(t)) with θ̇_h its bin's mean profile;
    shape (probes, dim), ordered by (run, probe).  Probes with fewer samples than basis
    functions are left out."""
    fits = []
    for _, g in probe_groups(traces):
        if len(g) < basis.dim:
            continue
        h = profiles[int(g["bin"].iloc[0])].mean(g["t_s"].to_numpy(dtype=float))
        fits.append(
            np.linalg.lstsq(basis.phi(h), g["theta_dot_mps"].to_numpy(dtype=float), rcond=None)[0]
        )
    return np.asarray(fits, dtype=float).reshape(-1, basis.dim)


def prior_from_fits(fits: np.ndarray) -> Posterior:
    """N(μ₀, Σ_m): the mean and covariance (ddof = 1) of per-probe fits, Σ_m with a ridge of
    1e-9 × its mean variance (at least 1e-12) so that it is positive definite."""
    fits = np.asarray(fits, dtype=float)
    if fits.ndim != 2 or len(fits) < 2:
        raise ValueError(f"the prior needs the fits of at least two probes, got {len(fits)}")
    cov = np.atleast_2d(np.cov(fits, rowvar=False, ddof=1))
    ridge = max(_PRIOR_RIDGE * float(np.trace(cov)) / len(cov), 1e-12)
    return Posterior(fits.mean(axis=0), cov + ridge * np.eye(len(cov)), 0)


def fit_prior(
    traces: pd.DataFrame, profile: pd.DataFrame, basis: Basis, bin_index: int
) -> Posterior:
    """The regression prior of one bin: `prior_from_fits` of its probes' `probe_fits`."""
    in_bin = traces[traces["bin"] == bin_index]
    return prior_from_fits(probe_fits(in_bin, {bin_index: tabulated(profile, bin_index)}, basis))
