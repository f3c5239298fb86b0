"""`rdv-sumo report DIR`: outcome rates of a batch, per group, and the reference planner
against each alternative.

    rdv-sumo report DIR [--by KEY ...] [--reference KEY=VALUE | none] [--out DIR2] [--no-figures]

Reads DIR/rows (the batch's Parquet rows) and DIR/sweep.json.  Groups are the sweep's
parameters except the seed that take more than one value (or --by).  For each group it prints
the success (rendezvous), abort and failure rates over the missions that ran, with Wilson 95 %
intervals, the number of errors, the decision time (median and quartiles), ρ at the decision
(median), the energy left at the end (median) and the lowest battery energy of any mission.

With a reference (default planner.kind=risk_aware when the sweep varies the planner) a second
table compares it with each other value of that key within every stratum of the other group
keys: differences of the rates in percentage points (reference − alternative) with Newcombe's
95 % interval, and, over the seeds both ran, how often only one of the two delivered.

Writes into DIR/report (or --out): report.txt (the printed text), groups.csv, comparison.csv,
rates_by_<key>.png (the rates against each grouping key) and rho_at_decision.png (ρ at the
decision against the outcome, with the risk threshold).

This module is the statistics, the tables and the data of each figure (`rates_data`,
`rho_data`); `rdv_sumo.viz.report` draws the figures from that data in the shared style.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.batch.rows import read_rows
from rdv_sumo.errors import UserError
from rdv_sumo.outputs import atomic_path, canonical_json, write_figure


class ReportError(UserError):
    """The batch folder cannot be reported as asked (no rows, an unknown column)."""


OUTCOMES = ("rendezvous", "abort", "failure")
LABELS = {"rendezvous": "success", "abort": "abort", "failure": "failure"}
DEFAULT_REFERENCE = ("planner.kind", "risk_aware")
Z95 = 1.959963984540054
_MISSING = "(base)"  # a case that does not set the key keeps the base scenario's value


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion k/n (NaNs when n = 0)."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def newcombe_interval(
    k1: int, n1: int, k2: int, n2: int, z: float = Z95
) -> tuple[float, float, float]:
    """p₁ − p₂ and its 95 % interval by Newcombe's hybrid score method (his method 10)."""
    if n1 <= 0 or n2 <= 0:
        return math.nan, math.nan, math.nan
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return d, max(-1.0, lo), min(1.0, hi)


# ----------------------------------------------------------------------------------------------
# Loading and grouping
# ----------------------------------------------------------------------------------------------


def load_results(out_dir: str | Path) -> tuple[pd.DataFrame, dict[str, Any] | None]:
    """The rows of a batch directory and its sweep.json (None when there is none).

    With a sweep.json only the rows of its tasks are returned (rows of an earlier definition of
    the sweep stay on disk but are left out)."""

    out = Path(out_dir)
    meta = None
    if (out / "sweep.json").is_file():
        meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    ids = [t["task_id"] for t in meta["tasks"]] if meta else None
    return read_rows(out, ids), meta


def _is_missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value)) or value is pd.NA


def _value_order(rows: pd.DataFrame, meta: dict[str, Any] | None, key: str) -> list[Any]:
    """The key's values in the order the sweep lists them (else the order of the rows)."""
    order: list[Any] = []
    source = (
        [t["params"].get(key) for t in meta["tasks"]]
        if meta and key != "seed"
        else list(rows[key])
        if key in rows
        else []
    )
    for v in source:
        v = _normalise(v)
        if v not in order:
            order.append(v)
    for v in rows[key] if key in rows else []:
        v = _normalise(v)
        if v not in order:
            order.append(v)
    return order


def _normalise(value: Any) -> Any:
    """Row values and sweep.json values in one form (lists and tables as JSON text)."""
    if _is_missing(value):
        return None
    if isinstance(value, (list, dict)):
        return canonical_json(value)  # the rows' own form, so values match their groups
    if isinstance(value, np.generic):
        return value.item()
    return value


def default_group_keys(rows: pd.DataFrame, meta: dict[str, Any] | None) -> list[str]:
    """The swept parameters (not the seed) that take more than one value in the rows."""
    if meta:
        candidates = [k for k in meta.get("parameters", {}) if k != "seed"]
    else:
        candidates = ["scenario", "planner_kind"]
    return [
        k for k in candidates if k in rows and rows[k].map(_normalise).nunique(dropna=False) > 1
    ]


