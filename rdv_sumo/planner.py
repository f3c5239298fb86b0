"""The rendezvous OCP of the paper (eq. ocp), built once in CasADi and re-solved warm each step.

Four constant-velocity segments leave the UAS position x₀:
  1. to the point of no return  x₁ = x₀ + v₁t₁
  2. to the rendezvous          x₁ + v₂t₂ = p(E[θ_d(T_R)]),  T_R = t₁ + t₂
  3. to the landing site        x₂ + v₃t₃ = S_L
  4. from x₁ to the abort site  x₁ + v₄t₄ = S_A
with ‖vᵢ‖ ≤ v_max, tᵢ ≥ t_c, t₁+t₂+t₃ ≤ t_max, t₁+t₄ ≤ t_max, E₁+E₂+E₃ ≤ E_r, E₁+E₄ ≤ E_r and
cost  w_var·Var[θ_d(T_R)] + t₂ + t₃ − w_t₁·t₁ (+ a tiny w_abort·t₄ that makes the abort leg,
which the text leaves free, unique).
Decision variables are the velocities and durations (12 numbers); everything that changes
between steps (UAS state, car measurement, posterior) is a parameter, so the problem is built
once.  After the decision to proceed the same problem is solved with t₁ = 0 and the abort
rows relaxed ("commit" mode): only the bounds change, not the problem.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from .energy import segment_energy_J
from .path import Path
from .regression import Posterior, Psi
from .uas import UASConfig

PlannerKind = Literal["risk_aware", "risk_neutral", "robust", "prior_only", "pursuit"]
SolverName = Literal["sqp", "ipopt"]

_N_SEG = 4
_NZ = 3 * _N_SEG  # v₁..v₄ (2 each), t₁..t₄


@dataclass(frozen=True)
class PlannerConfig:
    """OCP settings (s for times).  `kind` selects the planner variant (see `batch` baselines)."""

    kind: PlannerKind = "risk_aware"
    horizon_s: float = 200.0
    dwell_time_s: float = 1.0
    decision_time_s: float = 5.0
    variance_weight: float = 1.0
    decision_time_weight: float = 1.0
    solver: SolverName = "sqp"
    max_iterations: int = 100
    abort_time_weight: float = 1e-3

    __optional__ = ("abort_time_weight",)

    def __post_init__(self) -> None:
        if not 0 < self.dwell_time_s <= self.horizon_s / 3:
            raise ValueError("dwell_time_s must lie in (0, horizon_s / 3]: legs 1–3 each take "
                             "at least t_c within the horizon")
        if self.decision_time_s < self.dwell_time_s:
            raise ValueError("decision_time_s (ε) must be at least dwell_time_s (t_c)")
        if self.variance_weight < 0:
            raise ValueError("variance_weight must be >= 0")
        if self.decision_time_weight < 0:
            raise ValueError("decision_time_weight must be >= 0")
        if not 0 <= self.abort_time_weight <= 0.1:
            raise ValueError("abort_time_weight must lie in [0, 0.1]: it only picks among equal plans")
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be at least 1")

    @property
    def learns(self) -> bool:
        """False for the prior_only baseline: the posterior stays at the prior."""
        return self.kind != "prior_only"

    @property
    def decision_rule(self) -> str:
        """How t₁ ≤ ε is decided: "risk" (ρ ≤ E_risk^max and the worst case fits, the paper),
        "nominal" (the mean plan fits: risk_neutral, and prior_only, which has no spread to
        bound), "worst_case" (the worst case fits: robust)."""
        return {"risk_neutral": "nominal", "prior_only": "nominal",
                "robust": "worst_case"}.get(self.kind, "risk")


@dataclass(frozen=True)
class PlanInputs:
    """What the planner needs to know now (m, s, J)."""

    uas_xy_m: tuple[float, float]
    energy_available_J: float  # remaining energy minus the reserve
    theta0_m: float  # measured car position along the route
    car_time_s: float  # car's time since the start of the profile
    posterior: Posterior
    theta0_var_m2: float = 0.0  # variance of θ₀ itself (position measurement noise)


@dataclass(frozen=True, eq=False)
class Plan:
    """A solved OCP.  Rows of the (4, ·) arrays are the PNR, RDV, landing and abort segments."""

    ok: bool
    status: str
    start_m: np.ndarray  # x₀, (2,)
    waypoints_m: np.ndarray  # segment end points, (4, 2)
    velocities_mps: np.ndarray  # (4, 2)
    durations_s: np.ndarray  # (4,)
    energies_J: np.ndarray  # (4,)
    rendezvous_theta_m: float  # E[θ_d(T_R)]
    rendezvous_var_m2: float  # Var[θ_d(T_R)]
    objective: float
    solve_time_s: float
    iterations: int
    committed: bool = False

    @property
    def decision_time_s(self) -> float:
        return float(self.durations_s[0])

    @property
    def rendezvous_time_s(self) -> float:
        """T_R = t₁ + t₂, from now (s)."""
        return float(self.durations_s[0] + self.durations_s[1])

    @property
    def mission_energy_J(self) -> float:
        return float(self.energies_J[:3].sum())

    @property
    def abort_energy_J(self) -> float:
        return float(self.energies_J[0] + self.energies_J[3])


@dataclass
class _Problem:
    """The NLP as CasADi functions of (z, p), shared by every solver built from it."""

    nlp: dict
    lbg: np.ndarray
    ubg: np.ndarray
    evaluate: ca.Function  # (z, p) -> [x₁..x₄ (8), E₁..E₄ (4), θ_R, Var, objective] stacked
    n_param: int
    abort_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


class RendezvousPlanner:
    """Builds the OCP once; `solve()` warm-starts from the previous solution."""

    def __init__(
        self,
        config: PlannerConfig,
        uas: UASConfig,
        path: Path,
        psi: Psi,
        basis_dim: int,
        confidence_z: float = 1.96,
    ) -> None:
        self.config = config
        self.uas = uas
        self.path = path
        self.psi = psi
        self.dim = basis_dim
        self.confidence_z = confidence_z
        self.problem = build_problem(config, uas, path, psi, basis_dim, confidence_z)
        self._solver = make_solver(self.problem, config.solver, config.max_iterations)
        self._reference = (self._solver if config.solver == "ipopt"
                           else make_solver(self.problem, "ipopt", config.max_iterations))
        self._bounds = {flag: self._make_bounds(flag) for flag in (False, True)}
        # The same bounds every solve: convert them to CasADi once, not on every call.
        self._bounds_dm = {flag: {k: ca.DM(v) for k, v in zip(("lbx", "ubx", "lbg", "ubg"),
                                                                b[:4], strict=True)}
                           for flag, b in self._bounds.items()}
        self._warm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._warm_committed = False
        self._warm_time_s = 0.0
        self._warm_source = ""

    # -- parameters -------------------------------------------------------------------------
    def parameters(self, inputs: PlanInputs) -> np.ndarray:
        psi0 = self.psi.cumulative(inputs.car_time_s)[0]
        post = inputs.posterior
        w_var = 0.0 if self.config.kind == "risk_neutral" else self.config.variance_weight
        return np.concatenate([
            np.asarray(inputs.uas_xy_m, dtype=float),
            [inputs.energy_available_J, inputs.theta0_m, inputs.car_time_s],
            psi0, post.mean, post.cov.ravel(),
            self.uas.landing_m, self.uas.abort_m,
            [w_var, self.config.decision_time_weight, inputs.theta0_var_m2],
        ])

    def bounds(self, committed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Box bounds on z and constraint bounds; commit mode pins t₁ = 0, v₁ = 0."""
        return self._bounds[committed][:4]

    def _make_bounds(self, committed: bool) -> tuple[np.ndarray, ...]:
        """(lbx, ubx, lbg, ubg, lo, hi): lo/hi are the stacked bounds widened by the
        feasibility tolerance, so checking a solution is two vector comparisons."""
        c, vmax = self.config, self.uas.max_speed_mps
        lbx = np.concatenate([np.full(2 * _N_SEG, -vmax), np.full(_N_SEG, c.dwell_time_s)])
        ubx = np.concatenate([np.full(2 * _N_SEG, vmax), np.full(_N_SEG, c.horizon_s)])
        lbg, ubg = self.problem.lbg.copy(), self.problem.ubg.copy()
        if committed:
            lbx[[0, 1, 8]] = 0.0
            ubx[[0, 1, 8]] = 0.0
            ubg[self.problem.abort_rows] = np.inf
        lo, hi = np.concatenate([lbx, lbg]), np.concatenate([ubx, ubg])
        return lbx, ubx, lbg, ubg, lo - _slack(lo), hi + _slack(hi)

    # -- initial guess ----------------------------------------------------------------------
    def initial_guess(self, inputs: PlanInputs, committed: bool = False) -> np.ndarray:
        """A feasible-looking start: meet the predicted car at the earliest comfortable time."""
        c, u = self.config, self.uas
        x0 = np.asarray(inputs.uas_xy_m, dtype=float)
        t_grid = np.arange(2 * c.dwell_time_s, c.horizon_s, 1.0)
        psi_g = self.psi.cumulative(inputs.car_time_s + t_grid) - self.psi.cumulative(inputs.car_time_s)
        rdv = self.path.position(inputs.theta0_m + psi_g @ inputs.posterior.mean)
        reach = np.hypot(*(rdv - x0).T) / t_grid
        ok = np.nonzero(reach <= 0.6 * u.max_speed_mps)[0]
        k = int(ok[0]) if len(ok) else len(t_grid) - 1
        t_r, x_r = float(t_grid[k]), rdv[k]
        frac = 0.0 if committed else 0.3
        t1 = max(frac * t_r, c.dwell_time_s) if not committed else 0.0
        x1 = x0 + (x_r - x0) * frac
        t2 = max(t_r - t1, c.dwell_time_s)
        cruise = 0.8 * u.max_speed_mps
        t3 = max(np.hypot(*(np.asarray(u.landing_m) - x_r)) / cruise, c.dwell_time_s)
        t4 = max(np.hypot(*(np.asarray(u.abort_m) - x1)) / cruise, c.dwell_time_s)
        v1 = (x1 - x0) / t1 if t1 > 0 else np.zeros(2)
        v2 = (x_r - x1) / t2
        v3 = (np.asarray(u.landing_m) - x_r) / t3
        v4 = (np.asarray(u.abort_m) - x1) / t4
        return np.concatenate([v1, v2, v3, v4, [t1, t2, t3, t4]])

    # -- solve ------------------------------------------------------------------------------
    def solve(self, inputs: PlanInputs, committed: bool = False, warm: bool = True) -> Plan:
        """Solve for the current inputs.

        Order of attempts: the fast solver warm-started from the last solution; then Ipopt from
        the same point; then Ipopt from the heuristic guess.  The first feasible one is taken;
        if none is, the returned plan has ok=False and the caller must not fly it.
        """
        p = self.parameters(inputs)
        bounds = dict(p=p, **self._bounds_dm[committed])
        have_warm = warm and self._warm is not None and self._warm_committed == committed
        attempts: list[tuple[str, dict | None]] = []
        if have_warm:
            assert self._warm is not None
            z_shifted = self._shifted_warm_start(inputs.car_time_s - self._warm_time_s, committed)
            if self.config.solver == "sqp":
                start = dict(x0=z_shifted)
                # Ipopt's multipliers mislead the SQP line search (seen as stalls); only the
                # SQP's own are worth reusing.
                if self._warm_source == "sqp":
                    start.update(lam_x0=self._warm[1], lam_g0=self._warm[2])
                attempts.append(("sqp", start))
            attempts.append(("ipopt", {"x0": z_shifted}))
        attempts.append(("ipopt", None))  # None: the heuristic guess, made only if needed
        elapsed, plan = 0.0, None
        for name, start in attempts:
            solver = self._solver if name == "sqp" else self._reference
            t_start = time.perf_counter()
            if start is None:
                start = {"x0": self.initial_guess(inputs, committed)}
            try:
                sol = solver(**bounds, **start)
                stats = solver.stats()
            except RuntimeError:
                # CasADi raises from deep inside on some failed QPs; that is a failed attempt.
                elapsed += time.perf_counter() - t_start
                continue
            elapsed += time.perf_counter() - t_start
            z = sol["x"].full().ravel()
            plan = self._plan_from(name, z, sol, stats, elapsed, committed, bounds)
            if plan.ok:
                self._warm = (z, sol["lam_x"].full().ravel(), sol["lam_g"].full().ravel())
                self._warm_committed = committed
                self._warm_time_s = inputs.car_time_s
                self._warm_source = name
                break
        if plan is None:  # every attempt raised
            plan = self._failed_plan(inputs, committed, elapsed)
        return plan

    def _failed_plan(self, inputs: PlanInputs, committed: bool, elapsed: float) -> Plan:
        z = self.initial_guess(inputs, committed)
        return plan_from_solution(self.problem, z, self.parameters(inputs), False,
                                  "solver raised", elapsed, 0, committed)

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from the heuristic guess)."""
        self._warm = None
        self._warm_source = ""

    def _shifted_warm_start(self, elapsed_s: float, committed: bool) -> np.ndarray:
        """The last solution moved forward by the time since it was computed (the usual MPC
        shift): the segment being flown is that much shorter, the rest is unchanged."""
        assert self._warm is not None
        z = self._warm[0].copy()
        k = 2 * _N_SEG + (1 if committed else 0)  # t₂ after the commit, t₁ before
        z[k] = max(z[k] - elapsed_s, self.config.dwell_time_s)
        return z

    def _plan_from(self, name: str, z: np.ndarray, sol: dict, stats: dict, elapsed: float,
                   committed: bool, bounds: dict) -> Plan:
        x = np.concatenate([z, sol["g"].full().ravel()])
        lo, hi = self._bounds[committed][4:]
        # Trust no solver's word alone: the solution must satisfy every row (NaN fails too).
        ok = bool(stats.get("success", False)) and bool(np.all(x >= lo) and np.all(x <= hi))
        status = f"{name}:{stats.get('return_status', '')}"
        return plan_from_solution(self.problem, z, bounds["p"], ok, status, elapsed,
                                  int(stats.get("iter_count", 0)), committed)


_FEAS_TOL = 1e-6


def _slack(bound: np.ndarray, tol: float = _FEAS_TOL) -> np.ndarray:
    """Feasibility tolerance for each bound: absolute below 1, relative above."""
    return tol * np.maximum(1.0, np.abs(np.where(np.isfinite(bound), bound, 0.0)))


def constraints_hold(z: np.ndarray, g: np.ndarray, bounds: dict, tol: float = _FEAS_TOL) -> bool:
    """Every bound and constraint holds to `tol`, relative to bounds above 1 (and no NaN)."""
    x = np.concatenate([z, g])
    lo = np.concatenate([bounds["lbx"], bounds["lbg"]])
    hi = np.concatenate([bounds["ubx"], bounds["ubg"]])
    return bool(np.all(x >= lo - _slack(lo, tol)) and np.all(x <= hi + _slack(hi, tol)))


def plan_from_solution(problem: _Problem, z: np.ndarray, p: np.ndarray, ok: bool, status: str,
                       elapsed: float, iterations: int, committed: bool) -> Plan:
    """A Plan from decision variables z and parameters p."""
    # One stacked output: a single DM → numpy conversion is most of the cost of this call.
    out = problem.evaluate(z, p).full().ravel()
    theta_r, var, obj = out[12:15]
    vel = z[: 2 * _N_SEG].reshape(_N_SEG, 2)
    arrays = [np.array(p[:2]), out[:8].reshape(_N_SEG, 2), vel.copy(), z[2 * _N_SEG:].copy(),
              out[8:12].copy()]
    for a in arrays:
        a.flags.writeable = False
    return Plan(ok, status, *arrays, float(theta_r), float(var), float(obj),
                elapsed, iterations, committed)


def build_problem(config: PlannerConfig, uas: UASConfig, path: Path, psi: Psi, dim: int,
                  confidence_z: float = 1.96) -> _Problem:
    """The one place the OCP is written down.

    The `robust` variant adds rows that make legs 2 and 3 fit the energy and the speed limit
    for a rendezvous at either end of the confidence bound, θ_R ± z·√Var, not just at the mean.
    """
    z = ca.SX.sym("z", _NZ)
    v = [z[2 * i: 2 * i + 2] for i in range(_N_SEG)]
    t = [z[2 * _N_SEG + i] for i in range(_N_SEG)]

    x0 = ca.SX.sym("x0", 2)
    e_avail = ca.SX.sym("e_avail")
    theta0 = ca.SX.sym("theta0")
    car_t0 = ca.SX.sym("car_t0")
    psi0 = ca.SX.sym("psi0", dim)
    mu = ca.SX.sym("mu", dim)
    sigma = ca.SX.sym("sigma", dim * dim)
    s_land = ca.SX.sym("s_land", 2)
    s_abort = ca.SX.sym("s_abort", 2)
    w_var = ca.SX.sym("w_var")
    w_t1 = ca.SX.sym("w_t1")
    var0 = ca.SX.sym("var0")  # Var[θ₀]: the measured start is uncertain too
    p = ca.vertcat(x0, e_avail, theta0, car_t0, psi0, mu, sigma, s_land, s_abort, w_var, w_t1, var0)

    t_r = t[0] + t[1]
    psi_r = psi.cumulative_ca(car_t0 + t_r) - psi0
    theta_r = theta0 + ca.dot(mu, psi_r)
    var = ca.dot(psi_r, ca.mtimes(ca.reshape(sigma, dim, dim), psi_r)) + var0
    rdv = path.position_ca(theta_r)

    x1 = x0 + v[0] * t[0]
    x2 = x1 + v[1] * t[1]
    x3 = x2 + v[2] * t[2]
    x4 = x1 + v[3] * t[3]
    masses = uas.segment_masses_kg
    alpha = uas.hover_coeff_W_per_kg
    energies = [segment_energy_J(ca.dot(v[i], v[i]), t[i], masses[i], alpha) for i in range(_N_SEG)]

    g_eq = [x2 - rdv, x3 - s_land, x4 - s_abort]
    g_speed = [ca.dot(vi, vi) for vi in v]
    g_mission = [t[0] + t[1] + t[2], energies[0] + energies[1] + energies[2] - e_avail]
    g_abort = [t[0] + t[3], energies[0] + energies[3] - e_avail]
    vmax2 = uas.max_speed_mps**2
    g_robust = []
    if config.kind == "robust":
        sd = ca.sqrt(var + 1e-9)  # the offset keeps the derivative finite at zero variance
        for sign in (-1.0, 1.0):
            end = path.position_ca(theta_r + sign * confidence_z * sd)
            d2 = ca.sumsqr(end - x1)
            d3 = ca.sumsqr(s_land - end)
            e2 = masses[1] * d2 / (2.0 * t[1]) + alpha * masses[1] * t[1]
            e3 = masses[2] * d3 / (2.0 * t[2]) + alpha * masses[2] * t[2]
            g_robust += [energies[0] + e2 + e3 - e_avail,
                         d2 - vmax2 * t[1] ** 2, d3 - vmax2 * t[2] ** 2]
    g = ca.vertcat(*g_eq, *g_speed, *g_mission, *g_abort, *g_robust)

    lbg = np.concatenate([np.zeros(6), np.zeros(4), [-np.inf, -np.inf], [-np.inf, -np.inf],
                          np.full(len(g_robust), -np.inf)])
    ubg = np.concatenate([np.zeros(6), np.full(4, vmax2), [config.horizon_s, 0.0],
                          [config.horizon_s, 0.0], np.zeros(len(g_robust))])
    abort_rows = np.array([12, 13])
    # The text's cost with named weights: Var in m², times in s.  The abort leg carries no cost
    # in the text, so any feasible (v₄, t₄) would do and solvers return arbitrary ones; a tiny
    # weight on t₄ makes it unique: the fastest way home that the energy allows.
    f = w_var * var + t[1] + t[2] - w_t1 * t[0] + config.abort_time_weight * t[3]
    evaluate = ca.Function("evaluate", [z, p], [ca.vertcat(x1, x2, x3, x4, *energies, theta_r,
                                                           var, f)])
    return _Problem({"x": z, "p": p, "f": f, "g": g}, lbg, ubg, evaluate, int(p.numel()), abort_rows)


def make_solver(problem: _Problem, solver: SolverName, max_iterations: int = 100) -> ca.Function:
    """sqpmethod+qrqp (fast, warm-startable) or Ipopt (the reference), silent either way."""
    if solver == "sqp":
        opts = {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                              "error_on_fail": False},
            # The cost is linear in the durations, so the exact Hessian is singular: clip it.
            "convexify_strategy": "eigen-clip",
            "max_iter": max_iterations,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }
        return ca.nlpsol("rdv_sqp", "sqpmethod", problem.nlp, opts)
    opts = {
        "ipopt": {"print_level": 0, "tol": 1e-9, "max_iter": max(max_iterations, 300),
                  "bound_relax_factor": 0.0, "constr_viol_tol": 1e-9,
                  "sb": "yes"},
        "print_time": False,
        "error_on_fail": False,
    }
    return ca.nlpsol("rdv_ipopt", "ipopt", problem.nlp, opts)
