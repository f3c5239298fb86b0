"""Algorithm 1 of the paper and the flight to the end.

    while t₁ > ε:  regress → plan → fly v₁ for one step → step the world → measure
                   (and decide early when one more step would leave the worst case unfit:
                   the look-ahead trigger)
    decide once:   proceed iff ρ ≤ E_risk^max and the worst case fits the energy left
    then:          proceed → re-plan the rendezvous each step until captured, drop, land at S_L;
                             give up (a committed miss) before a step would leave too little
                             energy to fly home
                   abort   → fly the last plan's abort path (PNR, then S_A)

The mission sees the car only through the `World` protocol and never asks which world runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any, Literal

import numpy as np

from rdv_sumo.core.energy import (
    economical_speed_mps,
    fastest_speed_within_mps,
    least_leg_energy_J,
    segment_energy_J,
)
from rdv_sumo.core.hold import HoldCourse, hold_course
from rdv_sumo.core.planner import Plan, PlanInputs, RendezvousPlanner
from rdv_sumo.core.prediction import Prediction
from rdv_sumo.core.profile import HistoricalProfile
from rdv_sumo.core.pursuit import intercept_velocity
from rdv_sumo.core.regression import BayesianLinearRegression, Posterior
from rdv_sumo.core.risk import (
    Decision,
    RiskConfig,
    RiskInputs,
    WorstCase,
    assess,
    confidence_bound_m,
    decide,
    flyable_worst_case,
    look_ahead_fires,
    plan_free_rho_J,
)
from rdv_sumo.core.spread import NoiseScale
from rdv_sumo.core.uas import UAS, UASConfig
from rdv_sumo.mission.belief import CarBelief
from rdv_sumo.mission.records import MissionSummary, Outcome, StepRecord, finite_or_none
from rdv_sumo.worlds.base import Observation, World

Rerouter = Callable[
    [Observation, RendezvousPlanner, HistoricalProfile],
    tuple[RendezvousPlanner, HistoricalProfile],
]
"""(the observation after the change, the planner and history so far) → the planner and
history on the world's new route (`mission.reroute.make_rerouter`)."""


class Phase(StrEnum):
    """Where a mission is.  A string enum: `Phase.LANDING == "landing"`, and logs hold the
    plain names."""

    DECIDING = "deciding"  # Algorithm 1's loop: plan, learn, until t₁ ≤ ε decides
    PURSUING = "pursuing"  # the pursuit baseline: constant bearing at the car
    COMMITTED = "committed"  # proceeding: re-plan the rendezvous (or wait) until captured
    LANDING = "landing"  # the parcel dropped: fly to S_L
    ABORTING = "aborting"  # flying home to S_A: the abort path, or straight
    DONE = "done"  # landed, or failed (battery flat, time out)


# Every transition the loop may make; `_State.go` refuses any other.
_NEXT: dict[Phase, frozenset[Phase]] = {
    Phase.DECIDING: frozenset({Phase.COMMITTED, Phase.ABORTING, Phase.DONE}),
    Phase.PURSUING: frozenset({Phase.LANDING, Phase.ABORTING, Phase.DONE}),
    Phase.COMMITTED: frozenset({Phase.LANDING, Phase.ABORTING, Phase.DONE}),
    Phase.LANDING: frozenset({Phase.DONE}),
    Phase.ABORTING: frozenset({Phase.DONE}),
    Phase.DONE: frozenset({Phase.DONE}),  # a landing that ran the battery flat: a failure
}


@dataclass(frozen=True)
class MissionConfig:
    """Loop settings: T_s and durations in s, distances in m.

    Attributes:
        time_step_s: T_s, the step of the loop (explicit Euler for the UAS); on SUMO also
            SUMO's step length.  Must be > 0 and at most `[planner] dwell_time_s`.
        warmup_steps: Steps the car is measured before the first plan.  Must be ≥ 0.
        capture_radius_m: The rendezvous happens when UAS and car come this close.
            Must be > 0.
        max_duration_s: The mission's time limit.  Every plan, the committed flight and the
            way home land `time_reserve_s` before it; a drone still airborne at it is a
            failure.  Must be > 0.
        landing_tolerance_m: Landed when this close to the landing (or abort) point.
            Must be > 0.
        commit_course: The flight after proceeding.  `replan`: re-solve the OCP every step
            with t₁ = 0 and fly to the mean prediction (the paper); `hold`: the waiting
            course, ahead of the bound's fast end, then hover until the car passes
            (`core/hold.py`).
        time_reserve_s: What the drone keeps in hand of `max_duration_s`, as the battery
            keeps its reserve: the plan's t_max is the smaller of `[planner] horizon_s` and
            the time left less this, and a drone that cannot wait longer aborts ("time
            limit: ...").  Must lie in [0, max_duration_s).
        end_when_scored: End the mission (outcome `cut`) once every forecast of the
            deciding phase can be scored: the log reaches the planned rendezvous time of
            every deciding plan and of the decision's.  What was flown until then is the
            same; what follows (the rendezvous, the landing) is not simulated.  For the
            fitting rounds of `rdv-sumo fit`, which read only those forecasts.
        reroute: What a change of the car's route does.  `replan`: plan on the new route
            from where the car is (its path, its history spliced in, the regression's
            weights and noise kept: they describe the driver, not the road), before the
            decision and after it; `abort`: abort before the decision, give up after it
            (the baseline).  A mission that cannot re-plan (no re-planner) aborts.
    """

    time_step_s: float = 1.0
    warmup_steps: int = 30
    capture_radius_m: float = 5.0
    max_duration_s: float = 600.0
    landing_tolerance_m: float = 1.0
    commit_course: Literal["replan", "hold"] = "replan"
    time_reserve_s: float = 10.0
    end_when_scored: bool = False
    reroute: Literal["replan", "abort"] = "replan"

    __optional__ = ("commit_course", "time_reserve_s", "end_when_scored", "reroute")

    def __post_init__(self) -> None:
        if self.time_step_s <= 0 or self.max_duration_s <= 0:
            raise ValueError("time_step_s and max_duration_s must be positive")
        if self.warmup_steps < 0:
            raise ValueError("warmup_steps must be non-negative")
        if not 0 <= self.time_reserve_s < self.max_duration_s:
            raise ValueError(
                f"time_reserve_s must lie in [0, max_duration_s = {self.max_duration_s:g}), "
                f"not {self.time_reserve_s:g}"
            )
        if self.capture_radius_m <= 0 or self.landing_tolerance_m <= 0:
            raise ValueError("capture_radius_m and landing_tolerance_m must be positive")
        if self.commit_course not in ("replan", "hold"):
            raise ValueError(
                f"commit_course must be 'replan' (the paper: re-solve the OCP with t1 = 0) or "
                f"'hold' (get ahead of the bound and wait), not {self.commit_course!r}"
            )
        if self.reroute not in ("replan", "abort"):
            raise ValueError(
                f"reroute must be 'replan' (plan on the new route) or 'abort', not {self.reroute!r}"
            )


