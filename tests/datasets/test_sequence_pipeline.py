"""The real producer (trajectory -> patch -> render -> sensor -> labels), end to end, tiny."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.cli import main
from lunarsim.config import load_scenario
from lunarsim.datasets import open as open_dataset
from lunarsim.datasets.demo import DEMO_SCENARIO
from lunarsim.datasets.sequence import SequenceProducer, border_pixels, ground_points
from lunarsim.datasets.writer import generate
from lunarsim.frames import MOON

TINY = [
    "camera.width_px=48", "camera.height_px=48", "render.spp=1", "trajectory.images.count=3",
    "output.layers=[radiance,range,depth,normal,position,incidence,emission,shadow,crater_id]", "output.patches.max_cells=129",
    "terrain.craters.d_min_m=20", "trajectory.sensors.imu.rate_hz=100",
]  # fmt: skip


@pytest.fixture(scope="module")
def tiny():
    return load_scenario(DEMO_SCENARIO, TINY)


def _hashes(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def test_ground_points_on_sphere_and_horizon_clip():
    R = MOON.radius_m
    o = np.array([R + 1000.0, 0.0, 0.0])
    d = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # nadir hit; horizontal ray misses
    p, hit = ground_points(o, d, R, 5000.0)
    np.testing.assert_allclose(p[0], [R, 0, 0])
    assert hit.tolist() == [True, False]
    assert np.linalg.norm(p[1]) == pytest.approx(R)  # clipped point projected onto the sphere
    assert border_pixels(10, 8, n=3).shape == (13, 2)


def test_schedule_resolution_follows_ground_pixel(tiny):
    plan = SequenceProducer()._plan(tiny)
    cfg = tiny.output.patches
    for f in plan["frames"]:
        spec = plan["patches"][f.patch]
        res = spec.resolution_m
        assert math.log2(res) == round(math.log2(res))  # power-of-two levels
        # at most resolution_factor x the ground pixel, unless coarsened to fit max_cells
        assert res <= f.ground_pixel_m * cfg.resolution_factor or spec.extent_m / (res / 2) + 1 > cfg.max_cells
        assert spec.extent_m >= 2 * f.footprint_radius_m * 0.999  # the patch covers the footprint


def test_generate_real_pipeline_is_frame_independent(tiny, tmp_path):
    full = generate(tiny, tmp_path / "full", workers=1, progress=False)
    assert full.n_frames == 3
    alone = generate(tiny, tmp_path / "alone", frames=(2, 3), workers=1, progress=False)
    assert alone.n_frames == 1
    h_full, h_alone = _hashes(tmp_path / "full"), _hashes(tmp_path / "alone")
    for name in ("frames/000002.png", "labels/000002.csv", "layers/000002_radiance.exr",
                 "layers/000002_crater_id.exr"):
        assert h_full[name] == h_alone[name], name
    ds = open_dataset(tmp_path / "full")
    fr = ds[1]
    assert fr.image.dtype == np.uint16 and fr.image.shape == (48, 48)
    rec = fr.record
    # Shutter close follows the trajectory: camera moved by v * exposure.
    def pos(name):
        return np.array([rec[f"position_{name}_pf_m_{a}"] for a in "xyz"])

    d = pos("close") - pos("open")
    v = np.array([rec[f"velocity_pf_m_s_{a}"] for a in "xyz"])
    np.testing.assert_allclose(d, v * rec["exposure_s"], rtol=0.05, atol=1e-3)
    # The poses table names all three poses; mid-exposure lies half-way (position and attitude).
    np.testing.assert_allclose(pos("mid"), 0.5 * (pos("open") + pos("close")), rtol=0, atol=1e-3)
    qs = {k: Rotation.from_quat([rec[f"q_{k}_pf_from_cam_{a}"] for a in "xyzw"]) for k in ("open", "mid", "close")}
    half = (qs["open"].inv() * qs["close"]).magnitude() / 2
    assert (qs["open"].inv() * qs["mid"]).magnitude() == pytest.approx(half, abs=1e-9)
    assert (qs["mid"].inv() * qs["close"]).magnitude() == pytest.approx(half, abs=1e-9)
    # Layer "position" + patch georeference = planet-fixed points at the range from the
    # mid-exposure camera (the ground truth's pose; the open pose is v * exposure / 2 away).
    p_site = fr.layers["position"]
    origin = np.array([rec[f"patch_origin_pf_m_{a}"] for a in "xyz"])
    q = np.array([rec[f"q_pf_from_site_{a}"] for a in "xyzw"])
    ok = np.isfinite(p_site[..., 0])
    p_pf = Rotation.from_quat(q).apply(p_site[ok].astype(np.float64)) + origin
    rng_from_pos = np.linalg.norm(p_pf - pos("mid"), axis=1)
    np.testing.assert_allclose(rng_from_pos, fr.layers["range"][ok], rtol=0, atol=0.02)
    # crater_id layer refers to rows of the frame's label table.
    ids = fr.layers["crater_id"]
    assert ids.max() <= len(fr.labels["crater_id"])
    for name in ("catalog", "imu", "star_tracker", "altimeter", "truth"):
        assert len(ds.table(name)[next(iter(ds.table(name)))]) > 0, name
    # Measurement tables span the generated frames (plus the margin), not the whole trajectory.
    one = open_dataset(tmp_path / "alone")
    t2, margin = one[0].record["t_s"], tiny.output.measurement_margin_s
    imu_t = np.asarray(one.table("imu")["t"], dtype=float)
    assert imu_t.min() >= t2 - margin - 0.011 and imu_t.max() <= t2 + tiny.max_exposure_s + margin + 1e-9


def test_demo_command_writes_dataset_and_contact_sheet(tmp_path, capsys):
    argv = ["demo", "-o", str(tmp_path / "demo"), "--workers", "1", "-q"]
    for s in TINY + ["trajectory.images.count=2"]:
        argv += ["--set", s]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "contact sheet" in out
    sheet = tmp_path / "demo" / "contact_sheet.png"
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["verify", str(tmp_path / "demo" / "dataset")]) == 0


@pytest.mark.slow
def test_real_pipeline_bytes_do_not_depend_on_workers_or_render_threads(tmp_path):
    # 8 frames = 2 tasks of 4: with 2 workers each renders with 1 drjit thread, with 1 worker
    # one process renders everything with all threads. Film accumulation must not depend on it.
    s = load_scenario(DEMO_SCENARIO, TINY + ["trajectory.images.count=8", "render.spp=4"])
    generate(s, tmp_path / "w1", workers=1, progress=False)
    generate(s, tmp_path / "w2", workers=2, progress=False)
    assert _hashes(tmp_path / "w1") == _hashes(tmp_path / "w2")


def test_schedule_refines_the_patch_all_the_way_down_a_descent():
    # The last metres of a powered descent: the ground pixel shrinks by orders of magnitude and
    # the patch must follow (a coarse patch that still "covers" the footprint is not reused).
    s = load_scenario(
        DEMO_SCENARIO,
        ["trajectory.images.start_s=780", "trajectory.images.count=70", "camera.width_px=64",
         "camera.height_px=64"],
    )  # fmt: skip
    plan = SequenceProducer()._plan(s)
    finest = 2.0 ** math.ceil(math.log2(s.output.patches.min_resolution_m))
    for f in plan["frames"]:
        res = plan["patches"][f.patch].resolution_m
        assert math.log2(res) == round(math.log2(res))
        assert res <= max(f.ground_pixel_m * s.output.patches.resolution_factor, finest)
    assert len(plan["patches"]) >= 3


def test_auto_exposure_meters_the_previous_frame(tmp_path):
    from lunarsim.render.sensor import target_dn

    s = load_scenario(DEMO_SCENARIO, TINY + ["camera.sensor.exposure_mode=auto", "trajectory.images.count=2",
                                             "trajectory.images.frame_rate_hz=10",
                                             "camera.sensor.auto_exposure.max_exposure_s=0.05"])  # fmt: skip
    generate(s, tmp_path / "ae", workers=1, progress=False)
    ds = open_dataset(tmp_path / "ae")
    cfg = s.camera.sensor
    assert ds[0].record["exposure_s"] == cfg.exposure_s  # frame 0: the configured exposure
    t1 = ds[1].record["exposure_s"]
    assert cfg.auto_exposure.min_exposure_s <= t1 <= cfg.auto_exposure.max_exposure_s
    assert t1 != cfg.exposure_s
    # 0.1 s later the scene is nearly the same: frame 1's percentile lands near the target.
    p = np.percentile(ds[1].image, cfg.auto_exposure.target_percentile) - cfg.black_level_dn
    assert p == pytest.approx(target_dn(cfg) - cfg.black_level_dn, rel=0.1)


def test_oblique_frame_gets_a_clipmap_to_the_horizon_at_the_frame_resolution(tmp_path):
    # The demo camera pointed at the site (attitude target) 48 deg off-nadir from 1.7 km: the
    # border's slant ranges differ by more than clipmap_range_ratio, so the frame gets nested
    # levels, fine at the boresight and out to everything the border sees. Before: one patch
    # covering the whole footprint, coarsened to fit max_cells (64 m cells for a 17 m pixel)
    # or, at full size, minutes of terrain.
    sets = ["trajectory.attitude.kind=target", "trajectory.images.start_s=714.3", "trajectory.images.count=1",
            "camera.width_px=48", "camera.height_px=48", "render.spp=1", "output.layers=[radiance,range]",
            "output.patches.max_cells=129", "terrain.craters.d_min_m=20"]
    sc = load_scenario(DEMO_SCENARIO, sets)
    generate(sc, tmp_path / "obl", workers=1, progress=False)
    fr = open_dataset(tmp_path / "obl")[0]
    rec, cfg = fr.record, sc.output.patches
    assert rec["patch_levels"] >= 2
    # the finest cell follows the boresight ground pixel, not the far edge of the footprint
    assert cfg.resolution_factor * rec["ground_pixel_m"] / 2 < rec["patch_resolution_m"]
    assert rec["patch_resolution_m"] <= cfg.resolution_factor * rec["ground_pixel_m"]
    # the coarsest level's window reaches past everything the border sees
    assert rec["patch_extent_m"] > rec["footprint_radius_m"]
    assert np.isfinite(fr.layers["range"]).all()  # terrain in every pixel: no patch edge in view


def test_demo_frames_are_exposed_without_saturation(tmp_path):
    # The demo meters its exposure (auto, 99.9th percentile at target_fraction of the range).
    # Before: a fixed 2 ms saturated 3 % of these pixels in every frame (blooming streaks).
    from lunarsim.render.sensor import target_dn

    s = load_scenario(DEMO_SCENARIO, TINY + ["camera.width_px=96", "camera.height_px=96", "trajectory.images.count=2"])
    cfg = s.camera.sensor
    assert cfg.exposure_mode == "auto"
    generate(s, tmp_path / "demo", workers=1, progress=False)
    im = open_dataset(tmp_path / "demo")[1].image  # frame 1: metered on frame 0
    assert np.count_nonzero(im >= cfg.saturation_dn) <= 1e-3 * im.size
    p = np.percentile(im, cfg.auto_exposure.target_percentile)
    assert 0.5 * target_dn(cfg) < p < cfg.saturation_dn  # well exposed, not dark
