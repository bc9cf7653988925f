"""Powered descent and the reference mission: touchdown, phases, consistency, attitude."""

import math

import numpy as np
import pytest

from lunarsim.datasets.config import TrajectoryConfig
from lunarsim.datasets.orbits import OMEGA_VEC, circular_speed, vis_viva
from lunarsim.datasets.trajectory import build_trajectory, image_times
from lunarsim.errors import ConfigError
from lunarsim.frames import MOON

R = MOON.radius_m


@pytest.fixture(scope="module")
def descent():
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": 10.0, "site_lon_deg": 20.0,
        "motion": {"kind": "powered_descent", "hold_after_touchdown_s": 5.0},
        "attitude": {"kind": "thrust"},
    })
    return build_trajectory(cfg)


@pytest.fixture(scope="module")
def mission():
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": -30.0, "site_lon_deg": 120.0,
        "motion": {"kind": "mission", "inclination_deg": 80.0, "coast_s": 300.0},
    })
    return build_trajectory(cfg)


def test_touchdown_at_site_at_terminal_speed(descent):
    seg = descent.segments[-1]
    td = descent.events["touchdown"]
    assert np.linalg.norm(seg.touchdown_pf - descent.site.origin_pf) < 0.5
    st = descent.state(td - 1e-6)
    v_site = descent.site.vector_from_pf(st.velocity_pf[0])
    assert v_site[2] == pytest.approx(-1.0, abs=0.01)
    assert np.hypot(*v_site[:2]) < 0.01
    # resting afterwards: support force = -(gravity - centrifugal), about 1.62 m/s^2 up
    rest = descent.state(td + 2.0)
    assert np.linalg.norm(rest.velocity_pf) < 1e-9
    assert np.linalg.norm(rest.specific_force_body) == pytest.approx(MOON.gm_m3_s2 / R**2, rel=1e-3)


def test_phases_gates_and_vertical_terminal(descent):
    ev = descent.events
    site = descent.site
    hg = site.from_pf(descent.state(ev["high_gate"]).position_pf)[0]
    assert hg[2] == pytest.approx(2000.0, abs=1.0)
    lg = site.from_pf(descent.state(ev["low_gate"]).position_pf)[0]
    assert lg == pytest.approx([0, 0, 30.0], abs=0.05)
    t = np.linspace(ev["low_gate"] + 0.1, ev["touchdown"] - 0.1, 50)
    st = descent.state(t)
    v = site.vector_from_pf(st.velocity_pf)
    assert np.abs(v[:, 2] + 1.0).max() < 0.01 and np.abs(v[:, :2]).max() < 0.01
    # pitch-over: thrust near horizontal at PDI, near vertical after the high gate
    up = site.vector_to_pf([0, 0, 1.0])
    z_pf = st.pf_from_body.apply([0, 0, 1.0])
    assert np.degrees(np.arccos(z_pf @ up)).max() < 1.0  # upright in terminal descent
    z0 = descent.state(0.0).pf_from_body.apply([0, 0, 1.0])[0]
    r0 = descent.state(0.0).position_pf[0]
    assert abs(math.degrees(math.asin(z0 @ r0 / np.linalg.norm(r0)))) < 15.0


def test_thrust_within_limits_and_mass_from_rocket_equation(descent):
    seg = descent.segments[-1]
    t = np.linspace(0, descent.events["touchdown"] - 1e-3, 2000)
    r, v, f, m = seg.eval_pf(t)
    veh = seg.vehicle
    assert np.all(np.linalg.norm(f, axis=1) * m <= veh.max_thrust_n * (1 + 1e-9))
    assert m[-1] > veh.dry_mass_kg
    # dm/dt = -m |f| / (Isp g0)  =>  ln(m0/m) = integral |f| dt / (Isp g0)
    fn = np.linalg.norm(f, axis=1)
    dv = np.sum(0.5 * (fn[1:] + fn[:-1]) * np.diff(t))
    assert math.log(m[0] / m[-1]) == pytest.approx(dv / (veh.isp_s * 9.80665), rel=1e-4)


def test_derivatives_consistent(descent):
    """d(position)/dt = velocity; d(inertial velocity)/dt = gravity + specific force."""
    t = np.linspace(5.0, descent.events["touchdown"] - 5.0, 37)
    h = 1e-2
    a, b = descent.state(t - h), descent.state(t + h)
    mid = descent.state(t)
    dr = (b.position_pf - a.position_pf) / (2 * h)
    assert np.abs(dr - mid.velocity_pf).max() < 1e-4
    dv_i = (b.velocity_i - a.velocity_i) / (2 * h)
    f_i = descent.specific_force_i(t)
    assert np.abs(dv_i - (descent.gravity_i(mid.position_i) + f_i)).max() < 1e-4
    # and in pf with Coriolis / centrifugal terms
    dv_pf = (b.velocity_pf - a.velocity_pf) / (2 * h)
    f_pf = mid.pf_from_body.apply(mid.specific_force_body)
    g_pf = descent.gravity_i(mid.position_pf)
    r, v = mid.position_pf, mid.velocity_pf
    rhs = g_pf + f_pf - 2 * np.cross(OMEGA_VEC, v) - np.cross(OMEGA_VEC, np.cross(OMEGA_VEC, r))
    assert np.abs(dv_pf - rhs).max() < 1e-4


