"""Feature tracking (lunarsim.nav.tracking): the KLT baseline on known flows, scoring on a
known-answer geometry, track tables, epipolar rejection and ``lunarsim track`` end to end.

Nothing is rendered: images are shifted random textures, or a textured plane seen by a
pinhole camera (exact range layer), so every expected value is known analytically.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage as ndi

from lunarsim.errors import InputError
from lunarsim.frames import SiteFrame
from lunarsim.nav.tracking import (
    FrameGeometry,
    FrameTracks,
    KltTracker,
    MotionPrediction,
    Tracker,
    TrackerConfig,
    Tracks,
    detect_features,
    frame_geometry,
    run_tracker,
    score_tracks,
    summarise_scores,
    to_uint8,
)
from lunarsim.render.camera import Camera, Pose

sys.path.insert(0, str(Path(__file__).parent))

# ----------------------------------------------------------------------------- helpers


def texture(shape=(256, 256), seed=0, sigma=2.0):
    """A 12-bit-like random texture (smoothed white noise), float64."""
    g = ndi.gaussian_filter(np.random.default_rng(seed).normal(size=shape), sigma)
    return (g - g.min()) / np.ptp(g) * 3000.0 + 400.0


def shifted(img, du, dv):
    """``img`` moved by (du, dv) px (content at (u, v) goes to (u + du, v + dv))."""
    return ndi.shift(img, (dv, du), order=3, mode="nearest")


def common(a: FrameTracks, b: FrameTracks):
    _, ia, ib = np.intersect1d(a.track_id, b.track_id, return_indices=True)
    return a.uv_px[ia], b.uv_px[ib]


def nadir_pose(x_m: float, height_m: float) -> Pose:
    """Camera above (x, 0, height) looking straight down; image u along site +x."""
    return Pose.look_at([x_m, 0.0, height_m], [x_m, 0.0, 0.0], up=(0.0, 1.0, 0.0))


def plane_range(camera: Camera, pose: Pose) -> np.ndarray:
    """Exact range layer of the plane z = 0 (site frame)."""
    d = pose.site_from_cam.apply(camera.unproject(camera.pixel_centers()))
    r = -pose.position_site[2] / d[:, 2]
    return np.where(r > 0, r, np.nan).reshape(camera.height, camera.width).astype(np.float32)


CAM = Camera(fx=100.0, fy=100.0, cx=63.5, cy=47.5, width=128, height=96)


# ----------------------------------------------------------------------------- (a) known flow


def test_tracker_recovers_a_subpixel_translation_and_rejects_a_second_motion():
    base = texture()
    step = np.array([1.37, -0.62])  # background flow per frame (u, v) [px]
    # an independently moving patch, 3 px per frame across the background's epipolar lines
    # (RANSAC on a fundamental matrix sees only the motion across them)
    other = step + 3.0 * np.array([0.62, 1.37]) / np.hypot(0.62, 1.37)
    frames = []
    for k in range(5):
        img = shifted(base, *(k * step))
        img[60:150, 60:150] = shifted(base, *(k * other))[60:150, 60:150]
        frames.append(img.astype(np.uint16))
    results = {}
    for ransac in ("auto", "none"):
        tr = KltTracker(TrackerConfig(ransac=ransac, max_features=400))
        out = [tr.step(f, 0.1 * k) for k, f in enumerate(frames)]
        assert isinstance(tr, Tracker)
        a, b = common(out[0], out[4])
        results[ransac] = a, np.hypot(*(b - a - 4 * step).T)
    a, err = results["auto"]
    assert len(err) > 50
    # background tracks: sub-pixel accurate; none started inside the moving patch survives
    assert np.median(err) < 0.1
    interior = np.all((a > 60 + 10) & (a < 150 - 10), axis=1)
    assert not np.any(interior & (err > 1.0))
    near_edge = np.all((a > 60 - 12) & (a < 150 + 12), axis=1) & ~interior
    assert np.all(near_edge[err > 1.0])  # windows straddling both motions are ambiguous
    # the check can fail: without RANSAC tracks follow the moving patch (4 frames x 3 px off)
    a, err = results["none"]
    assert np.sum(np.all((a > 70) & (a < 140), axis=1) & (err > 5.0)) >= 3


def test_ids_are_stable_and_features_replenished():
    base = texture(seed=1)
    tr = KltTracker(TrackerConfig(max_features=200))
    f0 = tr.step(shifted(base, 0, 0), 0.0)
    f1 = tr.step(shifted(base, 30.0, 0), 1.0)  # a quarter of the image leaves the view
    assert len(np.unique(f1.track_id)) == len(f1)
    kept = np.intersect1d(f0.track_id, f1.track_id)
    assert 0 < len(kept) < len(f0)
    new = np.setdiff1d(f1.track_id, f0.track_id)
    assert len(new) > 0 and new.min() > f0.track_id.max()  # ids never reused
    a, b = common(f0, f1)
    assert np.median(np.abs(b[:, 0] - a[:, 0] - 30.0)) < 0.1


def test_anchored_templates_do_not_random_walk_in_noise():
    """Independent noise in every frame: frame-to-frame tracking (max_anchor_age = 1)
    random-walks (error ~ sqrt(frames)); anchored templates keep the first frame's reference
    (the relative re-anchoring test is not triggered by the noise)."""
    base = texture(seed=9)
    rng = np.random.default_rng(1)
    step = np.array([1.3, 0.7])
    frames = [shifted(base, *(k * step)) + rng.normal(0.0, 200.0, base.shape) for k in range(11)]
    err, reanchored = {}, {}
    for age in (10, 1):
        tr = KltTracker(TrackerConfig(max_anchor_age=age))
        out, n = [], 0
        for k, f in enumerate(frames):
            out.append(tr.step(f, float(k)))
            n += tr.last.reanchored if k < 10 else 0
        a, b = common(out[0], out[10])
        assert len(a) > 50
        err[age], reanchored[age] = np.median(np.hypot(*(b - a - 10 * step).T)), n
    assert err[10] < 0.75 * err[1]
    assert reanchored[10] < 0.05 * reanchored[1]


def test_a_scene_change_loses_the_tracks_without_failing():
    tr = KltTracker()
    f0 = tr.step(texture(seed=6), 0.0)
    f1 = tr.step(texture(seed=7), 1.0)  # another scene: every template fails
    assert len(np.intersect1d(f0.track_id, f1.track_id)) < 0.1 * len(f0)
    assert len(f1) > 0  # replenished


def test_features_are_spread_and_16_bit_images_normalised():
    img = texture(seed=2)
    img16 = (img * 16).astype(np.uint16)  # beyond 12 bits
    g = to_uint8(img16)
    assert g.dtype == np.uint8 and g.min() == 0 and g.max() == 255
    cfg = TrackerConfig(grid=4, border_px=12)
    uv, score = detect_features(g, 64, cfg)
    assert 0 < len(uv) <= 64 and np.all(np.diff(score) <= 0)
    cells = np.minimum((uv[:, 1] * 4 / 256).astype(int), 3) * 4 + np.minimum((uv[:, 0] * 4 / 256).astype(int), 3)
    assert np.bincount(cells, minlength=16).max() <= 4  # ceil(64 / 16) per bucket
    assert np.all((uv >= 12) & (uv <= 255 - 12))
    uv2, _ = detect_features(g, 64, cfg, avoid_px=uv[:5])
    d = np.hypot(*(uv2[:, None, :] - uv[None, :5, :]).transpose(2, 0, 1))
    assert d.min() >= cfg.min_distance_px - 1.0


@pytest.mark.parametrize("max_anchor_age", [10, 2])
def test_templates_follow_a_zoom_without_drift(max_anchor_age):
    """A 3 % zoom per frame (a descent): the anchor templates are warped by the tracks'
    homography before Kanade-Lucas, so 5 frames (16 % zoom) leave the tracks within 0.05 px
    (translation-only frame-to-frame tracking drifts ~0.07 px per frame here, 0.36 px after
    5); re-anchoring every 2 frames keeps that accuracy."""
    import cv2

    base = texture(seed=3).astype(np.float32)
    c = 127.5
    tr = KltTracker(TrackerConfig(max_anchor_age=max_anchor_age))
    out, reanchored = [], 0
    for k in range(6):
        s = 1.03**k
        a = np.array([[s, 0, (1 - s) * c], [0, s, (1 - s) * c]])
        out.append(tr.step(cv2.warpAffine(base, a, (256, 256), flags=cv2.INTER_CUBIC), float(k)))
        reanchored += tr.last.reanchored
    a0, a5 = common(out[0], out[5])
    assert len(a0) > 0.5 * len(out[0])
    err = np.hypot(*(a5 - ((a0 - c) * 1.03**5 + c)).T)
    assert np.median(err) < 0.05
    if max_anchor_age < 5:
        assert reanchored > 0


# ----------------------------------------------------------------------------- (b) scoring


def plane_geometry(n=3, dx=2.0, h=100.0):
    poses = [nadir_pose(dx * k, h) for k in range(n)]
    return [FrameGeometry(k, float(k), CAM, p, plane_range(CAM, p)) for k, p in enumerate(poses)]


def true_tracks(geom, uv0):
    """Exact reprojections of the terrain points seen at uv0 in frame 0."""
    x = geom[0].back_project(uv0, 0.05)
    rows = []
    for g in geom:
        uv = CAM.project(g.pose.cam_from_site(x))
        rows.append((g.frame, g.t_s, FrameTracks(np.arange(len(uv0)), uv)))
    return Tracks.from_frames(rows)


def test_scoring_exact_tracks_gives_zero_and_an_offset_gives_its_size():
    geom = plane_geometry()
    uv0 = np.array([[40.0, 30.0], [70.5, 50.25], [90.0, 60.0]])
    tr = true_tracks(geom, uv0)
    # the exact answer: 100 m below, 2 m per frame along u, fx = 100: 2 px per frame
    assert np.allclose(tr.u_px[tr.frame == 2] - tr.u_px[tr.frame == 0], -4.0, atol=1e-3)
    s = score_tracks(tr, geom)
    e = s.error_px[np.isfinite(s.error_px)]
    assert len(e) == 6 and np.all(e < 1e-3)  # float32 range, bilinear
    # track 1 off by 2 px in the last frame
    bad = (tr.frame == 2) & (tr.track_id == 1)
    tr.u_px[bad] += 1.2
    tr.v_px[bad] -= 1.6
    s = score_tracks(tr, geom)
    row = (s.tracks.frame == 2) & (s.tracks.track_id == 1)
    assert s.error_px[row] == pytest.approx(2.0, abs=1e-3)
    assert s.step_error_px[row] == pytest.approx(2.0, abs=1e-3)
    summ = summarise_scores(s)
    assert summ["frac_tracks_over_1px"] == pytest.approx(1 / 3)
    assert summ["alive_after_1"] == 1.0 and summ["alive_after_2"] == 1.0
    assert summ["median_track_length"] == 3.0
    assert summ["rms_px"] == pytest.approx(np.sqrt(4.0 / 6.0), rel=1e-3)


def test_scoring_drops_points_leaving_the_image_or_occluded_and_counts_deaths():
    geom = plane_geometry(n=3, dx=20.0)  # 20 px per frame
    uv0 = np.array([[10.0, 40.0], [100.0, 40.0]])
    tr = true_tracks(geom, uv0)
    s = score_tracks(tr, geom)
    # point 0 leaves the image (u = 10 - 20 < 0) in frame 1: no truth; point 1 is scored
    t0 = s.tracks.track_id == 0
    assert np.all(np.isnan(s.error_px[t0]))
    assert np.all(s.error_px[~t0 & (s.tracks.frame > 0)] < 1e-3)
    # an occluder: frame 2 sees something 10 m above the plane where point 1 projects
    r2 = geom[2].distance.copy()
    r2[:, 40:80] = r2[:, 40:80] - 10.0
    geom[2] = FrameGeometry(2, 2.0, CAM, geom[2].pose, r2)
    s = score_tracks(tr, geom)
    assert np.isnan(s.error_px[(s.tracks.track_id == 1) & (s.tracks.frame == 2)]).all()
    # a track that dies after one frame
    keep = ~((tr.track_id == 1) & (tr.frame == 2))
    short = Tracks(*(getattr(tr, k)[keep] for k in ("frame", "t_s", "track_id", "u_px", "v_px")))
    summ = summarise_scores(score_tracks(short, geom))
    assert summ["alive_after_1"] == 1.0 and summ["alive_after_2"] == 0.5


def test_a_frame_without_a_range_layer_is_named():
    frame = SimpleNamespace(layers={"radiance": np.zeros((2, 2))}, index=7,
                            dataset=SimpleNamespace(path=Path("/data/ds")), record={})
    with pytest.raises(InputError, match=r"frame 7 has no 'range' layer.*radiance.*output.layers"):
        frame_geometry(frame, CAM, None)


def test_depth_layer_scores_like_range():
    geom = plane_geometry()
    depth = []
    for g in geom:
        z = g.pose.cam_from_site(g.pose.position_site + g.pose.site_from_cam.apply(
            CAM.unproject(CAM.pixel_centers()) * g.distance.reshape(-1, 1)))[:, 2]
        depth.append(FrameGeometry(g.frame, g.t_s, CAM, g.pose, z.reshape(CAM.height, CAM.width), "depth"))
    tr = true_tracks(geom, np.array([[30.0, 20.0], [80.0, 70.0]]))
    s = score_tracks(tr, depth)
    assert np.nanmax(s.error_px) < 1e-3 and np.isfinite(s.error_px).sum() == 4


# ----------------------------------------------------------------------------- (c) CSV


def test_csv_round_trip(tmp_path):
    tr = Tracks(frame=[0, 0, 1], t_s=[0.0, 0.0, 0.5], track_id=[3, 4, 3], u_px=[1.25, -0.5, 2.0],
                v_px=[0.0, 7.125, 3.5])
    p = tr.write_csv(tmp_path / "tracks.csv")
    back = Tracks.read_csv(p)
    for k in ("frame", "t_s", "track_id", "u_px", "v_px"):
        assert np.array_equal(getattr(back, k), getattr(tr, k))
    assert back.in_frame(1).track_id.tolist() == [3]


@pytest.mark.parametrize("text, match", [
    ("frame,t_s,track_id,u_px\n0,0,1,2\n", r"column 'v_px' missing"),
    ("frame,t_s,track_id,u_px,v_px\n0,0,1,abc,2\n", r"line 2: u_px = 'abc': expected a finite pixel"),
    ("frame,t_s,track_id,u_px,v_px\n-1,0,1,2,2\n", r"line 2: frame = '-1': expected an integer frame index"),
    ("frame,t_s,track_id,u_px,v_px\n0,0,1.5,2,2\n", r"track_id = '1.5'"),
    ("frame,t_s,track_id,u_px,v_px\n0,0,1,nan,2\n", r"u_px = 'nan'"),
    ("frame,t_s,track_id,u_px,v_px\n0,0,1,2,2\n0,0,1,3,3\n", r"track_id 1 appears twice in frame 0"),
    ("frame,t_s,track_id,u_px,v_px\n0,0,1,2\n", r"line 2: 4 values for 5 columns"),
    ("", r"empty track file"),
])
def test_bad_csv_is_named(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        Tracks.read_csv(p)
    assert str(p) in str(e.value)


# ----------------------------------------------------------------------------- (d) epipolar


def test_epipolar_distance_and_prediction():
    p0, p1 = nadir_pose(0.0, 100.0), nadir_pose(2.0, 100.0)
    pred = MotionPrediction(CAM, p0, p1, plane_point_site=np.zeros(3))
    uv = np.array([[40.0, 30.0], [90.0, 60.0]])
    q = pred.predict(uv)
    assert np.allclose(q - uv, [[-2.0, 0.0], [-2.0, 0.0]], atol=1e-9)  # plane at 100 m, 2 m, fx 100
    # motion along u: epipolar lines are rows; distance = |dv|, any du
    assert np.allclose(pred.epipolar_distance(uv, q + [[-7.0, 0.0], [3.0, 0.0]]), 0.0, atol=1e-9)
    assert np.allclose(pred.epipolar_distance(uv, q + [[0.0, 2.5], [1.0, -4.0]]), [2.5, 4.0])
    # pure rotation: distance to the rotated point
    pr = MotionPrediction(CAM, p0, Pose(p0.site_from_cam, p0.position_site))
    assert np.allclose(pr.epipolar_distance(uv, uv + [3.0, 4.0]), 5.0)


def test_epipolar_gate_rejects_a_track_off_the_line():
    h, fx = 100.0, 200.0
    cam = Camera(fx=fx, fy=fx, cx=127.5, cy=127.5, width=256, height=256)
    p0, p1 = nadir_pose(0.0, h), nadir_pose(1.5, h)  # flow -3 px along u
    pred = MotionPrediction(cam, p0, p1, plane_point_site=np.zeros(3))
    base = texture(seed=4)
    img1 = shifted(base, -3.0, 0.0)
    img1[90:170, 90:170] = shifted(base, -3.0, 4.0)[90:170, 90:170]  # this patch also moves 4 px down
    lost = {}
    for use in (True, False):
        tr = KltTracker(TrackerConfig(ransac="none", max_features=300))
        f0 = tr.step(base, 0.0)
        f1 = tr.step(img1, 1.0, prediction=pred if use else None)
        a, b = common(f0, f1)
        lost[use] = (tr.last.lost_epipolar, np.sum(np.abs(b[:, 1] - a[:, 1]) > 2.0))
    assert lost[True][0] >= 3 and lost[True][1] == 0  # the gate removed every off-line track
    assert lost[False][1] >= 3  # without it they survive (the test can fail)


def test_prediction_is_the_initial_guess_beyond_the_pyramid_capture_range():
    base = texture((320, 480), seed=10)
    img1 = shifted(base, 110.0, 0.0)
    pred = MotionPrediction(homography=np.array([[1.0, 0.0, 110.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    found = {}
    for use in (True, False):
        tr = KltTracker()
        a, b = common(tr.step(base, 0.0), tr.step(img1, 1.0, prediction=pred if use else None))
        found[use] = int(np.sum(np.hypot(*(b - a - [110.0, 0.0]).T) < 0.1))
    assert found[True] > 30
    assert found[False] < 0.2 * found[True]


# ----------------------------------------------------------------------------- drivers, CLI


class ShiftTracker:
    """A user's tracker: reports fixed points moved by a known flow (for run_tracker)."""

    def __init__(self, flow):
        self.flow, self.k = np.asarray(flow), 0

    def step(self, image, t, *, prediction=None):
        uv = np.array([[40.0, 30.0], [70.0, 50.0]]) + self.k * self.flow
        self.k += 1
        return FrameTracks(np.array([5, 9]), uv)


