"""Historical speed profile θ̇_h(t): the prior on how fast a car moves along the route.

t is the time since the car started along the route (s); speeds are in θ-units per second
(m/s when θ is arc length).  Two forms: the paper's analytic linear decay, which admits
closed-form integrals of the regression bases, and a table (what SUMO traffic produces),
which is integrated by quadrature once, before the mission.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class HistoricalProfile(Protocol):
    def mean(self, t_s: np.ndarray | float) -> np.ndarray:
        """θ̇_h(t), the historical mean speed (m/s)."""

    def std(self, t_s: np.ndarray | float) -> np.ndarray:
        """Standard deviation of historical speeds at t (m/s)."""


@dataclass(frozen=True)
class LinearDecayProfile:
    """θ̇_h(t) = initial_speed · (1 − t / decay_time) (m/s); the paper uses 10 (1 − t/200)."""

    initial_speed_mps: float = 10.0
    decay_time_s: float = 200.0
    std_mps: float = 0.0

    @property
    def slope(self) -> float:
        """dθ̇_h/dt (m/s²)."""
        return -self.initial_speed_mps / self.decay_time_s

    def mean(self, t_s: np.ndarray | float) -> np.ndarray:
        return self.initial_speed_mps + self.slope * np.asarray(t_s, dtype=float)

    def std(self, t_s: np.ndarray | float) -> np.ndarray:
        return np.full(np.shape(t_s), self.std_mps)


@dataclass(frozen=True, eq=False)
class TabulatedProfile:
    """θ̇_h(t) linearly interpolated between samples; held constant outside the table."""

    t_s: np.ndarray
    mean_mps: np.ndarray
    std_mps: np.ndarray | None = None
    _std: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=float)
        v = np.asarray(self.mean_mps, dtype=float)
        s = np.zeros_like(v) if self.std_mps is None else np.asarray(self.std_mps, dtype=float)
        if t.ndim != 1 or len(t) < 2 or v.shape != t.shape or s.shape != t.shape:
            raise ValueError("a tabulated profile needs matching 1-D arrays of at least 2 samples")
        if np.any(np.diff(t) <= 0):
            raise ValueError("profile times must be strictly increasing")
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(s))):
            raise ValueError("profile speeds must be finite")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "mean_mps", v)
        object.__setattr__(self, "_std", s)

    def mean(self, t_s: np.ndarray | float) -> np.ndarray:
        return np.interp(t_s, self.t_s, self.mean_mps)

    def std(self, t_s: np.ndarray | float) -> np.ndarray:
        return np.interp(t_s, self.t_s, self._std)


def splice_profiles(
    before: TabulatedProfile, after: TabulatedProfile, at_s: float
) -> TabulatedProfile:
    """`before` until `at_s` (s), `after` from then on: the history of a car whose route
    changed at `at_s`, so that what was learned before keeps the speeds it was learned with."""
    keep = before.t_s < at_s
    then = after.t_s >= at_s
    t = np.concatenate([before.t_s[keep], [at_s], after.t_s[then]])
    mean = np.concatenate([before.mean_mps[keep], after.mean([at_s]), after.mean_mps[then]])
    std = np.concatenate(
        [before.std(before.t_s[keep]), after.std([at_s]), after.std(after.t_s[then])]
    )
    t, first = np.unique(t, return_index=True)  # `at_s` may be a sample of `after` already
    return TabulatedProfile(t, mean[first], std[first])
