"""The car's predicted position along its route, as the risk check and the calibration see it.

    E[θ_d(t₀+T)]   = θ₀ + μᵀψ(T)                         (paper, eq. posterior_position)
    Var[θ_d(t₀+T)] = c·ψ(T)ᵀΣψ(T) + Var θ₀ + σ²_proc(T)

with ψ(T) = Ψ(t_c + T) − Ψ(t_c) on the car's clock t_c.  The paper's model has c = 1 and no
process term; the calibrated one scales the parameter variance by the noise variance it learns
(c) and adds the spread of what the driver will still do before the rendezvous (σ²_proc,
fitted on held-out probe traces).  The planner writes the same formula in CasADi.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from rdv_sumo.core.regression import Posterior, Psi
from rdv_sumo.core.spread import ProcessSpread


@dataclass(frozen=True, eq=False)
class Prediction:
    """θ_d at horizons T (s) from now: θ₀ (m) measured at car time t_c (s), the posterior, ψ,
    Var θ₀ (m²), the factor c on the parameter variance and σ²_proc(T)."""

    theta0_m: float
    car_time_s: float
    posterior: Posterior
    psi: Psi
    theta0_var_m2: float = 0.0
    parameter_var_scale: float = 1.0
    spread: ProcessSpread = ProcessSpread()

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

    @cached_property
    def _psi_now(self) -> np.ndarray:
        """Ψ(t_c), shared by every horizon asked of this prediction."""
        return self.psi.cumulative(self.car_time_s)

    def bound_m(self, horizon_s: np.ndarray | float, z: float) -> tuple[np.ndarray, np.ndarray]:
        """θ at mean ∓ z·sd at each horizon (m): the two ends of the confidence bound."""
        mean, var = self.mean_var(horizon_s)
        sd = np.sqrt(var)
        return mean - z * sd, mean + z * sd
