"""A run folder as the figures, the animation and the export read it.

Only the folder's files are used (the mission code only for the file names): ``summary.json``, ``log.parquet`` (one row
per step, with the plan's waypoints ``wp1_x_m`` … ``wp4_y_m``), ``scenario.json`` (the scenario
as flown, with a ``resolved`` table naming the network file) and ``route.parquet`` (the car's
route polyline: ``theta_m``, ``x_m``, ``y_m``); `rdv_sumo.mission.run_files` writes the last two.
`RunData.from_memory` builds the same view from a mission result before anything is written.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.errors import UserError
from rdv_sumo.mission.run_files import ROUTE_FILE, RUN_FILES, SCENARIO_FILE

Z95 = 1.959963984540054  # the band θ_mean ± 1.96 σ holds 95 % of a Gaussian
WAYPOINT_COLUMNS = tuple(f"wp{i}_{a}_m" for i in range(1, 5) for a in ("x", "y"))
REQUIRED_FILES = ("summary.json", "log.parquet", *RUN_FILES)


class RunFolderError(UserError):
    """A run folder lacks what is asked of it; the message says what and how to fix it."""


def not_a_run_folder(d: Path) -> str:
    """What to say of a folder that holds none of a run folder's files."""
    expected = ", ".join(REQUIRED_FILES)
    if (d / "rows").is_dir():  # a batch folder: its missions' folders are under runs/
        return (
            f"{d} is a batch folder, not a run folder; give one of its missions' folders, "
            f"{d / 'runs'}/NAME (made by `rdv-sumo batch --keep-logs`)"
        )
    return (
        f"{d} is not a run folder (it has none of {expected}); give the --out folder of "
        "`rdv-sumo run` or `rdv-sumo fleet`"
    )


