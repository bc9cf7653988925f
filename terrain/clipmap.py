"""Multi-resolution terrain for oblique and near-horizon views: nested patches in one mesh.

A :class:`Clipmap` is a stack of patches (:meth:`World.patch`) in one site frame: level 0 is
the finest (cell ``res0``), level k has cells of res0 2^k on the lattice of its cell (node
(i, j) at east j r_k, north i r_k) and covers a rectangular *window* of it
(:data:`Window`) that holds the finer level's with at least one cell to spare. Every level's
nodes fall on nodes of the level below it where they overlap, so the levels join into one
conforming triangle mesh without cracks: level k contributes the ring outside level k-1, and
the coarse cells along the seam are split into three triangles that take in the fine
midpoints. A shared vertex takes the finer level's height and albedo. The crater catalog is
the union of the levels' (the finest level's row for a crater several levels stamp).

:func:`build_clipmap` makes centred squares (``n`` cells, each level twice as wide, out to a
reach); :func:`frustum_windows` fits the windows to what a camera sees, each level only
where its cell is needed (at most ``max_cell_px`` pixels at the slant range of the ground),
and a convex region of that ground outside which the mesh keeps no triangle (``lunarsim
generate``'s oblique frames and ``lunarsim render``'s; ``lunarsim serve`` fits them to every
direction from its camera). Seen from the camera, the cell size then grows with distance
about as the pixel footprint does, so a view to the horizon costs a few windows instead of
one patch fine enough everywhere. :func:`build_windowed` resolves the levels' craters once
(``World.patches``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lunarsim.errors import InputError
from lunarsim.frames import SiteFrame

from .catalog import CraterCatalog
from .patch import HeightPatch, Mesh


@dataclass(frozen=True)
class Clipmap:
    """Nested patches in one site frame, meshed as one surface (duck-types a HeightPatch for
    the renderer: ``to_mesh()``, ``site``, ``resolution_m``, ``albedo``, ``catalog``).

    Attributes
    ----------
    levels : list of HeightPatch
        Finest first; level k has cells of ``resolution_m`` 2^k.
    region_site : (M, 2) float, optional
        Convex polygon (site east, north [m], counter-clockwise) of the ground the views see:
        the mesh keeps the triangles within ``region_margin_m`` (plus their level's cell) of it
        and the vertices they use; None keeps every triangle.
    region_margin_m : float
        See ``region_site``.
    """

    levels: list[HeightPatch]
    region_site: NDArray[np.float64] | None = None
    region_margin_m: float = 0.0
    _mesh: Any = field(default=None, repr=False, compare=False)

    @property
    def site(self):
        return self.levels[0].site

    @property
    def resolution_m(self) -> float:
        """The finest cell size [m]."""
        return float(self.levels[0].resolution_m)

    @property
    def extent_m(self) -> float:
        lv = self.levels[-1]
        return float(np.ptp(lv.x_m))

    @property
    def catalog(self) -> CraterCatalog:
        cats = [lv.catalog for lv in self.levels if lv.catalog is not None and len(lv.catalog)]
        if not cats:
            return CraterCatalog.empty()
        cat = CraterCatalog.concatenate(cats)
        _, first = np.unique(cat.id, return_index=True)  # finest level first in the concatenation
        return cat.subset(first)

    @property
    def crater_ids(self) -> NDArray[np.int64]:
        return np.unique(np.concatenate([lv.crater_ids for lv in self.levels]))

    @property
    def albedo(self) -> NDArray[np.float32] | None:
        if any(lv.albedo is None for lv in self.levels):
            return None
        return self._build()[1]

    def to_mesh(self) -> Mesh:
        return self._build()[0]

    @property
    def vertex_resolution_m(self) -> NDArray[np.float64]:
        """(N,) cell [m] of the level each mesh vertex belongs to (band limit of maps sampled
        at the vertices)."""
        return self._build()[2]

    def _build(self) -> tuple[Mesh, NDArray[np.float32] | None, NDArray[np.float64]]:
        if self._mesh is None:
            object.__setattr__(self, "_mesh", _mesh_of(self.levels, self.region_site, self.region_margin_m))
        return self._mesh


#: A clipmap level's window: node rows (north) ``i0..i1`` and columns (east) ``j0..j1``, both
#: inclusive, of the level's lattice (node (i, j) at east j r_k, north i r_k of the site frame).
Window = tuple[int, int, int, int]


def build_clipmap(world, center: ArrayLike, resolution_m: float, cells: int, extent_max_m: float) -> Clipmap:
    """Levels of ``cells`` cells (a multiple of 4; cells + 1 nodes) from ``resolution_m``
    doubling until a level covers ``extent_max_m`` (the view's reach, e.g. to the horizon).

    Parameters
    ----------
    world : World
    center : (lat_rad, lon_rad) or (3,) planet-fixed point
        Centre of every level (e.g. the ground point below the camera).
    resolution_m : float
        Cell of the finest level [m].
    cells : int
        Cells across each level (a multiple of 4, >= 8).
    extent_max_m : float
        Side the coarsest level must reach [m].
    """
    if isinstance(cells, bool) or int(cells) != cells or cells < 8 or int(cells) % 4:
        raise InputError(f"cells = {cells!r}: expected a multiple of 4, >= 8")
    res = float(resolution_m)
    if not (math.isfinite(res) and res > 0):
        raise InputError(f"resolution_m = {resolution_m!r}: expected a finite number > 0 m")
    if not (math.isfinite(float(extent_max_m)) and extent_max_m > 0):
        raise InputError(f"extent_max_m = {extent_max_m!r}: expected a finite number > 0 m")
    h = int(cells) // 2
    k = 0
    while int(cells) * res * 2**k < extent_max_m and k < 24:
        k += 1
    return build_windowed(world, center, res, [(-h, h, -h, h)] * (k + 1))


def build_windowed(world, center: ArrayLike, resolution_m: float, windows: list[Window], *,
                   region_site: ArrayLike | None = None, region_margin_m: float = 0.0) -> Clipmap:
    """A clipmap whose level k covers ``windows[k]`` of its lattice (cell ``resolution_m``
    2^k, one site frame at ``center``); each window holds the finer one with at least one of
    its own cells on every side (:func:`check_windows`). The levels' craters are resolved
    once for all of them (``World.patches``, where the world has it). ``region_site``, ``region_margin_m``:
    the ground the views see (:class:`Clipmap`; :func:`frustum_windows` returns it)."""
    res = float(resolution_m)
    if not (math.isfinite(res) and res > 0):
        raise InputError(f"resolution_m = {resolution_m!r}: expected a finite number > 0 m")
    check_windows(windows)
    grids = []
    for k, (i0, i1, j0, j1) in enumerate(windows):
        r = res * 2**k
        if (i0 + i1, j0 + j1, i1 - i0) == (0, 0, j1 - j0):  # a centred square
            grids.append(((j1 - j0) * r, r, None))
        else:
            grids.append((((j1 - j0) * r, (i1 - i0) * r), r, (0.5 * (j0 + j1) * r, 0.5 * (i0 + i1) * r)))
    if hasattr(world, "patches"):  # the levels' craters resolved once (World.patches)
        levels = world.patches(center, grids)
    else:
        levels = [world.patch(center, ext, r) if off is None else world.patch(center, ext, r, offset_m=off)
                  for ext, r, off in grids]
    region = None if region_site is None else np.asarray(region_site, dtype=np.float64).reshape(-1, 2)
    return Clipmap(levels, region, float(region_margin_m))


def check_windows(windows: list[Window]) -> None:
    """InputError unless every window is non-empty and holds the finer window (on even
    nodes of the finer lattice) with at least one of its own cells on every side."""
    if not windows:
        raise InputError("windows = []: expected at least one level")
    for k, w in enumerate(windows):
        i0, i1, j0, j1 = (int(v) for v in w)
        if i1 - i0 < 2 or j1 - j0 < 2:
            raise InputError(f"windows[{k}] = {tuple(w)!r}: expected at least 2 cells each way")
        if k == 0:
            continue
        f = [int(v) for v in windows[k - 1]]
        if any(v % 2 for v in f):
            raise InputError(f"windows[{k - 1}] = {tuple(f)!r}: expected even node indices (on the coarser lattice)")
        if not (i0 < f[0] // 2 and f[1] // 2 < i1 and j0 < f[2] // 2 and f[3] // 2 < j1):
            raise InputError(f"windows[{k}] = {tuple(w)!r}: expected it to hold windows[{k - 1}] = {tuple(f)!r} "
                             "(halved) with at least one cell on every side")


#: Ground beyond what the views see that a fitted clipmap's coarsest level covers on every
#: side [m] (terrain that may shade the view: 150 m of relief at 8.5 deg of Sun elevation).
VIEW_MARGIN_M = 1000.0

#: Relief above the site level assumed beyond the horizon [m]: terrain that high stays visible
#: sqrt(2 R h) past the geometric horizon (500 m: 42 km on the Moon), so a clipmap reaching
#: to the horizon reaches that much further.
HORIZON_RELIEF_M = 500.0


def view_reach(position_pf: ArrayLike, dirs_pf: ArrayLike, center_pf: ArrayLike, radius_m: float,
               *, relief_m: float = HORIZON_RELIEF_M) -> tuple[float, NDArray[np.bool_]]:
    """Ground distance [m] from ``center_pf`` to the farthest terrain the rays may see, and
    which rays hit the sphere of ``radius_m`` (the site level).

    A ray that hits is followed to its ground point; a ray that misses (above the horizon)
    may see terrain up to the geometric horizon plus ``sqrt(2 R relief_m)`` beyond it.
    """
    o = np.asarray(position_pf, dtype=np.float64).reshape(3)
    d = np.asarray(dirs_pf, dtype=np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    c = np.asarray(center_pf, dtype=np.float64).reshape(3)
    b = d @ o
    q = float(o @ o) - radius_m**2
    disc = b * b - q
    t_hit = -b - np.sqrt(np.maximum(disc, 0.0))
    hit = (disc >= 0) & (t_hit > 0)
    # a miss: the horizon point (tangent of the sphere) in the ray's vertical plane
    u = o / np.linalg.norm(o)
    dh = d - (d @ u)[:, None] * u
    flat = np.linalg.norm(dh, axis=1) < 1e-12  # straight up: any azimuth
    dh[flat] = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
    dh /= np.linalg.norm(dh, axis=1, keepdims=True)
    phi = math.acos(min(radius_m / float(np.linalg.norm(o)), 1.0))
    horizon = radius_m * (math.cos(phi) * u + math.sin(phi) * dh)
    p = np.where(hit[:, None], o + t_hit[:, None] * d, horizon)
    cos = np.clip((p @ c) / (np.linalg.norm(p, axis=1) * np.linalg.norm(c)), -1.0, 1.0)
    dist = radius_m * np.arccos(cos)
    extra = np.where(hit, 0.0, math.sqrt(2.0 * radius_m * max(relief_m, 0.0)))
    return float(np.max(dist + extra)), hit


#: Relief about the site level [m] the finer clipmap levels allow for: a ray meets the
#: terrain between its hits of the spheres this far above and below the site level, so each
#: level's window covers that stretch of its ground track (the coarsest level reaches
#: HORIZON_RELIEF_M below the site level, and the horizon).
NEAR_RELIEF_M = 150.0


def _sphere_hit(o: NDArray, d: NDArray, radius_m: float) -> tuple[NDArray, NDArray]:
    """First intersection t >= 0 of rays o + t d (unit d) with a sphere; (t, hit) (t = 0 from
    inside it)."""
    b = d @ o
    q = float(o @ o) - radius_m**2
    disc = b * b - q
    if q <= 0:  # inside the sphere: at once
        return np.zeros(b.shape), np.ones(b.shape, dtype=bool)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    hit = (disc >= 0) & (t >= 0)
    return np.where(hit, t, np.inf), hit


def frustum_windows(positions_pf: ArrayLike, dirs_pf: ArrayLike, center_pf: ArrayLike, radius_m: float,
                    resolution_m: float, focal_px: float, *, max_cell_px: float, relief_m: float = NEAR_RELIEF_M,
                    far_relief_m: float = HORIZON_RELIEF_M, pad_cells: int = 2, margin_m: float = 0.0,
                    max_side_cells: int | None = None, cut: str = "far",
                    max_levels: int = 24) -> tuple[list[Window], NDArray[np.float64] | None]:
    """Clipmap windows (finest first) fitted to what the cameras see, and the convex polygon
    (site east, north [m], counter-clockwise) of that ground (None when degenerate): a
    :class:`Clipmap` with it and ``margin_m`` keeps only the triangles there.

    Ground seen at slant range ``t`` gets a cell of at most ``max_cell_px`` pixels there
    (cell <= max_cell_px t / focal_px): level k (cell ``resolution_m`` 2^k) covers the ground
    that every ray may meet while closer than ``2^(k+1) resolution_m focal_px / max_cell_px``
    (where level k+1 would be too coarse), each ray meeting the terrain between its hits of
    the spheres ``radius_m`` +- ``relief_m``; the coarsest level covers every ray's ground track
    from below the camera to its hit of the sphere ``far_relief_m`` below (a ray that misses
    it: to the horizon and ``sqrt(2 R far_relief_m)`` beyond, as :func:`view_reach`) and
    ``margin_m`` more on every side (terrain shading the view). Every window has ``pad_cells``
    of its cells beyond what it must cover, holds the finer one (:func:`check_windows`), and,
    but the coarsest, at most ``max_side_cells`` cells a side (``cut``: "far" cuts it on its
    side away from the cameras, "around" keeps the ``max_side_cells`` centred below them, for
    views all round; the next level covers the rest).

    Parameters
    ----------
    positions_pf : (P, 3) float
        Camera positions (e.g. at shutter open and close), planet-fixed [m].
    dirs_pf : (P, n, m, 3) float
        Rays of each camera through an n x m grid over its image (rows, columns; the border
        included), planet-fixed: between neighbours, the ray where a level's range limit
        crosses is found by bisection.
    center_pf : (3,) float
        Clipmap centre: its site frame holds the lattices.
    radius_m : float
        Radius of the site level [m].
    resolution_m, focal_px : float
        Finest cell [m]; focal length [px].
    """
    pos = np.asarray(positions_pf, dtype=np.float64).reshape(-1, 3)
    grids = np.asarray(dirs_pf, dtype=np.float64)
    if grids.ndim != 4 or grids.shape[0] != pos.shape[0] or grids.shape[3] != 3:
        raise InputError(f"dirs_pf has shape {grids.shape}: expected (P, n, m, 3) for {pos.shape[0]} positions")
    dirs = grids.reshape(pos.shape[0], -1, 3)
    res, f, mcp = float(resolution_m), float(focal_px), float(max_cell_px)
    if not (math.isfinite(mcp) and mcp > 0):
        raise InputError(f"max_cell_px = {max_cell_px!r}: expected a finite number > 0 px")
    if cut not in ("far", "around"):
        raise InputError(f"cut = {cut!r}: expected 'far' or 'around'")
    site = SiteFrame.at_pf(np.asarray(center_pf, dtype=np.float64))
    R = float(radius_m)

    def xy(points_pf):  # ground below points -> site (east, north)
        p = np.asarray(points_pf).reshape(-1, 3)
        return site.from_pf(p / np.linalg.norm(p, axis=1, keepdims=True) * R)[:, :2]

    near, coarse, crossings, far_t = [], [], [], []  # per camera: (o, d, t_near, t_far) of its rays; coarsest only
    for o, d in zip(pos, dirs, strict=True):
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        t_hi, hit_hi = _sphere_hit(o, d, R + relief_m)
        t_lo, hit_lo = _sphere_hit(o, d, R - relief_m)
        t_lo = np.where(hit_lo, t_lo, np.maximum(-(d @ o), 0.0))  # a miss: its lowest point
        ok = hit_hi
        near.append((o, d[ok], t_hi[ok], np.maximum(t_lo[ok], t_hi[ok])))
        crossings.append((o, d.reshape(grids.shape[1:]), t_hi.reshape(grids.shape[1:3])))
        coarse.append(xy(o[None]))  # below the camera
        t_c, hit_c = _sphere_hit(o, d, R - far_relief_m)
        coarse.append(xy(o + t_c[hit_c, None] * d[hit_c]))
        far_t.append(t_c[hit_c])
        if not hit_c.all():  # beyond the horizon: view_reach's far point along the azimuth
            u = o / np.linalg.norm(o)
            dm = d[~hit_c]
            dh = dm - (dm @ u)[:, None] * u
            ln = np.linalg.norm(dh, axis=1, keepdims=True)
            dh = np.where(ln > 1e-12, dh / np.maximum(ln, 1e-300), 0.0)
            s = R * math.acos(min(R / float(np.linalg.norm(o)), 1.0)) + math.sqrt(2.0 * R * max(far_relief_m, 0.0))
            below = xy(o[None])
            coarse.append(below + s * site.vector_from_pf(dh)[:, :2])
            far_t.append(np.array([math.sqrt(max(float(o @ o) - R * R, 0.0)) + math.sqrt(2.0 * R * max(far_relief_m, 0.0))]))
    t_all = np.concatenate([n[3] for n in near] + far_t)
    # the coarsest level: the first whose coarser neighbour the farthest ground would allow
    # (and, with max_side_cells, one at most twice that wide)
    top = 0
    while top < max_levels - 1 and t_all.size and 2 ** (top + 1) * res * f / mcp < t_all.max():
        top += 1
    while True:
        boxes, region = _boxes(top, near, crossings, coarse, xy, pos, res, f, mcp, R + relief_m, pad_cells,
                               margin_m, max_side_cells, cut)
        i0, i1, j0, j1 = boxes[-1]
        if max_side_cells is None or max(i1 - i0, j1 - j0) <= 2 * max_side_cells or top >= max_levels - 1:
            break
        top += 1
    # nest: a window holds the finer one (on its even nodes) with a cell to spare every side
    for k in range(1, len(boxes)):
        fb = boxes[k - 1]
        fb[0], fb[2] = 2 * (fb[0] // 2), 2 * (fb[2] // 2)
        fb[1], fb[3] = 2 * (-(-fb[1] // 2)), 2 * (-(-fb[3] // 2))
        b = boxes[k]
        b[0], b[2] = min(b[0], fb[0] // 2 - 1), min(b[2], fb[2] // 2 - 1)
        b[1], b[3] = max(b[1], fb[1] // 2 + 1), max(b[3], fb[3] // 2 + 1)
    return [tuple(int(v) for v in b) for b in boxes], region


def _hull(points: NDArray) -> NDArray[np.float64] | None:
    """Convex hull (M, 2), counter-clockwise, of 2-D points; None when they are degenerate."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        h = ConvexHull(points)
    except (QhullError, ValueError):
        return None
    return np.ascontiguousarray(points[h.vertices], dtype=np.float64)


def _boxes(top, near, crossings, coarse, xy, pos, res, f, mcp, radius_hi, pad_cells, margin_m, max_side_cells,
           cut="far"):
    """Windows (before nesting) of levels 0..top and the region (see frustum_windows)."""
    boxes, region = [], None
    for k in range(top + 1):
        t_k = 2 ** (k + 1) * res * f / mcp if k < top else np.inf
        pts = []
        for o, d, tn, tf in near:
            sel = tn < t_k
            if sel.any():
                te = np.minimum(tf[sel], t_k)
                for t in (tn[sel], 0.5 * (tn[sel] + te), te):
                    pts.append(xy(o + t[:, None] * d[sel]))
        if k < top:
            for o, dg, tg in crossings:
                pts.append(_crossing_points(o, dg, tg, t_k, radius_hi, xy))
        if k == top:
            pts += coarse
        pts = [q for q in pts if len(q)]
        if not pts:  # nothing this close: the nearest ground seen
            o, d, tn, _ = min(near, key=lambda n: n[2].min() if n[2].size else np.inf) if near else (None,) * 4
            pts = [xy(o + tn.min() * d[np.argmin(tn)][None])] if o is not None and tn.size else coarse
        p = np.concatenate(pts)
        lo, hi = p.min(axis=0), p.max(axis=0)
        if k == top:
            lo, hi = lo - margin_m, hi + margin_m
            region = _hull(p)
        r = res * 2**k
        j0, i0 = (np.floor(lo / r).astype(int) - pad_cells).tolist()
        j1, i1 = (np.ceil(hi / r).astype(int) + pad_cells).tolist()
        if k < top and max_side_cells is not None:  # cut the far side (away from the cameras)
            cam = np.floor(xy(pos).mean(axis=0) / r).astype(int)
            j0, j1 = _cut(j0, j1, int(cam[0]), int(max_side_cells), cut)
            i0, i1 = _cut(i0, i1, int(cam[1]), int(max_side_cells), cut)
        boxes.append([i0, i1, j0, j1])
    return boxes, region


def _crossing_points(o: NDArray, dg: NDArray, tg: NDArray, t_k: float, radius_m: float, xy) -> NDArray:
    """Ground (site east, north) at range ``t_k`` of the rays where the hit range of the sphere
    ``radius_m`` crosses ``t_k`` between grid neighbours (bisection on the interpolated ray)."""
    inc = tg < t_k
    pairs = []
    for ax in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[ax], b[ax] = slice(None, -1), slice(1, None)
        da, db, ia, ib = dg[tuple(a)], dg[tuple(b)], inc[tuple(a)], inc[tuple(b)]
        m = ia != ib
        if m.any():
            inside = np.where(ia[m, None], da[m], db[m])  # the included end
            outside = np.where(ia[m, None], db[m], da[m])
            pairs.append((inside, outside))
    if not pairs:
        return np.zeros((0, 2))
    lo = np.concatenate([p[0] for p in pairs])
    hi = np.concatenate([p[1] for p in pairs])
    for _ in range(30):
        mid = lo + hi
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        t, _ = _sphere_hit(o, mid, radius_m)
        ok = t < t_k
        lo[ok], hi[~ok] = mid[ok], mid[~ok]
    lo /= np.linalg.norm(lo, axis=1, keepdims=True)
    return xy(o + t_k * lo)


def _cut(a: int, b: int, near: int, side: int, how: str = "far") -> tuple[int, int]:
    """Node range [a, b] cut to ``side`` cells, keeping the end nearer to ``near`` ("far") or
    the ``side`` cells centred on ``near``, within [a, b] ("around")."""
    if b - a <= side:
        return a, b
    if how == "around":
        lo = min(max(near - side // 2, a), b - side)
        return lo, lo + side
    if abs(near - a) <= abs(b - near):
        return a, a + side
    return b - side, b


def levels_for(reach_m: float, resolution_m: float, cells: int) -> int:
    """Levels of a clipmap (cell ``resolution_m`` doubling, ``cells`` across) whose coarsest
    level reaches ``reach_m`` from the centre (side >= 2 reach_m)."""
    side0 = float(cells) * float(resolution_m)
    return 1 + max(0, math.ceil(math.log2(max(2.0 * reach_m / side0, 1.0)) - 1e-12))


def _inner(lv: HeightPatch, finer: HeightPatch) -> tuple[int, int, int, int]:
    """The finer level's extent in the coarser level's node indices (lo_i, hi_i, lo_j, hi_j)."""
    r = float(lv.resolution_m)
    lo_j, hi_j = ((finer.x_m[[0, -1]] - lv.x_m[0]) / r).round().astype(int)
    lo_i, hi_i = ((finer.y_m[[0, -1]] - lv.y_m[0]) / r).round().astype(int)
    ny, nx = lv.heights.shape
    if not (0 < lo_i < hi_i < ny - 1 and 0 < lo_j < hi_j < nx - 1):
        raise InputError(f"clipmap level of cell {r:g} m: expected it to hold the finer level with at least "
                         "one cell on every side")
    return int(lo_i), int(hi_i), int(lo_j), int(hi_j)


def _outside(points: NDArray, polygon: NDArray) -> NDArray[np.float64]:
    """Largest signed distance of points (N, 2) beyond the edges of a convex counter-clockwise
    polygon (<= 0 inside; outside, at most the distance to it)."""
    a = np.asarray(polygon, dtype=np.float64)
    e = np.roll(a, -1, axis=0) - a
    n = np.column_stack([e[:, 1], -e[:, 0]]) / np.linalg.norm(e, axis=1, keepdims=True)
    c = np.sum(n * a, axis=1)
    x, y = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])
    out = np.full(x.shape, -np.inf)
    d = np.empty_like(out)
    for (nx, ny), ck in zip(n, c, strict=True):  # one edge at a time: no (N, M) array
        np.multiply(x, nx, out=d)
        d += ny * y
        d -= ck
        np.maximum(out, d, out=out)
    return out


def _mesh_of(levels: list[HeightPatch], region: NDArray | None = None,
             margin_m: float = 0.0) -> tuple[Mesh, NDArray[np.float32] | None, NDArray[np.float64]]:
    """One conforming mesh of the nested levels (see the module docstring), the triangles
    beyond ``margin_m`` (+ their level's cell diagonal) of the convex ``region`` left out; with
    the vertices' albedo and their level's cell."""
    verts, alb, faces, normals, cell = [], [], [], [], []
    count = 0
    index_prev = None  # node index map of the previous (finer) level: (ny, nx) -> vertex or -1
    for k, lv in enumerate(levels):
        ny, nx = lv.heights.shape
        idx = np.full((ny, nx), -1, dtype=np.int64)
        inner = None
        if k == 0:
            own = np.ones((ny, nx), dtype=bool)
        else:
            # the previous level spans these nodes (inclusive): it already has their vertices
            inner = _inner(lv, levels[k - 1])
            lo_i, hi_i, lo_j, hi_j = inner
            covered = np.zeros((ny, nx), dtype=bool)
            covered[lo_i:hi_i + 1, lo_j:hi_j + 1] = True
            # shared seam nodes take the finer vertex
            idx[lo_i:hi_i + 1, lo_j:hi_j + 1] = index_prev[::2, ::2]
            own = ~covered
        oi, oj = np.nonzero(own)
        idx[oi, oj] = count + np.arange(oi.size)
        count += oi.size
        verts.append(np.column_stack([lv.x_m[oj], lv.y_m[oi], lv.heights[oi, oj].astype(np.float64)]))
        cell.append(np.full(oi.size, float(lv.resolution_m)))
        h = lv.heights.astype(np.float64)  # normals of the level's own grid, as HeightPatch.to_mesh
        gy, gx = np.gradient(h, lv.y_m, lv.x_m)
        nrm = np.stack([-gx[oi, oj], -gy[oi, oj], np.ones(oi.size)], axis=-1)
        normals.append((nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)).astype(np.float32))
        if lv.albedo is not None:
            alb.append(lv.albedo[oi, oj])
        keep = None
        if region is not None:  # every point of the region keeps the cells of its finest level
            xc, yc = 0.5 * (lv.x_m[1:] + lv.x_m[:-1]), 0.5 * (lv.y_m[1:] + lv.y_m[:-1])
            xx, yy = np.meshgrid(xc, yc)
            tol = margin_m + math.sqrt(2.0) * float(lv.resolution_m)
            keep = (_outside(np.column_stack([xx.ravel(), yy.ravel()]), region) <= tol).reshape(xx.shape)
        faces.append(_level_faces(idx, None if k == 0 else index_prev, inner, keep))
        index_prev = idx
    v = np.concatenate(verts)
    # counter-clockwise seen from above (normals up): the grid's own quads are by construction,
    # the seam triangles whatever their corner order above
    for plain_seam in faces:
        sf = plain_seam[1]
        e1 = v[sf[:, 1], :2] - v[sf[:, 0], :2]
        e2 = v[sf[:, 2], :2] - v[sf[:, 0], :2]
        flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
        sf[flip] = sf[flip][:, [0, 2, 1]]
    f = np.concatenate([part for pair in faces for part in pair])
    alb = [np.concatenate(alb)] if len(alb) == len(levels) else []
    normals = [np.concatenate(normals)]
    cell = np.concatenate(cell)
    if region is not None:  # only the vertices the kept triangles use, in their order
        used = np.zeros(len(v), dtype=bool)
        used[f.ravel()] = True
        new = np.cumsum(used) - 1
        v, f = v[used], new[f]
        normals = [normals[0][used]]
        alb = [a[used] for a in alb]
        cell = cell[used]
    f = f.astype(np.int32)
    albedo = alb[0].astype(np.float32) if alb else None
    return Mesh(vertices=v, faces=f, vertex_normals=normals[0]), albedo, cell


def _level_faces(idx: NDArray[np.int64], finer: NDArray[np.int64] | None,
                 inner: tuple[int, int, int, int] | None,
                 keep: NDArray[np.bool_] | None = None) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Triangles of one level's grid cells outside the finer level (all cells for level 0),
    counter-clockwise seen from above; cells along the seam take in the fine midpoints.
    ``inner``: the finer level's nodes in ours (lo_i, hi_i, lo_j, hi_j), inclusive; ``keep``:
    (ny - 1, nx - 1) the cells to mesh (default all). Returns the grid's own triangles
    (counter-clockwise) and the seam's (in any corner order)."""
    ny, nx = idx.shape
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]  # (i,j), (i,j+1), (i+1,j+1), (i+1,j)
    none = np.zeros((0, 3), dtype=np.int64)
    if finer is None:
        if keep is None:
            return np.concatenate([np.stack([a.ravel(), b.ravel(), d.ravel()], -1),
                                   np.stack([b.ravel(), c.ravel(), d.ravel()], -1)]), none
        return np.concatenate([np.stack([a[keep], b[keep], d[keep]], -1),
                               np.stack([b[keep], c[keep], d[keep]], -1)]), none
    lo_i, hi_i, lo_j, hi_j = inner
    plain = np.ones((ny - 1, nx - 1), dtype=bool) if keep is None else keep.copy()
    plain[lo_i:hi_i, lo_j:hi_j] = False  # covered by the finer level
    # the cells along the seam are split below: not plain quads
    plain[lo_i - 1, lo_j:hi_j] = plain[hi_i, lo_j:hi_j] = False
    plain[lo_i:hi_i, lo_j - 1] = plain[lo_i:hi_i, hi_j] = False
    seam = []

    def fine(i, j):  # our node (i, j) on the seam -> the finer level's node
        return finer[2 * (i - lo_i), 2 * (j - lo_j)]

    def mid(i0, j0, i1, j1):  # fine midpoint between our seam nodes
        return finer[(i0 - lo_i) + (i1 - lo_i), (j0 - lo_j) + (j1 - lo_j)]

    def kept(i, j):  # our cell (i, j) is meshed
        return keep is None or bool(keep[i, j])

    for j in range(lo_j, hi_j):  # south edge (row lo_i) and north edge (row hi_i)
        m = mid(lo_i, j, lo_i, j + 1)
        # cell below the south edge: rows lo_i-1..lo_i; its top edge is the seam
        if kept(lo_i - 1, j):
            seam += [(idx[lo_i - 1, j], idx[lo_i - 1, j + 1], m), (idx[lo_i - 1, j], m, fine(lo_i, j)),
                     (idx[lo_i - 1, j + 1], fine(lo_i, j + 1), m)]
        m = mid(hi_i, j, hi_i, j + 1)
        if kept(hi_i, j):
            seam += [(idx[hi_i + 1, j + 1], idx[hi_i + 1, j], m), (fine(hi_i, j), m, idx[hi_i + 1, j]),
                     (m, fine(hi_i, j + 1), idx[hi_i + 1, j + 1])]
    for i in range(lo_i, hi_i):  # west edge (column lo_j) and east edge (column hi_j)
        m = mid(i, lo_j, i + 1, lo_j)
        if kept(i, lo_j - 1):
            seam += [(idx[i + 1, lo_j - 1], idx[i, lo_j - 1], m), (idx[i, lo_j - 1], fine(i, lo_j), m),
                     (m, fine(i + 1, lo_j), idx[i + 1, lo_j - 1])]
        m = mid(i, hi_j, i + 1, hi_j)
        if kept(i, hi_j):
            seam += [(idx[i, hi_j + 1], idx[i + 1, hi_j + 1], m), (fine(i, hi_j), idx[i, hi_j + 1], m),
                     (m, idx[i + 1, hi_j + 1], fine(i + 1, hi_j))]
    return (np.concatenate([np.stack([a[plain], b[plain], d[plain]], -1), np.stack([b[plain], c[plain], d[plain]], -1)]),
            np.asarray(seam, dtype=np.int64).reshape(-1, 3))
