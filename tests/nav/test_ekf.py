"""Error-state EKF: the generic update against the closed-form Kalman filter, Monte Carlo
consistency (NEES / NIS inside two-sided chi-square bounds, REFERENCE.md "Navigation
anchors"), strapdown propagation against the trajectory's own truth, the discrete transition
against finite differences, the full filter on a short powered descent, delays, phases and bad
inputs."""

import dataclasses
import math

import numpy as np
import pytest
from nav_filter_synthetic import (
    MODELLED,
    QUIET,
    camera,
    descent,
    dispersed_init,
    errors,
    imu_block,
    initial_cov,
    measurements,
    true_init,
)
from scipy.stats import chi2

from lunarsim.datasets.config import ImuConfig
from lunarsim.errors import InputError
from lunarsim.nav.ekf import FilterConfig, kalman_update, run_filter
from lunarsim.nav.imu_propagation import (
    discrete_transition,
    integrate_group,
    matrix_from_quat,
    noise_densities,
    quat_from_rotvec,
    quat_mul,
    rotvec_from_quat,
)
from lunarsim.nav.measurements import ImuBlock, StarTrackerMeasurement


def _bounds(m_runs: int, n: int, p: float = 0.95) -> tuple[float, float]:
    a = (1 - p) / 2
    return chi2.ppf(a, m_runs * n) / m_runs, chi2.ppf(1 - a, m_runs * n) / m_runs


@pytest.fixture(scope="module")
def traj():
    return descent()


@pytest.fixture(scope="module")
def j2(traj):
    return any(s.j2 for s in traj.segments)


# ----------------------------------------------------------------------------- linear-Gaussian


def test_update_equals_closed_form_kalman():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 5))
    p = a @ a.T + np.eye(5)
    h = rng.normal(size=(2, 5))
    rm = np.diag([0.3, 0.7])
    r = rng.normal(size=2)
    dx, p_post, nis = kalman_update(p, r, h, rm)
    s = h @ p @ h.T + rm
    k = p @ h.T @ np.linalg.inv(s)
    assert np.allclose(dx, k @ r, atol=1e-12)
    assert np.allclose(p_post, (np.eye(5) - k @ h) @ p, atol=1e-12)
    assert nis == pytest.approx(r @ np.linalg.solve(s, r), rel=1e-12)


def test_gate_rejects_and_keeps_the_prior():
    p = np.eye(2)
    h = np.array([[1.0, 0.0]])
    dx, p_post, nis = kalman_update(p, np.array([10.0]), h, np.eye(1), gate=chi2.ppf(0.999, 1))
    assert dx is None and p_post is p and nis == pytest.approx(50.0)


def test_random_walk_reaches_riccati_steady_state():
    q, r = 0.04, 0.25
    p = np.array([[100.0]])
    for _ in range(200):
        p = p + q
        _, p, _ = kalman_update(p, np.zeros(1), np.eye(1), np.array([[r]]))
    prior = (q + math.sqrt(q * q + 4 * q * r)) / 2  # steady-state prior variance
    assert float(p[0, 0]) + q == pytest.approx(prior, rel=1e-10)


def test_linear_monte_carlo_nees_and_nis_inside_bounds():
    """Constant-velocity target, position measured: M = 50 runs, mean NEES at the last step and
    mean NIS over the run inside the 95 % two-sided chi-square bounds (REFERENCE.md)."""
    rng = np.random.default_rng(4)
    dt, qd, rv = 0.5, 0.01, 0.5
    f = np.array([[1.0, dt], [0.0, 1.0]])
    qm = qd * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    h = np.array([[1.0, 0.0]])
    m_runs, steps = 50, 40
    nees, nis_all = [], []
    for _ in range(m_runs):
        p0 = np.diag([4.0, 1.0])
        x = rng.multivariate_normal(np.zeros(2), p0)
        xh, p = np.zeros(2), p0
        for _ in range(steps):
            x = f @ x + rng.multivariate_normal(np.zeros(2), qm)
            xh, p = f @ xh, f @ p @ f.T + qm
            z = h @ x + rng.normal(0, math.sqrt(rv), 1)
            dx, p, nis = kalman_update(p, z - h @ xh, h, np.array([[rv]]))
            xh = xh + dx
            nis_all.append(nis)
        e = x - xh
        nees.append(e @ np.linalg.solve(p, e))
    lo, hi = _bounds(m_runs, 2)
    assert lo < np.mean(nees) < hi
    lo1, hi1 = _bounds(len(nis_all), 1)
    assert lo1 < np.mean(nis_all) < hi1


