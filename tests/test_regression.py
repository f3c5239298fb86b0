"""Bayesian linear regression, the predictive position, and the ψ integrals.

References are independent: the closed-form batch posterior, Monte-Carlo draws of w, and
scipy's adaptive quadrature of φ(θ̇_h(τ)).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad

from rdv_sumo.core.profile import LinearDecayProfile, TabulatedProfile
from rdv_sumo.core.regression import (
    Basis,
    BayesianLinearRegression,
    ClosedFormPsi,
    PolynomialBasis,
    Posterior,
    QuadraturePsi,
    RandomFourierBasis,
    RegressionConfig,
    make_psi,
    predict_position,
    psi,
)

EPS = np.finfo(float).eps

BASES_FOR_POSTERIOR = {
    "poly1": PolynomialBasis(1),
    "poly3": PolynomialBasis(3),
    "rff": RandomFourierBasis(features=20, lengthscale_mps=5.0, signal_std_mps=1.0, seed=0),
}
BASES_FOR_PSI = {
    "poly1": PolynomialBasis(1),
    "poly2": PolynomialBasis(2),
    "poly4": PolynomialBasis(4),
    "rff": RandomFourierBasis(features=20, lengthscale_mps=5.0, signal_std_mps=1.0, seed=0),
}


# The oracle: the paper's closed form, by matrix inversion (not the code under test).
def batch_posterior(
    basis: Basis,
    prior: Posterior,
    noise_std: float,
    h: np.ndarray,
    y: np.ndarray,
) -> Posterior:
    """The closed form: A = σ⁻²ΦΦᵀ + Σ_m⁻¹, Σ_w = A⁻¹, μ_w = A⁻¹(σ⁻²ΦD + Σ_m⁻¹μ₀)."""
    phi = basis.phi(h)  # rows are φ(h_i)ᵀ, i.e. Φ(H)ᵀ
    prior_prec = np.linalg.inv(prior.cov)
    a = phi.T @ phi / noise_std**2 + prior_prec
    cov = np.linalg.inv(a)
    mean = cov @ (phi.T @ np.asarray(y, dtype=float) / noise_std**2 + prior_prec @ prior.mean)
    return Posterior(mean, cov, prior.samples + len(np.atleast_1d(y)))


def _random_problem(basis, rng, n=None):
    """A data set and a non-zero-mean prior (diagonal, as RegressionConfig builds it)."""
    d = basis.dim
    n = int(rng.integers(1, 80)) if n is None else n
    sigma = float(rng.uniform(1.0, 6.0))
    h = rng.uniform(0.0, 10.0, n)
    w_true = rng.normal(0.0, 1.0, d)
    y = basis.phi(h) @ w_true + rng.normal(0.0, sigma, n)
    prior = Posterior(rng.normal(0.0, 3.0, d), np.diag(rng.uniform(1.0, 200.0, d)), 0)
    return prior, sigma, h, y


# ----------------------------------------------------------------------------------------------
# Posterior: recursive rank-one updates against the batch closed form
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(BASES_FOR_POSTERIOR))
def test_recursive_posterior_equals_batch_closed_form(name):
    basis = BASES_FOR_POSTERIOR[name]
    rng = np.random.default_rng(1234)
    for _ in range(60):
        prior, sigma, h, y = _random_problem(basis, rng)
        blr = BayesianLinearRegression(basis, prior, sigma)
        blr.update_many(h, y)
        rec = blr.posterior
        ref = batch_posterior(basis, prior, sigma, h, y)
        # 1e-9 is the target; a cubic basis on h ∈ [0, 10] has cond(A) up to ~1e8, and no
        # double-precision algorithm can then agree to better than a few cond(A)·eps.
        kappa = np.linalg.cond(np.linalg.inv(ref.cov))
        tol = max(1e-9, 20.0 * kappa * EPS)
        assert rec.samples == ref.samples == len(y)
        assert np.linalg.norm(rec.mean - ref.mean) <= tol * np.linalg.norm(ref.mean)
        assert np.max(np.abs(rec.cov - ref.cov)) <= tol * np.max(np.abs(ref.cov))
        # the covariance is symmetric and positive definite after the updates
        np.testing.assert_array_equal(rec.cov, rec.cov.T)
        assert np.linalg.eigvalsh(rec.cov).min() > 0.0


@pytest.mark.parametrize("name", ["poly1", "rff"])
def test_recursive_posterior_matches_hand_formula_exactly_for_one_sample(name):
    """One update: μ₁ = μ₀ + Σ₀φ (y − φᵀμ₀)/(σ² + φᵀΣ₀φ), Σ₁ = Σ₀ − Σ₀φφᵀΣ₀/(σ² + φᵀΣ₀φ)."""
    basis = BASES_FOR_POSTERIOR[name]
    rng = np.random.default_rng(5)
    d = basis.dim
    a = rng.normal(size=(d, d))
    prior = Posterior(rng.normal(size=d), a @ a.T + np.eye(d), 7)
    blr = BayesianLinearRegression(basis, prior, 2.5)
    blr.update(4.2, 3.3)
    phi = basis.phi(4.2)[0]
    s = 2.5**2 + phi @ prior.cov @ phi
    k = prior.cov @ phi / s
    post = blr.posterior
    np.testing.assert_allclose(post.mean, prior.mean + k * (3.3 - phi @ prior.mean), rtol=1e-12)
    np.testing.assert_allclose(post.cov, prior.cov - np.outer(k, k) * s, rtol=1e-12, atol=1e-12)
    assert post.samples == 8
    # Neither the prior nor a posterior already handed out changes with later updates.
    mean_before, prior_mean = post.mean.copy(), prior.mean.copy()
    blr.update(1.0, 1.0)
    np.testing.assert_array_equal(post.mean, mean_before)
    np.testing.assert_array_equal(prior.mean, prior_mean)


@pytest.mark.parametrize("name", list(BASES_FOR_POSTERIOR))
def test_update_order_does_not_matter(name):
    basis = BASES_FOR_POSTERIOR[name]
    rng = np.random.default_rng(99)
    for _ in range(10):
        prior, sigma, h, y = _random_problem(basis, rng, n=40)
        a = BayesianLinearRegression(basis, prior, sigma)
        a.update_many(h, y)
        perm = rng.permutation(len(h))
        b = BayesianLinearRegression(basis, prior, sigma)
        b.update_many(h[perm], y[perm])
        pa, pb = a.posterior, b.posterior
        kappa = np.linalg.cond(np.linalg.inv(pa.cov))
        tol = max(1e-9, 20.0 * kappa * EPS)
        assert np.linalg.norm(pa.mean - pb.mean) <= tol * np.linalg.norm(pa.mean)
        assert np.max(np.abs(pa.cov - pb.cov)) <= tol * np.max(np.abs(pa.cov))


def test_posterior_property_returns_copies():
    basis = PolynomialBasis(1)
    blr = BayesianLinearRegression(basis, Posterior(np.zeros(2), 200.0 * np.eye(2), 0), 3.0)
    post = blr.posterior
    post.mean[:] = 99.0
    post.cov[:] = 0.0
    np.testing.assert_array_equal(blr.posterior.mean, np.zeros(2))
    np.testing.assert_array_equal(blr.posterior.cov, 200.0 * np.eye(2))


def test_posterior_concentrates_on_the_true_weights():
    """The paper's driver: θ̇_d = 1.1·θ̇_h; with 2000 samples the linear fit finds w ≈ (0, 1.1)."""
    rng = np.random.default_rng(3)
    prof = LinearDecayProfile(10.0, 200.0)
    h = prof.mean(rng.uniform(-30.0, 150.0, 2000))
    y = 1.1 * h + rng.normal(0.0, 3.0, h.size)
    prior = Posterior(np.zeros(2), 200.0 * np.eye(2), 0)
    blr = BayesianLinearRegression(PolynomialBasis(1), prior, 3.0)
    blr.update_many(h, y)
    post = blr.posterior
    sd = np.sqrt(np.diag(post.cov))
    assert np.all(np.abs(post.mean - [0.0, 1.1]) < 4.0 * sd)
    assert sd[1] < 0.05


