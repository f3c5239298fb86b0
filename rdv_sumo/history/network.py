"""Network-wide historical speeds: one table for every car edge, and any route's θ̇_h from it.

Pure numpy/pandas (no SUMO): the SUMO side (`rdv_sumo.history.network_make`) feeds samples in.

The table.  Per (edge, position bin, time-of-day bin): the number of samples, their mean speed
and its spread (population standard deviation, ddof = 0, so that partial tables merge exactly).
A *sample* is one vehicle in one SUMO step: its edge (internal junction edges included), its
position along the lane (m, SUMO lane-length units) and its speed (m/s).  On a normal edge it
counts twice: for the edge, and for the edge's *movement* towards the vehicle's next route
edge, whose rows are named `movement_id(edge, next_edge)` ("edge>next").  Position bins are
[j·bin_m, (j + 1)·bin_m) along the edge, the last one running to the edge's end; time bins are
[time_bins_s[i], time_bins_s[i + 1]) of SUMO time, the last one open.  Because every vehicle is
sampled once per step, the samples in a bin weigh each car by the time it spent there, so the
bin's mean speed is Σ distance / Σ time over the cars that crossed it, and bin length / mean is
their mean time to cross it (stops at a light's queue included).

Composing a route's profile (`compose_route_profile`).  The route is walked cell by cell from
the car's departure θ: a cell is the part of a route edge that one position bin covers (θ =
θ_start + lane position · scale, scale = edge span / lane length, as `RouteTracker` locates the
car), or the junction between two edges (all its internal edges pooled).  Each cell's speed is,
in order of preference, each when it has at least `min_samples` samples in the time bin the car
is in when it gets there (departure time + time driven so far):

1. the bin's mean over the cars whose route goes on to the same next edge as the route's (the
   *movement*: a left-turn queue is not the through lanes' flow);
2. the bin's mean over all cars (for a junction: its internal edges pooled);
3. the edge's own mean over all its bins;
4. the speed-limit walk the world computes (`SumoWorld.default_profile`) at the cell's middle.

Speeds are floored at `MIN_SPEED_MPS` (a cell every car stood still in still has to be left),
and capped by acceleration from the departure speed, √(v₀² + 2a(θ − θ₀)), as the car starts
from rest whatever the through traffic does there (only from the departure: after a queue the
next cells' means already hold the cars accelerating away).  Then dt = dθ / v(θ) gives θ(t), exact for
speeds constant per cell, and θ̇_h(t) is tabulated on a regular grid as the mean speed over the
sample interval around each grid time, so that the profile's integral (trapezoids, as ψ is
integrated) meets θ(t) at the grid times to within a quarter sample of one speed change.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pandas as pd
import pyarrow as pa

from rdv_sumo.core.profile import HistoricalProfile, TabulatedProfile
from rdv_sumo.errors import UserError
from rdv_sumo.outputs import read_parquet_with_header, write_parquet_with_header

FORMAT = "rdv_sumo.network_history/1"
MODEL_VERSION = 2
"""Bumped whenever what a table holds or how it is measured changes: it is part of the cache key."""

METADATA_KEY = b"rdv_sumo.network_history"
DEFAULT_BIN_M = 20.0
MAX_BIN_M = 25.0  # coarser bins smear a light's queue over the approach
DEFAULT_MIN_SAMPLES = 30
MIN_SPEED_MPS = 0.5
TABLE_COLUMNS = ("edge", "bin", "time_bin", "count", "mean_mps", "std_mps")
_SCHEMA = pa.schema(
    [
        ("edge", pa.string()),
        ("bin", pa.int32()),
        ("time_bin", pa.int32()),
        ("count", pa.int64()),
        ("mean_mps", pa.float64()),
        ("std_mps", pa.float64()),
    ]
)


class NetworkTableError(UserError):
    """A file is not a network speed table, or not a readable one."""


# ----------------------------------------------------------------------------------------------
# Time bins
# ----------------------------------------------------------------------------------------------


def check_time_bins(time_bins_s: Sequence[float]) -> tuple[float, ...]:
    """Bin starts in SUMO time (s), strictly increasing, the first one ≥ 0; each bin runs to
    the next start, the last one is open."""
    bins = tuple(float(b) for b in time_bins_s)
    if not bins:
        raise ValueError("time_bins_s needs at least one bin start, e.g. [0]")
    if bins[0] < 0 or not all(math.isfinite(b) for b in bins):
        raise ValueError(f"time_bins_s must be finite and not negative, got {list(bins)}")
    if any(b >= c for b, c in zip(bins, bins[1:])):
        raise ValueError(f"time_bins_s must be strictly increasing, got {list(bins)}")
    return bins


def time_bin_index(time_bins_s: Sequence[float], time_s: np.ndarray | float) -> np.ndarray:
    """The bin of each SUMO time; times before the first start count to the first bin."""
    starts = np.asarray(time_bins_s, dtype=float)
    return np.clip(np.searchsorted(starts, time_s, side="right") - 1, 0, len(starts) - 1)


# ----------------------------------------------------------------------------------------------
# Binning samples online
# ----------------------------------------------------------------------------------------------


class SpeedAccumulator:
    """Counts, sums and sums of squares of speed per (edge, position bin, time bin), in dense
    arrays sized from the edges' lengths up front, so memory does not grow with the samples."""

    def __init__(
        self,
        edges: Sequence[str],
        lengths_m: Sequence[float],
        *,
        bin_m: float,
        time_bins_s: Sequence[float],
    ) -> None:
        if not 0 < bin_m <= MAX_BIN_M:
            raise ValueError(f"the position bin must lie in (0, {MAX_BIN_M:g}] m, got {bin_m!r}")
        self.edges = tuple(edges)
        self.index = {e: i for i, e in enumerate(self.edges)}
        self.bin_m = float(bin_m)
        self.time_bins_s = check_time_bins(time_bins_s)
        lengths = np.asarray(lengths_m, dtype=float)
        if lengths.shape != (len(self.edges),):
            raise ValueError("one length per edge is needed")
        self.bins_per_edge = np.maximum(1, np.ceil(lengths / self.bin_m - 1e-9)).astype(np.int64)
        self.offset = np.concatenate([[0], np.cumsum(self.bins_per_edge)[:-1]])
        size = int(self.bins_per_edge.sum()) * len(self.time_bins_s)
        self.count = np.zeros(size, dtype=np.int64)
        self.sum = np.zeros(size)
        self.sum_sq = np.zeros(size)

    def add(
        self,
        edge_index: np.ndarray,
        pos_m: np.ndarray,
        speed_mps: np.ndarray,
        time_s: np.ndarray | float,
    ) -> None:
        """Add samples: edge indices (into `edges`), lane positions (m), speeds (m/s) and SUMO
        times (s; one time for all is fine)."""
        e = np.asarray(edge_index, dtype=np.int64)
        if e.size == 0:
            return
        j = np.clip(
            np.floor(np.asarray(pos_m, dtype=float) / self.bin_m).astype(np.int64),
            0,
            self.bins_per_edge[e] - 1,
        )
        tb = time_bin_index(self.time_bins_s, np.broadcast_to(time_s, e.shape))
        key = (self.offset[e] + j) * len(self.time_bins_s) + tb
        v = np.asarray(speed_mps, dtype=float)
        n = len(self.count)
        self.count += np.bincount(key, minlength=n)
        self.sum += np.bincount(key, weights=v, minlength=n)
        self.sum_sq += np.bincount(key, weights=v * v, minlength=n)

    def frame(self) -> pd.DataFrame:
        """The bins with samples, as TABLE_COLUMNS, sorted by edge id, bin and time bin."""
        nt = len(self.time_bins_s)
        (keys,) = np.nonzero(self.count)
        cell, tb = np.divmod(keys, nt)
        edge = np.searchsorted(self.offset, cell, side="right") - 1
        frame = _stats_frame(
            np.asarray(self.edges, dtype=object)[edge],
            cell - self.offset[edge],
            tb,
            self.count[keys],
            self.sum[keys],
            self.sum_sq[keys],
        )
        return frame.sort_values(["edge", "bin", "time_bin"], kind="stable", ignore_index=True)


