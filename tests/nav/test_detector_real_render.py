"""Issue 7 requirement on the real pipeline: terrain -> Mitsuba render -> EMVA sensor -> labels.

Scene: fresh craters (no degradation) from a power-law SFD, 12-120 m across (about 6-57 px at
2.1 m per pixel), smooth mare relief (0.7 deg median slope at 17 m), a uniform mare albedo (no
small-scale texture), nadir camera 256 x 256 px (30 deg FOV) at 1000 m, 4 spp, finite sun.
The detector gets what a flight system knows: the sun direction in the image from the
camera-frame sun vector, and the intrinsics. Scored at the strict setting against the real
label table, craters >= 10 px; four terrain seeds pooled per sun elevation (30, 45, 60 deg).

The pairing method (``nav.detector.method = pairs``, the baseline of issue 7) is the one held
to these numbers; the default shading template is scored on the realistic default terrain in
``test_detector_realistic.py`` (on this smooth fresh scene it finds the craters, 10 of 14 at
the strict setting per frame, but also ~75 small relief dips per frame).

Known limitation of the pairing method (not asserted here): with the default 5 % small-scale albedo texture the
baseline's detection rate under a 60 deg sun falls to ~0.5-0.7 (the sun-facing wall brightens
by only ~10 %, as much as the texture varies).
"""

from __future__ import annotations

import numpy as np
import pytest

from lunarsim.config import load_scenario
from lunarsim.nav.detections import DetectionMeta, sun_direction_in_image
from lunarsim.nav.detector import BaselineDetector
from lunarsim.nav.scoring import score_frame

SCENE = [
    "terrain.craters.degradation=false", "terrain.craters.sfd=power_law", "terrain.craters.power_law_c=0.02",
    "terrain.craters.power_law_k=-2.0", "terrain.craters.d_min_m=12", "terrain.craters.d_max_m=120",
    "terrain.boulders.enabled=false", "terrain.relief.preset=custom", "terrain.relief.hurst=0.76",
    "terrain.relief.median_slope_deg=0.7", "render.photometry.albedo_map.detail_amplitude=0",
    "camera.width_px=256", "camera.height_px=256", "camera.fov_deg=30", "render.spp=4",
    "illumination.sun_azimuth_deg=110", "nav.detector.method=pairs",
]  # fmt: skip


def _frame(seed: int, elevation_deg: float):
    from lunarsim.render.camera import Pose
    from lunarsim.render.renderer import Renderer
    from lunarsim.render.sensor import Sensor, target_dn
    from lunarsim.terrain import World

    sc = load_scenario(None, [*SCENE, f"seed={seed}", f"illumination.sun_elevation_deg={elevation_deg}"])
    world = World(sc.terrain, sc.seed)
    patch = world.patch((0.0, 0.0), 640.0, 1.0)
    r = Renderer(sc, patch, catalog=world.patch_catalog(patch))
    pose = Pose.look_at([0.0, 0.0, 1000.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    fr = r.render_frame(pose, frame=0)
    # the real sensor, exposed so that the 99th percentile sits at the auto-exposure target
    sensor, cfg = Sensor.from_camera(sc.camera, seed=sc.seed), sc.camera.sensor
    level = np.percentile(cfg.gain_dn_per_e * sensor.eta * sensor.photons(fr.radiance, cfg.exposure_s), 99)
    exposure = cfg.exposure_s * (target_dn(cfg) - cfg.black_level_dn) / level
    dn = sensor.capture(fr.radiance, frame_index=0, exposure_s=exposure).dn
    cam = r.camera
    sun_cam = pose.site_from_cam.inv().apply(r.sun.direction_site)
    meta = DetectionMeta(sun_dir_px=sun_direction_in_image(sun_cam, cam.fx, cam.fy, cam.cx, cam.cy),
                         fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, exposure_s=exposure)
    return dn, meta, fr.labels, sc.nav


@pytest.mark.slow
@pytest.mark.parametrize("elevation_deg", [30.0, 45.0, 60.0])
def test_baseline_detector_on_real_renders(elevation_deg):
    tp = fp = fn = 0
    for seed in range(4):  # pooled: ~50 craters per elevation, so the rates mean something
        dn, meta, labels, nav = _frame(seed, elevation_deg)
        assert dn.dtype == np.uint16
        s = score_frame(BaselineDetector(nav.detector).detect(dn, meta), labels, setting="strict", config=nav)
        assert s.tp + s.fn >= 8, s.row()  # enough visible craters >= 10 px to mean something
        tp, fp, fn = tp + s.tp, fp + s.fp, fn + s.fn
    assert tp / (tp + fn) >= 0.8, (tp, fp, fn)
    assert fp / (tp + fp) <= 0.1, (tp, fp, fn)
