"""Sensor model of the car as the UAS sees it: additive Gaussian noise on θ and θ̇ (paper §III-A).

The same σ is used to draw the speed noise and, in the regression, as the assumed noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Normals(Protocol):
    """A stream of standard normals (numpy's Generator is one)."""

    def standard_normal(self, size: int) -> np.ndarray: ...


class BufferedNormals:
    """The standard normals of `rng`, drawn `block` at a time: the same sequence as drawing
    them a few per call (numpy's Generator fills an array one draw after the other), for one
    call per block instead of one per observation (a fleet observes hundreds of cars a step).
    The block is kept as Python floats (the same numbers): a car's two draws a step are read
    without making arrays (`two`)."""

    def __init__(self, rng: np.random.Generator, block: int = 256) -> None:
        self._rng, self._block = rng, block
        self._buf: list[float] = []
        self._i = 0

    def _ensure(self, size: int) -> None:
        if self._i + size > len(self._buf):
            fresh = self._rng.standard_normal(max(self._block, size)).tolist()
            self._buf = self._buf[self._i :] + fresh
            self._i = 0

    def standard_normal(self, size: int) -> np.ndarray:
        """The next `size` normals."""
        self._ensure(size)
        out = np.array(self._buf[self._i : self._i + size])
        self._i += size
        return out

    def two(self) -> tuple[float, float]:
        """The next two normals, as floats."""
        self._ensure(2)
        i = self._i
        self._i = i + 2
        return self._buf[i], self._buf[i + 1]


@dataclass(frozen=True)
class MeasurementModel:
    """Noise standard deviations: θ in m, θ̇ in m/s.

    Attributes:
        speed_noise_std_mps: σ, the noise on each measured speed θ̇; the regression assumes
            the same σ.  Must be > 0.
        position_noise_std_m: The noise on each measured position θ along the route (0:
            exact).  Must be ≥ 0.
    """

    speed_noise_std_mps: float = 3.0
    position_noise_std_m: float = 0.0

    def __post_init__(self) -> None:
        if self.speed_noise_std_mps <= 0:
            raise ValueError("speed_noise_std_mps must be > 0")
        if self.position_noise_std_m < 0:
            raise ValueError("position_noise_std_m must be >= 0")

    def measure(self, theta_m: float, theta_dot_mps: float, rng: Normals) -> tuple[float, float]:
        """Noisy (θ, θ̇); always draws two normals so the random stream does not depend on σ."""
        e_pos, e_speed = rng.standard_normal(2)
        return self.measured(theta_m, theta_dot_mps, float(e_pos), float(e_speed))

    def measured(
        self, theta_m: float, theta_dot_mps: float, e_pos: float, e_speed: float
    ) -> tuple[float, float]:
        """(θ, θ̇) with the standard normals `e_pos`, `e_speed` drawn for them (m, m/s)."""
        return (
            theta_m + self.position_noise_std_m * e_pos,
            theta_dot_mps + self.speed_noise_std_mps * e_speed,
        )
