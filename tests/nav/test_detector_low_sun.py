"""Centre of craters detected under a grazing Sun (issue 11, item 6): the low-Sun correction.

Frames from ``nav_render``: the default mare (3.5 Gyr, degraded craters), Sun 2 deg, 256 px
nadir at 1000 m (20 deg FOV, 1.4 m per pixel), terrain seeds 3 and 4 (the correction table
``DetectorConfig.centre_bias_per_radius`` was fitted on other frames: the tuning frames 5-9 of
the sweep frames of ``benchmarks/detect_sweep_frames.py``). The cast shadow of the sun-side rim
fills most of each bowl and the matched filter centres on its edge on the far floor.

Measured (lenient matches, median offset along the Sun axis / detected radius; 16 + 17
matches): without the correction -0.219 / -0.227 r (towards the anti-sun side), with it
-0.080 / -0.088 r; seed 6 (not used here): -0.200 -> -0.061 r. Rendering ~25 s CPU once
per checkout (pytest's cache), then ~1 s.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from nav_render import Condition, cached_frame  # noqa: E402

from lunarsim.nav.config import DetectorConfig, NavConfig  # noqa: E402
from lunarsim.nav.detections import DetectionMeta  # noqa: E402
from lunarsim.nav.detector import BaselineDetector, centre_bias_per_radius  # noqa: E402
from lunarsim.nav.scoring import score_frame  # noqa: E402

SUN_EL_DEG = 2.0
MARE2 = Condition("mare", SUN_EL_DEG, size_px=256, fov_deg=20.0)
SEEDS = (3, 4)
NAV = NavConfig()


@pytest.fixture(scope="module")
def frames(request, tmp_path_factory):
    store = getattr(request.config, "cache", None)  # None under -p no:cacheprovider
    cache = str(store.mkdir("nav_render_frames") if store else tmp_path_factory.mktemp("frames"))
    return [cached_frame(MARE2, s, cache) for s in SEEDS]


def _offsets_per_radius(frame, cfg: DetectorConfig, elevation_rad: float | None) -> np.ndarray:
    """Detected minus labelled centre along the Sun direction / detected radius, lenient matches."""
    meta = DetectionMeta(sun_dir_px=frame.sun_dir_px, sun_elevation_rad=elevation_rad)
    d = BaselineDetector(cfg).detect(frame.dn, meta)
    s = score_frame(d, frame.labels, setting="lenient", config=NAV)
    tp = np.flatnonzero(s.det_status == 1)
    lab = s.det_label[tp]
    du, dv = d.u_px[tp] - frame.labels["u_px"][lab], d.v_px[tp] - frame.labels["v_px"][lab]
    return (du * frame.sun_dir_px[0] + dv * frame.sun_dir_px[1]) / d.a_px[tp]


def test_low_sun_centre_bias_is_corrected(frames):
    el = math.radians(SUN_EL_DEG)
    fixed = np.concatenate([_offsets_per_radius(f, DetectorConfig(), el) for f in frames])
    assert fixed.size >= 25
    assert abs(np.median(fixed)) <= 0.13, np.median(fixed)
    # without the table (or without the elevation) the centres sit ~0.2 r towards the anti-sun side
    raw = np.concatenate([_offsets_per_radius(f, DetectorConfig(centre_bias_per_radius=()), el) for f in frames])
    assert np.median(raw) <= -0.16, np.median(raw)
    unknown = np.concatenate([_offsets_per_radius(f, DetectorConfig(), None) for f in frames])
    assert np.median(unknown) == pytest.approx(np.median(raw), abs=1e-9)


def test_centre_bias_table_interpolates_and_validates():
    cfg = DetectorConfig(centre_bias_per_radius=((2.0, 0.2), (10.0, 0.0)))
    assert centre_bias_per_radius(math.radians(6.0), cfg) == pytest.approx(0.1)
    assert centre_bias_per_radius(math.radians(0.5), cfg) == pytest.approx(0.2)  # end values beyond
    assert centre_bias_per_radius(math.radians(40.0), cfg) == 0.0
    assert centre_bias_per_radius(None, cfg) == 0.0
    with pytest.raises(ValueError, match="centre_bias_per_radius"):
        DetectorConfig(centre_bias_per_radius=((10.0, 0.1), (2.0, 0.0)))
    with pytest.raises(ValueError, match="centre_bias_per_radius"):
        DetectorConfig(centre_bias_per_radius=((2.0, 0.9),))


def test_frame_meta_gives_the_sun_elevation_at_the_footprint():
    from scipy.spatial.transform import Rotation

    from lunarsim.config import load_scenario
    from lunarsim.nav.evaluate import frame_meta

    # footprint on the +x axis of the Moon, camera looking straight down (its +z along -x),
    # Sun 30 deg above the horizon towards +y
    el = math.radians(30.0)
    rot = Rotation.from_matrix(np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]))
    sun_pf = np.array([math.sin(el), math.cos(el), 0.0])
    sun_cam = rot.inv().apply(sun_pf)
    rec = {f"sun_dir_cam_{a}": x for a, x in zip("xyz", sun_cam, strict=True)}
    rec |= {f"q_mid_pf_from_cam_{a}": x for a, x in zip("xyzw", rot.as_quat(), strict=True)}
    rec |= {f"footprint_center_pf_m_{a}": x for a, x in zip("xyz", (1737.4e3, 0.0, 0.0), strict=True)}
    sc = load_scenario(None, [])
    meta = frame_meta(rec, sc)
    assert meta.sun_elevation_rad == pytest.approx(el, abs=1e-12)
    assert meta.sun_dir_px == pytest.approx((1.0, 0.0), abs=1e-12)  # +y of the Moon is +x of the camera
    # without the attitude the elevation is unknown (and the detector leaves the centre as it is)
    meta = frame_meta({k: v for k, v in rec.items() if not k.startswith("q_mid")}, sc)
    assert meta.sun_elevation_rad is None and meta.sun_dir_px is not None
