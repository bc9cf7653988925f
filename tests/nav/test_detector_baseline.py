"""The pairing method (``DetectorConfig.method = "pairs"``) on synthetic shaded crater fields
(fresh analytic bowls, cast shadows, no texture), and input handling of both methods.

The default method (the shading template) is tested on realistic renders in
``test_detector_realistic.py``: fresh untextured bowls are not what a user's frames show.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from nav_synthetic import make_frame
from scipy import ndimage as ndi

from lunarsim.errors import InputError
from lunarsim.nav.config import DetectorConfig
from lunarsim.nav.detections import DetectionMeta
from lunarsim.nav.detector import BaselineDetector, extract_objects, gradient_sun_axis
from lunarsim.nav.ellipse import ellipse_points, fit_ellipse
from lunarsim.nav.scoring import score_frame

PAIRS = DetectorConfig(method="pairs")

CASES = [  # (seed, sun elevation deg, sun azimuth in image deg, shading law)
    (0, 30.0, 30.0, "lambert"),
    (1, 45.0, 150.0, "ls"),
    (2, 60.0, -100.0, "lambert"),
    (3, 38.0, -20.0, "ls"),
    (4, 52.0, 75.0, "lambert"),
]


def _angle_diff_deg(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("seed, el, az, law", CASES)
def test_detection_rates_strict_with_known_sun(seed, el, az, law):
    f = make_frame(seed=seed, el_deg=el, az_deg=az, law=law, noise=0.01)
    assert f.u.size >= 12
    d = BaselineDetector(PAIRS).detect(f.image, DetectionMeta(sun_dir_px=f.sun_dir_px))
    s = score_frame(d, f.labels(min_diameter_px=10.0), setting="strict")
    r = s.rates()
    assert r["detection_rate"] >= 0.8, s.row()
    assert r["false_detection_rate"] <= 0.1, s.row()
    # synthetic truth is exact: sub-pixel centre and radius errors
    assert np.median(s.centre_err_px) < 0.5 and np.median(s.radius_err_px) < 0.5


@pytest.mark.parametrize("seed, el, az, law", CASES)
def test_sun_azimuth_estimated_within_10_deg(seed, el, az, law):
    f = make_frame(seed=seed, el_deg=el, az_deg=az, law=law)
    det = BaselineDetector(PAIRS)
    d = det.detect(f.image)  # no meta: estimated
    est = math.degrees(math.atan2(det.last.sun_dir_px[1], det.last.sun_dir_px[0]))
    assert det.last.sun_estimated
    assert _angle_diff_deg(est, az) <= 10.0
    r = score_frame(d, f.labels()).rates()
    assert r["detection_rate"] >= 0.8 and r["false_detection_rate"] <= 0.1


def test_pairs_axis_estimate_also_within_10_deg():
    f = make_frame(seed=5, el_deg=40.0, az_deg=-135.0)
    det = BaselineDetector(DetectorConfig(method="pairs", sun_axis_from="pairs"))
    det.detect(f.image)
    est = math.degrees(math.atan2(det.last.sun_dir_px[1], det.last.sun_dir_px[0]))
    assert _angle_diff_deg(est, -135.0) <= 10.0


def test_wrong_sun_direction_finds_little():
    # the pairing geometry matters: with the Sun on the wrong side few craters pair up right
    f = make_frame(seed=1, el_deg=45.0, az_deg=150.0)
    right = BaselineDetector(PAIRS).detect(f.image, DetectionMeta.from_sun_azimuth(math.radians(150.0)))
    wrong = BaselineDetector(PAIRS).detect(f.image, DetectionMeta.from_sun_azimuth(math.radians(330.0)))
    assert score_frame(wrong, f.labels()).tp <= 0.5 * score_frame(right, f.labels()).tp


def test_invariant_to_affine_dn_scale():
    # DN or radiance, gain and offset do not matter (percentile normalisation)
    f = make_frame(seed=2, el_deg=45.0, az_deg=10.0)
    meta = DetectionMeta(sun_dir_px=f.sun_dir_px)
    d1 = BaselineDetector(PAIRS).detect(f.image, meta)
    d2 = BaselineDetector(PAIRS).detect(f.image.astype(np.float64) * 3.7e-3 + 0.2, meta)
    assert len(d1) == len(d2)
    np.testing.assert_allclose(d1.u_px, d2.u_px, atol=1e-3)
    np.testing.assert_allclose(d1.a_px, d2.a_px, atol=1e-3)


def test_featureless_noise_gives_no_craters():
    rng = np.random.default_rng(7)
    img = (2000 + rng.normal(0, 40, (256, 256))).astype(np.uint16)
    assert len(BaselineDetector(PAIRS).detect(img, DetectionMeta.from_sun_azimuth(0.3))) <= 1


@pytest.mark.parametrize("method", ["template", "pairs"])
def test_bad_image_is_input_error(method):
    det = BaselineDetector(DetectorConfig(method=method))
    with pytest.raises(InputError, match="image shape"):
        det.detect(np.zeros((4, 4, 4, 2)))
    with pytest.raises(InputError, match="image shape"):
        det.detect(np.zeros(100))


def test_unknown_method_names_the_field():
    with pytest.raises(ValueError, match="method"):
        DetectorConfig(method="hough")


def test_watershed_splits_touching_discs_not_crescents():
    cfg = DetectorConfig()
    yy, xx = np.mgrid[0:80, 0:120]
    two = (np.hypot(xx - 40, yy - 40) <= 15) | (np.hypot(xx - 68, yy - 40) <= 15)
    obj = extract_objects(two, cfg)
    assert len(obj) == 2
    np.testing.assert_allclose(np.sort(obj.centre[:, 0]), [40, 68], atol=1.5)
    crescent = (np.hypot(xx - 60, yy - 40) <= 25) & ~(np.hypot(xx - 70, yy - 40) <= 24)
    assert ndi.label(crescent)[1] == 1
    assert len(extract_objects(crescent, cfg)) == 1


def test_gradient_axis_of_a_tilted_ramp_pattern():
    # sinusoidal relief lit along 40 deg: the gradient axis is 40 deg (mod 180)
    yy, xx = np.mgrid[0:128, 0:128].astype(float)
    th = math.radians(40.0)
    img = np.sin((xx * math.cos(th) + yy * math.sin(th)) / 4.0)
    assert _angle_diff_deg(math.degrees(gradient_sun_axis(img)), 40.0) < 1.0


def test_fit_ellipse_exact():
    t = np.linspace(0.0, 2 * np.pi, 40, endpoint=False)
    pts, _ = ellipse_points(np.array([30.0]), np.array([-12.0]), np.array([9.0]), np.array([4.0]),
                            np.array([2.5]), t)
    u0, v0, a, b, ang = fit_ellipse(pts[0, :, 0], pts[0, :, 1])
    assert (u0, v0, a, b, ang) == pytest.approx((30.0, -12.0, 9.0, 4.0, 2.5), abs=1e-8)
    assert fit_ellipse(np.arange(4.0), np.arange(4.0)) is None


def test_gaussian_blur_matches_scipy_nearest():
    from lunarsim.nav.detector import gaussian_blur

    x = np.random.default_rng(3).random((97, 130), dtype=np.float32)
    for sigma in (0.6, 1.0, 3.9):
        ref = ndi.gaussian_filter(x, sigma, mode="nearest", truncate=3.0)
        np.testing.assert_allclose(gaussian_blur(x, sigma), ref, atol=1e-6)


def test_decimated_background_close_to_full_resolution_filter():
    """The block-mean / coarse-Gaussian / bilinear low-pass agrees with the exact sigma-16 filter
    (edges included: both replicate the edge pixels) far below the threshold offsets (0.04)."""
    from lunarsim.nav.detector import background

    f = make_frame(seed=7, size=(300, 364), noise=0.01)
    img = (f.image - f.image.min()) / np.ptp(f.image)
    ref = ndi.gaussian_filter(img.astype(np.float32), 16.0, mode="nearest", truncate=3.0)
    got = background(img, 16.0)
    assert got.shape == img.shape and got.dtype == np.float32
    assert np.abs(got - ref).max() < 2e-3
    ramp = np.add.outer(np.arange(300.0), 2.0 * np.arange(364.0)).astype(np.float32) / 1000.0
    inner = (slice(60, -60), slice(60, -60))  # a linear ramp passes unchanged away from the edges
    np.testing.assert_allclose(background(ramp, 16.0)[inner], ramp[inner], atol=1e-4)


def test_tile_interpolation_is_bilinear_between_tile_centres():
    from lunarsim.nav.detector import interpolate_tiles, tile_statistics

    img = np.zeros((200, 150), np.float32)
    mean, std, centres = tile_statistics(img, 64)
    assert mean.shape == (4, 3) and np.all(std == 0)
    cy, cx = centres
    vals = 0.3 * cy[:, None] - 0.2 * cx[None, :] + 1.0
    out = interpolate_tiles(vals, centres, img.shape)
    y, x = np.mgrid[0:200, 0:150].astype(np.float64)
    yc, xc = np.clip(y, cy[0], cy[-1]), np.clip(x, cx[0], cx[-1])  # clamped outside the centres
    np.testing.assert_allclose(out, 0.3 * yc - 0.2 * xc + 1.0, atol=1e-4)
