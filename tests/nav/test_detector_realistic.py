"""The default detector (shading template) on realistic renders (issue 11, item 6).

Frames from ``nav_render``: the default realistic terrain (mare 3.5 Gyr: degraded craters,
maturity albedo, roughness, boulders; highlands 3.9 Gyr) rendered with Hapke photometry and
the EMVA sensor, 256 px, 1000 m nadir, 1.4 m per pixel, terrain seed 3 (the detector was tuned
on other seeds: the confidence on frames 5-9 of the sweep frames of
``benchmarks/detect_sweep_frames.py``). Scored against the label table (the crests the
terrain shows), labels >= 10 px. Measured with the defaults (11-feature confidence,
``min_confidence`` 0.6); in brackets every candidate kept (``min_confidence`` 0) and the
pairing method:

* mare, Sun 20 deg: strict DR 0.35, FDR 0.30, quality 0.31 (all candidates 0.35 / 0.32 /
  0.30; pairs quality 0.09);
* mare, Sun 65 deg: strict DR 0.31, FDR 0.28, quality 0.28 (all candidates 0.32 / 0.49 /
  0.25; pairs quality 0.03): the operating point removes 27 of 99 detections, 20 false
  ones (33 -> 13), 6 on don't-care labels and 1 true one (35 -> 34);
* highlands, Sun 30 / 15 deg: strict DR 0.16 / 0.17, FDR 0.60 / 0.65 (the operating point
  changes neither: the false detections there are confident);
* centre offset along the Sun axis, median over the four frames: -0.01 px (+0.16 px with no
  crest correction);
* confidence AUC over all candidates of the four frames, craters vs detections matching no
  crater (lenient): 0.74; true vs false at the strict setting: 0.75. (The 7-feature
  confidence, fitted on renders like these, gave 0.81 / 0.78 here, but 0.69 on the held-out
  sweep frames, where the 11-feature one gives 0.84.)

Each test reuses the module's frames (rendered once into pytest's cache, ~30 s; then ~0.1 s).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from nav_render import Condition, cached_frame  # noqa: E402

from lunarsim.nav.config import DetectorConfig, NavConfig  # noqa: E402
from lunarsim.nav.detections import DetectionMeta  # noqa: E402
from lunarsim.nav.detector import BaselineDetector  # noqa: E402
from lunarsim.nav.scoring import score_frame, summarise  # noqa: E402

SEED = 3
MARE20 = Condition("mare", 20.0, size_px=256, fov_deg=20.0)
MARE65 = Condition("mare", 65.0, size_px=256, fov_deg=20.0)
HIGH30 = Condition("highlands", 30.0, size_px=256, fov_deg=20.0)
HIGH15 = Condition("highlands", 15.0, size_px=256, fov_deg=20.0)
NAV = NavConfig()


@pytest.fixture(scope="module")
def frames(request, tmp_path_factory):
    # rendered once per checkout (pytest's cache directory; ~30 s), then read back (~0.1 s)
    store = getattr(request.config, "cache", None)  # None under -p no:cacheprovider
    cache = str(store.mkdir("nav_render_frames") if store else tmp_path_factory.mktemp("frames"))
    return {c: cached_frame(c, SEED, cache) for c in (MARE20, MARE65, HIGH30, HIGH15)}


def _score(frame, cfg: DetectorConfig, setting: str):
    d = BaselineDetector(cfg).detect(frame.dn, frame.meta())
    return d, score_frame(d, frame.labels, setting=setting, config=NAV)


def _sun_offsets(frame, cfg: DetectorConfig) -> np.ndarray:
    """Detected minus labelled centre along the Sun direction [px], lenient matches."""
    d, s = _score(frame, cfg, "lenient")
    tp = np.flatnonzero(s.det_status == 1)
    lab = s.det_label[tp]
    du, dv = d.u_px[tp] - frame.labels["u_px"][lab], d.v_px[tp] - frame.labels["v_px"][lab]
    return du * frame.sun_dir_px[0] + dv * frame.sun_dir_px[1]


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a random positive scores above a random negative), ties half."""
    gt = (pos[:, None] > neg[None, :]).mean()
    eq = (pos[:, None] == neg[None, :]).mean()
    return float(gt + 0.5 * eq)