def _stats_frame(edge, bin_, time_bin, count, total, total_sq) -> pd.DataFrame:
    count = np.asarray(count, dtype=np.int64)
    mean = np.asarray(total, dtype=float) / count
    var = np.maximum(np.asarray(total_sq, dtype=float) / count - mean**2, 0.0)
    return pd.DataFrame(
        {
            "edge": pd.Series(edge, dtype=object),
            "bin": np.asarray(bin_, dtype=np.int32),
            "time_bin": np.asarray(time_bin, dtype=np.int32),
            "count": count,
            "mean_mps": mean,
            "std_mps": np.sqrt(var),
        }
    )


def merge_frames(frames: Sequence[pd.DataFrame]) -> pd.DataFrame:
    """Tables of the same bins (e.g. one per SUMO run) as one, exactly as if binned together."""
    frames = [f for f in frames if not f.empty]
    if not frames:
        return _stats_frame([], [], [], [], [], [])
    both = pd.concat(frames, ignore_index=True)
    n = both["count"].to_numpy(dtype=float)
    both = both.assign(
        _sum=n * both["mean_mps"], _sq=n * (both["std_mps"] ** 2 + both["mean_mps"] ** 2)
    )
    g = both.groupby(["edge", "bin", "time_bin"], sort=True).agg(
        count=("count", "sum"), _sum=("_sum", "sum"), _sq=("_sq", "sum")
    )
    g = g.reset_index()
    return _stats_frame(g["edge"], g["bin"], g["time_bin"], g["count"], g["_sum"], g["_sq"])