def test_a_users_tracker_is_driven_and_scored_the_same_way():
    geom = plane_geometry()
    user = ShiftTracker([-2.0, 0.0])
    assert isinstance(user, Tracker)
    tracks, times = run_tracker(user, ((g.frame, g.t_s, np.zeros((96, 128))) for g in geom))
    assert sorted(times) == [0, 1, 2] and len(tracks) == 6
    s = score_tracks(tracks, geom, time_per_frame_s=times)
    assert np.nanmax(s.error_px) < 1e-3
    assert np.isfinite(summarise_scores(s)["ms_per_frame"])


SITE = SiteFrame.at_latlon(0.0, 0.0)


class PlaneProducer:
    """Three frames of a textured plane (site z = 0) seen from a nadir camera 200 m above,
    moving 3 m east per frame, with an exact range layer and the pose columns of a dataset."""

    version = "plane-1"
    uses_renderer = False

    def n_frames(self, scenario) -> int:
        return 3

    def prepare(self, scenario):
        return {}

    def produce(self, context, scenario, index: int):
        from lunarsim.datasets.producer import FrameOutput

        cam = Camera.from_config(scenario.camera)
        pose = nadir_pose(3.0 * index, 200.0)
        d = pose.site_from_cam.apply(cam.unproject(cam.pixel_centers()))
        r = -pose.position_site[2] / d[:, 2]
        pts = pose.position_site + r[:, None] * d
        tex = texture((400, 400), seed=5)  # 0.5 m texels, x, y in [-100, 100) m
        img = ndi.map_coordinates(tex, [pts[:, 1] * 2 + 200, pts[:, 0] * 2 + 200], order=3, mode="nearest")
        rec = {"t_s": float(index), "exposure_s": 1e-3,
               "position_mid_pf_m": pose.position_pf(SITE), "q_mid_pf_from_cam": pose.pf_from_cam(SITE).as_quat(),
               "patch_origin_pf_m": SITE.origin_pf, "q_pf_from_site": SITE.pf_from_site.as_quat()}
        return FrameOutput(image=img.reshape(cam.height, cam.width).astype(np.uint16),
                           layers={"range": r.reshape(cam.height, cam.width).astype(np.float32)}, record=rec)

    def produce_static(self, scenario):
        return {}


