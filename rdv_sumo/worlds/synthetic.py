"""The paper's world: a straight road and a driver who is a fixed factor faster than history.

θ̇_d(t) = a·θ̇_h(t), integrated with explicit Euler at the mission's T_s; the measurements carry
seeded Gaussian noise.  The car's clock starts at `start_time_s` (negative, so the warm-up
samples are taken before the mission starts at t = 0, as in the paper's code).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rdv_sumo.core.measurement import MeasurementModel
from rdv_sumo.core.path import LinePath
from rdv_sumo.core.profile import HistoricalProfile
from rdv_sumo.worlds.base import Observation, WorldError


@dataclass(frozen=True)
class SyntheticWorldConfig:
    """Road p(θ) = origin + θ·direction (m), θ ∈ [0, length]; driver factor a; clock in s.

    Attributes:
        road_origin_m: p(0), the road's start, [x, y] m.
        road_direction: The road's direction [dx, dy] per metre of θ (the paper's (1, 1)).
            Must be non-zero.
        road_length_m: θ runs over [0, road_length_m].  Must be > 0.
        driver_speed_factor: a: the car drives θ̇_d = a·θ̇_h(t), the historical profile
            scaled.  Must be > 0.
        start_time_s: When the car starts being measured; negative times are the warm-up
            before the mission starts at t = 0.
        theta_at_time_zero_m: θ, the car's position on the road, when the mission starts.
    """

    road_origin_m: tuple[float, float] = (0.0, 0.0)
    road_direction: tuple[float, float] = (1.0, 1.0)
    road_length_m: float = 1000.0
    driver_speed_factor: float = 1.1
    start_time_s: float = -30.0
    theta_at_time_zero_m: float = 0.0

    def __post_init__(self) -> None:
        if self.road_length_m <= 0:
            raise ValueError("road_length_m must be positive")
        if np.hypot(*self.road_direction) == 0:
            raise ValueError("road_direction must be non-zero")
        if self.driver_speed_factor <= 0:
            raise ValueError("driver_speed_factor must be positive")


@dataclass(frozen=True)
class SyntheticReport:
    """The paper road's entries in a mission summary."""

    world: str = "synthetic"


class SyntheticWorld:
    """Implements the `World` protocol for the paper road."""

    @classmethod
    def build(
        cls,
        config: SyntheticWorldConfig,
        *,
        seed: int,
        time_step_s: float,
        measurement: MeasurementModel,
        profile: HistoricalProfile | None,
        gui: bool = False,
    ) -> SyntheticWorld:
        """The registry's constructor (`rdv_sumo.worlds.registry`); the road has no GUI."""
        if profile is None:
            raise WorldError(
                "the synthetic road draws its car from the historical profile; "
                "give [history] kind = 'linear_decay'"
            )
        return cls(config, profile, seed, time_step_s, measurement)

    def __init__(
        self,
        config: SyntheticWorldConfig,
        profile: HistoricalProfile,
        seed: int,
        time_step_s: float,
        measurement: MeasurementModel,
    ) -> None:
        self.config = config
        self._profile = profile
        self._path = LinePath(config.road_origin_m, config.road_direction, config.road_length_m)
        self._ts = time_step_s
        self._measurement = measurement
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._t = config.start_time_s
        self._theta = 0.0

    @property
    def path(self) -> LinePath:
        return self._path

    @property
    def time_step_s(self) -> float:
        return self._ts

    def _speed(self, t: float) -> float:
        # The paper's profile turns negative after its decay time; a car stops, it does not reverse.
        return max(0.0, self.config.driver_speed_factor * float(self._profile.mean(t)))

    def reset(self) -> Observation:
        self._rng = np.random.default_rng(self._seed)
        c = self.config
        self._t = c.start_time_s
        # Start far enough back that the Euler-integrated car is at θ(0) exactly.
        n_before = int(round(-c.start_time_s / self._ts)) if c.start_time_s < 0 else 0
        back = sum(self._speed(c.start_time_s + i * self._ts) for i in range(n_before)) * self._ts
        self._theta = c.theta_at_time_zero_m - back
        return self._observe()

    def step(self) -> Observation:
        self._theta += self._speed(self._t) * self._ts
        self._t += self._ts
        return self._observe()

    def _observe(self) -> Observation:
        speed = self._speed(self._t)
        theta_m, speed_m = self._measurement.measure(self._theta, speed, self._rng)
        xy = self._path.position(self._theta)
        xy_m = self._path.position(theta_m)  # the road has no lanes: on the line, as measured
        active = self._theta <= self.config.road_length_m
        return Observation(
            self._t,
            self._t,
            self._theta,
            speed,
            theta_m,
            speed_m,
            (float(xy[0]), float(xy[1])),
            active,
            "" if active else "arrived",
            (float(xy_m[0]), float(xy_m[1])),
        )

    def default_profile(self) -> HistoricalProfile:
        return self._profile

    def render(self, uas_xy_m: tuple[float, float], waypoints_m: list[tuple[float, float]]) -> None:
        return None

    def summary(self) -> SyntheticReport:
        return SyntheticReport()

    def close(self) -> None:
        return None
