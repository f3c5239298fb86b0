"""Sensor model of the car as the UAS sees it: additive Gaussian noise on θ and θ̇ (paper §III-A).

The same σ is used to draw the speed noise and, in the regression, as the assumed noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MeasurementModel:
    """Noise standard deviations: θ in m, θ̇ in m/s."""

    speed_noise_std_mps: float = 3.0
    position_noise_std_m: float = 0.0

    def __post_init__(self) -> None:
        if self.speed_noise_std_mps <= 0:
            raise ValueError("speed_noise_std_mps must be > 0")
        if self.position_noise_std_m < 0:
            raise ValueError("position_noise_std_m must be >= 0")

    def measure(
        self, theta_m: float, theta_dot_mps: float, rng: np.random.Generator
    ) -> tuple[float, float]:
        """Noisy (θ, θ̇); always draws two normals so the random stream does not depend on σ."""
        e_pos, e_speed = rng.standard_normal(2)
        return (
            theta_m + self.position_noise_std_m * e_pos,
            theta_dot_mps + self.speed_noise_std_mps * e_speed,
        )
