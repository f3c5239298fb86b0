"""The cost of one Bayesian regression update with 10² and with 10⁵ samples already learned,
measured side by side in one run: the recursive (rank-one) update is O(dim²) whatever N.

    python benchmarks/regression.py [--repeat 20000]

Ends with one JSON line: update_us_at_1e2, update_us_at_1e5, ratio (target ≤ 1.2).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from rdv_sumo.core.regression import BayesianLinearRegression, PolynomialBasis, Posterior


def warmed(n: int, rng: np.random.Generator) -> BayesianLinearRegression:
    basis = PolynomialBasis(1)
    blr = BayesianLinearRegression(basis, Posterior(np.zeros(2), 200.0 * np.eye(2), 0), 3.0)
    h = rng.uniform(0.0, 14.0, n)
    for hi, yi in zip(h, 1.1 * h + rng.normal(0.0, 3.0, n), strict=True):
        blr.update(float(hi), float(yi))
    return blr


def per_update_us(blr: BayesianLinearRegression, samples: np.ndarray) -> float:
    start = time.perf_counter()
    for h, y in samples:
        blr.update(float(h), float(y))
    return (time.perf_counter() - start) / len(samples) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=20000, help="updates timed per size")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    small, large = warmed(100, rng), warmed(100_000, rng)
    samples = np.column_stack([rng.uniform(0, 14, args.repeat), rng.uniform(0, 16, args.repeat)])
    # alternate the two, keep each one's best of three, so machine noise hits both alike
    a = b = float("inf")
    for _ in range(3):
        a = min(a, per_update_us(small, samples))
        b = min(b, per_update_us(large, samples))
    print(
        f"one update with 1e2 samples learned: {a:.2f} µs; with 1e5: {b:.2f} µs "
        f"(ratio {b / a:.3f}, target ≤ 1.2)"
    )
    print(
        json.dumps(
            {
                "update_us_at_1e2": round(a, 3),
                "update_us_at_1e5": round(b, 3),
                "ratio": round(b / a, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
