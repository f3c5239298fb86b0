"""The UAS: a single integrator in the plane with a battery (paper §III-B)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rdv_sumo.core.energy import segment_energy_J


@dataclass(frozen=True)
class UASConfig:
    """Vehicle and battery.  Positions in network metres; energies in J; α in W/kg.

    Attributes:
        start_m: Where the UAS takes off, [x, y] m.  On a geo-referenced network
            `start_lonlat = [lon, lat]` (degrees) may be given instead.
        landing_m: S_L, where it lands after the drop, [x, y] m (or `landing_lonlat`).
        abort_m: S_A, where it flies when it aborts, [x, y] m (or `abort_lonlat`).
        max_speed_mps: v_max, the bound on the commanded speed ‖v‖.  Must be > 0.
        initial_energy_J: E_r, the battery's energy at take-off.  Must be > 0.
        reserve_energy_J: Energy never planned into: every plan, and the abort path, keep
            it.  In [0, initial_energy_J).
        hover_coeff_W_per_kg: α in the power model P = m‖v‖²/2 + α·m: what staying
            airborne costs per kg.  Must be ≥ 0.
        loaded_mass_kg: m on the legs flown with the parcel (to the PNR, to the car, the
            abort path).  Must be > 0.
        unloaded_mass_kg: m on the landing leg, after the drop.  Must be > 0.
    """

    start_m: tuple[float, float] = (500.0, 0.0)
    landing_m: tuple[float, float] = (500.0, 0.0)
    abort_m: tuple[float, float] = (500.0, 0.0)
    max_speed_mps: float = 10.0 * np.sqrt(2.0)
    initial_energy_J: float = 8000.0
    reserve_energy_J: float = 100.0
    hover_coeff_W_per_kg: float = 1.0
    loaded_mass_kg: float = 1.0
    unloaded_mass_kg: float = 0.5

    def __post_init__(self) -> None:
        if self.max_speed_mps <= 0:
            raise ValueError("max_speed_mps must be > 0")
        if self.initial_energy_J <= 0:
            raise ValueError("initial_energy_J must be > 0")
        if not 0 <= self.reserve_energy_J < self.initial_energy_J:
            raise ValueError("reserve_energy_J must lie in [0, initial_energy_J)")
        if self.hover_coeff_W_per_kg < 0:
            raise ValueError("hover_coeff_W_per_kg must be >= 0")
        for name in ("loaded_mass_kg", "unloaded_mass_kg"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0")

    @property
    def segment_masses_kg(self) -> tuple[float, float, float, float]:
        """Mass on the PNR, rendezvous, landing and abort legs: the parcel is gone on leg 3."""
        m, u = self.loaded_mass_kg, self.unloaded_mass_kg
        return (m, m, u, m)


@dataclass
class UAS:
    """Simulated state.  `energy_J` may go below zero only to record that a run failed."""

    config: UASConfig
    position_m: np.ndarray
    energy_J: float
    carrying_parcel: bool = True
    min_energy_J: float = np.inf

    @classmethod
    def at_start(cls, config: UASConfig) -> UAS:
        return cls(
            config,
            np.array(config.start_m, dtype=float),
            config.initial_energy_J,
            True,
            config.initial_energy_J,
        )

    @property
    def mass_kg(self) -> float:
        c = self.config
        return c.loaded_mass_kg if self.carrying_parcel else c.unloaded_mass_kg

    @property
    def energy_above_reserve_J(self) -> float:
        """What plans may still spend (J): the energy left less the reserve."""
        return self.energy_J - self.config.reserve_energy_J

    @property
    def depleted(self) -> bool:
        return self.min_energy_J < 0.0

    def fly(self, velocity_mps: np.ndarray, duration_s: float) -> np.ndarray:
        """Hold a velocity for `duration_s`, saturated at max speed; returns the velocity flown."""
        v = np.asarray(velocity_mps, dtype=float)
        speed = float(np.hypot(*v))
        if speed > self.config.max_speed_mps:
            v = v * (self.config.max_speed_mps / speed)
        self.position_m = self.position_m + v * duration_s
        self.energy_J -= float(
            segment_energy_J(v @ v, duration_s, self.mass_kg, self.config.hover_coeff_W_per_kg)
        )
        self.min_energy_J = min(self.min_energy_J, self.energy_J)
        return v

    def fly_towards(self, target_m: np.ndarray, speed_mps: float, duration_s: float) -> float:
        """Fly straight at `target_m` at `speed_mps`, stopping on it; returns the time used (s)."""
        delta = np.asarray(target_m, dtype=float) - self.position_m
        dist = float(np.hypot(*delta))
        speed = min(speed_mps, self.config.max_speed_mps)
        if dist < 1e-9 or speed <= 0:
            return 0.0
        arrival_s = dist / speed
        used = min(duration_s, arrival_s)
        self.fly(delta / dist * speed, used)
        if used == arrival_s:  # snap away the rounding so "arrived" is exact
            self.position_m = np.asarray(target_m, dtype=float).copy()
        return used
