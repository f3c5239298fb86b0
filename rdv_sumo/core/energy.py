"""The UAS energy model (paper §III-B), its one home: power = m‖v‖²/2 + α·m (W), so a segment
flown at a constant velocity v for t seconds costs E = (m‖v‖²/2 + α·m)·t (J).

Everything that needs energy (the planner's rows, written symbolically; the risk measure; the
UAS's own battery; the flight home; the pursuit baseline) calls these functions.  They are
written with plain arithmetic so the same functions serve numpy values and CasADi symbols.
"""

from __future__ import annotations

import math
from typing import Any


def power_W(speed_sq_m2ps2: Any, mass_kg: float, hover_coeff: float) -> Any:
    """Power drawn at squared speed ‖v‖² (m²/s²) with mass m (kg); α in W/kg."""
    return mass_kg * speed_sq_m2ps2 / 2.0 + hover_coeff * mass_kg


def segment_energy_J(
    speed_sq_m2ps2: Any, duration_s: Any, mass_kg: float, hover_coeff: float
) -> Any:
    """Energy of flying at constant velocity for `duration_s` (J)."""
    return power_W(speed_sq_m2ps2, mass_kg, hover_coeff) * duration_s


def straight_leg_energy_J(
    distance_m: Any, duration_s: Any, mass_kg: float, hover_coeff: float
) -> Any:
    """Energy of covering `distance_m` in a straight line in `duration_s` at constant speed (J)."""
    return segment_energy_J((distance_m / duration_s) ** 2, duration_s, mass_kg, hover_coeff)


def straight_leg_energy_from_sq_J(
    distance_sq_m2: Any, duration_s: Any, mass_kg: float, hover_coeff: float
) -> Any:
    """The same energy from the squared distance d² (m²): m·d²/(2t) + α·m·t (J).  No square
    root, so a CasADi row stays smooth where the leg has zero length."""
    return mass_kg * distance_sq_m2 / (2.0 * duration_s) + hover_coeff * mass_kg * duration_s


def economical_speed_mps(hover_coeff: float, max_speed_mps: float) -> float:
    """The speed that covers a distance with the least energy, √(2α) (m/s): E/d = m(v/2 + α/v)
    is least there.  Capped at v_max; v_max itself when there is no hover cost."""
    return min(math.sqrt(2.0 * hover_coeff), max_speed_mps) if hover_coeff > 0 else max_speed_mps


def economical_leg_energy_J(
    distance_m: Any, mass_kg: float, hover_coeff: float, max_speed_mps: float
) -> Any:
    """Energy of covering `distance_m` at the economical speed v = `economical_speed_mps`:
    m·d·(v/2 + α/v) (J); arrays welcome (no time limit: see `least_leg_energy_J`)."""
    v = economical_speed_mps(hover_coeff, max_speed_mps)
    return mass_kg * distance_m * (v / 2.0 + hover_coeff / v)


def fastest_speed_within_mps(
    distance_m: float, energy_J: float, mass_kg: float, hover_coeff: float, max_speed_mps: float
) -> float:
    """The fastest speed ≤ v_max at which `distance_m` fits in `energy_J` (m/s).

    E(v) = m·d·(v/2 + α/v) is convex in v; its larger root with E is the answer.  When no
    speed fits, the most economical one, and the battery decides.
    """
    econ = economical_speed_mps(hover_coeff, max_speed_mps)
    md = mass_kg * max(distance_m, 1e-9)
    disc = energy_J**2 - 2.0 * md**2 * hover_coeff
    if energy_J <= 0 or disc < 0:
        return econ
    return float(min(max_speed_mps, (energy_J + math.sqrt(disc)) / md))


def least_leg_energy_J(
    distance_m: float, mass_kg: float, hover_coeff: float, max_speed_mps: float, within_s: float
) -> float:
    """Least energy to fly `distance_m` within `within_s` (J): at the economical speed unless
    that is too slow for the time allowed."""
    if distance_m <= 0:
        return 0.0
    speed = min(
        max(economical_speed_mps(hover_coeff, max_speed_mps), distance_m / within_s), max_speed_mps
    )
    return float(straight_leg_energy_J(distance_m, distance_m / speed, mass_kg, hover_coeff))