@dataclass
class _Leg:
    """A straight flight at constant velocity (m/s) for a duration (s)."""

    velocity_mps: np.ndarray
    duration_s: float


@dataclass
class _State:
    """What the loop carries from step to step."""

    phase: Phase
    world_t0: float
    decision: Decision | None = None
    decision_time: float | None = None
    outcome: Outcome | None = None  # set when the loop ends
    reason: str = ""
    last_plan: Plan | None = None  # the last feasible plan before the decision
    flown_since_plan: float = 0.0  # s of its leg 1 flown since
    commit_plan: Plan | None = None  # the last feasible plan after proceeding
    commit_time: float = 0.0  # s, when it was made
    legs: list[_Leg] = field(default_factory=list)  # the abort path being flown
    pursuit_velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    capture_time: float | None = None
    posterior_at_decision: Posterior | None = None
    safety_violations: int = 0
    worst_margin_J: float | None = None  # energy left above the last plan's worst case
    decision_trigger: str | None = None  # "t1" (t₁ ≤ ε) or "look_ahead"
    hold: HoldCourse | None = None  # the committed course when it waits for the car
    scored_until_s: float = -math.inf  # the latest planned rendezvous of a deciding plan
    route_changed_s: float | None = None  # when the car's route first changed (mission s)

    def go(
        self,
        to: Phase,
        reason: str | None = None,
        *,
        legs: list[_Leg] | None = None,
        outcome: Outcome | None = None,
    ) -> None:
        """The one place the phase changes: to `to`, with its reason (kept when None); `legs`
        the abort path to fly (aborting), `outcome` how the mission ended (done)."""
        if to not in _NEXT[self.phase] or (self.phase is Phase.DONE and outcome != "failure"):
            raise RuntimeError(f"a mission cannot go from {self.phase} to {to}")
        if (to is Phase.DONE) != (outcome is not None):
            raise RuntimeError("a mission ends (done) with an outcome, and only then")
        self.phase = to
        if reason is not None:
            self.reason = reason
        if to is Phase.ABORTING:
            self.legs, self.hold = legs if legs is not None else [], None
        self.outcome = outcome

    def abort(
        self, t: float, reason: str, legs: list[_Leg], decision: Decision | None = None
    ) -> None:
        """Abort before any decision to proceed: this is the decision, taken at t (s)."""
        self.decision_time = t
        self.decision = decision or Decision("abort", math.nan, math.nan, reason)
        self.go(Phase.ABORTING, reason, legs=legs)

    def proceed(self, t: float, decision: Decision) -> None:
        """The decision to proceed, taken at t (s)."""
        self.decision, self.decision_time = decision, t
        self.go(Phase.COMMITTED)

    def give_up(self, reason: str) -> None:
        """After proceeding: the rendezvous is lost or a committed miss; straight home."""
        self.go(Phase.ABORTING, reason, legs=[])


@dataclass
class MissionResult:
    """record: the summary (summary.json); log: one record per step; samples: the
    (θ̇_h, θ̇_meas) pairs learned from (m/s); posteriors: at the decision and at the end;
    run_files: the further run-folder files by name (scenario.json, route.parquet; see
    `rdv_sumo.mission.run_files`), empty when the mission did not fly."""

    record: MissionSummary
    log: list[StepRecord] = field(default_factory=list)
    samples: list[tuple[float, float]] = field(default_factory=list)
    posteriors: dict[str, Posterior] = field(default_factory=dict)
    run_files: dict[str, Any] = field(default_factory=dict)

    @property
    def summary(self) -> dict[str, Any]:
        """The summary.json entries."""
        return self.record.to_dict()


