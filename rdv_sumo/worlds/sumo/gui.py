"""sumo-gui made worth watching: the view on the mission, the drone drawn large, a steady pace.

`GuiView` drives one sumo-gui window through TraCI: `focus` zooms it on an area (the route
and the depot, or a fleet's depots), `follow` keeps the target car in view when the area is
too large to show at a readable scale, `pace` holds each step of the mission to the chosen
wall-clock time, and the `draw_*` methods put the drone, its plan and the route on the map.
Everything here only draws or waits: the simulation is the same with and without the GUI.
"""

from __future__ import annotations

import math
import pathlib
import time
from collections.abc import Iterable
from typing import Any

VIEW_ID = "View #0"
WINDOW_PX = (1280, 800)
"""sumo-gui's window (px): large enough to read the streets, small enough for a laptop."""
VIEW_PX = (1270, 614)
"""The map view inside that window: the window less sumo-gui's menu, tool and status bars
(as sumo-gui 1.28 lays them out; the zoom is computed for it)."""

DEFAULT_MS_PER_SIM_S = 100.0
"""The pace when the scenario sets none: 100 ms of wall clock per simulated second, ten times
real time, so that a mission of a few minutes plays in about half a minute and the drone's
moves can still be followed by eye."""

DRONE_RGBA = (255, 0, 255, 255)
"""Magenta: no colour of sumo-gui's standard scheme (roads, cars, lights, POIs) is near it,
so the drone stands out, and a screenshot's drone pixels can be counted."""
DRONE_PX = 30.0  # the drone's span on screen, whatever the zoom
ROUTE_RGBA = (255, 170, 0, 150)
PLAN_RGBA = (0, 170, 255, 255)
WAYPOINT_RGBA = (0, 170, 255, 255)
WAITING_RGBA = (255, 90, 0, 255)
DEPOT_RGBA = (40, 40, 40, 255)
TARGET_CAR_RGBA = (220, 0, 0, 255)

MAX_M_PER_PX = 2.0
"""The most metres one screen pixel may cover: beyond it streets and cars are too small to
read, so a larger area is shown in part, following the car."""
_MARGIN = 0.08  # of the area's larger side, around the area
_MAX_MARKERS = 20  # waypoint markers cost a TraCI call each per step; the plan line shows all

CAR_PX = 22.0  # a car's length on screen at the zoom `focus` sets
_CAR_LENGTH_M = 5.0
# One scheme per vehicle exaggeration (the view picks the one that draws a car about CAR_PX
# long at its zoom: TraCI can switch schemes but not set the exaggeration); antialiasing off,
# so that the drone's colour stays exact.
_EXAGGERATIONS = (1, 2, 3, 4, 6, 8, 12, 16)
_SCHEME = """    <scheme name="rdv-sumo x{0}">
        <opengl antialiase="0" dither="0"/>
        <vehicles vehicleQuality="2" vehicle_exaggeration="{0}"/>
    </scheme>
"""
_SETTINGS = (
    "<viewsettings>\n" + "".join(_SCHEME.format(x) for x in _EXAGGERATIONS) + "</viewsettings>\n"
)


def step_delay_ms(gui_delay_ms: float | None, time_step_s: float) -> float:
    """The wall-clock time of one step (ms): the scenario's, else DEFAULT_MS_PER_SIM_S scaled
    to the step, so that the default plays at the same multiple of real time for any step."""
    if gui_delay_ms is not None:
        return float(gui_delay_ms)
    return DEFAULT_MS_PER_SIM_S * time_step_s


def gui_args(work_dir: pathlib.Path) -> list[str]:
    """sumo-gui's own options: the settings file (written into `work_dir`), the window, and
    start at once, quit at the end, no delay of its own (the pace is `GuiView.pace`'s, which
    leaves the warm-up at full speed)."""
    settings = work_dir / "gui-settings.xml"
    settings.write_text(_SETTINGS, encoding="utf-8")
    return [
        "--gui-settings-file",
        str(settings),
        "--window-size",
        f"{WINDOW_PX[0]},{WINDOW_PX[1]}",
        "--start",
        "true",
        "--quit-on-end",
        "true",
        "--delay",
        "0",
    ]


