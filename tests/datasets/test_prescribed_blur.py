"""Prescribed motion blur (trajectory.images.blur): N px of translational, rotational and zoom
blur, measured back from the shutter-open and -close poses, with the mid-exposure pose kept."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.config import load_scenario
from lunarsim.datasets import open as open_dataset
from lunarsim.datasets.blur import blurred_poses, corner_radius_px
from lunarsim.datasets.config import ImageBlurConfig
from lunarsim.datasets.demo import DEMO_SCENARIO
from lunarsim.datasets.writer import generate
from lunarsim.errors import ConfigError
from lunarsim.frames import MOON, SiteFrame
from lunarsim.nav.sweep import blur_px
from lunarsim.render.camera import Camera, Pose

W, H, FOV_DEG = 160, 120, 50.0
ALTITUDE_M = 1500.0
SITE = SiteFrame.at_latlon(math.radians(10.0), math.radians(20.0), body=MOON)
CAM = Camera.from_fov(W, H, math.radians(FOV_DEG))


class _CamCfg:  # what blur_px reads of a scenario's camera section
    width_px, height_px, fx, fy = W, H, CAM.fx, CAM.fy


def _nadir_pose(east_m=0.0):
    """Camera ALTITUDE_M above the site sphere, looking straight down, image +x east."""
    site_from_cam = Rotation.from_matrix(np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]))
    return Pose(site_from_cam, np.array([east_m, 0.0, ALTITUDE_M]))


def _record(p_open, p_close):
    """The poses-table fields blur_px reads; the footprint centre is the boresight ground point."""
    mid = p_open.interpolate(p_close, 0.5)
    bore = mid.pf_from_cam(SITE).apply([0.0, 0.0, 1.0])
    o = mid.position_pf(SITE)
    b = o @ bore
    g = o + (-b - math.sqrt(b * b - (o @ o - MOON.radius_m**2))) * bore
    rec = {}
    for name, v in (("footprint_center_pf_m", g), ("position_open_pf_m", p_open.position_pf(SITE)),
                    ("position_close_pf_m", p_close.position_pf(SITE))):
        rec.update({f"{name}_{a}": x for a, x in zip("xyz", v, strict=True)})
    for name, p in (("q_open_pf_from_cam", p_open), ("q_close_pf_from_cam", p_close)):
        rec.update({f"{name}_{a}": x for a, x in zip("xyzw", p.pf_from_cam(SITE).as_quat(), strict=True)})
    return rec


def _blur(p_open, p_close, **kw):
    return blurred_poses(p_open, p_close, ImageBlurConfig(**kw), CAM, SITE, ground_radius_m=MOON.radius_m,
                         velocity_pf=SITE.vector_to_pf(np.array([0.0, 30.0, 0.0])))  # fmt: skip


@pytest.mark.parametrize("n_px", [1.0, 4.0, 12.0])
@pytest.mark.parametrize("kind", ["translation", "rotation", "zoom"])
def test_blur_px_measures_the_prescribed_pixels(kind, n_px):
    still = _nadir_pose()
    p0, p1 = _blur(still, still, **{f"{kind}_blur_px": n_px})
    got = blur_px(_record(p0, p1), _CamCfg)
    assert got[f"blur_{kind}_px"] == pytest.approx(n_px, rel=2e-3)
    for other in {"translation", "rotation", "zoom"} - {kind}:
        assert got[f"blur_{other}_px"] < 0.01 * n_px, other
    mid = p0.interpolate(p1, 0.5)  # the labels' pose is the trajectory's
    np.testing.assert_allclose(mid.position_site, still.position_site, atol=1e-9)
    assert (mid.site_from_cam.inv() * still.site_from_cam).magnitude() < 1e-12


def test_sizes_follow_the_analytic_camera_motion():
    still = _nadir_pose()
    z, r = ALTITUDE_M, corner_radius_px(W, H)  # depth of the nadir ground point, corner radius
    p0, p1 = _blur(still, still, translation_blur_px=8.0, translation_direction_deg=90.0)
    d_cam = still.site_from_cam.inv().apply(p1.position_site - p0.position_site)
    np.testing.assert_allclose(d_cam, [0.0, 8.0 * z / CAM.fy, 0.0], atol=1e-9)  # along image +v
    p0, p1 = _blur(still, still, zoom_blur_px=8.0)
    d_cam = still.site_from_cam.inv().apply(p1.position_site - p0.position_site)
    np.testing.assert_allclose(d_cam, [0.0, 0.0, 8.0 * z / r], atol=1e-9)  # towards the ground
    p0, p1 = _blur(still, still, rotation_blur_px=8.0)
    rel = p0.site_from_cam.inv() * p1.site_from_cam
    np.testing.assert_allclose(rel.as_rotvec(), [0.0, 0.0, 2 * math.asin(4.0 / r)], atol=1e-12)  # roll
    # default direction: along the flight direction (north = image -v for this nadir camera)
    p0, p1 = _blur(still, still, translation_blur_px=8.0)
    d_cam = still.site_from_cam.inv().apply(p1.position_site - p0.position_site)
    np.testing.assert_allclose(d_cam, [0.0, -8.0 * z / CAM.fy, 0.0], atol=1e-9)


def test_blur_adds_to_the_trajectory_motion_and_keeps_its_mid_pose():
    p_open = _nadir_pose(0.0)
    p_close = Pose(Rotation.from_rotvec([0.0, 0.0, 1e-4]) * p_open.site_from_cam, np.array([0.05, 0.0, ALTITUDE_M - 0.02]))
    mid = p_open.interpolate(p_close, 0.5)
    base = blur_px(_record(p_open, p_close), _CamCfg)
    p0, p1 = _blur(p_open, p_close, translation_blur_px=3.0, rotation_blur_px=2.0, zoom_blur_px=5.0)
    m = p0.interpolate(p1, 0.5)
    np.testing.assert_allclose(m.position_site, mid.position_site, atol=1e-9)
    assert (m.site_from_cam.inv() * mid.site_from_cam).magnitude() < 1e-12
    got = blur_px(_record(p0, p1), _CamCfg)
    assert got["blur_zoom_px"] == pytest.approx(5.0 + base["blur_zoom_px"], abs=0.02)
    assert got["blur_rotation_px"] == pytest.approx(2.0 + base["blur_rotation_px"], abs=0.02)
    assert 3.0 - base["blur_translation_px"] - 0.02 <= got["blur_translation_px"] <= 3.0 + base["blur_translation_px"] + 0.02
    assert _blur(p_open, p_close) == (p_open, p_close)  # off: the trajectory's own poses


def test_blur_over_the_patch_margin_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"trajectory\.images\.blur\.rotation_blur_px = 20\.0.*at most"):
        load_scenario(DEMO_SCENARIO, ["camera.width_px=128", "camera.height_px=128",
                                      "trajectory.images.blur.rotation_blur_px=20"])  # fmt: skip
    with pytest.raises(ConfigError, match=r"trajectory\.images\.blur\.zoom_blur_px"):
        load_scenario(DEMO_SCENARIO, ["trajectory.images.blur.zoom_blur_px=-1"])


TINY = ["camera.width_px=64", "camera.height_px=64", "render.spp=1", "trajectory.images.count=1",
        "output.layers=[radiance]", "output.patches.max_cells=129", "terrain.craters.d_min_m=20",
        "trajectory.sensors.imu.enabled=false", "trajectory.sensors.star_tracker.enabled=false",
        "trajectory.sensors.altimeter.enabled=false"]  # fmt: skip


def test_generated_frame_has_the_blur_and_unchanged_labels(tmp_path):
    plain = load_scenario(DEMO_SCENARIO, TINY)
    blurred = load_scenario(DEMO_SCENARIO, TINY + ["trajectory.images.blur.zoom_blur_px=5"])
    generate(plain, tmp_path / "plain", workers=1, progress=False)
    generate(blurred, tmp_path / "zoom", workers=1, progress=False)
    a, b = open_dataset(tmp_path / "plain")[0], open_dataset(tmp_path / "zoom")[0]
    base, got = blur_px(a.record, plain.camera), blur_px(b.record, blurred.camera)
    assert got["blur_zoom_px"] == pytest.approx(5.0, abs=0.05 + base["blur_zoom_px"])
    for k in ("t_s", "exposure_s", *(f"{p}_{x}" for p in ("position_mid_pf_m", "q_mid_pf_from_cam") for x in "xyzw"
                                     if not (p.startswith("position") and x == "w"))):
        assert b.record[k] == pytest.approx(a.record[k], rel=0, abs=1e-6), k
    assert (tmp_path / "plain/labels/000000.csv").read_bytes() == (tmp_path / "zoom/labels/000000.csv").read_bytes()
    assert not np.array_equal(a.image, b.image)


# ---------------------------------------------------------------------------- rendered streaks

RW = RH = 128
RADIUS_PX = 1.6  # apparent radius of each emissive ground marker
STREAK_PX = 8.0


def _marker_scene(mi, cam, pts_site, pose, spp):
    from lunarsim.render.mitsuba_sensor import make_sensor

    d = {"type": "scene", "integrator": {"type": "direct"}, "sensor": make_sensor(cam, spp=spp)}
    for i, p in enumerate(pts_site):
        r = RADIUS_PX * np.linalg.norm(p - pose.position_site) / cam.fx
        d[f"m{i}"] = {"type": "sphere", "center": p.tolist(), "radius": float(r),
                      "emitter": {"type": "area", "radiance": {"type": "spectrum", "value": 1.0}}}  # fmt: skip
    return mi.load_dict(d)


def _render(mi, scene, p_open, p_close, seed):
    params = mi.traverse(scene)
    params["sensor.to_world"] = mi.Matrix4f(p_open.mitsuba_to_world())
    params["sensor.to_world_close"] = mi.Matrix4f(p_close.mitsuba_to_world())
    params.update()
    return np.array(mi.render(scene, seed=seed)).reshape(RH, RW)


def _variance_along(img, centre, e, half):
    """Intensity-weighted variance [px^2] of a window around ``centre`` along unit ``e``."""
    u0, v0 = (int(round(c)) for c in centre)
    win = img[v0 - half : v0 + half + 1, u0 - half : u0 + half + 1]
    vv, uu = np.mgrid[v0 - half : v0 + half + 1, u0 - half : u0 + half + 1]
    s = (uu - centre[0]) * e[0] + (vv - centre[1]) * e[1]
    m = (win * s).sum() / win.sum()
    return (win * (s - m) ** 2).sum() / win.sum()


@pytest.mark.parametrize("kind", ["translation", "rotation", "zoom"])
def test_rendered_markers_streak_by_the_prescribed_pixels(kind):
    """Point markers on the ground, 128^2 px: the streak along the blur's direction (image x;
    tangential; radial) has the second moment of a uniform smear of length L, L^2 / 12, on top
    of the still image's, with L = N (translation) or N rho / r at radius rho (roll, zoom)."""
    from lunarsim.render import backend

    mi = backend.init()
    cam = Camera.from_fov(RW, RH, math.radians(FOV_DEG))
    still = _nadir_pose()
    uv = np.array([[20.0, 20.0], [107.0, 20.0], [20.0, 107.0], [107.0, 107.0], [40.0, 64.0], [88.0, 64.0]])
    rays = still.site_from_cam.apply(cam.unproject(uv))
    pts = still.position_site + rays * (-still.position_site[2] / rays[:, 2])[:, None]  # on the ground, z = 0
    scene = _marker_scene(mi, cam, pts, still, spp=64)
    cfg = ImageBlurConfig(**{f"{kind}_blur_px": STREAK_PX, "translation_direction_deg": 0.0})
    p0, p1 = blurred_poses(still, still, cfg, cam, SITE, ground_radius_m=MOON.radius_m)
    img_still = _render(mi, scene, still, still, seed=1)
    img_blur = _render(mi, scene, p0, p1, seed=2)
    c = np.array([cam.cx, cam.cy])
    r = corner_radius_px(RW, RH)
    half = int(STREAK_PX / 2 + 2 * RADIUS_PX + 3)
    for q in uv:
        rho = float(np.linalg.norm(q - c))
        radial = (q - c) / rho
        e, want = {"translation": (np.array([1.0, 0.0]), STREAK_PX),
                   "rotation": (np.array([-radial[1], radial[0]]), STREAK_PX * rho / r),
                   "zoom": (radial, STREAK_PX * rho / r)}[kind]  # fmt: skip
        grow = _variance_along(img_blur, q, e, half) - _variance_along(img_still, q, e, half)
        across = _variance_along(img_blur, q, e[::-1] * [-1, 1], half) - _variance_along(img_still, q, e[::-1] * [-1, 1], half)
        assert math.sqrt(max(12.0 * grow, 0.0)) == pytest.approx(want, abs=0.4), (q, want)
        assert abs(across) < 0.15, (q, across)


def test_blurred_view_outside_a_reused_patch_is_detected():
    """The schedule sizes patches from the trajectory's poses; the producer warns when a
    prescribed blur's view leaves a patch (a tight one here: 10 m beyond the still view)."""
    from lunarsim.datasets.sequence import PatchSpec, blur_view_covered

    still = _nadir_pose()
    half_width_m = ALTITUDE_M * (W / 2) / CAM.fx  # image x = east, the wider side
    ground = SITE.origin_pf
    spec = PatchSpec(0, tuple(ground.tolist()), 2 * (half_width_m + 10.0), 4.0)
    assert blur_view_covered(spec, (still, still), CAM, SITE, ground, 3.0)
    p0, p1 = _blur(still, still, translation_blur_px=12.0, translation_direction_deg=0.0)  # +-52 m east
    assert not blur_view_covered(spec, (p0, p1), CAM, SITE, ground, 3.0)
    p0, p1 = _blur(still, still, translation_blur_px=12.0, translation_direction_deg=90.0)  # along the short side
    assert blur_view_covered(spec, (p0, p1), CAM, SITE, ground, 3.0)