class Mission:
    """One rendezvous attempt: one drone, one car.  Build it with all parts; `run()` flies it
    on its own world and returns summary and log.

    It is also a steppable agent, for a clock that steps a world shared with other agents:
    `start(obs)` once the car has been observed long enough, then `step()` (plan, decide, fly
    [t, t + T_s] and record, from the current observation) and, while it returns True,
    `observe(obs)` with the car's next observation; `result()` at the end."""

    def __init__(
        self,
        world: World,
        planner: RendezvousPlanner,
        regression: BayesianLinearRegression,
        profile: HistoricalProfile,
        uas_config: UASConfig,
        risk_config: RiskConfig,
        config: MissionConfig,
        theta_var_m2: float = 0.0,
        noise_scale: NoiseScale | None = None,
        belief: CarBelief | None = None,
        rerouter: Rerouter | None = None,
    ) -> None:
        """`noise_scale`: the calibrated model's learned noise (None: the paper's, assumed).
        `belief`: the car's belief when it is shared with other agents (it then learns outside
        the mission, once per step; `regression` and `noise_scale` are its own).
        `rerouter`: the planner and history for the car's new route when it changes route
        (`mission.reroute`); None: a route change aborts."""
        self.world = world
        self.rerouter = rerouter
        self._route_version = 0  # the route the planner plans on (the observations' count)
        self.planner = planner
        self._owns_belief = belief is None  # then it learns in `observe`
        if belief is None:
            belief = CarBelief(
                world.path, regression, profile, planner.config.variant.learns, noise_scale
            )
        self.belief = belief
        self.profile = profile
        self.uas_config = uas_config
        self.risk = risk_config
        self.config = config
        self.theta_var_m2 = theta_var_m2
        self.uas = UAS.at_start(uas_config)
        self._aim_theta_m: float | None = None  # θ of the last plan's rendezvous
        # The steppable state (`start`): the loop's, the current observation, the log.
        self._st: _State | None = None
        self._obs: Observation | None = None
        self._k = 0  # steps flown
        self._log: list[StepRecord] = []
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # UAS and car x/y at step start
        self._last_step_plan: Plan | None = None
        self._paper_var_m2 = math.nan  # the paper model's variance of this step's plan (m²)
        self._flights = {  # how a step is flown, by the phase its planning ended in
            Phase.DECIDING: self._fly_deciding,
            Phase.PURSUING: self._fly_pursuing,
            Phase.COMMITTED: self._fly_committed,
            Phase.LANDING: self._fly_landing,
            Phase.ABORTING: self._fly_aborting,
        }

    # -- measurements -----------------------------------------------------------------------
    @property
    def regression(self) -> BayesianLinearRegression:
        return self.belief.regression

    @property
    def noise_scale(self) -> NoiseScale | None:
        return self.belief.noise_scale

    @property
    def samples(self) -> list[tuple[float, float]]:
        return self.belief.samples

    def _learn(self, obs: Observation) -> None:
        self.belief.learn(obs)

    def _inputs(self, obs: Observation) -> PlanInputs:
        return PlanInputs(
            uas_xy_m=(float(self.uas.position_m[0]), float(self.uas.position_m[1])),
            energy_available_J=self.uas.energy_above_reserve_J,
            theta0_m=obs.theta_meas_m,
            car_time_s=obs.car_time_s,
            posterior=self.regression.posterior,
            theta0_var_m2=self.theta_var_m2,
            rendezvous_offset_m=self._rendezvous_offset(obs),
            parameter_var_scale=self.noise_scale.scale if self.noise_scale is not None else 1.0,
            time_left_s=self._time_left_s(self._k * self.config.time_step_s),
        )

    def _time_left_s(self, t: float) -> float:
        """From t (s) until the drone must have landed (s): max_duration_s less the reserve."""
        return self.config.max_duration_s - self.config.time_reserve_s - t

    def _time_limit_text(self) -> str:
        c = self.config
        return (
            f"the mission's end at {c.max_duration_s:.0f} s less its "
            f"{c.time_reserve_s:.0f} s reserve"
        )

    def _rendezvous_offset(self, obs: Observation) -> tuple[float, float]:
        """Where the car's lane lies off the centreline at the planned rendezvous (m)."""
        theta = self._aim_theta_m if self._aim_theta_m is not None else obs.theta_meas_m
        return self.belief.lane_offset_m(theta)

    # -- flying -----------------------------------------------------------------------------
    def _fly_legs(self, legs: list[_Leg], duration_s: float) -> None:
        """Consume `duration_s` of a leg queue, in place; hover once it is empty."""
        left = duration_s
        while left > 1e-12 and legs:
            leg = legs[0]
            dt = min(left, leg.duration_s)
            self.uas.fly(leg.velocity_mps, dt)
            leg.duration_s -= dt
            left -= dt
            if leg.duration_s <= 1e-12:
                legs.pop(0)
        if left > 1e-12:
            self.uas.fly(np.zeros(2), left)

    def _fly_home(
        self,
        target_m: np.ndarray,
        duration_s: float,
        planned_speed_mps: float | None = None,
        time_left_s: float | None = None,
    ) -> bool:
        """Fly towards `target_m` as fast as the energy left allows (no faster than
        `planned_speed_mps`, the plan's own leg, when given, unless that would not arrive
        within `time_left_s`, the mission's time left); True once there."""
        dist = float(np.hypot(*(target_m - self.uas.position_m)))
        if dist <= self.config.landing_tolerance_m:
            return True
        vmax = self.uas_config.max_speed_mps
        speed = fastest_speed_within_mps(
            dist,
            self.uas.energy_above_reserve_J,
            self.uas.mass_kg,
            self.uas_config.hover_coeff_W_per_kg,
            vmax,
        )
        if planned_speed_mps is not None and planned_speed_mps > 0.0:
            # never slower than the most economical speed: slower costs more per metre
            econ = economical_speed_mps(self.uas_config.hover_coeff_W_per_kg, vmax)
            speed = max(min(speed, planned_speed_mps), econ)
        if time_left_s is not None:
            # arrive before the mission's end: the committed-miss check priced the flight home
            # at this speed, the reserve included, so the battery allows it
            speed = min(max(speed, dist / max(time_left_s, duration_s)), vmax)
        self.uas.fly_towards(target_m, speed, duration_s)
        return float(np.hypot(*(target_m - self.uas.position_m))) <= self.config.landing_tolerance_m

    def _pursuit_command(self, obs: Observation, t: float) -> tuple[np.ndarray | None, str]:
        """Constant-bearing velocity against the car's measured velocity; None, with the
        reason, when one more step of it would leave too little energy or time to fly back to
        S_A."""
        ts, u = self.config.time_step_s, self.uas_config
        path = self.world.path
        theta, speed = obs.theta_meas_m, obs.theta_dot_meas_mps
        car_velocity = (path.position(theta + speed * ts) - path.position(theta)) / ts
        # The car as measured, like every other planner sees it (not SUMO's true x/y).
        v, _ = intercept_velocity(
            self.uas.position_m, path.position(theta), car_velocity, u.max_speed_mps
        )
        after = self.uas.position_m + v * ts
        home_m = float(np.hypot(*(np.asarray(u.abort_m) - after)))
        within_s = min(self.planner.config.horizon_s, self._time_left_s(t) - ts)
        if home_m > u.max_speed_mps * max(within_s, 0.0):
            return None, (
                "time limit: one more pursuit step would leave too little time to land by "
                + self._time_limit_text()
            )
        step_J = float(segment_energy_J(v @ v, ts, self.uas.mass_kg, u.hover_coeff_W_per_kg))
        home_J = least_leg_energy_J(
            home_m, self.uas.mass_kg, u.hover_coeff_W_per_kg, u.max_speed_mps, max(within_s, ts)
        )
        if step_J + home_J > self.uas.energy_above_reserve_J:
            return None, "one more pursuit step would leave too little energy to return"
        return v, ""

    @staticmethod
    def _abort_legs(plan: Plan, flown_s: float) -> list[_Leg]:
        """The plan's abort path (to the PNR, then to S_A) less what has been flown of leg 1."""
        t1_left = max(plan.durations_s[0] - flown_s, 0.0)
        return [
            _Leg(plan.velocities_mps[0].copy(), t1_left),
            _Leg(plan.velocities_mps[3].copy(), float(plan.durations_s[3])),
        ]

    # -- the loop ---------------------------------------------------------------------------
    def run(self, on_step: Callable[[float], None] | None = None) -> MissionResult:
        """Fly the whole mission on the mission's own world (one drone, one car, one clock);
        `on_step(t_s)` after each step flown, t_s the mission time (a progress bar's)."""
        # The paper's initial data: `warmup_steps` samples, the last one taken now.  The reset
        # observation is one step older and is not learned from.
        obs = self.world.reset()
        # The UAS waits at its depot while the car drives the warm-up (a GUI world shows both).
        self.world.render(tuple(map(float, self.uas_config.start_m)), [])
        for _ in range(self.config.warmup_steps):
            obs = self.world.step()
            self._learn(obs)
        self.start(obs)
        while self.step():
            if on_step is not None:
                on_step(self._k * self.config.time_step_s)
            self.observe(self.world.step())
        return self.result()

    def start(self, obs: Observation) -> None:
        """Begin at the car's observation `obs` (the regression has learned up to it)."""
        self._st = _State(
            phase=Phase.DECIDING if self.planner.config.variant.uses_ocp else Phase.PURSUING,
            world_t0=obs.world_time_s,
        )
        self._obs, self._k, self._log = obs, 0, []

    @property
    def phase(self) -> Phase:
        """The loop's phase now (`Phase.DONE` once the mission has ended)."""
        assert self._st is not None, "start() the mission first"
        return self._st.phase

    @property
    def decision(self) -> Decision | None:
        """The decision once taken (proceed or abort), else None."""
        return self._st.decision if self._st is not None else None

    @property
    def last_plan(self) -> Plan | None:
        """The plan the last step made (None when it made none)."""
        return self._last_step_plan

    def step(self) -> bool:
        """Plan and fly the step [t, t + T_s] from the current observation, and record it.
        True while the mission goes on (then `observe` the car's next observation)."""
        st, obs, c = self._st, self._obs, self.config
        assert st is not None and obs is not None, "start() the mission first"
        ts = c.time_step_s
        t = self._k * ts
        car_prev = np.asarray(obs.car_xy_m, dtype=float)
        self._paper_var_m2 = math.nan  # set by a deciding step's plan
        if obs.route_version != self._route_version:
            self._route_changed(obs, t, st)
        plan, rho = self._plan(obs, t, st)
        # The phase the step is flown in: the one its planning ended in.
        phase, uas_prev, energy_prev = st.phase, self.uas.position_m.copy(), self.uas.energy_J
        self._flights[phase](plan, t, st)
        # The row is the state at the start of the step, when obs was taken and plan made,
        # and the phase the step was flown in.
        self._log.append(self._row(t, obs, plan, rho, phase.value, uas_prev, energy_prev))
        if c.end_when_scored:
            self._note_scored(t, plan, st)
        self._last_step_plan = plan
        self._render(plan, phase, st)
        self._k += 1  # the step [t, t + T_s] has been flown
        self._prev = (uas_prev, car_prev)
        if self.uas.depleted:
            st.go(Phase.DONE, "battery depleted", outcome="failure")
        elif st.phase is not Phase.DONE and self._k * ts >= c.max_duration_s - 1e-9:
            st.go(Phase.DONE, f"not landed within {c.max_duration_s:.0f} s", outcome="failure")
        elif c.end_when_scored and st.phase not in (Phase.DECIDING, Phase.DONE):
            if t >= st.scored_until_s:
                st.go(Phase.DONE, "cut: every deciding plan can be scored", outcome="cut")
        return st.phase is not Phase.DONE

    def _route_changed(self, obs: Observation, t: float, st: _State) -> None:
        """The car is on another route (`MissionConfig.reroute`): plan on it, or abort before
        the decision and give up after it.  Landing and aborting drones fly on."""
        self._route_version = obs.route_version
        if st.route_changed_s is None:
            st.route_changed_s = t
        if st.phase not in (Phase.DECIDING, Phase.COMMITTED, Phase.PURSUING):
            return
        if self.config.reroute == "replan" and st.phase is Phase.PURSUING:
            return  # pursuit reads the car on the world's path, the new route
        if self.config.reroute == "replan" and self.rerouter is not None:
            self.planner, self.profile = self.rerouter(obs, self.planner, self.profile)
            self.belief.on_route(self.world.path, self.profile)
            self._aim_theta_m = None
            st.hold = None
            return
        why = (
            f"route changed: the car took another route ahead at θ = {obs.theta_meas_m:.0f} m "
            + ("([mission] reroute = 'abort')" if self.rerouter is not None else "(no re-planner)")
        )
        if st.phase is Phase.PURSUING:
            st.abort(t, why, [])
        elif st.phase is Phase.DECIDING:
            legs = self._abort_legs(st.last_plan, st.flown_since_plan) if st.last_plan else []
            st.abort(t, why, legs)
        else:
            st.give_up(why)

    def _note_scored(self, t: float, plan: Plan | None, st: _State) -> None:
        """`end_when_scored`: how long the log must run for this step's plan to be scored,
        when it is a deciding plan or the decision's (its row is the log's last)."""
        deciding = st.decision_time is None or st.decision_time == t
        if deciding and plan is not None and plan.ok:
            row = self._log[-1]
            st.scored_until_s = max(st.scored_until_s, t + row.t1_s + row.t2_s)

    def _plan(self, obs: Observation, t: float, st: _State) -> tuple[Plan | None, float]:
        """This step's planning, by the phase it starts in: (the plan it made, ρ in J).  A
        decision to proceed goes on to the committed phase's planning in the same step."""
        plan, rho = None, math.nan
        if st.phase is Phase.DECIDING:
            plan, rho = self._deciding(obs, t, st)
        elif st.phase is Phase.PURSUING:
            self._pursuing(obs, t, st)
        if st.phase is Phase.COMMITTED:
            cplan = self._committed(obs, t, st)
            plan = plan or cplan
        return plan, rho

    def _render(self, plan: Plan | None, phase: Phase, st: _State) -> None:
        """Show the UAS and the plan it flies (the waiting point while it waits) in the GUI."""
        shown = plan if plan is not None and plan.ok else (st.commit_plan or st.last_plan)
        waypoints = [tuple(map(float, w)) for w in shown.waypoints_m] if shown else []
        waiting = None
        if phase is Phase.COMMITTED and st.hold is not None:  # the waiting point, then S_L
            waiting = tuple(map(float, st.hold.point_m))
            waypoints = [waiting, tuple(self.uas_config.landing_m)]
        uas_xy = (float(self.uas.position_m[0]), float(self.uas.position_m[1]))
        self.world.render(uas_xy, waypoints, waiting_m=waiting)

    def observe(self, obs: Observation) -> None:
        """The car's observation after the step just flown: learn from it (unless the belief
        is shared and learns outside) and check whether the UAS met the car."""
        st = self._st
        assert st is not None and self._prev is not None, "step() the mission first"
        self._obs = obs
        if self._owns_belief:
            self._learn(obs)
        uas_prev, car_prev = self._prev
        if st.phase in (Phase.COMMITTED, Phase.PURSUING) and obs.car_active:
            car_now = np.asarray(obs.car_xy_m, dtype=float)
            if (
                _closest_approach(uas_prev, self.uas.position_m, car_prev, car_now)
                <= self.config.capture_radius_m
            ):
                self._capture(car_now, self._k * self.config.time_step_s, st)

    def fly_home_step(self) -> bool:
        """After a mission whose time ran out away from S_A: fly one step towards S_A as fast
        as the energy left allows (a fleet's drone must land); True once there."""
        home = np.asarray(self.uas_config.abort_m, dtype=float)
        return self._fly_home(home, self.config.time_step_s)

    def result(self) -> MissionResult:
        """The summary and log of the mission so far (its outcome once `step` returned False)."""
        assert self._st is not None, "start() the mission first"
        return self._result(self._st, self._k * self.config.time_step_s, self._log)

    def risk_before_planning_J(self) -> tuple[float, ...] | None:
        """What this step's risk check will find, known before its plan is made: ρ (J) on the
        bound, and on the decision plans' own shape when there is one (the step logs the
        first, or the second when it decides).  None where ρ reads the plan (the robust
        variant's recourse, the same-times worst case, a measure that may read it) and where
        the step would not plan or finds no plan can exist (it then says why itself)."""
        st, obs = self._st, self._obs
        assert st is not None and obs is not None, "start() the mission first"
        planner = self.planner
        if (
            st.phase is not Phase.DECIDING
            or not obs.car_active
            or self.risk.worst_case != "flyable"
            or "recourse" in planner.problem.decision.names
        ):
            return None
        inputs = self._inputs(obs)
        if planner.out_of_reach(inputs) is not None:
            return None
        prediction = planner.prediction(inputs)
        shape = prediction.shape
        predictions = [prediction]
        if shape is not None and shape.decision is not None:
            predictions.append(replace(prediction, shape=shape.decision))
        cfg = planner.config
        rhos = []
        for pred in predictions:
            wc = flyable_worst_case(
                np.asarray(inputs.uas_xy_m, dtype=float),
                np.asarray(inputs.rendezvous_offset_m, dtype=float),
                pred,
                self.world.path,
                self.uas_config,
                planner.horizon_s(inputs),
                cfg.dwell_time_s,
                self.risk.confidence_z,
            )
            rho = plan_free_rho_J(wc, self.risk)
            if rho is None:
                return None
            rhos.append(rho)
        return tuple(rhos)

    # -- the phases: each reads the observation, updates the state, returns what it planned ----
    def _deciding(self, obs: Observation, t: float, st: _State) -> tuple[Plan | None, float]:
        """Algorithm 1's loop body: plan, assess the worst case, decide once t₁ ≤ ε (or the
        look-ahead fires)."""
        if not obs.car_active:
            legs = self._abort_legs(st.last_plan, st.flown_since_plan) if st.last_plan else []
            st.abort(t, f"car left the route ({obs.event}) before the decision", legs)
            return None, math.nan
        inputs = self._inputs(obs)
        plan = self.planner.solve(inputs)
        if not plan.ok:
            self._abort_unplanned(plan, inputs, t, st)
            return plan, math.nan
        st.last_plan, st.flown_since_plan = plan, 0.0
        self._aim_theta_m = plan.rendezvous_theta_m
        cfg = self.planner.config
        ctx = self._risk_inputs(plan, inputs)
        self._paper_var_m2 = float(ctx.prediction.paper_var_m2(plan.rendezvous_time_s)[0])
        assessed = assess(ctx, self.risk)
        energy_avail = self.uas.energy_above_reserve_J
        margin = energy_avail - assessed[0].mission_J  # what the worst case leaves (J)
        # With the waiting course, the committed-miss check keeps the way home: price it too.
        hold_margin = self._hold_margin_J(ctx, t)
        if hold_margin is not None:
            margin = min(margin, hold_margin)
        trigger = None
        if plan.decision_time_s <= cfg.decision_time_s:
            trigger = "t1"
        elif (
            self.risk.look_ahead
            and cfg.variant.decision_rule == "risk"
            and look_ahead_fires(margin, st.worst_margin_J)
        ):
            trigger = "look_ahead"  # the baselines decide at t₁ ≤ ε only
        st.worst_margin_J = margin
        if trigger is None:
            return plan, assessed[1]
        return plan, self._decide(ctx, assessed, trigger, hold_margin, t, st)

    def _abort_unplanned(self, plan: Plan, inputs: PlanInputs, t: float, st: _State) -> None:
        """No feasible plan this step: fly the last safe abort path (there is none before the
        first plan), saying whether the time limit is what left no plan."""
        why = f"planner: {plan.status}"
        if self.planner.horizon_s(inputs) < self.planner.config.horizon_s:
            why = (
                f"time limit: no plan meets the car and lands by {self._time_limit_text()} "
                f"({plan.status})"
            )
        if st.last_plan is not None:
            st.abort(
                t,
                f"{why}; flying the last safe abort path",
                self._abort_legs(st.last_plan, st.flown_since_plan),
            )
        else:
            st.abort(t, f"no rendezvous plan at the start: {plan.status}", [])

    def _decide(
        self,
        ctx: RiskInputs,
        assessed: tuple[WorstCase, float],
        trigger: str,
        hold_margin: float | None,
        t: float,
        st: _State,
    ) -> float:
        """Algorithm 1's decision, once `trigger` fired ("t1" or "look_ahead"): proceed or
        abort on the risk check (with the decision plans' own shape, where there is one);
        returns the ρ (J) the step logs."""
        rule = self.planner.config.variant.decision_rule
        at_decision = self._at_decision(ctx)
        if at_decision is not ctx:  # the decision plans' own residual shape: assess anew
            ctx, assessed = at_decision, assess(at_decision, self.risk)
        energy_avail = self.uas.energy_above_reserve_J
        decision = decide(ctx, self.risk, energy_avail, rule=rule, assessed=assessed)
        if decision.action == "proceed" and hold_margin is not None and hold_margin < 0:
            reason = (
                "no point to wait for the car leaves the flight home with the parcel, "
                "should it not come"
                + (f" (short by {-hold_margin:.0f} J)" if math.isfinite(hold_margin) else "")
            )
            decision = replace(decision, action="abort", reason=reason)
        if trigger == "look_ahead" and decision.action != "proceed":
            # The look-ahead is a chance to proceed while the worst case still fits, not a
            # reason to give up early: the abort path still holds, t₁ ≤ ε decides as before.
            return assessed[1]
        st.posterior_at_decision = self.regression.posterior
        st.decision_trigger = trigger
        if decision.action == "proceed":
            st.proceed(t, decision)
        else:
            st.abort(t, decision.reason, self._abort_legs(ctx.plan, 0.0), decision)
        return assessed[1]

    def _risk_inputs(self, plan: Plan, inputs: PlanInputs) -> RiskInputs:
        """What the risk check looks at for `plan`."""
        cfg = self.planner.config
        return RiskInputs(
            plan,
            self.planner.prediction(inputs),
            self.world.path,
            self.uas_config,
            self.planner.horizon_s(inputs),
            cfg.dwell_time_s,
        )

    def _at_decision(self, ctx: RiskInputs) -> RiskInputs:
        """`ctx` with the bound read from the decision plans' own residual shape; `ctx`
        itself when the shape has none."""
        shape = ctx.prediction.shape
        if shape is None or shape.decision is None:
            return ctx
        return replace(ctx, prediction=replace(ctx.prediction, shape=shape.decision))

    def _pursuing(self, obs: Observation, t: float, st: _State) -> None:
        if not obs.car_active:
            st.abort(t, f"car left the route ({obs.event}) before the rendezvous", [])
            return
        velocity, why = self._pursuit_command(obs, t)
        if velocity is None:
            st.abort(t, why, [])
        else:
            st.pursuit_velocity = velocity

    def _committed(self, obs: Observation, t: float, st: _State) -> Plan | None:
        """After proceeding: re-plan the rendezvous (t₁ = 0) every step until captured."""
        if not obs.car_active:
            st.give_up(f"car left the route ({obs.event}) before the rendezvous")
            return None
        if self.config.commit_course == "hold":
            self._hold(obs, t, st)
            return None
        plan = self.planner.solve(self._inputs(obs), committed=True)
        if plan.ok:
            st.commit_plan, st.commit_time = plan, t
            self._aim_theta_m = plan.rendezvous_theta_m
        elif (
            st.commit_plan is None
            or t - st.commit_time > st.commit_plan.meeting_leg_s + self.config.time_step_s
        ):
            # No new plan and the last one's rendezvous time has passed without a capture.
            st.give_up(f"rendezvous lost: {plan.status}")
            return plan
        # Every step, whatever the plan says: the flight home must still fit after it.
        short = self._home_after_step(self._commit_velocity(t, st), t)
        if short is not None:
            # A committed miss: one more step towards the car and the flight home would no
            # longer fit the battery (reserve included) or the time left; give up while it does.
            st.give_up(self._miss_reason(short))
        return plan

    def _hold_course(self, prediction: Prediction, offset_m: Any, t: float) -> HoldCourse | None:
        """The waiting course from here at t (s) on `prediction` (`core.hold`), keeping the
        way home where it can."""
        return hold_course(
            self.uas.position_m,
            prediction,
            self.risk.confidence_z,
            self.world.path,
            np.asarray(offset_m, dtype=float),
            self.uas_config,
            # the mission's time left, not the plan's t_max: the route may pass near home
            # later, and waiting there costs little (measured: with t_max, 11 fewer deliveries
            # at 3 kJ on the operating curves)
            max(self._time_left_s(t), self.config.time_step_s),
            self.config.time_step_s,
            self.uas.energy_J,
        )

    def _hold_margin_J(self, ctx: RiskInputs, t: float) -> float | None:
        """For a decision that prices the way home (the risk and robust rules, with the waiting
        course): the most energy a reachable waiting point leaves above the loaded flight
        home on arrival (J), should the car not come; None otherwise."""
        rule = self.planner.config.variant.decision_rule
        if self.config.commit_course != "hold" or rule == "nominal":
            return None
        course = self._hold_course(ctx.prediction, ctx.plan.rendezvous_offset_m, t)
        return -math.inf if course is None else course.home_margin_J

    def _hold(self, obs: Observation, t: float, st: _State) -> None:
        """After proceeding, the waiting course (`core.hold`): ahead of the bound's fast end,
        then hover until the car comes; the flight home must still fit after every step."""
        inputs = self._inputs(obs)
        course = self._hold_course(self.planner.prediction(inputs), inputs.rendezvous_offset_m, t)
        st.hold = course
        if course is None:
            st.give_up("rendezvous lost: no point of the bound can be reached within v_max")
            return
        self._aim_theta_m = course.theta_m
        short = self._home_after_step(course.velocity_mps, t)
        if short is not None:
            st.give_up(self._miss_reason(short))

    def _commit_velocity(self, t: float, st: _State) -> np.ndarray:
        """This step's velocity after proceeding: what is left of the latest commit plan's leg
        2, then hover at its rendezvous point (m/s)."""
        leg = st.commit_plan
        if leg is None or float(leg.durations_s[1]) - (t - st.commit_time) <= 0.0:
            return np.zeros(2)
        return np.asarray(leg.velocities_mps[1], dtype=float)

    def _home_after_step(self, velocity_mps: np.ndarray, t: float) -> str | None:
        """After one step at `velocity_mps`, could the UAS still reach S_A (at the most
        economical speed the time allows) before the mission's end less its reserve, without
        running the battery flat?  None if so, else what would run short: "time" or "energy"."""
        u, ts = self.uas_config, self.config.time_step_s
        after = self.uas.position_m + velocity_mps * ts
        home_m = float(np.hypot(*(np.asarray(u.abort_m) - after)))
        within_s = self._time_left_s(t) - ts
        if home_m > u.max_speed_mps * max(within_s, 0.0):
            return "time"
        step_J = float(
            segment_energy_J(
                velocity_mps @ velocity_mps, ts, self.uas.mass_kg, u.hover_coeff_W_per_kg
            )
        )
        home_J = least_leg_energy_J(
            home_m, self.uas.mass_kg, u.hover_coeff_W_per_kg, u.max_speed_mps, max(within_s, ts)
        )
        return None if self.uas.energy_J - step_J - home_J >= 0.0 else "energy"

    def _miss_reason(self, short: str) -> str:
        """Why a committed drone gives up, for what `_home_after_step` found short."""
        if short == "time":
            return (
                "time limit: the car has not come, and meeting it would leave too little time "
                f"to get home by {self._time_limit_text()}"
            )
        return "committed miss: meeting the car would leave too little energy to get home"

    def _fly_deciding(self, plan: Plan | None, t: float, st: _State) -> None:
        """Leg 1 of this step's plan for one step (a failed plan aborted before this)."""
        ts = self.config.time_step_s
        if plan is None or not plan.ok:
            return
        self.uas.fly(plan.velocities_mps[0], ts)
        st.flown_since_plan += ts
        # Persistent safety, checked on the state actually reached: the rest of the plan's
        # abort path (what is left of leg 1, then leg 4) still fits above the reserve.
        t1 = float(plan.durations_s[0])
        rest = plan.energies_J[0] * max(t1 - ts, 0.0) / t1 + plan.energies_J[3]
        if rest > self.uas.energy_above_reserve_J + 1e-6:
            st.safety_violations += 1

    def _fly_pursuing(self, plan: Plan | None, t: float, st: _State) -> None:
        self.uas.fly(st.pursuit_velocity, self.config.time_step_s)

    def _fly_committed(self, plan: Plan | None, t: float, st: _State) -> None:
        """The waiting course, or what is left of leg 2 of the latest feasible commit plan
        and then a hover at its point."""
        ts = self.config.time_step_s
        if st.hold is not None:
            self.uas.fly(st.hold.velocity_mps, ts)
        elif st.commit_plan is not None:
            leg = st.commit_plan
            left = max(float(leg.durations_s[1]) - (t - st.commit_time), 0.0)
            self._fly_legs([_Leg(leg.velocities_mps[1], left)], ts)

    def _fly_landing(self, plan: Plan | None, t: float, st: _State) -> None:
        """Leg 3 as the last commit plan flies it (a pursuit capture has none: as fast as the
        energy allows), not the whole battery spent on a faster flight."""
        leg3 = (
            float(np.hypot(*st.commit_plan.velocities_mps[2]))
            if st.commit_plan is not None
            else None
        )
        if st.hold is not None:  # the waiting course priced its landing economically
            leg3 = economical_speed_mps(self.uas_config.hover_coeff_W_per_kg, np.inf)
        # land by the mission's end less its reserve: this step and the rest (the
        # committed-miss check priced the flight home from the end of this step in the
        # time left less T_s)
        left = self._time_left_s(t)
        landing = np.asarray(self.uas_config.landing_m, dtype=float)
        if self._fly_home(landing, self.config.time_step_s, leg3, left):
            st.go(Phase.DONE, st.reason or "parcel delivered; landed at S_L", outcome="rendezvous")

    def _fly_aborting(self, plan: Plan | None, t: float, st: _State) -> None:
        """The planned abort path while it lasts, then (or without one) straight home."""
        ts = self.config.time_step_s
        home = np.asarray(self.uas_config.abort_m, dtype=float)
        if st.legs:
            self._fly_legs(st.legs, ts)
            arrived = not st.legs and bool(
                np.hypot(*(home - self.uas.position_m)) <= self.config.landing_tolerance_m
            )
        else:
            arrived = self._fly_home(home, ts, None, self._time_left_s(t))
        if arrived:
            st.go(Phase.DONE, outcome="abort")

    def _capture(self, car_xy_m: np.ndarray, t: float, st: _State) -> None:
        """The UAS met the car (within the capture radius): it drops the parcel and heads for S_L.

        The landing on the car itself is the low-level controller's job (paper §I); the UAS
        keeps the position it flew to, so no metre goes uncharged."""
        st.capture_time = t
        self.uas.carrying_parcel = False
        if st.phase is Phase.PURSUING:
            st.decision = Decision("proceed", math.nan, math.nan, "captured by pursuit")
            st.decision_time = t
        st.go(Phase.LANDING)

    def _result(self, st: _State, mission_time_s: float, log: list[StepRecord]) -> MissionResult:
        d = st.decision
        record = MissionSummary(
            outcome=st.outcome,
            decision=d.action if d else None,
            decision_time_s=st.decision_time,
            rho_at_decision_J=finite_or_none(d.rho_J) if d else None,
            worst_case_energy_J=finite_or_none(d.worst_case_energy_J) if d else None,
            energy_left_J=float(self.uas.energy_J),
            min_energy_J=float(self.uas.min_energy_J),
            final_position_m=(float(self.uas.position_m[0]), float(self.uas.position_m[1])),
            rendezvous_time_s=st.capture_time,
            mission_time_s=float(mission_time_s),
            reason=st.reason,
            safety_violations=st.safety_violations,
            world_time_offset_s=st.world_t0,
            confidence_z=self.risk.confidence_z,
            decision_trigger=st.decision_trigger,
            route_changed_s=st.route_changed_s,
            residual_shape=self.planner.shape.to_dict() if self.planner.shape else None,
        )
        posteriors = {"final": self.regression.posterior}
        if st.posterior_at_decision is not None:
            posteriors["decision"] = st.posterior_at_decision
        return MissionResult(record, log, self.samples, posteriors)

    def _row(
        self,
        t: float,
        obs: Observation,
        plan: Plan | None,
        rho: float,
        phase: str,
        uas_xy_m: np.ndarray,
        energy_J: float,
    ) -> StepRecord:
        nan = math.nan
        # the bound the risk check used at the planned rendezvous (mean ∓ z·sd, or shaped;
        # at the decision, with the decision plans' shape)
        shape = self.planner.shape
        st = self._st
        if shape is not None and st is not None and st.decision_time == t and plan is not None:
            shape = shape.for_decision
        lo, hi = confidence_bound_m(plan, self.risk.confidence_z, shape) if plan else (nan, nan)
        return StepRecord(
            time_s=t,
            world_time_s=obs.world_time_s,
            car_time_s=obs.car_time_s,
            phase=phase,
            uas_x_m=float(uas_xy_m[0]),
            uas_y_m=float(uas_xy_m[1]),
            energy_J=float(energy_J),
            car_theta_true_m=obs.theta_true_m,
            car_theta_meas_m=obs.theta_meas_m,
            car_theta_dot_meas_mps=obs.theta_dot_meas_mps,
            car_x_m=obs.car_xy_m[0],
            car_y_m=obs.car_xy_m[1],
            car_active=obs.car_active,
            pred_theta_mean_m=plan.rendezvous_theta_m if plan else nan,
            pred_theta_var_m2=plan.rendezvous_var_m2 if plan else nan,
            pred_theta_lo_m=lo,
            pred_theta_hi_m=hi,
            pred_theta_var_paper_m2=self._paper_var_m2 if plan is not None else nan,
            rho_J=rho,
            plan_ok=bool(plan.ok) if plan else False,
            solver_status=plan.status if plan else "",
            solve_time_ms=plan.solve_time_s * 1e3 if plan else nan,
            **_plan_columns(plan),
            route_version=obs.route_version,
        )


