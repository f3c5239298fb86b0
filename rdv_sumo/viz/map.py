"""map.png: the mission on the map.

The road network (lanes drawn light) or, on the synthetic world, the straight road; the car's
route; the depot; the UAS's flown track coloured by phase; the waypoints planned at the decision
(PNR, RDV, landing, abort) with the planned paths; the 95 % band of the car's predicted position
along the route at the decision (θ_mean ± 1.96 σ of that log row); and where the UAS met the car.
The background drawing is shared with the animation.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D

from rdv_sumo.viz import style
from rdv_sumo.viz.network import NetworkView, load_network_view
from rdv_sumo.viz.rundata import RunData

_MIN_SPAN_M = 250.0  # the smallest map side, so a short hop is not drawn at street-sign scale


def network_for(run: RunData, net_file: str | Path | None = None) -> NetworkView | None:
    path = run.network_file(net_file)
    return None if path is None else load_network_view(path)


def extent(
    points: list[np.ndarray], margin: float = 0.08, aspect: float | None = None
) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) around the finite points, with a margin, at least _MIN_SPAN_M
    wide and, given `aspect` (width / height), widened to it."""
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in points if np.size(p)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, span = (lo + hi) / 2, np.maximum(hi - lo, 1e-9) * (1 + 2 * margin)
    span = np.maximum(span, _MIN_SPAN_M)
    if aspect is not None:
        if span[0] / span[1] < aspect:
            span[0] = span[1] * aspect
        else:
            span[1] = span[0] / aspect
    return (
        centre[0] - span[0] / 2,
        centre[0] + span[0] / 2,
        centre[1] - span[1] / 2,
        centre[1] + span[1] / 2,
    )


def draw_background(
    ax: Any, run: RunData, net: NetworkView | None, box: tuple[float, float, float, float]
) -> None:
    """What does not move: the network (or road), the route and the depot."""
    xmin, xmax, ymin, ymax = box
    if net is not None:
        pad = 0.05 * max(xmax - xmin, ymax - ymin)
        shown = [
            ln
            for ln in net.lanes
            if ln[:, 0].max() >= xmin - pad
            and ln[:, 0].min() <= xmax + pad
            and ln[:, 1].max() >= ymin - pad
            and ln[:, 1].min() <= ymax + pad
        ]
        ax.add_collection(
            LineCollection(shown, colors=style.LANE_COLOR, linewidths=style.LANE_WIDTH, zorder=1)
        )
    else:  # the paper's straight road, drawn like a street
        xy = run.route_xy
        ax.plot(xy[:, 0], xy[:, 1], color=style.ROAD_COLOR, lw=8, solid_capstyle="butt", zorder=1)
    xy = run.route_xy
    ax.plot(
        xy[:, 0],
        xy[:, 1],
        color=style.ROUTE_COLOR,
        lw=style.ROUTE_WIDTH,
        zorder=2,
        label="car's route",
    )
    ax.plot(*xy[0], "o", color=style.ROUTE_COLOR, ms=4, zorder=2)
    depot = run.uas_point("start_m")
    if depot is not None:
        ax.plot(
            *depot,
            "s",
            color=style.DEPOT_COLOR,
            ms=8,
            mfc="white",
            mew=1.8,
            zorder=6,
            label="depot (UAS start)",
        )
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    style.style_axes(ax, grid=False)


def phase_segments(run: RunData) -> tuple[np.ndarray, list[str]]:
    """The flown track as segments (n−1, 2, 2), each coloured by the phase it was flown in."""
    xy = run.uas_xy
    segs = np.stack([xy[:-1], xy[1:]], axis=1) if len(xy) > 1 else np.empty((0, 2, 2))
    colors = [style.PHASE_COLORS.get(p, "k") for p in run.phases[:-1]]
    return segs, colors


