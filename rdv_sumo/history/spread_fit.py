"""Fitting the process spread σ²_proc(T) on probe traces (pure: numpy, no SUMO, no files).

The online predictor is replayed along each noise-free probe trace exactly as a mission runs it
(the world's measurement noise drawn on θ̇ and θ, the regression and the noise scale updated
every step); at each plan time t₀ it predicts θ(t₀ + T) for every horizon T whose truth is on
the trace.  In each horizon bin the extra variance that makes the 95 % interval cover is found
by quantile matching; σ²_proc(T) = 2qτ²(T/τ − 1 + e^{−T/τ}) is fitted to those targets by
least squares on the relative error, every bin alike (a grid over τ, q in closed form).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from rdv_sumo.core.regression import Basis, BayesianLinearRegression, Posterior
from rdv_sumo.core.spread import NoiseScale, ProcessSpread, innovation

PLAN_TIMES_S = np.arange(31.0, 92.0, 2.0)  # the deciding window after the 30 s warm-up
HORIZONS_S = np.arange(1.0, 91.0, 1.0)
BIN_EDGES_S = np.array([1.0, 3.0, 6.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 91.0])


@dataclass(frozen=True, eq=False)
class Replay:
    """Predictions along traces, one row per (plan time t₀, horizon T): the truth θ(t₀+T) and
    the mean (m), ψᵀΣψ at the assumed σ₀ (m²), the noise scale s² at t₀, Var θ₀ (m²)."""

    horizon_s: np.ndarray
    truth_m: np.ndarray
    mean_m: np.ndarray
    param_var_m2: np.ndarray
    noise_scale: np.ndarray
    theta0_var_m2: float

    @property
    def residual_m(self) -> np.ndarray:
        return self.truth_m - self.mean_m

    @property
    def base_var_m2(self) -> np.ndarray:
        """The calibrated variance without σ²_proc: s²·ψᵀΣψ + Var θ₀ (m²)."""
        return self.noise_scale * self.param_var_m2 + self.theta0_var_m2

    @staticmethod
    def concat(replays: Iterable[Replay]) -> Replay:
        rs = [r for r in replays if r.horizon_s.size]
        if not rs:
            e = np.zeros(0)
            return Replay(e, e, e, e, e, 0.0)
        cols = [
            np.concatenate([getattr(r, k) for r in rs])
            for k in ("horizon_s", "truth_m", "mean_m", "param_var_m2", "noise_scale")
        ]
        return Replay(*cols, rs[0].theta0_var_m2)


def replay_trace(
    t_s: np.ndarray,
    theta_m: np.ndarray,
    theta_dot_mps: np.ndarray,
    basis: Basis,
    prior: Posterior,
    speed_noise_std_mps: float,
    position_noise_std_m: float,
    historical_speed: Callable[[np.ndarray], np.ndarray],
    cumulative_psi: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator,
    plan_times_s: np.ndarray = PLAN_TIMES_S,
    horizons_s: np.ndarray = HORIZONS_S,
    noise_prior_samples: float = 10.0,
) -> Replay:
    """The online predictor along one trace (car time t from the first step, s): see the
    module docstring.  `historical_speed` is θ̇_h(t), `cumulative_psi` Ψ(t), shape (n, dim)."""
    t = np.asarray(t_s, dtype=float)
    th = np.asarray(theta_m, dtype=float)
    blr = BayesianLinearRegression(basis, prior, speed_noise_std_mps)
    var0 = speed_noise_std_mps**2
    scale = NoiseScale.prior(speed_noise_std_mps, noise_prior_samples)
    h_all = np.asarray(historical_speed(t), dtype=float)
    noise = rng.standard_normal((len(t), 2))
    theta_meas = th + position_noise_std_m * noise[:, 0]
    y_all = np.asarray(theta_dot_mps, dtype=float) + speed_noise_std_mps * noise[:, 1]
    plan_at = set(np.searchsorted(t, plan_times_s).tolist())
    rows: list[tuple[np.ndarray, ...]] = []
    for i in range(len(t)):
        e, s = innovation(basis, blr.posterior, var0, float(h_all[i]), float(y_all[i]))
        scale = scale.update(e, s)
        blr.update(float(h_all[i]), float(y_all[i]))
        if i not in plan_at:
            continue
        tf = t[i] + horizons_s
        ok = tf <= t[-1] + 1e-9
        if not ok.any():
            continue
        post = blr.posterior
        psi = cumulative_psi(tf[ok]) - cumulative_psi(np.array([t[i]]))
        n = int(ok.sum())
        rows.append(
            (
                horizons_s[ok],
                np.interp(tf[ok], t, th),
                theta_meas[i] + psi @ post.mean,
                np.einsum("nd,de,ne->n", psi, post.cov, psi),
                np.full(n, scale.scale),
            )
        )
    if not rows:
        e = np.zeros(0)
        return Replay(e, e, e, e, e, position_noise_std_m**2)
    cols = [np.concatenate(c) for c in zip(*rows, strict=True)]
    return Replay(*cols, position_noise_std_m**2)


def required_extra_variance(
    residual_m: np.ndarray, base_var_m2: np.ndarray, coverage: float = 0.95
) -> float:
    """The least c ≥ 0 (m²) with P(|r| ≤ z·√(base + c)) ≥ coverage over the sample, z the
    two-sided Gaussian quantile (bisection)."""
    r = np.abs(np.asarray(residual_m, dtype=float))
    base = np.asarray(base_var_m2, dtype=float)
    if r.size == 0:
        return 0.0
    z = NormalDist().inv_cdf(0.5 + 0.5 * coverage)

    def covered(c: float) -> bool:
        return float(np.mean(r <= z * np.sqrt(base + c))) >= coverage

    if covered(0.0):
        return 0.0
    lo, hi = 0.0, float(np.max((r / z) ** 2)) + 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if covered(mid) else (mid, hi)
    return hi


@dataclass(frozen=True, eq=False)
class SpreadFit:
    """The fitted σ²_proc(T) and the per-bin targets (bin mean horizon s, extra variance m²,
    pairs) it was fitted to."""

    spread: ProcessSpread
    bin_horizon_s: np.ndarray
    bin_extra_var_m2: np.ndarray
    bin_count: np.ndarray


def fit_process_spread(
    replay: Replay, bin_edges_s: np.ndarray = BIN_EDGES_S, coverage: float = 0.95
) -> SpreadFit:
    """σ²_proc(T) fitted to the extra variance of each horizon bin (module docstring)."""
    r, base = replay.residual_m, replay.base_var_m2
    centres, extra, counts = [], [], []
    for lo, hi in zip(bin_edges_s[:-1], bin_edges_s[1:], strict=True):
        m = (replay.horizon_s >= lo) & (replay.horizon_s < hi)
        if m.sum() < 20:
            continue
        centres.append(float(replay.horizon_s[m].mean()))
        extra.append(required_extra_variance(r[m], base[m], coverage))
        counts.append(int(m.sum()))
    tc, cc, nc = np.array(centres), np.array(extra), np.array(counts)
    if tc.size == 0:
        raise ValueError("too few probe predictions to fit a spread (fewer than 20 per bin)")
    w = 1.0 / np.maximum(cc, 1.0)  # relative error: the variance spans decades over T
    best = (np.inf, 0.0, 1.0)
    for tau in np.geomspace(0.5, 1e4, 400):
        g = 2.0 * tau * tau * (tc / tau - 1.0 + np.exp(-tc / tau))
        q = max(0.0, float(np.sum(w * w * g * cc) / np.sum(w * w * g * g)))
        err = float(np.sum((w * (q * g - cc)) ** 2))
        if err < best[0]:
            best = (err, q, float(tau))
    return SpreadFit(ProcessSpread(best[1], best[2]), tc, cc, nc)
