"""What the UAS knows about one car: the regression it learns from the car's measurements, the
learned noise scale, the samples and the car's lane (a running mean of its offset across the
route).  One per car: every drone that targets the car reads the same belief, and it learns
each sample once, whoever reads it.  It learns when it is read: a fleet observes hundreds of cars
that no drone is flying to, and replaying the same samples in the same order later gives the
same posterior, number for number.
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
        self._regression = regression
        self.profile = profile
        self.learns = learns
        self._noise_scale = noise_scale
        self._samples: list[tuple[float, float]] = []  # (θ̇_h, θ̇_meas) learned, m/s
        self._pending: list[tuple[float, float]] = []  # (t_c in s, θ̇_meas in m/s) not yet learned
        # The car's measured offset across the route (its lane): a running mean, so the GNSS
        # noise averages out while a lane change still shows within a few steps.  The last
        # measurements are kept and turned into offsets only when a plan asks (a fleet learns
        # about many cars that no drone is flying to).
        self._lane_obs: deque[tuple[float, tuple[float, float]]] = deque(maxlen=LATERAL_WINDOW)
        self._lateral_m: deque[float] = deque(maxlen=LATERAL_WINDOW)
        self._lateral_pending = 0  # measurements not yet turned into offsets

    def learn(self, obs: Observation) -> None:
        """One observation of the car: its lane, and (when learning) one regression sample,
        learned when the belief is next read."""
        if obs.car_active and obs.car_xy_meas_m is not None:
            self._lane_obs.append((obs.theta_meas_m, obs.car_xy_meas_m))
            self._lateral_pending = min(self._lateral_pending + 1, LATERAL_WINDOW)
        if self.learns and obs.car_active:
            self._pending.append((obs.car_time_s, obs.theta_dot_meas_mps))

    def _catch_up(self) -> None:
        """Learn the samples observed since the belief was last read, in their order."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        for car_time_s, speed_mps in pending:
            h = float(self.profile.mean(car_time_s))
            if self._noise_scale is not None:  # the innovation before the sample is learned
                reg = self._regression
                e, s = innovation(reg.basis, reg.posterior, reg.noise_var, h, speed_mps)
                self._noise_scale = self._noise_scale.update(e, s)
            self._regression.update(h, speed_mps)
            self._samples.append((h, speed_mps))

    def on_route(self, path: Path, profile: HistoricalProfile) -> None:
        """The car changed route: from now on its lane is read on `path` and its samples
        against `profile` (the history spliced at the change); what was observed before is
        learned first, against what it was observed with."""
        self._catch_up()
        _ = self.lateral_m  # the offsets measured so far, on the old route
        self._lane_obs.clear()
        self.path, self.profile = path, profile

    @property
    def regression(self) -> BayesianLinearRegression:
        """The regression, having learned every sample observed so far."""
        self._catch_up()
        return self._regression

    @property
    def noise_scale(self) -> NoiseScale | None:
        """The learned noise scale, up to the last observation (None: the paper's model)."""
        self._catch_up()
        return self._noise_scale

    @property
    def samples(self) -> list[tuple[float, float]]:
        """(θ̇_h, θ̇_meas) of every sample learned so far (m/s)."""
        self._catch_up()
        return self._samples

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
