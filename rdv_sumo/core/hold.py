"""The committed UAS's course when it waits for the car: get ahead of the bound, then hover.

After proceeding, the paper re-solves its OCP with t₁ = 0 and flies to where the *mean*
prediction puts the car at the planned rendezvous time.  On city traffic that mean lags a car
that does not stop at the next light, and a car faster than the UAS cannot be caught from
behind: the UAS arrives after the car has gone (a committed miss).  Hovering costs α·m (W),
little against flying, so a UAS that is at the meeting point before the fast end of the bound
arrives meets every car inside the bound: the fast car when it gets there, the slow car later.

The course meets the bound's fast end θ_hi(T) at the point p(θ_hi(T)) + offset at time T, for
the T whose total is cheapest:

    E(T) = m·d(T)²/(2T)              flying there in T (the kinetic part, J)
         + α·m·τ_lo(T)               airborne until the slow end reaches the point (s → J)
         + E_land(p(θ_hi(T)) → S_L)  then to S_L without the parcel, economically

with d(T) ≤ v_max·T, and τ_lo(T) the first horizon at which the slow end θ_lo reaches
θ_hi(T) (the horizon when it never does).  Re-planned every step, it stays put once there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rdv_sumo.core.energy import economical_leg_energy_J, straight_leg_energy_from_sq_J
from rdv_sumo.core.path import Path
from rdv_sumo.core.prediction import Prediction
from rdv_sumo.core.uas import UASConfig

_STEP_S = 0.5  # the arrival times tried are every 0.5 s (the risk check's near grid)


def arrival_times_s(step_s: float, horizon_s: float) -> np.ndarray:
    """The arrival times T the course tries, from one step to the horizon (s)."""
    return np.arange(step_s, max(horizon_s, step_s) + 1e-9, _STEP_S)


@dataclass(frozen=True)
class HoldCourse:
    """Where to wait (m, along the route and in the plane), when to be there (s from now),
    the velocity that gets there then (m/s), the energy of getting there and waiting until the
    slow end arrives (J), of the landing at S_L after (J), and what the battery would keep above
    the loaded flight home on arrival at the best point for it (J; inf when not asked)."""

    theta_m: float
    point_m: np.ndarray
    arrive_s: float
    velocity_mps: np.ndarray
    wait_J: float
    land_J: float
    home_margin_J: float = np.inf

    @property
    def energy_J(self) -> float:
        """The whole course to S_L (J)."""
        return self.wait_J + self.land_J


def hold_course(
    uas_xy_m: np.ndarray,
    prediction: Prediction,
    z: float,
    path: Path,
    offset_m: np.ndarray,
    uas: UASConfig,
    horizon_s: float,
    step_s: float,
    energy_J: float | None = None,
) -> HoldCourse | None:
    """The cheapest course that is at the fast end's point no later than the fast car (see the
    module); None when no point of the bound's fast end can be reached within v_max.

    With the battery's `energy_J` (J), the course keeps the way home: among the points where
    the UAS could still fly to S_A with the parcel on arrival, the cheapest (the
    committed-miss check flies that home should the car not come); the cheapest of all when
    there are none (then `home_margin_J` < 0)."""
    T = arrival_times_s(step_s, horizon_s)
    _, lo, hi = prediction.end_trajectories_m(T, z)
    pos = path.position(hi) + np.asarray(offset_m, dtype=float)
    d = np.hypot(*(pos - np.asarray(uas_xy_m, dtype=float)).T)
    reachable = d <= uas.max_speed_mps * T * (1 + 1e-9)
    if not reachable.any():
        return None
    m, m_empty, alpha = uas.loaded_mass_kg, uas.unloaded_mass_kg, uas.hover_coeff_W_per_kg
    # lo (the non-receding slow end) is non-decreasing: the first T' with lo(T') ≥ hi(T)
    k = np.minimum(np.searchsorted(lo, hi, side="left"), T.size - 1)
    tau_lo = np.maximum(T[k], T)
    land_d = np.hypot(*(np.asarray(uas.landing_m, dtype=float) - pos).T)
    land_J = economical_leg_energy_J(land_d, m_empty, alpha, uas.max_speed_mps)
    fly_J = straight_leg_energy_from_sq_J(d**2, T, m, 0.0)  # the kinetic part of getting there
    wait_J = fly_J + alpha * m * tau_lo
    cost = np.where(reachable, wait_J + land_J, np.inf)
    home_d = np.hypot(*(np.asarray(uas.abort_m, dtype=float) - pos).T)
    margin = (  # on arrival at the point: waiting there drains only α·m (W)
        energy_J
        - (fly_J + alpha * m * T)
        - economical_leg_energy_J(home_d, m, alpha, uas.max_speed_mps)
        if energy_J is not None
        else np.full(T.size, np.inf)
    )
    keeps = reachable & (margin >= 0.0)
    if keeps.any():
        cost = np.where(keeps, cost, np.inf)
    best = int(np.argmin(cost))
    # T ≥ one step: a point reached within this step is reached at its end, then hovered at
    velocity = (pos[best] - np.asarray(uas_xy_m, dtype=float)) / T[best]
    return HoldCourse(
        theta_m=float(hi[best]),
        point_m=pos[best],
        arrive_s=float(T[best]),
        velocity_mps=velocity,
        wait_J=float(wait_J[best]),
        land_J=float(land_J[best]),
        home_margin_J=float(margin[reachable].max()),
    )
