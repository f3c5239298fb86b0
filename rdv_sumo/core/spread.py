"""What the paper's variance leaves out, in closed form: the learned noise scale and the process
spread of the car's position (the calibrated predictive model, `core.prediction`).

* s², the noise scale of the conjugate Normal-inverse-gamma regression.  With the prior
  w | σ² ~ N(μ₀, σ²V₀) and σ² ~ IG(a₀, b₀), the posterior mean and V = Σ/σ₀² are exactly those
  of the fixed-σ₀ recursive regression; b grows by ½·σ₀²·e²/S per sample, e = y − φᵀμ the
  innovation and S = σ₀² + φᵀΣφ its fixed-σ₀ variance.  σ̂² = b/(a − 1) (m/s)², s² = σ̂²/σ₀²
  scales Σ.  (The exact predictive is a Student-t; after the warm-up it has > 60 degrees of
  freedom and the Gaussian quantile is kept.)
* σ²_proc(T) = 2qτ²(T/τ − 1 + e^{−T/τ}) (m², T the horizon in s): the integrated
  Ornstein-Uhlenbeck speed error of stationary variance q ((m/s)²) and correlation time τ (s),
  the part of the car's future that no past data removes (a red light, a queue).  It grows as
  q·T² for T ≪ τ and 2qτ·T for T ≫ τ; q = 0 is the paper.  Fitted on replays of the online
  predictor on held-out probe traces (`rdv_sumo.history.spread_fit`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from rdv_sumo.core.regression import Basis, Posterior


@dataclass(frozen=True)
class NoiseScale:
    """The posterior IG(a, b) of the θ̇ noise variance σ²; `assumed_var` σ₀² ((m/s)²) is the
    variance the regression's Σ is computed with."""

    assumed_var: float
    a: float
    b: float
    samples: int = 0

    @classmethod
    def prior(cls, assumed_std_mps: float, prior_samples: float = 10.0) -> NoiseScale:
        """IG prior with mean σ₀², worth `prior_samples` measurements (a₀ = n₀/2 + 1)."""
        if assumed_std_mps <= 0 or prior_samples <= 0:
            raise ValueError("assumed_std_mps and prior_samples must be positive")
        var = float(assumed_std_mps) ** 2
        a0 = 0.5 * prior_samples + 1.0
        return cls(var, a0, (a0 - 1.0) * var, 0)

    def update(self, innovation_mps: float, innovation_var: float) -> NoiseScale:
        """After one sample: its innovation e (m/s) and fixed-σ₀ variance S ((m/s)²), both
        taken before the regression learns the sample."""
        if innovation_var <= 0:
            raise ValueError("innovation_var must be positive")
        db = 0.5 * self.assumed_var * float(innovation_mps) ** 2 / float(innovation_var)
        return replace(self, a=self.a + 0.5, b=self.b + db, samples=self.samples + 1)

    @property
    def noise_var(self) -> float:
        """σ̂² = E[σ²] = b/(a − 1), (m/s)²."""
        return self.b / (self.a - 1.0)

    @property
    def scale(self) -> float:
        """s² = σ̂²/σ₀²: the factor on the fixed-σ₀ weight covariance Σ."""
        return self.noise_var / self.assumed_var


def innovation(
    basis: Basis, posterior: Posterior, assumed_var: float, h_mps: float, y_mps: float
) -> tuple[float, float]:
    """e = y − φ(h)ᵀμ (m/s) and S = σ₀² + φᵀΣφ ((m/s)²) under the posterior before y."""
    phi = basis.phi(h_mps)[0]
    return float(y_mps - phi @ posterior.mean), float(assumed_var + phi @ posterior.cov @ phi)


@dataclass(frozen=True)
class ProcessSpread:
    """σ²_proc(T) = 2qτ²(T/τ − 1 + e^{−T/τ}) (m²): q = `speed_var_m2ps2` ((m/s)²), τ =
    `correlation_time_s` (s).  The default (q = 0) adds nothing: the paper's variance."""

    speed_var_m2ps2: float = 0.0
    correlation_time_s: float = 1.0

    def __post_init__(self) -> None:
        if not (self.speed_var_m2ps2 >= 0 and np.isfinite(self.speed_var_m2ps2)):
            raise ValueError("the spread's speed variance q must be finite and >= 0")
        if not 0 < self.correlation_time_s <= 1e4:
            raise ValueError("the spread's correlation time τ must lie in (0, 1e4] s")

    @property
    def is_zero(self) -> bool:
        return self.speed_var_m2ps2 == 0.0

    def var_m2(self, horizon_s: np.ndarray | float) -> np.ndarray:
        """σ²_proc(T) (m²) for horizons T ≥ 0 (s)."""
        if self.is_zero:  # what the formula gives with q = 0, without evaluating it
            return np.zeros(np.shape(horizon_s))
        return self._formula(np.maximum(np.asarray(horizon_s, dtype=float), 0.0), np.exp)

    def var_ca(self, horizon: Any) -> Any:
        """σ²_proc(T) as a CasADi expression (smooth in T), for the planner."""
        return ca.SX(0.0) if self.is_zero else self._formula(horizon, ca.exp)

    def _formula(self, T: Any, exp: Any) -> Any:
        q, tau = self.speed_var_m2ps2, self.correlation_time_s
        return 2.0 * q * tau * tau * (T / tau - 1.0 + exp(-T / tau))
