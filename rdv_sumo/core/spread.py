"""σ²_proc(T): the spread of the car's position beyond what the regression's parameters know.

The Bayesian regression's variance ψᵀΣψ shrinks like 1/N with samples, but what the driver will
still do before the rendezvous (red lights, queues, turns) does not.  Replaying the online
predictor on held-out probe traces measures that residual spread against the horizon T; it is
stored as a table of (T, σ²) and read here by linear interpolation (held flat past the last
horizon), in numpy for the risk check and in CasADi for the planner.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np


@dataclass(frozen=True, eq=False)
class ProcessSpread:
    """σ²_proc at horizons `horizon_s` (s, increasing, the first one 0) in m²; none by default."""

    horizon_s: tuple[float, ...] = (0.0,)
    var_m2_at: tuple[float, ...] = (0.0,)
    _ca: ca.Function | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        t, v = np.asarray(self.horizon_s, dtype=float), np.asarray(self.var_m2_at, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or t.size == 0:
            raise ValueError("the spread needs as many variances as horizons, at least one")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0):
            raise ValueError("spread horizons must start at 0 s and increase")
        if np.any(v < 0) or not np.all(np.isfinite(v)):
            raise ValueError("spread variances must be finite and >= 0")

    @property
    def is_zero(self) -> bool:
        return not any(self.var_m2_at)

    def var_m2(self, horizon_s: np.ndarray | float) -> np.ndarray:
        """σ²_proc(T) (m²)."""
        return np.interp(np.asarray(horizon_s, dtype=float), self.horizon_s, self.var_m2_at)

    def var_ca(self, horizon: ca.SX) -> ca.SX:
        """σ²_proc(T) in CasADi: piecewise linear, held flat past the table."""
        if self.is_zero:
            return ca.SX(0.0)
        t, v = list(self.horizon_s), list(self.var_m2_at)
        if len(t) == 1:
            return ca.SX(v[0])
        # Linear interpolation as a sum of ramps: exact at the knots, flat outside.
        out = ca.SX(v[0])
        slopes = np.diff(v) / np.diff(t)
        prev = 0.0
        for k in range(len(slopes)):
            out += (slopes[k] - prev) * ca.fmax(horizon - t[k], 0.0)
            prev = slopes[k]
        return out - prev * ca.fmax(horizon - t[-1], 0.0)
