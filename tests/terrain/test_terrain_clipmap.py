"""Clipmap: nested patches in one conforming mesh (issue 11 item 7), and the view reach."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunarsim.errors import InputError
from lunarsim.frames import MOON, SiteFrame
from lunarsim.terrain import CraterCatalog, HeightPatch
from lunarsim.terrain.clipmap import Clipmap, build_clipmap, levels_for, view_reach


def _surface(x, y):
    return 3.0 * np.sin(x / 37.0) * np.cos(y / 53.0) + 0.01 * x


def _levels(cells=16, res=2.0, n_levels=4):
    site = SiteFrame.at_latlon(0.1, 0.2)
    out = []
    for k in range(n_levels):
        r = res * 2**k
        x = (np.arange(cells + 1) - cells / 2) * r
        # each level has its own (band-limited) heights: a coarser level differs from a finer
        h = _surface(x[None, :], x[:, None]) + 0.1 * k
        out.append(HeightPatch(h.astype(np.float32), x, x.copy(), r, site, np.zeros(0, np.int64),
                               catalog=CraterCatalog.empty(), albedo=np.full(h.shape, 1.0 + k, np.float32)))
    return out


def _edges(f):
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    return u, c


def test_clipmap_mesh_is_watertight_conforming_and_tiles_the_square():
    levels = _levels()
    clip = Clipmap(levels)
    m = clip.to_mesh()
    v, f = m.vertices, np.asarray(m.faces, dtype=np.int64)
    # vertices are unique nodes
    assert len(np.unique(np.round(v[:, :2], 6), axis=0)) == len(v)
    # every edge is shared by two triangles except on the outer square: no cracks, no T-joints
    u, c = _edges(f)
    assert set(np.unique(c)) <= {1, 2}
    half = 0.5 * np.ptp(levels[-1].x_m)
    bnd = v[u[c == 1]]
    on_outer = np.all(np.max(np.abs(bnd[..., :2]), axis=2) >= half - 1e-9, axis=1)
    assert on_outer.all()
    # counter-clockwise from above, and the areas sum to the outer square (no overlap, no gap)
    e1, e2 = v[f[:, 1], :2] - v[f[:, 0], :2], v[f[:, 2], :2] - v[f[:, 0], :2]
    area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert (area > 0).all()
    assert math.isclose(area.sum(), (2 * half) ** 2, rel_tol=1e-12)
    # normals point up
    assert (m.vertex_normals[:, 2] > 0.9).all()


def test_shared_nodes_take_the_finest_level():
    levels = _levels()
    clip = Clipmap(levels)
    v = clip.to_mesh().vertices
    alb = clip.albedo
    for k in range(len(levels) - 1, -1, -1):  # coarse to fine: the finest covering level wins
        lv = levels[k]
        xx, yy = np.meshgrid(lv.x_m, lv.y_m)
        key = {(round(a, 6), round(b, 6)): i for i, (a, b) in enumerate(v[:, :2])}
        rows = np.array([key[(round(a, 6), round(b, 6))] for a, b in zip(xx.ravel(), yy.ravel(), strict=True)])
        inner = np.zeros(lv.heights.shape, dtype=bool) if k == 0 else None
        if k > 0:
            fine_half = 0.5 * np.ptp(levels[k - 1].x_m)
            inner = (np.abs(xx) <= fine_half + 1e-9) & (np.abs(yy) <= fine_half + 1e-9)
        own = ~inner
        np.testing.assert_array_equal(v[rows[own.ravel()], 2], lv.heights[own].astype(np.float64))
        np.testing.assert_array_equal(alb[rows[own.ravel()]], lv.albedo[own])
    # a seam node of level 1 has level 0's height, not level 1's
    x0 = levels[0].x_m[-1]
    i = np.flatnonzero((np.abs(v[:, 0] - x0) < 1e-9) & (np.abs(v[:, 1]) < 1e-9))
    assert v[i, 2] == pytest.approx(float(levels[0].heights[8, -1]))


def test_build_clipmap_levels_and_bad_input():
    class W:  # the interface build_clipmap uses
        def __init__(self):
            self.calls = []

        def patch(self, center, extent, res):
            self.calls.append((extent, res))
            n = round(extent / res)
            x = (np.arange(n + 1) - n / 2) * res
            return HeightPatch(np.zeros((n + 1, n + 1), np.float32), x, x.copy(), res, SiteFrame.at_latlon(0, 0),
                               np.zeros(0, np.int64))

    w = W()
    clip = build_clipmap(w, (0.0, 0.0), 1.0, 16, 100.0)
    assert w.calls == [(16.0, 1.0), (32.0, 2.0), (64.0, 4.0), (128.0, 8.0)]
    assert clip.extent_m == 128.0 and clip.resolution_m == 1.0
    assert levels_for(50.0, 1.0, 16) == 4 and levels_for(8.0, 1.0, 16) == 1 and levels_for(8.1, 1.0, 16) == 2
    for bad in (10, 7, 0, True):
        with pytest.raises(InputError, match="cells"):
            build_clipmap(w, (0.0, 0.0), 1.0, bad, 100.0)
    with pytest.raises(InputError, match="resolution_m"):
        build_clipmap(w, (0.0, 0.0), float("nan"), 16, 100.0)
    with pytest.raises(InputError, match="extent_max_m"):
        build_clipmap(w, (0.0, 0.0), 1.0, 16, -1.0)


def test_view_reach_is_the_horizon_for_a_horizontal_ray():
    r = MOON.radius_m
    h = 2000.0
    site = SiteFrame.at_latlon(0.3, -0.4)
    up = site.vector_to_pf([0.0, 0.0, 1.0])
    east = site.vector_to_pf([1.0, 0.0, 0.0])
    cam = site.origin_pf + h * up
    # nadir: the ground below; 45 deg: about h on the ground (sphere: slightly more)
    dirs = np.array([-up, (east - up) / math.sqrt(2.0), east])
    reach, hit = view_reach(cam, dirs[:1], site.origin_pf, r)
    assert reach == pytest.approx(0.0, abs=1e-6) and hit.all()
    reach, hit = view_reach(cam, dirs[1:2], site.origin_pf, r)
    assert hit.all() and h < reach < 1.01 * h
    reach, hit = view_reach(cam, dirs, site.origin_pf, r, relief_m=500.0)
    horizon = r * math.acos(r / (r + h))
    assert not hit[2]
    assert reach == pytest.approx(horizon + math.sqrt(2 * r * 500.0), rel=1e-9)
