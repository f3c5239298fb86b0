"""The car's route p(θ): a map from the path parameter θ (m) to a point in the plane (m).

Two forms: the paper's analytic straight road, and a polyline parameterised by arc length (what
a SUMO route becomes).  Each evaluates in numpy for simulation and as a CasADi expression for the
planner, so the planner and the world use one and the same geometry.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import casadi as ca
import numpy as np

from rdv_sumo.core.piecewise import UniformCubic, capacity_for, evaluate_ca, table_size


class Path(Protocol):
    """A route parameterised by θ ∈ [0, length_m]."""

    @property
    def length_m(self) -> float: ...

    def position(self, theta_m: np.ndarray | float) -> np.ndarray:
        """p(θ), shape (..., 2), m."""

    def tangent(self, theta_m: np.ndarray | float) -> np.ndarray:
        """Unit tangent dp/dθ / ‖dp/dθ‖, shape (..., 2)."""

    @property
    def table(self) -> np.ndarray:
        """The numbers `position_ca` reads from its `table` argument (empty if none)."""

    @property
    def table_size(self) -> int:
        """`table.size`, known without making the table."""

    def position_ca(self, theta: ca.SX, table: ca.SX | None = None) -> ca.SX:
        """p(θ) as a smooth CasADi expression (2×1); with `table` (a symbol of `table.size`)
        the route's numbers are read from it, so the expression depends on its size alone;
        without, they are written in (the same arithmetic)."""


@dataclass(frozen=True)
class LinePath:
    """p(θ) = origin + θ·direction (m); the paper's road is origin (0, 0), direction (1, 1).

    θ is not arc length unless ‖direction‖ = 1: the paper measures the car in θ-units.
    """

    origin_m: tuple[float, float] = (0.0, 0.0)
    direction: tuple[float, float] = (1.0, 1.0)
    length_m: float = 1000.0

    def position(self, theta_m: np.ndarray | float) -> np.ndarray:
        theta = np.asarray(theta_m, dtype=float)[..., None]
        return np.asarray(self.origin_m) + theta * np.asarray(self.direction)

    def tangent(self, theta_m: np.ndarray | float) -> np.ndarray:
        d = np.asarray(self.direction, dtype=float)
        shape = np.shape(theta_m) + (2,)
        return np.broadcast_to(d / np.linalg.norm(d), shape).copy()

    @property
    def table(self) -> np.ndarray:
        return np.zeros(0)  # a handful of constants

    @property
    def table_size(self) -> int:
        return 0

    def position_ca(self, theta: ca.SX, table: ca.SX | None = None) -> ca.SX:
        return ca.DM(self.origin_m) + theta * ca.DM(self.direction)


@dataclass(frozen=True, eq=False)
class PolylinePath:
    """A polyline parameterised by arc length θ (m).

    numpy evaluation is exact piecewise-linear interpolation.  The CasADi form is a cubic
    B-spline through the polyline resampled every `spline_spacing_m`, so the planner sees a
    twice-differentiable road that stays within a fraction of a metre of the polyline; it is
    read from `table` (`core.piecewise`), padded to a few sizes so that routes share one
    problem shape.  Outside [0, length_m] the end segments are extended linearly.
    """

    points_m: np.ndarray
    spline_spacing_m: float = 5.0
    _s: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("a polyline path needs at least two (x, y) points")
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])  # repeated points would make θ non-monotone
        pts = pts[keep]
        if len(pts) < 2:
            raise ValueError("a polyline path needs two distinct points")
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        object.__setattr__(self, "points_m", pts)
        object.__setattr__(self, "_s", s)

    @property
    def length_m(self) -> float:
        return float(self._s[-1])

    @property
    def arc_lengths_m(self) -> np.ndarray:
        """θ at each polyline vertex (m)."""
        return self._s

    def _segment(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # minimum(maximum()) is np.clip without its per-call checks: the same indices
        idx = np.minimum(
            np.maximum(np.searchsorted(self._s, theta, side="right") - 1, 0), len(self._s) - 2
        )
        return idx, theta - self._s[idx]

    def position(self, theta_m: np.ndarray | float) -> np.ndarray:
        if isinstance(theta_m, float | int):
            return np.array(self._scalar_position(float(theta_m)))
        theta = np.asarray(theta_m, dtype=float)
        idx, local = self._segment(theta)
        p0, p1 = self.points_m[idx], self.points_m[idx + 1]
        seg_len = (self._s[idx + 1] - self._s[idx])[..., None]
        return p0 + (p1 - p0) * (local[..., None] / seg_len)

    def tangent(self, theta_m: np.ndarray | float) -> np.ndarray:
        if isinstance(theta_m, float | int):
            (x0, y0), (x1, y1) = self._scalar_segment(float(theta_m))[1:]
            dx, dy = x1 - x0, y1 - y0
            norm = math.sqrt(dx * dx + dy * dy)  # np.linalg.norm's sum of squares, in order
            return np.array([dx / norm, dy / norm])
        idx, _ = self._segment(np.asarray(theta_m, dtype=float))
        d = self.points_m[idx + 1] - self.points_m[idx]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    # One θ at a time (a car's lane, a pursuit step: many small calls) in float arithmetic:
    # the operations of the array forms above, in their order, so the same numbers.
    @cached_property
    def _lists(self) -> tuple[list[float], list[tuple[float, float]]]:
        return self._s.tolist(), [tuple(p) for p in self.points_m.tolist()]

    def _scalar_segment(self, theta: float) -> tuple[int, tuple[float, float], tuple[float, float]]:
        s, pts = self._lists
        idx = min(max(bisect.bisect_right(s, theta) - 1, 0), len(s) - 2)
        return idx, pts[idx], pts[idx + 1]

    def _scalar_position(self, theta: float) -> tuple[float, float]:
        idx, (x0, y0), (x1, y1) = self._scalar_segment(theta)
        s = self._lists[0]
        f = (theta - s[idx]) / (s[idx + 1] - s[idx])
        return x0 + (x1 - x0) * f, y0 + (y1 - y0) * f

    def project(self, xy_m: np.ndarray) -> tuple[float, float]:
        """Closest point on the polyline to `xy_m`: (θ (m), signed lateral offset (m), left > 0)."""
        p = np.asarray(xy_m, dtype=float)
        a, b = self.points_m[:-1], self.points_m[1:]
        d = b - a
        seg_len2 = np.einsum("ij,ij->i", d, d)
        u = np.clip(np.einsum("ij,ij->i", p - a, d) / seg_len2, 0.0, 1.0)
        foot = a + d * u[:, None]
        dist = np.linalg.norm(foot - p, axis=1)
        i = int(np.argmin(dist))
        cross = d[i, 0] * (p[1] - a[i, 1]) - d[i, 1] * (p[0] - a[i, 0])
        return float(self._s[i] + u[i] * np.sqrt(seg_len2[i])), float(np.copysign(dist[i], cross))

    def _spline_knots(self) -> int:
        return max(4, int(np.ceil(self.length_m / self.spline_spacing_m)) + 1)

    @cached_property
    def table(self) -> np.ndarray:
        """L, p(0) and the tangent there, p(L) and the tangent there, the spline's table.  Made
        at its first use: only a route some drone plans on needs it (a cache, not state)."""
        n = self._spline_knots()
        grid = np.linspace(0.0, self.length_m, n)
        # Flattened column-major values as casadi.interpolant expects for vector outputs.
        spline = ca.interpolant("road", "bspline", [grid], self.position(grid).ravel(order="C"))
        cubic = UniformCubic.from_spline(spline, 0.0, grid[1] - grid[0], n - 1)
        ends = [[self.length_m], self.points_m[0], self.tangent(0.0)]
        ends += [self.points_m[-1], self.tangent(self.length_m)]
        return np.concatenate([*ends, cubic.table(capacity_for(cubic.intervals))])

    @property
    def table_size(self) -> int:
        return _ENDS + table_size(capacity_for(self._spline_knots() - 1), 2)

    def position_ca(self, theta: ca.SX, table: ca.SX | None = None) -> ca.SX:
        if table is None:  # the numbers written in (`core.piecewise.evaluate_ca`)
            table = self.table
            length, p0, d0, p1, d1 = (
                float(table[0]),
                *(ca.DM(table[1 + 2 * i : 3 + 2 * i]) for i in range(4)),
            )
        else:
            length, p0, d0, p1, d1 = (table[0], *(table[1 + 2 * i : 3 + 2 * i] for i in range(4)))
        # The spline ends at [0, L]; extend the end segments as numpy does, so a rendezvous
        # predicted past the end of the route stays on its line.
        before = p0 + d0 * theta
        after = p1 + d1 * (theta - length)
        inside = evaluate_ca(theta, table[_ENDS:], 2)
        return ca.if_else(theta < 0, before, ca.if_else(theta > length, after, inside))


_ENDS = 9  # L, p(0), tangent, p(L), tangent: the numbers before the spline's in the table


def left_normal(path: Path, theta_m: float) -> np.ndarray:
    """The unit normal to the left of the route at θ, (2,)."""
    tx, ty = path.tangent(theta_m)
    return np.array([-ty, tx])


def lateral_offset_m(path: Path, theta_m: float, xy_m: tuple[float, float]) -> float:
    """How far `xy_m` lies to the left of p(θ), across the route (m): the lane a car drives
    in, measured against its along-route position θ."""
    return float(
        (np.asarray(xy_m, dtype=float) - path.position(theta_m)) @ left_normal(path, theta_m)
    )
