"""The detector's compiled stages give the results of the array code they replace, bit for bit.

Each reference below is the numpy / scipy formulation the detector used before its stages
were compiled (:mod:`lunarsim.nav.kernels`); the detections built on them must not move.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from lunarsim.nav import detector as D
from lunarsim.nav.config import DetectorConfig


def ref_directional_laplacian(img, sun):
    p = np.pad(img, 2, mode="edge")
    lap = p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4.0 * p[1:-1, 1:-1]
    du = lap[1:-1, 2:] - lap[1:-1, :-2]
    dv = lap[2:, 1:-1] - lap[:-2, 1:-1]
    du *= np.float32(0.5 * sun[0])
    dv *= np.float32(0.5 * sun[1])
    du += dv
    return du


def ref_gaussian_blur(img, sigma, truncate=3.0):
    img = np.asarray(img, dtype=np.float32)
    w = D._gaussian_kernel(sigma, truncate).astype(np.float32)
    r = w.size // 2
    if r == 0:
        return img.copy()
    h = img.shape[0]
    pad = np.concatenate([np.repeat(img[:1], r, 0), img, np.repeat(img[-1:], r, 0)])
    out = pad[r:r + h] * w[r]
    for k in range(r):
        out += w[k] * (pad[k:k + h] + pad[2 * r - k:2 * r - k + h])
    return ndi.correlate1d(out, w, axis=1, mode="nearest", output=out)


def ref_stack_maxima(stack, threshold):
    h, w = stack.shape[1:]
    ks, vs, us = [], [], []
    for kk in range(1, stack.shape[0] - 1):
        a = stack[kk]
        c = a[2:-2, 2:-2]
        m = c > threshold
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                if dv or du:
                    m &= c >= a[2 + dv:h - 2 + dv, 2 + du:w - 2 + du]
        v, u = np.nonzero(m)
        ks.append(np.full(v.size, kk))
        vs.append(v + 2)
        us.append(u + 2)
    k, v, u = np.concatenate(ks), np.concatenate(vs), np.concatenate(us)
    val = stack[k, v, u]
    peak = np.ones(k.size, bool)
    for dk in (-1, 1):
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                peak &= val >= stack[k + dk, v + dv, u + du]
    k, v, u, val = k[peak], v[peak], u[peak], val[peak]
    fu = D._parabolic(stack[k, v, u - 1], val, stack[k, v, u + 1])
    fv = D._parabolic(stack[k, v - 1, u], val, stack[k, v + 1, u])
    fk = D._parabolic(stack[k - 1, v, u], val, stack[k + 1, v, u])
    return k + fk, v + fv, u + fu, val.astype(np.float64)


def ref_pair_objects(shade, lit, sun, cfg):
    ii, jj, cc = [], [], []
    for s0 in range(len(shade)):
        cs, As = shade.centre[s0:s0 + 1], shade.area[s0:s0 + 1]
        d = lit.centre[None, :, :] - cs[:, None, :]
        R = np.sqrt((As[:, None] + lit.area[None, :]) / np.pi)
        along = -(d[..., 0] * sun[0] + d[..., 1] * sun[1]) / R
        lateral = np.abs(d[..., 0] * sun[1] - d[..., 1] * sun[0]) / R
        ok = (along >= cfg.pair_along_min) & (along <= cfg.pair_along_max) & (lateral <= cfg.pair_lateral_max)
        i, j = np.nonzero(ok)
        cost = (cfg.w_along * np.abs(along[i, j] - cfg.pair_along_ref) + cfg.w_lateral * lateral[i, j]
                + cfg.w_area * np.abs(np.log(As[i] / lit.area[j])))
        good = cost <= cfg.max_pair_cost
        ii.append(i[good] + s0)
        jj.append(j[good])
        cc.append(cost[good])
    i, j, cost = np.concatenate(ii), np.concatenate(jj), np.concatenate(cc)
    used_s, used_l, sel = set(), set(), []
    for k in np.lexsort((j, i, cost)):
        if i[k] not in used_s and j[k] not in used_l:
            used_s.add(i[k])
            used_l.add(j[k])
            sel.append(k)
    sel = np.asarray(sel, dtype=np.int64)
    return i[sel], j[sel], cost[sel]


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(3)
    return D.gaussian_blur(rng.standard_normal((97, 130)).astype(np.float32), 1.3) + rng.normal(
        0, 0.05, (97, 130)).astype(np.float32)


def test_template_response_and_blur_are_bit_identical(image):
    sun = np.array([0.6, -0.8])
    for img in (image, image[::2, ::3], np.ascontiguousarray(image[:9, :8])):  # strided views too
        np.testing.assert_array_equal(D._directional_laplacian(img, sun), ref_directional_laplacian(img, sun))
        for sigma in (0.7, 1.67, 3.1, 6.0):
            np.testing.assert_array_equal(D.gaussian_blur(img, sigma), ref_gaussian_blur(img, sigma))


def test_scale_space_maxima_are_those_of_the_plane_comparisons():
    stack = np.random.default_rng(2).standard_normal((5, 60, 70)).astype(np.float32)
    stack[2, 40, 50] = stack[2, 40, 51] = stack.max() + 1.0  # a tie (>= keeps both)
    stack[3, 10, 10] = np.nan
    thr = float(np.nanpercentile(stack, 60))
    got, ref = D._stack_maxima(stack, thr), ref_stack_maxima(stack, thr)
    assert ref[0].size > 20
    for x, y in zip(got, ref, strict=True):
        np.testing.assert_array_equal(x, y)


def test_profile_samples_equal_map_coordinates(image):
    rng = np.random.default_rng(0)
    v = rng.uniform(-3.0, image.shape[0] + 2.0, 20000)
    u = rng.uniform(-3.0, image.shape[1] + 2.0, 20000)
    v[:50], u[50:100] = np.round(v[:50]), image.shape[1] - 1.0  # on pixel centres and the last column
    np.testing.assert_array_equal(D._sample(image, v, u), ndi.map_coordinates(image, [v, u], order=1, mode="nearest"))


def test_pairing_equals_the_dense_pairing():
    rng = np.random.default_rng(5)
    n = 300

    def objects(m):
        return D.Objects(np.zeros((4, 4), np.int32), rng.uniform(4.0, 400.0, m), rng.uniform(0.0, 600.0, (m, 2)),
                         np.tile(np.eye(2), (m, 1, 1)))

    shade, lit = objects(n), objects(n + 17)
    cfg = DetectorConfig()
    sun = np.array([np.cos(0.4), np.sin(0.4)])
    i, j, c = D.pair_objects(shade, lit, sun, cfg)
    ri, rj, rc = ref_pair_objects(shade, lit, sun, cfg)
    assert ri.size > 30
    np.testing.assert_array_equal(i, ri)
    np.testing.assert_array_equal(j, rj)
    np.testing.assert_array_equal(c, rc)
