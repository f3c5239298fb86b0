"""The planner: the OCP (`rdv_sumo.core.ocp`) built once and re-solved warm every step.

Everything that changes between steps (UAS state, car measurement, posterior) is a parameter, so
the problem is built once.  After the decision to proceed the same problem is solved with
t₁ = 0 and the abort rows relaxed ("commit" mode): only the bounds change, not the problem.
Order of attempts per solve: the fast SQP warm-started from the last solution, Ipopt from the
same point, Ipopt from a heuristic guess; every solution is checked against every row.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import casadi as ca
import numpy as np

from rdv_sumo.core.ocp import (
    N_SEG,
    OUTPUTS,
    Feasibility,
    Problem,
    build_feasibility,
    build_problem,
    make_solver,
    param_layout,
)
from rdv_sumo.core.path import Path
from rdv_sumo.core.prediction import Prediction
from rdv_sumo.core.reach import out_of_reach
from rdv_sumo.core.regression import Posterior, Psi
from rdv_sumo.core.shape import ResidualShape
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.core.uas import UASConfig
from rdv_sumo.core.variants import VARIANTS, PlannerKind, PlannerVariant

SolverName = Literal["sqp", "ipopt"]

# Exit reasons of a compiled sqpmethod (`Compiler.sqp_solver`), by the code in its lam_p[0].
SQP_STATUS = {
    1: "Solve_Succeeded",
    2: "Maximum_Iterations_Exceeded",
    3: "Search_Direction_Becomes_Too_Small",
}


class Compiler(Protocol):
    """Makes compiled twins of CasADi functions: the same inputs, outputs and numbers, only
    faster (`rdv_sumo.compiled.CachedCompiler`); None where it cannot (no C compiler)."""

    @property
    def available(self) -> bool:
        """Whether it can compile at all (then the planner builds its problem for it)."""

    def function(self, fn: ca.Function) -> ca.Function | None:
        """`fn` compiled."""

    def sqp_solver(self, solver: ca.Function) -> ca.Function | None:
        """A sqpmethod solver compiled whole; its lam_p output carries [code, iterations]
        (`SQP_STATUS`) instead of the parameters' multipliers."""


class _Buffered:
    """A CasADi function evaluated in place on fixed numpy arrays: no conversion per call."""

    def __init__(self, fn: ca.Function) -> None:
        self.function = fn
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buffer, self._eval = fn.buffer()
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self) -> None:
        """Evaluate; RuntimeError when the function reports a failure."""
        self._eval()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"{self.function.name()} failed (return code {self._buffer.ret()})")

    def stats(self) -> dict:
        return self._buffer.stats()


@dataclass(frozen=True)
class PlannerConfig:
    """OCP settings (s for times).  `kind` selects the planner variant (`VARIANTS`).

    Attributes:
        kind: The planner.  `risk_aware`: the paper's (variance cost and the risk check);
            `risk_neutral`: no variance cost, no risk check, commits to the mean;
            `robust`: the energy and speed rows must hold at both ends of the confidence
            bound; `prior_only`: no learning, the historical profile alone; `pursuit`:
            constant-bearing interception with an energy-return check, no prediction.
        horizon_s: t_max, the latest time (from now) a plan may end.
        dwell_time_s: t_c, the shortest a leg may last.  In (0, horizon_s / 3], and at
            least `[mission] time_step_s`.
        decision_time_s: ε: the UAS decides (proceed or abort) once the planned time to the
            point of no return t₁ ≤ ε.  At least dwell_time_s.
        variance_weight: w_var, the cost per m² of Var[θ_d(T_R)], the variance of the car's
            predicted position at the rendezvous.  Must be ≥ 0.
        decision_time_weight: w_t₁, the reward per second of t₁: later decisions see more
            of the car.  Must be ≥ 0.
        solver: `sqp`: a warm-started SQP (compiled when a C compiler is found), Ipopt
            when it fails; `ipopt`: Ipopt alone.
        max_iterations: The solver's iteration limit per solve.  At least 1.
        abort_time_weight: A tiny cost per second of the abort leg t₄: of otherwise equal
            plans, the one with the fastest way home.  In [0, 0.1].
        commit_energy_weight: Cost per J of the meeting and landing legs in the plans made
            after proceeding; used with `[mission] commit_course = "replan"` only.
            Must be ≥ 0.
    """

    kind: PlannerKind = "risk_aware"
    horizon_s: float = 200.0
    dwell_time_s: float = 1.0
    decision_time_s: float = 5.0
    variance_weight: float = 1.0
    decision_time_weight: float = 1.0
    solver: SolverName = "sqp"
    max_iterations: int = 100
    abort_time_weight: float = 1e-3
    commit_energy_weight: float = 0.0

    __optional__ = ("abort_time_weight", "commit_energy_weight")

    def __post_init__(self) -> None:
        if not 0 < self.dwell_time_s <= self.horizon_s / 3:
            raise ValueError(
                "dwell_time_s must lie in (0, horizon_s / 3]: legs 1–3 each take "
                "at least t_c within the horizon"
            )
        if self.decision_time_s < self.dwell_time_s:
            raise ValueError("decision_time_s (ε) must be at least dwell_time_s (t_c)")
        if self.variance_weight < 0:
            raise ValueError("variance_weight must be >= 0")
        if self.decision_time_weight < 0:
            raise ValueError("decision_time_weight must be >= 0")
        if self.commit_energy_weight < 0:
            raise ValueError("commit_energy_weight must be >= 0")
        if not 0 <= self.abort_time_weight <= 0.1:
            raise ValueError(
                "abort_time_weight must lie in [0, 0.1]: it only picks among equal plans"
            )
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be at least 1")

    @property
    def variant(self) -> PlannerVariant:
        """What this kind switches on and off (`rdv_sumo.core.variants`)."""
        return VARIANTS[self.kind]