@pytest.fixture(scope="module")
def plane_dataset(tmp_path_factory):
    import lunarsim.datasets as lds
    from lunarsim.config import load_scenario

    d = tmp_path_factory.mktemp("trackds") / "ds"
    sc = load_scenario(None, ["seed=1", "camera.width_px=160", "camera.height_px=120", "camera.fov_deg=40"])
    lds.generate(sc, d, producer="test_tracking:PlaneProducer", workers=1, progress=False, fsync=False)
    return d


def test_track_cli_end_to_end(plane_dataset, tmp_path, capsys):
    from lunarsim.cli import main

    out = tmp_path / "res"
    assert main(["track", str(plane_dataset), "-o", str(out), "--set", "tracker.max_features=150"]) == 0
    printed = capsys.readouterr().out
    assert "alive_after_1" in printed and "rms_px" in printed
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert summary["n_frames"] == 3 and summary["n_tracks"] > 30
    assert summary["alive_after_1"] > 0.8
    assert summary["median_px"] < 0.1 and summary["frac_tracks_over_1px"] < 0.05
    rows = (out / "track_scores.csv").read_text().splitlines()
    assert rows[0].startswith("frame,t_s,n_tracks") and len(rows) == 4
    # the baseline's own tracks, scored as external tracks, give the same figures
    out2 = tmp_path / "ext"
    assert main(["track", str(plane_dataset), "-o", str(out2), "--tracks", str(out / "tracks.csv")]) == 0
    s2 = json.loads((out2 / "summary.json").read_text())["summary"]
    assert s2["rms_px"] == pytest.approx(summary["rms_px"], abs=1e-3)
    assert not (out2 / "tracks.csv").exists()
    # with the truth prediction (epipolar gate on)
    assert main(["track", str(plane_dataset), "-o", str(tmp_path / "pred"), "--predict"]) == 0


