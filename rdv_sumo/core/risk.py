"""Risk measures on a plan, and the proceed/abort rule checked once, when t₁ ≤ ε.

A decision risk measure maps (plan, route, UAS, confidence z) to joules, so adding one (CVaR,
say) is one new function registered in `RISK_MEASURES`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from rdv_sumo.core.energy import straight_leg_energy_J
from rdv_sumo.core.path import Path
from rdv_sumo.core.planner import Plan
from rdv_sumo.core.uas import UASConfig

RiskMeasure = Callable[[Plan, Path, UASConfig, float], float]
Action = Literal["proceed", "abort"]


@dataclass(frozen=True)
class RiskConfig:
    """`measure` names an entry of RISK_MEASURES; z is the half-width of the two-sided
    confidence bound in standard deviations (1.96 for 95 %); threshold E_risk^max in J."""

    measure: str = "downside_potential"
    confidence_z: float = 1.96
    max_risk_J: float = 200.0

    def __post_init__(self) -> None:
        if self.measure not in RISK_MEASURES:
            raise ValueError(f"risk measure must be one of {sorted(RISK_MEASURES)}")
        if self.confidence_z <= 0 or self.max_risk_J < 0:
            raise ValueError("confidence_z must be positive and max_risk_J non-negative")


def rendezvous_legs_energy_J(
    plan: Plan, path: Path, uas: UASConfig, theta_m: np.ndarray
) -> np.ndarray:
    """Energy of legs 2 and 3 (PNR → p(θ) → S_L) flown straight in the plan's t₂ and t₃ (J)."""
    x1 = plan.waypoints_m[0]
    rdv = path.position(np.asarray(theta_m, dtype=float)) + plan.rendezvous_offset_m
    t2, t3 = plan.durations_s[1], plan.durations_s[2]
    m = uas.segment_masses_kg
    a = uas.hover_coeff_W_per_kg
    d2 = np.linalg.norm(rdv - x1, axis=-1)
    d3 = np.linalg.norm(np.asarray(uas.landing_m) - rdv, axis=-1)
    return straight_leg_energy_J(d2, t2, m[1], a) + straight_leg_energy_J(d3, t3, m[2], a)


def confidence_bound_m(plan: Plan, z: float) -> tuple[float, float]:
    """θ at mean ∓ z·sd of the predicted rendezvous position (m)."""
    sd = float(np.sqrt(max(plan.rendezvous_var_m2, 0.0)))
    return plan.rendezvous_theta_m - z * sd, plan.rendezvous_theta_m + z * sd


def worst_case_mission_energy_J(plan: Plan, path: Path, uas: UASConfig, z: float) -> float:
    """E₁ plus the worse of legs 2+3 at the two ends of the confidence bound (J)."""
    ends = np.array(confidence_bound_m(plan, z))
    return float(plan.energies_J[0] + rendezvous_legs_energy_J(plan, path, uas, ends).max())


def downside_potential(plan: Plan, path: Path, uas: UASConfig, z: float) -> float:
    """ρ: the extra energy of the worse rendezvous inside the bound over the nominal one (J)."""
    nominal = float(plan.energies_J[1] + plan.energies_J[2])
    return max(0.0, worst_case_mission_energy_J(plan, path, uas, z) - plan.energies_J[0] - nominal)


# Measures in joules, comparable with E_risk^max.  (ρ_R = Var[θ_d(T_R)], in m², is what the
# planner minimises; it is not a decision measure.)
RISK_MEASURES: dict[str, RiskMeasure] = {
    "downside_potential": downside_potential,
}


@dataclass(frozen=True)
class Decision:
    action: Action
    rho_J: float
    worst_case_energy_J: float
    reason: str


def decide(
    plan: Plan,
    path: Path,
    uas: UASConfig,
    config: RiskConfig,
    energy_available_J: float,
    rule: str = "risk",
) -> Decision:
    """Proceed iff ρ ≤ E_risk^max and the worst case inside the bound fits the energy left.

    rule "nominal" (risk-neutral baseline): proceed whenever the mean plan fits;
    rule "worst_case" (robust baseline): proceed whenever the worst case fits, whatever ρ.
    """
    rho = RISK_MEASURES[config.measure](plan, path, uas, config.confidence_z)
    worst = worst_case_mission_energy_J(plan, path, uas, config.confidence_z)

    def fits_in(energy_J: float) -> bool:
        # the planner meets its energy rows to a relative 1e-6; do not undo that here
        return energy_J <= energy_available_J + 1e-6 * max(1.0, abs(energy_available_J))

    if rule == "nominal":
        fits = fits_in(plan.mission_energy_J)
        return Decision(
            "proceed" if fits else "abort",
            rho,
            worst,
            "nominal plan fits" if fits else "nominal plan exceeds the energy left",
        )
    if rule == "risk" and rho > config.max_risk_J:
        return Decision(
            "abort", rho, worst, f"risk {rho:.0f} J above threshold {config.max_risk_J:.0f} J"
        )
    if not fits_in(worst):
        return Decision(
            "abort",
            rho,
            worst,
            f"worst case {worst:.0f} J exceeds the {energy_available_J:.0f} J left",
        )
    return Decision(
        "proceed", rho, worst, f"risk {rho:.0f} J within threshold {config.max_risk_J:.0f} J"
    )
