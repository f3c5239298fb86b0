"""The figures of `rdv-sumo report`, in the shared style, drawn from data frames that
`rdv_sumo.batch.report` computes (`rates_data`, `rho_data`): this module knows no batch, no
sweep and no statistics, only what to draw.

- `rates_figure`: success / abort / failure rates with their 95 % intervals against one key,
  a panel per value of the facet key;
- `rho_figure`: ρ at the decision against the outcome, a colour per series, a panel per value
  of the facet key, the risk threshold dashed where one value holds for the panel.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.viz import style


def _panels(ncols: int, width: float, height: float, sharey: bool = True) -> tuple[Any, Any]:
    fig = style.figure(width * ncols, height, layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False, sharey=sharey)[0]
    return fig, axes


def _in_order(column: pd.Series) -> list[Any]:
    return list(dict.fromkeys(column))


def _legend(fig: Any, axes: Sequence[Any], order: Sequence[str] = ()) -> None:
    """One legend above the panels, each label once, `order` first."""
    found: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            found.setdefault(label, handle)
    seen = {k: found[k] for k in order if k in found}
    seen.update({k: v for k, v in found.items() if k not in seen})
    if seen:
        fig.legend(
            list(seen.values()),
            list(seen),
            loc="outside upper center",
            ncols=min(len(seen), 6),
            fontsize=style.SMALL_SIZE + 0.5,
            frameon=False,
        )


def rates_figure(data: pd.DataFrame, key: str) -> Any:
    """`data`: one line per panel, value and outcome in drawing order (columns panel, value,
    outcome, outcome_label, rate, lo, hi; rate NaN where nothing ran); `key`: the x label."""
    panels = _in_order(data["panel"]) or [""]
    fig, axes = _panels(
        len(panels), width=max(4.2, 0.9 * data["value"].nunique() + 1.5), height=3.4
    )
    outcomes = _in_order(data["outcome"])
    width = 0.26
    for ax, panel in zip(axes, panels):
        sub = data[data["panel"] == panel]
        present = _in_order(sub["value"])
        x = np.arange(len(present))
        for j, outcome in enumerate(outcomes):
            part = sub[sub["outcome"] == outcome].set_index("value").reindex(present)
            rate = part["rate"].to_numpy(float)
            low = np.nan_to_num(np.maximum(rate - part["lo"].to_numpy(float), 0.0))
            high = np.nan_to_num(np.maximum(part["hi"].to_numpy(float) - rate, 0.0))
            ax.bar(
                x + (j - (len(outcomes) - 1) / 2) * width,
                rate,
                width,
                color=style.OUTCOME_COLORS.get(outcome, "k"),
                label=str(part["outcome_label"].dropna().iloc[0]) if len(part) else outcome,
                yerr=[low, high],
                capsize=2,
                error_kw={"lw": 0.8},
            )
        ax.set_xticks(
            x,
            present,
            rotation=30 if len(present) > 3 else 0,
            ha="right" if len(present) > 3 else "center",
        )
        ax.set_ylim(0, 1.05)
        ax.set_xlabel(key)
        if panel:
            ax.set_title(panel)
        style.style_axes(ax, axis="y")
    axes[0].set_ylabel("rate (95 % Wilson interval)")
    _legend(fig, axes)
    return fig


def rho_figure(
    points: pd.DataFrame,
    panels: pd.DataFrame,
    series: Sequence[str],
    outcomes: Sequence[str],
) -> Any:
    """`points`: one line per mission (panel, series, outcome, rho_J) in drawing order;
    `panels`: one line per panel (panel, threshold_J, NaN for none); `series`: the colours'
    order (an empty name for the one unnamed series); `outcomes`: the x axis."""
    names = list(panels["panel"]) or [""]
    thresholds = dict(zip(panels["panel"], panels["threshold_J"]))
    fig, axes = _panels(len(names), width=4.6, height=3.8, sharey=False)
    rng = np.random.default_rng(0)  # the jitter: the same figure for the same rows
    cats = list(outcomes)
    n_col = max(1, len(series))
    width = 0.8 / n_col
    for ax, panel in zip(axes, names):
        sub = points[points["panel"] == panel]
        for ci, name in enumerate(series):
            part = sub[sub["series"] == name]
            if part.empty:
                continue
            xs = np.array([cats.index(o) for o in part["outcome"]], dtype=float)
            xs += (ci - (n_col - 1) / 2) * width + rng.uniform(-0.35, 0.35, len(xs)) * width
            ax.scatter(
                xs,
                part["rho_J"],
                s=12,
                alpha=0.75,
                color=style.SERIES_COLORS[ci % len(style.SERIES_COLORS)],
                label=name or None,
                edgecolors="none",
            )
        threshold = thresholds.get(panel, np.nan)
        if np.isfinite(threshold):
            ax.axhline(threshold, color="k", ls="--", lw=1, label="threshold")
        ax.set_xticks(range(len(cats)), cats)
        ax.set_xlim(-0.6, len(cats) - 0.4)
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("outcome")
        if panel:
            ax.set_title(panel)
        ax.set_ylabel("ρ at the decision (J)")
        style.style_axes(ax, axis="y")
    _legend(fig, axes, [s for s in series if s])
    return fig


def operating_curve_figure(data: pd.DataFrame) -> Any:
    """Deliveries, committed misses and battery failures (rows) against the initial energy,
    one panel column per base scenario and one line per planner setting."""
    panels = _in_order(data["panel"])
    rows = (
        ("delivered", "deliveries"),
        ("committed_miss", "committed misses"),
        ("battery_failure", "battery failures"),
    )
    fig = style.figure(4.0 * len(panels), 7.5, layout="constrained")
    axes = fig.subplots(len(rows), len(panels), squeeze=False, sharex="col")
    for j, panel in enumerate(panels):
        sub = data[data["panel"] == panel]
        for i, (column, label) in enumerate(rows):
            ax = axes[i, j]
            for series, line in sub.groupby("series", sort=False):
                line = line.sort_values("budget_J")
                ax.plot(
                    line["budget_J"],
                    line[column] / line["ran"],
                    marker="o",
                    ms=3,
                    lw=1.2,
                    label=series,
                )
            ax.set_ylabel(label if j == 0 else "")
            if i == 0:
                ax.set_title(str(panel))
            if i == len(rows) - 1:
                ax.set_xlabel("initial energy (J)")
            ax.set_ylim(bottom=0.0)
    fig.supylabel("share of the missions run", fontsize=style.FONT_SIZE)
    _legend(fig, list(axes.ravel()))
    return fig
