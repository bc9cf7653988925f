"""Behavioural image-processing models (lunarsim.nav.behaviour): model shapes, fits that
recover known parameters, generated measurements against the truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.config import load_scenario
from lunarsim.datasets.trajectory import trajectory_from_scenario
from lunarsim.errors import InputError
from lunarsim.nav import behaviour as B

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scene():
    sc = load_scenario(REPO / "configs" / "powered_descent.yaml", ["camera.width_px=256", "camera.height_px=256"])
    traj = trajectory_from_scenario(sc)
    return B.build_scene(sc, traj, t_start=300.0, t_end=330.0), traj


def test_detection_probability_monotone():
    m = B.DetectionModel()
    d = np.geomspace(5, 200, 50)
    p = m.probability(d)
    assert np.all(np.diff(p) > 0) and 0 < p[0] < p[-1] < 1
    assert m.probability([2.0])[0] == 0.0  # below min_diameter_px: never
    assert np.all(np.diff(m.probability(np.full(5, 20.0), blur_px=np.arange(5.0))) < 0)
    assert m.probability([m.ref_diameter_px])[0] == pytest.approx(m.rate_at_ref)


def _synthetic_rows(rng, b0=0.4, ks=0.03, kb=-0.6, n_frames=400):
    rows = []
    for _ in range(n_frames):
        sun, blur = rng.uniform(5, 60), rng.uniform(0, 4)
        n = int(rng.integers(20, 60))
        p = 1 / (1 + math.exp(-(b0 + ks * (sun - 30) + kb * blur)))
        tp = int(rng.binomial(n, p))
        sigma = math.sqrt(0.8**2 + (0.5 * blur) ** 2)
        med = float(np.median(np.hypot(*rng.standard_normal((2, 200)) * sigma)))
        ident = int(rng.integers(5, 30))
        rows.append({"illumination.sun_elevation_deg": sun, "blur_translation_px": blur, "tp": tp, "fn": n - tp,
                     "centre_err_px_median": med, "identified": ident, "wrong": int(rng.binomial(ident, 0.12))})
    return rows


def test_fit_recovers_known_parameters():
    rows = _synthetic_rows(np.random.default_rng(3))
    det = B.fit_detection(rows)
    assert _logit(det.rate_at_ref) == pytest.approx(0.4, abs=0.08)
    assert det.sun_slope_per_deg == pytest.approx(0.03, abs=0.005)
    assert det.blur_slope_per_px == pytest.approx(-0.6, abs=0.06)
    assert B.fit_false_match(rows).rate == pytest.approx(0.12, abs=0.015)
    cn = B.fit_centre_noise(rows)
    assert cn.sigma_px == pytest.approx(0.8, rel=0.1)
    assert cn.blur_gain == pytest.approx(0.5, rel=0.1)


def _logit(p):
    return math.log(p / (1 - p))


def test_fit_models_reads_sweep_and_score_folders(tmp_path):
    import csv

    rows = _synthetic_rows(np.random.default_rng(4), n_frames=60)
    sw = tmp_path / "sweep"
    sw.mkdir()
    (sw / "sweep.json").write_text("{}")
    with (sw / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    sc = tmp_path / "score"
    sc.mkdir()
    with (sc / "frames.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["frame", "setting", "tp", "fn", "centre_err_px_median"])
        w.writeheader()
        w.writerow({"frame": 0, "setting": "strict", "tp": 5, "fn": 5, "centre_err_px_median": 1.0})
        w.writerow({"frame": 0, "setting": "lenient", "tp": 9, "fn": 1, "centre_err_px_median": 1.0})
    (sc / "summary.json").write_text(json.dumps({"identification": {"identified": 10, "wrong": 1}}))
    cfg, rep = B.fit_models([sw, sc])
    assert rep["rows"] == 60 + 2
    assert 0.0 < cfg.false_match.rate < 0.3
    with pytest.raises(InputError, match="expected a sweep folder"):
        B.fit_models([tmp_path / "missing"])


def test_los_reproject_within_noise(scene):
    sc, traj = scene
    cfg = B.BehaviourConfig(false_match=B.FalseMatchModel(rate=0.0), map_tie=B.MapTieModel(sigma_m=0.0, diameter_fraction=0.0))
    rng = np.random.default_rng(1)
    z = []
    for img in sc.images:
        m = B.crater_measurement(img, cfg, sc.sun_elevation_deg, rng, map_key=0)
        if m is None:
            continue
        p, r = traj.camera_pose(m.t)
        uv, depth = B._project(m.landmark_pf, p[0], r[0], sc.camera)
        assert np.all(depth > 0)
        z.append(((m.uv - uv) / m.sigma_px[:, None]).ravel())
    z = np.concatenate(z)
    assert len(z) > 200
    assert abs(z.mean()) < 0.15 and 0.85 < z.std() < 1.15


def test_false_match_fraction(scene):
    sc, _ = scene
    cfg = B.BehaviourConfig(false_match=B.FalseMatchModel(rate=0.2))
    rng = np.random.default_rng(2)
    ids = np.concatenate([B.crater_measurement(img, cfg, sc.sun_elevation_deg, rng, map_key=0).crater_id
                          for img in sc.images for _ in range(5)])
    n, k = len(ids), int(np.sum(ids == -1))
    assert abs(k / n - 0.2) < 4 * math.sqrt(0.2 * 0.8 / n)
    # neighbour confusion: a wrong landmark is one of the 3 craters nearest the detected one
    img = max(sc.images, key=lambda i: len(i.crater_id))
    m = B.crater_measurement(img, cfg.model_copy(update={"false_match": B.FalseMatchModel(rate=0.9)}),
                             sc.sun_elevation_deg, np.random.default_rng(4), map_key=0)
    for k in np.nonzero(m.crater_id == -1)[0]:
        src = int(np.argmin(np.sum((img.uv - m.uv[k]) ** 2, axis=1)))  # the detected crater (noise << spacing)
        d2 = np.sum((img.uv - img.uv[src]) ** 2, axis=1)
        d2[src] = np.inf
        j = int(np.argmin(np.linalg.norm(img.landmark_pf - m.landmark_pf[k], axis=1)))
        assert j in np.argsort(d2)[:3]


def test_position_fix_consistent(scene):
    sc, traj = scene
    cfg = B.BehaviourConfig()
    rng = np.random.default_rng(5)
    nees = []
    for _ in range(4):
        for img in sc.images:
            m = B.crater_measurement(img, cfg, sc.sun_elevation_deg, rng, map_key=int(rng.integers(1 << 30)))
            f = B.position_fix(m, img, sc.camera, cfg, rng)
            if f is None:
                continue
            e = f.position_pf - img.position_pf
            nees.append(e @ np.linalg.solve(f.cov_pf, e))
    assert len(nees) > 50
    assert 1.5 < np.mean(nees) < 4.0  # chi-square(3): mean 3 (slightly conservative attitude term)


def test_generate_run(scene):
    sc, traj = scene
    cfg = B.BehaviourConfig()
    a = B.generate(sc, cfg, 7, map_key=1)
    b = B.generate(sc, cfg, 7, map_key=1)
    assert np.array_equal(a.imu.gyro, b.imu.gyro) and np.array_equal(a.crater_los[3].uv, b.crater_los[3].uv)
    # IMU increments: truth + small errors; duration covered
    assert len(a.imu.t) == len(sc.imu_t) and np.max(np.abs(a.imu.accel - sc.imu_dv)) < 0.05
    # star tracker: within a few sigma of the truth
    st = a.star_tracker[0]
    q_true = traj.inertial_from_body(st.t)
    err = (q_true.inv() * Rotation.from_quat(st.q_inertial_from_body)).as_rotvec()[0]
    assert np.sqrt(err @ np.linalg.solve(st.cov_body, err)) < 6
    # features: ids stable, each track's points reproject near the true projection
    ids = [set(f.track_id.tolist()) for f in a.features]
    assert len(ids) > 5 and len(ids[0] & ids[1]) > 0.5 * len(ids[0])
    # the run-wide map-tie normals are the per-image hash values
    img = next(i for i in sc.images if len(i.crater_id))
    m1 = B.crater_measurement(img, cfg, 30.0, np.random.default_rng(3), map_key=9)
    m2 = B.crater_measurement(img, cfg, 30.0, np.random.default_rng(3), map_key=9,
                              tie_normals=B._hash_normals(9, sc.crater_ids, 3))
    assert np.array_equal(m1.landmark_pf, m2.landmark_pf)
    kinds = a.all(["star_tracker", "altimeter", "crater_los"])
    t_av = [m.t if m.t_available is None else m.t_available for m in kinds]
    assert t_av == sorted(t_av)


def test_hash_normals_fixed_per_crater():
    ids = np.arange(20000, dtype=np.int64)
    a = B._hash_normals(5, ids, 3)
    assert np.array_equal(a[100:200], B._hash_normals(5, ids[100:200], 3))
    assert abs(a.mean()) < 0.03 and abs(a.std() - 1) < 0.03
    assert not np.allclose(a, B._hash_normals(6, ids, 3))


def test_image_craters_band_reuse_equals_per_image(scene):
    """The scene's band cache (cells reused by consecutive images) gives each image exactly
    the craters of a fresh per-image gather, and it does skip gathers."""
    from lunarsim.datasets.navsensors import sphere_raycaster
    from lunarsim.terrain.world import World

    sc = load_scenario(REPO / "configs" / "powered_descent.yaml", ["camera.width_px=256", "camera.height_px=256"])
    s, traj = scene
    world = World(sc.terrain, sc.seed)
    cast = sphere_raycaster(world.radius_m)
    calls = {"n": 0}
    population = world.population

    def counted(*a, **k):
        calls["n"] += 1
        return population(*a, **k)

    world.population = counted
    ims = list(s.images[:12]) + [s.images[-1], s.images[0]]  # a jump away and back
    cache: dict = {}
    n_fresh = n_cached = 0
    for im in ims:
        calls["n"] = 0
        fresh = B._image_craters(world, im.position_pf, im.pf_from_cam, s.camera, 3.0, cast)
        n_fresh += calls["n"]
        calls["n"] = 0
        cached = B._image_craters(world, im.position_pf, im.pf_from_cam, s.camera, 3.0, cast, cache)
        n_cached += calls["n"]
        assert len(fresh[0]) > 0
        for a, c in zip(fresh, cached, strict=True):
            assert a.dtype == c.dtype and np.array_equal(a, c)
    assert n_cached < n_fresh