def _labels(rows: pd.DataFrame, key: str) -> dict[Any, str]:
    """How a key's values are shown: base files by their stem (unless two share one)."""
    values = [v for v in rows[key].map(_normalise).unique()]
    if key == "base":
        stems = {v: Path(str(v)).stem for v in values if v is not None}
        if len(set(stems.values())) == len(stems):
            return {v: stems.get(v, _MISSING) for v in values}
    return {v: _fmt_value(v) for v in values}


def _fmt_value(v: Any) -> str:
    if v is None:
        return _MISSING
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


@dataclass
class Groups:
    keys: list[str]
    frames: list[tuple[tuple[Any, ...], pd.DataFrame]]  # (key values, rows), in sweep order


def split_groups(
    rows: pd.DataFrame, by: Sequence[str], meta: dict[str, Any] | None = None
) -> Groups:
    by = list(by)
    if not by:
        return Groups([], [((), rows)])
    keyed = rows.assign(**{f"__k{i}": rows[k].map(_normalise) for i, k in enumerate(by)})
    cols = [f"__k{i}" for i in range(len(by))]
    orders = [_value_order(rows, meta, k) for k in by]
    frames = []
    for values, sub in keyed.groupby(cols, dropna=False, sort=False):
        values = tuple(
            None if _is_missing(v) else v
            for v in (values if isinstance(values, tuple) else (values,))
        )
        frames.append((values, sub.drop(columns=cols)))
    frames.sort(key=lambda f: tuple(o.index(v) if v in o else len(o) for o, v in zip(orders, f[0])))
    return Groups(by, frames)


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------


def _outcome_counts(sub: pd.DataFrame) -> tuple[dict[str, int], int, int]:
    outcome = sub["outcome"].fillna("error") if "outcome" in sub else pd.Series(dtype=object)
    errors = int((outcome == "error").sum())
    valid = int(len(sub) - errors)
    return {o: int((outcome == o).sum()) for o in OUTCOMES}, valid, errors


def _col(sub: pd.DataFrame, name: str) -> pd.Series:
    if name not in sub:
        return pd.Series(dtype=float)
    return pd.to_numeric(sub[name], errors="coerce").dropna()


def group_table(
    rows: pd.DataFrame, by: Sequence[str], meta: dict[str, Any] | None = None
) -> pd.DataFrame:
    """One line per group: counts, rates with Wilson 95 % intervals, timings, energies."""
    records = []
    for values, sub in split_groups(rows, by, meta).frames:
        counts, valid, errors = _outcome_counts(sub)
        rec: dict[str, Any] = dict(zip(by, values))
        rec.update(n=len(sub), ran=valid, errors=errors)
        for o in OUTCOMES:
            lo, hi = wilson_interval(counts[o], valid)
            label = LABELS[o]
            rec[f"{label}_k"] = counts[o]
            rec[f"{label}_rate"] = counts[o] / valid if valid else math.nan
            rec[f"{label}_lo"], rec[f"{label}_hi"] = lo, hi
        ok = sub[sub["outcome"].fillna("error") != "error"] if "outcome" in sub else sub
        t = _col(ok, "decision_time_s")
        rec["decided"] = len(t)
        rec["decision_time_median_s"] = float(t.median()) if len(t) else math.nan
        rec["decision_time_q25_s"] = float(t.quantile(0.25)) if len(t) else math.nan
        rec["decision_time_q75_s"] = float(t.quantile(0.75)) if len(t) else math.nan
        rho = _col(ok, "rho_at_decision_J")
        rec["rho_median_J"] = float(rho.median()) if len(rho) else math.nan
        e_left = _col(ok, "energy_left_J")
        rec["energy_left_median_J"] = float(e_left.median()) if len(e_left) else math.nan
        e_min = _col(ok, "min_energy_J")
        rec["energy_min_J"] = float(e_min.min()) if len(e_min) else math.nan
        records.append(rec)
    return pd.DataFrame.from_records(records)