def scheme_for(m_per_px: float) -> str:
    """The scheme whose exaggeration draws a car closest to CAR_PX long at this scale."""
    want = CAR_PX * m_per_px / _CAR_LENGTH_M
    best = min(_EXAGGERATIONS, key=lambda x: abs(math.log(x / want)))
    return f"rdv-sumo x{best}"


def bounding_box(
    points: Iterable[tuple[float, float]], margin: float = _MARGIN
) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) around the points, widened by `margin` × the larger side."""
    xs, ys = zip(*((float(x), float(y)) for x, y in points), strict=True)
    pad = margin * max(max(xs) - min(xs), max(ys) - min(ys), 1.0)
    return min(xs) - pad, min(ys) - pad, max(xs) + pad, max(ys) + pad


def follow_centre(
    car_xy: tuple[float, float],
    area: tuple[float, float, float, float],
    half_view: tuple[float, float],
) -> tuple[float, float]:
    """Where to centre a view of half-size `half_view` (m) so that it shows the car and as
    much of `area` as it can: on the car, pulled back inside the area along each axis the view
    does not cover, and on the area's centre along an axis it covers."""
    centre = []
    for c, lo, hi, half in zip(car_xy, area[:2], area[2:], half_view, strict=True):
        if 2 * half >= hi - lo:
            centre.append((lo + hi) / 2)
        else:
            centre.append(min(max(c, lo + half), hi - half))
    return centre[0], centre[1]


def drone_shape(x: float, y: float, span_m: float) -> list[tuple[float, float]]:
    """A quadcopter's X centred on (x, y), `span_m` across: two crossed diagonal bars, each
    about a quarter of the span wide, as one polygon."""
    a, w = span_m / 2, span_m / 5
    # One quarter, counter-clockwise: where the lower arm side meets the x axis, the arm's
    # square tip, and (next quarter's first point) where the upper side meets the y axis.
    quarter = [(w, 0.0), (a, a - w), (a - w, a)]
    outline: list[tuple[float, float]] = []
    for k in range(4):  # the same arm turned by 90° each time
        c, s = math.cos(k * math.pi / 2), math.sin(k * math.pi / 2)
        outline += [(x + px * c - py * s, y + px * s + py * c) for px, py in quarter]
    return [(round(px, 3), round(py, 3)) for px, py in outline]


