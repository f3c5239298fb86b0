"""Risk measures on a plan, and the proceed/abort rule checked once, when t₁ ≤ ε.

A decision risk measure maps what it looks at (`RiskInputs`: the plan, the prediction, the route,
the UAS) and the configuration to joules, so adding one (CVaR, say) is one new function
registered in `RISK_MEASURES`.  The worst case inside the confidence bound is flyable by
default: the cheapest flight from where the UAS decides that can actually meet a car driving
along each end of the bound and then land (`meeting_energy_J`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from rdv_sumo.core.energy import (
    economical_speed_mps,
    straight_leg_energy_from_sq_J,
    straight_leg_energy_J,
)
from rdv_sumo.core.path import Path
from rdv_sumo.core.planner import Plan
from rdv_sumo.core.prediction import Prediction, bound_from_m
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.uas import UASConfig

Action = Literal["proceed", "abort"]
WorstCaseKind = Literal["flyable", "same_times"]


@dataclass(frozen=True)
class RiskConfig:
    """The risk check made at the decision (`docs/risk-and-calibration.md`).

    Attributes:
        measure: The risk measure ρ, a name in RISK_MEASURES: `downside_potential`, the
            paper's (the worst case's energy above the mean's inside the bound).
        confidence_z: z, the half-width of the two-sided confidence bound of the car's
            predicted position, in standard deviations (1.96 for 95 %).  Must be > 0.
        max_risk_J: E_risk^max: the UAS proceeds only when ρ ≤ this.  Must be ≥ 0.
        worst_case: How a bound end's energy is priced.  `flyable`: the cheapest flight
            from where the UAS is at the decision (where the committed flight starts) that
            meets a car driving along that end of the bound and then lands, within v_max and
            t_max; `same_times`: the paper's reading, legs 2 and 3 to the bound's ends at
            T_R in the plan's own t₂ and t₃, whether or not a UAS can fly them.
        look_ahead: Also decide as soon as waiting one more step would leave the worst case
            no longer fitting the energy (besides t₁ ≤ ε).
    """

    measure: str = "downside_potential"
    confidence_z: float = 1.96
    max_risk_J: float = 200.0
    worst_case: WorstCaseKind = "flyable"
    look_ahead: bool = True

    def __post_init__(self) -> None:
        if self.measure not in RISK_MEASURES:
            raise ValueError(f"risk measure must be one of {sorted(RISK_MEASURES)}")
        if self.confidence_z <= 0 or self.max_risk_J < 0:
            raise ValueError("confidence_z must be positive and max_risk_J non-negative")


@dataclass(frozen=True)
class RiskInputs:
    """What a risk measure looks at: the plan, the prediction it was made with, the route,
    the UAS, the horizon t_max and dwell time t_c (s)."""

    plan: Plan
    prediction: Prediction
    path: Path
    uas: UASConfig
    horizon_s: float
    dwell_time_s: float


@dataclass(frozen=True)
class WorstCase:
    """Energy of the rendezvous flight (J) for a car at the bound's mean, low and high end;
    inf where no flight can meet it.  `mission_J` adds `leg1_J` (E₁ when the flight leaves
    from the PNR, the paper's same-times reading; 0 for the flyable one, which leaves from
    here): the worst case the energy must cover."""

    nominal_J: float
    low_J: float
    high_J: float
    leg1_J: float

    @property
    def worse_J(self) -> float:
        return max(self.low_J, self.high_J)

    @property
    def mission_J(self) -> float:
        return self.leg1_J + self.worse_J

    @property
    def rho_J(self) -> float:
        """The downside potential: what the worse end costs beyond the nominal one."""
        return max(0.0, self.worse_J - self.nominal_J)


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


def confidence_bound_m(
    plan: Plan, z: float, shape: ResidualShape | None = None
) -> tuple[float, float]:
    """The bound's ends at the predicted rendezvous (m): mean ∓ z·sd, or shaped."""
    sd = float(np.sqrt(max(plan.rendezvous_var_m2, 0.0)))
    lo, hi = bound_from_m(plan.rendezvous_theta_m, sd, z, plan.rendezvous_time_s, shape)
    return float(lo), float(hi)


# Meeting-time grids (s): a coarse pass (every 0.5 s for the first minute after the PNR, every
# 5 s after), then every 0.05 s around its best.
_COARSE_S, _FAR_S, _FINE_S, _NEAR_S = 0.5, 5.0, 0.05, 60.0