def comparison_table(
    rows: pd.DataFrame,
    key: str,
    reference: Any,
    strata: Sequence[str],
    meta: dict[str, Any] | None = None,
    pair_on: str = "seed",
) -> pd.DataFrame:
    """`key` = `reference` against every other value of `key`, within each stratum."""
    records = []
    ref_norm = _normalise(reference)
    for values, sub in split_groups(rows, list(strata), meta).frames:
        k = sub[key].map(_normalise)
        ref = sub[k == ref_norm]
        if ref.empty:
            continue
        ref_counts, ref_valid, _ = _outcome_counts(ref)
        for alt_value in _value_order(sub, meta, key):
            if alt_value == ref_norm or alt_value not in set(k):
                continue
            alt = sub[k == alt_value]
            alt_counts, alt_valid, _ = _outcome_counts(alt)
            rec: dict[str, Any] = dict(zip(strata, values))
            rec.update(
                {
                    "reference": ref_norm,
                    "alternative": alt_value,
                    "n_reference": ref_valid,
                    "n_alternative": alt_valid,
                }
            )
            for o in OUTCOMES:
                d, lo, hi = newcombe_interval(ref_counts[o], ref_valid, alt_counts[o], alt_valid)
                label = LABELS[o]
                rec[f"{label}_reference"] = ref_counts[o] / ref_valid if ref_valid else math.nan
                rec[f"{label}_alternative"] = alt_counts[o] / alt_valid if alt_valid else math.nan
                rec[f"{label}_diff"], rec[f"{label}_diff_lo"], rec[f"{label}_diff_hi"] = d, lo, hi
            pairs = _pairs(ref, alt, pair_on)
            rec["pairs"] = len(pairs)
            rec["only_reference_succeeds"] = int((pairs["ok_ref"] & ~pairs["ok_alt"]).sum())
            rec["only_alternative_succeeds"] = int((~pairs["ok_ref"] & pairs["ok_alt"]).sum())
            rec["only_reference_fails"] = int((pairs["fail_ref"] & ~pairs["fail_alt"]).sum())
            rec["only_alternative_fails"] = int((~pairs["fail_ref"] & pairs["fail_alt"]).sum())
            records.append(rec)
    return pd.DataFrame.from_records(records)


def _pairs(ref: pd.DataFrame, alt: pd.DataFrame, on: str) -> pd.DataFrame:
    def side(frame: pd.DataFrame) -> pd.DataFrame:
        outcome = frame["outcome"].fillna("error")
        frame = frame[outcome != "error"]
        return pd.DataFrame(
            {
                on: frame[on].values,
                "ok": (frame["outcome"] == "rendezvous").values,
                "fail": (frame["outcome"] == "failure").values,
            }
        )

    if on not in ref or on not in alt:
        return pd.DataFrame(columns=[on, "ok_ref", "fail_ref", "ok_alt", "fail_alt"], dtype=bool)
    a, b = side(ref), side(alt)
    # several rows per seed (other swept keys outside the strata) pair in order
    a["_i"], b["_i"] = a.groupby(on).cumcount(), b.groupby(on).cumcount()
    return a.merge(b, on=[on, "_i"], suffixes=("_ref", "_alt"))


# ----------------------------------------------------------------------------------------------
# Text
# ----------------------------------------------------------------------------------------------


def _render(header: list[str], lines: list[list[str]], right: set[int]) -> str:
    widths = [
        max(len(h), *(len(r[i]) for r in lines)) if lines else len(h) for i, h in enumerate(header)
    ]

    def fmt(cells: list[str]) -> str:
        return "  ".join(
            c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))
        ).rstrip()

    return "\n".join([fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in lines])


def _pct(x: float) -> str:
    return "—" if _is_missing(x) else f"{100 * x:.0f}"


def _rate_cell(k: int, n: int, lo: float, hi: float) -> str:
    if n == 0:
        return "—"
    return f"{k}/{n} {_pct(k / n)}% [{_pct(lo)}–{_pct(hi)}]"


def _num(x: float, digits: int = 0) -> str:
    return "—" if _is_missing(x) else f"{x:,.{digits}f}"


def format_groups(table: pd.DataFrame, by: Sequence[str], labels: dict[str, dict[Any, str]]) -> str:
    header = [
        *by,
        "n",
        "success",
        "abort",
        "failure",
        "errors",
        "decision t (s)",
        "ρ (J)",
        "E left (J)",
        "E min (J)",
    ]
    lines = []
    for r in table.to_dict("records"):
        cells = [labels[k].get(r[k], _fmt_value(r[k])) for k in by]
        cells.append(str(r["n"]))
        for o in OUTCOMES:
            lab = LABELS[o]
            cells.append(_rate_cell(r[f"{lab}_k"], r["ran"], r[f"{lab}_lo"], r[f"{lab}_hi"]))
        cells.append(str(r["errors"]))
        if r["decided"]:
            cells.append(
                f"{_num(r['decision_time_median_s'], 1)} "
                f"({_num(r['decision_time_q25_s'], 1)}–{_num(r['decision_time_q75_s'], 1)})"
            )
        else:
            cells.append("—")
        cells += [_num(r["rho_median_J"]), _num(r["energy_left_median_J"]), _num(r["energy_min_J"])]
        lines.append(cells)
    n = len(by)
    return _render(header, lines, right=set(range(n, n + 9)) - {n + 1, n + 2, n + 3})