# ----------------------------------------------------------------------------------------------
# The table
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class NetworkTable:
    """Speeds by (edge, position bin, time bin) (TABLE_COLUMNS) and the header: format,
    network (name, file, sha256), key (the cache key of what it was made from), model version,
    SUMO version, bin_m, time_bins_s, runs and their seeds."""

    frame: pd.DataFrame
    meta: dict[str, Any]
    _cells: dict = field(init=False, repr=False)
    _edges: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        f = self.frame
        cells = {
            (e, int(b), int(t)): (int(n), float(m), float(s))
            for e, b, t, n, m, s in zip(
                f["edge"], f["bin"], f["time_bin"], f["count"], f["mean_mps"], f["std_mps"]
            )
        }
        pooled = merge_frames([f.assign(bin=0)]) if not f.empty else f
        edges = {
            (e, int(t)): (int(n), float(m), float(s))
            for e, t, n, m, s in zip(
                pooled["edge"],
                pooled["time_bin"],
                pooled["count"],
                pooled["mean_mps"],
                pooled["std_mps"],
            )
        }
        object.__setattr__(self, "_cells", cells)
        object.__setattr__(self, "_edges", edges)

    @property
    def bin_m(self) -> float:
        return float(self.meta["bin_m"])

    @property
    def time_bins_s(self) -> tuple[float, ...]:
        return tuple(float(b) for b in self.meta["time_bins_s"])

    def cell(self, edge: str, bin_index: int, time_bin: int) -> tuple[int, float, float]:
        """(count, mean m/s, std m/s) of one bin; (0, nan, nan) without samples."""
        return self._cells.get((edge, int(bin_index), int(time_bin)), (0, math.nan, math.nan))

    def edge(self, edge: str, time_bin: int) -> tuple[int, float, float]:
        """(count, mean, std) of all an edge's bins together in one time bin."""
        return self._edges.get((edge, int(time_bin)), (0, math.nan, math.nan))

    def edges(self, edge_ids: Sequence[str], time_bin: int) -> tuple[int, float, float]:
        """(count, mean, std) of several edges pooled (a junction's internal edges)."""
        rows = [self.edge(e, time_bin) for e in edge_ids]
        rows = [r for r in rows if r[0] > 0]
        if not rows:
            return 0, math.nan, math.nan
        n = np.array([r[0] for r in rows], dtype=float)
        m = np.array([r[1] for r in rows])
        s = np.array([r[2] for r in rows])
        mean = float(np.sum(n * m) / n.sum())
        var = float(np.sum(n * (s**2 + m**2)) / n.sum() - mean**2)
        return int(n.sum()), mean, math.sqrt(max(var, 0.0))