def meeting_energy_J(
    x1_m: np.ndarray,
    t1_s: float,
    theta_at: Callable[[np.ndarray], np.ndarray],
    offset_m: np.ndarray,
    path: Path,
    uas: UASConfig,
    horizon_s: float,
    dwell_s: float,
) -> float:
    """The cheapest legs 2 + 3 (J): from x₁, reached t₁ from now, meet a car at
    p(θ(T)) + offset at some T (straight, within v_max, leg 2 at least t_c), then fly to S_L
    within t_max (leg 3 at least t_c, at the most economical speed its time allows); inf when
    no T works.  θ(T) takes horizons T (s) from now."""
    return float(
        meeting_energies_J(
            x1_m,
            t1_s,
            lambda T: np.asarray(theta_at(T))[None, :],
            1,
            offset_m,
            path,
            uas,
            horizon_s,
            dwell_s,
        )[0]
    )


def meeting_energies_J(
    x1_m: np.ndarray,
    t1_s: float,
    thetas_at: Callable[[np.ndarray], np.ndarray],
    count: int,
    offset_m: np.ndarray,
    path: Path,
    uas: UASConfig,
    horizon_s: float,
    dwell_s: float,
) -> np.ndarray:
    """`meeting_energy_J` for `count` car trajectories at once, (count,) J: `thetas_at(T)`
    gives θ (m) of every trajectory at horizons T (s), shape (count, len(T)).  They share the
    coarse grid; each is refined around its own best, and every cost is one array pass."""
    m, alpha, vmax = uas.segment_masses_kg, uas.hover_coeff_W_per_kg, uas.max_speed_mps
    land = np.asarray(uas.landing_m, dtype=float)
    econ = economical_speed_mps(alpha, vmax)

    def cost(T: np.ndarray, theta: np.ndarray) -> np.ndarray:
        pos = path.position(theta) + offset_m
        tau2 = T - t1_s
        # ‖·‖ and clip written out (np.linalg.norm and np.clip compute exactly these, after
        # checks that cost more than the arithmetic on arrays this small)
        a, b = pos - x1_m, land - pos
        d2 = np.sqrt(np.add.reduce(a * a, axis=-1))
        d3 = np.sqrt(np.add.reduce(b * b, axis=-1))
        t3_lo = np.maximum(dwell_s, d3 / vmax)
        t3_hi = horizon_s - T
        t3 = np.minimum(np.maximum(d3 / econ, t3_lo), np.maximum(t3_hi, t3_lo))
        ok = (tau2 >= dwell_s - 1e-9) & (d2 <= vmax * tau2 * (1 + 1e-9)) & (t3_lo <= t3_hi)
        e = straight_leg_energy_from_sq_J(
            d2**2, np.maximum(tau2, 1e-9), m[1], alpha
        ) + straight_leg_energy_from_sq_J(d3**2, t3, m[2], alpha)
        return np.where(ok, e, np.inf)

    best = np.full(count, np.inf)
    first, last = t1_s + dwell_s, horizon_s - dwell_s
    if last < first:
        return best
    near, coarse = _coarse_times_s(first, last)
    c = cost(coarse, thetas_at(coarse))
    ks = np.argmin(c, axis=1)
    fine_T, which = [], []
    for w, k in enumerate(ks.tolist()):
        ck = float(c[w, k])
        if not math.isfinite(ck):
            continue
        best[w] = ck
        at = float(coarse[k])
        step = _COARSE_S if at < near else _FAR_S
        fine = np.arange(max(first, at - step), min(last, at + step), _FINE_S)
        if fine.size:
            fine_T.append(fine)
            which.append(w)
    if fine_T:
        # Every trajectory's fine grid in one pass (elementwise, so the same numbers), each
        # trajectory read on its own grid; the grids follow one another, so each one's least
        # cost is one reduceat block (fmin: a NaN block keeps the coarse best, as min() did).
        sizes = [f.size for f in fine_T]
        T_all = np.concatenate(fine_T)
        owner = np.repeat(which, sizes)
        fine_theta = thetas_at(T_all)[owner, np.arange(T_all.size)]
        c_fine = cost(T_all, fine_theta)
        starts = np.concatenate([[0], np.cumsum(sizes[:-1])]).astype(np.intp)
        best[which] = np.fmin(best[which], np.minimum.reduceat(c_fine, starts))
    return best


