"""Optional IMU error states of the EKF (scale factors, misalignments): the layout's algebra,
the transition's columns against finite differences of the mechanisation, the prior from the
IMU spec, bad initial states, and a split IMU sample giving the unsplit increment."""

import math

import numpy as np
import pytest
from nav_filter_synthetic import QUIET, descent, imu_block, true_init

from lunarsim.datasets.config import ImuConfig
from lunarsim.errors import InputError
from lunarsim.nav.ekf import FilterConfig, InitialState, run_filter
from lunarsim.nav.imu_propagation import (
    ImuErrorLayout,
    discrete_transition,
    integrate_group,
    matrix_from_quat,
    noise_densities,
    quat_from_rotvec,
    quat_mul,
    rotvec_from_quat,
)
from lunarsim.nav.measurements import ImuBlock

BOTH = ["scale_factor", "misalignment"]


@pytest.fixture(scope="module")
def traj():
    return descent()


def test_layout_algebra():
    lay = ImuErrorLayout(["misalignment", "scale_factor"])
    assert lay.states == ("scale_factor", "misalignment") and lay.n == 18 and len(lay.labels) == 18
    rng = np.random.default_rng(0)
    x, w, f = rng.standard_normal(18), rng.standard_normal(3), rng.standard_normal(3)
    eg, ea = lay.matrices(x)
    ug, ua = lay.input_jacobians(w, f)
    assert np.allclose(ug @ x, eg @ w) and np.allclose(ua @ x, ea @ f)
    assert np.allclose(lay.truth(np.eye(3) + eg, np.eye(3) + ea), x)
    only = ImuErrorLayout(["scale_factor"])
    e, _ = only.matrices(np.arange(1.0, 7.0))
    assert np.allclose(e, np.diag([1.0, 2.0, 3.0]))
    # the Gauss-Markov bias states enter the rates as the biases do
    full = ImuErrorLayout(["scale_factor", "misalignment", "bias_gauss_markov"])
    x3 = np.r_[x, rng.standard_normal(6)]
    ug3, ua3 = full.input_jacobians(w, f)
    assert full.n == 24 and np.allclose(ug3 @ x3, eg @ w + x3[18:21]) and np.allclose(ua3 @ x3, ea @ f + x3[21:24])
    decay, q = full.gauss_markov(ImuConfig(gyro_bias_correlation_s=100.0, accel_bias_correlation_s=50.0))
    assert np.allclose(decay, np.r_[np.zeros(18), [-0.01] * 3, [-0.02] * 3]) and np.all(q[:18] == 0) and np.all(q[18:] > 0)
    with pytest.raises(ValueError, match="imu_error_states"):
        ImuErrorLayout(["bogus"])


def test_duplicate_state_name_is_refused():
    with pytest.raises(ValueError, match="appears twice"):
        FilterConfig(imu_error_states=["scale_factor", "scale_factor"])


def test_transition_columns_match_finite_differences(traj):
    """Phi[:, 15:] of a 0.1 s group (thrusting, rotating) against central differences of the
    nominal integration with the true error matrix perturbed (estimate 0)."""
    icfg = ImuConfig(rate_hz=200, **QUIET)
    blk = imu_block(traj, icfg, 100.0, 100.1 + 1e-6, seed=1, truth=True)
    st = traj.state(100.0)
    q0, p0, v0 = st.inertial_from_body[0].as_quat(), st.position_i[0], st.velocity_i[0]
    dt = np.full(len(blk.t), 1 / 200)
    lay = ImuErrorLayout(BOTH)
    # the gyro increments of a 0.1 s group are tiny (slow attitude law): add a rotation so
    # that the gyro columns are measurable
    gyro = blk.gyro + np.array([0.02, -0.01, 0.015]) * dt[:, None]

    def prop(e):
        eg, ea = lay.matrices(e)
        # measured = (I + E) truth: the true increments are (I + E)^-1 measured
        return integrate_group(q0, p0, v0, gyro @ np.linalg.inv(np.eye(3) + eg).T,
                               blk.accel @ np.linalg.inv(np.eye(3) + ea).T, dt)

    qn, pn, vn = prop(np.zeros(18))
    num = np.zeros((9, 18))
    for k in range(18):
        e = np.zeros(18)
        e[k] = 1e-3
        outs = []
        for sgn in (1, -1):
            q, p, v = prop(sgn * e)
            outs.append(np.r_[rotvec_from_quat(quat_mul(qn * [-1, -1, -1, 1], q)), p - pn, v - vn])
        num[:, k] = (outs[0] - outs[1]) / 2e-3
    big_t = dt.sum()
    w_b, f_b = gyro.sum(0) / big_t, blk.accel.sum(0) / big_t
    ug, ua = lay.input_jacobians(w_b, f_b)
    qm = q0 + qn
    phi, qd = discrete_transition(matrix_from_quat(qm / np.linalg.norm(qm)), w_b, f_b, 0.5 * (p0 + pn), big_t,
                                  noise_densities(icfg), tau_g=None, tau_a=None, u_g=ug, u_a=ua)
    assert phi.shape == (33, 33) and qd.shape == (33, 33)
    got = phi[0:9, 15:]
    for i in range(0, 9, 3):
        for j, sl in lay.blocks.items():
            blk_n, blk_p = num[i:i + 3, sl], got[i:i + 3, sl]
            if np.abs(blk_n).max() < 1e-12:
                assert np.abs(blk_p).max() < 1e-9, (i, j)
                continue
            # as for the biases: the sample-start rotation of each delta-v makes the discrete
            # coupling smaller than F's by ~1 / K (K = 21 samples)
            tol = (1e-4 if i == 0 else 2.0 / len(dt)) * np.abs(blk_n).max()
            assert np.abs(blk_p - blk_n).max() <= tol, (i, j, blk_p, blk_n)
    assert np.abs(num[6:9, 3:6]).max() > 0.05  # accel scale factors move the velocity
    assert np.allclose(phi[15:, 15:], np.eye(18)) and np.allclose(qd[15:], 0.0)  # random constants