def _plan_columns(plan: Plan | None) -> dict[str, float]:
    """A log row's legs (t₁…t₄ in s, E₁…E₄ in J) and waypoints (m) of `plan` (NaN without)."""
    nan = math.nan
    if plan is not None:
        ts, es = plan.durations_s, plan.energies_J
        legs = dict(
            t1_s=float(ts[0]),
            E1_J=float(es[0]),
            t2_s=plan.meeting_leg_s,  # to the rendezvous, the wait at the point included
            E2_J=float(es[1]),
            t3_s=float(ts[2]),
            E3_J=float(es[2]),
            t4_s=float(ts[3]),
            E4_J=float(es[3]),
        )
    else:
        legs = dict.fromkeys(("t1_s", "E1_J", "t2_s", "E2_J", "t3_s", "E3_J", "t4_s", "E4_J"), nan)
    waypoints = {
        f"wp{i + 1}_{axis}_m": float(plan.waypoints_m[i][a]) if plan else nan
        for i in range(4)
        for a, axis in enumerate("xy")
    }
    return {**legs, **waypoints}


def _closest_approach(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> float:
    """Least distance (m) between two points moving linearly from *0 to *1 over one step."""
    d0 = a0 - b0
    dd = (a1 - a0) - (b1 - b0)
    denom = float(dd @ dd)
    s = 0.0 if denom < 1e-12 else float(np.clip(-(d0 @ dd) / denom, 0.0, 1.0))
    return float(np.hypot(*(d0 + s * dd)))
