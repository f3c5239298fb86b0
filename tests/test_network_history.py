"""The network speed table and route profiles composed from it: closed forms and brute force."""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest

from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.history.network import (
    FORMAT,
    NetworkTable,
    NetworkTableError,
    SpeedAccumulator,
    compose_route_profile,
    merge_frames,
    read_table,
    route_cells,
    write_table,
)
from rdv_sumo.worlds.sumo.route import EdgeSpan, JunctionSpan

BIN_M = 20.0


@dataclass(frozen=True)
class FakeRoute:
    edge_spans: tuple[EdgeSpan, ...]
    junction_spans: tuple[JunctionSpan, ...]

    @property
    def length_m(self) -> float:
        return self.edge_spans[-1].theta_end_m


def make_route(lengths_m=(200.0, 150.0, 95.0), junction_m=10.0, shape_scale=1.0) -> FakeRoute:
    """Edges e0, e1, … of the given SUMO lengths (drawn `shape_scale` times as long) joined by
    junctions of internal edges :j0_0, :j1_0, … of `junction_m`."""
    edges, junctions, theta = [], [], 0.0
    for k, length in enumerate(lengths_m):
        end = theta + length * shape_scale
        edges.append(EdgeSpan(f"e{k}", f"e{k}_0", theta, end, length, 13.9, 3.2))
        theta = end
        if k < len(lengths_m) - 1:
            lane = f":j{k}_0_0"
            junctions.append(
                JunctionSpan(theta, theta + junction_m, junction_m, 8.0, {lane: (0.0, junction_m)})
            )
            theta += junction_m
    return FakeRoute(tuple(edges), tuple(junctions))


def table_of(speed, route: FakeRoute, time_bins_s=(0.0,), count=100) -> NetworkTable:
    """A table of every cell of `route`: speed(edge, bin, time_bin) m/s, `count` samples."""
    rows = []
    for span in route.edge_spans:
        for j in range(math.ceil(span.lane_length_m / BIN_M - 1e-9)):
            for tb in range(len(time_bins_s)):
                rows.append((span.edge_id, j, tb, count, speed(span.edge_id, j, tb), 1.0))
    for k, _ in enumerate(route.junction_spans):
        for tb in range(len(time_bins_s)):
            rows.append((f":j{k}_0", 0, tb, count, speed(f":j{k}_0", 0, tb), 1.0))
    frame = pd.DataFrame(rows, columns=["edge", "bin", "time_bin", "count", "mean_mps", "std_mps"])
    meta = {"format": FORMAT, "bin_m": BIN_M, "time_bins_s": list(time_bins_s)}
    return NetworkTable(frame, meta)


FLAT = TabulatedProfile(np.array([0.0, 1.0]), np.array([5.0, 5.0]), np.array([0.5, 0.5]))


def compose(route, table, depart_theta_m=5.1, **kw):
    return compose_route_profile(
        route,
        table,
        depart_time_s=kw.pop("depart_time_s", 300.0),
        depart_theta_m=depart_theta_m,
        fallback=kw.pop("fallback", FLAT),
        **kw,
    )


def test_constant_speed_table_drives_theta_equal_v_t() -> None:
    route = make_route()
    composed = compose(route, table_of(lambda *_: 10.0, route))
    t = np.array([0.0, 3.0, 17.5, 40.0])
    np.testing.assert_allclose(composed.theta_at(t), 5.1 + 10.0 * t, atol=1e-9)
    assert composed.travel_time_s == pytest.approx((route.length_m - 5.1) / 10.0, abs=1e-9)
    n_cells = len(route_cells(route, BIN_M))
    assert composed.sources == {"movement": 0, "cell": n_cells, "edge": 0, "limits": 0}
    np.testing.assert_allclose(composed.profile.mean(np.arange(0.0, 40.0)), 10.0, atol=1e-9)


def test_a_slow_bin_costs_its_length_over_its_speed() -> None:
    route = make_route()
    table = table_of(lambda e, j, tb: 2.0 if (e, j) == ("e1", 7) else 10.0, route)
    composed = compose(route, table, depart_theta_m=0.0)
    # e1's bin 7 is its last: [140, 150) m, 10 m long; everything else at 10 m/s
    expected = (route.length_m - 10.0) / 10.0 + 10.0 / 2.0
    assert composed.travel_time_s == pytest.approx(expected, abs=1e-9)
    assert expected == pytest.approx(50.5)


