"""Bayesian linear regression of the driver's speed on the historical speed, and ψ.

Model (paper §III-A): θ̇_d = wᵀφ(θ̇_h) + ζ, ζ ~ N(0, σ²), prior w ~ N(μ₀, Σ_m).
The position of the car at t_f, seen from (t₀, θ_d,0), is θ_d,0 + wᵀψ(t₀, t_f) with
ψ(t₀, t_f) = ∫_{t₀}^{t_f} φ(θ̇_h(τ)) dτ, so its predictive mean is θ_d,0 + μ_wᵀψ and its
variance ψᵀΣ_wψ.  ψ depends only on the historical profile, so it is computed before the
mission: Ψ(t) = ∫_{0}^{t} φ(θ̇_h(τ)) dτ and ψ(t₀, t_f) = Ψ(t_f) − Ψ(t₀).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import casadi as ca
import numpy as np

from rdv_sumo.core.piecewise import UniformCubic, capacity_for, evaluate_ca, table_size
from rdv_sumo.core.profile import (
    HistoricalProfile,
    LinearDecayProfile,
    TabulatedProfile,
)

# ----------------------------------------------------------------------------------------------
# Bases φ(h)
# ----------------------------------------------------------------------------------------------


class Basis(Protocol):
    @property
    def dim(self) -> int: ...

    def phi(self, h: np.ndarray | float) -> np.ndarray:
        """φ(h), shape (n, dim) for n speeds (m/s)."""

    def phi_ca(self, h: ca.SX) -> ca.SX:
        """φ(h) as a CasADi column (dim × 1)."""

    def antiderivative(self, h: np.ndarray | float) -> np.ndarray:
        """F(h) with dF/dh = φ(h), shape (n, dim)."""

    def antiderivative_ca(self, h: ca.SX) -> ca.SX:
        """F(h) as a CasADi column (dim × 1)."""


@dataclass(frozen=True)
class PolynomialBasis:
    """φ(h) = [1, h, …, h^degree]; degree 1 is the paper's linear basis [1, h]."""

    degree: int = 1

    def __post_init__(self) -> None:
        if self.degree < 1:
            raise ValueError("polynomial degree must be at least 1")

    @property
    def dim(self) -> int:
        return self.degree + 1

    def phi(self, h: np.ndarray | float) -> np.ndarray:
        hh = np.atleast_1d(np.asarray(h, dtype=float))
        if self.degree == 1:  # [h⁰, h¹] is [1, h] exactly (pow(x, 0) = 1, pow(x, 1) = x)
            out = np.empty((hh.size, 2))
            out[:, 0] = 1.0
            out[:, 1] = hh
            return out
        return hh[:, None] ** np.arange(self.dim)

    def phi_ca(self, h: ca.SX) -> ca.SX:
        return ca.vertcat(*[h**k for k in range(self.dim)])

    def antiderivative(self, h: np.ndarray | float) -> np.ndarray:
        k = np.arange(1, self.dim + 1)
        return np.atleast_1d(np.asarray(h, dtype=float))[:, None] ** k / k

    def antiderivative_ca(self, h: ca.SX) -> ca.SX:
        return ca.vertcat(*[h ** (k + 1) / (k + 1) for k in range(self.dim)])