def test_default_method_is_the_template():
    assert DetectorConfig().method == "template"
    assert NavConfig().detector.method == "template"


@pytest.mark.parametrize("cond, min_dr, min_quality", [(MARE20, 0.30, 0.26), (MARE65, 0.26, 0.23)])
def test_strict_rates_on_realistic_mare(frames, cond, min_dr, min_quality):
    f = frames[cond]
    assert int((f.labels["visible"] & (f.labels["diameter_px"] >= NAV.min_diameter_px)).sum()) >= 60
    _, s = _score(f, DetectorConfig(), "strict")
    m = summarise([s], NAV)
    assert m["detection_rate"] >= min_dr, m
    assert m["quality"] >= min_quality, m


def test_centre_bias_along_sun_is_corrected(frames):
    offs = np.concatenate([_sun_offsets(f, DetectorConfig()) for f in frames.values()])
    assert offs.size >= 60
    assert abs(np.median(offs)) <= 0.1
    # the crest correction is what removes it: without it the centres lean to the lit wall
    raw = np.concatenate([_sun_offsets(f, DetectorConfig(centre_shift_gain=0.0)) for f in frames.values()])
    assert np.median(raw) >= 0.1


def test_confidence_separates_craters_from_relief_dips(frames):
    every = DetectorConfig(min_confidence=0.0)  # the ranking of all candidates
    pos, neg, spos, sneg = [], [], [], []
    for f in frames.values():
        d, s = _score(f, every, "lenient")
        pos.append(d.confidence[s.det_status == 1])
        neg.append(d.confidence[s.det_status == 0])  # matches no crater at all
        d, s = _score(f, every, "strict")
        spos.append(d.confidence[s.det_status == 1])
        sneg.append(d.confidence[s.det_status == 0])
    pos, neg = np.concatenate(pos), np.concatenate(neg)
    assert pos.size >= 50 and neg.size >= 15
    assert _auc(pos, neg) >= 0.70
    assert _auc(np.concatenate(spos), np.concatenate(sneg)) >= 0.70
    assert np.all((pos > 0) & (pos < 1))


def test_default_operating_point_cuts_false_detections_under_a_high_sun(frames):
    # mare, Sun 65 deg: half the detections of all candidates are false at the strict setting
    f = frames[MARE65]
    _, s_all = _score(f, DetectorConfig(min_confidence=0.0), "strict")
    _, s_def = _score(f, DetectorConfig(), "strict")
    m_all, m_def = summarise([s_all], NAV), summarise([s_def], NAV)
    assert m_all["false_detection_rate"] >= 0.42, m_all
    assert m_def["false_detection_rate"] <= 0.36, m_def
    assert m_def["detection_rate"] >= m_all["detection_rate"] - 0.03
    assert m_def["quality"] > m_all["quality"]


def test_featureless_noise_gets_low_confidence():
    rng = np.random.default_rng(7)
    img = (2000 + rng.normal(0, 40, (256, 256))).astype(np.uint16)
    d = BaselineDetector(DetectorConfig(min_confidence=0.0)).detect(img, DetectionMeta.from_sun_azimuth(0.3))
    assert np.all(d.confidence < 0.5), np.sort(d.confidence)[-5:]
    assert len(BaselineDetector().detect(img, DetectionMeta.from_sun_azimuth(0.3))) == 0


def test_template_is_invariant_to_dn_gain(frames):
    # radiance or DN, any gain (log_zero = "dark": an offset is not removed)
    f = frames[MARE20]
    d1 = BaselineDetector().detect(f.dn, f.meta())
    d2 = BaselineDetector().detect(f.dn.astype(np.float64) * 3.7e-3, f.meta())
    assert len(d1) == len(d2)
    np.testing.assert_allclose(d1.u_px, d2.u_px, atol=1e-2)
    np.testing.assert_allclose(d1.a_px, d2.a_px, atol=1e-2)


def test_sun_side_is_recovered_without_meta(frames):
    # no Sun direction given: craters respond to the right sign of the estimated axis
    for f in frames.values():
        det = BaselineDetector()
        det.detect(f.dn)
        assert det.last.sun_estimated
        assert float(np.dot(det.last.sun_dir_px, f.sun_dir_px)) >= np.cos(np.radians(20.0))