@dataclass(frozen=True)
class PlanInputs:
    """What the planner needs to know now (m, s, J)."""

    uas_xy_m: tuple[float, float]
    energy_available_J: float  # remaining energy minus the reserve
    theta0_m: float  # measured car position along the route
    car_time_s: float  # car's time since the start of the profile
    posterior: Posterior
    theta0_var_m2: float = 0.0  # variance of θ₀ itself (position measurement noise)
    rendezvous_offset_m: tuple[float, float] = (0.0, 0.0)  # the car's lane, off p(θ)
    parameter_var_scale: float = 1.0  # c in c·ψᵀΣψ: the learned noise over the assumed one
    # By when, from now, the drone must have landed (s): the mission's time left less its
    # reserve.  The plan's t_max is the smaller of this and the configured horizon.
    time_left_s: float = math.inf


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
    rendezvous_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(2))  # off p(θ_R)
    failure: str = ""  # for a plan that is not ok: "infeasible" or "solver"
    decision_z: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the OCP's z
    # the robust variant's recourse [T_lo, t3_lo, T_hi, t3_hi] (s): meeting times at the
    # bound's ends (from now) and landing legs after them; empty for the other variants
    recourse_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # t_w (s): hover at the rendezvous point after leg 2 until the mean car arrives (E₂ has
    # it); 0 but for the risk-aware variant with the flyable worst case
    wait_s: float = 0.0

    @property
    def decision_time_s(self) -> float:
        return float(self.durations_s[0])

    @property
    def rendezvous_time_s(self) -> float:
        """T_R = t₁ + t₂ + t_w, from now (s): leg 2, then the wait at the point."""
        return float(self.durations_s[0] + self.durations_s[1] + self.wait_s)

    @property
    def meeting_leg_s(self) -> float:
        """t₂ + t_w (s): from the PNR to the rendezvous, flying then hovering at the point."""
        return float(self.durations_s[1] + self.wait_s)

    @property
    def mission_energy_J(self) -> float:
        return float(self.energies_J[:3].sum())