class GuiView:
    """One sumo-gui view of a running simulation (a TraCI connection)."""

    def __init__(self, sim: Any, step_delay_ms: float) -> None:
        self.sim = sim
        self.step_delay_s = step_delay_ms / 1000.0
        self.area: tuple[float, float, float, float] | None = None
        self.m_per_px = 1.0
        self._half_view = (0.0, 0.0)
        self._zoom_width_m: float | None = None  # zoom × the width it shows (m), a constant
        self._polygons: set[str] = set()  # drawn, by id
        self._pois: set[str] = set()
        self._last_step = -math.inf  # when the last paced step was due (monotonic s)

    # --- the view --------------------------------------------------------------------------

    def focus(
        self, points: Iterable[tuple[float, float]], max_m_per_px: float = MAX_M_PER_PX
    ) -> None:
        """Zoom on the points (with a margin), at most `max_m_per_px`; `follow` then keeps
        the car in view when the area is larger than the view."""
        self.area = bounding_box(points)
        xmin, ymin, xmax, ymax = self.area
        self.m_per_px = min(
            max((xmax - xmin) / VIEW_PX[0], (ymax - ymin) / VIEW_PX[1]), max_m_per_px
        )
        self._half_view = (self.m_per_px * VIEW_PX[0] / 2, self.m_per_px * VIEW_PX[1] / 2)
        gui = self.sim.gui
        if self._zoom_width_m is None:
            # sumo-gui's zoom is inversely proportional to the width shown; setBoundary would
            # keep the old centre and zoom out further than asked.
            (bx0, _), (bx1, _) = gui.getBoundary(VIEW_ID)
            self._zoom_width_m = gui.getZoom(VIEW_ID) * (bx1 - bx0)
        gui.setSchema(VIEW_ID, scheme_for(self.m_per_px))
        gui.setZoom(VIEW_ID, self._zoom_width_m / (self.m_per_px * VIEW_PX[0]))
        gui.setOffset(VIEW_ID, (xmin + xmax) / 2, (ymin + ymax) / 2)

    def follow(self, car_xy: tuple[float, float]) -> None:
        """Keep the car in view (see follow_centre); a view that shows the whole area stays."""
        if self.area is None:
            return
        x, y = follow_centre(car_xy, self.area, self._half_view)
        self.sim.gui.setOffset(VIEW_ID, x, y)

    def pace(self) -> None:
        """Wait until the step is due: each step takes at least the step delay, the planner's
        own time included (so a slow solve does not slow the picture further)."""
        now = time.monotonic()
        wait = self._last_step + self.step_delay_s - now
        if wait > 0:
            time.sleep(wait)
        self._last_step = max(now, self._last_step + self.step_delay_s)

    # --- drawing ---------------------------------------------------------------------------

    def draw_drone(self, drone_id: str, xy: tuple[float, float]) -> None:
        """The drone as a magenta X of DRONE_PX on screen, above everything else."""
        shape = drone_shape(float(xy[0]), float(xy[1]), DRONE_PX * self.m_per_px)
        if drone_id in self._polygons:
            self.sim.polygon.setShape(drone_id, shape)
            return
        self.sim.polygon.add(drone_id, shape, DRONE_RGBA, fill=True, polygonType="uas", layer=220)
        self._polygons.add(drone_id)

    def mark_car(self, vehicle_id: str, rgba: tuple) -> None:
        """Colour the car and ring it, so that it stands out of the traffic (both are drawing
        only: SUMO's vehicle colour and highlight do not change how it drives)."""
        self.sim.vehicle.setColor(vehicle_id, rgba)
        self.sim.vehicle.highlight(vehicle_id, rgba, size=1.5 * CAR_PX * self.m_per_px)

    def draw_line(
        self,
        line_id: str,
        points: list[tuple[float, float]],
        rgba: tuple,
        width_px: float,
        layer: int,
    ) -> None:
        """A polyline (replaced if drawn before); fewer than two points remove it."""
        if line_id in self._polygons:
            self.sim.polygon.remove(line_id)
            self._polygons.discard(line_id)
        if len(points) >= 2:
            self.sim.polygon.add(
                line_id,
                points,
                rgba,
                fill=False,
                polygonType=line_id,
                layer=layer,
                lineWidth=width_px * self.m_per_px,
            )
            self._polygons.add(line_id)

    def draw_points(
        self, prefix: str, points: list[tuple[float, float]], rgba: tuple, size_px: float
    ) -> None:
        """At most _MAX_MARKERS markers named prefix0, prefix1, …, in place of those drawn
        before under the prefix."""
        for poi_id in [i for i in self._pois if i.startswith(prefix)]:
            self.sim.poi.remove(poi_id)
            self._pois.discard(poi_id)
        stride = max(1, math.ceil(len(points) / _MAX_MARKERS))
        for i, (x, y) in enumerate(points[::stride]):
            size_m = size_px * self.m_per_px
            self.sim.poi.add(
                f"{prefix}{i}", x, y, rgba, poiType=prefix, layer=210, width=size_m, height=size_m
            )
            self._pois.add(f"{prefix}{i}")
