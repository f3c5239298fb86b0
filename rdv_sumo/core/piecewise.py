"""Cubic splines on a uniform grid, read by the planner from a parameter table in O(1).

The road p(θ) and Ψ(t) are cubic B-splines.  Handed to CasADi as a B-spline whose coefficients
are a parameter (so that the compiled code does not depend on the route or the profile), every
derivative the solver asks for recomputes the derivative's coefficients, one pass over the whole
table: profiled, two thirds of a warm Berlin solve.  Here the same spline is written in Taylor
form at the midpoint of each grid interval (exact: a cubic is its own third-order expansion) and
the interval's four coefficients are looked up by index, so value and derivatives cost a few
operations wherever the numbers come from.  The code depends only on the table's capacity: a
shorter table is padded, and its own grid (start, step, number of intervals) is part of it.

Table layout (`UniformCubic.table`, length `table_size(capacity, width)`): start, step,
number of intervals, then per interval k the coefficients c₀..c₃ of
f(x) = c₀ + c₁s + c₂s² + c₃s³ with s = x − (start + (k + ½)·step), each `width` numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

_HEAD = 3  # start, step, intervals


def table_size(capacity: int, width: int) -> int:
    """Length of the table of a spline of `capacity` intervals and `width` outputs."""
    return _HEAD + 4 * width * capacity


def capacity_for(intervals: int) -> int:
    """Tables come in a few sizes (powers of two, at least 64 intervals), so that routes and
    profiles of different lengths share one problem shape and one compiled library."""
    return max(64, 1 << (intervals - 1).bit_length())


@dataclass(frozen=True, eq=False)
class UniformCubic:
    """A piecewise cubic on the grid start + k·step, k = 0..intervals (the units of x and f
    are the caller's), as `(intervals, 4, width)` Taylor coefficients at interval midpoints."""

    start: float
    step: float
    coeffs: np.ndarray

    @classmethod
    def from_spline(
        cls, spline: ca.Function, start: float, step: float, intervals: int
    ) -> UniformCubic:
        """The cubic spline `spline` (x ↦ f, f of any width), whose knots are all on the grid,
        in Taylor form on each interval: its value and first three derivatives at the
        midpoint (CasADi's own derivatives of the spline, exact)."""
        x = ca.MX.sym("x")
        f = spline(x)
        d1 = ca.jacobian(f, x)
        d2 = ca.jacobian(d1, x)
        d3 = ca.jacobian(d2, x)
        taylor = ca.Function("taylor", [x], [ca.horzcat(f, d1, d2 / 2.0, d3 / 6.0)])
        mids = start + (np.arange(intervals) + 0.5) * step
        out = np.array(taylor.map(intervals)(mids.reshape(1, -1)))  # (width, 4·intervals)
        width = spline.numel_out(0)
        coeffs = out.reshape(width, intervals, 4).transpose(1, 2, 0)
        return cls(float(start), float(step), np.ascontiguousarray(coeffs))

    @property
    def intervals(self) -> int:
        return self.coeffs.shape[0]

    @property
    def width(self) -> int:
        return self.coeffs.shape[2]

    def table(self, capacity: int | None = None) -> np.ndarray:
        """The numbers `evaluate_ca` reads, padded with zeros to `capacity` intervals."""
        capacity = self.intervals if capacity is None else capacity
        if capacity < self.intervals:
            raise ValueError(f"a table of {capacity} intervals cannot hold {self.intervals}")
        body = np.zeros((capacity, 4, self.width))
        body[: self.intervals] = self.coeffs
        return np.concatenate([[self.start, self.step, self.intervals], body.ravel()])

    def evaluate(self, x: np.ndarray | float) -> np.ndarray:
        """f(x) in numpy, shape (..., width): the arithmetic `evaluate_ca` compiles."""
        x = np.asarray(x, dtype=float)
        k = np.minimum(np.maximum(np.floor((x - self.start) / self.step), 0), self.intervals - 1)
        s = (x - (self.start + (k + 0.5) * self.step))[..., None]
        c = self.coeffs[k.astype(int)]
        return c[..., 0, :] + s * (c[..., 1, :] + s * (c[..., 2, :] + s * c[..., 3, :]))


def evaluate_ca(x: ca.SX, table: ca.SX | np.ndarray, width: int) -> ca.SX:
    """f(x) (a `width` column) from a `UniformCubic.table`: held in the symbol `table` (the
    parameter form, whose code depends on the table's size alone), or its numbers (written in
    as constants: the same arithmetic, for CasADi's interpreter, which would otherwise spend
    one instruction per number of a parameter table on every evaluation).

    Outside the grid the end intervals' cubics continue; callers that want another extension
    choose it with `if_else`.  The interval index is piecewise constant: it carries no
    derivative, so the solver's derivatives are the cubic's own."""
    if isinstance(table, np.ndarray):
        start, step, intervals = (float(v) for v in table[:_HEAD])
        lookup = _constant_lookup(table[_HEAD:], (table.size - _HEAD) // (4 * width), width)
    else:
        start, step, intervals = table[0], table[1], table[2]
        shared = _lookup((table.numel() - _HEAD) // (4 * width), width)

        def lookup(k: ca.SX) -> ca.SX:
            return shared(k, table[_HEAD:])

    k = ca.fmin(ca.fmax(ca.floor((x - start) / step), 0.0), intervals - 1.0)
    s = x - (start + (k + 0.5) * step)
    c = lookup(k)
    c0, c1, c2, c3 = (c[i * width : (i + 1) * width] for i in range(4))
    return c0 + s * (c1 + s * (c2 + s * c3))


def _constant_lookup(coeffs: np.ndarray, capacity: int, width: int) -> ca.Function:
    """`_lookup` with the coefficients inside: k ↦ interval k's 4·width numbers."""
    grid = np.arange(capacity, dtype=float).tolist()
    lut = ca.interpolant(
        "cubic_lut", "linear", [grid], np.asarray(coeffs, dtype=float), {"lookup_mode": ["exact"]}
    )
    k = ca.MX.sym("k")
    return ca.Function("cubic_table", [k], [lut(k)], ["k"], ["coeffs"], {"never_inline": True})


@cache
def _lookup(capacity: int, width: int) -> ca.Function:
    """(k, coefficients) ↦ interval k's 4·width numbers: a linear interpolant on the integer
    grid read at an integer (weight exactly 0 on its neighbour), located in O(1) ("exact"
    lookup on a uniform grid), and marked non-differentiable (k is piecewise constant; the
    table is data)."""
    grid = np.arange(capacity, dtype=float).tolist()
    lut = ca.interpolant("cubic_lut", "linear", [grid], 4 * width, {"lookup_mode": ["exact"]})
    k, c = ca.MX.sym("k"), ca.MX.sym("c", 4 * width * capacity)
    return ca.Function(
        f"cubic_lookup_{capacity}x{width}",
        [k, c],
        [lut(k, c)],
        ["k", "c"],
        ["coeffs"],
        {"never_inline": True, "is_diff_in": [True, False]},
    )