def test_angular_rate_matches_attitude_increments(descent):
    t = np.linspace(10.0, 800.0, 25)
    dt = 0.02
    w = descent.angular_rate_body(t)
    ca, cb = descent.inertial_from_body(t - dt / 2), descent.inertial_from_body(t + dt / 2)
    assert np.abs((ca.inv() * cb).as_rotvec() / dt - w).max() < 1e-7


def test_mission_doi_and_descent_orbit(mission):
    ev = mission.events
    (t_doi, dv), = mission.impulses
    rc, rp = R + 100e3, R + 15e3
    expect = circular_speed(rc) - vis_viva(rc, 0.5 * (rc + rp))
    assert np.linalg.norm(dv) == pytest.approx(expect, rel=1e-9)
    assert 19.0 < expect < 20.0
    before, after = mission.state(t_doi - 1e-6), mission.state(t_doi)
    assert np.linalg.norm(after.velocity_i - before.velocity_i) == pytest.approx(expect, rel=1e-4)
    alt_pdi = np.linalg.norm(mission.state(ev["pdi"] - 1e-6).position_pf) - R
    assert alt_pdi == pytest.approx(15e3, abs=1.0)
    assert 1650 < np.linalg.norm(mission.state(ev["pdi"]).velocity_i) < 1750
    seg = mission.segments[-1]
    assert np.linalg.norm(seg.touchdown_pf - mission.site.origin_pf) < 0.5
    # circular part really is at 100 km
    t = np.linspace(0, t_doi - 1, 20)
    assert np.linalg.norm(mission.state(t).position_pf, axis=1) - R == pytest.approx(100e3, abs=1e-3)


def test_target_attitude_points_camera_at_site(mission):
    ev = mission.events
    t = np.r_[np.linspace(ev["pdi"], ev["high_gate"], 20), np.linspace(ev["high_gate"], ev["touchdown"] - 1, 40)]
    pos, pf_from_cam = mission.camera_pose(t)
    bore = pf_from_cam.apply([0, 0, 1.0])
    nadir = -pos / np.linalg.norm(pos, axis=1, keepdims=True)
    to_site = mission.site.origin_pf - pos
    rng = np.linalg.norm(to_site, axis=1)
    to_site /= rng[:, None]
    psi = np.degrees(np.arccos(np.clip(np.sum(nadir * to_site, 1), -1, 1)))
    err = np.degrees(np.arccos(np.clip(np.sum(bore * to_site, 1), -1, 1)))
    off = np.degrees(np.arccos(np.clip(np.sum(bore * nadir, 1), -1, 1)))
    seen = (psi < 45.0) & (rng > 500.0)
    assert seen.sum() > 5 and err[seen].max() < 0.15
    far = psi > 60.0
    assert far.sum() > 5 and off[far].max() <= 60.0 + 1e-9  # site below the horizon: saturated


def test_nadir_attitude():
    cfg = TrajectoryConfig.model_validate({"motion": {"kind": "circular_orbit"}, "attitude": {"kind": "nadir"}})
    tr = build_trajectory(cfg)
    t = np.linspace(0, tr.t_end, 17)
    pos, pf_from_cam = tr.camera_pose(t)
    bore = pf_from_cam.apply([0, 0, 1.0])
    assert np.abs(bore + pos / np.linalg.norm(pos, axis=1, keepdims=True)).max() < 1e-12
    # image up (-y) along the flight direction
    st = tr.state(t)
    up_img = -pf_from_cam.apply([0, 1.0, 0])
    v = st.velocity_pf / np.linalg.norm(st.velocity_pf, axis=1, keepdims=True)
    assert np.min(np.sum(up_img * v, 1)) > 0.99


def test_image_times():
    cfg = TrajectoryConfig.model_validate({"motion": {"kind": "circular_orbit", "duration_s": 100},
                                           "images": {"start_s": 10, "count": 5, "frame_rate_hz": 2}})
    tr = build_trajectory(cfg)
    assert image_times(cfg.images, tr) == pytest.approx([10, 10.5, 11, 11.5, 12])
    cfg2 = cfg.model_copy(update={"images": cfg.images.model_copy(update={"count": None, "duration_s": 3.0})})
    assert len(image_times(cfg2.images, tr)) == 6
    cfg3 = cfg.model_copy(update={"images": cfg.images.model_copy(update={"count": 1000})})
    with pytest.raises(ConfigError, match="do not fit"):
        image_times(cfg3.images, tr)


def test_inclination_too_low_for_site_is_reported():
    cfg = TrajectoryConfig.model_validate({"site_lat_deg": 60.0, "site_lon_deg": 0.0,
                                           "motion": {"kind": "mission", "inclination_deg": 30.0}})
    with pytest.raises(ConfigError, match="inclination_deg"):
        build_trajectory(cfg)


def test_out_of_range_time_is_rejected(descent):
    from lunarsim.errors import InputError

    with pytest.raises(InputError, match="within the trajectory"):
        descent.state([-5.0])


def test_omega_cross_is_np_cross_bit_for_bit():
    """The descent's rotation term (guidance._omega_cross) is np.cross(OMEGA_VEC, x) exactly."""
    from lunarsim.datasets.guidance import _omega_cross

    rng = np.random.default_rng(7)
    for shape in [(3,), (1, 3), (40, 3)]:
        x = rng.normal(size=shape) * 1.7e6
        got, want = _omega_cross(x), np.cross(OMEGA_VEC, x)
        assert got.shape == want.shape and got.tobytes() == want.tobytes()
    # and it is a cross product: omega x e_x = w e_y
    assert np.array_equal(_omega_cross(np.array([1.0, 0.0, 0.0])), [0.0, OMEGA_VEC[2], 0.0])