def test_predict_speed_is_phi_mean_and_quadratic_form():
    basis = PolynomialBasis(2)
    prior = Posterior(np.array([0.5, 1.0, -0.02]), np.diag([4.0, 1.0, 0.1]), 0)
    blr = BayesianLinearRegression(basis, prior, 3.0)
    blr.update_many(np.array([2.0, 5.0, 9.0]), np.array([3.0, 6.0, 8.0]))
    post = blr.posterior
    h = np.array([0.0, 3.0, 7.5])
    mean, var = blr.posterior.predict_speed(blr.basis, h)
    for i, hi in enumerate(h):
        phi = np.array([1.0, hi, hi * hi])
        assert mean[i] == pytest.approx(phi @ post.mean, rel=1e-13, abs=1e-13)
        assert var[i] == pytest.approx(phi @ post.cov @ phi, rel=1e-12)


# ----------------------------------------------------------------------------------------------
# Predictive position θ_d(t_f) = θ₀ + wᵀψ
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["poly1", "rff"])
def test_predict_position_is_exact_linear_gaussian_transform(name):
    basis = BASES_FOR_POSTERIOR[name]
    rng = np.random.default_rng(11)
    prior, sigma, h, y = _random_problem(basis, rng, n=30)
    blr = BayesianLinearRegression(basis, prior, sigma)
    blr.update_many(h, y)
    post = blr.posterior
    table = ClosedFormPsi(basis, LinearDecayProfile(10.0, 200.0))
    ps = psi(table, 12.0, 47.0)[0]
    mean, var = predict_position(post, 123.4, ps)
    assert mean == pytest.approx(123.4 + float(post.mean @ ps), rel=1e-14)
    assert var == pytest.approx(float(ps @ post.cov @ ps), rel=1e-13)
    # the variance of θ₀ adds on
    mean2, var2 = predict_position(post, 123.4, ps, theta0_var_m2=9.0)
    assert mean2 == mean
    assert var2 == pytest.approx(var + 9.0, rel=1e-14)

    # Monte-Carlo over w ~ N(μ, Σ): loose, statistical agreement.
    n = 200_000
    w = rng.multivariate_normal(post.mean, post.cov, size=n)
    theta = 123.4 + w @ ps
    sd = np.sqrt(var)
    assert abs(theta.mean() - mean) < 5.0 * sd / np.sqrt(n)
    assert theta.var() == pytest.approx(var, rel=0.02)


