"""What the UAS knows about one car: the regression it learns from the car's measurements, the
learned noise scale, the samples and the car's lane (a running mean of its offset across the
route).  One per car: every drone that targets the car reads the same belief, and it learns
once per step, whoever reads it.
"""

from __future__ import annotations

from collections import deque

from rdv_sumo.core.path import Path, lateral_offset_m, left_normal
from rdv_sumo.core.profile import HistoricalProfile
from rdv_sumo.core.regression import BayesianLinearRegression
from rdv_sumo.core.spread import NoiseScale, innovation
from rdv_sumo.worlds.base import Observation

LATERAL_WINDOW = 10  # observations in the lane-offset mean


class CarBelief:
    """The posterior over one car's driving (BLR), learned from its observations.

    `learns`: whether the planner variant learns at all (prior_only and pursuit keep the
    prior); `noise_scale`: the calibrated model's learned noise (None: the paper's, assumed)."""

    def __init__(
        self,
        path: Path,
        regression: BayesianLinearRegression,
        profile: HistoricalProfile,
        learns: bool,
        noise_scale: NoiseScale | None = None,
    ) -> None:
        self.path = path
        self.regression = regression
        self.profile = profile
        self.learns = learns
        self.noise_scale = noise_scale
        self.samples: list[tuple[float, float]] = []  # (θ̇_h, θ̇_meas) learned, m/s
        # The car's measured offset across the route (its lane): a running mean, so the GNSS
        # noise averages out while a lane change still shows within a few steps.  The last
        # measurements are kept and turned into offsets only when a plan asks (a fleet learns
        # about many cars that no drone is flying to).
        self._lane_obs: deque[tuple[float, tuple[float, float]]] = deque(maxlen=LATERAL_WINDOW)
        self._lateral_m: deque[float] = deque(maxlen=LATERAL_WINDOW)
        self._lateral_pending = 0  # measurements not yet turned into offsets

    def learn(self, obs: Observation) -> None:
        """One observation of the car: its lane, and (when learning) one regression sample."""
        if obs.car_active and obs.car_xy_meas_m is not None:
            self._lane_obs.append((obs.theta_meas_m, obs.car_xy_meas_m))
            self._lateral_pending = min(self._lateral_pending + 1, LATERAL_WINDOW)
        if self.learns and obs.car_active:
            h = float(self.profile.mean(obs.car_time_s))
            if self.noise_scale is not None:  # the innovation before the sample is learned
                reg = self.regression
                e, s = innovation(
                    reg.basis, reg.posterior, reg.noise_var, h, obs.theta_dot_meas_mps
                )
                self.noise_scale = self.noise_scale.update(e, s)
            self.regression.update(h, obs.theta_dot_meas_mps)
            self.samples.append((h, obs.theta_dot_meas_mps))

    @property
    def lateral_m(self) -> deque[float]:
        """The last measured offsets of the car across the route (m, left positive)."""
        if self._lateral_pending:
            for theta, xy in list(self._lane_obs)[-self._lateral_pending :]:
                self._lateral_m.append(lateral_offset_m(self.path, theta, xy))
            self._lateral_pending = 0
        return self._lateral_m

    def lane_offset_m(self, theta_m: float) -> tuple[float, float]:
        """Where the car's lane lies off the centreline at θ = `theta_m` (m, x and y)."""
        lateral_m = self.lateral_m
        if not lateral_m:
            return (0.0, 0.0)
        lateral = sum(lateral_m) / len(lateral_m)
        n = left_normal(self.path, theta_m)
        return (float(lateral * n[0]), float(lateral * n[1]))