def draw_plan(
    ax: Any, start: np.ndarray, wp: np.ndarray, label: bool = True, alpha: float = 1.0
) -> list[Any]:
    """The plan's paths (start → PNR → RDV → landing, PNR → abort) and its four waypoints."""
    artists = []
    path = np.vstack([start, wp[0], wp[1], wp[2]])
    artists += ax.plot(
        path[:, 0],
        path[:, 1],
        "-",
        color=style.PLAN_COLOR,
        lw=0.9,
        alpha=0.6 * alpha,
        zorder=4,
        label="planned path" if label else None,
    )
    artists += ax.plot(
        [wp[0, 0], wp[3, 0]],
        [wp[0, 1], wp[3, 1]],
        "--",
        color=style.PLAN_COLOR,
        lw=0.9,
        alpha=0.6 * alpha,
        zorder=4,
        label="planned abort path" if label else None,
    )
    for (_, marker, color, name), (x, y) in zip(style.WAYPOINTS, wp):
        artists += ax.plot(
            x,
            y,
            marker,
            color=color,
            mec="k",
            mew=0.6,
            ms=9,
            alpha=alpha,
            zorder=7,
            label=name if label else None,
        )
    return artists


def map_figure(run: RunData, net_file: str | Path | None = None) -> Any:
    net = network_for(run, net_file)
    fig = style.figure(8.0, 7.0)
    ax = fig.add_axes((0.09, 0.07, 0.88, 0.85))
    wp = run.decision_waypoints()
    band = run.decision_band()
    band_xy = run.route_stretch(*band) if band else np.empty((0, 2))
    box = extent(
        [
            run.route_xy,
            run.uas_xy,
            run.car_xy[run.car_active],
            wp if wp is not None else np.empty((0, 2)),
            band_xy,
            *[
                p
                for p in (run.uas_point(k) for k in ("start_m", "landing_m", "abort_m"))
                if p is not None
            ],
        ],
        aspect=0.88 * 8.0 / (0.85 * 7.0),
    )
    draw_background(ax, run, net, box)

    if len(band_xy) >= 2:
        ax.plot(
            band_xy[:, 0],
            band_xy[:, 1],
            color=style.BAND_COLOR,
            lw=style.BAND_WIDTH,
            alpha=style.BAND_ALPHA,
            solid_capstyle="butt",
            zorder=3,
            label=f"car at RDV, 95 % band at decision ({band[1] - band[0]:.0f} m)",
        )
    car = run.car_xy[run.car_active]
    if len(car):
        ax.plot(
            car[:, 0], car[:, 1], ":", color=style.CAR_COLOR, lw=1.2, zorder=3, label="car's track"
        )
    segs, colors = phase_segments(run)
    ax.add_collection(LineCollection(segs, colors=colors, linewidths=2.2, zorder=5))
    i = run.decision_index
    if wp is not None and i is not None:
        draw_plan(ax, run.uas_xy[i], wp)
        ax.plot(*run.uas_xy[i], "o", color="k", ms=5, zorder=8, label="UAS at decision")
    capture = run.capture_xy()
    if capture is not None:
        ax.plot(
            *capture,
            "o",
            ms=14,
            mfc="none",
            mec=style.CAPTURE_COLOR,
            mew=2.5,
            zorder=8,
            label="rendezvous (capture)",
        )

    handles, labels = ax.get_legend_handles_labels()
    for phase in dict.fromkeys(run.phases[:-1]):  # the phases flown, in order
        handles.append(Line2D([], [], color=style.PHASE_COLORS.get(phase, "k"), lw=2.2))
        labels.append(f"UAS: {style.PHASE_LABELS.get(phase, phase)}")
    ax.legend(handles, labels, loc="best", fontsize=style.SMALL_SIZE, framealpha=0.9)
    s = run.summary
    rho = s.get("rho_at_decision_J")
    decided = (
        f"{s.get('decision')} at t = {s.get('decision_time_s'):.0f} s"
        + (f", ρ = {rho:.0f} J" if rho is not None and math.isfinite(rho) else "")
        if s.get("decision_time_s") is not None
        else "no decision"
    )
    ax.set_title(f"{run.title}: {s.get('outcome')}  ({decided})", fontsize=style.TITLE_SIZE)
    return fig