# ----------------------------------------------------------------------------------------------
# ψ against scipy.integrate.quad
# ----------------------------------------------------------------------------------------------


def _quad_psi(basis, profile, t0, t1, breaks=()):
    """∫_{t0}^{t1} φ(θ̇_h(τ)) dτ component by component, breaking at the profile's kinks."""
    lo, hi = min(t0, t1), max(t0, t1)
    pts = [p for p in breaks if lo < p < hi] or None
    out = np.empty(basis.dim)
    for j in range(basis.dim):

        def f(tau, j=j):
            return basis.phi(float(profile.mean(tau)))[0, j]

        val, _ = quad(f, t0, t1, epsabs=0.0, epsrel=1e-13, limit=400, points=pts)
        out[j] = val
    return out


def _assert_close_1e8(got, ref):
    # 1e-8 relative to the magnitude of ψ (individual components may cancel to ~0).
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8 * max(1.0, np.abs(ref).max()))


LINEAR_PAIRS = [(0.0, 1.0), (0.0, 20.0), (3.5, 47.25), (20.0, 230.0), (-30.0, -1.0), (-30.0, 150.0)]


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_closed_form_psi_matches_quadrature(name):
    basis = BASES_FOR_PSI[name]
    prof = LinearDecayProfile(10.0, 200.0)
    table = ClosedFormPsi(basis, prof)
    for t0, t1 in LINEAR_PAIRS:
        got = psi(table, t0, t1)
        assert got.shape == (1, basis.dim)
        _assert_close_1e8(got[0], _quad_psi(basis, prof, t0, t1))
    # vectorised t_f
    tf = np.array([1.0, 10.0, 100.0])
    got = psi(table, 5.0, tf)
    assert got.shape == (3, basis.dim)
    for i, t in enumerate(tf):
        _assert_close_1e8(got[i], _quad_psi(basis, prof, 5.0, t))
    # Ψ(0) = 0
    np.testing.assert_array_equal(table.cumulative(0.0), np.zeros((1, basis.dim)))


