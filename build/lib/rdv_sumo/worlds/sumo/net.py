"""A SUMO road network as the world needs it: edges and lanes, its extent, lon/lat → x/y.

The network is read once per process with sumolib (internal junction lanes included, because
the car's route passes through them).  Geo-conversion is sumolib's, through the network's own
projection string (pyproj).
"""

from __future__ import annotations

import pathlib
from functools import lru_cache

import sumolib
import sumolib.geomhelper

from rdv_sumo.worlds.base import WorldError

CAR_CLASS = "passenger"


class SumoNetwork:
    """A loaded network: sumolib net plus extent and geo-conversion."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        try:
            self.net = sumolib.net.readNet(str(path), withInternal=True, withPrograms=False)
        except Exception as exc:  # sumolib raises whatever its XML parser raises
            raise WorldError(f"cannot read SUMO network {path}: {exc}") from None
        xmin, ymin, xmax, ymax = self.net.getBoundary()
        self.bounds_m: tuple[float, float, float, float] = (xmin, ymin, xmax, ymax)

    # --- geography ---------------------------------------------------------------------------

    def lonlat_to_xy(self, lon_deg: float, lat_deg: float) -> tuple[float, float]:
        """WGS84 longitude/latitude (degrees) → network x/y (m)."""
        if not self.net.hasGeoProj():
            raise WorldError(
                f"network {self.path.name} is not geo-referenced (no projection); "
                "give positions in network x/y metres or edge ids instead"
            )
        x, y = self.net.convertLonLat2XY(lon_deg, lat_deg)
        return float(x), float(y)

    def contains(self, x: float, y: float, margin_m: float = 0.0) -> bool:
        """True when (x, y) lies within the network boundary enlarged by margin_m."""
        xmin, ymin, xmax, ymax = self.bounds_m
        return xmin - margin_m <= x <= xmax + margin_m and ymin - margin_m <= y <= ymax + margin_m

    # --- edges -------------------------------------------------------------------------------

    def car_edge(self, edge_id: str, role: str) -> sumolib.net.edge.Edge:
        """The normal edge `edge_id`, checked to exist and to allow cars; `role` names it."""
        if not self.net.hasEdge(edge_id):
            raise WorldError(
                f"{role} edge {edge_id!r} does not exist in network "
                f"{self.path.name}; look the id up in sumo-gui or netedit "
                "(edge ids are case-sensitive; internal ':' edges cannot be used)"
            )
        edge = self.net.getEdge(edge_id)
        if edge.getFunction() == "internal":
            raise WorldError(
                f"{role} edge {edge_id!r} is a junction-internal edge; use a normal edge"
            )
        if not edge.allows(CAR_CLASS):
            raise WorldError(
                f"{role} edge {edge_id!r} does not allow cars (it is a footpath, "
                "cycleway, rail, ...); choose a road edge"
            )
        return edge

    def car_edges(self) -> list[sumolib.net.edge.Edge]:
        """Normal edges that allow cars, sorted by id (a deterministic order for drawing)."""
        edges = [e for e in self.net.getEdges(withInternal=False) if e.allows(CAR_CLASS)]
        return sorted(edges, key=lambda e: e.getID())

    def nearest_car_edge(
        self, x: float, y: float, role: str, max_distance_m: float = 200.0
    ) -> sumolib.net.edge.Edge:
        """The car edge closest to (x, y), within max_distance_m."""
        if not self.contains(x, y, margin_m=max_distance_m):
            raise WorldError(self.outside_message(role, x, y))
        # Brute force over the car edges: a few thousand polylines at most, and sumolib's
        # spatial index would need rtree (and warns when it is missing).
        candidates = []
        for edge in self.car_edges():
            xmin, ymin, xmax, ymax = edge.getBoundingBox()
            if not (
                xmin - max_distance_m <= x <= xmax + max_distance_m
                and ymin - max_distance_m <= y <= ymax + max_distance_m
            ):
                continue
            dist = min(
                sumolib.geomhelper.distancePointToPolygon((x, y), lane.getShape())
                for lane in edge.getLanes()
            )
            if dist <= max_distance_m:
                candidates.append((dist, edge.getID(), edge))
        if not candidates:
            raise WorldError(
                f"{role} at x={x:.0f} m, y={y:.0f} m has no road for cars within "
                f"{max_distance_m:.0f} m; move it onto a street or give an edge id"
            )
        return min(candidates, key=lambda c: (round(c[0], 3), c[1]))[2]

    def outside_message(self, role: str, x: float, y: float) -> str:
        """Why (x, y) is not usable: it lies outside the network, with the network's extent."""
        xmin, ymin, xmax, ymax = self.bounds_m
        extent = f"x {xmin:.0f}..{xmax:.0f} m, y {ymin:.0f}..{ymax:.0f} m"
        if self.net.hasGeoProj():
            lon0, lat0 = self.net.convertXY2LonLat(xmin, ymin)
            lon1, lat1 = self.net.convertXY2LonLat(xmax, ymax)
            extent += f" (longitude {lon0:.5f}..{lon1:.5f}, latitude {lat0:.5f}..{lat1:.5f})"
        return (
            f"{role} (x={x:.0f} m, y={y:.0f} m) lies outside network {self.path.name}, which "
            f"spans {extent}; give a position inside the network"
        )


@lru_cache(maxsize=4)
def load_network(path: pathlib.Path) -> SumoNetwork:
    """The network at `path`, read once per process (a world only reads it)."""
    return SumoNetwork(path)