def test_prior_from_the_imu_spec_and_initial_state_shapes(traj):
    icfg = ImuConfig(rate_hz=200, gyro_scale_factor_ppm=50, accel_scale_factor_ppm=300,
                     gyro_misalignment_urad=20, accel_misalignment_urad=80)
    blk = imu_block(traj, icfg, 0.0, 1.0, seed=1, truth=True)
    cfg = FilterConfig(imu_error_states=BOTH)
    res = run_filter(true_init(traj, 0.0, np.eye(15) * 1e-6), blk, [], config=cfg, imu_config=icfg)
    sig = np.sqrt(np.diag(res.imu_error_cov[0]))
    want = np.repeat([50e-6, 300e-6, 20e-6, 80e-6], [3, 3, 6, 6])
    assert np.allclose(sig, want, rtol=1e-12) and res.imu_errors.shape == (len(res.t), 18)
    assert res.imu_error_blocks["accel_scale_factor"] == slice(3, 6) and res.cov.shape[1:] == (15, 15)
    # a full (33, 33) covariance and a start value are taken as given
    full = np.eye(33) * 1e-8
    init = true_init(traj, 0.0, full)
    init = InitialState(init.t, init.q_inertial_from_body, init.position_i, init.velocity_i, init.gyro_bias,
                        init.accel_bias, full, np.full(18, 1e-5))
    res = run_filter(init, blk, [], config=cfg, imu_config=icfg)
    assert np.allclose(res.imu_errors[0], 1e-5) and np.allclose(np.diag(res.imu_error_cov[0]), 1e-8)
    with pytest.raises(InputError, match=r"init.cov.shape.*\(33, 33\)"):
        run_filter(true_init(traj, 0.0, np.eye(20)), blk, [], config=cfg, imu_config=icfg)
    bad = InitialState(init.t, init.q_inertial_from_body, init.position_i, init.velocity_i, init.gyro_bias,
                       init.accel_bias, full, np.zeros(5))
    with pytest.raises(InputError, match="init.imu_errors"):
        run_filter(bad, blk, [], config=cfg, imu_config=icfg)


def test_scale_factor_states_remove_the_increment_error(traj):
    """Noise-free IMU with a known accel / gyro error matrix: the filter started at the true
    error-state values propagates the truth (the correction is applied), started at 0 it
    does not."""
    icfg = ImuConfig(rate_hz=200, **QUIET)
    blk = imu_block(traj, icfg, 0.0, 20.0 + 1e-6, seed=1, truth=True)
    lay = ImuErrorLayout(BOTH)
    x = np.random.default_rng(3).standard_normal(18) * 2e-4  # the filter inverts I + E to O(E^3)
    eg, ea = lay.matrices(x)
    meas = ImuBlock(blk.t, blk.gyro @ (np.eye(3) + eg).T, blk.accel @ (np.eye(3) + ea).T, blk.output)
    cfg = FilterConfig(imu_error_states=BOTH, propagation_dt_s=1.0)
    i0 = true_init(traj, 0.0, np.eye(15) * 1e-8)
    at_truth = InitialState(i0.t, i0.q_inertial_from_body, i0.position_i, i0.velocity_i, i0.gyro_bias,
                            i0.accel_bias, i0.cov, x)
    ref = run_filter(i0, blk, [], config=FilterConfig(imu_error_states=[], propagation_dt_s=1.0), imu_config=icfg)
    good = run_filter(at_truth, meas, [], config=cfg, imu_config=icfg)
    off = run_filter(i0, meas, [], config=cfg, imu_config=icfg)
    assert np.abs(good.velocity_i[-1] - ref.velocity_i[-1]).max() < 1e-9
    assert np.abs(off.velocity_i[-1] - ref.velocity_i[-1]).max() > 1e-4