def _diff_cell(d: float, lo: float, hi: float) -> str:
    if _is_missing(d):
        return "—"
    return f"{100 * d:+.0f} [{100 * lo:+.0f}, {100 * hi:+.0f}]"


def format_comparison(
    table: pd.DataFrame, strata: Sequence[str], labels: dict[str, dict[Any, str]], key: str
) -> str:
    header = [
        *strata,
        f"{key} vs",
        "n",
        "Δ success (pp)",
        "Δ abort (pp)",
        "Δ failure (pp)",
        "delivered: only ref / only alt",
        "failed: only ref / only alt",
    ]
    lines = []
    for r in table.to_dict("records"):
        cells = [labels[k].get(r[k], _fmt_value(r[k])) for k in strata]
        cells.append(labels[key].get(r["alternative"], _fmt_value(r["alternative"])))
        cells.append(f"{r['n_reference']}/{r['n_alternative']}")
        for o in OUTCOMES:
            lab = LABELS[o]
            cells.append(_diff_cell(r[f"{lab}_diff"], r[f"{lab}_diff_lo"], r[f"{lab}_diff_hi"]))
        cells.append(
            f"{r['only_reference_succeeds']} / {r['only_alternative_succeeds']}  of {r['pairs']}"
        )
        cells.append(f"{r['only_reference_fails']} / {r['only_alternative_fails']}")
        lines.append(cells)
    return _render(header, lines, right=set())


# ----------------------------------------------------------------------------------------------
# Figure data (drawn by rdv_sumo.viz.report: the numbers here, the look there)
# ----------------------------------------------------------------------------------------------


def _facet_key(by: Sequence[str], exclude: str, rows: pd.DataFrame) -> str | None:
    candidates = [
        k for k in by if k != exclude and rows[k].map(_normalise).nunique(dropna=False) <= 6
    ]
    if "base" in candidates:
        return "base"
    return candidates[0] if candidates else None


def _facets(
    rows: pd.DataFrame,
    facet: str | None,
    labels: dict[str, dict[Any, str]],
    meta: dict[str, Any] | None,
) -> list[tuple[str, pd.DataFrame]]:
    """(panel title, rows) per value of the facet key, in sweep order; one untitled panel
    without a facet key."""
    frames = split_groups(rows, [facet] if facet else [], meta).frames
    return [
        (f"{facet} = {labels[facet].get(v[0], _fmt_value(v[0]))}" if facet else "", sub)
        for v, sub in frames
    ]


def rates_data(
    rows: pd.DataFrame,
    key: str,
    by: Sequence[str],
    labels: dict[str, dict[Any, str]],
    meta: dict[str, Any] | None = None,
) -> pd.DataFrame:
    """The rates figure against one key: a line per panel (a value of the facet key), value of
    `key` and outcome, in drawing order, with the rate and its Wilson 95 % interval (NaN where
    no mission of the value ran)."""
    facet = _facet_key(by, key, rows)
    order = _value_order(rows, meta, key)
    records = []
    for panel, sub in _facets(rows, facet, labels, meta):
        values = sub[key].map(_normalise)
        for v in [v for v in order if v in set(values)]:
            counts, valid, _ = _outcome_counts(sub[values == v])
            for o in OUTCOMES:
                lo, hi = wilson_interval(counts[o], valid)
                records.append(
                    {
                        "panel": panel,
                        "value": labels[key].get(v, _fmt_value(v)),
                        "outcome": o,
                        "outcome_label": LABELS[o],
                        "ran": valid,
                        "rate": counts[o] / valid if valid else math.nan,
                        "lo": lo,
                        "hi": hi,
                    }
                )
    return pd.DataFrame.from_records(
        records, columns=["panel", "value", "outcome", "outcome_label", "ran", "rate", "lo", "hi"]
    )


def _task_value(meta: dict[str, Any] | None, task: dict[str, Any], dotted: str) -> Any:
    """A scenario value of one task (base table + overrides), or None."""
    if not meta:
        return None
    if dotted in task.get("overrides", {}):
        return task["overrides"][dotted]
    node: Any = meta.get("bases", {}).get(task["params"].get("base"), {}).get("data", {})
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