@dataclass(frozen=True, eq=False)
class RandomFourierBasis:
    """Random Fourier features of a squared-exponential kernel (Rahimi & Recht 2008).

    φ_j(h) = s·√(2/M)·cos(ω_j h + b_j), ω_j ~ N(0, 1/ℓ²), b_j ~ U(0, 2π), drawn from `seed`,
    so that φ(h)ᵀφ(h') ≈ s² exp(−(h−h')²/(2ℓ²)).  ℓ and s are in m/s.
    """

    features: int = 20
    lengthscale_mps: float = 5.0
    signal_std_mps: float = 1.0
    seed: int = 0
    omega: np.ndarray = field(init=False, repr=False)
    offset: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.features < 1 or self.lengthscale_mps <= 0:
            raise ValueError("RFF needs features >= 1 and a positive lengthscale")
        rng = np.random.default_rng(self.seed)
        object.__setattr__(
            self, "omega", rng.normal(0.0, 1.0 / self.lengthscale_mps, self.features)
        )
        object.__setattr__(self, "offset", rng.uniform(0.0, 2.0 * np.pi, self.features))

    @property
    def dim(self) -> int:
        return self.features

    @property
    def _amp(self) -> float:
        return self.signal_std_mps * np.sqrt(2.0 / self.features)

    def phi(self, h: np.ndarray | float) -> np.ndarray:
        hh = np.atleast_1d(np.asarray(h, dtype=float))[:, None]
        return self._amp * np.cos(hh * self.omega + self.offset)

    def phi_ca(self, h: ca.SX) -> ca.SX:
        return self._amp * ca.cos(h * ca.DM(self.omega) + ca.DM(self.offset))

    def antiderivative(self, h: np.ndarray | float) -> np.ndarray:
        hh = np.atleast_1d(np.asarray(h, dtype=float))[:, None]
        return self._amp * np.sin(hh * self.omega + self.offset) / self.omega

    def antiderivative_ca(self, h: ca.SX) -> ca.SX:
        return self._amp * ca.sin(h * ca.DM(self.omega) + ca.DM(self.offset)) / ca.DM(self.omega)