@pytest.mark.parametrize("name", ["poly2", "rff"])
def test_closed_form_psi_constant_profile(name):
    """Zero slope takes the φ(h₀)·t branch."""
    basis = BASES_FOR_PSI[name]
    prof = LinearDecayProfile(8.0, np.inf)
    assert prof.slope == 0.0
    table = ClosedFormPsi(basis, prof)
    np.testing.assert_allclose(psi(table, 2.0, 12.5)[0], 10.5 * basis.phi(8.0)[0], rtol=1e-14)
    t = ca.SX.sym("t")
    fn = ca.Function("f", [t], [table.cumulative_ca(t)])
    np.testing.assert_allclose(np.array(fn(7.0)).ravel(), 7.0 * basis.phi(8.0)[0], rtol=1e-14)


# An irregular table, starting before t = 0 and ending before the horizon of the queries.
TAB_T = np.array([-12.5, -3.7, 0.0, 2.3, 9.1, 17.0, 21.6, 41.3, 77.7, 120.2])
TAB_V = np.array([6.0, 8.5, 9.0, 11.2, 7.4, 7.9, 5.1, 12.6, 10.0, 5.5])
TAB_QUERIES = [-20.0, -12.5, -5.0, 0.0, 1.0, 2.3, 5.55, 17.3, 60.0, 120.2, 150.0, 300.0]


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_quadrature_psi_matches_scipy_inside_and_outside_the_table(name):
    basis = BASES_FOR_PSI[name]
    prof = TabulatedProfile(TAB_T, TAB_V)
    table = QuadraturePsi(basis, prof, TAB_T)
    # Ψ(t) = ∫_0^t: before the table start (−20), inside, at knots, past the end (150, 300)
    for t in TAB_QUERIES:
        _assert_close_1e8(table.cumulative(t)[0], _quad_psi(basis, prof, 0.0, t, TAB_T))
    # ψ(t₀, t_f) between two arbitrary times, and vectorised
    got = psi(table, -17.0, np.array([-14.0, 33.3, 250.0]))
    for i, t in enumerate([-14.0, 33.3, 250.0]):
        _assert_close_1e8(got[i], _quad_psi(basis, prof, -17.0, t, TAB_T))


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_quadrature_psi_with_a_fine_grid_between_knots(name):
    """A grid finer than the table (what make_psi builds) integrates the same function."""
    basis = BASES_FOR_PSI[name]
    t_tab = np.array([0.0, 2.3, 9.1, 17.0, 21.6, 41.3, 77.7, 120.2])
    v_tab = np.array([9.0, 11.2, 7.4, 7.9, 5.1, 12.6, 10.0, 5.5])
    prof = TabulatedProfile(t_tab, v_tab)
    grid = np.unique(np.concatenate([t_tab, np.arange(0.0, 150.0 + 1.0, 1.0)]))
    table = QuadraturePsi(basis, prof, grid)
    for t in [0.5, 2.3, 5.55, 17.3, 60.0, 119.0, 150.0]:
        _assert_close_1e8(table.cumulative(t)[0], _quad_psi(basis, prof, 0.0, t, t_tab))


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_make_psi_tabulated_profile_starting_before_zero():
    basis = PolynomialBasis(1)
    prof = TabulatedProfile(TAB_T, TAB_V)
    table = make_psi(basis, prof, horizon_s=150.0, step_s=1.0)
    for t in [1.0, 5.55, 60.0]:
        _assert_close_1e8(table.cumulative(t)[0], _quad_psi(basis, prof, 0.0, t, TAB_T))


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_make_psi_tabulated_profile_starting_at_zero(name):
    basis = BASES_FOR_PSI[name]
    t_tab = np.array([0.0, 2.3, 9.1, 17.0, 21.6, 41.3, 77.7, 120.2])
    v_tab = np.array([9.0, 11.2, 7.4, 7.9, 5.1, 12.6, 10.0, 5.5])
    prof = TabulatedProfile(t_tab, v_tab)
    table = make_psi(basis, prof, horizon_s=150.0, step_s=1.0)
    assert isinstance(table, QuadraturePsi)
    assert set(t_tab) <= set(table.t_grid_s)
    assert np.all(np.diff(table.t_grid_s) <= 1.0 + 1e-12)
    for t in [0.5, 5.55, 17.3, 60.0, 150.0]:
        _assert_close_1e8(table.cumulative(t)[0], _quad_psi(basis, prof, 0.0, t, t_tab))


