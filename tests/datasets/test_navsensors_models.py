"""Navigation sensors: IMU (strapdown reproduces the truth, noise statistics, determinism),
star tracker (Moon occultation), altimeter (sphere range, ray marching, noise)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.datasets.config import (
    AltimeterConfig,
    ImuConfig,
    StarTrackerConfig,
    TrajectoryConfig,
)
from lunarsim.datasets.navsensors import (
    Altimeter,
    Imu,
    StarTracker,
    heightfield_raycaster,
    sphere_raycaster,
    strapdown,
)
from lunarsim.datasets.trajectory import build_trajectory
from lunarsim.frames import MOON

R = MOON.radius_m
QUIET = dict(
    gyro_bias_deg_h=0, gyro_bias_instability_deg_h=0, gyro_arw_deg_sqrt_h=0, gyro_scale_factor_ppm=0,
    gyro_misalignment_urad=0, accel_bias_ug=0, accel_bias_instability_ug=0, accel_vrw_m_s_sqrt_h=0,
    accel_scale_factor_ppm=0, accel_misalignment_urad=0,
)


@pytest.fixture(scope="module")
def descent():
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": 10.0, "site_lon_deg": 20.0,
        "motion": {"kind": "powered_descent"}, "attitude": {"kind": "thrust"}})
    return build_trajectory(cfg)


@pytest.fixture(scope="module")
def mission():
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": 10.0, "site_lon_deg": 20.0, "motion": {"kind": "mission", "coast_s": 100.0}})
    return build_trajectory(cfg)


def _orbit(duration=60.0, attitude="nadir"):
    cfg = TrajectoryConfig.model_validate({
        "motion": {"kind": "circular_orbit", "duration_s": duration}, "attitude": {"kind": attitude}})
    return build_trajectory(cfg)


def test_noise_free_imu_strapdown_reproduces_powered_descent(descent):
    imu = Imu(ImuConfig(rate_hz=100, **QUIET), seed=1)
    s = imu.measure(descent)
    assert s.t[0] == pytest.approx(0.01) and s.t[-1] == pytest.approx(descent.t_end, abs=0.01)
    st0 = descent.state(0.0)
    r, v, q = strapdown(s, st0.position_i[0], st0.velocity_i[0], st0.inertial_from_body[0],
                        descent.gravity_i, imu.dt)
    truth = descent.state(s.t)
    assert np.abs(r - truth.position_i).max() < 0.01  # m, after ~855 s and ~1.7 km/s of delta-v
    assert np.abs(v - truth.velocity_i).max() < 1e-3
    att = (Rotation.from_quat(q).inv() * truth.inertial_from_body).magnitude()
    assert att.max() < 1e-9


def test_imu_includes_doi_impulse(mission):
    imu = Imu(ImuConfig(rate_hz=100, **QUIET), seed=1)
    t_doi, dv = mission.impulses[0]
    s = imu.measure(mission, t_doi - 0.05, t_doi + 0.05)
    total = np.linalg.norm(s.accel_truth, axis=1)
    assert total.max() == pytest.approx(np.linalg.norm(dv), rel=1e-9)  # coasting otherwise
    assert np.sort(total)[-2] < 1e-9


@pytest.mark.parametrize("output", ["increments", "rates"])
def test_imu_white_noise_matches_arw_and_vrw(output):
    tr = _orbit(60.0)
    cfg = ImuConfig(rate_hz=400, output=output, **{**QUIET, "gyro_arw_deg_sqrt_h": 0.5, "accel_vrw_m_s_sqrt_h": 0.3})
    imu = Imu(cfg, seed=7)
    s = imu.measure(tr)
    eg, ea = (s.gyro - s.gyro_truth).ravel(), (s.accel - s.accel_truth).ravel()
    n = eg.size
    if output == "increments":
        sg, sa = cfg.gyro_arw * math.sqrt(imu.dt), cfg.accel_vrw * math.sqrt(imu.dt)
    else:
        sg, sa = cfg.gyro_arw * math.sqrt(cfg.rate_hz), cfg.accel_vrw * math.sqrt(cfg.rate_hz)
    tol = 5 / math.sqrt(2 * n)  # 5 sigma of the sample std
    assert np.std(eg) / sg == pytest.approx(1.0, abs=tol)
    assert np.std(ea) / sa == pytest.approx(1.0, abs=tol)
    assert abs(np.mean(eg)) < 5 * sg / math.sqrt(n)


def test_imu_bias_scale_and_gauss_markov():
    tr = _orbit(200.0)
    cfg = ImuConfig(rate_hz=100, output="rates", **{**QUIET, "gyro_bias_deg_h": 1.0, "gyro_scale_factor_ppm": 1e4})
    imu = Imu(cfg, seed=3)
    s = imu.measure(tr)
    err = s.gyro - (s.gyro_truth @ imu.gyro_matrix.T)
    assert err == pytest.approx(np.tile(imu.gyro_bias0, (len(s.t), 1)), abs=1e-15)
    assert np.diag(imu.gyro_matrix - np.eye(3)) == pytest.approx(np.diag(imu.gyro_matrix) - 1)
    # Gauss-Markov: stationary sigma and lag-1 correlation exp(-dt / tau)
    gm = ImuConfig(rate_hz=100, output="rates", **{**QUIET, "gyro_bias_instability_deg_h": 10.0,
                                                   "gyro_bias_correlation_s": 0.5})
    imu2 = Imu(gm, seed=4)
    s2 = imu2.measure(tr)
    b = (s2.gyro - s2.gyro_truth)[:, 0]
    sig = gm.gyro_bias_instability
    assert np.std(b) / sig == pytest.approx(1.0, abs=0.1)
    rho = np.corrcoef(b[:-1], b[1:])[0, 1]
    assert rho == pytest.approx(math.exp(-0.01 / 0.5), abs=0.01)


def test_imu_independent_of_chunking():
    tr = _orbit(30.0)
    imu = Imu(ImuConfig(rate_hz=200), seed=11)  # all default errors on
    whole = imu.measure(tr)
    parts = [imu.measure(tr, a, b) for a, b in [(0, 7.3), (7.3, 21.0), (21.0, None)]]
    assert np.array_equal(np.concatenate([p.index for p in parts]), whole.index)
    assert np.array_equal(np.concatenate([p.gyro for p in parts]), whole.gyro)
    assert np.array_equal(np.concatenate([p.accel for p in parts]), whole.accel)
    other = Imu(ImuConfig(rate_hz=200), seed=12).measure(tr)
    assert not np.array_equal(other.gyro, whole.gyro)


def test_star_tracker_unavailable_when_boresight_on_moon():
    tr = _orbit(20.0, attitude="nadir")
    # boresight along the camera boresight (-> nadir): always on the Moon's disk
    cam_bore_body = tr.body_from_cam.apply([0, 0, 1.0])
    st = StarTracker(StarTrackerConfig(boresight_body=tuple(cam_bore_body)), seed=1)
    s = st.measure(tr)
    assert len(s.t) == 101 and not s.valid.any() and np.isnan(s.q_pf_from_body).all()
    assert np.all(s.moon_angle_deg < 0)
    # opposite direction (zenith): available, noise matches sigma about each axis
    cfg = StarTrackerConfig(boresight_body=tuple(-cam_bore_body), rate_hz=200.0,
                            sigma_arcsec=10.0, roll_sigma_arcsec=60.0)
    st2 = StarTracker(cfg, seed=2)
    s2 = st2.measure(tr)
    assert s2.valid.all()
    truth = tr.state(s2.t).inertial_from_body
    err_body = (truth.inv() * Rotation.from_quat(s2.q_inertial_from_body)).as_rotvec()
    err_st = st2.body_from_st.inv().apply(err_body)
    std = np.degrees(np.std(err_st, axis=0)) * 3600
    tol = 5 / math.sqrt(2 * len(s2.t))
    assert std / np.array([10.0, 10.0, 60.0]) == pytest.approx(np.ones(3), abs=tol)
    # Sun exclusion: the Sun along the boresight blanks it
    sun = tr.state(0.0).pf_from_body.apply(-cam_bore_body)[0]
    assert not st2.measure(tr, 0.0, 0.1, sun_dir_pf=sun).valid.any()


def test_star_tracker_limb_geometry():
    """Boresight at a given angle from nadir: valid iff beyond the limb + margin."""
    tr = _orbit(1.0, attitude="nadir")
    r = np.linalg.norm(tr.state(0.0).position_pf[0])
    limb = math.degrees(math.asin(R / r))
    for off, ok in [(limb + 14.0, False), (limb + 16.0, True)]:
        bore_cam = [math.sin(math.radians(off)), 0.0, math.cos(math.radians(off))]  # from nadir
        b = tr.body_from_cam.apply(bore_cam)
        s = StarTracker(StarTrackerConfig(boresight_body=tuple(b), moon_exclusion_deg=15.0), seed=0).measure(tr)
        assert s.valid.all() == ok and s.valid.any() == ok


def test_altimeter_against_sphere_and_noise():
    tr = _orbit(100.0, attitude="nadir")
    bore = tuple(tr.body_from_cam.apply([0, 0, 1.0]))  # nadir-looking altimeter
    alt = Altimeter(AltimeterConfig(boresight_body=bore, rate_hz=50, sigma_percent=0.0), seed=1)
    s = alt.measure(tr)
    assert s.true_range_m == pytest.approx(100e3, abs=1e-6)
    noisy = Altimeter(AltimeterConfig(boresight_body=bore, rate_hz=50, sigma_percent=1.0,
                                      max_range_m=200e3), seed=1).measure(tr)
    rel = noisy.range_m / noisy.true_range_m - 1
    assert np.std(rel) == pytest.approx(0.01, rel=5 / math.sqrt(2 * len(rel)))
    short = Altimeter(AltimeterConfig(boresight_body=bore, max_range_m=50e3), seed=1).measure(tr)
    assert not short.valid.any() and np.isnan(short.range_m).all()


def test_sphere_raycaster_slant_range_analytic():
    cast = sphere_raycaster(R)
    h = 15e3
    o = np.array([[R + h, 0, 0]] * 3)
    ang = np.radians([0.0, 30.0, 85.0])
    d = np.c_[-np.cos(ang), np.sin(ang), np.zeros(3)]
    rng = cast(o, d)
    # law of cosines: R^2 = (R+h)^2 + s^2 - 2 (R+h) s cos(a)
    a = R + h
    expect = a * np.cos(ang[:2]) - np.sqrt(R**2 - a**2 * np.sin(ang[:2]) ** 2)
    assert rng[:2] == pytest.approx(expect, rel=1e-12)
    assert math.isnan(rng[2])  # beyond the horizon at asin(R / (R + h)) = 82.6 deg


def test_heightfield_raycaster_matches_sphere_and_sees_a_bump():
    flat = heightfield_raycaster(lambda lat, lon: np.full(np.shape(lat), 250.0), tol_m=1e-3)
    ref = sphere_raycaster(R + 250.0)
    o = np.array([[R + 5e3, 0, 0], [R + 40e3, 1e3, 2e3], [R + 1e3, 0, 0]])
    d = np.array([[-1.0, 0.1, 0], [-1.0, -0.3, 0.2], [0.0, 1.0, 0]])
    got, exp = flat(o, d), ref(o, d)
    assert got[:2] == pytest.approx(exp[:2], abs=2e-3)
    assert math.isnan(got[2]) == math.isnan(exp[2])

    def bump(lat, lon):  # 500 m high, 2 km wide Gaussian hill at (0, 0)
        x = np.hypot(lat, lon) * R
        return 500.0 * np.exp(-((x / 1000.0) ** 2))

    hill = heightfield_raycaster(bump, tol_m=1e-3)
    vertical = hill(np.array([[R + 3e3, 0, 0]]), np.array([[-1.0, 0, 0]]))
    assert vertical[0] == pytest.approx(2500.0, abs=2e-3)
    # a grazing ray that the sphere would miss altogether hits the hill's flank
    o = np.array([[R + 100.0, -20e3, 0]])
    d = np.array([[0.0, 1.0, 0]])
    assert math.isnan(sphere_raycaster(R)(o, d)[0])
    s = hill(o, d)[0]
    p = o[0] + s * d[0]
    lat, lon = math.asin(p[2] / np.linalg.norm(p)), math.atan2(p[1], p[0])
    assert np.linalg.norm(p) - R == pytest.approx(bump(np.array(lat), np.array(lon)), abs=0.05)


def test_terrain_raycaster_ranges_are_those_of_marching_height_at():
    # grouped into regions of resolved craters (the speed-up) the ranges must not change: the
    # same march through World.height_at, 3 rays in 2 regions, nadir and 30 deg off-nadir
    from lunarsim.datasets.navsensors import terrain_raycaster
    from lunarsim.frames import latlon_to_pf
    from lunarsim.terrain import World

    world = World({"relief": {"roughness_target": "relief"}, "maturity": {"enabled": False},
                   "boulders": {"enabled": False}, "craters": {"d_min_m": 30.0}}, 5)
    lat = np.array([0.0, 300.0, 6000.0]) / R
    ground = latlon_to_pf(lat, np.zeros(3), 0.0, radius_m=R)
    up = ground / R
    east = np.array([0.0, 1.0, 0.0])
    o = ground + 800.0 * up
    d = np.stack([-up[0], -np.cos(0.5236) * up[1] + np.sin(0.5236) * east, -up[2]])
    got = terrain_raycaster(world, 8.0, region_m=2000.0, tol_m=0.5)(o, d)
    want = heightfield_raycaster(lambda la, lo: world.height_at(la, lo, 8.0), tol_m=0.5)(o, d)
    np.testing.assert_allclose(got, want, rtol=0, atol=0.125)  # the march's bisection stops at tol / 4
    assert np.all((got > 700.0) & (got < 1000.0))


def test_terrain_raycaster_sees_a_long_track_at_a_coarser_cell():
    # a ray 20 deg below the horizon from 800 m meets the ground ~2.3 km away: its group spans
    # far more than region_m (500 m), so its craters are resolved at res x span / region_m, and its
    # range is that of marching height_at at that cell; a near ray keeps the given cell
    from lunarsim.datasets.navsensors import far_resolution_m, terrain_raycaster
    from lunarsim.frames import latlon_to_pf
    from lunarsim.terrain import World

    world = World({"relief": {"roughness_target": "relief"}, "maturity": {"enabled": False},
                   "boulders": {"enabled": False}, "craters": {"d_min_m": 30.0}}, 5)
    asked = []
    sampler = world.height_sampler

    def spy(lat, lon, res, **kw):
        asked.append(res)
        return sampler(lat, lon, res, **kw)

    world.height_sampler = spy
    ground = latlon_to_pf(np.zeros(1), np.zeros(1), 0.0, radius_m=R)[0]
    up, north = ground / R, np.array([0.0, 0.0, 1.0])
    dip = math.radians(20.0)
    o = np.stack([ground + 800.0 * up, ground + 800.0 * up])
    d = np.stack([-math.sin(dip) * up + math.cos(dip) * north, -up])
    kw = dict(tol_m=0.5, max_slope_deg=30.0, max_range_m=30e3)
    cast = terrain_raycaster(world, 8.0, region_m=500.0, **kw)
    far, near = cast(o[:1], d[:1])[0], cast(o[1:], d[1:])[0]
    assert len(asked) == 2 and asked[1] == 8.0
    assert asked[0] > 30.0  # the track is ~2.2 km long: about 8 m x 4.4
    want_far = heightfield_raycaster(lambda la, lo: world.height_at(la, lo, asked[0]), **kw)(o[:1], d[:1])[0]
    assert far == pytest.approx(want_far, abs=0.125) and 2e3 < far < 2.8e3
    assert 700.0 < near < 900.0
    assert far_resolution_m(8.0, 1500.0, 2000.0) == 8.0 and far_resolution_m(8.0, 6000.0, 2000.0) == 24.0
