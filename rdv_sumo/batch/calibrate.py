"""Is the risk check's bound what it says?  Calibration of the predicted car position, measured
on run folders (summary.json + log.parquet, as `rdv-sumo run`, `batch --keep-logs` and
`calibrate` write them).

A forecast is one plan's prediction of θ_d at its planned rendezvous time T = t + t₁ + t₂
(t₂ to the rendezvous, a wait at the point included), with mean and sd from the log: Gaussian,
or shaped by the residual quantiles the run's summary.json names (`core.shape`; the plan at the
decision with the decision plans' shape, when the shape has one); the truth is
the car's true θ at T, interpolated in the log (a forecast whose T falls outside the log, or
where the car had left the route, is not scored).  Scored: every deciding-phase plan, and the
plan at the decision on its own.

- coverage of the central 50/90/95 % intervals, overall and by horizon tercile, with Wilson
  95 % intervals; the risk check's own bound (the log's pred_theta_lo/hi_m) besides;
- the PIT histogram (F(θ) in 10 bins: flat when calibrated);
- CRPS (`scoringrules`: exact for a Gaussian, from 99 quantiles for a shaped forecast), m, and
  the mean 95 % width, m; beside it the CRPS of the paper model's forecast of the same θ (the
  same mean, its variance ψᵀΣψ + Var θ₀ as the log's pred_theta_var_paper_m2 holds it): the
  two models scored on the same plans;
- for committed missions: how often the energy spent from the decision to the end stayed
  within the worst case predicted at the decision.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.batch.report import wilson_interval
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.errors import UserError

LEVELS = (0.5, 0.9, 0.95)
PIT_BINS = 10


class CalibrationError(UserError):
    """No run folder to read, or none with a scoreable plan."""


@dataclass(frozen=True)
class Forecasts:
    """The scored forecasts of a set of runs, one row each: run, horizon_s, mean_m, sd_m,
    lo_m, hi_m (the risk check's bound), truth_m, at_decision, u (the standardised residual),
    pit, crps_m, and in_50 / in_90 / in_95 (inside the central interval of that level)."""

    table: pd.DataFrame
    committed: pd.DataFrame  # per committed mission: spent_J, worst_case_J


def read_runs(folder: str | Path) -> Iterator[tuple[str, dict[str, Any], pd.DataFrame]]:
    """(name, summary, log) of every mission's run folder at or below `folder`: a run folder,
    a folder of run folders, a batch DIR with runs/ (`--keep-logs`), a fleet run's folder
    (its missions/) or a batch DIR of fleet runs.  A mission of a fleet is named
    <fleet folder>/<mission>."""
    root = Path(folder)
    if not root.is_dir():
        raise CalibrationError(
            f"{root} is not a folder; give a run folder, a folder of run "
            "folders, a fleet run's folder, or a batch DIR made with --keep-logs"
        )
    found = sorted(
        p.parent for p in root.rglob("log.parquet") if (p.parent / "summary.json").is_file()
    )
    if not found and (root / "rows").is_dir():  # a batch run without --keep-logs
        raise CalibrationError(
            f"{root} is a batch folder without its missions' logs (no {root / 'runs'}); "
            f"run the batch again with --keep-logs (`rdv-sumo batch SWEEP --out {root} "
            "--keep-logs`), which keeps each mission's run folder for calibrate"
        )
    if not found:
        raise CalibrationError(
            f"no run folder (summary.json with log.parquet) at or below {root}; give a run "
            "folder, a folder of run folders, a fleet run's folder, or a batch DIR made "
            "with --keep-logs"
        )
    for run in found:
        name = run.name if run.parent.name != "missions" else f"{run.parent.parent.name}/{run.name}"
        summary = json.loads((run / "summary.json").read_text())
        yield name, summary, pd.read_parquet(run / "log.parquet")


def decided_on_a_changed_route(summary: dict[str, Any]) -> bool:
    """The mission's car changed route before it decided, and it decided on the new route."""
    changed, decided = summary.get("route_changed_s"), summary.get("decision_time_s")
    return changed is not None and decided is not None and changed < decided


def forecasts_of_run(name: str, summary: dict[str, Any], log: pd.DataFrame) -> pd.DataFrame:
    """The scoreable forecasts of one run (see the module docstring)."""
    if log.empty or summary.get("outcome") == "error":
        return pd.DataFrame()
    t = log["time_s"].to_numpy(float)
    truth = log["car_theta_true_m"].to_numpy(float)
    active = log["car_active"].to_numpy(bool)
    decided_at = summary.get("decision_time_s")
    at_decision = (log["time_s"] == decided_at) if decided_at is not None else False
    chosen = log["plan_ok"].astype(bool) & ((log["phase"] == "deciding") | at_decision)
    rows = log[chosen]
    if rows.empty:
        return pd.DataFrame()
    horizon = rows["t1_s"].to_numpy(float) + rows["t2_s"].to_numpy(float)
    when = rows["time_s"].to_numpy(float) + horizon
    j = np.searchsorted(t, when)
    inside = (j > 0) & (j < len(t))
    jj = np.clip(j, 1, len(t) - 1)
    ok = inside & active[jj - 1] & active[jj]
    w = (when - t[jj - 1]) / np.maximum(t[jj] - t[jj - 1], 1e-12)
    true = truth[jj - 1] + w * (truth[jj] - truth[jj - 1])
    sd = np.sqrt(np.maximum(rows["pred_theta_var_m2"].to_numpy(float), 0.0))
    z = float(summary.get("confidence_z") or 1.96)
    mean = rows["pred_theta_mean_m"].to_numpy(float)
    lo = rows["pred_theta_lo_m"].to_numpy(float) if "pred_theta_lo_m" in rows else mean - z * sd
    hi = rows["pred_theta_hi_m"].to_numpy(float) if "pred_theta_hi_m" in rows else mean + z * sd
    out = pd.DataFrame(
        {
            "run": name,
            "time_s": rows["time_s"].to_numpy(float),
            "horizon_s": horizon,
            "mean_m": mean,
            "sd_m": sd,
            "lo_m": lo,
            "hi_m": hi,
            "truth_m": true,
            # the paper model's sd of the same forecast, where the log has it
            "sd_paper_m": np.sqrt(
                np.maximum(rows["pred_theta_var_paper_m2"].to_numpy(float), 0.0)
                if "pred_theta_var_paper_m2" in rows
                else np.full(len(rows), np.nan)
            ),
            "at_decision": np.asarray(
                at_decision[chosen] if decided_at is not None else np.zeros(len(rows), bool)
            ),
        }
    )
    out = out[ok & (sd > 0)].reset_index(drop=True)
    d = summary.get("residual_shape")
    shape = ResidualShape.from_dict(d) if d else None
    if shape is None or shape.decision is None:
        return _scored(out, shape)
    # the plan at the decision is read with the decision plans' own shape, as the risk check did
    dec = out["at_decision"].to_numpy(bool)
    parts = [p for p in (_scored(out[~dec], shape), _scored(out[dec], shape.decision)) if len(p)]
    if not parts:  # nothing of this run could be scored
        return pd.DataFrame()
    joined = pd.concat(parts)
    return joined.sort_values("time_s", kind="stable").reset_index(drop=True)


_CRPS_LEVELS = np.arange(1, 100) / 100.0  # the quantiles a shaped forecast's CRPS is read at


def _scored(f: pd.DataFrame, shape: ResidualShape | None) -> pd.DataFrame:
    """Adds u, the PIT, the CRPS and the interval indicators of each forecast."""
    import scoringrules  # the maintained implementations of the CRPS

    if f.empty:
        return f
    u = ((f["truth_m"] - f["mean_m"]) / f["sd_m"]).to_numpy()
    h = f["horizon_s"].to_numpy()
    truth, mean, sd = (f[k].to_numpy() for k in ("truth_m", "mean_m", "sd_m"))
    f = f.assign(u=u)
    paper_sd = f["sd_paper_m"].to_numpy(float) if "sd_paper_m" in f else np.full(len(f), np.nan)
    # the paper model's forecast of the same θ: the same mean, its own Gaussian sd
    scoreable = np.isfinite(paper_sd) & (paper_sd > 0)
    f["crps_paper_m"] = np.where(
        scoreable,
        scoringrules.crps_normal(truth, mean, np.where(scoreable, paper_sd, 1.0)),
        np.nan,
    )
    if shape is None:
        f["pit"] = [NormalDist().cdf(x) for x in u]
        f["crps_m"] = scoringrules.crps_normal(truth, mean, sd)
        for level in LEVELS:
            f[f"in_{round(level * 100)}"] = np.abs(u) <= NormalDist().inv_cdf(0.5 + level / 2)
        return f
    f["pit"] = shape.cdf(u, h)
    q = np.stack([shape.quantile(a, h) for a in _CRPS_LEVELS], axis=-1)
    f["crps_m"] = scoringrules.crps_quantile(truth, mean[:, None] + sd[:, None] * q, _CRPS_LEVELS)
    for level in LEVELS:
        lo, hi = shape.quantile(0.5 - level / 2, h), shape.quantile(0.5 + level / 2, h)
        f[f"in_{round(level * 100)}"] = (lo <= u) & (u <= hi)
    return f


def committed_energy(name: str, summary: dict[str, Any], log: pd.DataFrame) -> dict | None:
    """Energy spent from the decision to the end against the worst case predicted then (J),
    for a mission that proceeded and flew to its end (not `cut`); None otherwise."""
    if summary.get("decision") != "proceed" or summary.get("worst_case_energy_J") is None:
        return None
    if summary.get("outcome") == "cut":  # its flight after the forecasts was not simulated
        return None
    at = log[log["time_s"] == summary.get("decision_time_s")]
    if at.empty or summary.get("energy_left_J") is None:
        return None
    spent = float(at["energy_J"].iloc[0]) - float(summary["energy_left_J"])
    return {
        "run": name,
        "spent_J": spent,
        "worst_case_J": float(summary["worst_case_energy_J"]),
        "outcome": summary.get("outcome"),
    }


def collect(runs: Iterable[tuple[str, dict[str, Any], pd.DataFrame]]) -> Forecasts:
    tables, committed = [], []
    for name, summary, log in runs:
        tables.append(forecasts_of_run(name, summary, log))
        if (c := committed_energy(name, summary, log)) is not None:
            committed.append(c)
    table = (
        pd.concat([t for t in tables if not t.empty], ignore_index=True)
        if any(not t.empty for t in tables)
        else pd.DataFrame()
    )
    if table.empty:
        raise CalibrationError(
            "no scoreable plan in these runs (a plan is scored when the log "
            "holds the car's true position at its rendezvous time)"
        )
    return Forecasts(table, pd.DataFrame(committed))


def _coverage(inside: np.ndarray) -> dict[str, float]:
    k, n = int(inside.sum()), int(inside.size)
    lo, hi = wilson_interval(k, n)
    return {"coverage": k / n if n else math.nan, "n": n, "wilson_lo": lo, "wilson_hi": hi}


def scores(f: pd.DataFrame) -> dict[str, Any]:
    """Coverage per level (and of the risk check's bound), PIT histogram, CRPS, widths."""
    out: dict[str, Any] = {"forecasts": int(len(f))}
    for level in LEVELS:
        key = round(level * 100)
        out[f"coverage_{key}"] = _coverage(f[f"in_{key}"].to_numpy(bool))
    out["coverage_risk_bound"] = _coverage(
        ((f["lo_m"] <= f["truth_m"]) & (f["truth_m"] <= f["hi_m"])).to_numpy()
    )
    hist = np.histogram(f["pit"].to_numpy(float), bins=PIT_BINS, range=(0.0, 1.0))[0]
    out["pit_histogram"] = [int(h) for h in hist]
    out["pit_ratio_min"] = float(hist.min() / (len(f) / PIT_BINS))
    out["pit_ratio_max"] = float(hist.max() / (len(f) / PIT_BINS))
    out["crps_m"] = float(np.mean(f["crps_m"].to_numpy(float)))
    # the paper model's CRPS on the same forecasts (same plans, same mean), where logged
    paper = f["crps_paper_m"].to_numpy(float) if "crps_paper_m" in f else np.array([np.nan])
    out["crps_paper_same_forecasts_m"] = (
        float(np.mean(paper)) if np.all(np.isfinite(paper)) and paper.size else None
    )
    out["width_95_m"] = float(np.mean(f["hi_m"] - f["lo_m"]))
    return out


def calibration_report(fc: Forecasts) -> dict[str, Any]:
    """Scores of every deciding-phase plan (overall and by horizon tercile) and of the plans
    at the decision; the energy check of committed missions."""
    f = fc.table
    report: dict[str, Any] = {"runs": int(f["run"].nunique()), "all_plans": scores(f)}
    edges = np.quantile(f["horizon_s"], [0.0, 1 / 3, 2 / 3, 1.0])
    terciles = []
    for k in range(3):
        sel = (f["horizon_s"] >= edges[k]) & (
            (f["horizon_s"] <= edges[k + 1]) if k == 2 else (f["horizon_s"] < edges[k + 1])
        )
        if sel.any():
            terciles.append({"horizon_s": [float(edges[k]), float(edges[k + 1])], **scores(f[sel])})
    report["by_horizon_tercile"] = terciles
    dec = f[f["at_decision"]]
    report["at_decision"] = scores(dec) if len(dec) else None
    c = fc.committed
    if len(c):
        within = (c["spent_J"] <= c["worst_case_J"] + 1e-6).to_numpy()
        report["committed_energy_within_worst_case"] = _coverage(within)
    else:
        report["committed_energy_within_worst_case"] = None
    return report


def format_report(r: dict[str, Any]) -> str:
    """The report as text, one block per set of plans."""

    def line(name: str, s: dict[str, Any] | None) -> list[str]:
        if not s:
            return [f"{name:22s} none"]
        cov = "  ".join(
            f"{lv}%: {s[f'coverage_{lv}']['coverage']:.3f} "
            f"[{s[f'coverage_{lv}']['wilson_lo']:.3f}, {s[f'coverage_{lv}']['wilson_hi']:.3f}]"
            for lv in (50, 90, 95)
        )
        p = s.get("crps_paper_same_forecasts_m")
        paper = f" (paper model on the same forecasts {p:.2f} m)" if p is not None else ""
        return [
            f"{name:22s} n = {s['forecasts']}  {cov}",
            f"{'':22s} risk bound {s['coverage_risk_bound']['coverage']:.3f}, CRPS "
            f"{s['crps_m']:.2f} m{paper}, 95 % width {s['width_95_m']:.1f} m, PIT bins "
            f"{s['pit_ratio_min']:.2f}–{s['pit_ratio_max']:.2f}× uniform",
        ]

    out = [f"calibration over {r['runs']} runs"]
    out += line("deciding-phase plans", r["all_plans"])
    for t in r["by_horizon_tercile"]:
        out += line(f"  T in {t['horizon_s'][0]:.0f}–{t['horizon_s'][1]:.0f} s", t)
    out += line("at the decision", r["at_decision"])
    c = r["committed_energy_within_worst_case"]
    if c:
        out.append(
            f"committed missions     energy spent within the predicted worst case in "
            f"{c['coverage']:.3f} of {c['n']} [{c['wilson_lo']:.3f}, {c['wilson_hi']:.3f}]"
        )
    return "\n".join(out)


def fit_shape(fc: Forecasts, bins: int = 6, decision_bins: int = 2) -> ResidualShape:
    """The residual shape of these forecasts (split conformal: fit it on runs whose seeds no
    evaluation uses): quantiles of u = (θ − mean)/sd of every scored plan, in `bins` horizon
    bins, and of the plans at the decision on their own, in `decision_bins` (none when
    there are fewer than 20 per bin)."""
    f = fc.table
    shape = ResidualShape.fit(f["u"].to_numpy(float), f["horizon_s"].to_numpy(float), bins)
    dec = f[f["at_decision"]]
    if len(dec) < 20 * decision_bins:
        return shape
    return replace(
        shape,
        decision=ResidualShape.fit(
            dec["u"].to_numpy(float), dec["horizon_s"].to_numpy(float), decision_bins
        ),
    )


def shape_toml(shape: ResidualShape, network: str) -> str:
    """The network's `shape` table, as `networks/registry.toml` holds it."""
    d = shape.to_dict()

    def floats(xs: Iterable[float]) -> str:
        return "[" + ", ".join(f"{x:g}" for x in xs) + "]"

    def table(name: str, d: dict[str, Any]) -> list[str]:
        rows = ",\n    ".join(floats(row) for row in d["quantiles"])
        return [
            f"[{name}]",
            f"samples = {d['samples']}",
            f"horizon_s = {floats(d['horizon_s'])}",
            f"levels = {floats(d['levels'])}",
            f"quantiles = [\n    {rows},\n]",
        ]

    lines = table(f"{network}.shape", d)
    if "decision" in d:
        lines += table(f"{network}.shape.decision", d["decision"])
    return "\n".join(lines)