def test_make_psi_picks_the_closed_form_for_linear_decay():
    basis = PolynomialBasis(1)
    prof = LinearDecayProfile(10.0, 200.0)
    table = make_psi(basis, prof, horizon_s=500.0)
    assert isinstance(table, ClosedFormPsi)
    assert table.profile is prof and table.basis is basis


def test_quadrature_psi_rejects_bad_grids():
    prof = TabulatedProfile(np.array([0.0, 10.0]), np.array([5.0, 5.0]))
    basis = PolynomialBasis(1)
    with pytest.raises(ValueError):
        QuadraturePsi(basis, prof, np.array([1.0, 2.0]))  # starts after 0
    with pytest.raises(ValueError):
        QuadraturePsi(basis, prof, np.array([0.0, 2.0, 2.0]))  # not increasing
    with pytest.raises(ValueError):
        QuadraturePsi(basis, prof, np.array([0.0]))


# ----------------------------------------------------------------------------------------------
# The CasADi form used by the planner
# ----------------------------------------------------------------------------------------------


def _ca_values(table, ts):
    t = ca.SX.sym("t")
    fn = ca.Function("psi", [t], [table.cumulative_ca(t)])
    return np.array([np.array(fn(float(x))).ravel() for x in ts])


@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_closed_form_cumulative_ca_equals_numpy(name):
    basis = BASES_FOR_PSI[name]
    table = ClosedFormPsi(basis, LinearDecayProfile(10.0, 200.0))
    ts = np.linspace(-30.0, 400.0, 173)
    ref = table.cumulative(ts)
    got = _ca_values(table, ts)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


# A table with realistic accelerations (|dθ̇_h/dt| < 1 m/s²) at irregular times.
SMOOTH_T = np.array([0.0, 2.3, 9.1, 17.0, 21.6, 41.3, 77.7, 120.2])
SMOOTH_V = np.array([9.0, 11.2, 7.4, 7.9, 5.1, 12.6, 10.0, 5.5])


@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_quadrature_cumulative_ca_spline_follows_numpy(name):
    basis = BASES_FOR_PSI[name]
    prof = TabulatedProfile(SMOOTH_T, SMOOTH_V)
    table = make_psi(basis, prof, horizon_s=150.0, step_s=1.0)
    # exact at the spline's grid points (an interpolating spline on half seconds: the table's
    # own knots in between are the quadrature's, not the spline's)
    grid = np.arange(0.0, 150.25, 0.5)
    np.testing.assert_allclose(
        _ca_values(table, grid),
        table.cumulative(grid),
        rtol=1e-9,
        atol=1e-9 * np.abs(table.cumulative(grid)).max(),
    )
    # between them: 1e-3 of the component's size, and a few mm in θ for the paper's weights
    ts = np.linspace(0.0, 150.0, 1201)
    ref = table.cumulative(ts)
    got = _ca_values(table, ts)
    scale = np.abs(ref).max(axis=0)
    assert np.all(np.abs(got - ref) <= 1e-3 * scale)
    if name == "poly1":
        # In θ for the paper's weights (θ̇_d = 1.1 θ̇_h): the error peaks next to the kinks of
        # the piecewise-linear profile (Ψ is only C¹ there), at ~0.8 cm for this table.
        w = np.array([0.0, 1.1])
        assert np.max(np.abs((got - ref) @ w)) < 0.03


def test_quadrature_cumulative_ca_spline_within_a_millimetre_on_a_smooth_profile():
    t_tab = np.arange(0.0, 151.0, 1.0)
    prof = TabulatedProfile(t_tab, 10.0 + 2.0 * np.sin(t_tab / 10.0))
    table = QuadraturePsi(PolynomialBasis(1), prof, t_tab)
    ts = np.linspace(0.0, 150.0, 1201)
    err = np.abs(_ca_values(table, ts) - table.cumulative(ts))
    assert err.max() < 1e-3


def test_quadrature_cumulative_ca_outside_the_grid_matches_numpy():
    basis = PolynomialBasis(1)
    prof = TabulatedProfile(SMOOTH_T, SMOOTH_V)
    table = QuadraturePsi(basis, prof, np.arange(0.0, 151.0, 1.0))
    ts = np.array([160.0, 200.0])
    np.testing.assert_allclose(_ca_values(table, ts), table.cumulative(ts), rtol=1e-3)


