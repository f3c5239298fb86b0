"""The planner variants, in one table: the paper's risk-aware planner and the baselines.

All but pursuit are the same CasADi problem (`rdv_sumo.core.ocp`); a variant only switches its
parts on or off.  A new variant is one line here (and the name in `PlannerKind`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

PlannerKind = Literal["risk_aware", "risk_neutral", "robust", "prior_only", "pursuit"]
DecisionRule = Literal["risk", "nominal", "worst_case"]


@dataclass(frozen=True)
class PlannerVariant:
    """learns: the posterior follows the measurements (else it stays at its prior);
    variance_cost: Var[θ_d(T_R)] is in the cost; robust_rows: the energy and speed rows must
    hold at both ends of the confidence bound; decision_rule at t₁ ≤ ε: "risk" (ρ ≤ E_risk^max
    and the worst case fits, the paper), "nominal" (the mean plan fits), "worst_case" (the
    worst case fits); profile_prior: predict with the historical profile's own weights and no
    spread; uses_ocp: False for constant-bearing pursuit, which plans nothing; arrive_early:
    with the flyable worst case, leg 2 may end before the mean car arrives and the UAS waits
    there, reaching the point before a car at the bound's fast end would pass it."""

    learns: bool
    variance_cost: bool
    robust_rows: bool
    decision_rule: DecisionRule
    profile_prior: bool
    uses_ocp: bool
    arrive_early: bool = False


VARIANTS: dict[str, PlannerVariant] = {
    "risk_aware": PlannerVariant(True, True, False, "risk", False, True, arrive_early=True),
    "risk_neutral": PlannerVariant(True, False, False, "nominal", False, True),
    "robust": PlannerVariant(True, True, True, "worst_case", False, True),
    # prior_only has no spread to bound, so it decides on the mean plan
    "prior_only": PlannerVariant(False, True, False, "nominal", True, True),
    "pursuit": PlannerVariant(True, True, False, "risk", False, False),
}
