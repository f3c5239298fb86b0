"""The pursuit baseline: constant-bearing interception, no prediction of the car.

Each step the UAS flies at full speed on the collision course against the car's current
velocity (the course that keeps the line-of-sight bearing constant), and turns home as soon as
one more step would leave too little energy to get back (`energy.least_leg_energy_J`).
"""

from __future__ import annotations

import math

import numpy as np


def intercept_velocity(
    uas_xy_m: np.ndarray, car_xy_m: np.ndarray, car_velocity_mps: np.ndarray, max_speed_mps: float
) -> tuple[np.ndarray, float | None]:
    """Velocity (m/s) at max speed towards the collision point, and the time to it (s).

    Solves ‖d + v_c·T‖ = v_max·T for the earliest T > 0 with d = car − UAS.  When the car
    cannot be caught on a straight course (it is faster and moving away), fly straight at it
    (pure pursuit) and return None for the time.
    """
    d = np.asarray(car_xy_m, dtype=float) - np.asarray(uas_xy_m, dtype=float)
    vc = np.asarray(car_velocity_mps, dtype=float)
    dist = float(np.hypot(*d))
    if dist < 1e-9:
        return vc.copy() if np.hypot(*vc) <= max_speed_mps else vc * (
            max_speed_mps / np.hypot(*vc)
        ), 0.0
    a = float(vc @ vc) - max_speed_mps**2
    b = 2.0 * float(d @ vc)
    c = dist**2
    roots: list[float] = []
    if abs(a) < 1e-12:
        if b < 0:
            roots = [-c / b]
    else:
        disc = b * b - 4.0 * a * c
        if disc >= 0:
            sq = math.sqrt(disc)
            roots = [r for r in ((-b - sq) / (2 * a), (-b + sq) / (2 * a)) if r > 0]
    if not roots:
        return d / dist * max_speed_mps, None
    t = min(roots)
    aim = d + vc * t
    return aim / float(np.hypot(*aim)) * max_speed_mps, t
