"""The figure of a historical profile: the band and the probe traces, in the shared style."""

from __future__ import annotations

import pathlib
from typing import Any

from rdv_sumo.history.store import History
from rdv_sumo.outputs import write_figure
from rdv_sumo.viz import style


def history_figure(history: History) -> Any:
    """One column per bin: θ̇ against time since departure (top) and against θ (bottom), each
    probe's trace in grey under the mean ± one standard deviation band."""
    meta, bins = history.meta, history.bins
    fig = style.figure(6.4 * len(bins), 6.4)
    axes = fig.subplots(2, len(bins), squeeze=False)
    for b, time_bin in enumerate(bins):
        traces = history.traces[history.traces["bin"] == b]
        probes = traces.groupby(["run", "probe"], sort=True)
        alpha = min(0.5, 15.0 / max(probes.ngroups, 1))  # many traces: fainter
        for _, g in probes:
            axes[0, b].plot(
                g["t_s"], g["theta_dot_mps"], color=style.TRACE_COLOR, lw=0.5, alpha=alpha
            )
            axes[1, b].plot(
                g["theta_m"], g["theta_dot_mps"], color=style.TRACE_COLOR, lw=0.5, alpha=alpha
            )
        for row, (kind, x, label) in enumerate(
            (
                ("time", "t_s", "time since departure (s)"),
                ("theta", "theta_m", "θ along the route (m)"),
            )
        ):
            p = history.profile[
                (history.profile["kind"] == kind) & (history.profile["bin"] == b)
            ].sort_values(x)
            ax = axes[row, b]
            ax.fill_between(
                p[x],
                p["mean_mps"] - p["std_mps"],
                p["mean_mps"] + p["std_mps"],
                color=style.PROFILE_COLOR,
                alpha=0.3,
                lw=0,
                label="mean ± sd",
            )
            ax.plot(p[x], p["mean_mps"], color=style.PROFILE_COLOR, lw=1.8, label="mean θ̇_h")
            ax.set_xlabel(label)
            ax.set_ylabel("θ̇ (m/s)")
            ax.set_ylim(bottom=0.0)
            style.style_axes(ax)
        axes[0, b].set_title(f"departures {time_bin.label()}: {probes.ngroups} probes")
        style.legend(axes[0, b], loc="lower right")
    fig.suptitle(
        f"{meta.get('scenario')}: {meta.get('network')}, route "
        f"{meta.get('route_length_m', 0.0):.0f} m, {meta.get('runs')} runs "
        f"(SUMO {meta.get('sumo_version')})",
        fontsize=style.TITLE_SIZE,
    )
    fig.tight_layout()
    return fig


def write_history_plot(path: pathlib.Path, history: History) -> None:
    """Draw the history's figure and write it atomically to `path` (PNG)."""
    write_figure(pathlib.Path(path), history_figure(history))