@functools.lru_cache(maxsize=64)
def _coarse_times_s(first_s: float, last_s: float) -> tuple[float, np.ndarray]:
    """The coarse meeting times from `first_s` to `last_s` (s): fine where meetings are cheap
    (soon after the PNR), sparse out to the horizon; and where the sparse part starts (s).
    The same few spans come back step after step: made once each (read-only)."""
    near = min(last_s, first_s + _NEAR_S)
    coarse = np.unique(
        np.concatenate(
            [np.arange(first_s, near, _COARSE_S), np.arange(near, last_s, _FAR_S), [last_s]]
        )
    )
    coarse.flags.writeable = False
    return near, coarse


def worst_case(ctx: RiskInputs, z: float, kind: WorstCaseKind = "flyable") -> WorstCase:
    """The nominal and the two bound-end rendezvous costs (see `WorstCase`)."""
    plan = ctx.plan
    e1 = float(plan.energies_J[0])
    if kind == "same_times":
        ends = rendezvous_legs_energy_J(
            plan, ctx.path, ctx.uas, np.array(confidence_bound_m(plan, z, ctx.prediction.shape))
        )
        return WorstCase(
            float(plan.energies_J[1] + plan.energies_J[2]), float(ends[0]), float(ends[1]), e1
        )
    # Proceeding means flying from here, now: after the decision the plan's t₁ is pinned to 0
    # (the commit re-plans leave from where the UAS is), so the worst case starts here too.
    # The way through the PNR is one of the flights it considers (the robust recourse, below).
    wc = flyable_worst_case(
        plan.start_m,
        plan.rendezvous_offset_m,
        ctx.prediction,
        ctx.path,
        ctx.uas,
        ctx.horizon_s,
        ctx.dwell_time_s,
        z,
    )
    if plan.recourse_s.size != 4:
        return wc
    costs = [wc.nominal_J, wc.low_J, wc.high_J]
    # the robust plan's own recourse: exact where the grid is not
    for k, which in ((1, 1), (2, 2)):
        meet, t3 = float(plan.recourse_s[2 * k - 2]), float(plan.recourse_s[2 * k - 1])
        theta = ctx.prediction.end_trajectories_m(np.array([meet]), z)[which][0]
        x1, t1 = plan.waypoints_m[0], plan.decision_time_s
        legs = _legs_J(x1, t1, meet, t3, theta, plan.rendezvous_offset_m, ctx.path, ctx.uas)
        costs[k] = min(costs[k], e1 + legs)
    return WorstCase(costs[0], costs[1], costs[2], 0.0)


def flyable_worst_case(
    x0_m: np.ndarray,
    offset_m: np.ndarray,
    prediction: Prediction,
    path: Path,
    uas: UASConfig,
    horizon_s: float,
    dwell_s: float,
    z: float,
) -> WorstCase:
    """The flyable worst case from x₀ (m), now: the cheapest meeting with a car at the mean
    and at each end of the bound, the lane `offset_m` off the route (J).  It reads no plan
    but where it starts and the lane, so it can be known before any is made."""
    memo: dict[str, tuple[np.ndarray, tuple[np.ndarray, ...]]] = {}

    def trajectories(T: np.ndarray) -> tuple[np.ndarray, ...]:
        # The three trajectories share their (coarse) grid: ψ and Var once per grid.
        last = memo.get("last")
        if last is None or last[0].shape != T.shape or not np.array_equal(last[0], T):
            memo["last"] = (T, prediction.end_trajectories_m(T, z))
        return memo["last"][1]

    costs = meeting_energies_J(
        x0_m,
        0.0,
        lambda T: np.stack(trajectories(T)),
        3,
        offset_m,
        path,
        uas,
        horizon_s,
        dwell_s,
    )
    return WorstCase(float(costs[0]), float(costs[1]), float(costs[2]), 0.0)


