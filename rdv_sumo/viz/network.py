"""The SUMO network as the figures need it: lane shapes to draw and the geo-reference.

Read with sumolib (no internal junction lanes, no traffic-light programs), once per process and
file.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from rdv_sumo.errors import UserError


class NetworkFileError(UserError):
    """The SUMO network file cannot be read; the message names the file and the fix."""


@dataclass(frozen=True, eq=False)
class NetworkView:
    path: Path
    lanes: tuple[np.ndarray, ...]  # one (k, 2) polyline per lane, network metres
    bounds_m: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    net: object  # the sumolib Net, for the geo-conversion

    @property
    def geo_referenced(self) -> bool:
        return bool(self.net.hasGeoProj())

    def xy_to_lonlat(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network metres → WGS84 longitude, latitude (degrees), vectorised."""
        x_off, y_off = self.net.getLocationOffset()
        lon, lat = self.net.getGeoProj()(
            np.asarray(x, float) - x_off, np.asarray(y, float) - y_off, inverse=True
        )
        return np.asarray(lon, float), np.asarray(lat, float)

    def lonlat_bounds(self) -> tuple[float, float, float, float]:
        """(lon_min, lat_min, lon_max, lat_max) of the network's x/y boundary (its corners and
        edge midpoints, so a slightly rotated projection is covered)."""
        xmin, ymin, xmax, ymax = self.bounds_m
        xs = np.linspace(xmin, xmax, 9)
        ys = np.linspace(ymin, ymax, 9)
        gx, gy = np.meshgrid(xs, ys)
        edge = (gx == xmin) | (gx == xmax) | (gy == ymin) | (gy == ymax)
        lon, lat = self.xy_to_lonlat(gx[edge], gy[edge])
        return float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())


@lru_cache(maxsize=4)
def load_network_view(path: Path) -> NetworkView:
    import sumolib

    try:
        net = sumolib.net.readNet(str(path), withInternal=False, withPrograms=False)
    except Exception as exc:  # sumolib raises whatever its XML parser raises
        reason = " ".join(str(exc).split())
        raise NetworkFileError(
            f"cannot read SUMO network {path}: {reason}; pass a readable .net.xml with --net FILE"
        ) from None
    lanes = tuple(
        np.asarray(lane.getShape(), dtype=float)[:, :2]
        for edge in net.getEdges(withInternal=False)
        for lane in edge.getLanes()
    )
    xmin, ymin, xmax, ymax = net.getBoundary()
    return NetworkView(Path(path), lanes, (xmin, ymin, xmax, ymax), net)
