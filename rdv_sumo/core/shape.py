"""The shape of the calibrated model's residuals: a conformal correction of its Gaussian.

On city traffic the error of the predicted position is not Gaussian: a car can fall far behind
its prediction (a red light, a queue) but hardly get far ahead of it (the speed limit).  The
standardised residual u = (θ − E[θ_d(T)]) / sd(T) is therefore described by its quantiles
u_ℓ(T) at levels ℓ, measured in horizon bins on missions flown with seeds of their own (split
conformal calibration; `rdv_sumo.batch.calibrate`).  The predictive CDF is F(θ) = G_T(u):

    G_T⁻¹(ℓ) = u_ℓ(T), linear in ℓ between the stored levels and in T between bin centres,
               constant beyond the first and last centre,

and the two-sided bound at z is [mean + sd·u_{Φ(−z)}(T), mean + sd·u_{Φ(z)}(T)].  Without a
shape the Gaussian ∓z·sd is kept.  The planner writes the same interpolation in CasADi.

The plan a mission decides on is not a plan like the others: the decision comes when the
rendezvous is near (t₁ ≤ ε), and on city traffic that moment is chosen by the traffic itself
(the car has just cleared a light, say).  Its residuals have a law of their own, which no
horizon bin of every plan's describes (on the grid their median is 1.4 sd above that of the
other plans at the same horizons).  A shape may therefore carry `decision`: quantiles fitted
on the plans that decided only, the law the risk check's bound at the decision is read from.
"""

from __future__ import annotations

from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import casadi as ca
import numpy as np

# The stored levels: fine in the tails (the bounds) and every 0.05 between (PIT, CRPS).
LEVELS: tuple[float, ...] = (
    0.005,
    0.01,
    0.025,
    *(round(0.05 * k, 2) for k in range(1, 20)),
    0.975,
    0.99,
    0.995,
)