def write_table(path: pathlib.Path, table: NetworkTable) -> None:
    """One Parquet file (zstd), the header as schema metadata; written atomically."""
    frame = table.frame[list(TABLE_COLUMNS)]
    write_parquet_with_header(pathlib.Path(path), frame, _SCHEMA, table.meta, METADATA_KEY)


def read_table(path: pathlib.Path) -> NetworkTable:
    """A table written by write_table; NetworkTableError when the file is not one."""
    path = pathlib.Path(path)
    try:
        arrow, meta = read_parquet_with_header(path, METADATA_KEY)
    except (OSError, pa.ArrowException) as exc:
        raise NetworkTableError(f"{path} is not a readable Parquet file: {exc}") from None
    how = "make one with `rdv-sumo history SCENARIO --network-table`"
    if meta is None:
        raise NetworkTableError(f"{path} is not a network speed table (no header); {how}")
    if meta.get("format") != FORMAT:
        raise NetworkTableError(
            f"{path} has network table format {meta.get('format')!r}; this version reads "
            f"{FORMAT!r}: {how}"
        )
    frame = arrow.to_pandas()
    frame["edge"] = frame["edge"].astype(object)
    return NetworkTable(frame[list(TABLE_COLUMNS)], meta)


# ----------------------------------------------------------------------------------------------
# Composing a route's profile
# ----------------------------------------------------------------------------------------------


class _EdgeSpan(Protocol):
    edge_id: str
    theta_start_m: float
    theta_end_m: float
    lane_length_m: float


class _JunctionSpan(Protocol):
    theta_start_m: float
    theta_end_m: float
    chain_length_m: float
    internal_lanes: dict[str, tuple[float, float]]


class RouteLike(Protocol):
    """What composing needs of a route (`rdv_sumo.worlds.sumo.route.RouteGeometry`)."""

    edge_spans: Sequence[_EdgeSpan]
    junction_spans: Sequence[_JunctionSpan]

    @property
    def length_m(self) -> float: ...


@dataclass(frozen=True)
class Cell:
    """One piece of the route: θ range (m), the table keys it reads and the θ per lane metre."""

    theta_start_m: float
    theta_end_m: float
    edges: tuple[str, ...]
    bin: int | None  # None: the edges pooled (a junction)
    scale: float
    movement: str | None = None  # the edge's rows of the cars turning where the route turns


def movement_id(edge: str, next_edge: str) -> str:
    """The table's `edge` of the cars on `edge` whose route goes on to `next_edge`."""
    return f"{edge}>{next_edge}"


def route_cells(route: RouteLike, bin_m: float) -> list[Cell]:
    """The route's cells in driving order (see the module docstring)."""
    cells = []
    spans = route.edge_spans
    for k, span in enumerate(spans):
        length = max(span.lane_length_m, 1e-9)
        scale = (span.theta_end_m - span.theta_start_m) / length
        bins = max(1, math.ceil(length / bin_m - 1e-9))
        turn = movement_id(span.edge_id, spans[k + 1].edge_id) if k + 1 < len(spans) else None
        for j in range(bins):
            lo, hi = j * bin_m, min((j + 1) * bin_m, length)
            cells.append(
                Cell(
                    span.theta_start_m + lo * scale,
                    span.theta_start_m + hi * scale,
                    (span.edge_id,),
                    j,
                    scale,
                    turn,
                )
            )
        if k < len(route.junction_spans):
            junction = route.junction_spans[k]
            if junction.theta_end_m > junction.theta_start_m:
                internal = tuple(
                    sorted({lane.rsplit("_", 1)[0] for lane in junction.internal_lanes})
                )
                scale = (junction.theta_end_m - junction.theta_start_m) / max(
                    junction.chain_length_m, 1e-9
                )
                cells.append(
                    Cell(junction.theta_start_m, junction.theta_end_m, internal, None, scale)
                )
    return cells


