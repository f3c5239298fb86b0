"""A necessary condition of the rendezvous OCP, cheap enough to ask before solving it.

Any feasible plan meets the mean prediction q(T) = p(E[θ_d(T)]) + offset at some T = t₁ + t₂
(+ t_w) in [2·t_c, t_max − t_c], and then

    ‖q(T) − x₀‖ ≤ v_max·T,   ‖S_L − q(T)‖ ≤ v_max·(t_max − T),
    E₁ + E₂ ≥ m·(D²/(2T) + α·T)                      (D = ‖q(T) − x₀‖, loaded, Cauchy–Schwarz)
    E₃ ≥ the least energy of ‖S_L − q(T)‖ within t_max − T   (unloaded, `core.energy`)

with E₁ + E₂ + E₃ within the energy available.  `out_of_reach` checks these on a grid of T,
with slacks that cover what moves between grid points (the car along its route, the times)
and the planner's spline of the road and Ψ (within a metre of what numpy evaluates): when no
T passes, no plan exists, and the solver (with its infeasibility proof, tens of ms) need not
run.  A fleet asks it of every candidate car; most that fail, fail it by far.
"""

from __future__ import annotations

import numpy as np

from rdv_sumo.core.energy import economical_speed_mps
from rdv_sumo.core.path import Path
from rdv_sumo.core.regression import Psi
from rdv_sumo.core.uas import UASConfig

_STEP_S = 0.25  # the grid of meeting times T (s)
_SPLINE_M = 1.0  # the planner's road and Ψ splines against numpy's route and Ψ (m), at most


def out_of_reach(
    uas_xy_m: tuple[float, float],
    energy_J: float,
    theta0_m: float,
    car_time_s: float,
    mean_w: np.ndarray,
    offset_m: tuple[float, float],
    path: Path,
    psi: Psi,
    uas: UASConfig,
    horizon_s: float,
    dwell_s: float,
) -> str | None:
    """Why no rendezvous plan can exist for these inputs (energy above the reserve in J,
    the car's θ₀ (m) at its clock (s), the posterior mean, its lane offset (m)), or None
    when one may."""
    T = np.arange(2.0 * dwell_s, horizon_s - dwell_s + 1e-9, _STEP_S)
    if T.size == 0:
        return f"t_max {horizon_s:g} s leaves no time for three legs of {dwell_s:g} s"
    theta = theta0_m + (psi.cumulative(car_time_s + T) - psi.cumulative(car_time_s)) @ mean_w
    q = path.position(theta) + np.asarray(offset_m, dtype=float)
    # What the meeting point can move between grid points: p is 1-Lipschitz in θ (arc
    # length), and θ moves at most as far as between its neighbouring samples.
    moves = float(np.max(np.abs(np.diff(theta)), initial=0.0))
    slack_m = moves + _SPLINE_M
    vmax, alpha = uas.max_speed_mps, uas.hover_coeff_W_per_kg
    m_loaded, m_empty = uas.loaded_mass_kg, uas.unloaded_mass_kg
    d = np.maximum(np.hypot(*(q - np.asarray(uas_xy_m, dtype=float)).T) - slack_m, 0.0)
    land = np.maximum(np.hypot(*(np.asarray(uas.landing_m, dtype=float) - q).T) - slack_m, 0.0)
    left = horizon_s - T
    speed_ok = (d <= vmax * T) & (land <= vmax * left)
    e12 = m_loaded * (d**2 / (2.0 * T) + alpha * T)
    v3 = np.minimum(np.maximum(economical_speed_mps(alpha, vmax), land / left), vmax)
    e3 = m_empty * land * (v3 / 2.0 + alpha / v3)
    # A time between grid points changes E₁ + E₂ at most by m·max(α, v_max²/2) per s (its
    # derivative in T), E₃ likewise.
    slack_J = (m_loaded + m_empty) * max(alpha, vmax**2 / 2.0) * _STEP_S / 2.0 + 1.0
    ok = speed_ok & (e12 + e3 <= energy_J + slack_J)
    if ok.any():
        return None
    if not speed_ok.any():
        return "out of reach: no point of the predicted route can be met and left for S_L within v_max and t_max"
    need = float(np.min(np.where(speed_ok, e12 + e3, np.inf)))
    return f"out of reach: every meeting on the predicted route needs at least {need:.0f} J, {energy_J:.0f} J available"