def test_track_cli_bad_input_exits_2(plane_dataset, tmp_path, capsys):
    from lunarsim.cli import main

    bad = tmp_path / "bad.csv"
    bad.write_text("frame,t_s,track_id,u_px,v_px\n0,0,1,x,2\n")
    assert main(["track", str(plane_dataset), "-o", str(tmp_path / "o"), "--tracks", str(bad)]) == 2
    assert "u_px = 'x'" in capsys.readouterr().err
    assert main(["track", str(plane_dataset), "-o", str(tmp_path / "o"), "--set", "tracker.window_px=20"]) == 2
    assert "window_px = 20: expected an odd number" in capsys.readouterr().err
    assert main(["track", str(plane_dataset), "-o", str(tmp_path / "o"), "--set", "tracker.nope=1"]) == 2
    assert "tracker.nope: unknown field" in capsys.readouterr().err
    assert main(["track", str(tmp_path / "missing"), "-o", str(tmp_path / "o")]) == 2


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="template_px"):
        TrackerConfig(template_px=10)
    with pytest.raises(ValueError):
        TrackerConfig(ransac="lmeds")


def test_tracker_section_of_the_scenario(plane_dataset):
    from lunarsim.config import load_scenario
    from lunarsim.nav.tracking_cli import tracker_config

    assert load_scenario(None, ["nav.tracker.max_features=50"]).nav.tracker.max_features == 50
    cfg = tracker_config(plane_dataset, ["nav.tracker.window_px=31", "tracker.grid=4"])
    assert (cfg.window_px, cfg.grid, cfg.max_features) == (31, 4, TrackerConfig().max_features)


def test_highpass_removes_a_brightness_change():
    """Kanade-Lucas assumes constant brightness: a gain change and an illumination ramp
    between the frames bias it unless the local mean is removed first."""
    base = texture(seed=8)
    v, u = np.mgrid[0:256, 0:256]
    img1 = 1.15 * shifted(base, 2.3, 1.1) + 4.0 * u + 300.0
    err = {}
    for sigma in (4.0, 0.0):
        tr = KltTracker(TrackerConfig(highpass_sigma_px=sigma))
        a, b = common(tr.step(base, 0.0), tr.step(img1, 1.0))
        err[sigma] = np.median(np.hypot(*(b - a - [2.3, 1.1]).T))
    assert err[4.0] < 0.05
    assert err[0.0] > 2 * err[4.0]