@dataclass(frozen=True, eq=False)
class ComposedRoute:
    """A route's composed history: θ(t) through the nodes (t since departure, s; θ, m), exact
    for the speeds used, the profile sampled from it, and how many cells each rule supplied
    (`sources`: movement, cell, edge, limits)."""

    t_nodes_s: np.ndarray
    theta_nodes_m: np.ndarray
    profile: TabulatedProfile
    sources: dict[str, int]
    clock_offset_s: float = 0.0

    @property
    def travel_time_s(self) -> float:
        """Time from the departure θ to the end of the route."""
        return float(self.t_nodes_s[-1])

    def theta_at(self, t_s: np.ndarray | float) -> np.ndarray:
        """θ (m) at time t since departure (held at the route's end afterwards)."""
        return np.interp(t_s, self.t_nodes_s, self.theta_nodes_m)

    def time_at(self, theta_m: np.ndarray | float) -> np.ndarray:
        """When θ is reached (s since departure)."""
        return np.interp(theta_m, self.theta_nodes_m, self.t_nodes_s)


def _theta_of_profile(
    profile: HistoricalProfile, depart_theta_m: float, end_theta_m: float, sample_s: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """(θ nodes, speed at them) of a profile driven from `depart_theta_m`, by trapezoids."""
    t = np.arange(0.0, 7200.0, sample_s)
    v = np.asarray(profile.mean(t), dtype=float)
    theta = depart_theta_m + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * sample_s)])
    stop = int(np.searchsorted(theta, end_theta_m, side="right")) + 1
    theta, v = theta[:stop], v[:stop]
    keep = np.concatenate([[True], np.diff(theta) > 0])  # θ must increase for interpolation
    return theta[keep], v[keep]


def compose_route_profile(
    route: RouteLike,
    table: NetworkTable,
    *,
    depart_time_s: float,
    depart_theta_m: float,
    fallback: HistoricalProfile,
    depart_speed_mps: float = 0.0,
    accel_mps2: float | None = None,
    min_samples: int = DEFAULT_MIN_SAMPLES,
    step_m: float = 1.0,
    sample_s: float = 1.0,
    clock_offset_s: float = 0.0,
) -> ComposedRoute:
    """θ̇_h(t) of a car departing at SUMO time `depart_time_s` from θ = `depart_theta_m` (see
    the module docstring for the rules; `fallback` is the route's speed-limit profile from the
    same departure, `accel_mps2` None for no start-up cap).  The profile's clock starts at
    `clock_offset_s`, as the world's observations do."""
    end = float(route.length_m)
    if end - depart_theta_m < 2.0 * step_m:  # a route hardly longer than the car
        flat = TabulatedProfile(np.array([0.0, sample_s]) + clock_offset_s, np.zeros(2))
        return ComposedRoute(
            np.array([0.0, 0.0]), np.array([depart_theta_m, end]), flat, {}, clock_offset_s
        )
    fb_theta, fb_speed = _theta_of_profile(fallback, depart_theta_m, end)
    fb_std = _fallback_std(fallback, fb_theta, fb_speed)
    cells = [c for c in route_cells(route, table.bin_m) if c.theta_end_m > depart_theta_m]
    t_nodes, theta_nodes, std_nodes = [0.0], [float(depart_theta_m)], []
    sources = {"movement": 0, "cell": 0, "edge": 0, "limits": 0}
    t = 0.0
    for cell in cells:
        tb = int(time_bin_index(table.time_bins_s, depart_time_s + t))
        # a junction's cell is its internal edges pooled: the cell's own data, no edge rule
        n, source = 0, "movement"
        if cell.movement is not None:
            n, mean, std = table.cell(cell.movement, cell.bin, tb)
        if n < min_samples:
            source = "cell"
            if cell.bin is None:
                n, mean, std = table.edges(cell.edges, tb)
            else:
                n, mean, std = table.cell(cell.edges[0], cell.bin, tb)
        if n < min_samples and cell.bin is not None:
            n, mean, std = table.edges(cell.edges, tb)
            source = "edge"
        lo = max(cell.theta_start_m, depart_theta_m)
        hi = min(cell.theta_end_m, end)
        if hi <= lo:
            continue
        if n < min_samples:
            mid = 0.5 * (lo + hi)
            v_cell = float(np.interp(mid, fb_theta, fb_speed))
            s_cell = float(np.interp(mid, fb_theta, fb_std))
            source = "limits"
        else:
            v_cell, s_cell = mean * cell.scale, std * cell.scale
        sources[source] += 1
        v_cell = max(v_cell, MIN_SPEED_MPS)
        pieces = max(1, math.ceil((hi - lo) / step_m - 1e-9))
        edges_m = np.linspace(lo, hi, pieces + 1)
        dt = np.diff(edges_m) / v_cell
        if accel_mps2 is not None:
            dt = _start_up_times(
                edges_m - depart_theta_m,
                v_cell,
                depart_speed_mps=depart_speed_mps,
                accel_mps2=accel_mps2,
            )
        t_piece = t + np.cumsum(dt)
        t_nodes.extend(t_piece.tolist())
        theta_nodes.extend(edges_m[1:].tolist())
        std_nodes.extend([s_cell] * pieces)
        t = float(t_piece[-1])
    t_arr, theta_arr = np.asarray(t_nodes), np.asarray(theta_nodes)
    profile = _sampled_profile(t_arr, theta_arr, np.asarray(std_nodes), sample_s, clock_offset_s)
    return ComposedRoute(t_arr, theta_arr, profile, sources, clock_offset_s)


