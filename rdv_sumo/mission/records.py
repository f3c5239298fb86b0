"""The schemas of a mission's outputs, defined once: `MissionSummary` is summary.json and one
batch row, `StepRecord` is one row of log.parquet.  The CLI, the batch rows and the report read
the keys from here.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any, Literal

from rdv_sumo.worlds.registry import WORLDS

Outcome = Literal["rendezvous", "abort", "failure", "error", "cut"]


@dataclass(frozen=True)
class MissionSummary:
    """What one mission came to (s, J, m).  `world_report` is the world's own frozen record
    (its registry entry's `report` class); its fields join the summary's at the top level."""

    outcome: Outcome
    decision: str | None = None
    decision_time_s: float | None = None
    rho_at_decision_J: float | None = None
    worst_case_energy_J: float | None = None
    energy_left_J: float | None = None
    min_energy_J: float | None = None
    rendezvous_time_s: float | None = None
    mission_time_s: float | None = None
    reason: str = ""
    safety_violations: int | None = None
    world_time_offset_s: float | None = None
    scenario: str | None = None
    planner_kind: str | None = None
    seed: int | None = None
    final_position_m: tuple[float, float] | None = None
    confidence_z: float | None = None  # the bound the risk check used: mean ± z·sd
    decision_trigger: str | None = None  # "t1" (t₁ ≤ ε) or "look_ahead"
    route_changed_s: float | None = None  # when the mission first saw the car's route change
    # the calibrated model's residual quantiles (`ResidualShape.to_dict`): the bound and the
    # predictive CDF were read from them; absent for a Gaussian prediction
    residual_shape: dict[str, Any] | None = None
    world_report: Any = None

    def to_dict(self) -> dict[str, Any]:
        """The summary.json entries (NaN and inf become null when written)."""
        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "world_report"
            and not (f.name == "residual_shape" and self.residual_shape is None)
        }
        if out["final_position_m"] is not None:
            out["final_position_m"] = list(out["final_position_m"])
        if self.world_report is not None:
            out.update(dataclasses.asdict(self.world_report))
        return out


@dataclass(frozen=True)
class StepRecord:
    """One step of the loop: the state at its start (when the observation was taken and the
    plan made) and the phase the step was flown in.  NaN where there was no plan.  wp1…wp4 are
    the plan's waypoints (PNR, RDV, landing S_L, abort S_A) in world metres."""

    time_s: float
    world_time_s: float
    car_time_s: float
    phase: str
    uas_x_m: float
    uas_y_m: float
    energy_J: float
    car_theta_true_m: float
    car_theta_meas_m: float
    car_theta_dot_meas_mps: float
    car_x_m: float
    car_y_m: float
    car_active: bool
    pred_theta_mean_m: float
    pred_theta_var_m2: float
    pred_theta_lo_m: float  # the risk check's bound at the planned rendezvous (m)
    pred_theta_hi_m: float
    # the paper model's variance of the same forecast (c = 1, no process term; m²), so that
    # both models are scored on the same plans
    pred_theta_var_paper_m2: float
    rho_J: float
    plan_ok: bool
    solver_status: str
    solve_time_ms: float
    t1_s: float
    E1_J: float
    t2_s: float
    E2_J: float
    t3_s: float
    E3_J: float
    t4_s: float
    E4_J: float
    wp1_x_m: float
    wp1_y_m: float
    wp2_x_m: float
    wp2_y_m: float
    wp3_x_m: float
    wp3_y_m: float
    wp4_x_m: float
    wp4_y_m: float
    route_version: int = 0  # the car's route changes so far (its observation's)


def finite_or_none(x: float | None) -> float | None:
    """A float for the summary, None where it is missing or not finite."""
    return None if x is None or not math.isfinite(x) else float(x)


_ARROW = {float: "float64", int: "int64", str: "string", bool: "bool"}


def _column_type(hint: Any) -> str | None:
    """The batch column type of a field, None for one that goes to extra_json (lists)."""
    args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    if typing.get_origin(hint) is Literal or typing.get_origin(args[0]) is Literal:
        return "string"
    return _ARROW.get(args[0])


def record_columns(cls: type, skip: tuple[str, ...] = ()) -> list[tuple[str, str]]:
    """A record dataclass's scalar fields as (name, batch column type); lists and tables
    are left out (they go to a row's extra_json)."""
    hints = typing.get_type_hints(cls)
    cols = []
    for f in dataclasses.fields(cls):
        kind = _column_type(hints[f.name])
        if kind is not None and f.name not in skip:
            cols.append((f.name, kind))
    return cols


def summary_columns() -> tuple[tuple[str, str], ...]:
    """A batch row's summary columns with their types: the mission's scalar fields (the seed is
    a parameter column), then every registered world's report fields, each once."""
    cols = record_columns(MissionSummary, skip=("seed",))
    for entry in WORLDS.values():
        for col in record_columns(entry.report_class()):
            if col[0] not in {c for c, _ in cols}:
                cols.append(col)
    return tuple(cols)