def test_speeds_scale_with_the_drawn_shape() -> None:
    """θ counts the drawn shape: a lane drawn 1.25 × its SUMO length is crossed at 1.25 × v."""
    route = make_route(shape_scale=1.25)
    composed = compose(route, table_of(lambda *_: 8.0, route), depart_theta_m=0.0)
    edge_m = sum(s.lane_length_m for s in route.edge_spans)
    junction_m = 10.0 * len(route.junction_spans)
    assert composed.travel_time_s == pytest.approx((edge_m + junction_m) / 8.0, abs=1e-9)


def test_fallbacks_the_edge_mean_then_the_speed_limit_walk() -> None:
    route = make_route()
    table = table_of(lambda e, j, tb: 4.0 if (e, j) == ("e0", 9) else 10.0, route)
    sparse = table.frame.copy()
    sparse.loc[(sparse["edge"] == "e0") & (sparse["bin"] == 9), "count"] = 5  # too few
    sparse = sparse[sparse["edge"] != "e2"]  # never driven
    table = NetworkTable(sparse.reset_index(drop=True), table.meta)
    composed = compose(route, table, depart_theta_m=0.0)
    # e0 bin 9 takes e0's pooled mean (9 bins of 100 samples at 10, one of 5 at 4 m/s)
    e0_mean = (900 * 10.0 + 5 * 4.0) / 905
    expected = 180.0 / 10.0 + 20.0 / e0_mean + 10.0 / 10.0 + 150.0 / 10.0 + 10.0 / 10.0 + 95.0 / 5.0
    assert composed.travel_time_s == pytest.approx(expected, abs=1e-9)
    assert composed.sources == {"movement": 0, "cell": 9 + 2 + 8, "edge": 1, "limits": 5}


def test_the_time_bin_is_the_one_the_car_is_in_when_it_gets_there() -> None:
    """Brute force: a tiny-step walker reading the table where and when it is."""
    route = make_route(lengths_m=(400.0, 300.0, 250.0))
    bins = (0.0, 320.0, 340.0)
    table = table_of(lambda e, j, tb: (12.0, 6.0, 9.0)[tb] + 0.1 * j, route, time_bins_s=bins)
    composed = compose(route, table, depart_theta_m=0.0, depart_time_s=300.0)
    cells = route_cells(route, BIN_M)
    theta, t, dt = 0.0, 0.0, 1e-3
    cell = None
    while theta < route.length_m:
        if cell is None or theta >= cell.theta_end_m:  # a new cell: its time bin from now on
            cell = next(c for c in cells if c.theta_start_m <= theta < c.theta_end_m)
            tb = int(np.searchsorted(bins, 300.0 + t, side="right") - 1)
        if cell.bin is None:
            v = table.edges(cell.edges, tb)[1]
        else:
            v = table.cell(cell.edges[0], cell.bin, tb)[1]
        theta += v * dt
        t += dt
    assert composed.travel_time_s == pytest.approx(t, abs=0.01)
    assert composed.travel_time_s > 1000.0 / 12.9  # slower than the first bin throughout


def test_the_profile_integrates_back_to_theta() -> None:
    route = make_route(lengths_m=(400.0, 300.0, 250.0))
    table = table_of(lambda e, j, tb: 10.5 - (j % 4) * 2.5, route)
    composed = compose(route, table, depart_theta_m=5.1, accel_mps2=2.6)
    prof = composed.profile
    t = prof.t_s
    integral = 5.1 + np.concatenate(
        [[0.0], np.cumsum(0.5 * (prof.mean_mps[1:] + prof.mean_mps[:-1]))]
    )
    # within a quarter sample of the largest speed change (7.5 m/s): 1.9 m
    assert np.max(np.abs(integral - composed.theta_at(t))) < 7.5 / 4
    # the start-up from rest: θ − θ₀ = a t²/2 over the first metres (the first cell: 10.5 m/s)
    assert prof.mean_mps[0] < 3.0
    d = composed.theta_nodes_m[:4] - 5.1
    np.testing.assert_allclose(composed.t_nodes_s[:4], np.sqrt(2.0 * d / 2.6), atol=1e-12)
    assert d[3] == pytest.approx(3 * 14.9 / 15)  # the first cell, 14.9 m, in 1 m pieces


