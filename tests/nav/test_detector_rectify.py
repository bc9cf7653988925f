"""Ground-plane rectification of oblique views (lunarsim.nav.rectify; issue 11 item 6).

The oblique scene: the analytic crater field of ``nav_synthetic`` (paraboloid bowls shaded on a
gently rough plane, seen by a nadir camera) re-imaged by a camera at the same centre tilted
by ``TILT_DEG``: a planar ground maps between the two views by the pure-rotation homography
H = K R K0^-1, so the true rim of each crater in the oblique image is its circle mapped by H
(an ellipse of axis ratio ~ 1 / cos(tilt) at the image centre) -- built here independently
of the detector's own rectification, which only gets the local vertical in the camera frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from nav_synthetic import label_table, make_frame, sun_dir_cam

from lunarsim.nav.config import DetectorConfig, NavConfig
from lunarsim.nav.detections import DetectionMeta, sun_direction_in_image
from lunarsim.nav.detector import BaselineDetector
from lunarsim.nav.ellipse import ellipse_conic, ellipse_points
from lunarsim.nav.rectify import (
    conics_to_ellipses,
    nadir_rotation,
    off_nadir_rad,
    rectification,
    transform_ellipses,
)
from lunarsim.nav.scoring import CraterLabels, score_frame

TILT_DEG = 60.0
SIZE = 256
F_PX = 480.0  # oblique camera: half field of view ~15 deg
F0_PX = 100.0  # nadir camera of the ground texture


def _rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ellipses(rng, n):
    return np.column_stack([rng.uniform(-50, 300, n), rng.uniform(-50, 300, n), rng.uniform(5, 40, n),
                            rng.uniform(2, 5, n), rng.uniform(0, np.pi, n)])


def _canon(e):
    e = e.copy()
    swap = e[:, 3] > e[:, 2]
    e[swap, 2], e[swap, 3] = e[swap, 3], e[swap, 2].copy()
    e[swap, 4] += np.pi / 2
    e[:, 4] = np.mod(e[:, 4], np.pi)
    return e


def test_conics_to_ellipses_inverts_ellipse_conic():
    e = _canon(_ellipses(np.random.default_rng(1), 50))
    e[:, 3] = np.minimum(e[:, 3], 0.9 * e[:, 2])  # a well-defined major axis
    np.testing.assert_allclose(conics_to_ellipses(ellipse_conic(*e.T)), e, rtol=1e-9, atol=1e-9)


def test_homography_maps_ellipse_points_onto_the_mapped_conic_and_back():
    rng = np.random.default_rng(2)
    H = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    H[2] = [4e-4, -3e-4, 1.0]
    e = _ellipses(rng, 20)
    e2 = transform_ellipses(H, e)
    assert np.all(np.isfinite(e2))
    pts, _ = ellipse_points(*e.T, np.linspace(0, 2 * np.pi, 16, endpoint=False))
    x = np.concatenate([pts, np.ones(pts.shape[:2] + (1,))], -1) @ H.T
    p = x[..., :2] / x[..., 2:]
    # the mapped points satisfy the mapped ellipse's equation: ((p - c) rotated / axes)^2 = 1
    c, s = np.cos(e2[:, 4])[:, None], np.sin(e2[:, 4])[:, None]
    du, dv = p[..., 0] - e2[:, 0:1], p[..., 1] - e2[:, 1:2]
    q = ((c * du + s * dv) / e2[:, 2:3]) ** 2 + ((-s * du + c * dv) / e2[:, 3:4]) ** 2
    np.testing.assert_allclose(q, 1.0, atol=1e-8)
    np.testing.assert_allclose(_canon(transform_ellipses(np.linalg.inv(H), e2)), _canon(e), rtol=1e-7, atol=1e-7)


def test_nadir_rotation_and_identity_at_nadir():
    up = _rot_x(35.0) @ np.array([0.0, 0.0, -1.0])
    R = nadir_rotation(up)
    np.testing.assert_allclose(R @ -up, [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert math.degrees(off_nadir_rad(up)) == pytest.approx(35.0)
    np.testing.assert_array_equal(nadir_rotation([0.0, 0.0, -1.0]), np.eye(3))
    rect = rectification([0.0, 0.0, -1.0], 300.0, 300.0, 63.5, 63.5, (128, 128))
    # the virtual nadir camera of a nadir camera: the identity up to the raster's shift
    np.testing.assert_allclose(rect.G[:2, :2], np.eye(2), atol=1e-12)
    np.testing.assert_allclose(rect.G[2], [0.0, 0.0, 1.0], atol=1e-12)


def test_meta_up_cam_validated():
    from lunarsim.errors import InputError

    with pytest.raises(InputError, match="up_cam"):
        DetectionMeta(up_cam=(0.0, 0.0))
    with pytest.raises(InputError, match="up_cam"):
        DetectionMeta(up_cam=(0.0, 0.0, 0.0))
    assert DetectionMeta(up_cam=(0.0, 0.0, -2.0)).up_cam == (0.0, 0.0, -1.0)


def oblique_scene(seed: int = 3):
    """(image, label table, meta) of the tilted view of a synthetic crater field."""
    R = _rot_x(TILT_DEG)  # nadir-camera vectors -> oblique-camera vectors
    c = (SIZE - 1) / 2.0
    K = np.array([[F_PX, 0.0, c], [0.0, F_PX, c], [0.0, 0.0, 1.0]])
    # the ground texture's nadir camera: principal point placed so the view's footprint fits
    corners = np.array([[-0.5, -0.5, 1], [SIZE - 0.5, -0.5, 1], [-0.5, SIZE - 0.5, 1], [SIZE - 0.5, SIZE - 0.5, 1]]).T
    g = R.T @ np.linalg.inv(K) @ corners
    gu, gv = F0_PX * g[0] / g[2], F0_PX * g[1] / g[2]
    margin = 8.0
    c0u, c0v = margin - gu.min(), margin - gv.min()
    shape0 = (int(gv.max() - gv.min() + 2 * margin), int(gu.max() - gu.min() + 2 * margin))
    K0 = np.array([[F0_PX, 0.0, c0u], [0.0, F0_PX, c0v], [0.0, 0.0, 1.0]])
    az_deg, el_deg = 200.0, 35.0
    f = make_frame(seed=seed, size=shape0, n=120, dmin=7.0, dmax=20.0, az_deg=az_deg, el_deg=el_deg, noise=0.0)
    H = K @ R @ np.linalg.inv(K0)  # ground-texture pixels -> oblique pixels
    import cv2

    img = cv2.warpPerspective(f.image.astype(np.float32), H, (SIZE, SIZE), flags=cv2.INTER_LINEAR)
    img = img + np.random.default_rng(seed).normal(0.0, 0.01 * 4095, img.shape)
    circles = np.column_stack([f.u, f.v, f.r, f.r, np.zeros_like(f.r)])
    ell = transform_ellipses(H, circles)
    inside = np.all(np.isfinite(ell), 1) & (ell[:, 0] > 0) & (ell[:, 0] < SIZE - 1) & (ell[:, 1] > 0) & (ell[:, 1] < SIZE - 1)
    lab = label_table(f, el_deg, 10.0)
    lab = {k: np.asarray(v)[inside] for k, v in lab.items()}
    e = ell[inside]
    lab.update(u_px=e[:, 0], v_px=e[:, 1], a_px=e[:, 2], b_px=e[:, 3], angle_rad=e[:, 4],
               diameter_px=2 * np.sqrt(e[:, 2] * e[:, 3]))
    s_cam = R @ np.asarray(sun_dir_cam(az_deg, el_deg))
    meta = DetectionMeta(sun_dir_px=sun_direction_in_image(s_cam, F_PX, F_PX, c, c), fx=F_PX, fy=F_PX, cx=c, cy=c,
                         sun_elevation_rad=math.radians(el_deg), up_cam=tuple(R @ np.array([0.0, 0.0, -1.0])))
    return img, CraterLabels.from_table(lab), meta


@pytest.fixture(scope="module")
def scene():
    return oblique_scene()


def _run(img, meta, **cfg):
    det = BaselineDetector(DetectorConfig(**cfg))
    return det.detect(img, meta), det


def test_oblique_labels_are_two_to_one(scene):
    _, lab, _ = scene
    ratio = lab["a_px"] / lab["b_px"]
    assert len(lab) >= 25
    # 1 / cos(ray angle from nadir): 2 at the centre (60 deg), 1.4-3.9 over the view (45-75
    # deg); craters are uniform on the ground, so more of them lie on the far side
    assert 1.8 < float(np.median(ratio)) < 3.5


def test_rectified_detections_match_the_projected_rims(scene):
    img, lab, meta = scene
    nav = NavConfig()
    # the raster at the virtual focal length f cos(tilt) (4.0 x the pixels here; the default
    # cap of 3 shrinks it, 12 rather than 14 strict matches)
    # (a shading painted on a plane: no relief parallax to correct)
    dets, det = _run(img, meta, rectify_max_area_ratio=4.0, rectify_parallax_per_tan=0.0)
    assert det.last.rectification is not None
    s = score_frame(dets, lab, setting="strict", config=nav)
    flat, _ = _run(img, DetectionMeta(**{**meta.__dict__, "up_cam": None}))
    s0 = score_frame(flat, lab, setting="strict", config=nav)
    care = int(lab.care(nav.min_diameter_px).sum())
    # the template detector finds ~0.7 of such synthetic craters at nadir (their shading is not
    # the realistic renders' its confidence was fitted on); the circles fitted to the
    # unrectified ellipses pass the strict test for ~0.2 of them
    assert s.tp >= 0.35 * care, (s.tp, care)
    assert s.tp >= 1.5 * s0.tp, (s.tp, s0.tp)
    # the matched ellipses have the labels' shape: axis ratio and orientation
    tp = np.flatnonzero(s.det_status == 1)
    li = s.det_label[tp]
    r_det = dets.a_px[tp] / dets.b_px[tp]
    r_lab = lab["a_px"][li] / lab["b_px"][li]
    assert np.median(np.abs(r_det / r_lab - 1.0)) < 0.05  # measured ~0.01
    dang = np.abs(np.mod(dets.angle_rad[tp] - lab["angle_rad"][li] + np.pi / 2, np.pi) - np.pi / 2)
    assert np.median(np.degrees(dang)) < 3.0  # measured ~0.1
    # circles cannot meet the shape bound
    assert np.median(np.abs(1.0 / r_lab - 1.0)) > 0.3


def test_below_the_threshold_results_are_identical(scene):
    img, _, meta = scene
    off = DetectionMeta(**{**meta.__dict__, "up_cam": None})
    a, _ = _run(img, off)
    b, det = _run(img, meta, rectify_min_off_nadir_deg=TILT_DEG + 1.0)
    assert det.last.rectification is None
    c, _ = _run(img, meta, rectify_min_off_nadir_deg=None)
    for x in (b, c):
        for k in ("u_px", "v_px", "a_px", "b_px", "angle_rad", "confidence"):
            np.testing.assert_array_equal(getattr(a, k), getattr(x, k))


def test_frame_meta_fills_the_local_vertical_from_the_attitude():
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from lunarsim.nav.evaluate import frame_meta

    # a nadir camera (boresight along -Z_pf at a footprint on +Z_pf), then tilted 50 deg about x
    pf_from_cam = Rotation.from_euler("x", 180.0, degrees=True) * Rotation.from_euler("x", 50.0, degrees=True)
    q = pf_from_cam.as_quat()
    rec = {f"q_mid_pf_from_cam_{a}": float(x) for a, x in zip("xyzw", q, strict=True)}
    rec.update(footprint_center_pf_m_x=0.0, footprint_center_pf_m_y=0.0, footprint_center_pf_m_z=1737.4e3)
    cam = SimpleNamespace(fx=500.0, fy=500.0, cx_px=None, cy_px=None, width_px=256, height_px=256)
    meta = frame_meta(rec, SimpleNamespace(camera=cam))
    assert math.degrees(off_nadir_rad(meta.up_cam)) == pytest.approx(50.0)
    np.testing.assert_allclose(pf_from_cam.apply(meta.up_cam), [0.0, 0.0, 1.0], atol=1e-12)
    rec.pop("footprint_center_pf_m_z")
    assert frame_meta(rec, SimpleNamespace(camera=cam)).up_cam is None


def test_local_vertical_from_pose_at_the_footprint():
    from scipy.spatial.transform import Rotation

    from lunarsim.nav.evaluate import local_vertical_from_pose

    R_m, h_m = 1737.4e3, 50e3
    p = [0.0, 0.0, R_m + h_m]
    nadir = Rotation.from_euler("x", 180.0, degrees=True)
    np.testing.assert_allclose(local_vertical_from_pose(nadir, p, R_m), [0.0, 0.0, -1.0], atol=1e-12)
    tilted = nadir * Rotation.from_euler("x", 50.0, degrees=True)
    up = local_vertical_from_pose(tilted, p, R_m)
    # law of sines in the triangle (Moon centre, camera, footprint): sin e = (R + h) / R sin(tilt)
    e = math.asin((R_m + h_m) / R_m * math.sin(math.radians(50.0)))
    assert off_nadir_rad(up) == pytest.approx(e, abs=1e-9)
    # a boresight missing the Moon: the vertical below the camera
    sky = nadir * Rotation.from_euler("x", 120.0, degrees=True)
    np.testing.assert_allclose(sky.apply(local_vertical_from_pose(sky, p, R_m)), [0.0, 0.0, 1.0], atol=1e-12)


def test_rectified_boresight_is_at_the_off_nadir_angle():
    up = _rot_x(60.0) @ np.array([0.0, 0.0, -1.0])
    rect = rectification(up, 400.0, 400.0, 127.5, 127.5, (256, 256))
    u, v = rect.map_points(127.5, 127.5)
    t, ru, rv = rect.tan_from_nadir(u, v)
    assert float(t) == pytest.approx(math.tan(math.radians(60.0)), rel=1e-9)
    # the radial runs from the nadir point through the boresight's ground point (along v here)
    assert abs(float(ru)) < 1e-9 and abs(abs(float(rv)) - 1.0) < 1e-9
    # up_cam has +y: the horizon lies towards +v; the bottom row is 77.7 deg from nadir
    assert rect.covered(127.5, 127.5) and rect.covered(127.5, -0.5) and not rect.covered(127.5, 255.5)
