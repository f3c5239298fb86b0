"""A fleet run's figures, from its tables: `fleet_map` (map.png: the network, the depots, every
drone's track, the orders' destinations by outcome) and `fleet_timeline` (timeline.png: drones
airborne and orders by state over the fleet's clock)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.collections import LineCollection

from rdv_sumo.viz import style
from rdv_sumo.viz.network import load_network_view

OUTCOME_COLORS = {
    "delivered": "#2ca02c",
    "aborted": "#ff7f0e",
    "missed": "#7f7f7f",
    "failed": "#d62728",
    "open": "#9467bd",
}


def fleet_map(
    orders: pd.DataFrame,
    tracks: pd.DataFrame,
    depots: dict[str, tuple[float, float]],
    network_file: str | Path | None,
) -> Any:
    """map.png: lanes, drone tracks (airborne steps), depots and destinations by outcome."""
    fig = style.figure(7.0, 7.0)
    ax = fig.add_subplot(1, 1, 1)
    if network_file:
        net = load_network_view(Path(network_file))
        ax.add_collection(
            LineCollection(
                net.lanes, colors=style.LANE_COLOR, linewidths=style.LANE_WIDTH, zorder=1
            )
        )
        xmin, ymin, xmax, ymax = net.bounds_m
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
    flying = tracks[~tracks["phase"].isin(["landed", "turnaround", "retired"])]
    segments = [
        g[["x_m", "y_m"]].to_numpy()
        for _, g in flying.groupby(["drone", "order_id"], sort=True)
        if len(g) > 1
    ]
    if segments:
        ax.add_collection(
            LineCollection(segments, colors=style.UAS_COLOR, linewidths=0.5, alpha=0.35, zorder=2)
        )
    for outcome, color in OUTCOME_COLORS.items():
        sel = orders[orders["outcome"] == outcome]
        if len(sel):
            ax.scatter(
                sel["destination_x_m"],
                sel["destination_y_m"],
                s=10,
                color=color,
                label=f"{outcome} ({len(sel)})",
                zorder=3,
            )
    for name, (x, y) in depots.items():
        ax.scatter([x], [y], marker="s", s=50, color=style.DEPOT_COLOR, zorder=4)
        ax.annotate(name, (x, y), xytext=(4, 4), textcoords="offset points", **style.text())
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Fleet: drone tracks, depots and order destinations")
    style.style_axes(ax, grid=False)
    style.legend(ax, loc="upper right")
    return fig


def fleet_timeline(orders: pd.DataFrame, tracks: pd.DataFrame) -> Any:
    """timeline.png: drones airborne per step; orders released, dropped, delivered (cumulative)."""
    fig = style.figure(8.0, 5.0, layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True)
    airborne = (
        tracks.assign(up=~tracks["phase"].isin(["landed", "turnaround", "retired"]))
        .groupby("time_s")["up"]
        .sum()
    )
    top.plot(airborne.index, airborne.to_numpy(), color=style.UAS_COLOR, lw=1.2)
    top.set_ylabel("drones airborne")
    top.set_title(f"Fleet timeline (at most {int(airborne.max()) if len(airborne) else 0} at once)")
    style.style_axes(top)
    t = np.asarray(airborne.index, dtype=float)
    for column, label, color in (
        ("release_time_s", "released", "#1f77b4"),
        ("drop_time_s", "dropped on a car", "#ff7f0e"),
        ("delivery_time_s", "delivered", "#2ca02c"),
    ):
        times = np.sort(orders[column].dropna().to_numpy(dtype=float))
        bottom.step(
            t, np.searchsorted(times, t, side="right"), where="post", label=label, color=color
        )
    bottom.set_xlabel("fleet time (s)")
    bottom.set_ylabel("orders (cumulative)")
    style.style_axes(bottom)
    style.legend(bottom, loc="upper left")
    return fig
