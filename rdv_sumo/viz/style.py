"""The one look of every rdv-sumo figure (the run's energy, distance, fit and map, the video,
the history band, the batch report): colours per mission phase, per object, per outcome and per
series, fonts and resolution.

Figures are made with Matplotlib's Figure API (no pyplot state, no global backend): `figure()`
returns a Figure on its own Agg canvas at the shared resolution (`rdv_sumo.outputs.write_figure`
saves at the figure's own); `style_axes()` gives an axes the shared fonts and grid explicitly,
and `legend()` the shared legend, so a figure looks the same whenever and wherever it is drawn.
"""

from __future__ import annotations

from typing import Any

DPI = 110  # saved PNG figures
VIDEO_DPI = 100  # animation frames: 12.8 × 7.2 in → 1280 × 720 px

FONT_FAMILY = "DejaVu Sans"  # ships with matplotlib: the same glyphs (θ, ρ, ₁) everywhere
FONT_SIZE = 9.0
TITLE_SIZE = 10.0
SMALL_SIZE = 7.5

GRID_COLOR = "#e6e6e6"

# Mission phases, as the log's `phase` column names them.
PHASE_COLORS: dict[str, str] = {
    "deciding": "#1f77b4",  # blue: learning the driver, planning, not yet committed
    "pursuing": "#9467bd",  # purple: the pursuit baseline
    "committed": "#2ca02c",  # green: proceeding to the rendezvous
    "landing": "#17becf",  # teal: parcel dropped, flying to S_L
    "aborting": "#ff7f0e",  # orange: flying the abort path home
    "done": "#7f7f7f",
}
PHASE_LABELS: dict[str, str] = {
    "deciding": "deciding",
    "pursuing": "pursuing",
    "committed": "committed",
    "landing": "landing",
    "aborting": "aborting",
    "done": "done",
}

OUTCOME_COLORS: dict[str, str] = {
    "rendezvous": "#2ca02c",
    "abort": "#ff7f0e",
    "failure": "#d62728",
    "error": "#7f7f7f",
}

# Objects on the map.
LANE_COLOR = "#d4d4d4"
LANE_WIDTH = 0.6
ROAD_COLOR = "#bdbdbd"  # the synthetic road, drawn like a street
ROUTE_COLOR = "#404040"
ROUTE_WIDTH = 1.6
BAND_COLOR = "#e377c2"  # the 95 % band of the car's predicted position
BAND_WIDTH = 7.0
BAND_ALPHA = 0.45
CAR_COLOR = "#d62728"
UAS_COLOR = "#1f3a93"
DEPOT_COLOR = "#000000"
CAPTURE_COLOR = "#ffd700"
PLAN_COLOR = "#1f3a93"

# The plan's four waypoints (rows of Plan.waypoints_m): marker, colour, label.
WAYPOINTS: tuple[tuple[str, str, str, str], ...] = (
    ("pnr", "D", "#8c564b", "PNR (point of no return)"),
    ("rdv", "*", "#e377c2", "RDV (rendezvous)"),
    ("landing", "v", "#17becf", "landing S_L"),
    ("abort", "X", "#ff7f0e", "abort S_A"),
)

# The energy figure: the legs' energies in their waypoint's colour (E₁ → PNR, …, E₄ → abort).
ENERGY_AVAILABLE_COLOR = "#2ca02c"  # energy left above the reserve
RISK_COLOR = "#d62728"  # the downside potential ρ and its threshold
DECISION_COLOR = "#666666"  # the vertical line at the decision
POSTERIOR_COLORS: dict[str, str] = {"decision": "#1f77b4", "final": "#ff7f0e"}
MEASUREMENT_COLOR = "#808080"
PROFILE_COLOR = "#1f77b4"  # a historical profile's mean and band
TRACE_COLOR = "#737373"  # a probe's trace under the band

# Series told apart by colour only (a value of a swept key in the report).
SERIES_COLORS: tuple[str, ...] = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)

GAUGE_OK = "#2ca02c"
GAUGE_LOW = "#d62728"
GAUGE_BACK = "#eeeeee"


def figure(width_in: float, height_in: float, dpi: float = DPI, layout: str | None = None) -> Any:
    """A Figure on its own Agg canvas (headless, no pyplot registry); `layout` as Matplotlib's
    ("constrained" for panels with a legend outside)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def style_axes(ax: Any, grid: bool = True, axis: str = "both") -> None:
    """Fonts and grid (on `axis`: "both", "x" or "y") of the shared style, set on the axes."""
    ax.tick_params(labelsize=SMALL_SIZE + 0.5)
    ax.xaxis.label.set_size(FONT_SIZE)
    ax.yaxis.label.set_size(FONT_SIZE)
    ax.title.set_size(TITLE_SIZE)
    if grid:
        ax.grid(True, axis=axis, color=GRID_COLOR, linewidth=0.6)
    else:
        ax.grid(False)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def legend(ax: Any, **kw: Any) -> Any:
    """The axes' legend in the shared small font."""
    return ax.legend(**{"fontsize": SMALL_SIZE, "framealpha": 0.9, **kw})


def text(**kw: Any) -> dict[str, Any]:
    """Keyword arguments for a text artist in the shared font."""
    return {"family": FONT_FAMILY, "fontsize": FONT_SIZE, **kw}