@dataclass(frozen=True)
class RhoData:
    """The ρ-at-decision figure.  points: one line per mission that decided (panel, series,
    outcome, rho_J), in drawing order; panels: one line per panel (panel, threshold_J: the risk
    threshold where one value holds for the panel's missions, else NaN); series: the values of
    the colour key, in legend order (one unnamed series without a colour key)."""

    points: pd.DataFrame
    panels: pd.DataFrame
    series: tuple[str, ...]
    outcomes: tuple[str, ...] = OUTCOMES


def rho_data(
    rows: pd.DataFrame,
    by: Sequence[str],
    color_key: str | None,
    labels: dict[str, dict[Any, str]],
    meta: dict[str, Any] | None = None,
) -> RhoData:
    """ρ at the decision against the outcome; a series per value of `color_key`, a panel per
    value of the facet key."""
    facet = _facet_key(by, color_key or "", rows)
    colours = _value_order(rows, meta, color_key) if color_key else [None]
    series = tuple(labels[color_key].get(v, _fmt_value(v)) if color_key else "" for v in colours)
    thresholds = {}
    if meta:
        for t in meta["tasks"]:
            thresholds[t["task_id"]] = _task_value(meta, t, "risk.max_risk_J")
    points, panels = [], []
    for panel, sub in _facets(rows, facet, labels, meta):
        sub = sub[sub["outcome"].isin(OUTCOMES)]
        for label, cv in zip(series, colours):
            part = sub if color_key is None else sub[sub[color_key].map(_normalise) == cv]
            rho = pd.to_numeric(part["rho_at_decision_J"], errors="coerce")
            ok = rho.notna()
            for outcome, value in zip(part["outcome"][ok], rho[ok]):
                points.append(
                    {"panel": panel, "series": label, "outcome": outcome, "rho_J": float(value)}
                )
        values = {thresholds.get(t) for t in sub["task_id"]} - {None} if "task_id" in sub else set()
        panels.append(
            {"panel": panel, "threshold_J": float(values.pop()) if len(values) == 1 else math.nan}
        )
    return RhoData(
        pd.DataFrame.from_records(points, columns=["panel", "series", "outcome", "rho_J"]),
        pd.DataFrame.from_records(panels, columns=["panel", "threshold_J"]),
        series,
    )


# ----------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------


@dataclass
class Report:
    text: str
    groups: pd.DataFrame
    comparison: pd.DataFrame | None
    files: list[Path] = field(default_factory=list)


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", key).strip("_") or "key"


def parse_reference(text: str | None) -> tuple[str, Any] | None:
    """ "planner.kind=risk_aware" -> ("planner.kind", "risk_aware"); numbers are parsed."""
    from rdv_sumo.mission.scenario import parse_assignment

    if text is None:
        return None
    key, value = parse_assignment(text, flag="--reference")
    return key.strip(), value


BUDGET_KEY = "uas.initial_energy_J"
SAFETY = ("delivered", "committed_miss", "battery_failure")
SAFETY_LABELS = {
    "delivered": "deliveries",
    "committed_miss": "committed misses",
    "battery_failure": "battery failures",
}


def safety_outcome(row: pd.Series) -> str | None:
    """delivered (rendezvous); committed_miss (proceeded, then gave up and landed: outcome
    abort after a proceed); battery_failure (energy below zero or not landed by the end);
    None for a plain abort or an error."""
    if row["outcome"] == "rendezvous":
        return "delivered"
    if row["outcome"] == "failure":
        return "battery_failure"
    if row["outcome"] == "abort" and row.get("decision") == "proceed":
        return "committed_miss"
    return None


def operating_curve_data(
    rows: pd.DataFrame, by: Sequence[str], labels: dict[str, dict[Any, str]]
) -> pd.DataFrame:
    """Per panel (the base scenario) and planner setting (every other swept key but the
    budget), per initial energy: missions run, deliveries, committed misses and battery
    failures (counts), for the operating curves."""
    ok = rows[rows["outcome"] != "error"]
    series_keys = [k for k in by if k not in (BUDGET_KEY, "base")]
    panel_key = "base" if "base" in by else None
    kind = ok.apply(safety_outcome, axis=1)
    records = []
    group_keys = [k for k in (panel_key, *series_keys, BUDGET_KEY) if k]
    for values, sub in ok.groupby(
        [ok[k].map(_normalise) for k in group_keys], dropna=False, sort=True
    ):
        values = values if isinstance(values, tuple) else (values,)
        named = dict(zip(group_keys, values, strict=True))
        series = (
            ", ".join(labels.get(k, {}).get(named[k], _fmt_value(named[k])) for k in series_keys)
            or "all"
        )
        rec = {
            "panel": labels.get("base", {}).get(named.get("base"), named.get("base", "")),
            "series": series,
            "budget_J": float(named[BUDGET_KEY]),
            "ran": len(sub),
        }
        for k in SAFETY:
            rec[k] = int((kind.loc[sub.index] == k).sum())
        records.append(rec)
    return pd.DataFrame(records)


