"""Clipmap: nested patches in one conforming mesh (issue 11 item 7), and the view reach."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunarsim.errors import InputError
from lunarsim.frames import MOON, SiteFrame
from lunarsim.terrain import CraterCatalog, HeightPatch, clipmap
from lunarsim.terrain.clipmap import (
    HORIZON_RELIEF_M,
    Clipmap,
    build_clipmap,
    build_windowed,
    check_windows,
    frustum_windows,
    levels_for,
    view_reach,
)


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


# ---------------------------------------------------------------- frustum-fitted windows


def _view(site, altitude_m, off_nadir_deg, n=17, fov_deg=50.0, width_px=64):
    """Camera position (pf) over the site origin's ground, tilted north by off_nadir_deg
    towards the origin, and the rays (pf) of an n x n grid over a square image."""
    th = math.radians(off_nadir_deg)
    f = 0.5 * width_px / math.tan(math.radians(0.5 * fov_deg))
    z = np.array([0.0, math.sin(th), -math.cos(th)])  # boresight, site ENU
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    u, v = np.meshgrid(np.linspace(-0.5 * width_px, 0.5 * width_px, n), np.linspace(-0.5 * width_px, 0.5 * width_px, n))
    d = u.reshape(-1, 1) * x + v.reshape(-1, 1) * y + f * z
    cam_site = np.array([0.0, -altitude_m * math.tan(th), altitude_m])
    return site.to_pf(cam_site[None])[0], site.vector_to_pf(d).reshape(n, n, 3), f


def _finest_level(windows, res, xy):
    """Index of the finest window holding each point (len(windows) where none does)."""
    k_of = np.full(len(xy), len(windows))
    for k in range(len(windows) - 1, -1, -1):
        i0, i1, j0, j1 = windows[k]
        r = res * 2**k
        inside = (xy[:, 0] >= j0 * r) & (xy[:, 0] <= j1 * r) & (xy[:, 1] >= i0 * r) & (xy[:, 1] <= i1 * r)
        k_of[inside] = k
    return k_of


@pytest.mark.parametrize("off_nadir_deg", [0.0, 45.0, 60.0])
def test_frustum_windows_cover_the_view_with_cells_at_most_the_stated_pixels(off_nadir_deg):
    # Fitted on a 17 x 17 grid of rays, checked on a 101 x 101 grid: every ground point the
    # image sees (sphere at the site level, and +-relief: where a ray may meet the terrain) is
    # in a window whose cell is at most max_cell_px pixels at its slant range, the nearest one
    # in the finest level (the near field keeps the patch cell), all within the region.
    site = SiteFrame.at_latlon(0.2, 0.3)
    R, h, mcp, relief = MOON.radius_m, 2000.0, 1.5, 150.0
    cam, rays, f = _view(site, h, off_nadir_deg)
    _, dense, _ = _view(site, h, off_nadir_deg, n=101)
    center = site.origin_pf
    res = 2.0 ** math.floor(math.log2(h / math.cos(math.radians(off_nadir_deg)) / f))
    windows, region = frustum_windows(cam[None], rays[None], center, R, res, f, max_cell_px=mcp, relief_m=relief)
    check_windows(windows)
    d = dense.reshape(-1, 3) / np.linalg.norm(dense.reshape(-1, 3), axis=1, keepdims=True)
    for rad in (R - relief, R, R + relief):
        b = d @ cam
        t = -b - np.sqrt(b * b - (cam @ cam - rad**2))
        p = cam + t[:, None] * d
        xy = site.from_pf(p / np.linalg.norm(p, axis=1, keepdims=True) * R)[:, :2]
        k = _finest_level(windows, res, xy)
        assert (k < len(windows)).all(), f"{np.count_nonzero(k == len(windows))} ground points in no window"
        cell = res * 2.0**k
        assert (cell <= mcp * t / f * (1 + 1e-9)).all(), f"cell / pixel footprint up to {np.max(cell * f / t):.3f}"
        assert k[np.argmin(t)] == 0
        assert (clipmap._outside(xy, region) <= 1e-6 * t).all()
    # a coarser level only where the finer cell is not needed: not one level per octave of range
    assert len(windows) <= 2 + math.ceil(math.log2(np.max(t) / np.min(t)))


def test_frustum_windows_of_a_near_horizon_view_reach_past_the_horizon():
    # 80 deg off-nadir with a 50 deg field: the top of the image sees the sky; the coarsest
    # window reaches the horizon plus sqrt(2 R far_relief) (view_reach) along the view, and
    # not much further.
    site = SiteFrame.at_latlon(0.2, 0.3)
    R, h = MOON.radius_m, 2000.0
    cam, rays, f = _view(site, h, 80.0)
    windows, region = frustum_windows(cam[None], rays[None], site.origin_pf, R, 8.0, f, max_cell_px=1.5)
    reach, hit = view_reach(cam, rays.reshape(-1, 3), site.origin_pf, R)
    assert not hit.all()
    i0, i1, j0, j1 = windows[-1]
    north_m = i1 * 8.0 * 2 ** (len(windows) - 1)
    cam_north = site.from_pf(cam[None])[0, 1]
    horizon = R * math.acos(R / (R + h)) + math.sqrt(2 * R * HORIZON_RELIEF_M)
    assert north_m >= cam_north + 0.999 * horizon
    assert north_m - cam_north <= horizon + 3 * 8.0 * 2 ** (len(windows) - 1) + 1.0  # pad: 2 cells + rounding


def test_windowed_clipmap_mesh_is_conforming_and_has_no_hole_in_its_region():
    # Off-centre windows, meshed only near a triangular region: every edge is shared by two
    # triangles except on the boundary, and no boundary edge lies in the region (no crack, no
    # hole where the views look); the kept vertices are the ones the triangles use.
    class W:
        def patch(self, center, extent, res, offset_m=(0.0, 0.0)):
            ex, ey = np.broadcast_to(np.asarray(extent, dtype=float), (2,))
            nx, ny = round(ex / res) + 1, round(ey / res) + 1
            x = offset_m[0] + (np.arange(nx) - (nx - 1) / 2) * res
            y = offset_m[1] + (np.arange(ny) - (ny - 1) / 2) * res
            hgt = _surface(x[None, :], y[:, None]) + 0.01 * res
            return HeightPatch(hgt.astype(np.float32), x, y, res, SiteFrame.at_latlon(0, 0), np.zeros(0, np.int64),
                               catalog=CraterCatalog.empty(), albedo=np.ones(hgt.shape, np.float32))

    windows = [(-4, 20, -6, 6), (-4, 12, -6, 6), (-4, 8, -4, 4)]
    region = np.array([[0.0, -6.0], [16.0, 50.0], [-16.0, 50.0]])  # inside the coarsest window
    clip = build_windowed(W(), (0.0, 0.0), 2.0, windows, region_site=region, region_margin_m=4.0)
    m = clip.to_mesh()
    v, f = m.vertices, np.asarray(m.faces, dtype=np.int64)
    full = Clipmap(clip.levels).to_mesh()
    assert 0 < len(f) < len(full.faces)
    assert len(np.unique(np.round(v[:, :2], 6), axis=0)) == len(v) == len(np.unique(f)) == len(clip.albedo)
    u, c = _edges(f)
    assert set(np.unique(c)) <= {1, 2}
    mid = v[u[c == 1]][..., :2].mean(axis=1)
    assert (clipmap._outside(mid, region) > 4.0).all()
    e1, e2 = v[f[:, 1], :2] - v[f[:, 0], :2], v[f[:, 2], :2] - v[f[:, 0], :2]
    assert (0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0).all()
    # each vertex carries the cell of the finest level holding it (the albedo map's band limit)
    np.testing.assert_array_equal(clip.vertex_resolution_m, 2.0 * 2.0 ** _finest_level(windows, 2.0, v[:, :2]))
    with pytest.raises(InputError, match="windows"):
        build_windowed(W(), (0.0, 0.0), 2.0, [(-4, 20, -6, 6), (-2, 10, -3, 3)])  # does not hold the finer


def test_frustum_windows_stay_bounded_from_orbit():
    # 60 deg off-nadir from 100 km with a 1024-px image: the view reaches ~600 km. With
    # max_side_cells the finer windows are cut to it and the coarsest gets a coarser cell
    # instead of growing past twice it; every ground point seen is still in a window.
    site = SiteFrame.at_latlon(0.2, 0.3)
    R = MOON.radius_m
    cam, rays, f = _view(site, 100e3, 60.0, width_px=1024)
    _, dense, _ = _view(site, 100e3, 60.0, n=61, width_px=1024)
    windows, _ = frustum_windows(cam[None], rays[None], site.origin_pf, R, 64.0, f, max_cell_px=1.5,
                                 max_side_cells=1024)
    check_windows(windows)
    assert all(max(i1 - i0, j1 - j0) <= 1024 + 2 for i0, i1, j0, j1 in windows[:-1])
    i0, i1, j0, j1 = windows[-1]
    assert max(i1 - i0, j1 - j0) <= 2 * 1024
    d = dense.reshape(-1, 3) / np.linalg.norm(dense.reshape(-1, 3), axis=1, keepdims=True)
    b = d @ cam
    disc = b * b - (cam @ cam - R**2)
    hit = disc > 0  # the top of the image sees the sky
    t = -b[hit] - np.sqrt(disc[hit])
    p = cam + t[:, None] * d[hit]
    xy = site.from_pf(p / np.linalg.norm(p, axis=1, keepdims=True) * R)[:, :2]
    assert 0.5 * hit.size < hit.sum() < hit.size
    assert (_finest_level(windows, 64.0, xy) < len(windows)).all()


def test_window_cut_far_keeps_the_camera_end_around_centres_on_it():
    from lunarsim.terrain.clipmap import _cut

    assert _cut(0, 100, 3, 20) == (0, 20) and _cut(0, 100, 97, 20) == (80, 100)
    assert _cut(0, 100, 50, 20, "around") == (40, 60)  # "far" would keep one end: (0, 20)
    assert _cut(0, 100, 5, 20, "around") == (0, 20) and _cut(0, 100, 99, 20, "around") == (80, 100)
    assert _cut(0, 10, 50, 20, "around") == (0, 10)
    with pytest.raises(InputError, match="cut"):
        r = MOON.radius_m
        frustum_windows(np.zeros((1, 3)) + [r + 1e3, 0, 0], -np.ones((1, 2, 2, 3)), [r, 0, 0], r, 1.0, 100.0,
                        max_cell_px=1.5, cut="middle")


def test_shared_crater_resolution_gives_the_per_level_heights_whatever_came_before():
    # World.patches resolves the union of the levels' craters once: each level's heights,
    # crater ids and catalog equal its own World.patch to float rounding, and its bytes do
    # not depend on what the world (a worker) built before
    from lunarsim.terrain import World

    cfg = {"relief": {"roughness_target": "relief"}, "maturity": {"enabled": False},
           "boulders": {"enabled": False}, "craters": {"d_min_m": 4.0}}
    center = (math.radians(10.0), math.radians(20.0))
    windows = [(-20, 44, -24, 24), (-12, 30, -14, 14), (-8, 18, -8, 8)]
    world = World(cfg, 7)
    resolved = []
    resolve = world.resolve
    world.resolve = lambda pop: resolved.append(len(pop)) or resolve(pop)
    fresh = build_windowed(world, center, 2.0, windows)
    assert len(resolved) == 1  # once for the three levels (per level: 3 times)
    busy = World(cfg, 7)
    busy.patch(center, 900.0, 3.0)  # another frame's patch first (another worker's history)
    busy.patch((center[0] + 1e-3, center[1]), 500.0, 1.0)
    again = build_windowed(busy, center, 2.0, windows)
    single, diffs = World(cfg, 7), []
    for k, (i0, i1, j0, j1) in enumerate(windows):
        r = 2.0 * 2**k
        own = single.patch(center, ((j1 - j0) * r, (i1 - i0) * r), r, offset_m=(0.5 * (j0 + j1) * r, 0.5 * (i0 + i1) * r))
        lv = fresh.levels[k]
        assert lv.heights.tobytes() == again.levels[k].heights.tobytes()
        np.testing.assert_array_equal(lv.crater_ids, own.crater_ids)
        assert lv.lod["craters"] == own.lod["craters"] > 50
        np.testing.assert_allclose(lv.heights, own.heights, rtol=0, atol=1e-3)  # float32 heights [m]
        diffs.append(float(np.max(np.abs(lv.heights - own.heights))))
        np.testing.assert_array_equal(lv.catalog.id, own.catalog.id)
        np.testing.assert_allclose(lv.catalog.depth_m, own.catalog.depth_m, rtol=1e-9, atol=1e-9)
    print("max |shared - per level| [m]:", diffs)
