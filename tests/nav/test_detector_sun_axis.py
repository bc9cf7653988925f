"""The Sun estimate when the image gradient axis is not the shading axis (issue 11, item 6).

An oblique view foreshortens the relief along the view direction and steepens its gradients
there, so the gradient axis (``gradient_sun_axis``) leans to the foreshortened image axis
(sw_viewing_angle5 at 60 deg off nadir: 39-52 deg from the Sun direction, the estimate then
flipped: strict DR 0.05, FDR 0.93, against 0.34 / 0.58 with the pairs axis). Synthetic frame:
12 crater-like pairs, the shaded half towards the Sun at 20 deg, on fine stripes whose
gradient lies along +v (90 deg) and dominates the gradient energy while staying below the
shade / lit thresholds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunarsim.nav.config import DetectorConfig
from lunarsim.nav.detector import (
    BaselineDetector,
    axis_difference_deg,
    gradient_sun_axis,
    normalise_image,
)

SUN_DEG = 20.0


def _frame(stripes: float) -> np.ndarray:
    s = np.array([math.cos(math.radians(SUN_DEG)), math.sin(math.radians(SUN_DEG))])
    rng = np.random.default_rng(1)
    n = 256
    v, u = np.mgrid[0:n, 0:n].astype(float)
    img = 0.5 + stripes * np.cos(2.0 * np.pi * v / 6.0)
    for _ in range(12):
        c = rng.uniform(30.0, 226.0, 2)
        for side, amp in ((1.0, -0.4), (-1.0, 0.4)):  # shaded towards the Sun, lit away from it
            p = c + side * 3.0 * s
            img[(u - p[0]) ** 2 + (v - p[1]) ** 2 <= 9.0] += amp
    return (1000.0 + 2000.0 * img + rng.normal(0.0, 2.0, img.shape)).astype(np.uint16)


def _estimate_deg(img: np.ndarray, cfg: DetectorConfig) -> float:
    det = BaselineDetector(cfg)
    det.detect(img)
    assert det.last.sun_estimated
    return math.degrees(math.atan2(det.last.sun_dir_px[1], det.last.sun_dir_px[0]))


def test_sun_axis_falls_back_to_pairs_when_the_gradient_axis_disagrees():
    img = _frame(stripes=0.035)
    cfg = DetectorConfig()
    g = math.degrees(gradient_sun_axis(normalise_image(img, cfg)))
    assert axis_difference_deg(math.radians(g), math.radians(SUN_DEG)) > 45.0  # the stripes win the gradient
    assert abs(_estimate_deg(img, cfg) - SUN_DEG) <= 10.0
    # without the fallback the estimate follows the stripes
    off = _estimate_deg(img, DetectorConfig(sun_axis_max_disagreement_deg=90.0))
    assert axis_difference_deg(math.radians(off), math.radians(SUN_DEG)) > 45.0


def test_sun_axis_keeps_the_gradient_axis_when_both_agree():
    img = _frame(stripes=0.0)
    cfg = DetectorConfig()
    g = math.degrees(gradient_sun_axis(normalise_image(img, cfg)))
    assert _estimate_deg(img, cfg) == pytest.approx(g, abs=1e-9)
    assert abs(g - SUN_DEG) <= 10.0


def test_axis_difference():
    assert axis_difference_deg(math.radians(10.0), math.radians(190.0)) == pytest.approx(0.0, abs=1e-9)
    assert axis_difference_deg(math.radians(-80.0), math.radians(80.0)) == pytest.approx(20.0)
    assert axis_difference_deg(0.0, math.radians(90.0)) == pytest.approx(90.0)