@dataclass
class RunData:
    summary: dict[str, Any]
    log: pd.DataFrame
    scenario: dict[str, Any]
    route: pd.DataFrame
    run_dir: Path | None = None
    _cache: dict[str, Any] = field(default_factory=dict, repr=False)

    # --- construction ----------------------------------------------------------------------

    @classmethod
    def load(cls, run_dir: str | Path) -> RunData:
        d = Path(run_dir)
        if not d.is_dir():
            raise RunFolderError(
                f"run folder {d} does not exist; give the --out folder of `rdv-sumo run`"
            )
        missing = [n for n in REQUIRED_FILES if not (d / n).is_file()]
        if len(missing) == len(REQUIRED_FILES):
            raise RunFolderError(not_a_run_folder(d))
        if missing:
            raise RunFolderError(
                f"run folder {d} has no {', '.join(missing)}; re-run the "
                "mission with this version of `rdv-sumo run`"
            )
        try:
            summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
            scenario = json.loads((d / SCENARIO_FILE).read_text(encoding="utf-8"))
            log = pd.read_parquet(d / "log.parquet")
            route = pd.read_parquet(d / ROUTE_FILE)
        except (OSError, ValueError) as exc:  # JSON and Parquet errors are ValueErrors
            reason = " ".join(str(exc).split())
            raise RunFolderError(
                f"cannot read run folder {d}: {reason}; re-run the mission into it"
            ) from None
        return cls._checked(summary, log, scenario, route, d)

    @classmethod
    def from_memory(
        cls, summary: dict[str, Any], log: list[Any] | pd.DataFrame, run_files: dict[str, Any]
    ) -> RunData:
        """From a mission result before anything is written: its summary, its log (StepRecords
        or a frame) and its run_files (the files by name, `rdv_sumo.mission.run_files`)."""
        frame = log if isinstance(log, pd.DataFrame) else pd.DataFrame(log)
        route = run_files[ROUTE_FILE]
        route = route if isinstance(route, pd.DataFrame) else pd.DataFrame(route)
        return cls._checked(summary, frame, run_files[SCENARIO_FILE], route, None)

    @classmethod
    def _checked(
        cls,
        summary: dict[str, Any],
        log: pd.DataFrame,
        scenario: dict[str, Any],
        route: pd.DataFrame,
        run_dir: Path | None,
    ) -> RunData:
        where = run_dir or "the run"
        if log.empty:
            raise RunFolderError(f"{where}: log.parquet has no rows (the mission did not fly)")
        for name, frame, cols in (
            ("route.parquet", route, ("theta_m", "x_m", "y_m")),
            (
                "log.parquet",
                log,
                ("time_s", "phase", "uas_x_m", "uas_y_m", "car_x_m", "car_y_m", "energy_J"),
            ),
        ):
            lacking = [c for c in cols if c not in frame.columns]
            if lacking:
                raise RunFolderError(
                    f"{where}: {name} has no column {lacking[0]!r}; re-run the "
                    "mission with this version of `rdv-sumo run`"
                )
        if len(route) < 2:
            raise RunFolderError(f"{where}: route.parquet needs at least two points")
        return cls(
            summary,
            log.reset_index(drop=True),
            scenario,
            route.sort_values("theta_m").reset_index(drop=True),
            run_dir,
        )

    # --- the world -------------------------------------------------------------------------

    @property
    def world(self) -> str:
        return str(self.scenario.get("world", "sumo" if "network" in self.summary else "synthetic"))

    @property
    def title(self) -> str:
        s = self.summary
        return (
            f"{s.get('scenario', self.scenario.get('name', '?'))} · seed {s.get('seed')} · "
            f"{s.get('planner_kind', self.scenario.get('planner', {}).get('kind', ''))}"
        )

    def network_file(self, override: str | Path | None = None) -> Path | None:
        """The SUMO network file (None on the synthetic road)."""
        if override is not None:
            p = Path(override).expanduser()
        elif self.world != "sumo":
            return None
        else:
            name = self.scenario.get("resolved", {}).get("network_file")
            if not name:
                raise RunFolderError(
                    f"{self.run_dir or 'the run'}: scenario.json names no "
                    "network file; pass it with --net FILE"
                )
            p = Path(name)
        if not p.is_file():
            raise RunFolderError(
                f"network file {p} does not exist (the run folder may come from "
                "another machine); pass it with --net FILE"
            )
        return p

    # --- the route -------------------------------------------------------------------------

    @property
    def route_theta(self) -> np.ndarray:
        return self.route["theta_m"].to_numpy(float)

    @property
    def route_xy(self) -> np.ndarray:
        return self.route[["x_m", "y_m"]].to_numpy(float)

    def route_position(self, theta_m: np.ndarray | float) -> np.ndarray:
        """p(θ) on the stored polyline (linear between points), shape (..., 2)."""
        th, xy = self.route_theta, self.route_xy
        t = np.asarray(theta_m, dtype=float)
        return np.stack([np.interp(t, th, xy[:, 0]), np.interp(t, th, xy[:, 1])], axis=-1)

    def route_stretch(self, theta_lo_m: float, theta_hi_m: float) -> np.ndarray:
        """The polyline of the route between two θ, clipped to the route, shape (n, 2)."""
        th = self.route_theta
        lo, hi = sorted((float(theta_lo_m), float(theta_hi_m)))
        lo, hi = max(lo, th[0]), min(hi, th[-1])
        if hi < lo:
            return np.empty((0, 2))
        inner = th[(th > lo) & (th < hi)]
        return self.route_position(np.concatenate([[lo], inner, [hi]]))

    # --- the UAS ---------------------------------------------------------------------------

    def uas_point(self, key: str) -> np.ndarray | None:
        """start_m (the depot), landing_m (S_L) or abort_m (S_A) in network metres."""
        v = self.scenario.get("uas", {}).get(key)
        return None if v is None else np.asarray(v, dtype=float)

    @property
    def initial_energy_J(self) -> float:
        u = self.scenario.get("uas", {})
        return float(u.get("initial_energy_J", self.log["energy_J"].iloc[0]))

    @property
    def reserve_energy_J(self) -> float:
        return float(self.scenario.get("uas", {}).get("reserve_energy_J", 0.0))

    @property
    def max_risk_J(self) -> float:
        return float(self.scenario.get("risk", {}).get("max_risk_J", math.nan))

    # --- the log ---------------------------------------------------------------------------

    @property
    def times(self) -> np.ndarray:
        return self.log["time_s"].to_numpy(float)

    @property
    def uas_xy(self) -> np.ndarray:
        return self.log[["uas_x_m", "uas_y_m"]].to_numpy(float)

    @property
    def car_xy(self) -> np.ndarray:
        return self.log[["car_x_m", "car_y_m"]].to_numpy(float)

    @property
    def car_active(self) -> np.ndarray:
        if "car_active" in self.log:
            return self.log["car_active"].to_numpy(bool)
        return np.ones(len(self.log), dtype=bool)

    @property
    def phases(self) -> np.ndarray:
        return self.log["phase"].astype(str).to_numpy()

    @property
    def has_waypoints(self) -> bool:
        return all(c in self.log.columns for c in WAYPOINT_COLUMNS)

    def _plan_ok(self) -> np.ndarray:
        ok = (
            self.log["plan_ok"].to_numpy(bool)
            if "plan_ok" in self.log
            else np.zeros(len(self.log), bool)
        )
        return ok

    def waypoints(self) -> np.ndarray:
        """The current plan's waypoints at each step, (n, 4, 2): the last feasible plan made at
        or before the step (NaN before the first one, or without waypoint columns)."""
        if "waypoints" not in self._cache:
            n = len(self.log)
            if not self.has_waypoints:
                wp = np.full((n, 4, 2), np.nan)
            else:
                wp = self.log[list(WAYPOINT_COLUMNS)].to_numpy(float).reshape(n, 4, 2)
                wp = _ffill(np.where(self._plan_ok()[:, None, None], wp, np.nan))
            self._cache["waypoints"] = wp
        return self._cache["waypoints"]

    def bands(self) -> np.ndarray:
        """The current plan's 95 % band of the car's position at the rendezvous, (n, 2) as
        (θ_lo, θ_hi) in m, carried forward like `waypoints` (NaN without a plan)."""
        if "bands" not in self._cache:
            n = len(self.log)
            if "pred_theta_mean_m" not in self.log:
                band = np.full((n, 2), np.nan)
            else:
                mean = self.log["pred_theta_mean_m"].to_numpy(float)
                sd = np.sqrt(np.maximum(self.log["pred_theta_var_m2"].to_numpy(float), 0.0))
                band = np.stack([mean - Z95 * sd, mean + Z95 * sd], axis=1)
                band = _ffill(np.where(self._plan_ok()[:, None], band, np.nan))
            self._cache["bands"] = band
        return self._cache["bands"]

    def _row_at(self, time_s: Any) -> int | None:
        if time_s is None or not math.isfinite(float(time_s)):
            return None
        t = self.times
        i = int(np.argmin(np.abs(t - float(time_s))))
        return i if abs(t[i] - float(time_s)) <= 1e-6 + 0.5 * _step(t) else None

    @property
    def decision_index(self) -> int | None:
        """The log row of the decision (None when there was none)."""
        return self._row_at(self.summary.get("decision_time_s"))

    def decision_band(self) -> tuple[float, float] | None:
        """θ_mean ± 1.96 σ (m) of the plan at the decision, from its log row."""
        i = self.decision_index
        if i is None:
            return None
        lo, hi = self.bands()[i]
        return None if not (math.isfinite(lo) and math.isfinite(hi)) else (float(lo), float(hi))

    def decision_waypoints(self) -> np.ndarray | None:
        """The four waypoints (4, 2) of the plan at the decision (its last feasible plan)."""
        i = self.decision_index
        if i is None:
            return None
        wp = self.waypoints()[i]
        return None if np.isnan(wp).any() else wp

    def capture_xy(self) -> np.ndarray | None:
        """Where the UAS met the car (its position at the capture), or None."""
        i = self._row_at(self.summary.get("rendezvous_time_s"))
        if i is None:
            return None
        return self.uas_xy[i]


def _step(t: np.ndarray) -> float:
    return float(np.median(np.diff(t))) if len(t) > 1 else 1.0


def _ffill(a: np.ndarray) -> np.ndarray:
    """Carry the last row without NaN forward over rows with NaN (along axis 0)."""
    flat = a.reshape(len(a), -1)
    good = ~np.isnan(flat).any(axis=1)
    idx = np.where(good, np.arange(len(a)), -1)
    idx = np.maximum.accumulate(idx)
    out = np.full_like(flat, np.nan)
    has = idx >= 0
    out[has] = flat[idx[has]]
    return out.reshape(a.shape)