def test_accumulator_bins_like_brute_force_and_merges_exactly() -> None:
    rng = np.random.default_rng(0)
    edges, lengths = ["a", "b", ":j_0"], [95.0, 40.0, 12.0]
    n = 5000
    e = rng.integers(3, size=n)
    pos = rng.uniform(0, 1, n) * np.array(lengths)[e]
    v = rng.uniform(0, 14, n)
    t = rng.uniform(0, 1000, n)
    acc = SpeedAccumulator(edges, lengths, bin_m=20.0, time_bins_s=(0.0, 400.0))
    half = SpeedAccumulator(edges, lengths, bin_m=20.0, time_bins_s=(0.0, 400.0))
    other = SpeedAccumulator(edges, lengths, bin_m=20.0, time_bins_s=(0.0, 400.0))
    for i in range(0, n, 250):
        s = slice(i, i + 250)
        acc.add(e[s], pos[s], v[s], t[s])
        (half if i % 500 == 0 else other).add(e[s], pos[s], v[s], t[s])
    got = acc.frame()
    brute = (
        pd.DataFrame(
            {
                "edge": np.array(edges)[e],
                "bin": np.minimum(pos // 20, np.ceil(np.array(lengths)[e] / 20) - 1).astype(int),
                "time_bin": (t >= 400).astype(int),
                "v": v,
            }
        )
        .groupby(["edge", "bin", "time_bin"])["v"]
        .agg(["size", "mean", lambda x: x.std(ddof=0)])
        .reset_index()
    )
    assert len(got) == len(brute) == 5 * 2 + 2 * 2 + 1 * 2
    np.testing.assert_array_equal(got["count"], brute["size"])
    np.testing.assert_allclose(got["mean_mps"], brute["mean"], rtol=1e-12)
    np.testing.assert_allclose(got["std_mps"], brute["<lambda_0>"], rtol=1e-9)
    merged = merge_frames([half.frame(), other.frame()])
    np.testing.assert_array_equal(merged["count"], got["count"])
    np.testing.assert_allclose(merged["mean_mps"], got["mean_mps"], rtol=1e-12)
    np.testing.assert_allclose(merged["std_mps"], got["std_mps"], rtol=1e-9)


def test_coarse_bins_are_refused() -> None:
    with pytest.raises(ValueError, match="position bin"):
        SpeedAccumulator(["a"], [100.0], bin_m=50.0, time_bins_s=(0.0,))
    with pytest.raises(ValueError, match="strictly increasing"):
        SpeedAccumulator(["a"], [100.0], bin_m=20.0, time_bins_s=(0.0, 0.0))


def test_table_round_trip_and_a_foreign_file(tmp_path: pathlib.Path) -> None:
    route = make_route()
    table = table_of(lambda e, j, tb: 7.0 + j, route)
    table.meta["network_sha256"] = "ab" * 32
    write_table(tmp_path / "t.parquet", table)
    back = read_table(tmp_path / "t.parquet")
    assert back.meta == table.meta
    pd.testing.assert_frame_equal(back.frame, table.frame, check_dtype=False)
    assert back.cell("e1", 3, 0) == (100, 10.0, 1.0)
    pd.DataFrame({"x": [1]}).to_parquet(tmp_path / "other.parquet")
    with pytest.raises(NetworkTableError, match="--network-table"):
        read_table(tmp_path / "other.parquet")


def test_the_routes_own_movement_comes_first() -> None:
    """Cars on e0 turning to e1 queue in e0's last bin; the pooled bin is faster (the through
    traffic), and the route, which turns to e1, reads its movement's rows where they have
    enough samples."""
    route = make_route()
    table = table_of(lambda *_: 10.0, route)
    turning = pd.DataFrame(
        {
            "edge": ["e0>e1", "e0>e1", "e1>e2"],
            "bin": [9, 8, 0],
            "time_bin": [0, 0, 0],
            "count": [50, 50, 10],
            "mean_mps": [2.0, 5.0, 1.0],
            "std_mps": [0.5, 0.5, 0.5],
        }
    )
    table = NetworkTable(pd.concat([table.frame, turning], ignore_index=True), table.meta)
    composed = compose(route, table, depart_theta_m=0.0)
    # e1>e2 has too few samples: e1's bin 0 is the pooled 10 m/s
    expected = (route.length_m - 40.0) / 10.0 + 20.0 / 2.0 + 20.0 / 5.0
    assert composed.travel_time_s == pytest.approx(expected, abs=1e-9)
    assert composed.sources["movement"] == 2