class _Interpreted:
    """A problem with the route's and Ψ's numbers written in (`build_problem`'s
    tables_as_parameters=False) and the solvers CasADi's interpreter runs on it, each made at
    its first use: the parametric problem's arithmetic, but an evaluation that reads only the
    table entries it uses (a parameter table costs the interpreter an instruction per number
    on every evaluation).  Its parameters are the parametric problem's without the tables."""

    def __init__(self, build: Callable[[], Problem], config: PlannerConfig) -> None:
        self._build = build
        self._problem: Problem | None = None
        self._config = config
        self._solvers: dict[str, ca.Function] = {}
        self._feasibility: Feasibility | None = None

    @property
    def problem(self) -> Problem:
        if self._problem is None:
            self._problem = self._build()
        return self._problem

    def solver(self, name: str) -> ca.Function:
        """`make_solver`'s "sqp", "ipopt" or "ipopt_warm" on this problem."""
        if name not in self._solvers:
            self._solvers[name] = make_solver(self.problem, name, self._config.max_iterations)
        return self._solvers[name]

    def feasibility(self) -> Feasibility:
        """Phase 1 of this problem."""
        if self._feasibility is None:
            self._feasibility = build_feasibility(self.problem)
        return self._feasibility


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
        spread: ProcessSpread | None = None,
        worst_case: str = "flyable",
        shape: ResidualShape | None = None,
        compiler: Compiler | None = None,
    ) -> None:
        """`spread` (σ²_proc) and the noise scale of the inputs make the calibrated model;
        `worst_case` is the risk check's reading, which the robust variant's rows follow;
        `shape` the residuals' (`core.shape`) that the bound's ends are read from.
        `compiler`, when given, compiles the fast solver and the plan's outputs (same
        numbers, less time); without one, or where it cannot, they run interpreted."""
        self.config = config
        self.uas = uas
        self.path = path
        self.psi = psi
        self.dim = basis_dim
        self.confidence_z = confidence_z
        self.spread = spread or ProcessSpread()
        self.worst_case = worst_case
        self.shape = shape
        self._compiler = compiler
        self._variance_weight = config.variance_weight if config.variant.variance_cost else 0.0
        layout = param_layout(basis_dim, path.table.size, psi.table.size)
        self._n_head = param_layout(basis_dim).size  # p without the tables: the blocks first
        self._p_slices = {name: layout[name] for name in layout.names}
        self._p_template = np.zeros(layout.size)
        self._p_template[self._p_slices["s_land"]] = uas.landing_m
        self._p_template[self._p_slices["s_abort"]] = uas.abort_m
        self._p_template[self._p_slices["w_var"]] = self._variance_weight
        self._p_template[self._p_slices["w_t1"]] = config.decision_time_weight
        self._p_template[self._p_slices["path_table"]] = path.table
        self._p_template[self._p_slices["psi_table"]] = psi.table
        # The problem with this route's numbers written in, built at its first use; forks on
        # the same route share it.
        self._interp = _Interpreted(lambda: self.build(tables_as_parameters=False), config)
        # The fast path: the SQP and the plan's outputs on fixed buffers, compiled (on the
        # problem with the tables as parameters, so one library serves every route of its
        # table sizes) if possible, else interpreted on the problem with the numbers in it.
        fast = evaluate = None
        if compiler is not None and compiler.available and config.solver == "sqp":
            self.problem = self.build()
            sqp = make_solver(self.problem, "sqp", config.max_iterations)
            fast = compiler.sqp_solver(self._fused_sqp(sqp))
            evaluate = compiler.function(self.problem.evaluate) if fast is not None else None
        self.compiled = fast is not None and evaluate is not None  # the call gives OUTPUTS too
        if self.compiled:
            self._sqp_buffer = _Buffered(fast)
            self._evaluate = _Buffered(evaluate)
        else:
            self._use_interpreted_fast_path()
        self._sqp_buffer.inputs[1][:] = self._p_template[: self._sqp_buffer.inputs[1].size]
        self._bounds = {flag: self._make_bounds(flag) for flag in (False, True)}
        # The same bounds every solve: convert them to CasADi once, not on every call.
        self._bounds_dm = {
            flag: {k: ca.DM(v) for k, v in zip(("lbx", "ubx", "lbg", "ubg"), b[:4], strict=True)}
            for flag, b in self._bounds.items()
        }
        self._buffer_bounds: tuple | None = None  # which bounds the SQP buffers hold
        self._active: _Bounds = self._standard(False)  # the bounds of the solve under way
        self._tables_due: tuple[tuple[slice, Path | Psi], ...] = ()  # see `fork`
        self._warm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._warm_committed = False
        self._warm_time_s = 0.0
        self._warm_source = ""

    def _use_interpreted_fast_path(self) -> None:
        """No compiled code (no compiler, or it failed): the fast path, the plan's outputs and
        the problem the planner reads its layout from are the interpreted problem's."""
        interp = self._interp
        self.problem = interp.problem
        self._sqp_buffer = _Buffered(interp.solver(self.config.solver))
        self._evaluate = _Buffered(interp.problem.evaluate)

    def build(self, tables_as_parameters: bool = True) -> Problem:
        """This planner's OCP, written down anew (the constructor's; a benchmark's rebuild);
        `tables_as_parameters`: see `build_problem`."""
        c = self.config
        return build_problem(
            c.horizon_s,
            c.abort_time_weight,
            c.variant.robust_rows,
            self.uas,
            self.path,
            self.psi,
            self.dim,
            self.confidence_z,
            self.spread,
            self.worst_case,
            c.dwell_time_s,
            c.variant.arrive_early,
            self.shape,
            tables_as_parameters,
        )

    # -- parameters -------------------------------------------------------------------------
    def parameters(self, inputs: PlanInputs, out: np.ndarray | None = None) -> np.ndarray:
        """The parameter vector p of the OCP for these inputs (`param_layout`'s blocks; those
        that never change between solves are filled once, in `_p_template`).  With `out` (an
        array already holding the template) only the blocks that change are written, in
        place: the tables are most of p."""
        if self._tables_due:
            self._write_tables()
        post, sl = inputs.posterior, self._p_slices
        p = self._p_template.copy() if out is None else out
        p[sl["w_energy"]] = self._p_template[sl["w_energy"]]
        p[sl["x0"]] = inputs.uas_xy_m
        p[sl["e_avail"]] = inputs.energy_available_J
        p[sl["theta0"]] = inputs.theta0_m
        p[sl["car_t0"]] = inputs.car_time_s
        p[sl["psi0"]] = self.psi.cumulative(inputs.car_time_s)[0]
        p[sl["mu"]] = post.mean
        p[sl["sigma"]] = post.cov.ravel()
        p[sl["rdv_offset"]] = inputs.rendezvous_offset_m
        p[sl["var0"]] = inputs.theta0_var_m2
        p[sl["var_scale"]] = inputs.parameter_var_scale
        return p

    def bounds(self, committed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Box bounds on z and constraint bounds; commit mode pins t₁ = 0, v₁ = 0."""
        return self._bounds[committed][:4]

    def horizon_s(self, inputs: PlanInputs) -> float:
        """The plan's t_max for these inputs (s): the configured horizon, or the time left when
        that is shorter (every plan's flights land before the mission's limit)."""
        return min(self.config.horizon_s, inputs.time_left_s)

    def _standard(self, committed: bool) -> _Bounds:
        b = self._bounds[committed]
        return _Bounds((committed, None), b[:4], b[4], b[5], self._bounds_dm[committed])

    def _bounds_for(self, committed: bool, horizon_s: float) -> _Bounds:
        """The bounds of a solve whose t_max is `horizon_s`: the standard ones (made once) at
        the configured horizon, else those with the time rows bounded by `horizon_s`."""
        if horizon_s >= self.config.horizon_s:
            return self._standard(committed)
        lbx, ubx, lbg, ubg = (a.copy() for a in self._bounds[committed][:4])
        rows = self.problem.horizon_rows
        ubg[rows] = np.where(np.isfinite(ubg[rows]), horizon_s, ubg[rows])  # relaxed stay so
        lo, hi = np.concatenate([lbx, lbg]), np.concatenate([ubx, ubg])
        dm = {k: ca.DM(v) for k, v in zip(("lbx", "ubx", "lbg", "ubg"), (lbx, ubx, lbg, ubg))}
        return _Bounds(
            (committed, horizon_s), (lbx, ubx, lbg, ubg), lo - _slack(lo), hi + _slack(hi), dm
        )

    def prediction(self, inputs: PlanInputs) -> Prediction:
        """The car's predicted position that these inputs stand for, as the OCP writes it."""
        return Prediction(
            inputs.theta0_m,
            inputs.car_time_s,
            inputs.posterior,
            self.psi,
            inputs.theta0_var_m2,
            inputs.parameter_var_scale,
            self.spread,
            self.shape,
        )

    def _make_bounds(self, committed: bool) -> tuple[np.ndarray, ...]:
        """(lbx, ubx, lbg, ubg, lo, hi): lo/hi are the stacked bounds widened by the
        feasibility tolerance, so checking a solution is two vector comparisons."""
        c, vmax = self.config, self.uas.max_speed_mps
        dec = self.problem.decision
        extra = {  # (lower, upper) of the variables only some variants have
            "recourse": (np.full(4, c.dwell_time_s), np.full(4, c.horizon_s)),
            "wait": (np.zeros(1), np.full(1, c.horizon_s)),
            "slack": (np.zeros(1), np.full(1, np.inf)),
        }
        mine = [k for k in extra if k in dec.names]
        lbx = dec.pack(
            v=np.full(2 * N_SEG, -vmax),
            t=np.full(N_SEG, c.dwell_time_s),
            **{k: extra[k][0] for k in mine},
        )
        ubx = dec.pack(
            v=np.full(2 * N_SEG, vmax),
            t=np.full(N_SEG, c.horizon_s),
            **{k: extra[k][1] for k in mine},
        )
        lbg, ubg = self.problem.lbg.copy(), self.problem.ubg.copy()
        if committed:
            pinned = [dec.index("v", 0), dec.index("v", 1), dec.index("t", 0)]
            lbx[pinned] = 0.0
            ubx[pinned] = 0.0
            ubg[self.problem.abort_rows] = np.inf
            for name in ("robust", "ahead"):
                if name in self.problem.rows.names:
                    # The worst-case rows are the decision's; after proceeding the UAS flies to
                    # the car it sees, like the others (a lost rendezvous: a committed miss).
                    lbg[self.problem.rows[name]] = -np.inf
                    ubg[self.problem.rows[name]] = np.inf
        lo, hi = np.concatenate([lbx, lbg]), np.concatenate([ubx, ubg])
        return lbx, ubx, lbg, ubg, lo - _slack(lo), hi + _slack(hi)

    # -- initial guess ----------------------------------------------------------------------
    def initial_guess(
        self, inputs: PlanInputs, committed: bool = False, reach_fraction: float = 0.6
    ) -> np.ndarray:
        """A feasible-looking start: meet the predicted car at the earliest time it can be
        reached at `reach_fraction` of the top speed."""
        c, u = self.config, self.uas
        x0 = np.asarray(inputs.uas_xy_m, dtype=float)
        t_grid = np.arange(2 * c.dwell_time_s, c.horizon_s, 1.0)
        psi_g = self.psi.cumulative(inputs.car_time_s + t_grid) - self.psi.cumulative(
            inputs.car_time_s
        )
        rdv = self.path.position(inputs.theta0_m + psi_g @ inputs.posterior.mean)
        reach = np.hypot(*(rdv - x0).T) / t_grid
        ok = np.nonzero(reach <= reach_fraction * u.max_speed_mps)[0]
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
        names = self.problem.decision.names
        extra = {"recourse": [t1 + t2, t3, t1 + t2, t3]} if "recourse" in names else {}
        extra.update({k: [0.0] for k in ("wait", "slack") if k in names})
        return self.problem.decision.pack(
            v=np.concatenate([v1, v2, v3, v4]), t=[t1, t2, t3, t4], **extra
        )

    def out_of_reach(self, inputs: PlanInputs) -> str | None:
        """Why no plan can exist for these inputs (`core.reach`), or None when one may."""
        return out_of_reach(
            inputs.uas_xy_m,
            inputs.energy_available_J,
            inputs.theta0_m,
            inputs.car_time_s,
            inputs.posterior.mean,
            inputs.rendezvous_offset_m,
            self.path,
            self.psi,
            self.uas,
            self.horizon_s(inputs),
            self.config.dwell_time_s,
        )

    # -- solve ------------------------------------------------------------------------------
    def solve(self, inputs: PlanInputs, committed: bool = False, warm: bool = True) -> Plan:
        """Solve for the current inputs.

        Order of attempts: the fast solver warm-started from the last solution; then Ipopt from
        the same point; then Ipopt from the heuristic guess.  The first feasible one is taken;
        if none is, the returned plan has ok=False and the caller must not fly it.  Every
        flight of the plan lands within `horizon_s(inputs)` from now.
        """
        self._active = self._bounds_for(committed, self.horizon_s(inputs))
        # Written in place into the fast solver's own parameter buffer; every attempt reads it.
        p = self.parameters(inputs, out=self._sqp_buffer.inputs[1])
        if committed:  # after the decision: the meeting's energy weighs too
            p[self._p_slices["w_energy"]] = self.config.commit_energy_weight
        have_warm = warm and self._warm is not None and self._warm_committed == committed
        if not have_warm and not committed:
            # A cold start (a mission's first plan, a fleet's candidate car): no solve where
            # no plan can exist (`core.reach`).
            why = self.out_of_reach(inputs)
            if why is not None:
                z = self.initial_guess(inputs)
                plan = plan_from_solution(
                    self.problem,
                    z,
                    p,
                    False,
                    f"infeasible: {why}",
                    0.0,
                    0,
                    False,
                    self.outputs(z, p),
                )
                return dataclasses.replace(plan, failure="infeasible")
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
            if committed and self._warm_source == "ipopt":
                # after the commit Ipopt's own multipliers, with a warm-started interior point
                attempts.append(
                    (
                        "ipopt_warm",
                        {"x0": z_shifted, "lam_x0": self._warm[1], "lam_g0": self._warm[2]},
                    )
                )
            attempts.append(("ipopt", {"x0": z_shifted}))
        attempts.append(("ipopt", None))  # None: the heuristic guess, made only if needed
        elapsed, plan = 0.0, None
        for name, start in attempts:
            t_start = time.perf_counter()
            if start is None:
                start = {"x0": self.initial_guess(inputs, committed)}
            try:
                out = None
                if name == "sqp":
                    z, g, lam_x, lam_g, stats, out = self._solve_sqp(p, committed, start)
                else:
                    solver = self._interp.solver(name)
                    sol = solver(p=p[: self._n_head], **self._active.dm, **start)
                    stats = solver.stats()
                    z, g = sol["x"].full().ravel(), sol["g"].full().ravel()
                    lam_x, lam_g = sol["lam_x"].full().ravel(), sol["lam_g"].full().ravel()
            except RuntimeError:
                # CasADi raises from deep inside on some failed QPs; that is a failed attempt.
                elapsed += time.perf_counter() - t_start
                continue
            elapsed += time.perf_counter() - t_start
            plan = self._plan_from(name, z, g, stats, elapsed, committed, p, out)
            if plan.ok:
                self._keep_warm(z, lam_x, lam_g, committed, inputs, name)
                break
        if plan is None or not plan.ok:
            plan = self._failed(plan, inputs, committed, elapsed, p, attempts)
        return plan

    def _failed(
        self,
        plan: Plan | None,
        inputs: PlanInputs,
        committed: bool,
        elapsed: float,
        p: np.ndarray,
        attempts: list[tuple[str, dict | None]],
    ) -> Plan:
        """No attempt gave a feasible plan: tell an infeasible rendezvous from a failed solver.

        Infeasible means the phase-1 problem (least row violation) stays above the feasibility
        tolerance from the warm start and from two cold starts.  Otherwise phase 1 has found a
        feasible point: Ipopt starts once more from it, and if that fails too the feasible
        point itself is the plan (every row holds; it is only not optimal).  Only when even
        that point fails the check is it a solver failure; the plan's status says which.
        """
        t_start = time.perf_counter()
        feasibility = self._interp.feasibility()
        starts = [a[1]["x0"] for a in attempts if a[1] is not None][:1]  # the warm start
        starts += [self.initial_guess(inputs, committed, f) for f in (0.6, 0.3)]
        found = [
            feasibility.violation(
                np.asarray(z0, dtype=float).ravel(), p[: self._n_head], *self._active.arrays
            )
            for z0 in starts
        ]
        # The verdict reads the rows at the points phase 1 reached; the rescue starts from the
        # point phase 1 itself calls feasible (least slack), even where its solve stopped short
        # of it: Ipopt from there often finds the plan.
        violation = min(f[0] for f in found)
        _, z_feas, slack = min(found, key=lambda f: f[2])
        last = plan.status if plan is not None else "every attempt raised"
        if slack <= _FEAS_TOL:
            rescued = self._from_feasible_point(z_feas, p, committed, inputs, last)
            if rescued is not None:
                return dataclasses.replace(
                    rescued, solve_time_s=elapsed + time.perf_counter() - t_start
                )
        elapsed += time.perf_counter() - t_start
        if violation > _FEAS_TOL:  # no point phase 1 reached holds the rows
            failure, status = (
                "infeasible",
                (
                    f"infeasible: rows violated by {violation:.3g} at least, from {len(starts)} "
                    f"starts ({last})"
                ),
            )
        else:
            failure, status = "solver", f"solver failure: a feasible point exists ({last})"
        plan_z = plan.decision_z if plan is not None else self.initial_guess(inputs, committed)
        failed = plan_from_solution(
            self.problem,
            plan_z,
            p,
            False,
            status,
            elapsed,
            plan.iterations if plan is not None else 0,
            committed,
            self.outputs(np.asarray(plan_z, dtype=float), p),
        )
        return dataclasses.replace(failed, failure=failure)

    def _from_feasible_point(
        self, z: np.ndarray, p: np.ndarray, committed: bool, inputs: PlanInputs, last: str
    ) -> Plan | None:
        """Ipopt from a phase-1 point, else that point itself: the first that passes every row
        (None when neither does).  Kept as the next warm start."""
        try:
            reference = self._interp.solver("ipopt")
            sol = reference(p=p[: self._n_head], **self._active.dm, x0=z)
            stats = reference.stats()
            z_opt, g_opt = sol["x"].full().ravel(), sol["g"].full().ravel()
            plan = self._plan_from("ipopt", z_opt, g_opt, stats, 0.0, committed, p)
            if plan.ok:
                lam_x, lam_g = sol["lam_x"].full().ravel(), sol["lam_g"].full().ravel()
                self._keep_warm(z_opt, lam_x, lam_g, committed, inputs, "ipopt")
                return dataclasses.replace(plan, status=f"ipopt from a phase-1 point ({last})")
        except RuntimeError:
            pass
        # The point itself, checked row by row like any solver's answer.
        g = self._interp.problem.constraints(z, p[: self._n_head]).full().ravel()
        plan = self._plan_from("phase1", z, g, {"success": True}, 0.0, committed, p)
        if not plan.ok:
            return None
        self._keep_warm(z, np.zeros_like(z), np.zeros(g.size), committed, inputs, "phase1")
        return dataclasses.replace(plan, status=f"phase-1 point, feasible, not optimal ({last})")

    def _keep_warm(
        self,
        z: np.ndarray,
        lam_x: np.ndarray,
        lam_g: np.ndarray,
        committed: bool,
        inputs: PlanInputs,
        source: str,
    ) -> None:
        """Remember a feasible solution (and which solver found it) as the next warm start."""
        self._warm = (z, lam_x, lam_g)
        self._warm_committed = committed
        self._warm_time_s = inputs.car_time_s
        self._warm_source = source

    def fork(
        self, uas: UASConfig, path: Path | None = None, psi: Psi | None = None
    ) -> RendezvousPlanner:
        """This planner for another drone of the same type (another start, landing and abort
        site), on another route and profile if given (`path`, `psi`) whose tables have this
        problem's sizes (`core.piecewise`): the built problem and solvers are shared; the
        parameters that hold the sites and tables, the buffers the solvers run on and the warm
        start are its own."""
        sites = ("start_m", "landing_m", "abort_m")
        if replace(uas, **dict.fromkeys(sites, (0.0, 0.0))) != replace(
            self.uas, **dict.fromkeys(sites, (0.0, 0.0))
        ):
            raise ValueError("a planner is shared only by drones of one type (the same [uas])")
        fork = copy.copy(self)
        fork.uas = uas
        fork._p_template = self._p_template.copy()
        fork._p_template[self._p_slices["s_land"]] = uas.landing_m
        fork._p_template[self._p_slices["s_abort"]] = uas.abort_m
        moved = False
        due = list(self._tables_due)
        for name, new in (("path", path), ("psi", psi)):
            if new is None or new is getattr(self, name):
                continue
            block = self._p_slices[f"{name}_table"]
            if new.table_size != block.stop - block.start:
                raise ValueError(f"this problem holds a {name} table of another size")
            if new.table_size == 0:
                raise ValueError(f"this problem has its {name} written in as constants")
            setattr(fork, name, new)
            # written in at the first solve: a fleet forks onto many routes it never plans on,
            # and a route's tables take longer to make than anything else about it
            due = [(b, src) for b, src in due if b != block] + [(block, new)]
            moved = True
        fork._tables_due = tuple(due)
        if moved:  # its own numbers written in, at their first use
            fork._interp = _Interpreted(lambda: fork.build(tables_as_parameters=False), self.config)
        # Buffers of its own: a buffer's bounds are tracked per planner (`_buffer_bounds`).
        if moved and not self.compiled:
            fork._use_interpreted_fast_path()
        else:
            fork._sqp_buffer = _Buffered(self._sqp_buffer.function)
            fork._evaluate = _Buffered(self._evaluate.function)
        fork._sqp_buffer.inputs[1][:] = fork._p_template[: fork._sqp_buffer.inputs[1].size]
        fork._buffer_bounds = None
        fork.reset()
        return fork

    def on_route(self, path: Path, psi: Psi) -> RendezvousPlanner:
        """This planner on another route and profile (the car changed route): a `fork` when
        their tables have this problem's sizes (no compile mid-mission), else a planner built
        anew with the same settings.  The warm start is forgotten either way."""
        try:
            return self.fork(self.uas, path, psi)
        except ValueError:  # tables of other sizes
            return RendezvousPlanner(
                self.config,
                self.uas,
                path,
                psi,
                self.dim,
                self.confidence_z,
                self.spread,
                self.worst_case,
                self.shape,
                self._compiler,
            )

    def _write_tables(self) -> None:
        """Write the route's and Ψ's tables that `fork` left for the first solve into p (the
        template and the fast solver's buffer)."""
        due, self._tables_due = self._tables_due, ()
        buffer = self._sqp_buffer.inputs[1]
        for block, source in due:
            self._p_template[block] = source.table
            if block.stop <= buffer.size:
                buffer[block] = source.table

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from the heuristic guess)."""
        self._warm = None
        self._warm_source = ""

    def _shifted_warm_start(self, elapsed_s: float, committed: bool) -> np.ndarray:
        """The last solution moved forward by the time since it was computed (the usual MPC
        shift): the segment being flown is that much shorter, the rest is unchanged."""
        assert self._warm is not None
        z = self._warm[0].copy()
        dec = self.problem.decision
        k = dec.index("t", 1 if committed else 0)  # t₂ after the commit, t₁ before
        z[k] = max(z[k] - elapsed_s, self.config.dwell_time_s)
        if "recourse" in dec.names:  # the meeting times count from now too
            for i in (0, 2):
                j = dec.index("recourse", i)
                z[j] = max(z[j] - elapsed_s, self.config.dwell_time_s)
        return z

    def _fused_sqp(self, s: ca.Function) -> ca.Function:
        """The SQP `s` and the plan's OUTPUTS at its solution as one function (compiled as
        one)."""
        args = [ca.MX.sym(s.name_in(i), s.sparsity_in(i)) for i in range(s.n_in())]
        res = s.call(args)
        outputs = self.problem.evaluate(res[0], args[1])
        return ca.Function(s.name(), args, [*res, outputs], s.name_in(), [*s.name_out(), "outputs"])

    def _solve_sqp(
        self, p: np.ndarray, committed: bool, start: dict
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict, np.ndarray | None]:
        """One SQP solve on the buffers: (z, g, λ_x, λ_g, stats, the plan's OUTPUTS if the
        call gave them); RuntimeError if it raises."""
        fast = self._sqp_buffer
        x0, p_in, lbx, ubx, lbg, ubg, lam_x0, lam_g0 = fast.inputs
        active = self._active
        if self._buffer_bounds != active.key:
            for buf, value in zip((lbx, ubx, lbg, ubg), active.arrays, strict=True):
                buf[:] = value
            self._buffer_bounds = active.key
        x0[:] = start["x0"]
        if p is not p_in:
            p_in[:] = p
        lam_x0[:] = start.get("lam_x0", 0.0)
        lam_g0[:] = start.get("lam_g0", 0.0)
        fast()
        x, _, g, lam_x, lam_g, lam_p, *outputs = fast.outputs
        if self.compiled:
            code = int(lam_p[0])
            stats = {
                "success": code == 1,
                "return_status": SQP_STATUS.get(code, "unknown"),
                "iter_count": int(lam_p[1]),
            }
        else:
            stats = fast.stats()
        out = outputs[0].copy() if outputs else None
        return x.copy(), g.copy(), lam_x.copy(), lam_g.copy(), stats, out

    def outputs(self, z: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The OCP's `OUTPUTS` at (z, p), stacked (a fresh array)."""
        ev = self._evaluate
        ev.inputs[0][:] = z
        ev.inputs[1][:] = p[: ev.inputs[1].size]
        ev()
        return ev.outputs[0].copy()

    def _plan_from(
        self,
        name: str,
        z: np.ndarray,
        g: np.ndarray,
        stats: dict,
        elapsed: float,
        committed: bool,
        p: np.ndarray,
        outputs: np.ndarray | None = None,
    ) -> Plan:
        x = np.concatenate([z, g])
        lo, hi = self._active.lo, self._active.hi
        # Trust no solver's word alone: the solution must satisfy every row (NaN fails too).
        ok = bool(stats.get("success", False)) and bool(((x >= lo) & (x <= hi)).all())
        status = f"{name}:{stats.get('return_status', '')}"
        return plan_from_solution(
            self.problem,
            z,
            p,
            ok,
            status,
            elapsed,
            int(stats.get("iter_count", 0)),
            committed,
            self.outputs(z, p) if outputs is None else outputs,
        )


