"""The template detector's operating point and its albedo-aware confidence (issue 11, item 6).

No renders: known-answer frames. On a flat, noisy surface with bright albedo spots (the
haloes and rays of small young craters, which dominate orbit frames) there is no relief, so
every detection is false; the antisymmetric shading template responds beside a symmetric
spot, and the confidence must say it is not a crater (the 7-feature model gave these 1.00).
"""

from __future__ import annotations

import numpy as np
import pytest

from lunarsim.nav.config import DetectorConfig, NavConfig
from lunarsim.nav.detections import DetectionMeta
from lunarsim.nav.detector import BaselineDetector, lobe_means, operating_point


def _albedo_spots(seed: int = 5, n: int = 256, amplitude: float = 0.8) -> np.ndarray:
    """Flat ground (no relief, so no shading) with 10 bright Gaussian albedo spots, 3-6 px."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n]
    albedo = np.ones((n, n))
    for x, y in rng.uniform(30, n - 30, (10, 2)):
        s = rng.uniform(3.0, 6.0)
        albedo *= 1.0 + amplitude * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2.0 * s * s))
    return np.clip(1500.0 * albedo + rng.normal(0.0, 15.0, (n, n)), 0, 4095).astype(np.uint16)


def test_albedo_spots_are_not_craters():
    img = _albedo_spots()
    meta = DetectionMeta.from_sun_azimuth(0.3)
    every = BaselineDetector(DetectorConfig(min_confidence=0.0, keep_rule="threshold")).detect(img, meta)
    assert len(every) >= 5  # the template does respond beside the spots
    assert np.max(every.confidence) < DetectorConfig().min_confidence, np.sort(every.confidence)[-5:]
    assert len(BaselineDetector().detect(img, meta)) == 0
    # the earlier 7-feature confidence (no lobe features) called them certain craters
    old = (-4.761, 2.593, 0.9874, -2.227, 2.106, -0.3683, 0.9537, -1.175)
    d_old = BaselineDetector(DetectorConfig(confidence_weights=old)).detect(img, meta)
    assert np.median(d_old.confidence) > 0.9


def test_lobes_of_a_shaded_dip_are_odd_and_of_a_spot_even():
    n = 128
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    sun = np.array([1.0, 0.0])
    r = 12.0
    inside = (xx - 64) ** 2 + (yy - 64) ** 2 < r * r
    dip = np.where(inside, -0.3 * (xx - 64) / r, 0.0)  # log image: far (-u) wall lit, sun side dark
    spot = np.where(inside, 0.3, 0.0)
    for img, odd_big in ((dip, True), (spot, False)):
        lob = lobe_means(img.astype(np.float32), np.array([64.0]), np.array([64.0]), np.array([r]), sun)
        if odd_big:
            assert lob.odd[0] > 0.1 and abs(lob.even[0]) < 0.01
        else:
            assert abs(lob.odd[0]) < 0.01 and lob.even[0] == pytest.approx(0.3, abs=1e-6)


def test_expected_f1_rule_known_answer():
    cfg = DetectorConfig(min_confidence=0.0, keep_rule="expected_f1")
    # 4 near-certain craters and 6 unlikely ones: S = 4 * 0.95 + 6 * 0.1 = 4.4;
    # F1(k) = 2 sum_k / (k + 4.4): k = 4 -> 7.6 / 8.4 = 0.905, k = 5 -> 7.8 / 9.4 = 0.830
    p = np.array([0.1, 0.95, 0.1, 0.95, 0.1, 0.1, 0.95, 0.1, 0.95, 0.1])
    np.testing.assert_array_equal(operating_point(p, cfg), p > 0.5)
    # a threshold only: min_confidence, and both together
    np.testing.assert_array_equal(operating_point(p, DetectorConfig(min_confidence=0.5, keep_rule="threshold")),
                                  p >= 0.5)
    assert not operating_point(p, DetectorConfig(min_confidence=0.99, keep_rule="expected_f1")).any()
    assert operating_point(np.zeros(0), cfg).size == 0


def test_stored_seven_feature_weights_keep_their_meaning():
    # resolved scenarios of earlier datasets store 8 weights: the lobe features get weight 0
    old = (-4.761, 2.593, 0.9874, -2.227, 2.106, -0.3683, 0.9537, -1.175)
    cfg = NavConfig.model_validate({"detector": {"confidence_weights": list(old)}}).detector
    assert cfg.confidence_weights == (*old, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="confidence_weights"):
        DetectorConfig(confidence_weights=(1.0, 2.0, 3.0))
