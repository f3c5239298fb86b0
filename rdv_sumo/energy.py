"""The UAS energy model (paper §III-B): power = m‖v‖²/2 + α·m (W), so a segment flown at a
constant velocity v for t seconds costs E = (m‖v‖²/2 + α·m)·t (J).

Written with plain arithmetic so the same functions serve numpy values and CasADi symbols.
"""

from __future__ import annotations

from typing import Any


def power_W(speed_sq_m2ps2: Any, mass_kg: float, hover_coeff: float) -> Any:
    """Power drawn at squared speed ‖v‖² (m²/s²) with mass m (kg); α in W/kg."""
    return mass_kg * speed_sq_m2ps2 / 2.0 + hover_coeff * mass_kg


def segment_energy_J(
    speed_sq_m2ps2: Any, duration_s: Any, mass_kg: float, hover_coeff: float
) -> Any:
    """Energy of flying at constant velocity for `duration_s` (J)."""
    return power_W(speed_sq_m2ps2, mass_kg, hover_coeff) * duration_s


def straight_leg_energy_J(distance_m: Any, duration_s: Any, mass_kg: float, hover_coeff: float) -> Any:
    """Energy of covering `distance_m` in a straight line in `duration_s` at constant speed (J)."""
    return segment_energy_J((distance_m / duration_s) ** 2, duration_s, mass_kg, hover_coeff)
