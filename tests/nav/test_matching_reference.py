"""The fast matcher gives the results of a straightforward dense reference.

The reference functions below are the dense numpy formulation of the search, the guided
draws and the verification (every detection against every crater, every hypothesis against
every candidate pair), as the matcher was first written. ``match_craters`` run with them
patched in must accept the same matches and the same fix as the fast path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_matching_pose import crater_field, observe, perturbed

import lunarsim.nav.matching as M
from lunarsim.nav.config import MatchConfig
from lunarsim.render.camera import Camera, Pose


def ref_guided_pairs(rng, n, cand_d, cand_k, det_px, ell, tol, rng_m, position_sigma_m, attitude_sigma_rad, k,
                     radius_px=None):
    """Dense inverse-CDF draws over all pairs, 64 first pairs at a time."""
    npair = cand_d.size
    off = det_px[cand_d] - ell[cand_k, :2]
    rel = k * np.hypot(position_sigma_m / np.maximum(rng_m[cand_k], 1e-9), attitude_sigma_rad)
    per_det = np.bincount(cand_d, minlength=int(cand_d.max()) + 1)[cand_d]
    size = np.ones(npair) if radius_px is None else np.maximum(np.asarray(radius_px, dtype=np.float64)[cand_d], 1e-6)
    w = size / per_det
    a = rng.choice(npair, size=n, p=w / w.sum())
    out_a, out_b = [], []
    for s0 in range(0, n, 64):
        aa = a[s0:s0 + 64]
        sep = np.hypot(*(det_px[cand_d][None, :, :] - det_px[cand_d[aa]][:, None, :]).transpose(2, 0, 1))
        dev = np.hypot(*(off[None, :, :] - off[aa][:, None, :]).transpose(2, 0, 1))
        ok = dev < tol[cand_d][None, :] + tol[cand_d[aa]][:, None] + np.maximum(rel[aa][:, None], rel[None, :]) * sep
        ok &= (cand_d[None, :] != cand_d[aa][:, None]) & (cand_k[None, :] != cand_k[aa][:, None])
        csum = np.cumsum(np.where(ok, w[None, :], 0.0), axis=1)
        total = csum[:, -1]
        has = total > 0
        bb = np.argmax(csum > (rng.random(aa.size) * total)[:, None], axis=1)
        out_a.append(aa[has])
        out_b.append(bb[has])
    return np.concatenate(out_a), np.concatenate(out_b)


def ref_verify_pairs(pos_h, cand_d, cand_k, corr_pairs, tol, x_site, camera, r_pred):
    """Every hypothesis against every pair: (H, C) residuals."""
    m = r_pred.inv().as_matrix()
    p = (x_site[cand_k][None, :, :] - pos_h[:, None, :]) @ m.T
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(p[..., 2] > 0, p[..., 2], np.nan)
        u = camera.fx * p[..., 0] / z + camera.cx
        v = camera.fy * p[..., 1] / z + camera.cy
    res = np.hypot(u - corr_pairs[None, :, 0], v - corr_pairs[None, :, 1])
    ok = res < tol[cand_d][None, :]
    hit = np.zeros((pos_h.shape[0], int(cand_d.max()) + 1), bool)
    hh, cc = np.nonzero(ok)
    hit[hh, cand_d[cc]] = True
    return hit.sum(1), np.where(ok, res, 0.0).sum(1)


def ref_candidates(det_px, det_r, ell, r_pred, search_px, ratio_max):
    d = np.hypot(det_px[:, None, 0] - ell[None, :, 0], det_px[:, None, 1] - ell[None, :, 1])
    ratio = det_r[:, None] / r_pred[None, :]
    cand = (d < search_px[None, :] + 0.5 * det_r[:, None]) & (ratio < ratio_max) & (ratio > 1.0 / ratio_max)
    return np.nonzero(cand)


def ref_may_be_searched(geom, camera, pose, margin_px, min_diameter_px):
    return np.ones(len(geom), bool)  # every crater's conic is computed


def scene(seed, alt_m=3000.0, off_deg=30.0, n=3000, n_false=80, sigma_m=100.0):
    rng = np.random.default_rng(seed)
    geom = crater_field(rng, n=n, half_m=1.5 * alt_m)
    cam = Camera.from_fov(1024, 1024, math.radians(60.0))
    truth = Pose.from_view([0.0, 0.0, 0.0], alt_m, math.radians(off_deg), 0.3)
    dets, _, _ = observe(geom, cam, truth, rng, n_false=n_false)
    pred = perturbed(truth, rng, sigma_m, math.radians(1.0))
    return geom, cam, dets, pred


def run(geom, cam, dets, pred, seed, sigma_m=100.0, **config):
    return M.match_craters(dets, geom, cam, pred, position_sigma_m=sigma_m, attitude_sigma_rad=math.radians(1.0),
                           rng=seed, config=MatchConfig(**config))


def ref_guided_pair_blocks(rng, n, *args, block=None, **kw):
    """The dense draws as one block (the reference has no early stop: use stop_confidence = 0)."""
    return iter([ref_guided_pairs(rng, n, *args, **kw)])


@pytest.mark.parametrize("seed, alt_m, off_deg, n, n_false", [(0, 5000.0, 0.0, 1500, 40), (1, 3000.0, 30.0, 3000, 40),
                                                              (2, 2000.0, 45.0, 2000, 300)])
def test_fast_matcher_accepts_the_reference_matches_and_fix(monkeypatch, seed, alt_m, off_deg, n, n_false):
    geom, cam, dets, pred = scene(seed, alt_m, off_deg, n, n_false)
    fast = run(geom, cam, dets, pred, seed, stop_confidence=0.0)
    with monkeypatch.context() as mp:
        mp.setattr(M, "_guided_pair_blocks", ref_guided_pair_blocks)
        mp.setattr(M, "_verify_pairs", ref_verify_pairs)
        mp.setattr(M, "_candidates", ref_candidates)
        mp.setattr(M, "_may_be_searched", ref_may_be_searched)
        ref = run(geom, cam, dets, pred, seed, stop_confidence=0.0)
    assert ref.success and fast.success
    assert fast.n_candidates == ref.n_candidates
    assert fast.extra["hypotheses"] == ref.extra["hypotheses"]
    assert fast.extra["best_hypothesis_inliers"] == ref.extra["best_hypothesis_inliers"]
    np.testing.assert_array_equal(fast.det_index, ref.det_index)
    np.testing.assert_array_equal(fast.catalog_index, ref.catalog_index)
    np.testing.assert_array_equal(fast.catalog_id, ref.catalog_id)
    np.testing.assert_array_equal(fast.outlier, ref.outlier)
    np.testing.assert_allclose(fast.position_site, ref.position_site, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-9, atol=0)
    assert (fast.quality, fast.sigma_px, fast.dof) == (ref.quality, pytest.approx(ref.sigma_px, rel=1e-9), ref.dof)


def _pairs(seed):
    """Candidate pairs and their inputs on a crowded frame (as match_craters forms them)."""
    geom, cam, dets, pred = scene(seed)
    ell, ctr, r, rng_m, ok = M._pinhole_predictions(geom, cam, pred)
    kk = np.flatnonzero(ok & camera_inside(cam, ell, 100.0) & (2 * r >= 6.0))
    det_px = np.column_stack([dets.u_px, dets.v_px])
    sig = cam.fx * np.hypot(100.0 / rng_m, math.radians(1.0))
    cd, cj = ref_candidates(det_px, dets.radius_px, ell[kk], r[kk], 3.0 * sig[kk], 1.5)
    return geom, cam, dets, pred, ell, ctr, rng_m, det_px, cd, kk[cj]


def camera_inside(cam, uv, margin):
    return ((uv[:, 0] > -margin) & (uv[:, 0] < cam.width - 1 + margin)
            & (uv[:, 1] > -margin) & (uv[:, 1] < cam.height - 1 + margin))


def test_guided_draws_and_verification_equal_the_dense_ones(monkeypatch):
    geom, cam, dets, pred, ell, ctr, rng_m, det_px, cd, ck = _pairs(3)
    tol = 2.0 + 0.15 * dets.radius_px
    args = (500, cd, ck, det_px, ell, tol, rng_m, 100.0, math.radians(1.0), 3.0)
    a, b = M._guided_pairs(np.random.default_rng(7), *args, radius_px=dets.radius_px)
    ra, rb = ref_guided_pairs(np.random.default_rng(7), *args, radius_px=dets.radius_px)
    assert a.size > 400
    np.testing.assert_array_equal(a, ra)
    np.testing.assert_array_equal(b, rb)
    blocks = list(M._guided_pair_blocks(np.random.default_rng(7), *args, radius_px=dets.radius_px, block=500))
    assert len(blocks) == 1
    np.testing.assert_array_equal(blocks[0][0], ra)
    np.testing.assert_array_equal(blocks[0][1], rb)
    # hypotheses about the prediction (some near the truth), a few behind the craters
    rng = np.random.default_rng(1)
    pos_h = pred.position_site + rng.normal(0.0, 60.0, (300, 3))
    pos_h[:5, 2] = -50.0
    corr = det_px[cd] - (ell - ctr)[ck]
    c, s = M._verify_pairs(pos_h, cd, ck, corr, tol, geom.center_site, cam, pred.site_from_cam)
    rc, rs = ref_verify_pairs(pos_h, cd, ck, corr, tol, geom.center_site, cam, pred.site_from_cam)
    assert c.max() > 20
    np.testing.assert_array_equal(c, rc)
    np.testing.assert_allclose(s, rs, rtol=1e-12, atol=1e-9)
    # the parallel kernels' results do not depend on how the work is split
    for chunks in (1, 5):
        monkeypatch.setattr(M, "_chunks", lambda chunks=chunks: chunks)
        a1, b1 = M._guided_pairs(np.random.default_rng(7), *args, radius_px=dets.radius_px)
        np.testing.assert_array_equal(b1, b)
        c1, s1 = M._verify_pairs(pos_h, cd, ck, corr, tol, geom.center_site, cam, pred.site_from_cam)
        np.testing.assert_array_equal(c1, c)
        np.testing.assert_array_equal(s1, s)


def test_candidate_search_and_catalog_cull_equal_the_dense_ones():
    geom, cam, dets, pred, ell, ctr, rng_m, det_px, cd, ck = _pairs(4)
    _, _, r, _, okp = M._pinhole_predictions(geom, cam, pred)
    kk = np.flatnonzero(okp & (r > 0))
    sig = 3.0 * cam.fx * np.hypot(100.0 / rng_m[kk], math.radians(1.0))
    fd, fj = M._candidates(det_px, dets.radius_px, ell[kk], r[kk], sig, 1.5)
    rd, rj = ref_candidates(det_px, dets.radius_px, ell[kk], r[kk], sig, 1.5)
    assert fd.size > 1000
    np.testing.assert_array_equal(fd, rd)
    np.testing.assert_array_equal(fj, rj)
    # the cull keeps every crater that the exact search-space test keeps, and drops most others
    margin = 3.0 * cam.fx * np.hypot(100.0 / rng_m, math.radians(1.0))
    exact = okp & camera_inside(cam, ell, margin) & (2 * r >= 6.0)
    keep = M._may_be_searched(geom, cam, pred, margin, 6.0)
    assert np.all(keep[exact])
    assert keep.sum() < 0.8 * len(geom)


def test_draws_needed_follows_the_inlier_share():
    assert M._draws_needed(50, 100, 0.0, 1000) == 1000  # 0: never stop early
    assert M._draws_needed(50, 100, 0.999, 1000) == math.ceil(math.log(0.001) / math.log(0.75))  # 25
    assert M._draws_needed(5, 100, 0.999, 1000) == 1000  # e^2 = 0.0025: more than allowed
    assert M._draws_needed(100, 100, 0.999, 1000) == 0
    assert M._draws_needed(0, 100, 0.999, 1000) == 1000


@pytest.mark.parametrize("seed", [1, 5])
def test_early_stop_keeps_the_fix_and_draws_fewer_hypotheses(seed):
    """The early stop ends after a fraction of the draws; its fix is the full loop's to a small
    fraction of its sigma (the refinement converges to the same matches from another start)."""
    geom, cam, dets, pred = scene(seed, 3000.0, 20.0, 3000, 150)
    full = run(geom, cam, dets, pred, seed)
    assert full.extra["draws"] == MatchConfig().iterations  # the default draws them all
    fast = run(geom, cam, dets, pred, seed, stop_confidence=0.999)
    assert full.success and fast.success
    assert fast.extra["draws"] < 0.5 * full.extra["draws"]
    same = np.intersect1d(fast.det_index * 10**6 + fast.catalog_index, full.det_index * 10**6 + full.catalog_index)
    assert same.size >= full.n_matches - 2
    sig = np.sqrt(np.diag(full.covariance)[:3])
    assert np.all(np.abs(fast.position_site - full.position_site) < 0.2 * sig)