def test_split_sample_sums_to_the_whole_increment():
    """A 1 s sample of a body turning 0.3 rad while thrusting 10 m/s, split by a record time at
    0.3 s: attitude and velocity at the sample's end as without the split (the rest of the
    delta-v is rotated into the axes at the split; without it the velocity is off by
    |dtheta| |dv| w (1 - w) ~ 0.6 m/s)."""
    t = np.array([1.0, 2.0, 3.0])
    gyro = np.array([[0.0, 0.3, 0.0], [0.1, 0.0, 0.2], [0.0, 0.0, 0.0]])
    accel = np.array([[10.0, 0.0, 2.0], [0.0, 5.0, 1.0], [0.0, 0.0, 0.0]])
    blk = ImuBlock(t, gyro, accel, "increments")
    r = 1e9  # far from the Moon: gravity ~5e-6 m/s^2
    init = InitialState(0.0, quat_from_rotvec(np.array([0.1, 0.2, 0.3])), np.array([r, 0.0, 0.0]),
                        np.array([0.0, 100.0, 0.0]), np.zeros(3), np.zeros(3), np.eye(15) * 1e-6)
    cfg = FilterConfig(imu_error_states=[], propagation_dt_s=1.0)
    icfg = ImuConfig(rate_hz=200, **QUIET)
    whole = run_filter(init, blk, [], config=cfg, imu_config=icfg, record_times=[0.0, 1.0, 2.0, 3.0])
    split = run_filter(init, blk, [], config=cfg, imu_config=icfg, record_times=[0.0, 0.3, 1.0, 1.7, 2.0, 3.0])
    for k_w, k_s in ((1, 2), (2, 4), (3, 5)):
        assert np.allclose(split.velocity_i[k_s], whole.velocity_i[k_w], rtol=0, atol=1e-9), k_w
        dq = quat_mul(np.asarray(whole.q_inertial_from_body[k_w]) * [-1, -1, -1, 1], split.q_inertial_from_body[k_s])
        assert np.linalg.norm(rotvec_from_quat(dq)) < 1e-12
    assert math.isfinite(float(split.position_i[-1, 0]))


def test_gauss_markov_bias_states_total_variance_of_an_estimated_total():
    """With ``bias_gauss_markov`` the output bias is turn-on + Gauss-Markov and the given bias
    covariance P is the total's, with an error independent of the Gauss-Markov value g0
    (stationary, sigma^2): with no measurements the total error e - g0 + g(t) has the
    analytic variance P + 2 sigma^2 (1 - exp(-t / tau)) (exactly P at t = 0, also for
    P < sigma^2), where a random walk of density 2 sigma^2 / tau grows linearly."""
    icfg = ImuConfig(rate_hz=200, gyro_bias_correlation_s=100.0, accel_bias_correlation_s=50.0)
    n = 400
    t = np.arange(1.0, n + 1.0)
    blk = ImuBlock(t, np.zeros((n, 3)), np.zeros((n, 3)), "increments")
    sg, sa = icfg.gyro_bias_instability, icfg.accel_bias_instability
    var_g = icfg.gyro_bias**2 + sg**2
    var_a = (0.5 * sa) ** 2  # an estimate better than the instability: the turn-on part is not P - sigma^2
    cov = np.diag(np.r_[[1e-8] * 9, [var_g] * 3, [var_a] * 3])
    init = InitialState(0.0, np.array([0.0, 0.0, 0.0, 1.0]), np.array([1e9, 0.0, 0.0]), np.zeros(3), np.zeros(3),
                        np.zeros(3), cov)
    rec = np.array([0.0, 100.0, 400.0])
    run = dict(imu_config=icfg, record_times=rec)
    res = run_filter(init, blk, [], config=FilterConfig(imu_error_states=["bias_gauss_markov"], propagation_dt_s=1.0), **run)
    assert res.imu_error_labels[0] == "gyro_bias_gauss_markov_x" and res.imu_errors.shape == (3, 6)
    for k, tk in enumerate(rec):
        want_g = var_g + 2 * sg**2 * (1 - math.exp(-tk / icfg.gyro_bias_correlation_s))
        want_a = var_a + 2 * sa**2 * (1 - math.exp(-tk / icfg.accel_bias_correlation_s))
        assert np.allclose(np.diag(res.cov[k])[9:12], want_g, rtol=1e-3), k
        assert np.allclose(np.diag(res.cov[k])[12:15], want_a, rtol=1e-3), k
        assert np.all(np.linalg.eigvalsh(res.cov[k][9:15, 9:15]) > 0), k
    rw = run_filter(init, blk, [], config=FilterConfig(imu_error_states=[], propagation_dt_s=1.0), **run)
    q_g = 2 * icfg.gyro_bias_instability**2 / icfg.gyro_bias_correlation_s
    assert np.allclose(np.diag(rw.cov[2])[9:12], var_g + q_g * 400.0, rtol=1e-9)