def format_operating_curves(data: pd.DataFrame) -> str:
    """One line per panel, series and budget: deliveries, committed misses, battery failures,
    and the committed misses pooled over budgets with their Wilson interval."""
    lines = [
        "operating curves (counts of missions run): budget J, delivered, committed "
        "misses, battery failures"
    ]
    for (panel, series), sub in data.groupby(["panel", "series"], sort=False):
        cells = "  ".join(
            f"{r.budget_J:.0f}: {r.delivered}/{r.committed_miss}/{r.battery_failure} of {r.ran}"
            for r in sub.itertuples()
        )
        n, misses = int(sub["ran"].sum()), int(sub["committed_miss"].sum())
        lo, hi = wilson_interval(misses, n)
        lines.append(
            f"{panel} | {series}: {cells}  — misses pooled {misses}/{n} "
            f"[{lo:.3f}, {hi:.3f}], battery failures {int(sub['battery_failure'].sum())}"
        )
    return "\n".join(lines)


def changed_before_decision(rows: pd.DataFrame) -> pd.Series:
    """Per row: did the car's route change before the mission decided (or without a
    decision)?  False where the rows predate route changes."""
    if "route_changed_s" not in rows:
        return pd.Series(False, index=rows.index)
    changed = pd.to_numeric(rows["route_changed_s"], errors="coerce")
    decided = pd.to_numeric(rows.get("decision_time_s"), errors="coerce")
    return changed.notna() & (decided.isna() | (changed <= decided))


def route_change_table(
    rows: pd.DataFrame, by: Sequence[str], meta: dict[str, Any] | None = None
) -> pd.DataFrame:
    """Per group, over the seeds whose car changed route before the decision in any group
    (so that a case without the change is read on the same seeds): missions, how many of
    them changed route before the decision here, deliveries, committed misses and battery
    failures, with Wilson intervals.  Empty when no route changed."""
    ok = rows[rows["outcome"].fillna("error") != "error"]
    early = changed_before_decision(ok)
    if not early.any():
        return pd.DataFrame()
    seeds = set(ok.loc[early, "seed"])
    on = ok[ok["seed"].isin(seeds)]
    kind = on.apply(safety_outcome, axis=1)
    records = []
    for values, sub in split_groups(on, [k for k in by if k != "seed"], meta).frames:
        rec: dict[str, Any] = dict(zip([k for k in by if k != "seed"], values))
        rec.update(n=len(sub), changed=int(early.loc[sub.index].sum()))
        for name in SAFETY:
            k = int((kind.loc[sub.index] == name).sum())
            rec[f"{name}_k"] = k
            rec[f"{name}_lo"], rec[f"{name}_hi"] = wilson_interval(k, len(sub))
        records.append(rec)
    return pd.DataFrame.from_records(records)


def format_route_changes(
    table: pd.DataFrame, by: Sequence[str], labels: dict[str, dict[Any, str]]
) -> str:
    by = [k for k in by if k != "seed"]
    header = [*by, "seeds", "changed", "delivered", "committed misses", "battery failures"]
    lines = []
    for r in table.to_dict("records"):
        cells = [labels[k].get(r[k], _fmt_value(r[k])) for k in by]
        cells += [str(r["n"]), str(r["changed"])]
        for name in SAFETY:
            cells.append(_rate_cell(r[f"{name}_k"], r["n"], r[f"{name}_lo"], r[f"{name}_hi"]))
        lines.append(cells)
    title = (
        "route changes: the seeds whose car changed route before the decision in some "
        "group, every group on them (changed: how many changed before the decision there)"
    )
    return title + "\n" + _render(header, lines, right=set(range(len(by), len(by) + 2)))