_FEAS_TOL = 1e-6


@dataclass(frozen=True)
class _Bounds:
    """One solve's bounds: (lbx, ubx, lbg, ubg), the stacked ones widened by the feasibility
    tolerance (lo, hi), the same as CasADi DMs, and a key (commit mode, t_max or None for the
    configured one) that tells whether the SQP buffers already hold them."""

    key: tuple
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    lo: np.ndarray
    hi: np.ndarray
    dm: dict


def _slack(bound: np.ndarray, tol: float = _FEAS_TOL) -> np.ndarray:
    """Feasibility tolerance for each bound: absolute below 1, relative above."""
    return tol * np.maximum(1.0, np.abs(np.where(np.isfinite(bound), bound, 0.0)))


def constraints_hold(z: np.ndarray, g: np.ndarray, bounds: dict, tol: float = _FEAS_TOL) -> bool:
    """Every bound and constraint holds to `tol`, relative to bounds above 1 (and no NaN)."""
    x = np.concatenate([z, g])
    lo = np.concatenate([bounds["lbx"], bounds["lbg"]])
    hi = np.concatenate([bounds["ubx"], bounds["ubg"]])
    return bool(np.all(x >= lo - _slack(lo, tol)) and np.all(x <= hi + _slack(hi, tol)))


def plan_from_solution(
    problem: Problem,
    z: np.ndarray,
    p: np.ndarray,
    ok: bool,
    status: str,
    elapsed: float,
    iterations: int,
    committed: bool,
    outputs: np.ndarray | None = None,
) -> Plan:
    """A Plan from decision variables z and parameters p (`outputs`: the problem's OUTPUTS at
    them, when already evaluated)."""
    if outputs is None:
        outputs = problem.evaluate(z, p).full().ravel()
    out = OUTPUTS.unpack(outputs)
    zs = problem.decision.unpack(z)
    arrays = [
        np.array(p[problem.params["x0"]]),
        out["waypoints"].reshape(N_SEG, 2),
        zs["v"].reshape(N_SEG, 2).copy(),
        zs["t"].copy(),
        out["energies"].copy(),
    ]
    for a in arrays:
        a.flags.writeable = False
    return Plan(
        ok,
        status,
        *arrays,
        float(out["theta_r"][0]),
        float(out["var"][0]),
        float(out["objective"][0]),
        elapsed,
        iterations,
        committed,
        np.array(p[problem.params["rdv_offset"]]),
        "",
        np.array(z, dtype=float),
        np.array(zs["recourse"]) if "recourse" in zs else np.zeros(0),
        float(zs["wait"][0]) if "wait" in zs else 0.0,
    )
