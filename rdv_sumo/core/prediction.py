"""The car's predicted position along its route, as the risk check and the calibration see it.

    E[θ_d(t₀+T)]   = θ₀ + μᵀψ(T)                         (paper, eq. posterior_position)
    Var[θ_d(t₀+T)] = c·ψ(T)ᵀΣψ(T) + Var θ₀ + σ²_proc(T)

with ψ(T) = Ψ(t_c + T) − Ψ(t_c) on the car's clock t_c.  The paper's model has c = 1 and no
process term; the calibrated one scales the parameter variance by the noise variance it learns
(c) and adds the spread of what the driver will still do before the rendezvous (σ²_proc,
fitted on held-out probe traces), and may carry the measured shape of its residuals
(`core.shape`: a conformal correction, so the bound need not be symmetric).  The planner writes
the same formulas in CasADi.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from rdv_sumo.core.regression import Posterior, Psi
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import ProcessSpread


@dataclass(frozen=True, eq=False)
class Prediction:
    """θ_d at horizons T (s) from now: θ₀ (m) measured at car time t_c (s), the posterior, ψ,
    Var θ₀ (m²), the factor c on the parameter variance, σ²_proc(T) and the residuals' shape
    (None: Gaussian)."""

    theta0_m: float
    car_time_s: float
    posterior: Posterior
    psi: Psi
    theta0_var_m2: float = 0.0
    parameter_var_scale: float = 1.0
    spread: ProcessSpread = ProcessSpread()
    shape: ResidualShape | None = None

    def mean_var(self, horizon_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Mean (m) and variance (m²) of θ_d(t₀ + T) for each horizon T (s)."""
        T = np.atleast_1d(np.asarray(horizon_s, dtype=float))
        psi = self.psi.cumulative(self.car_time_s + T) - self._psi_now
        mean = self.theta0_m + psi @ self.posterior.mean
        var = (
            self.parameter_var_scale * np.einsum("ij,jk,ik->i", psi, self.posterior.cov, psi)
            + self.theta0_var_m2
            + self.spread.var_m2(T)
        )
        return mean, np.maximum(var, 0.0)

    def paper_var_m2(self, horizon_s: np.ndarray | float) -> np.ndarray:
        """Variance (m²) of the same θ_d under the paper's model: ψᵀΣψ + Var θ₀ (c = 1, no
        process term), so that both models can be scored on the same forecasts."""
        paper = replace(self, parameter_var_scale=1.0, spread=ProcessSpread(), shape=None)
        return paper.mean_var(horizon_s)[1]

    @cached_property
    def _psi_now(self) -> np.ndarray:
        """Ψ(t_c), shared by every horizon asked of this prediction."""
        return self.psi.cumulative(self.car_time_s)

    def bound_m(self, horizon_s: np.ndarray | float, z: float) -> tuple[np.ndarray, np.ndarray]:
        """The two ends of the confidence bound at each horizon (m): mean ∓ z·sd, or with a
        shape the residual quantiles at Φ(∓z)."""
        mean, var = self.mean_var(horizon_s)
        return bound_from_m(mean, np.sqrt(var), z, horizon_s, self.shape)

    def end_trajectories_m(
        self, horizon_s: np.ndarray, z: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mean and the two ends of the bound as trajectories of a car (m), at horizons
        T ≥ 0 (s).  A car never reverses, so every quantile of its position is non-decreasing
        in T: where the bound's low end would recede (its sd growing faster than the mean),
        the slow car keeps the furthest point it has reached, lo*(T) = max(lo(T), lo(T') for
        T' ≤ T on a 0.5 s grid); where lo does not recede lo* = lo exactly.

        Horizons on that grid are read from it (the envelope needs the whole grid anyway, and
        the risk check's coarse times and the waiting course's all lie on it): every formula
        is elementwise, so the same numbers as computing them."""
        T = np.atleast_1d(np.asarray(horizon_s, dtype=float))
        if not T.size:
            return self._ends(T, z)
        lattice = self._lattice(float(T.max()), z)
        grid = lattice[0]
        u = T / _ENVELOPE_STEP_S
        k = np.rint(u)
        on = (k == u) & (k >= 0) & (k < grid.size)
        if on.all():
            i = k.astype(np.intp)
            return lattice[1][i], lattice[2][i], lattice[3][i]
        mean, lo, hi = np.empty(T.shape), np.empty(T.shape), np.empty(T.shape)
        i = k[on].astype(np.intp)
        mean[on], lo[on], hi[on] = lattice[1][i], lattice[2][i], lattice[3][i]
        off = ~on
        m_off, lo_off, hi[off] = self._ends(T[off], z)
        j = np.clip(np.searchsorted(grid, T[off], side="right") - 1, 0, grid.size - 1)
        mean[off], lo[off] = m_off, np.maximum(lo_off, lattice[2][j])
        return mean, lo, hi

    def _ends(self, T: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mean and the bound's two ends at horizons T (m), the low end as it is."""
        mean, var = self.mean_var(T)
        lo, hi = bound_from_m(mean, np.sqrt(var), z, T, self.shape)
        return mean, lo, hi

    def _lattice(
        self, up_to_s: float, z: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """On the 0.5 s grid from T = 0, made once per prediction for the whole horizon asked
        (a risk check asks four times, the waiting course once more): the grid (s), the mean,
        the low end's running maximum (the slow car's envelope) and the high end (m)."""
        cached = self.__dict__.get("_lattice_at")
        if cached is None or cached[0] != z or cached[1][-1] < up_to_s:
            top = max(up_to_s, _ENVELOPE_SPAN_S)
            grid = np.arange(0.0, top + _ENVELOPE_STEP_S, _ENVELOPE_STEP_S)
            mean, lo, hi = self._ends(grid, z)
            cached = (z, grid, mean, np.maximum.accumulate(lo), hi)
            self.__dict__["_lattice_at"] = cached  # a cache, not state: the dataclass stays frozen
        return cached[1], cached[2], cached[3], cached[4]


_ENVELOPE_STEP_S = 0.5  # the grid of the slow end's non-receding envelope (s)
# made this far at once (s): a mission's length, which the waiting course asks for
_ENVELOPE_SPAN_S = 600.0


def bound_from_m(
    mean_m: np.ndarray | float,
    sd_m: np.ndarray | float,
    z: float,
    horizon_s: np.ndarray | float,
    shape: ResidualShape | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The bound's ends (m) for a mean and sd (m) at horizons (s): Gaussian or shaped."""
    mean, sd = np.asarray(mean_m, dtype=float), np.asarray(sd_m, dtype=float)
    if shape is None:
        return mean - z * sd, mean + z * sd
    lo, hi = shape.factors(z, horizon_s)
    return mean + lo.reshape(np.shape(mean)) * sd, mean + hi.reshape(np.shape(mean)) * sd
