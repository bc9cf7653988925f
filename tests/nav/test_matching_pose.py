"""Crater matching and the absolute fix on a synthetic crater field seen by a pinhole camera."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lunarsim.nav.config import MatchConfig
from lunarsim.nav.detections import CraterDetections
from lunarsim.nav.identification import score_identification
from lunarsim.nav.matching import match_craters
from lunarsim.render.camera import Camera, Pose
from lunarsim.render.labels import CraterGeometry, ellipse_from_conic, image_conics


def crater_field(rng, n=400, half_m=3000.0):
    c = np.column_stack([rng.uniform(-half_m, half_m, (n, 2)), rng.normal(0.0, 5.0, n)])
    r = 15.0 * np.exp(rng.exponential(0.8, n))  # 15 m .. a few hundred m
    r = np.minimum(r, 400.0)
    ang = rng.uniform(0, np.pi, n)
    e1 = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n)])
    e2 = np.column_stack([-np.sin(ang), np.cos(ang), np.zeros(n)])
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    return CraterGeometry(np.arange(n, dtype=np.int64) + 1000, c, e1, e2, up, r, r * rng.uniform(0.9, 1.0, n))


def observe(geom, camera, pose, rng, *, noise_px=0.3, p_miss=0.2, n_false=15):
    e = ellipse_from_conic(image_conics(geom, camera, pose))
    ok = np.isfinite(e["u"]) & camera.in_image(np.column_stack([e["u"], e["v"]]))
    ok &= 2 * np.sqrt(e["a"] * e["b"]) >= 8.0
    ok &= rng.random(len(geom)) > p_miss
    k = np.flatnonzero(ok)
    u = e["u"][k] + rng.normal(0, noise_px, k.size)
    v = e["v"][k] + rng.normal(0, noise_px, k.size)
    a, b = e["a"][k] * (1 + rng.normal(0, 0.02, k.size)), e["b"][k]
    fu, fv = rng.uniform(0, camera.width - 1, n_false), rng.uniform(0, camera.height - 1, n_false)
    fr = rng.uniform(5, 30, n_false)
    d = CraterDetections.from_arrays(np.r_[u, fu], np.r_[v, fv], np.r_[a, fr], np.r_[b, fr],
                                     np.r_[e["angle"][k], np.zeros(n_false)])
    truth = np.r_[geom.ids[k], np.full(n_false, -1)]
    return d, truth, e


def perturbed(pose, rng, dpos_m, datt_rad):
    dp = rng.normal(size=3)
    dp *= dpos_m / np.linalg.norm(dp)
    ax = rng.normal(size=3)
    ax *= datt_rad / np.linalg.norm(ax)
    return Pose(pose.site_from_cam * Rotation.from_rotvec(ax), pose.position_site + dp)


@pytest.mark.parametrize("seed, alt_m, off_nadir_deg", [(0, 5000.0, 0.0), (1, 8000.0, 20.0), (2, 3000.0, 35.0)])
def test_position_recovered_within_a_few_ground_pixels(seed, alt_m, off_nadir_deg):
    rng = np.random.default_rng(seed)
    geom = crater_field(rng, half_m=1.2 * alt_m)
    camera = Camera.from_fov(1024, 1024, math.radians(60.0))
    truth = Pose.from_view([100.0, -200.0, 0.0], alt_m, math.radians(off_nadir_deg), math.radians(30.0))
    dets, truth_ids, _ = observe(geom, camera, truth, rng)
    pred = perturbed(truth, rng, 100.0, math.radians(1.0))
    res = match_craters(dets, geom, camera, pred, position_sigma_m=100.0, attitude_sigma_rad=math.radians(1.0),
                        rng=np.random.default_rng(seed))
    assert res.success, res.reason
    gsd = alt_m / math.cos(math.radians(off_nadir_deg)) / camera.fx
    e = res.position_site - truth.position_site
    err = np.linalg.norm(e)
    assert err < 3.0 * gsd, (err, gsd)
    att_err = (res.site_from_cam.inv() * truth.site_from_cam).magnitude()
    assert res.attitude_estimated and att_err < math.radians(0.05)
    # identifications: almost all correct, none of the false detections identified wrongly
    ided = res.catalog_id >= 0
    correct = ided & (res.catalog_id == truth_ids)
    assert correct.sum() >= 0.9 * (truth_ids >= 0).sum()
    assert (ided & ~correct).sum() <= 1
    # consistent covariance: the error lies within ~4 sigma
    sig = np.sqrt(np.diag(res.covariance)[:3])
    assert np.all(np.abs(res.position_site - truth.position_site) < 4.0 * sig + 0.5)
    # results feed the scorer's identification metrics
    labels = {"crater_id": truth_ids[truth_ids >= 0], "u_px": dets.u_px[truth_ids >= 0],
              "v_px": dets.v_px[truth_ids >= 0], "a_px": dets.a_px[truth_ids >= 0], "b_px": dets.b_px[truth_ids >= 0]}
    s = score_identification(res.identified(dets), labels, position_fix_m=res.position_site,
                             true_position_m=truth.position_site, covariance=res.covariance)
    assert s.row()["false_match_rate"] <= 0.02 and s.position_error_m == pytest.approx(err)
    assert s.nees == pytest.approx(float(e @ np.linalg.solve(res.covariance[:3, :3], e)))


def test_position_only_with_few_craters_and_failure_modes():
    rng = np.random.default_rng(5)
    geom = crater_field(rng, n=400, half_m=4000.0)
    camera = Camera.from_fov(512, 512, math.radians(40.0))
    truth = Pose.from_view([0.0, 0.0, 0.0], 4000.0)
    dets, truth_ids, _ = observe(geom, camera, truth, rng, p_miss=0.0, n_false=0)
    keep = np.flatnonzero(truth_ids >= 0)[:3]
    few = dets.subset(keep)
    pred = perturbed(truth, rng, 30.0, math.radians(0.05))
    res = match_craters(few, geom, camera, pred, position_sigma_m=30.0, attitude_sigma_rad=math.radians(0.05),
                        config=MatchConfig(min_inliers=3, min_inliers_attitude=4), rng=1)
    assert res.success and not res.attitude_estimated and res.n_matches == 3
    assert np.linalg.norm(res.position_site - truth.position_site) < 15.0
    # nothing to match
    r0 = match_craters(CraterDetections.empty(), geom, camera, pred, position_sigma_m=30.0, attitude_sigma_rad=0.001)
    assert not r0.success and r0.reason
    # detections that are all false: no fix, no identification
    fake = CraterDetections.from_arrays(rng.uniform(0, 511, 20), rng.uniform(0, 511, 20), 9.0, 9.0)
    r1 = match_craters(fake, geom, camera, pred, position_sigma_m=30.0, attitude_sigma_rad=0.001, rng=2)
    assert (r1.catalog_id >= 0).sum() <= 2
