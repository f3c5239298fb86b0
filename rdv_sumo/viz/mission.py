"""Figures like the paper's: energy per segment with ρ, UAS–car distance, and the regression
fit, in the shared style (`rdv_sumo.viz.style`)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.core.regression import Basis
from rdv_sumo.mission.loop import MissionResult
from rdv_sumo.viz import style

_LEGS = ("E₁ (to PNR)", "E₂ (to RDV)", "E₃ (to landing)", "E₄ (abort)")


def _mark_decision(ax: Any, summary: dict[str, Any]) -> None:
    t = summary.get("decision_time_s")
    if t is not None:
        ax.axvline(t, color=style.DECISION_COLOR, ls=":", lw=1)
        ax.annotate(
            f"decide: {summary.get('decision')}",
            (t, ax.get_ylim()[1]),
            xytext=(3, -12),
            textcoords="offset points",
            **style.text(fontsize=style.SMALL_SIZE + 0.5),
        )


def _title(summary: dict[str, Any]) -> str:
    return f"{summary.get('scenario')} seed {summary.get('seed')}: {summary.get('outcome')}"


def energy_figure(
    log: pd.DataFrame, summary: dict[str, Any], max_risk_J: float, reserve_J: float
) -> Any:
    fig = style.figure(6.4, 3.6)
    ax = fig.subplots()
    t = log["time_s"]
    for i, (label, (_, _, color, _)) in enumerate(zip(_LEGS, style.WAYPOINTS)):
        ax.plot(t, log[f"E{i + 1}_J"], lw=1, color=color, label=label)
    ax.plot(t, log["E1_J"] + log["E2_J"] + log["E3_J"], "k-", lw=1.6, label="E₁+E₂+E₃")
    ax.plot(t, log["E1_J"] + log["E4_J"], "k--", lw=1.2, label="E₁+E₄")
    ax.plot(
        t, log["energy_J"] - reserve_J, color=style.ENERGY_AVAILABLE_COLOR, lw=2, label="available"
    )
    ax.plot(t, log["rho_J"], color=style.RISK_COLOR, lw=1.6, label="downside potential ρ")
    ax.axhline(max_risk_J, color=style.RISK_COLOR, ls="--", lw=1, label="threshold")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("energy (J)")
    ax.set_yscale("log")
    ax.set_ylim(bottom=10.0)  # ρ is 0 J at times; the interesting range is tens to thousands
    style.style_axes(ax)
    _mark_decision(ax, summary)
    style.legend(ax, ncol=2, loc="lower left")
    ax.set_title(_title(summary))
    return fig


def distance_figure(log: pd.DataFrame, summary: dict[str, Any]) -> Any:
    fig = style.figure(6.4, 3.0)
    ax = fig.subplots()
    d = np.hypot(log["uas_x_m"] - log["car_x_m"], log["uas_y_m"] - log["car_y_m"])
    ax.plot(log["time_s"], d, "k-")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("UAS–car distance (m)")
    style.style_axes(ax)
    _mark_decision(ax, summary)
    ax.set_title(_title(summary))
    return fig


def fit_figure(result: MissionResult, basis: Basis) -> Any:
    fig = style.figure(5.0, 3.6)
    ax = fig.subplots()
    if result.samples:
        h, y = np.array(result.samples).T
        ax.plot(h, y, ".", color=style.MEASUREMENT_COLOR, ms=4, label="measurements")
        grid = np.linspace(h.min() - 1, h.max() + 1, 200)
        for name, post in sorted(result.posteriors.items()):
            color = style.POSTERIOR_COLORS.get(name, "k")
            mean, var = post.predict_speed(basis, grid)
            sd = np.sqrt(var)
            ax.plot(grid, mean, color=color, label=f"posterior mean ({name}, n={post.samples})")
            ax.fill_between(grid, mean - 2 * sd, mean + 2 * sd, color=color, alpha=0.2)
        ax.plot(grid, grid, "k:", lw=1, label="θ̇_d = θ̇_h")
    ax.set_xlabel("historical speed θ̇_h (m/s)")
    ax.set_ylabel("driver speed θ̇_d (m/s)")
    style.style_axes(ax)
    if result.samples:
        style.legend(ax)
    return fig


def mission_figures(
    result: MissionResult, basis: Basis, max_risk_J: float, reserve_J: float
) -> dict[str, Any]:
    """The figures of one mission, by file name (map.png is `rdv_sumo.viz.map`'s)."""
    if not result.log:
        return {}
    log = pd.DataFrame(result.log)
    return {
        "energy.png": energy_figure(log, result.summary, max_risk_J, reserve_J),
        "distance.png": distance_figure(log, result.summary),
        "fit.png": fit_figure(result, basis),
    }