def _legs_J(
    x1_m: np.ndarray,
    t1_s: float,
    meet_s: float,
    t3_s: float,
    theta_m: float,
    offset_m: np.ndarray,
    path: Path,
    uas: UASConfig,
) -> float:
    """Legs 2 + 3 (J) of one given meeting: PNR → p(θ) + offset at `meet_s`, then to S_L in
    `t3_s`; inf when a leg would need more than v_max."""
    m, alpha, vmax = uas.segment_masses_kg, uas.hover_coeff_W_per_kg, uas.max_speed_mps
    pos = path.position(theta_m) + offset_m
    tau2 = meet_s - t1_s
    d2 = float(np.linalg.norm(pos - x1_m))
    d3 = float(np.linalg.norm(np.asarray(uas.landing_m, dtype=float) - pos))
    if tau2 <= 0 or t3_s <= 0 or d2 > vmax * tau2 * (1 + 1e-6) or d3 > vmax * t3_s * (1 + 1e-6):
        return float("inf")
    return float(
        straight_leg_energy_from_sq_J(d2**2, tau2, m[1], alpha)
        + straight_leg_energy_from_sq_J(d3**2, t3_s, m[2], alpha)
    )


def downside_potential(wc: WorstCase, ctx: RiskInputs | None, config: RiskConfig) -> float:
    """ρ: the extra energy of the worse rendezvous inside the bound over the nominal one (J);
    inf when the worse end cannot be met at all."""
    return wc.rho_J


# A measure sees the worst case (computed once per plan) and what it was computed from (None
# when it is asked before any plan is made: only the measures in PLAN_FREE_MEASURES are).
RiskMeasure = Callable[[WorstCase, RiskInputs | None, RiskConfig], float]

# Measures in joules, comparable with E_risk^max.  (ρ_R = Var[θ_d(T_R)], in m², is what the
# planner minimises; it is not a decision measure.)
RISK_MEASURES: dict[str, RiskMeasure] = {
    "downside_potential": downside_potential,
}
# Those that read the worst case alone, never the plan: known before a plan is made.
PLAN_FREE_MEASURES = frozenset({"downside_potential"})


def plan_free_rho_J(wc: WorstCase, config: RiskConfig) -> float | None:
    """ρ (J) of a flyable worst case under the configured measure when that reads the worst
    case alone (`PLAN_FREE_MEASURES`), known before any plan is made; None otherwise."""
    if config.measure not in PLAN_FREE_MEASURES:
        return None
    return float(RISK_MEASURES[config.measure](wc, None, config))


def look_ahead_fires(margin_J: float, previous_margin_J: float | None) -> bool:
    """The second trigger (the paper's "ρ_A grows above γ_A", which it never defines): decide
    now when the worst case fits now (margin ≥ 0, J above it) but would not one step later,
    the margin falling as fast as it just did."""
    if previous_margin_J is None or not (np.isfinite(margin_J) and np.isfinite(previous_margin_J)):
        return False
    falling = previous_margin_J - margin_J
    return margin_J >= 0.0 and falling > 0.0 and margin_J - falling < 0.0


@dataclass(frozen=True)
class Decision:
    action: Action
    rho_J: float
    worst_case_energy_J: float
    reason: str


def assess(ctx: RiskInputs, config: RiskConfig) -> tuple[WorstCase, float]:
    """The plan's worst case and its risk ρ (J) under the configured measure."""
    wc = worst_case(ctx, config.confidence_z, config.worst_case)
    return wc, float(RISK_MEASURES[config.measure](wc, ctx, config))


def decide(
    ctx: RiskInputs,
    config: RiskConfig,
    energy_available_J: float,
    rule: str = "risk",
    assessed: tuple[WorstCase, float] | None = None,
) -> Decision:
    """Proceed iff ρ ≤ E_risk^max and the worst case inside the bound fits the energy left.

    rule "nominal" (risk-neutral baseline): proceed whenever the mean plan fits;
    rule "worst_case" (robust baseline): proceed whenever the worst case fits, whatever ρ.
    """
    wc, rho = assessed or assess(ctx, config)
    worst = wc.mission_J
    plan = ctx.plan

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
    if rule == "worst_case" and plan.recourse_s.size == 4:
        # The robust plan certifies its worst case itself: its rows keep a flight that meets
        # each end of the bound within the energy (on the OCP's own road geometry).
        return Decision(
            "proceed",
            rho,
            worst,
            "the plan's recourse meets both ends of the bound within the energy",
        )
    if not np.isfinite(worst):
        return Decision("abort", rho, worst, "no flight can meet the car at an end of the bound")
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
