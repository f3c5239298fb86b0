"""A SUMO road network as the world needs it: edges and lanes, its extent, lon/lat → x/y.

The network is read once per process with sumolib (internal junction lanes included, because
the car's route passes through them).  Geo-conversion follows the network's own projection: the
shipped OpenStreetMap networks use UTM, which is implemented here so that pyproj is not needed;
other projections fall back to sumolib (which needs pyproj).
"""

from __future__ import annotations

import gzip
import math
import pathlib
import re
from dataclasses import dataclass
from functools import lru_cache

import sumolib
import sumolib.geomhelper

from .base import WorldError

CAR_CLASS = "passenger"
_LOCATION_RE = re.compile(r"<location\s([^>]*)/?>", re.S)
_ATTR_RE = re.compile(r'(\w+)="([^"]*)"')


@dataclass(frozen=True)
class Location:
    """The network's `<location>` element: how SUMO x/y relate to geographic coordinates."""

    net_offset_m: tuple[float, float]
    conv_boundary_m: tuple[float, float, float, float]
    orig_boundary: tuple[float, float, float, float]
    proj_parameter: str

    @property
    def is_geo(self) -> bool:
        """True when the network is geo-referenced (built from OSM or similar)."""
        return self.proj_parameter not in ("", "!")


def read_location(net_path: pathlib.Path) -> Location:
    """Parse `<location>` from the head of a (possibly gzipped) .net.xml without reading it all."""
    opener = gzip.open if str(net_path).endswith(".gz") else open
    with opener(net_path, "rt", encoding="utf-8", errors="replace") as fh:  # type: ignore[operator]
        head = fh.read(200_000)
    match = _LOCATION_RE.search(head)
    if match is None:
        raise WorldError(f"{net_path} has no <location> element; is it a SUMO .net.xml file?")
    attrs = dict(_ATTR_RE.findall(match.group(1)))

    def floats(key: str, n: int) -> tuple[float, ...]:
        values = tuple(float(v) for v in attrs.get(key, ",".join(["0"] * n)).split(","))
        return values if len(values) == n else (0.0,) * n

    return Location(net_offset_m=floats("netOffset", 2),  # type: ignore[arg-type]
                    conv_boundary_m=floats("convBoundary", 4),  # type: ignore[arg-type]
                    orig_boundary=floats("origBoundary", 4),  # type: ignore[arg-type]
                    proj_parameter=attrs.get("projParameter", "!"))


def utm_forward(lon_deg: float, lat_deg: float, zone: int, south: bool) -> tuple[float, float]:
    """WGS84 lon/lat (degrees) → UTM easting/northing (m), Krüger series to 6th order (mm-exact)."""
    a, f = 6378137.0, 1.0 / 298.257223563
    n = f / (2.0 - f)
    e = 2.0 * math.sqrt(n) / (1.0 + n)  # first eccentricity
    big_a = a / (1.0 + n) * (1.0 + n**2 / 4.0 + n**4 / 64.0 + n**6 / 256.0)
    alpha = (
        n / 2 - 2 * n**2 / 3 + 5 * n**3 / 16 + 41 * n**4 / 180 - 127 * n**5 / 288
        + 7891 * n**6 / 37800,
        13 * n**2 / 48 - 3 * n**3 / 5 + 557 * n**4 / 1440 + 281 * n**5 / 630
        - 1983433 * n**6 / 1935360,
        61 * n**3 / 240 - 103 * n**4 / 140 + 15061 * n**5 / 26880 + 167603 * n**6 / 181440,
        49561 * n**4 / 161280 - 179 * n**5 / 168 + 6601661 * n**6 / 7257600,
        34729 * n**5 / 80640 - 3418889 * n**6 / 1995840,
        212378941 * n**6 / 319334400,
    )
    phi = math.radians(lat_deg)
    lam = math.radians(lon_deg - (6.0 * zone - 183.0))
    t = math.sinh(math.atanh(math.sin(phi)) - e * math.atanh(e * math.sin(phi)))
    xi_p = math.atan2(t, math.cos(lam))
    eta_p = math.atanh(math.sin(lam) / math.sqrt(1.0 + t * t))
    xi = xi_p + sum(al * math.sin(2 * j * xi_p) * math.cosh(2 * j * eta_p)
                    for j, al in enumerate(alpha, start=1))
    eta = eta_p + sum(al * math.cos(2 * j * xi_p) * math.sinh(2 * j * eta_p)
                      for j, al in enumerate(alpha, start=1))
    k0 = 0.9996
    return 500000.0 + k0 * big_a * eta, (10_000_000.0 if south else 0.0) + k0 * big_a * xi


def _utm_zone(proj: str) -> tuple[int, bool] | None:
    """(zone, south) when `proj` is a plain WGS84 UTM proj string, else None."""
    params = dict(re.findall(r"\+(\w+)(?:=(\S+))?", proj))
    if params.get("proj") != "utm" or "zone" not in params:
        return None
    if params.get("ellps", "WGS84") != "WGS84" or params.get("datum", "WGS84") != "WGS84":
        return None
    return int(params["zone"]), "south" in params