def profile_route(profile: HistoricalProfile, depart_theta_m: float, end_m: float) -> ComposedRoute:
    """Any profile (the speed-limit walk) as the θ(t) of a car driving it from
    `depart_theta_m` to `end_m`, to score beside a composed one."""
    theta, v = _theta_of_profile(profile, depart_theta_m, end_m)
    dt = 2.0 * np.diff(theta) / np.maximum(v[1:] + v[:-1], 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return ComposedRoute(t, np.minimum(theta, end_m), profile, {})


def _start_up_times(
    distance_m: np.ndarray, v_cell: float, *, depart_speed_mps: float, accel_mps2: float
) -> np.ndarray:
    """Time over each piece between the distances (m from the departure) at speed
    min(v_cell, √(v₀² + 2a·distance)), exactly: where the start-up speed is the lesser the car
    is accelerating uniformly, τ(d) = (√(v₀² + 2ad) − v₀) / a."""
    v0, a = float(depart_speed_mps), float(accel_mps2)
    switch = max((v_cell**2 - v0**2) / (2.0 * a), 0.0)  # where the start-up reaches v_cell

    def tau(d: np.ndarray) -> np.ndarray:
        return (np.sqrt(v0**2 + 2.0 * a * d) - v0) / a

    lo, hi = distance_m[:-1], distance_m[1:]
    mid = np.clip(switch, lo, hi)  # the pieces' split at the switch
    return (tau(mid) - tau(lo)) + (hi - mid) / v_cell


def _fallback_std(
    fallback: HistoricalProfile, fb_theta: np.ndarray, fb_speed: np.ndarray
) -> np.ndarray:
    """The fallback profile's spread at its θ nodes (its own std at the time it is there)."""
    dt = 2.0 * np.diff(fb_theta) / np.maximum(fb_speed[1:] + fb_speed[:-1], 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return np.asarray(fallback.std(t), dtype=float)


def _sampled_profile(
    t_nodes: np.ndarray,
    theta_nodes: np.ndarray,
    piece_std: np.ndarray,
    sample_s: float,
    clock_offset_s: float,
) -> TabulatedProfile:
    """θ̇_h on the grid k·sample_s: the mean speed over [t_k − s/2, t_k + s/2] (over [0, s/2]
    at k = 0), so that the trapezoid rule on the samples integrates back to θ(t)."""
    grid = np.arange(0.0, t_nodes[-1] + sample_s, sample_s)
    lo = np.maximum(grid - 0.5 * sample_s, 0.0)
    hi = grid + 0.5 * sample_s
    mean = (np.interp(hi, t_nodes, theta_nodes) - np.interp(lo, t_nodes, theta_nodes)) / (hi - lo)
    piece = np.clip(np.searchsorted(t_nodes, grid, side="right") - 1, 0, len(piece_std) - 1)
    std = piece_std[piece] if len(piece_std) else np.zeros_like(grid)
    return TabulatedProfile(grid + clock_offset_s, mean, std)