# ----------------------------------------------------------------------------- propagation


def test_propagation_reproduces_the_trajectory_truth(traj, j2):
    """Noise-free IMU increments from the true state: after 60 s of powered descent (200 Hz,
    about 100 m/s of thrust delta-v) the drift is a few micrometres (the mechanisation is exact
    per increment up to trapezoidal position integration, O(dt^2 jerk))."""
    icfg = ImuConfig(rate_hz=200, **QUIET)
    blk = imu_block(traj, icfg, 0.0, 60.0 + 1e-6, seed=1, truth=True)
    res = run_filter(true_init(traj, 0.0, np.eye(15) * 1e-8), blk, [], config=FilterConfig(), imu_config=icfg, j2=j2)
    e = errors(traj, res)
    assert res.t[-1] == pytest.approx(60.0)
    assert np.abs(e[:, 3:6]).max() < 1e-3  # m
    assert np.abs(e[:, 6:9]).max() < 1e-5  # m/s
    assert np.abs(e[:, 0:3]).max() < 1e-10  # rad


def test_rate_output_is_integrated_to_first_order(traj, j2):
    icfg = ImuConfig(rate_hz=200, output="rates", **QUIET)
    blk = imu_block(traj, icfg, 0.0, 20.0 + 1e-6, seed=1, truth=True)
    res = run_filter(true_init(traj, 0.0, np.eye(15) * 1e-8), blk, [], config=FilterConfig(), imu_config=icfg, j2=j2)
    e = errors(traj, res)
    assert np.abs(e[:, 3:6]).max() < 1.0  # rate x dt: first order in dt, still sub-metre
    assert np.abs(e[:, 3:6]).max() > 1e-4  # ... and measurably worse than increments