# ----------------------------------------------------------------------------------------------
# Posterior
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Posterior:
    """N(mean, cov) over the weights w, after `samples` measurements."""

    mean: np.ndarray
    cov: np.ndarray
    samples: int

    def predict_speed(self, basis: Basis, h: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of wᵀφ(h), the noise-free driver speed, in m/s and (m/s)²."""
        phi = basis.phi(h)
        return phi @ self.mean, np.einsum("ij,jk,ik->i", phi, self.cov, phi)


class BayesianLinearRegression:
    """Recursive BLR: each sample is a rank-one (Kalman) update, O(dim²) whatever came before."""

    def __init__(self, basis: Basis, prior: Posterior, noise_std: float) -> None:
        if noise_std <= 0:
            raise ValueError("noise_std must be positive")
        if prior.mean.shape != (basis.dim,) or prior.cov.shape != (basis.dim, basis.dim):
            raise ValueError(f"prior must have dimension {basis.dim} to match the basis")
        self.basis = basis
        self.noise_var = float(noise_std) ** 2
        self._mean = np.array(prior.mean, dtype=float)
        self._cov = np.array(prior.cov, dtype=float)
        self._n = prior.samples

    def update(self, h: float, y: float) -> None:
        """Condition on one measurement y (m/s) taken where the historical speed is h (m/s)."""
        phi = self.basis.phi(h)[0]
        p_phi = self._cov @ phi
        s = self.noise_var + phi @ p_phi
        self._mean += p_phi * ((y - phi @ self._mean) / s)
        # outer(v, v) is exactly symmetric, so the covariance stays symmetric without a fix-up.
        self._cov -= np.outer(p_phi, p_phi) / s
        self._n += 1

    def update_many(self, h: np.ndarray, y: np.ndarray) -> None:
        for hi, yi in zip(np.atleast_1d(h), np.atleast_1d(y), strict=True):
            self.update(float(hi), float(yi))

    @property
    def posterior(self) -> Posterior:
        return Posterior(self._mean.copy(), self._cov.copy(), self._n)


def profile_weights(basis: Basis, speeds_mps: np.ndarray) -> np.ndarray:
    """Weights w with wᵀφ(h) ≈ h over `speeds_mps` (least squares; exact for polynomials):
    the driver who drives exactly like history, i.e. the historical profile alone."""
    h = np.asarray(speeds_mps, dtype=float)
    return np.linalg.lstsq(basis.phi(h), h, rcond=None)[0]


def predict_position(
    posterior: Posterior, theta0_m: float, psi: np.ndarray, theta0_var_m2: float = 0.0
) -> tuple[float, float]:
    """E and Var of θ_d(t_f) = θ_d,0 + wᵀψ, in m and m²."""
    return (
        float(theta0_m + posterior.mean @ psi),
        float(psi @ posterior.cov @ psi + theta0_var_m2),
    )


# ----------------------------------------------------------------------------------------------
# ψ: integrals of the basis along the historical profile
# ----------------------------------------------------------------------------------------------

# Gauss–Legendre on each table segment: exact for polynomial bases up to degree 15 along a
# piecewise-linear profile, and to machine precision for Fourier features of sane lengthscales.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_U = 0.5 * (_GL_X + 1.0)  # the nodes on [0, 1]
_LATTICE_STEP_S = 0.5  # `QuadraturePsi.cumulative` keeps Ψ on this lattice of times (s)
_LATTICE_MIN_ASK = 16  # ... for questions of at least this many times


class Psi(Protocol):
    def cumulative(self, t_s: np.ndarray | float) -> np.ndarray:
        """Ψ(t) = ∫_0^t φ(θ̇_h(τ)) dτ, shape (n, dim), m."""

    def cumulative_ca(self, t: ca.SX, table: ca.SX | None = None) -> ca.SX:
        """Ψ(t) as a smooth CasADi column, for the planner; with `table` (a symbol of
        `table.size`), the numbers of the profile are read from it instead of being
        constants (the same arithmetic), so the expression depends on the table's size
        alone."""

    @property
    def table(self) -> np.ndarray:
        """The numbers `cumulative_ca` reads from its `table` argument (empty if none)."""

    @property
    def table_size(self) -> int:
        """`table.size`, known without making the table."""


def psi(table: Psi, t0_s: float, tf_s: np.ndarray | float) -> np.ndarray:
    """ψ(t₀, t_f) = Ψ(t_f) − Ψ(t₀), shape (n, dim)."""
    return table.cumulative(tf_s) - table.cumulative(t0_s)


@dataclass(frozen=True, eq=False)
class ClosedFormPsi:
    """Ψ for an affine profile h(τ) = h₀ + sτ: (F(h(t)) − F(h₀))/s, or φ(h₀)·t when s = 0."""

    basis: Basis
    profile: LinearDecayProfile
    _at_start: np.ndarray = field(init=False, repr=False)  # φ(h₀) if s = 0, else F(h₀)

    def __post_init__(self) -> None:
        s, h0 = self.profile.slope, self.profile.initial_speed_mps
        start = self.basis.phi(h0) if s == 0.0 else self.basis.antiderivative(h0)
        object.__setattr__(self, "_at_start", start)

    def cumulative(self, t_s: np.ndarray | float) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        s, h0 = self.profile.slope, self.profile.initial_speed_mps
        if s == 0.0:
            return t[:, None] * self._at_start
        return (self.basis.antiderivative(h0 + s * t) - self._at_start) / s

    @property
    def table(self) -> np.ndarray:
        return np.zeros(0)  # the closed form is a handful of constants

    @property
    def table_size(self) -> int:
        return 0

    def cumulative_ca(self, t: ca.SX, table: ca.SX | None = None) -> ca.SX:
        s, h0 = self.profile.slope, self.profile.initial_speed_mps
        if s == 0.0:
            return t * self.basis.phi_ca(ca.DM(h0))
        return (
            self.basis.antiderivative_ca(h0 + s * t) - self.basis.antiderivative_ca(ca.DM(h0))
        ) / s


@dataclass(frozen=True, eq=False)
class QuadraturePsi:
    """Ψ for any profile sampled on a grid: exact Gauss–Legendre per grid segment, summed.

    The profile is taken as piecewise linear between `t_grid_s` and held before and after it;
    values between knots are integrated exactly too.  The CasADi form is a cubic B-spline of
    Ψ at the knots (Ψ is C¹, so the spline is within millimetres of the exact value), on a
    uniform grid (the knots' own if they are uniform) and read from `table`
    (`core.piecewise`).
    """

    basis: Basis
    profile: HistoricalProfile
    t_grid_s: np.ndarray
    _cum: np.ndarray = field(init=False, repr=False)
    _h: np.ndarray = field(init=False, repr=False)
    _slope: np.ndarray = field(init=False, repr=False)  # dh/dt on each grid segment

    def __post_init__(self) -> None:
        t = np.asarray(self.t_grid_s, dtype=float)
        if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0) or t[0] > 0.0:
            raise ValueError("ψ grid must be increasing and start at or before t = 0")
        h = np.asarray(self.profile.mean(t), dtype=float)
        object.__setattr__(self, "t_grid_s", t)
        object.__setattr__(self, "_h", h)
        object.__setattr__(self, "_slope", (h[1:] - h[:-1]) / (t[1:] - t[:-1]))
        seg = self._segment_integral(h[:-1], h[1:], np.diff(t))
        cum = np.vstack([np.zeros((1, self.basis.dim)), np.cumsum(seg, axis=0)])
        # Re-origin so that Ψ(0) = 0 even if the grid starts before t = 0.
        cum -= self._at(np.array([0.0]), cum)
        object.__setattr__(self, "_cum", cum)

    def _spline_grid(self) -> tuple[np.ndarray, bool]:
        """The uniform grid of the planner's spline of Ψ (`core.piecewise`), and whether it is
        the knots' own: these, or, if their steps differ (a table's own knots between whole
        steps), one at half their typical step through the exact Ψ there (as close to Ψ near
        the off-grid knots, where Ψ is only C¹, as a spline with knots there: under 1 cm in θ
        on the tests' table)."""
        t = self.t_grid_s
        d = np.diff(t)
        if np.all(np.abs(d - d[0]) <= 1e-9 * max(1.0, abs(d[0]))):
            return t, True
        return np.linspace(
            t[0], t[-1], int(np.ceil(2.0 * (t[-1] - t[0]) / np.median(d))) + 1
        ), False

    @cached_property
    def table(self) -> np.ndarray:
        """The grid's ends, Ψ and φ(θ̇_h) there, then the spline's table (`core.piecewise`).
        Made at its first use: only a route some drone plans on needs it (a cache, not state)."""
        t, h, cum = self.t_grid_s, self._h, self._cum
        grid, own = self._spline_grid()
        vals = cum if own else self._at(grid, cum)
        spline = ca.interpolant("psi", "bspline", [grid], vals.ravel(order="C"))
        cubic = UniformCubic.from_spline(spline, grid[0], grid[1] - grid[0], len(grid) - 1)
        ends = [[t[0], t[-1]], cum[0], cum[-1], self.basis.phi(h[0])[0], self.basis.phi(h[-1])[0]]
        return np.concatenate([*ends, cubic.table(capacity_for(cubic.intervals))])

    @property
    def table_size(self) -> int:
        dim = self.basis.dim
        return 2 + 4 * dim + table_size(capacity_for(len(self._spline_grid()[0]) - 1), dim)

    def _segment_integral(self, h0: np.ndarray, h1: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """∫ φ over segments where h goes linearly from h0 to h1 in dt, shape (n, dim)."""
        hq = h0[:, None] + (h1 - h0)[:, None] * _GL_U  # (n, q)
        phi = self.basis.phi(hq.ravel()).reshape(*hq.shape, self.basis.dim)
        return 0.5 * dt[:, None] * np.einsum("q,nqd->nd", _GL_W, phi)

    def _at(self, t: np.ndarray, cum: np.ndarray) -> np.ndarray:
        grid, h = self.t_grid_s, self._h
        k = np.minimum(np.maximum(np.searchsorted(grid, t, side="right") - 1, 0), len(grid) - 2)
        if t.size and grid[0] <= t.min() and t.max() <= grid[-1]:
            # All inside the grid (the usual case): the branch below without its selections,
            # which would all pick the inside values.
            start = grid[k]
            dt = t - start
            h_start = h[k]
            return cum[k] + self._segment_integral(h_start, h_start + self._slope[k] * dt, dt)
        before = t < grid[0]
        after = t > grid[-1]
        k = np.where(after, len(grid) - 1, k)
        base = cum[k]
        start = np.where(before, grid[0], grid[k])
        dt = t - start
        # inside a segment h is linear; outside the grid it is held at the end value
        kk = np.minimum(k, len(grid) - 2)
        slope = np.where(before | after, 0.0, self._slope[kk])
        h_start = np.where(before, h[0], h[k])
        return base + self._segment_integral(h_start, h_start + slope * dt, dt)

    def _at_scalar(self, t: float) -> np.ndarray:
        """`_at` for one time, in scalar arithmetic (the same operations, the same numbers)."""
        grid, h, n = self.t_grid_s, self._h, len(self.t_grid_s)
        if t < grid[0]:
            k, start, slope, h_start = 0, grid[0], 0.0, h[0]
        elif t > grid[-1]:
            k, start, slope, h_start = n - 1, grid[n - 1], 0.0, h[n - 1]
        else:
            k = min(max(int(np.searchsorted(grid, t, side="right")) - 1, 0), n - 2)
            start, h_start = grid[k], h[k]
            slope = self._slope[k]
        dt = np.array([t - start])
        h0 = np.array([h_start])
        return self._cum[k][None, :] + self._segment_integral(h0, h0 + slope * dt, dt)

    def cumulative(self, t_s: np.ndarray | float) -> np.ndarray:
        if isinstance(t_s, float | int):
            # One time is asked several times a step (the plan's parameters, the prediction,
            # the guess: the car's clock now): the last one is kept (a cache, not state).
            t = float(t_s)
            last = self.__dict__.get("_last_scalar")
            if last is None or last[0] != t:
                last = (t, self._at_scalar(t))
                self.__dict__["_last_scalar"] = last
            return last[1].copy()
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1 or t.size < _LATTICE_MIN_ASK:
            return self._at(t, self._cum)
        # The risk check and the waiting course ask for the same times step after step (a
        # 0.5 s grid on a 1 s clock): those are read from a table made once by the same
        # vectorised arithmetic (elementwise, so the same numbers); the others are computed.
        start, values = self._lattice
        u = (t - start) / _LATTICE_STEP_S
        k = np.rint(u)
        on = (k == u) & (k >= 0) & (k < len(values))
        if on.all():
            return values[k.astype(np.intp)]
        out = np.empty((t.size, self.basis.dim))
        out[on] = values[k[on].astype(np.intp)]
        out[~on] = self._at(t[~on], self._cum)
        return out

    @cached_property
    def _lattice(self) -> tuple[float, np.ndarray]:
        """Ψ every `_LATTICE_STEP_S` over the grid (and a step beyond each end)."""
        grid = self.t_grid_s
        start = np.floor(grid[0] / _LATTICE_STEP_S) * _LATTICE_STEP_S - _LATTICE_STEP_S
        t = start + _LATTICE_STEP_S * np.arange(
            int(np.ceil((grid[-1] - start) / _LATTICE_STEP_S)) + 2
        )
        return float(start), self._at(t, self._cum)

    def cumulative_ca(self, t: ca.SX, table: ca.SX | None = None) -> ca.SX:
        dim = self.basis.dim
        if table is None:  # the numbers written in (`core.piecewise.evaluate_ca`)
            table = self.table
            g0, g1 = float(table[0]), float(table[1])
            ends = [ca.DM(table[2 + i * dim : 2 + (i + 1) * dim]) for i in range(4)]
        else:
            g0, g1 = table[0], table[1]
            ends = [table[2 + i * dim : 2 + (i + 1) * dim] for i in range(4)]
        cum0, cum1, phi0, phi1 = ends
        # Outside the grid Ψ continues with the held speed, as numpy does.
        before = cum0 + phi0 * (t - g0)
        after = cum1 + phi1 * (t - g1)
        inside = evaluate_ca(t, table[2 + 4 * dim :], dim)
        return ca.if_else(t < g0, before, ca.if_else(t > g1, after, inside))


def make_psi(
    basis: Basis, profile: HistoricalProfile, horizon_s: float, step_s: float = 1.0
) -> Psi:
    """Closed form where the profile allows it, quadrature on a grid otherwise.

    `horizon_s` is the latest time since the car's start that any plan may query (s).
    """
    if isinstance(profile, LinearDecayProfile):
        return ClosedFormPsi(basis, profile)
    if isinstance(profile, TabulatedProfile):
        start = min(0.0, float(profile.t_s[0]))
        knots = profile.t_s[(profile.t_s >= start) & (profile.t_s < horizon_s)]
        grid = np.unique(np.concatenate([[start, 0.0], knots, [horizon_s]]))
        # Knots of the table, at least every step_s, so the spline follows Ψ closely.
        fine = np.arange(grid[0], grid[-1] + step_s, step_s)
        grid = np.unique(np.concatenate([grid, fine[fine <= grid[-1]]]))
        return QuadraturePsi(basis, profile, grid)
    grid = np.arange(0.0, horizon_s + step_s, step_s)
    return QuadraturePsi(basis, profile, grid)


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegressionConfig:
    """The Bayesian linear regression θ̇_d = wᵀφ(θ̇_h) and the predictive model built on it.
    Prior: w ~ N(prior_mean, prior_variance·I); speeds in m/s.

    Attributes:
        basis: φ: `polynomial` (1, h, …, h^degree) or `rff` (random Fourier features of a
            squared-exponential kernel).
        degree: The polynomial basis's degree (1: φ(h) = [1, h]).  At least 1.
        prior_mean: μ₀, one value per basis function; empty for a zero mean.
        prior_variance: Σ_m = prior_variance·I, the prior's covariance.  Must be > 0.
        rff_features: The number of random Fourier features (basis `rff`).  At least 1.
        rff_lengthscale_mps: ℓ, the kernel's lengthscale in speed (basis `rff`).  Must be > 0.
        rff_signal_std_mps: s, the kernel's signal standard deviation (basis `rff`).
        rff_seed: The seed the random features are drawn from (basis `rff`).
        prior_source: `config`: the prior above; `history`: the prior fitted from SUMO probe
            cars, read from the profile file (`[history] kind = "file"`).
        model: The predictive variance.  `paper`: Var = ψᵀΣψ (+ Var θ₀) at the assumed
            noise σ; `calibrated`: the noise variance learned on line and the process spread
            σ²_proc(T) added, with the measured residual shape (`core/prediction.py`).
        spread: Where the calibrated model's process spread comes from: `network` (fitted
            for the network, `networks/registry.toml` or `rdv-sumo history --network-spread`)
            or `profile` (fitted for the route, in the profile file).
        noise_prior_samples: The calibrated model's weight of the assumed σ² in the learned
            noise, in samples.  Must be > 0.
        shape: The calibrated model's residual law: `network` (the quantiles measured for
            the network, `core/shape.py`) or `gaussian`.
        calibration: A calibration file made by `rdv-sumo fit SCENARIO --out FILE` (relative
            to the scenario file) for the calibrated model's spread and shape; empty: the
            one fitted for the scenario's network and traffic, found by itself
            (`mission/calibration.py`).
    """

    basis: str = "polynomial"
    degree: int = 1
    prior_mean: tuple[float, ...] = ()
    prior_variance: float = 200.0
    rff_features: int = 20
    rff_lengthscale_mps: float = 5.0
    rff_signal_std_mps: float = 1.0
    rff_seed: int = 0
    prior_source: str = "config"
    model: str = "paper"
    spread: str = "network"
    noise_prior_samples: float = 10.0
    shape: str = "network"
    calibration: str = ""

    __optional__ = (
        "rff_features",
        "rff_lengthscale_mps",
        "rff_signal_std_mps",
        "rff_seed",
        "prior_source",
        "spread",
        "noise_prior_samples",
        "shape",
        "calibration",
    )

    def __post_init__(self) -> None:
        if self.basis not in ("polynomial", "rff"):
            raise ValueError("basis must be 'polynomial' or 'rff'")
        if self.prior_source not in ("config", "history"):
            raise ValueError("prior_source must be 'config' or 'history'")
        if self.model not in ("paper", "calibrated"):
            raise ValueError("model must be 'paper' (the paper's variance) or 'calibrated'")
        if self.spread not in ("network", "profile"):
            raise ValueError("spread must be 'network' or 'profile'")
        if self.shape not in ("network", "gaussian"):
            raise ValueError("shape must be 'network' (measured residual quantiles) or 'gaussian'")
        if self.noise_prior_samples <= 0:
            raise ValueError("noise_prior_samples must be positive")
        if self.degree < 1:
            raise ValueError("degree must be at least 1")
        if self.prior_variance <= 0:
            raise ValueError("prior_variance must be positive")
        if self.prior_mean and len(self.prior_mean) != self.make_basis().dim:
            raise ValueError(
                f"prior_mean needs {self.make_basis().dim} values for this basis, "
                f"or none for a zero mean"
            )

    def make_basis(self) -> Basis:
        if self.basis == "rff":
            return RandomFourierBasis(
                self.rff_features, self.rff_lengthscale_mps, self.rff_signal_std_mps, self.rff_seed
            )
        return PolynomialBasis(self.degree)

    def prior(self) -> Posterior:
        dim = self.make_basis().dim
        mean = np.array(self.prior_mean, dtype=float) if self.prior_mean else np.zeros(dim)
        return Posterior(mean, self.prior_variance * np.eye(dim), 0)
