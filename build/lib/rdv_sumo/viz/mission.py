"""Figures like the paper's: energy per segment with ρ, UAS–car distance, and the regression fit."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure  # no pyplot: no global state, no backend switched

from rdv_sumo.core.regression import Basis
from rdv_sumo.mission.loop import MissionResult


def _mark_decision(ax: Any, summary: dict[str, Any]) -> None:
    t = summary.get("decision_time_s")
    if t is not None:
        ax.axvline(t, color="0.4", ls=":", lw=1)
        ax.annotate(
            f"decide: {summary.get('decision')}",
            (t, ax.get_ylim()[1]),
            fontsize=8,
            xytext=(3, -12),
            textcoords="offset points",
        )


def energy_figure(
    log: pd.DataFrame, summary: dict[str, Any], max_risk_J: float, reserve_J: float
) -> Any:
    fig = Figure(figsize=(6.4, 3.6))
    ax = fig.subplots()
    t = log["time_s"]
    for i, label in enumerate(["E₁ (to PNR)", "E₂ (to RDV)", "E₃ (to landing)", "E₄ (abort)"]):
        ax.plot(t, log[f"E{i + 1}_J"], lw=1, label=label)
    ax.plot(t, log["E1_J"] + log["E2_J"] + log["E3_J"], "k-", lw=1.6, label="E₁+E₂+E₃")
    ax.plot(t, log["E1_J"] + log["E4_J"], "k--", lw=1.2, label="E₁+E₄")
    ax.plot(t, log["energy_J"] - reserve_J, color="tab:green", lw=2, label="available")
    ax.plot(t, log["rho_J"], color="tab:red", lw=1.6, label="downside potential ρ")
    ax.axhline(max_risk_J, color="tab:red", ls="--", lw=1, label="threshold")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("energy (J)")
    ax.set_yscale("log")
    ax.set_ylim(bottom=10.0)  # ρ is 0 J at times; the interesting range is tens to thousands
    _mark_decision(ax, summary)
    ax.legend(fontsize=7, ncol=2, loc="lower left")
    ax.set_title(f"{summary.get('scenario')} seed {summary.get('seed')}: {summary.get('outcome')}")
    return fig


def distance_figure(log: pd.DataFrame, summary: dict[str, Any]) -> Any:
    fig = Figure(figsize=(6.4, 3.0))
    ax = fig.subplots()
    d = np.hypot(log["uas_x_m"] - log["car_x_m"], log["uas_y_m"] - log["car_y_m"])
    ax.plot(log["time_s"], d, "k-")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("UAS–car distance (m)")
    _mark_decision(ax, summary)
    return fig


def fit_figure(result: MissionResult, basis: Basis) -> Any:
    fig = Figure(figsize=(5.0, 3.6))
    ax = fig.subplots()
    if result.samples:
        h, y = np.array(result.samples).T
        ax.plot(h, y, ".", color="0.5", ms=4, label="measurements")
        grid = np.linspace(h.min() - 1, h.max() + 1, 200)
        for (name, post), color in zip(
            sorted(result.posteriors.items()), ["tab:blue", "tab:orange"]
        ):
            mean, var = post.predict_speed(basis, grid)
            sd = np.sqrt(var)
            ax.plot(grid, mean, color=color, label=f"posterior mean ({name}, n={post.samples})")
            ax.fill_between(grid, mean - 2 * sd, mean + 2 * sd, color=color, alpha=0.2)
        ax.plot(grid, grid, "k:", lw=1, label="θ̇_d = θ̇_h")
    ax.set_xlabel("historical speed θ̇_h (m/s)")
    ax.set_ylabel("driver speed θ̇_d (m/s)")
    ax.legend(fontsize=7)
    return fig


def mission_figures(
    result: MissionResult, basis: Basis, max_risk_J: float, reserve_J: float
) -> dict[str, Any]:
    """The figures of one mission, by file name."""
    if not result.log:
        return {}
    log = pd.DataFrame(result.log)
    return {
        "energy.png": energy_figure(log, result.summary, max_risk_J, reserve_J),
        "distance.png": distance_figure(log, result.summary),
        "fit.png": fit_figure(result, basis),
    }