def test_transition_matrix_matches_finite_differences(traj, j2):
    """Phi of one 0.1 s group against central differences of the nominal integration."""
    icfg = ImuConfig(rate_hz=200, **QUIET)
    blk = imu_block(traj, icfg, 100.0, 100.1 + 1e-6, seed=1, truth=True)
    st = traj.state(100.0)
    q0, p0, v0 = st.inertial_from_body[0].as_quat(), st.position_i[0], st.velocity_i[0]
    dt = np.full(len(blk.t), 1 / 200)
    big_t = dt.sum()

    def prop(d):
        q = quat_mul(q0, quat_from_rotvec(d[0:3]))
        bg, ba = d[9:12], d[12:15]
        # true biases bg, ba with the estimate 0: the corrected increments carry -b dt
        return integrate_group(q, p0 + d[3:6], v0 + d[6:9], blk.gyro - bg * dt[:, None],
                               blk.accel - ba * dt[:, None], dt, j2=j2)

    qn, pn, vn = prop(np.zeros(15))
    num = np.zeros((15, 15))
    for k in range(15):
        e = np.zeros(15)
        e[k] = [1e-6, 1e-2, 1e-3, 1e-3, 1e-2][k // 3]  # position round-off: 2e-10 m
        outs = []
        for sgn in (1, -1):
            q, p, v = prop(sgn * e)
            dth = rotvec_from_quat(quat_mul(qn * [-1, -1, -1, 1], q))
            outs.append(np.r_[dth, p - pn, v - vn, sgn * e[9:15]])
        num[:, k] = (outs[0] - outs[1]) / (2 * e[k])
    qm = q0 + qn  # mid-group attitude, as the filter takes it
    phi, qd = discrete_transition(
        matrix_from_quat(qm / np.linalg.norm(qm)), blk.gyro.sum(0) / big_t, blk.accel.sum(0) / big_t, 0.5 * (p0 + pn),
        big_t, noise_densities(icfg), tau_g=None, tau_a=None)
    # F is continuous-time with the group's mean specific force; the mechanisation rotates each
    # delta-v with the attitude at the start of its sample, so the bias -> velocity / position
    # coupling of the discrete mechanisation is smaller by ~1 / K to ~1.5 / K (K = 21 here)
    for i in range(0, 15, 3):
        for j in range(0, 15, 3):
            blk_n, blk_p = num[i:i + 3, j:j + 3], phi[i:i + 3, j:j + 3]
            tol = (1e-2 if j < 9 else 2.0 / len(dt)) * np.abs(blk_n).max() + 1e-9
            assert np.abs(blk_p - blk_n).max() <= tol, (i, j, blk_p, blk_n)
    assert np.allclose(phi[0:3], num[0:3], rtol=1e-6, atol=1e-9)  # attitude rows: exact to 2nd order
    assert np.abs(phi[3:6, 0:3]).max() > 1e-3  # the coupling is there


def test_process_noise_grows_like_the_random_walks(traj, j2):
    icfg = ImuConfig(rate_hz=200)
    blk = imu_block(traj, icfg, 0.0, 10.0 + 1e-6, seed=1, truth=True)
    cfg = FilterConfig(scale_factor_inflation=0.0)
    res = run_filter(true_init(traj, 0.0, np.zeros((15, 15))), blk, [], config=cfg, imu_config=icfg, j2=j2)
    var_att = np.diag(res.cov[-1])[0:3]
    var_bg = np.diag(res.cov[-1])[9:12]
    t = res.t[-1]
    # attitude: ARW^2 t plus the gyro-bias random walk integrated (q_bg t^3 / 3)
    q_bg = 2 * icfg.gyro_bias_instability**2 / icfg.gyro_bias_correlation_s
    assert np.allclose(var_att, icfg.gyro_arw**2 * t + q_bg * t**3 / 3, rtol=2e-3)
    assert np.allclose(var_bg, q_bg * t, rtol=1e-9)


# ----------------------------------------------------------------------------- full filter


def _runs(traj, j2, n_runs, duration, *, cfg, seed0=0, **meas):
    icfg = ImuConfig(rate_hz=200, **MODELLED)
    cov = initial_cov(icfg)
    cam = camera(traj)
    out = []
    for run in range(n_runs):
        rng = np.random.default_rng(seed0 + run)
        blk = imu_block(traj, icfg, 0.0, duration + 1e-6, seed=100 + seed0 + run)
        init, _ = dispersed_init(traj, 0.0, cov, rng)
        ms = measurements(traj, cam, 0.0, blk.t[-1], rng, **meas)
        res = run_filter(init, blk, ms, config=cfg, imu_config=icfg, camera=cam, j2=j2)
        out.append((res, errors(traj, res), ms, init, blk, icfg))
    return out


def test_filter_nees_on_a_short_powered_descent(traj, j2):
    """Star tracker (5 Hz) + altimeter (10 Hz) + tight craters (1 Hz, 12 per image, 5 m map
    tie) over 15 s from PDI, 20 runs: mean NEES of position and attitude at the end inside the
    95 % bounds, mean NIS of each kind inside its 99 % bounds; almost every update accepted."""
    cfg = FilterConfig(relative_mode="off", altimeter_normal="sphere")
    runs = _runs(traj, j2, 20, 15.0, cfg=cfg)
    nees_p, nees_a = [], []
    for res, e, *_ in runs:
        p = res.cov[-1]
        nees_p.append(e[-1, 3:6] @ np.linalg.solve(p[3:6, 3:6], e[-1, 3:6]))
        nees_a.append(e[-1, 0:3] @ np.linalg.solve(p[0:3, 0:3], e[-1, 0:3]))
        assert np.mean([u["accepted"] for u in res.updates]) > 0.98
        assert np.sqrt(np.diag(p)[3:6]).max() < 10.0  # from 100 m
    lo, hi = _bounds(len(runs), 3)
    assert lo < np.mean(nees_p) < hi, np.mean(nees_p)
    assert lo < np.mean(nees_a) < hi, np.mean(nees_a)
    kinds = {u["kind"] for u in runs[0][0].updates}
    assert kinds == {"star_tracker", "altimeter", "crater"}
    # NIS: mean over the runs inside the two-sided 99 % bounds of its summed degrees of freedom
    for kind in kinds:
        u = [x for r in runs for x in r[0].updates if x["kind"] == kind and x["accepted"]]
        nis, dof = np.array([x["nis"] for x in u]), np.array([x["dof"] for x in u])
        lo_n, hi_n = chi2.ppf([0.005, 0.995], dof.sum()) / len(u)
        assert lo_n < nis.mean() < hi_n, (kind, nis.mean(), lo_n, hi_n)


def test_loose_crater_fix_shrinks_the_position_covariance(traj, j2):
    cfg = FilterConfig(crater_mode="loose", relative_mode="off")
    (res, e, ms, *_), = _runs(traj, j2, 1, 10.0, cfg=cfg, n_craters=0, fix=True, alt_hz=0.0)
    sig = np.sqrt(np.diag(res.cov[-1])[3:6])
    assert sig.max() < 20.0 and np.all(np.abs(e[-1, 3:6]) < 4 * sig)
    assert [u["model"] for u in res.updates if u["kind"] == "crater"] == ["loose"] * 10


@pytest.mark.parametrize("mode", ["pseudo_absolute", "augmentation", "epipolar"])
def test_relative_modes_bound_the_velocity_error(traj, j2, mode):
    """Star tracker + tracked features only (no absolute position): each relative mode
    accepts its updates, keeps the errors inside 4 sigma and beats pure inertial velocity
    (least for the epipolar constraint: at 15 km two images 0.5 s apart see each point under
    ~0.04 rad of parallax, so one pair fixes the translation direction to ~0.01 rad)."""
    cfg = FilterConfig(relative_mode=mode, crater_mode="off", max_features=12)
    if mode == "pseudo_absolute":  # the inflated variant ignores correlations: not tested for consistency
        assert cfg.pseudo_absolute_correlation == "schmidt"
    kw = dict(n_craters=0, alt_hz=0.0, features=12, img_hz=2.0)
    (res, e, *_), = _runs(traj, j2, 1, 20.0, cfg=cfg, seed0=7, **kw)
    (ref, e_ref, *_), = _runs(traj, j2, 1, 20.0, cfg=FilterConfig(relative_mode="off", crater_mode="off"), seed0=7, **kw)
    rel = [u for u in res.updates if u["kind"] == "relative"]
    assert sum(u["status"] == "accepted" for u in rel) >= 0.8 * (len(rel) - 1)
    sig = np.sqrt(np.diag(res.cov[-1]))
    assert np.all(np.abs(e[-1, 0:9]) < 4 * sig[0:9])
    sig_ref = np.sqrt(np.diag(ref.cov[-1]))
    assert sig[6:9].min() < 0.95 * sig_ref[6:9].min()


@pytest.mark.parametrize("relative", ["off", "epipolar", "augmentation"])
def test_delayed_measurements_give_the_undelayed_estimate(traj, j2, relative):
    """Images (craters, features) available 0.35 s late are applied at their time by
    back-propagation and replay: the final estimate equals that of the same measurements on
    time (clones and feature states included)."""
    cfg = FilterConfig(relative_mode=relative)
    kw = dict(features=8 if relative != "off" else 0, img_hz=2.0)
    (res0, *_), = _runs(traj, j2, 1, 6.0, cfg=cfg, seed0=3, **kw)
    (res1, *_), = _runs(traj, j2, 1, 6.0, cfg=cfg, seed0=3, delay_s=0.35, **kw)
    assert np.allclose(res1.position_i[-1], res0.position_i[-1], atol=1e-6)
    sd = np.sqrt(np.diag(res0.cov[-1]))
    assert np.all(np.abs(res1.cov[-1] - res0.cov[-1]) <= 1e-5 * np.outer(sd, sd))  # in correlation units
    late = [u for u in res1.updates if u["t_available"] > u["t"]]
    assert late and sum(u["accepted"] for u in late) >= len(late) - 1
    assert [u["status"] for u in res1.updates if u["kind"] != "star_tracker"] != []
    # before the late image arrives, the real-time output has not seen it
    i = int(np.searchsorted(res0.t, 0.7))
    assert not np.allclose(res1.position_i[i], res0.position_i[i], atol=1e-3)


def test_pseudo_absolute_inflated_variant_runs(traj, j2):
    cfg = FilterConfig(relative_mode="pseudo_absolute", pseudo_absolute_correlation="inflate", crater_mode="off")
    (res, e, *_), = _runs(traj, j2, 1, 5.0, cfg=cfg, seed0=7, n_craters=0, alt_hz=0.0, features=12, img_hz=2.0)
    rel = [u for u in res.updates if u["kind"] == "relative"]
    assert rel[0]["status"] == "initialised" and all(u["status"] == "accepted" for u in rel[1:])
    assert len(res.cov[-1]) == 15  # no feature states


def test_nan_altimeter_range_is_skipped(traj, j2):
    from lunarsim.nav.measurements import AltimeterMeasurement

    icfg = ImuConfig(rate_hz=200, **QUIET)
    blk = imu_block(traj, icfg, 0.0, 1.0, seed=1, truth=True)
    m = AltimeterMeasurement(0.5, math.nan, 10.0, np.array([0, 0, 1.0]))
    res = run_filter(true_init(traj, 0.0, np.eye(15)), blk, [m], config=FilterConfig(), imu_config=icfg, j2=j2)
    assert res.updates[0]["status"] == "invalid" and not res.updates[0]["accepted"]


def test_sensors_by_phase_disable_updates(traj, j2):
    cfg = FilterConfig(relative_mode="off", sensors_by_phase={"braking": ["star_tracker"]})
    icfg = ImuConfig(rate_hz=200, **MODELLED)
    blk = imu_block(traj, icfg, 0.0, 3.0, seed=1)
    rng = np.random.default_rng(0)
    ms = measurements(traj, camera(traj), 0.0, blk.t[-1], rng)
    res = run_filter(true_init(traj, 0.0, initial_cov(icfg)), blk, ms, config=cfg, imu_config=icfg,
                     camera=camera(traj), j2=j2, phase_at=lambda t: "braking" if t < 2.0 else "approach")
    st = {(u["kind"], u["t"] < 2.0): u["status"] for u in res.updates}
    assert st[("altimeter", True)] == "disabled" and st[("altimeter", False)] == "accepted"
    assert st[("star_tracker", True)] == "accepted"


def test_record_times(traj, j2):
    icfg = ImuConfig(rate_hz=200, **QUIET)
    blk = imu_block(traj, icfg, 0.0, 2.0, seed=1, truth=True)
    times = np.array([0.0, 0.333, 1.5])
    res = run_filter(true_init(traj, 0.0, np.eye(15) * 1e-8), blk, [], config=FilterConfig(), imu_config=icfg,
                     j2=j2, record_times=times)
    assert np.array_equal(res.t, times) and np.all(np.isfinite(res.position_i))
    assert np.abs(errors(traj, res)[:, 3:6]).max() < 1e-3


# ----------------------------------------------------------------------------- bad inputs


@pytest.fixture(scope="module")
def small(traj):
    icfg = ImuConfig(rate_hz=200, **QUIET)
    blk = imu_block(traj, icfg, 0.0, 1.0, seed=1, truth=True)
    return true_init(traj, 0.0, np.eye(15) * 1e-6), blk, icfg


def _st(t, **kw):
    return StarTrackerMeasurement(t, np.array([0, 0, 0, 1.0]), np.eye(3) * 1e-8, **kw)


@pytest.mark.parametrize(("change", "match"), [
    (lambda b: dataclasses.replace(b, gyro=np.where(np.arange(len(b.t))[:, None] == 5, np.nan, b.gyro)),
     r"imu\.gyro\[5, 0\] = nan: expected a finite number"),
    (lambda b: dataclasses.replace(b, accel=np.where(np.arange(len(b.t))[:, None] == 7, np.inf, b.accel)),
     r"imu\.accel\[7, 0\] = inf"),
    (lambda b: dataclasses.replace(b, t=np.r_[b.t[:10], b.t[9] - 0.001, b.t[11:]]),
     r"imu\.t\[10\] = .*strictly increasing"),
    (lambda b: dataclasses.replace(b, output="counts"), r"imu\.output = 'counts'"),
    (lambda b: ImuBlock(b.t, b.gyro[:, :2], b.accel), r"imu\.gyro\.shape"),
])
def test_bad_imu_is_named(small, change, match):
    init, blk, icfg = small
    with pytest.raises(InputError, match=match):
        run_filter(init, change(blk), [], config=FilterConfig(), imu_config=icfg)


@pytest.mark.parametrize(("meas", "match"), [
    ([_st(0.5), _st(0.4)], r"measurements\[1\] \(StarTrackerMeasurement\)\.t = 0\.4: .*not going backwards"),
    ([_st(3.0)], r"measurements\[0\].*\.t = 3\.0: expected a time within the filter span"),
    ([_st(0.5, t_available=0.4)], r"t_available = 0\.4: expected a finite time >= t"),
    ([_st(math.nan)], r"\.t = nan"),
])
def test_bad_measurements_are_named(small, meas, match):
    init, blk, icfg = small
    with pytest.raises(InputError, match=match):
        run_filter(init, blk, meas, config=FilterConfig(), imu_config=icfg)


def test_optical_measurement_without_camera(small, traj):
    init, blk, icfg = small
    ms = measurements(traj, camera(traj), 0.0, 0.9, np.random.default_rng(0), star_hz=0, alt_hz=0, img_hz=2.0)
    with pytest.raises(InputError, match=r"camera = None: expected a CameraModel: measurements\[0\] \(CraterLos"):
        run_filter(init, blk, ms, config=FilterConfig(), imu_config=icfg)


def test_bad_initial_state(small):
    init, blk, icfg = small
    with pytest.raises(InputError, match=r"init\.cov"):
        run_filter(dataclasses.replace(init, cov=-np.eye(15)), blk, [], config=FilterConfig(), imu_config=icfg)
    with pytest.raises(InputError, match=r"init\.t = 5\.0: expected a time within the IMU span"):
        run_filter(dataclasses.replace(init, t=5.0), blk, [], config=FilterConfig(), imu_config=icfg)


def test_measurement_later_than_the_history_is_skipped(traj, j2):
    cfg = FilterConfig(relative_mode="off", max_delay_s=0.2)
    (res, *_), = _runs(traj, j2, 1, 3.0, cfg=cfg, seed0=3, delay_s=0.35)
    late = [u for u in res.updates if u["t"] < u["t_available"] < res.t[-1]]  # (one after the IMU end: applied)
    assert len(late) == 2 and all(u["status"] == "too_old" and not u["accepted"] for u in late)


@pytest.mark.parametrize("mode", ["pseudo_absolute", "augmentation", "epipolar"])
def test_every_record_is_logged_even_when_empty(small, traj, mode):
    from lunarsim.nav.measurements import CraterLosMeasurement, FeatureMeasurement

    init, blk, icfg = small
    e2, e1 = np.zeros((0, 2)), np.zeros(0)
    ms = [CraterLosMeasurement(0.3, e2, e1, np.zeros((0, 3)), e1, np.zeros(0, np.int64)),
          FeatureMeasurement(0.4, np.zeros(0, np.int64), e2, 0.5), FeatureMeasurement(0.5, np.zeros(0, np.int64), e2, 0.5)]
    res = run_filter(init, blk, ms, config=FilterConfig(relative_mode=mode), imu_config=icfg, camera=camera(traj))
    assert len(res.updates) == 3 and not any(u["status"] == "accepted" and u["dof"] == 0 and u["kind"] == "crater"
                                             for u in res.updates)


def test_false_matches_under_a_broad_prior_are_snooped_out(traj, j2):
    """1 km prior: two catalog ties per image moved 400 m pass their own gate, but contradict
    the other ten; data snooping drops them and the filter converges to metres (without it
    the whole batch fails its gate, or the false ties bias the fix)."""
    from lunarsim.nav.measurements import CraterLosMeasurement

    icfg = ImuConfig(rate_hz=200, **MODELLED)
    cov = initial_cov(icfg, pos=1000.0)
    cam = camera(traj)
    rng = np.random.default_rng(11)
    blk = imu_block(traj, icfg, 0.0, 8.0, seed=5)
    init, _ = dispersed_init(traj, 0.0, cov, rng)
    ms = measurements(traj, cam, 0.0, blk.t[-1], rng, alt_hz=0.0)
    bad = []
    for m in ms:
        if isinstance(m, CraterLosMeasurement):
            lm = m.landmark_pf.copy()
            lm[:2] += np.array([400.0, -300.0, 0.0])
            m = dataclasses.replace(m, landmark_pf=lm, crater_id=np.r_[[-1, -1], m.crater_id[2:]])
        bad.append(m)
    res = run_filter(init, blk, bad, config=FilterConfig(relative_mode="off"), imu_config=icfg, camera=cam, j2=j2)
    e = errors(traj, res)
    cr = [u for u in res.updates if u["kind"] == "crater"]
    assert cr[0]["n_outliers"] == 2  # first image: caught by snooping; later: by their own gate
    assert all(u["accepted"] and u["n_used"] <= u["n_obs"] - 2 for u in cr)
    assert np.linalg.norm(e[-1, 3:6]) < 4 * np.sqrt(np.trace(res.cov[-1][3:6, 3:6])) < 60.0


def test_iterated_crater_update_is_consistent_from_a_km_prior(traj, j2):
    """3 km prior, one image of 12 craters at 15 km: the plain EKF lands ~200 m off under a
    26 m sigma (linearisation); three Gauss-Newton rounds land inside 2 sigma."""
    icfg = ImuConfig(rate_hz=200, **MODELLED)
    cov = initial_cov(icfg, pos=3000.0, att=2e-3)
    cam = camera(traj)
    rng = np.random.default_rng(0)
    blk = imu_block(traj, icfg, 0.0, 1.5, seed=5)
    init, _ = dispersed_init(traj, 0.0, cov, rng)
    ms = measurements(traj, cam, 0.0, blk.t[-1], rng, alt_hz=0.0, star_hz=0.0)
    out = {}
    for it in (1, 3):
        res = run_filter(init, blk, ms, config=FilterConfig(relative_mode="off", los_iterations=it), imu_config=icfg,
                         camera=cam, j2=j2, record_times=np.array([0.0, 1.2]))
        out[it] = (np.linalg.norm(errors(traj, res)[-1, 3:6]), np.sqrt(np.trace(res.cov[-1][3:6, 3:6])))
    assert out[1][0] > 4 * out[1][1]
    assert out[3][0] < 2 * out[3][1]
