"""Uniform-grid cubics read from a table: the same spline as CasADi's B-spline (value and the
derivatives the solver uses), the same numbers in numpy and CasADi, and O(1) code."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from rdv_sumo.core.piecewise import UniformCubic, capacity_for, evaluate_ca, table_size


def _spline(n: int = 201, step: float = 2.5, start: float = -10.0):
    x = start + step * np.arange(n)
    y = np.c_[np.sin(x / 17.0) * 40.0 + x, np.cumsum(np.cos(x / 9.0))]
    return ca.interpolant("s", "bspline", [x], y.ravel(order="C")), x


def _derivatives(fn_of_x):
    x = ca.MX.sym("x")
    f = fn_of_x(x)
    d1 = ca.jacobian(f, x)
    return ca.Function("d", [x], [f, d1, ca.jacobian(d1, x)])


def test_the_table_form_is_casadi_s_own_b_spline_with_its_first_two_derivatives():
    spline, x = _spline()
    cubic = UniformCubic.from_spline(spline, x[0], x[1] - x[0], len(x) - 1)
    table = cubic.table(capacity_for(cubic.intervals))
    ref = _derivatives(spline)
    xs, sym = ca.SX.sym("x"), ca.SX.sym("table", table.size)
    f = evaluate_ca(xs, sym, 2)
    d1 = ca.jacobian(f, xs)
    ours = ca.Function("ours", [xs, sym], [f, d1, ca.jacobian(d1, xs)])
    rng = np.random.default_rng(0)
    for v in np.concatenate([rng.uniform(x[0], x[-1], 400), x]):
        for a, b in zip(ours(v, table), ref(v), strict=True):
            a, b = np.array(a), np.array(b)
            assert np.abs(a - b).max() <= 1e-11 * (1.0 + np.abs(b).max()), v


def test_numpy_and_casadi_evaluate_the_same_numbers():
    spline, x = _spline(57, 1.0, 0.0)
    cubic = UniformCubic.from_spline(spline, 0.0, 1.0, 56)
    table = cubic.table()
    xs, sym = ca.SX.sym("x"), ca.SX.sym("t", table.size)
    fn = ca.Function("f", [xs, sym], [evaluate_ca(xs, sym, 2)])
    for v in np.linspace(-0.5, 56.5, 301):
        assert np.array_equal(np.array(fn(v, table)).ravel(), cubic.evaluate(v)), v


def test_a_padded_table_gives_the_same_numbers_and_depends_on_its_capacity_only():
    spline, x = _spline(40, 3.0, 0.0)
    cubic = UniformCubic.from_spline(spline, 0.0, 3.0, 39)
    other = UniformCubic.from_spline(_spline(30, 5.0, 2.0)[0], 2.0, 5.0, 29)
    assert capacity_for(39) == capacity_for(29) == 64
    sources, values = [], []
    for c in (cubic, other):
        sym = ca.SX.sym("t", table_size(64, 2))
        xs = ca.SX.sym("x")
        fn = ca.Function("f", [xs, sym], [evaluate_ca(xs, sym, 2)])
        gen = ca.CodeGenerator("f.c", {"with_header": False})
        gen.add(fn)
        sources.append(gen.dump())
        values.append(np.array(fn(50.0, c.table(64))).ravel())
    assert sources[0] == sources[1]
    assert np.array_equal(values[0], cubic.evaluate(50.0))
    assert np.array_equal(values[1], other.evaluate(50.0))
    with pytest.raises(ValueError, match="cannot hold"):
        cubic.table(16)


def test_capacities_are_powers_of_two_from_64():
    assert [capacity_for(n) for n in (1, 64, 65, 400, 890, 1024, 1025)] == [
        64,
        64,
        128,
        512,
        1024,
        1024,
        2048,
    ]


def test_written_in_or_read_from_a_parameter_the_numbers_are_the_same():
    """The interpreter's form (the numbers inside the lookup) and the compiled code's (the
    numbers a parameter): the same arithmetic, so the same value and derivatives, bit for
    bit."""
    spline, x = _spline()
    cubic = UniformCubic.from_spline(spline, x[0], x[1] - x[0], len(x) - 1)
    table = cubic.table(capacity_for(cubic.intervals))
    xs, sym = ca.SX.sym("x"), ca.SX.sym("table", table.size)
    forms = []
    for source in (table, sym):
        f = evaluate_ca(xs, source, 2)
        d1 = ca.jacobian(f, xs)
        forms.append(ca.Function("f", [xs, sym], [f, d1, ca.jacobian(d1, xs)]))
    for v in np.linspace(x[0] - 3.0, x[-1] + 3.0, 257):
        for a, b in zip(forms[0](v, table), forms[1](v, table), strict=True):
            assert np.array_equal(np.array(a), np.array(b)), v
