"""The rendezvous OCP of the paper (eq. ocp), written down once in CasADi.

Four constant-velocity segments leave the UAS position x₀:
  1. to the point of no return  x₁ = x₀ + v₁t₁
  2. to the rendezvous          x₁ + v₂t₂ = p(E[θ_d(T_R)]),  T_R = t₁ + t₂
  3. to the landing site        x₂ + v₃t₃ = S_L
  4. from x₁ to the abort site  x₁ + v₄t₄ = S_A
with ‖vᵢ‖ ≤ v_max, tᵢ ≥ t_c, t₁+t₂+t₃ ≤ t_max, t₁+t₄ ≤ t_max, E₁+E₂+E₃ ≤ E_r, E₁+E₄ ≤ E_r and
cost  w_var·Var[θ_d(T_R)] + t₂ + t₃ − w_t₁·t₁ (+ a tiny w_abort·t₄ that makes the abort leg,
which the text leaves free, unique).

Decision variables (`DECISION`), parameters (`param_layout`), constraint rows (the problem's
`rows`) and outputs (`OUTPUTS`) are named blocks (`rdv_sumo.core.layout`): nothing outside this
module reads them by position.  The transcription (which solver, warm starts, the attempt
ladder) is `rdv_sumo.core.planner`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from rdv_sumo.core.energy import segment_energy_J, straight_leg_energy_from_sq_J
from rdv_sumo.core.layout import Layout
from rdv_sumo.core.path import Path
from rdv_sumo.core.regression import Psi
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.core.uas import UASConfig

N_SEG = 4  # PNR, rendezvous, landing, abort

# z = [v₁ v₂ v₃ v₄ (2 each, m/s), t₁ t₂ t₃ t₄ (s)]; the robust variant with the flyable worst
# case adds its recourse, [T_lo, t3_lo, T_hi, t3_hi] (s): when it would meet a car at each end
# of the bound (from now) and how long it would then take to land.
DECISION = Layout((("v", 2 * N_SEG), ("t", N_SEG)))
ROBUST_DECISION = Layout((("v", 2 * N_SEG), ("t", N_SEG), ("recourse", 4)))
# The risk-aware variant with the flyable worst case arrives early and waits: t_w (s) hovering
# at the rendezvous point before the mean car arrives, and a slack (m, ≥ 0) on its row.
EARLY_DECISION = Layout((("v", 2 * N_SEG), ("t", N_SEG), ("wait", 1), ("slack", 1)))
# Cost per metre of slack on the arrive-early row: an early-enough arrival comes before a later
# decision (w_t₁ = 1/s) by this much.
SLACK_WEIGHT = 1000.0
# evaluate(z, p): the waypoints x₁..x₄ (m), E₁..E₄ (J), θ_R (m), Var (m²), the objective
OUTPUTS = Layout(
    (("waypoints", 2 * N_SEG), ("energies", N_SEG), ("theta_r", 1), ("var", 1), ("objective", 1))
)


def param_layout(dim: int, path_table: int = 0, psi_table: int = 0) -> Layout:
    """Everything that changes between solves, for a basis of `dim` functions: the UAS
    position (m) and energy above the reserve (J), the car's measured θ₀ (m) and clock (s),
    ψ at that clock, the posterior mean and covariance (row-major), S_L and S_A (m), the car's
    measured offset from the route's centreline (m: the lane it drives in), the cost weights
    and Var[θ₀] (m²), and the factor c on the parameter variance (see `core.prediction`).
    Last, the route's numbers (`Path.table`) and Ψ's (`Psi.table`): the same for a whole
    mission, but parameters so that the problem, and its compiled code, depend on their sizes
    alone (`core.piecewise`), and one problem serves every route of those sizes."""
    return Layout(
        (
            ("x0", 2),
            ("e_avail", 1),
            ("theta0", 1),
            ("car_t0", 1),
            ("psi0", dim),
            ("mu", dim),
            ("sigma", dim * dim),
            ("s_land", 2),
            ("s_abort", 2),
            ("rdv_offset", 2),
            ("w_var", 1),
            ("w_t1", 1),
            ("w_energy", 1),
            ("var0", 1),
            ("var_scale", 1),
            ("path_table", path_table),
            ("psi_table", psi_table),
        )
    )


@dataclass(frozen=True)
class Problem:
    """The NLP as CasADi functions of (z, p), shared by every solver built from it.

    rows: the constraint rows by name; lbg/ubg their bounds in that order; `evaluate` gives
    the OUTPUTS, `constraints` the rows g(z, p)."""

    nlp: dict
    params: Layout
    rows: Layout
    decision: Layout
    lbg: np.ndarray
    ubg: np.ndarray
    evaluate: ca.Function
    constraints: ca.Function
    # The rows whose upper bound is t_max (the rendezvous flight's, the abort path's and the
    # recourse's landing times): a plan made near the mission's end bounds them by the time
    # left instead (`RendezvousPlanner`), without a new problem.
    horizon_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    @property
    def abort_rows(self) -> np.ndarray:
        """The rows that keep the abort path feasible (relaxed after the commit)."""
        return np.r_[self.rows["abort_time"], self.rows["abort_energy"]]


def build_problem(
    horizon_s: float,
    abort_time_weight: float,
    robust: bool,
    uas: UASConfig,
    path: Path,
    psi: Psi,
    dim: int,
    confidence_z: float = 1.96,
    spread: ProcessSpread | None = None,
    worst_case: str = "flyable",
    dwell_time_s: float = 1.0,
    arrive_early: bool = False,
    shape: ResidualShape | None = None,
    tables_as_parameters: bool = True,
) -> Problem:
    """The one place the OCP is written down.

    The route's and Ψ's numbers are read from the parameter blocks "path_table" and
    "psi_table": the problem (and its compiled code) depends on `path` and `psi` only through
    those blocks' sizes.  With `tables_as_parameters` False they are written in instead (the
    same numbers and arithmetic, no table blocks: what CasADi's interpreter runs fastest).

    `robust` adds, for each end of the confidence bound, rows that keep a rendezvous there
    within the energy and the speed limit: with `worst_case` "flyable" a recourse flight from
    the PNR that meets a car driving along that end, θ(T) = E[θ_d(T)] ± z·sd(T), at a time T of
    its own and then lands within t_max (the risk check's `meeting_energy_J`, as constraints);
    with "same_times" legs 2 and 3 to the bound's ends at T_R in the plan's own t₂ and t₃.

    `arrive_early` (the risk-aware variant, with the flyable worst case) lets leg 2 end t_w
    before the mean car arrives, the UAS hovering at the point meanwhile (T_R = t₁ + t₂ + t_w,
    E₂ includes the hover), and asks, softly, that a car at the bound's fast end not have
    passed the point when the UAS gets there: waiting costs little, catching up may be
    impossible for a UAS hardly faster than the car.

    The bound's ends are mean ∓ z·sd, or with a residual `shape` its quantiles at Φ(∓z)
    (`rdv_sumo.core.shape`), at their own horizon.
    """
    flyable = robust and worst_case == "flyable"
    early = arrive_early and worst_case == "flyable" and not robust
    decision = ROBUST_DECISION if flyable else (EARLY_DECISION if early else DECISION)
    z = ca.SX.sym("z", decision.size)
    vz, tz = z[decision["v"]], z[decision["t"]]
    v = [vz[2 * i : 2 * i + 2] for i in range(N_SEG)]
    t = [tz[i] for i in range(N_SEG)]
    spread = spread or ProcessSpread()
    if tables_as_parameters:
        params = param_layout(dim, path.table.size, psi.table.size)
    else:
        params = param_layout(dim)
    p, q = params.symbols()
    table, road = (q["psi_table"], q["path_table"]) if tables_as_parameters else (None, None)

    t_w = z[decision["wait"]][0] if early else 0.0
    t_r = t[0] + t[1] + t_w
    psi_r = psi.cumulative_ca(q["car_t0"] + t_r, table) - q["psi0"]
    theta_r = q["theta0"] + ca.dot(q["mu"], psi_r)
    # Var[θ_d(T_R)] = c·ψᵀΣψ + Var θ₀ + σ²_proc(T_R): the prediction of `core.prediction`.
    var = (
        q["var_scale"] * ca.dot(psi_r, ca.mtimes(ca.reshape(q["sigma"], dim, dim), psi_r))
        + q["var0"]
        + spread.var_ca(t_r)
    )
    # Meet the car, not the centreline: p(θ_R) plus the lane offset it was measured at.
    rdv = path.position_ca(theta_r, road) + q["rdv_offset"]

    x1 = q["x0"] + v[0] * t[0]
    x2 = x1 + v[1] * t[1]
    x3 = x2 + v[2] * t[2]
    x4 = x1 + v[3] * t[3]
    masses = uas.segment_masses_kg
    alpha = uas.hover_coeff_W_per_kg
    energies = [segment_energy_J(ca.dot(v[i], v[i]), t[i], masses[i], alpha) for i in range(N_SEG)]
    if early:
        energies[1] = energies[1] + segment_energy_J(0.0, t_w, masses[1], alpha)
    e_avail = q["e_avail"]
    vmax2 = uas.max_speed_mps**2

    # (name, expression, lower bound, upper bound), in row order
    rows: list[tuple[str, ca.SX, np.ndarray, np.ndarray]] = [
        ("rendezvous", x2 - rdv, np.zeros(2), np.zeros(2)),
        ("landing", x3 - q["s_land"], np.zeros(2), np.zeros(2)),
        ("abort_site", x4 - q["s_abort"], np.zeros(2), np.zeros(2)),
        ("speed", ca.vertcat(*[ca.dot(vi, vi) for vi in v]), np.zeros(4), np.full(4, vmax2)),
        ("mission_time", t_r + t[2], [-np.inf], [horizon_s]),
        ("mission_energy", energies[0] + energies[1] + energies[2] - e_avail, [-np.inf], [0.0]),
        ("abort_time", t[0] + t[3], [-np.inf], [horizon_s]),
        ("abort_energy", energies[0] + energies[3] - e_avail, [-np.inf], [0.0]),
    ]

    def predicted(horizon: ca.SX) -> tuple[ca.SX, ca.SX]:
        """E and Var of θ_d at `horizon` from now, as for T_R."""
        psi_h = psi.cumulative_ca(q["car_t0"] + horizon, table) - q["psi0"]
        var_h = (
            q["var_scale"] * ca.dot(psi_h, ca.mtimes(ca.reshape(q["sigma"], dim, dim), psi_h))
            + q["var0"]
            + spread.var_ca(horizon)
        )
        return q["theta0"] + ca.dot(q["mu"], psi_h), var_h

    def factor(sign: float, horizon: ca.SX) -> ca.SX:
        """The bound's end (sign −1 low, +1 high) in sds from the mean, at `horizon`."""
        return (
            sign * confidence_z if shape is None else shape.factor_ca(sign, confidence_z, horizon)
        )

    if early:
        slack = z[decision["slack"]][0]
        arrive = t[0] + t[1]
        mean_a, var_a = predicted(arrive)
        fast = mean_a + factor(1.0, arrive) * ca.sqrt(var_a + 1e-9)
        rows.append(("ahead", fast - theta_r - slack, [-np.inf], [0.0]))
    if flyable:
        rz = z[decision["recourse"]]
        g_robust, lo_r, hi_r = [], [], []
        for k, sign in enumerate((-1.0, 1.0)):
            meet, t3 = rz[2 * k], rz[2 * k + 1]
            mean_m, var_m = predicted(meet)
            end = path.position_ca(mean_m + factor(sign, meet) * ca.sqrt(var_m + 1e-9), road)
            end = end + q["rdv_offset"]
            tau2 = meet - t[0]
            d2 = ca.sumsqr(end - x1)
            d3 = ca.sumsqr(q["s_land"] - end)
            e2 = straight_leg_energy_from_sq_J(d2, tau2, masses[1], alpha)
            e3 = straight_leg_energy_from_sq_J(d3, t3, masses[2], alpha)
            g_robust += [
                tau2,
                meet + t3,
                energies[0] + e2 + e3 - e_avail,
                d2 - vmax2 * tau2**2,
                d3 - vmax2 * t3**2,
            ]
            lo_r += [dwell_time_s, -np.inf, -np.inf, -np.inf, -np.inf]
            hi_r += [np.inf, horizon_s, 0.0, 0.0, 0.0]
        rows.append(("robust", ca.vertcat(*g_robust), np.array(lo_r), np.array(hi_r)))
    elif robust:
        sd = ca.sqrt(var + 1e-9)  # the offset keeps the derivative finite at zero variance
        g_robust = []
        for sign in (-1.0, 1.0):
            end = path.position_ca(theta_r + factor(sign, t_r) * sd, road) + q["rdv_offset"]
            d2 = ca.sumsqr(end - x1)
            d3 = ca.sumsqr(q["s_land"] - end)
            e2 = straight_leg_energy_from_sq_J(d2, t[1], masses[1], alpha)
            e3 = straight_leg_energy_from_sq_J(d3, t[2], masses[2], alpha)
            g_robust += [
                energies[0] + e2 + e3 - e_avail,
                d2 - vmax2 * t[1] ** 2,
                d3 - vmax2 * t[2] ** 2,
            ]
        rows.append(("robust", ca.vertcat(*g_robust), np.full(6, -np.inf), np.zeros(6)))
    row_layout = Layout(tuple((name, int(expr.numel())) for name, expr, _, _ in rows))
    horizon_rows = [row_layout.index("mission_time", 0), row_layout.index("abort_time", 0)]
    if flyable:  # each end's landing time, meet + t3 (the second of its five rows)
        horizon_rows += [row_layout.index("robust", 1), row_layout.index("robust", 6)]
    g = ca.vertcat(*(expr for _, expr, _, _ in rows))
    lbg = np.concatenate([np.asarray(lo, dtype=float) for _, _, lo, _ in rows])
    ubg = np.concatenate([np.asarray(hi, dtype=float) for _, _, _, hi in rows])
    # The text's cost with named weights: Var in m², times in s.  The abort leg carries no cost
    # in the text, so any feasible (v₄, t₄) would do and solvers return arbitrary ones; a tiny
    # weight on t₄ makes it unique: the fastest way home that the energy allows.
    f = q["w_var"] * var + t[1] + t_w + t[2] - q["w_t1"] * t[0] + abort_time_weight * t[3]
    # After the decision the planner may weigh the energy of the meeting and the landing
    # (J): the flight the worst case was judged on is the cheapest one (`core.risk`).
    f = f + q["w_energy"] * (energies[1] + energies[2])
    if early:
        f = f + SLACK_WEIGHT * z[decision["slack"]][0]
    outputs = {
        "waypoints": ca.vertcat(x1, x2, x3, x4),
        "energies": ca.vertcat(*energies),
        "theta_r": theta_r,
        "var": var,
        "objective": f,
    }
    evaluate = ca.Function("evaluate", [z, p], [ca.vertcat(*(outputs[n] for n in OUTPUTS.names))])
    return Problem(
        {"x": z, "p": p, "f": f, "g": g},
        params,
        row_layout,
        decision,
        lbg,
        ubg,
        evaluate,
        ca.Function("constraints", [z, p], [g]),
        np.array(horizon_rows, dtype=int),
    )


def make_solver(problem: Problem, solver: str, max_iterations: int = 100) -> ca.Function:
    """sqpmethod+qrqp (fast, warm-startable), Ipopt (the reference) or "ipopt_warm" (Ipopt
    started from a solution and its multipliers), silent either way."""
    if solver == "sqp":
        opts = {
            "qpsol": "qrqp",
            "qpsol_options": {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
                # Measured on a fleet's warm solves: a QP that has not converged in 200
                # iterations seldom does in its default 1,000, and those QPs made the SQP's slow
                # tail (up to 0.7 s a solve); the SQP then stops or Ipopt takes over.
                "max_iter": 200,
            },
            # The cost is linear in the durations, so the exact Hessian is singular: clip it.
            "convexify_strategy": "eigen-clip",
            "max_iter": max_iterations,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
            # Nothing reads the parameters' multipliers; without them the compiled solver is
            # half the code (and half the compile time).
            "calc_lam_p": False,
        }
        return ca.nlpsol("rdv_sqp", "sqpmethod", problem.nlp, opts)
    ipopt = {
        "print_level": 0,
        "tol": 1e-9,
        "max_iter": max(max_iterations, 300),
        "bound_relax_factor": 0.0,
        "constr_viol_tol": 1e-9,
        "sb": "yes",
    }
    if solver == "ipopt_warm":  # from a solution and its multipliers: start near the end
        ipopt.update(
            warm_start_init_point="yes",
            warm_start_bound_push=1e-9,
            warm_start_mult_bound_push=1e-9,
            mu_init=1e-6,
        )
    opts = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
    return ca.nlpsol("rdv_ipopt", "ipopt", problem.nlp, opts)


@dataclass(frozen=True)
class Feasibility:
    """Phase 1 of the problem: the least total violation of its rows over the same box, as an
    NLP in (z, s_lo, s_hi) with lbg − s_lo ≤ g ≤ ubg + s_hi and s ≥ 0 (Ipopt, built on demand).
    A rendezvous is infeasible when this stays above a tolerance from every start."""

    solver: ca.Function
    n_z: int
    n_rows: int

    def violation(
        self,
        z0: np.ndarray,
        p: np.ndarray,
        lbx: np.ndarray,
        ubx: np.ndarray,
        lbg: np.ndarray,
        ubg: np.ndarray,
    ) -> tuple[float, np.ndarray, float]:
        """From `z0`: the largest row violation at the point phase 1 reached (inf when the
        solver raises), that point of the decision variables, and the largest slack there
        (what phase 1 itself claims; the two differ when its solve stopped short)."""
        n = self.n_rows
        lo = np.where(np.isfinite(lbg), lbg, -1e20)
        hi = np.where(np.isfinite(ubg), ubg, 1e20)
        x0 = np.concatenate([z0, np.zeros(2 * n)])
        try:
            sol = self.solver(
                x0=x0,
                p=p,
                lbx=np.concatenate([lbx, np.zeros(2 * n)]),
                ubx=np.concatenate([ubx, np.full(2 * n, np.inf)]),
                lbg=np.concatenate([lo, np.full(n, -np.inf)]),
                ubg=np.concatenate([np.full(n, np.inf), hi]),
            )
        except RuntimeError:
            return float("inf"), np.asarray(z0, dtype=float), float("inf")
        x = sol["x"].full().ravel()
        # The rows' own violation at the point reached, not the slacks': a failed phase-1 solve
        # stops at a point whose slacks may be zero while its rows are far off.
        rows = sol["g"].full().ravel()[:n] - x[self.n_z : self.n_z + n]  # g = (g + s_lo) − s_lo
        off = np.maximum(np.maximum(lbg - rows, rows - ubg), 0.0)
        off = np.where(np.isnan(off), np.inf, off)
        slack = float(np.max(x[self.n_z :], initial=0.0))
        return float(np.max(off, initial=0.0)), x[: self.n_z], slack


def build_feasibility(problem: Problem) -> Feasibility:
    """The phase-1 problem of `problem` (see `Feasibility`)."""
    z, p, g = problem.nlp["x"], problem.nlp["p"], problem.nlp["g"]
    n = int(g.numel())
    s_lo, s_hi = ca.SX.sym("s_lo", n), ca.SX.sym("s_hi", n)
    nlp = {
        "x": ca.vertcat(z, s_lo, s_hi),
        "p": p,
        "f": ca.sum1(s_lo) + ca.sum1(s_hi),
        "g": ca.vertcat(g + s_lo, g - s_hi),
    }
    opts = {
        "ipopt": {"print_level": 0, "tol": 1e-10, "max_iter": 500, "sb": "yes"},
        "print_time": False,
        "error_on_fail": False,
    }
    return Feasibility(ca.nlpsol("rdv_phase1", "ipopt", nlp, opts), int(z.numel()), n)
