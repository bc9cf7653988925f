"""Repeated observations of a landmark whose catalog (map-tie) error is fixed
(``FilterConfig.crater_map_tie``): the effective-noise rule against the exact batch, Monte
Carlo NEES of a linear-Gaussian case, and the filter's tight crater update when the same
craters, with the same catalog errors, are seen in every image."""

import numpy as np
import pytest
from nav_filter_synthetic import (
    MODELLED,
    _cast,
    _project,
    camera,
    descent,
    dispersed_init,
    errors,
    imu_block,
    initial_cov,
    measurements,
)

from lunarsim.datasets.config import ImuConfig
from lunarsim.nav.ekf import FilterConfig, run_filter
from lunarsim.nav.measurements import CraterLosMeasurement, StarTrackerMeasurement
from lunarsim.nav.montecarlo import nees_bounds
from lunarsim.nav.updates import repeated_tie_noise


def _spd(rng, d):
    m = rng.standard_normal((d, d))
    return m @ m.T + 0.1 * np.eye(d)


def test_sequential_effective_noise_gives_the_exact_batch_information():
    """z_k = x + e + v_k (k = 1..n), e ~ N(0, A) fixed, v_k ~ N(0, b I): the mean of the n
    observations is sufficient, so the exact posterior information is P0^-1 + (A + b I / n)^-1.
    Sequential white updates with R_k reach it for every n; with R = A + b I they do not."""
    rng = np.random.default_rng(3)
    for d in (1, 2, 3):
        a, b, p0 = _spd(rng, d), 0.7, 5.0 * _spd(rng, d)
        info = np.linalg.inv(p0)
        info_white = info.copy()
        assert np.allclose(repeated_tie_noise(a[None], np.array([b]), np.array([1.0]))[0], a + b * np.eye(d))
        for n in range(1, 12):
            r_n = repeated_tie_noise(a[None], np.array([b]), np.array([float(n)]))[0]
            assert np.allclose(r_n, r_n.T)
            info = info + np.linalg.inv(r_n)
            info_white = info_white + np.linalg.inv(a + b * np.eye(d))
            exact = np.linalg.inv(p0) + np.linalg.inv(a + b * np.eye(d) / n)
            assert np.allclose(info, exact, rtol=1e-9, atol=1e-12), (d, n)
        assert np.min(np.linalg.eigvalsh(info_white - exact)) > 0  # white: over-confident


def test_linear_gaussian_monte_carlo_nees_with_a_repeated_landmark():
    """4000 trials of a static 2-D state seen 15 times through one landmark with a fixed
    error (A = 4 I m^2, b = 0.25 m^2): the sequential Kalman filter's final NEES is within 10 %
    of its 95 % bounds with the effective noise (the estimate is not the optimal mean: ~5 %
    above d), more than 3 times the upper bound with the white model (~14 d)."""
    rng = np.random.default_rng(7)
    m_runs, n_obs, d = 4000, 15, 2
    p0, a, b = 100.0 * np.eye(d), 4.0 * np.eye(d), 0.25
    x = rng.multivariate_normal(np.zeros(d), p0, m_runs)
    e = rng.multivariate_normal(np.zeros(d), a, m_runs)
    z = x[:, None] + e[:, None] + rng.normal(0.0, np.sqrt(b), (m_runs, n_obs, d))
    nees = {}
    for rule in ("repeated", "white"):
        xh, p = np.zeros((m_runs, d)), p0.copy()
        for k in range(1, n_obs + 1):
            r = repeated_tie_noise(a[None], np.array([b]), np.array([float(k)]))[0] if rule == "repeated" \
                else a + b * np.eye(d)
            gain = p @ np.linalg.inv(p + r)
            xh = xh + (z[:, k - 1] - xh) @ gain.T
            p = (np.eye(d) - gain) @ p
        err = x - xh
        nees[rule] = float(np.mean(np.einsum("ni,ij,nj->n", err, np.linalg.inv(p), err)))
    lo, hi = nees_bounds(m_runs, d)
    # the claimed covariance is the exact batch optimum (test above), but the sequential
    # estimate weights the early observations more than the optimal mean does, so its actual
    # error is a little larger: expected NEES tr(P^-1 C) 5 % above d here
    assert lo < nees["repeated"] < 1.1 * hi, nees
    assert nees["white"] > 3 * hi, nees


