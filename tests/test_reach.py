"""The cold-start screen (`core.reach`): it never turns away a problem the OCP solves (brute
force against the solver on random problems), and it does turn away the hopeless ones."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import rdv_sumo.core.planner as planner_module
from rdv_sumo.core.path import PolylinePath
from rdv_sumo.core.planner import PlanInputs, PlannerConfig, RendezvousPlanner
from rdv_sumo.core.profile import TabulatedProfile
from rdv_sumo.core.regression import make_psi
from rdv_sumo.core.uas import UASConfig

from conftest import BASIS, paper_regression

CASES = 40
ROAD = PolylinePath(np.array([[0.0, 0.0], [600.0, 0.0], [600.0, 700.0], [1400.0, 900.0]]))
_T = np.arange(0.0, 700.0)
PSI = make_psi(BASIS, TabulatedProfile(_T, 7.0 + 3.0 * np.sin(_T / 40.0)), 600.0)


def _cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    blr, _ = paper_regression(seed)
    for _ in range(n):
        yield PlanInputs(
            (float(rng.uniform(-800, 2200)), float(rng.uniform(-800, 1700))),
            float(rng.choice([300.0, 1000.0, 2500.0, 5000.0, 8000.0])),
            float(rng.uniform(0.0, 1300.0)),
            float(rng.uniform(0.0, 200.0)),
            blr.posterior,
            rendezvous_offset_m=(float(rng.normal(0, 2)), float(rng.normal(0, 2))),
        )


@pytest.mark.parametrize("kind", ["risk_aware", "risk_neutral", "robust"])
def test_the_screen_never_turns_away_a_problem_the_solver_solves(monkeypatch, kind):
    config = PlannerConfig(kind=kind)
    uas = dataclasses.replace(UASConfig(), start_m=(600.0, 300.0), landing_m=(600.0, 300.0))
    planner = RendezvousPlanner(config, uas, ROAD, PSI, BASIS.dim)
    screened = solved = infeasible = 0
    for inputs in _cases(CASES, seed={"risk_aware": 1, "risk_neutral": 2, "robust": 3}[kind]):
        why = planner.out_of_reach(inputs)
        with monkeypatch.context() as m:
            m.setattr(planner_module, "out_of_reach", lambda *a, **k: None)
            planner.reset()
            plan = planner.solve(inputs)
        solved += plan.ok
        infeasible += plan.failure == "infeasible"
        if why is not None:
            screened += 1
            assert not plan.ok, (why, inputs)
            planner.reset()
            quick = planner.solve(inputs)  # the screen itself, in the planner
            assert not quick.ok and quick.failure == "infeasible"
            assert quick.status == f"infeasible: {why}"
    assert solved >= 3 and infeasible >= 10
    assert screened >= infeasible // 2  # most hopeless problems are turned away unsolved