# ----------------------------------------------------------------------------------------------
# Bases and configuration
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_basis_antiderivative_and_casadi_forms(name):
    basis = BASES_FOR_PSI[name]
    h = np.array([0.3, 4.0, 11.7])
    # dF/dh = φ by central differences
    step = 1e-5
    dF = (basis.antiderivative(h + step) - basis.antiderivative(h - step)) / (2 * step)
    np.testing.assert_allclose(dF, basis.phi(h), rtol=1e-6, atol=1e-6)
    x = ca.SX.sym("h")
    f_phi = ca.Function("phi", [x], [basis.phi_ca(x)])
    f_ad = ca.Function("ad", [x], [basis.antiderivative_ca(x)])
    for _i, hi in enumerate(h):
        np.testing.assert_allclose(np.array(f_phi(hi)).ravel(), basis.phi(hi)[0], rtol=1e-13)
        np.testing.assert_allclose(
            np.array(f_ad(hi)).ravel(), basis.antiderivative(hi)[0], rtol=1e-13
        )
    assert basis.phi(h).shape == (3, basis.dim)


def test_polynomial_basis_values_and_validation():
    np.testing.assert_array_equal(PolynomialBasis(1).phi(3.0), [[1.0, 3.0]])
    np.testing.assert_array_equal(PolynomialBasis(3).phi(2.0), [[1.0, 2.0, 4.0, 8.0]])
    assert PolynomialBasis(4).dim == 5
    with pytest.raises(ValueError):
        PolynomialBasis(0)


def test_rff_kernel_approximation_and_determinism():
    a = RandomFourierBasis(features=4000, lengthscale_mps=5.0, signal_std_mps=2.0, seed=3)
    b = RandomFourierBasis(features=4000, lengthscale_mps=5.0, signal_std_mps=2.0, seed=3)
    np.testing.assert_array_equal(a.omega, b.omega)
    np.testing.assert_array_equal(a.offset, b.offset)
    h = np.array([0.0, 2.0, 5.0, 10.0])
    k = a.phi(h) @ a.phi(h).T
    exact = 4.0 * np.exp(-((h[:, None] - h[None, :]) ** 2) / (2 * 25.0))
    np.testing.assert_allclose(k, exact, atol=0.15)
    c = RandomFourierBasis(features=20, seed=4)
    assert not np.array_equal(c.omega, RandomFourierBasis(features=20, seed=3).omega)
    with pytest.raises(ValueError):
        RandomFourierBasis(features=0)
    with pytest.raises(ValueError):
        RandomFourierBasis(lengthscale_mps=0.0)