# ----------------------------------------------------------------------------- the filter


@pytest.fixture(scope="module")
def traj():
    return descent()


def _same_craters(traj, cam, t0, t1, rng, *, n=30, map_sigma=30.0, px_sigma=0.3):
    """One image a second: the craters of a fixed pool (cast from the image at t0) that stay
    in view, each with its catalog error fixed for the run (ids: pool index)."""
    st0 = traj.state(np.array([t0]))
    pf_from_cam0 = st0.pf_from_body[0] * cam.body_from_cam
    uv0 = np.c_[rng.uniform(300, cam.width_px - 40, n), rng.uniform(300, cam.height_px - 40, n)]
    pool = _cast(st0.position_pf[0], pf_from_cam0, uv0, cam)
    tie = pool + rng.normal(0.0, map_sigma, pool.shape)
    out = []
    for t in np.arange(t0 + 1.0, t1 + 1e-9, 1.0):
        st = traj.state(np.array([t]))
        uv = _project(st.position_pf[0], st.pf_from_body[0] * cam.body_from_cam, pool, cam)
        ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] > 10) & (uv[:, 0] < cam.width_px - 10) \
            & (uv[:, 1] > 10) & (uv[:, 1] < cam.height_px - 10)
        k = int(ok.sum())
        out.append(CraterLosMeasurement(float(t), uv[ok] + rng.normal(0.0, px_sigma, (k, 2)), np.full(k, px_sigma),
                                        tie[ok], np.full(k, map_sigma), np.flatnonzero(ok).astype(np.int64)))
    return out


def test_filter_position_nees_with_craters_seen_in_every_image(traj):
    """16 runs of 8 s from PDI, star tracker + tight craters: the same ~30 craters with the
    same catalog errors (30 m, ~1.4 px at 15 km) in 8 images. Final position NEES inside its 95 % bounds with
    ``crater_map_tie = "repeated"``, well above them with ``"white"``."""
    icfg = ImuConfig(rate_hz=100, **MODELLED)
    cov = initial_cov(icfg)
    cam = camera(traj)
    duration, m_runs = 8.0, 16
    nees = {"repeated": [], "white": []}
    for run in range(m_runs):
        rng = np.random.default_rng(500 + run)
        blk = imu_block(traj, icfg, 0.0, duration + 1e-6, seed=900 + run)
        init, _ = dispersed_init(traj, 0.0, cov, rng)
        stars = [m for m in measurements(traj, cam, 0.0, blk.t[-1], rng, alt_hz=0.0, img_hz=0.0)
                 if isinstance(m, StarTrackerMeasurement)]
        ms = sorted(stars + _same_craters(traj, cam, 0.0, duration - 0.5, rng), key=lambda m: m.t)
        for rule in nees:
            cfg = FilterConfig(relative_mode="off", altimeter_normal="sphere", crater_map_tie=rule)
            res = run_filter(init, blk, ms, config=cfg, imu_config=icfg, camera=cam,
                             record_times=np.array([0.0, duration - 0.5]))
            assert all(u["accepted"] for u in res.updates if u["kind"] == "crater")
            e = errors(traj, res)[-1, 3:6]
            nees[rule].append(e @ np.linalg.solve(res.cov[-1][3:6, 3:6], e))
    lo, hi = nees_bounds(m_runs, 3)
    assert lo < np.mean(nees["repeated"]) < hi, {k: np.mean(v) for k, v in nees.items()}
    assert np.mean(nees["white"]) > 2 * hi, {k: np.mean(v) for k, v in nees.items()}
