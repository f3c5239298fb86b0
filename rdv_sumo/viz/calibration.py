"""Figures of `rdv-sumo calibrate`: the reliability diagram and the PIT histogram."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from rdv_sumo.viz import style

_NOMINAL = np.linspace(0.05, 0.95, 19)


def reliability_figure(sets: dict[str, pd.DataFrame]) -> Any:
    """Observed against nominal coverage of the central intervals, one line per set of plans
    (a calibrated forecast lies on the diagonal)."""
    fig = style.figure(4.4, 4.0, layout="constrained")
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], color=style.DECISION_COLOR, lw=0.8, ls=":", label="calibrated")
    for name, f in sets.items():
        if f is None or not len(f):
            continue
        # inside the central interval of level p ⇔ |PIT − ½| ≤ p/2, whatever the forecast's shape
        off = np.abs(f["pit"].to_numpy(float) - 0.5)
        observed = [float(np.mean(off <= p / 2)) for p in _NOMINAL]
        ax.plot(_NOMINAL, observed, marker="o", ms=3, lw=1.2, label=f"{name} (n = {len(f)})")
    ax.set_xlabel("nominal coverage of the central interval")
    ax.set_ylabel("observed coverage")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=style.SMALL_SIZE, loc="upper left")
    return fig


def pit_figure(f: pd.DataFrame, bins: int = 10) -> Any:
    """The PIT histogram F(θ) of every plan (its `pit` column), against the flat line of a
    calibrated forecast and its 0.5–1.5× band."""
    fig = style.figure(4.4, 3.2, layout="constrained")
    ax = fig.subplots()
    pit = f["pit"].to_numpy(float)
    ax.hist(pit, bins=bins, range=(0, 1), color=style.PROFILE_COLOR, alpha=0.8)
    flat = len(pit) / bins
    ax.axhline(flat, color=style.DECISION_COLOR, lw=1.0, label="uniform")
    ax.axhspan(
        0.5 * flat,
        1.5 * flat,
        color=style.GRID_COLOR,
        alpha=0.6,
        zorder=0,
        label="0.5–1.5× uniform",
    )
    ax.set_xlabel("PIT of the car's true position")
    ax.set_ylabel("plans")
    ax.legend(fontsize=style.SMALL_SIZE)
    return fig