def test_regression_config_builds_basis_and_prior():
    cfg = RegressionConfig()
    assert isinstance(cfg.make_basis(), PolynomialBasis)
    prior = cfg.prior()
    np.testing.assert_array_equal(prior.mean, np.zeros(2))
    np.testing.assert_array_equal(prior.cov, 200.0 * np.eye(2))
    assert prior.samples == 0
    cfg = RegressionConfig(degree=2, prior_mean=(0.5, 1.0, 0.0), prior_variance=10.0)
    np.testing.assert_array_equal(cfg.prior().mean, [0.5, 1.0, 0.0])
    np.testing.assert_array_equal(cfg.prior().cov, 10.0 * np.eye(3))
    rff = RegressionConfig(basis="rff", rff_features=7, rff_seed=2)
    assert rff.make_basis().dim == 7
    assert rff.prior().cov.shape == (7, 7)


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"prior_mean": (1.0,)}, "prior_mean needs 2"),
        ({"prior_mean": (1.0, 2.0, 3.0)}, "prior_mean needs 2"),
        ({"degree": 2, "prior_mean": (1.0, 2.0)}, "prior_mean needs 3"),
        ({"basis": "rff", "rff_features": 5, "prior_mean": (0.0, 0.0)}, "prior_mean needs 5"),
        ({"basis": "spline"}, "basis"),
        ({"degree": 0}, "degree"),
        ({"prior_variance": 0.0}, "prior_variance"),
        ({"prior_variance": -1.0}, "prior_variance"),
    ],
)
def test_regression_config_errors(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        RegressionConfig(**kwargs)


def test_blr_rejects_mismatched_prior_and_bad_noise():
    basis = PolynomialBasis(1)
    with pytest.raises(ValueError):
        BayesianLinearRegression(basis, Posterior(np.zeros(3), np.eye(3), 0), 1.0)
    with pytest.raises(ValueError):
        BayesianLinearRegression(basis, Posterior(np.zeros(2), np.eye(3), 0), 1.0)
    with pytest.raises(ValueError):
        BayesianLinearRegression(basis, Posterior(np.zeros(2), np.eye(2), 0), 0.0)
    blr = BayesianLinearRegression(basis, Posterior(np.zeros(2), np.eye(2), 0), 1.0)
    with pytest.raises(ValueError):
        blr.update_many(np.array([1.0, 2.0]), np.array([1.0]))  # lengths differ


@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_psi_read_from_its_lattice_is_the_computed_psi_bit_for_bit(name):
    """Times on the 0.5 s lattice are read from a table made by the same vectorised
    arithmetic: the same numbers as computing them, mixed with times off it or not."""
    rng = np.random.default_rng(7)
    t_tab = np.arange(0.0, 400.0)
    prof = TabulatedProfile(t_tab, rng.uniform(2.0, 15.0, t_tab.size))
    table = make_psi(BASES_FOR_PSI[name], prof, horizon_s=300.0, step_s=1.0)
    on = np.arange(-3.0, 305.0, 0.5)
    for _ in range(50):
        t = rng.choice(on, size=int(rng.integers(16, 400)))
        if rng.random() < 0.5:
            t = np.concatenate([t, rng.uniform(-5.0, 310.0, 20)])
        assert np.array_equal(table.cumulative(t), table._at(t, table._cum))


def test_polynomial_basis_degree_one_is_the_power_formula_bit_for_bit():
    """Degree 1 writes [1, h] directly: the same numbers as h ** [0, 1], NaN and inf too."""
    h = np.array([-7.25, -0.0, 0.0, 1e-300, 3.0, 1e300, np.inf, -np.inf, np.nan])
    np.testing.assert_array_equal(PolynomialBasis(1).phi(h), h[:, None] ** np.arange(2))
    assert PolynomialBasis(1).phi(h).shape == (h.size, 2)


@pytest.mark.parametrize("name", list(BASES_FOR_PSI))
def test_psi_inside_its_grid_is_the_general_formula_bit_for_bit(name):
    """Times all inside the grid skip the before/after selections: the same numbers as the
    general branch, which one time outside the grid forces; one time is kept, as a copy."""
    rng = np.random.default_rng(11)
    t_tab = np.arange(0.0, 400.0)
    prof = TabulatedProfile(t_tab, rng.uniform(2.0, 15.0, t_tab.size))
    table = make_psi(BASES_FOR_PSI[name], prof, horizon_s=300.0, step_s=1.0)
    for _ in range(30):
        t = rng.uniform(0.0, 300.0, int(rng.integers(1, 80)))
        t[0] = table.t_grid_s[-1] if rng.random() < 0.3 else t[0]  # the last knot: inside
        general = table._at(np.concatenate([t, [-2.0]]), table._cum)[:-1]
        assert np.array_equal(table._at(t, table._cum), general)
    first = table.cumulative(123.4)
    np.testing.assert_array_equal(first, table._at_scalar(123.4))
    first[:] = 0.0  # the caller's copy: the kept value is not touched
    np.testing.assert_array_equal(table.cumulative(123.4), table._at_scalar(123.4))
    np.testing.assert_array_equal(table.cumulative(50.0), table._at_scalar(50.0))


def test_table_sizes_are_known_before_the_tables_are_made():
    """A route's and Ψ's tables are made at their first use; their sizes (the problem's
    shape) are known before, and are the sizes of the tables then made."""
    from rdv_sumo.core.path import PolylinePath

    rng = np.random.default_rng(4)
    for _ in range(6):
        road = PolylinePath(np.cumsum(rng.normal(0.0, 80.0, (int(rng.integers(2, 30)), 2)), 0))
        size = road.table_size
        assert "table" not in road.__dict__
        assert road.table.size == size
    for knots in (np.arange(0.0, 400.0), np.array([0.0, 3.5, 7.0, 10.0, 40.0, 41.5, 400.0])):
        prof = TabulatedProfile(knots, rng.uniform(2.0, 15.0, knots.size))
        for basis in BASES_FOR_PSI.values():
            table = make_psi(basis, prof, horizon_s=300.0, step_s=1.0)
            size = table.table_size
            assert "table" not in table.__dict__
            assert table.table.size == size