class SumoNetwork:
    """A loaded network: sumolib net plus extent and geo-conversion."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        self.location = read_location(path)
        try:
            self.net = sumolib.net.readNet(str(path), withInternal=True, withPrograms=False)
        except Exception as exc:  # sumolib raises whatever its XML parser raises
            raise WorldError(f"cannot read SUMO network {path}: {exc}") from None
        xmin, ymin, xmax, ymax = self.net.getBoundary()
        self.bounds_m: tuple[float, float, float, float] = (xmin, ymin, xmax, ymax)
        self._utm = _utm_zone(self.location.proj_parameter)

    # --- geography ---------------------------------------------------------------------------

    def lonlat_to_xy(self, lon_deg: float, lat_deg: float) -> tuple[float, float]:
        """WGS84 longitude/latitude (degrees) → network x/y (m)."""
        if not self.location.is_geo:
            raise WorldError(f"network {self.path.name} is not geo-referenced (no projection); "
                             "give positions in network x/y metres or edge ids instead")
        if self._utm is not None:
            east, north = utm_forward(lon_deg, lat_deg, *self._utm)
            dx, dy = self.location.net_offset_m
            return east + dx, north + dy
        try:
            x, y = self.net.convertLonLat2XY(lon_deg, lat_deg)
        except ImportError:
            raise WorldError(f"network {self.path.name} uses the projection "
                             f"{self.location.proj_parameter!r}, which needs pyproj: "
                             "`pip install pyproj`, or give edge ids instead") from None
        return float(x), float(y)

    def contains(self, x: float, y: float, margin_m: float = 0.0) -> bool:
        """True when (x, y) lies within the network boundary enlarged by margin_m."""
        xmin, ymin, xmax, ymax = self.bounds_m
        return (xmin - margin_m <= x <= xmax + margin_m
                and ymin - margin_m <= y <= ymax + margin_m)

    # --- edges -------------------------------------------------------------------------------

    def car_edge(self, edge_id: str, role: str) -> sumolib.net.edge.Edge:
        """The normal edge `edge_id`, checked to exist and to allow cars; `role` names it."""
        if not self.net.hasEdge(edge_id):
            raise WorldError(f"{role} edge {edge_id!r} does not exist in network "
                             f"{self.path.name}; look the id up in sumo-gui or netedit "
                             "(edge ids are case-sensitive; internal ':' edges cannot be used)")
        edge = self.net.getEdge(edge_id)
        if edge.getFunction() == "internal":
            raise WorldError(f"{role} edge {edge_id!r} is a junction-internal edge; use a "
                             "normal edge")
        if not edge.allows(CAR_CLASS):
            raise WorldError(f"{role} edge {edge_id!r} does not allow cars (it is a footpath, "
                             "cycleway, rail, ...); choose a road edge")
        return edge

    def car_edges(self) -> list[sumolib.net.edge.Edge]:
        """Normal edges that allow cars, sorted by id (a deterministic order for drawing)."""
        edges = [e for e in self.net.getEdges(withInternal=False) if e.allows(CAR_CLASS)]
        return sorted(edges, key=lambda e: e.getID())

    def nearest_car_edge(self, x: float, y: float, role: str,
                         max_distance_m: float = 200.0) -> sumolib.net.edge.Edge:
        """The car edge closest to (x, y), within max_distance_m."""
        if not self.contains(x, y, margin_m=max_distance_m):
            raise WorldError(self.outside_message(role, x, y))
        # Brute force over the car edges: a few thousand polylines at most, and sumolib's
        # spatial index would need rtree (and warns when it is missing).
        candidates = []
        for edge in self.car_edges():
            xmin, ymin, xmax, ymax = edge.getBoundingBox()
            if not (xmin - max_distance_m <= x <= xmax + max_distance_m
                    and ymin - max_distance_m <= y <= ymax + max_distance_m):
                continue
            dist = min(sumolib.geomhelper.distancePointToPolygon((x, y), lane.getShape())
                       for lane in edge.getLanes())
            if dist <= max_distance_m:
                candidates.append((dist, edge.getID(), edge))
        if not candidates:
            raise WorldError(f"{role} at x={x:.0f} m, y={y:.0f} m has no road for cars within "
                             f"{max_distance_m:.0f} m; move it onto a street or give an edge id")
        return min(candidates, key=lambda c: (round(c[0], 3), c[1]))[2]

    def outside_message(self, role: str, x: float, y: float) -> str:
        """Why (x, y) is not usable: it lies outside the network, with the network's extent."""
        lon0, lat0, lon1, lat1 = self.location.orig_boundary
        xmin, ymin, xmax, ymax = self.bounds_m
        return (f"{role} (x={x:.0f} m, y={y:.0f} m) lies outside network {self.path.name}, which "
                f"spans x {xmin:.0f}..{xmax:.0f} m, y {ymin:.0f}..{ymax:.0f} m (longitude "
                f"{lon0:.5f}..{lon1:.5f}, latitude {lat0:.5f}..{lat1:.5f}); give a position "
                "inside the network")


@lru_cache(maxsize=4)
def load_network(path: pathlib.Path) -> SumoNetwork:
    """The network at `path`, read once per process (a world only reads it)."""
    return SumoNetwork(path)