def build_report(
    out_dir: str | Path,
    by: Sequence[str] | None = None,
    reference: tuple[str, Any] | None | str = "default",
    figures: bool = True,
    report_dir: str | Path | None = None,
) -> Report:
    """Tables (and figures) of a batch directory; writes them to report_dir (DIR/report)."""

    out = Path(out_dir)
    rows, meta = load_results(out)
    if rows.empty:
        raise ReportError(
            f"no result rows in {out / 'rows'}; run `rdv-sumo batch SWEEP.toml --out {out}` first"
        )
    keys = list(by) if by else default_group_keys(rows, meta)
    missing = [k for k in keys if k not in rows]
    if missing:
        raise ReportError(
            f"--by {missing[0]!r} is not a column of the rows; columns are "
            f"{', '.join(c for c in rows.columns)}"
        )
    labels = {k: _labels(rows, k) for k in {*keys, *rows.columns} if k in rows}
    if "deliveries_per_hour" in rows:  # a sweep of fleet runs
        return _fleet_report(out, rows, keys, labels, meta, report_dir)

    if reference == "default":
        key, value = DEFAULT_REFERENCE
        reference = (
            (key, value) if key in keys and value in set(rows[key].map(_normalise)) else None
        )
    comparison = None
    total = len(meta["tasks"]) if meta else len(rows)
    title = meta["name"] if meta else out.name
    parts = [f"{title}: {len(rows)} of {total} missions in {out}"]
    parts.append(
        "rates over the missions that ran (errors apart), 95 % Wilson intervals; "
        "decision time: median (quartiles); ρ, E left: medians; E min: the lowest "
        "battery energy of any mission"
    )
    groups = group_table(rows, keys, meta)
    parts.append(format_groups(groups, keys, labels))
    if reference is not None:
        rkey, rvalue = reference
        if rkey not in rows:
            raise ReportError(
                f"--reference key {rkey!r} is not a column of the rows; columns are "
                f"{', '.join(c for c in rows.columns)}"
            )
        strata = [k for k in keys if k != rkey]
        comparison = comparison_table(rows, rkey, rvalue, strata, meta)
        if not comparison.empty:
            ref_label = labels[rkey].get(_normalise(rvalue), _fmt_value(rvalue))
            parts.append(
                f"{rkey} = {ref_label} against each alternative: differences "
                f"{ref_label} − alternative in percentage points [Newcombe 95 %]; "
                "n = missions run (reference/alternative); same-seed pairs: "
                "how often only one of the two delivered / failed"
            )
            parts.append(format_comparison(comparison, strata, labels, rkey))
    changes = route_change_table(rows, keys, meta)
    if not changes.empty:
        parts.append(format_route_changes(changes, keys, labels))
    curves = None
    if BUDGET_KEY in keys:
        curves = operating_curve_data(rows, keys, labels)
        parts.append(format_operating_curves(curves))
    text = "\n\n".join(parts) + "\n"

    rdir = Path(report_dir) if report_dir else out / "report"
    rdir.mkdir(parents=True, exist_ok=True)
    files = []
    with atomic_path(rdir / "report.txt") as tmp:
        tmp.write_text(text, encoding="utf-8")
    files.append(rdir / "report.txt")
    with atomic_path(rdir / "groups.csv") as tmp:
        groups.to_csv(tmp, index=False)
    files.append(rdir / "groups.csv")
    if comparison is not None and not comparison.empty:
        with atomic_path(rdir / "comparison.csv") as tmp:
            comparison.to_csv(tmp, index=False)
        files.append(rdir / "comparison.csv")
    if not changes.empty:
        with atomic_path(rdir / "route_changes.csv") as tmp:
            changes.to_csv(tmp, index=False)
        files.append(rdir / "route_changes.csv")
    if figures:
        from rdv_sumo.viz.report import rates_figure, rho_figure  # matplotlib only when drawn

        figs: dict[str, Any] = {}
        for key in keys or []:
            data = rates_data(rows, key, keys, labels, meta)
            figs[f"rates_by_{_safe_name(key)}.png"] = rates_figure(data, key)
        if not keys:
            everything = rows.assign(all="all")
            data = rates_data(everything, "all", [], {**labels, "all": {"all": "all"}}, meta)
            figs["rates.png"] = rates_figure(data, "all")
        color = reference[0] if reference is not None else (keys[0] if keys else None)
        rho = rho_data(rows, keys, color, labels, meta)
        figs["rho_at_decision.png"] = rho_figure(rho.points, rho.panels, rho.series, rho.outcomes)
        if curves is not None:
            from rdv_sumo.viz.report import operating_curve_figure

            figs["operating_curves.png"] = operating_curve_figure(curves)
        for name, fig in figs.items():
            write_figure(rdir / name, fig)
            files.append(rdir / name)
    return Report(text, groups, comparison, files)


