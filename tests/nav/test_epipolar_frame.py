"""The epipolar constraint is formed where the scene is static: the planet-fixed frame.

In inertial axes the terrain moves with the Moon's rotation (|omega x r| ~ 4.6 m/s at the
surface), which at approach speeds and 1 s between images biases every track's epipolar
residual by about a pixel; with the truth as the estimate the residuals must be at the
tracks' own noise."""

from __future__ import annotations

import numpy as np
from nav_filter_synthetic import (
    QUIET,
    camera,
    descent,
    imu_block,
    initial_cov,
    measurements,
    true_init,
)

from lunarsim.datasets.config import ImuConfig
from lunarsim.nav.ekf import FilterConfig, run_filter


def test_epipolar_residuals_at_the_track_noise_on_a_slow_approach():
    traj = descent()
    t1 = round(traj.t_end - 60.0)  # approach: tens of m/s, so the Moon's rotation is not negligible
    t0 = t1 - 8.0
    cfg_imu = ImuConfig(**QUIET)
    cam = camera(traj)
    imu = imu_block(traj, cfg_imu, t0, t1 + 0.5, seed=3, truth=True)
    rng = np.random.default_rng(5)
    meas = measurements(traj, cam, t0, t1, rng, star_hz=0, alt_hz=0, n_craters=0, features=40, feature_px=0.05)
    cov = initial_cov(cfg_imu, att=1e-6, pos=0.01, vel=1e-4)
    res = run_filter(true_init(traj, t0, cov), imu, meas, config=FilterConfig(relative_mode="epipolar"),
                     imu_config=cfg_imu, camera=cam)
    ups = [u for u in res.updates if u["kind"] == "relative" and u["dof"] > 0]
    assert len(ups) >= 5
    nis_per_dof = np.array([u["nis"] / u["dof"] for u in ups])
    assert np.all(nis_per_dof < 2.0), nis_per_dof
    assert sum(u["n_used"] for u in ups) >= 0.97 * sum(u["n_obs"] for u in ups)
