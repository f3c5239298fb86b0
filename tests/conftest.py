"""What several test files share: the paper's road, profile, basis and a warmed-up regression."""

from __future__ import annotations

import numpy as np
import pytest

from rdv_sumo.core.path import LinePath
from rdv_sumo.core.planner import PlannerConfig, RendezvousPlanner
from rdv_sumo.core.profile import LinearDecayProfile
from rdv_sumo.core.regression import (
    BayesianLinearRegression,
    PolynomialBasis,
    Posterior,
    make_psi,
)
from rdv_sumo.core.spread import ProcessSpread
from rdv_sumo.core.uas import UASConfig

PROFILE = LinearDecayProfile(10.0, 200.0)  # the paper's θ̇_h(t) = 10(1 − t/200)
BASIS = PolynomialBasis(1)


def paper_planner(
    config: PlannerConfig | None = None,
    uas: UASConfig | None = None,
    z: float = 1.96,
    spread: ProcessSpread | None = None,
    worst_case: str = "same_times",
) -> RendezvousPlanner:
    """The planner of the paper's scenario on the straight road (a process spread makes the
    calibrated model; `worst_case` is what the robust and risk-aware rows follow: the paper's
    reading by default, as in its scenarios)."""
    return RendezvousPlanner(
        config or PlannerConfig(),
        uas or UASConfig(),
        LinePath(),
        make_psi(BASIS, PROFILE, horizon_s=1000.0),
        BASIS.dim,
        z,
        spread,
        worst_case,
    )


def paper_regression(
    seed: int = 0, n_samples: int = 30, noise: float = 3.0, a: float = 1.1
) -> tuple[BayesianLinearRegression, np.random.Generator]:
    """Prior N(0, 200 I) and `n_samples` samples of a·θ̇_h(t) + N(0, noise²) at t = −n … −1."""
    rng = np.random.default_rng(seed)
    blr = BayesianLinearRegression(BASIS, Posterior(np.zeros(2), 200.0 * np.eye(2), 0), noise)
    t = np.arange(-float(n_samples), 0.0)
    h = PROFILE.mean(t)
    for hi, yi in zip(h, a * h + rng.normal(0.0, noise, t.size), strict=True):
        blr.update(float(hi), float(yi))
    return blr, rng


def fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """The one error line of a command that must fail (exit code 2, no traceback)."""
    from rdv_sumo.cli.main import main

    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("rdv-sumo"), err
    assert "Traceback" not in err
    return lines[0]