@dataclass(frozen=True)
class ResidualShape:
    """Quantiles of the standardised residual: `quantiles[b][j]` at level `levels[j]` in the
    horizon bin centred at `horizon_s[b]` (s); `samples` residuals were fitted."""

    horizon_s: tuple[float, ...]
    levels: tuple[float, ...]
    quantiles: tuple[tuple[float, ...], ...]
    samples: int = 0
    decision: ResidualShape | None = None  # of the plans at the decision only (None: these)

    def __post_init__(self) -> None:
        h, lv, q = np.asarray(self.horizon_s), np.asarray(self.levels), self.quantiles
        if h.size < 1 or np.any(np.diff(h) <= 0) or np.any(h < 0):
            raise ValueError("shape horizon_s must be non-negative and increasing")
        if lv.size < 2 or np.any(np.diff(lv) <= 0) or lv[0] <= 0 or lv[-1] >= 1:
            raise ValueError("shape levels must increase inside (0, 1)")
        if len(q) != h.size or any(len(row) != lv.size for row in q):
            raise ValueError("shape quantiles must hold one row per horizon, one per level")
        if any(np.any(np.diff(np.asarray(row)) < 0) for row in q):
            raise ValueError("shape quantiles must not decrease with the level")
        if not np.all(np.isfinite(np.asarray(q, dtype=float))):
            raise ValueError("shape quantiles must be finite")
        if self.decision is not None and self.decision.decision is not None:
            raise ValueError("a decision shape has no decision shape of its own")

    @property
    def for_decision(self) -> ResidualShape:
        """The shape the bound at the decision is read from: `decision`, else this one."""
        return self.decision if self.decision is not None else self

    @classmethod
    def fit(
        cls,
        u: np.ndarray,
        horizon_s: np.ndarray,
        bins: int = 6,
        levels: tuple[float, ...] = LEVELS,
    ) -> ResidualShape:
        """Empirical quantiles of residuals `u` in `bins` horizon bins of equal count, each
        centred at its median horizon (s)."""
        u, h = np.asarray(u, dtype=float), np.asarray(horizon_s, dtype=float)
        ok = np.isfinite(u) & np.isfinite(h)
        u, h = u[ok], h[ok]
        if u.size < 20 * bins:
            raise ValueError(f"{u.size} residuals are too few for {bins} horizon bins")
        edges = np.quantile(h, np.linspace(0.0, 1.0, bins + 1))
        which = np.clip(np.searchsorted(edges, h, side="right") - 1, 0, bins - 1)
        groups: list[np.ndarray] = []  # the residuals' masks, one per bin kept
        for b in range(bins):
            sel = which == b
            if not sel.any():
                continue
            if groups and _centre(h[sel]) <= _centre(h[groups[-1]]):
                groups[-1] = groups[-1] | sel  # tied horizons (to the file's 1 ms): one bin
            else:
                groups.append(sel)
        centres = [_centre(h[g]) for g in groups]
        rows = [tuple(float(x) for x in np.quantile(u[g], levels)) for g in groups]
        return cls(tuple(centres), tuple(levels), tuple(rows), int(u.size))

    # -- numpy ------------------------------------------------------------------------------
    def _rows_at(self, horizon_s: np.ndarray) -> np.ndarray:
        """The level quantiles at each horizon, shape (n, levels)."""
        T = np.atleast_1d(np.asarray(horizon_s, dtype=float))
        q = np.asarray(self.quantiles, dtype=float)  # (bins, levels)
        return np.stack([np.interp(T, self.horizon_s, q[:, j]) for j in range(q.shape[1])], -1)

    def quantile(self, level: float, horizon_s: np.ndarray | float) -> np.ndarray:
        """u_ℓ(T) for each horizon T (s): the level first, in each bin, then the horizon
        (as `quantile_ca` writes it)."""
        # The level's quantile in each bin depends on the level alone: made once per level (a
        # cache in the instance, not state: the dataclass stays frozen).
        cache = self.__dict__.setdefault("_at_level", {})
        at_level = cache.get(level)
        if at_level is None:
            q = np.asarray(self.quantiles, dtype=float)
            at_level = np.array([np.interp(level, self.levels, q[b]) for b in range(q.shape[0])])
            cache[level] = at_level
        T = np.atleast_1d(np.asarray(horizon_s, dtype=float))
        return np.interp(T, self.horizon_s, at_level)

    def cdf(self, u: np.ndarray, horizon_s: np.ndarray) -> np.ndarray:
        """G_T(u): the PIT of standardised residuals u at horizons T (0 and 1 beyond the
        outermost stored levels)."""
        rows = self._rows_at(horizon_s)
        u = np.atleast_1d(np.asarray(u, dtype=float))
        return np.array(
            [
                np.interp(x, r, self.levels, left=0.0, right=1.0)
                if r[-1] > r[0]
                else float(x >= r[0])
                for x, r in zip(u, rows, strict=True)
            ]
        )

    def factors(self, z: float, horizon_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """The bound's ends in sds from the mean at each horizon: u_{Φ(−z)}, u_{Φ(z)}."""
        p = NormalDist().cdf(z)
        return self.quantile(1.0 - p, horizon_s), self.quantile(p, horizon_s)

    # -- CasADi -----------------------------------------------------------------------------
    def quantile_ca(self, level: float, horizon: Any) -> Any:
        """u_ℓ(T) as a CasADi expression, piecewise linear in T like `quantile`."""
        q = np.asarray(self.quantiles, dtype=float)
        ys = [float(np.interp(level, self.levels, q[b])) for b in range(q.shape[0])]
        xs = [float(x) for x in self.horizon_s]
        out = ca.SX(ys[0]) if not isinstance(horizon, ca.MX) else ca.MX(ys[0])
        for k in range(1, len(xs)):
            slope = (ys[k] - ys[k - 1]) / (xs[k] - xs[k - 1])
            out = out + slope * (ca.fmin(ca.fmax(horizon, xs[k - 1]), xs[k]) - xs[k - 1])
        return out

    def factor_ca(self, sign: float, z: float, horizon: Any) -> Any:
        """The lower (sign −1) or upper (+1) end's factor at horizon T, in CasADi."""
        p = NormalDist().cdf(z)
        return self.quantile_ca(p if sign > 0 else 1.0 - p, horizon)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "horizon_s": [round(x, 3) for x in self.horizon_s],
            "levels": list(self.levels),
            "quantiles": [[round(x, 4) for x in row] for row in self.quantiles],
            "samples": self.samples,
        }
        if self.decision is not None:
            d["decision"] = self.decision.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ResidualShape:
        return cls(
            tuple(float(x) for x in d["horizon_s"]),
            tuple(float(x) for x in d["levels"]),
            tuple(tuple(float(x) for x in row) for row in d["quantiles"]),
            int(d.get("samples", 0)),
            cls.from_dict(d["decision"]) if d.get("decision") is not None else None,
        )


def _centre(horizon_s: np.ndarray) -> float:
    """A bin's horizon: the median of its plans', to the 1 ms the file keeps."""
    return round(float(np.median(horizon_s)), 3)
