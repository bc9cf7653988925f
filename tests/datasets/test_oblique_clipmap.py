"""Oblique and near-horizon frames of the producer: frustum-fitted clipmaps (issue 11 item 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.config import load_scenario
from lunarsim.datasets import open as open_dataset
from lunarsim.datasets.demo import DEMO_SCENARIO
from lunarsim.datasets.writer import generate
from lunarsim.frames import MOON
from lunarsim.render.camera import Camera

SETS = ["trajectory.images.start_s=706", "trajectory.images.count=1", "camera.width_px=40", "camera.height_px=40",
        "render.spp=1", "output.layers=[range]", "terrain.craters.d_min_m=20"]  # fmt: skip


@pytest.mark.parametrize("off_nadir_deg", [60, 80])
def test_oblique_frame_sees_terrain_in_every_pixel_below_the_horizon(tmp_path, off_nadir_deg):
    # 60 deg: the whole image is below the horizon; 80 deg (50 deg field): its top quarter is
    # sky. Every pixel whose ray dips more than 1.5 deg below the horizon sees terrain (no
    # patch edge, no black gap between levels), the sky stays empty, and the frame gets a
    # clipmap of several levels.
    sc = load_scenario(DEMO_SCENARIO, [*SETS, f"trajectory.attitude.off_nadir_deg={off_nadir_deg}"])
    generate(sc, tmp_path / "d", workers=1, progress=False)
    fr = open_dataset(tmp_path / "d")[0]
    rec = fr.record
    assert rec["patch_levels"] >= 3
    cam = Camera.from_config(sc.camera)
    q = [rec[f"q_mid_pf_from_cam_{c}"] for c in "xyzw"]
    pos = np.array([rec[f"position_mid_pf_m_{c}"] for c in "xyz"])
    d = Rotation.from_quat(q).apply(cam.unproject(cam.pixel_centers()))
    up = pos / np.linalg.norm(pos)
    dip = np.degrees(-np.arcsin(d @ up)).reshape(cam.height, cam.width)
    horizon = math.degrees(math.acos(MOON.radius_m / np.linalg.norm(pos)))
    seen = np.isfinite(fr.layers["range"])
    below = dip > horizon + 1.5
    assert below.sum() >= 0.5 * below.size
    assert seen[below].all(), f"{np.count_nonzero(below & ~seen)} pixels below the horizon see no terrain"
    if off_nadir_deg == 80:
        sky = dip < horizon - 1.5
        assert sky.any() and not seen[sky].any()


def test_oblique_frames_share_a_clipmap_and_do_not_depend_on_the_order_they_are_made():
    # Consecutive 60 deg frames reuse one frustum-fitted clipmap (built for the first, grown
    # to hold the next); frame 2 made after frames 0 and 1 has the bytes of frame 2 made alone.
    from lunarsim.datasets.cache import TerrainCache
    from lunarsim.datasets.sequence import SequenceProducer

    sets = [s for s in SETS if not s.startswith("trajectory.images.count")]
    sc = load_scenario(DEMO_SCENARIO, [*sets, "trajectory.images.count=3", "trajectory.attitude.off_nadir_deg=60",
                                       "output.layers=[range,normal]"])
    seq = SequenceProducer(cache=TerrainCache(0))
    ctx = seq.prepare(sc)
    made = [seq.produce(ctx, sc, k) for k in range(3)]
    assert len({m.record["patch"] for m in made}) == 1
    alone = SequenceProducer(cache=TerrainCache(0))
    late = alone.produce(alone.prepare(sc), sc, 2)
    np.testing.assert_array_equal(made[2].image, late.image)
    for name in ("range", "normal"):
        np.testing.assert_array_equal(made[2].layers[name], late.layers[name])