def fleet_group_table(
    rows: pd.DataFrame, keys: Sequence[str], meta: dict[str, Any] | None
) -> pd.DataFrame:
    """Per group of fleet runs: runs, errors, orders and what became of them (sums), the
    deliveries per hour (mean and its 95 % t interval over the runs), the energy per delivery
    (mean, J), the most missions at once, the battery failures and the mission errors (sums;
    the errors are NaN where a run's row predates their count)."""
    from scipy import stats  # the t quantile

    out = []
    for values, sub in split_groups(rows, keys, meta).frames:
        ran = sub[sub["outcome"] == "done"]
        rate = ran["deliveries_per_hour"].to_numpy(float)
        n = rate.size
        half = (
            float(stats.t.ppf(0.975, n - 1) * rate.std(ddof=1) / np.sqrt(n)) if n > 1 else math.nan
        )
        row = dict(zip(keys, values, strict=True))
        row.update(
            runs=n,
            errors=int(len(sub) - n),
            **{
                k: int(ran[k].sum())
                for k in ("orders", "delivered", "aborted", "missed", "failed", "open")
            },
            deliveries_per_hour=float(rate.mean()) if n else math.nan,
            deliveries_per_hour_lo=float(rate.mean() - half) if n > 1 else math.nan,
            deliveries_per_hour_hi=float(rate.mean() + half) if n > 1 else math.nan,
            energy_per_delivery_J=float(ran["energy_per_delivery_J"].mean()) if n else math.nan,
            concurrent_missions_max=int(ran["concurrent_missions_max"].max()) if n else 0,
            battery_failures=int(ran["battery_failures"].sum()),
            mission_errors=_fleet_mission_errors(ran),
        )
        out.append(row)
    return pd.DataFrame(out)


def _fleet_mission_errors(ran: pd.DataFrame) -> float:
    """The runs' missions that raised; NaN when a row has no count (written before fleets
    counted them apart: they were battery failures then)."""
    if "mission_errors" not in ran or ran["mission_errors"].isna().any():
        return math.nan
    return int(ran["mission_errors"].sum())


def _fleet_report(
    out: Path,
    rows: pd.DataFrame,
    keys: list[str],
    labels: dict[str, dict[Any, str]],
    meta: dict[str, Any] | None,
    report_dir: str | Path | None,
) -> Report:
    """The report of a sweep of fleet runs: one line per group (`fleet_group_table`)."""
    table = fleet_group_table(rows, keys, meta)
    total = len(meta["tasks"]) if meta else len(rows)
    title = meta["name"] if meta else out.name
    header = [
        *keys,
        "runs",
        "orders",
        "delivered",
        "aborted",
        "missed",
        "failed",
        "open",
        "deliveries/h [95 %]",
        "J/delivery",
        "at once",
        "battery failures",
        "mission errors",
    ]
    lines = []
    for r in table.to_dict("records"):  # (iterrows would make every count a float)
        rate = _num(r["deliveries_per_hour"])
        if np.isfinite(r["deliveries_per_hour_lo"]):
            rate += f" [{_num(r['deliveries_per_hour_lo'])}, {_num(r['deliveries_per_hour_hi'])}]"
        lines.append(
            [labels[k].get(_normalise(r[k]), _fmt_value(r[k])) for k in keys]
            + [str(r["runs"]) + (f" ({r['errors']} errors)" if r["errors"] else "")]
            + [str(r[k]) for k in ("orders", "delivered", "aborted", "missed", "failed", "open")]
            + [
                rate,
                _num(r["energy_per_delivery_J"]),
                str(r["concurrent_missions_max"]),
                str(r["battery_failures"]),
                _num(r["mission_errors"]),
            ]
        )
    text = (
        "\n\n".join(
            [
                f"{title}: {len(rows)} of {total} fleet runs in {out}",
                "orders: sums over the runs; deliveries per hour: mean over the runs [95 % t "
                "interval]; J/delivery: mean; at once: the most missions flown at once in any "
                "run; mission errors: missions that raised (defects, not battery failures)",
                _render(header, lines, set(range(len(keys), len(header)))),
            ]
        )
        + "\n"
    )
    rdir = Path(report_dir) if report_dir else out / "report"
    rdir.mkdir(parents=True, exist_ok=True)
    with atomic_path(rdir / "report.txt") as tmp:
        tmp.write_text(text, encoding="utf-8")
    with atomic_path(rdir / "groups.csv") as tmp:
        table.to_csv(tmp, index=False)
    return Report(text, table, None, [rdir / "report.txt", rdir / "groups.csv"])
