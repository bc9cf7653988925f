"""Multi-resolution terrain for oblique and near-horizon views: nested patches in one mesh.

A :class:`Clipmap` is a stack of square patches (:meth:`World.patch`) in one site frame:
level 0 is the finest (cell ``res0``, ``n`` cells across), level k has cells of res0 2^k and
covers a square twice as wide, out to ``extent_max``. Every level's nodes fall on nodes of the
level below it where they overlap (odd node counts, centred grids), so the levels join into one
conforming triangle mesh without cracks: level k contributes the ring outside level k-1, and
the coarse cells along the seam are split into three triangles that take in the fine
midpoints. A shared vertex takes the finer level's height and albedo. The crater catalog is
the union of the levels' (the finest level's row for a crater several levels stamp).

Seen from the camera, the cell size then grows with distance about as the pixel footprint
does, so a view to the horizon costs a few levels of ``n`` x ``n`` nodes instead of one
patch fine enough everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lunarsim.errors import InputError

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
    """

    levels: list[HeightPatch]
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

    def _build(self) -> tuple[Mesh, NDArray[np.float32] | None]:
        if self._mesh is None:
            object.__setattr__(self, "_mesh", _mesh_of(self.levels))
        return self._mesh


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
    n = int(cells)
    levels = []
    k = 0
    while True:
        r = res * 2**k
        levels.append(world.patch(center, n * r, r))
        if n * r >= extent_max_m or k >= 24:
            break
        k += 1
    return Clipmap(levels)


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


def levels_for(reach_m: float, resolution_m: float, cells: int) -> int:
    """Levels of a clipmap (cell ``resolution_m`` doubling, ``cells`` across) whose coarsest
    level reaches ``reach_m`` from the centre (side >= 2 reach_m)."""
    side0 = float(cells) * float(resolution_m)
    return 1 + max(0, math.ceil(math.log2(max(2.0 * reach_m / side0, 1.0)) - 1e-12))


def _mesh_of(levels: list[HeightPatch]) -> tuple[Mesh, NDArray[np.float32] | None]:
    """One conforming mesh of the nested levels (see the module docstring)."""
    verts, alb, faces, normals = [], [], [], []
    count = 0
    index_prev = None  # node index map of the previous (finer) level: (ny, nx) -> vertex or -1
    for k, lv in enumerate(levels):
        ny, nx = lv.heights.shape
        idx = np.full((ny, nx), -1, dtype=np.int64)
        if k == 0:
            own = np.ones((ny, nx), dtype=bool)
        else:
            # the previous level spans these nodes (inclusive): it already has their vertices
            pny, pnx = index_prev.shape
            half = (pnx - 1) // 4  # previous level: (pnx - 1) fine cells = (pnx - 1) / 2 of ours
            ci, cj = (ny - 1) // 2, (nx - 1) // 2
            inner = np.zeros((ny, nx), dtype=bool)
            inner[ci - half:ci + half + 1, cj - half:cj + half + 1] = True
            # shared seam nodes take the finer vertex
            si, sj = np.nonzero(inner)
            fi, fj = 2 * (si - (ci - half)), 2 * (sj - (cj - half))
            idx[si, sj] = index_prev[fi, fj]
            own = ~inner
        oi, oj = np.nonzero(own)
        idx[oi, oj] = count + np.arange(oi.size)
        count += oi.size
        verts.append(np.column_stack([lv.x_m[oj], lv.y_m[oi], lv.heights[oi, oj].astype(np.float64)]))
        h = lv.heights.astype(np.float64)  # normals of the level's own grid, as HeightPatch.to_mesh
        gy, gx = np.gradient(h, lv.y_m, lv.x_m)
        nrm = np.stack([-gx[oi, oj], -gy[oi, oj], np.ones(oi.size)], axis=-1)
        normals.append((nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)).astype(np.float32))
        if lv.albedo is not None:
            alb.append(lv.albedo[oi, oj])
        faces.append(_level_faces(idx, None if k == 0 else index_prev))
        index_prev = idx
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    # counter-clockwise seen from above (normals up), whatever the corner order above
    e1 = v[f[:, 1], :2] - v[f[:, 0], :2]
    e2 = v[f[:, 2], :2] - v[f[:, 0], :2]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    f = f.astype(np.int32)
    albedo = np.concatenate(alb).astype(np.float32) if len(alb) == len(levels) else None
    return Mesh(vertices=v, faces=f, vertex_normals=np.concatenate(normals)), albedo


def _level_faces(idx: NDArray[np.int64], finer: NDArray[np.int64] | None) -> NDArray[np.int64]:
    """Triangles of one level's grid cells outside the finer level (all cells for level 0),
    counter-clockwise seen from above; cells along the seam take in the fine midpoints."""
    ny, nx = idx.shape
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]  # (i,j), (i,j+1), (i+1,j+1), (i+1,j)
    if finer is None:
        cell = np.ones((ny - 1, nx - 1), dtype=bool)
    else:
        pn = finer.shape[1]
        half = (pn - 1) // 4
        ci, cj = (ny - 1) // 2, (nx - 1) // 2
        cell = np.ones((ny - 1, nx - 1), dtype=bool)
        cell[ci - half:ci + half, cj - half:cj + half] = False  # covered by the finer level
    keep = cell
    tri = [np.stack([a[keep], b[keep], d[keep]], -1), np.stack([b[keep], c[keep], d[keep]], -1)]
    out = np.concatenate(tri)
    if finer is None:
        return out
    # seam cells: split the quad along its inner edge's midpoint (a fine node)
    pn = finer.shape[1]
    half = (pn - 1) // 4
    ci, cj = (ny - 1) // 2, (nx - 1) // 2
    lo_i, hi_i, lo_j, hi_j = ci - half, ci + half, cj - half, cj + half  # inner square in our nodes
    seam = []

    def fine(i, j):  # our node (i, j) on the seam -> the finer level's node
        return finer[2 * (i - lo_i), 2 * (j - lo_j)]

    def mid(i0, j0, i1, j1):  # fine midpoint between our seam nodes
        return finer[(i0 - lo_i) + (i1 - lo_i), (j0 - lo_j) + (j1 - lo_j)]

    for j in range(lo_j, hi_j):  # south edge (row lo_i) and north edge (row hi_i)
        m = mid(lo_i, j, lo_i, j + 1)
        # cell below the south edge: rows lo_i-1..lo_i; its top edge is the seam
        seam += [(idx[lo_i - 1, j], idx[lo_i - 1, j + 1], m), (idx[lo_i - 1, j], m, fine(lo_i, j)),
                 (idx[lo_i - 1, j + 1], fine(lo_i, j + 1), m)]
        m = mid(hi_i, j, hi_i, j + 1)
        seam += [(idx[hi_i + 1, j + 1], idx[hi_i + 1, j], m), (fine(hi_i, j), m, idx[hi_i + 1, j]),
                 (m, fine(hi_i, j + 1), idx[hi_i + 1, j + 1])]
    for i in range(lo_i, hi_i):  # west edge (column lo_j) and east edge (column hi_j)
        m = mid(i, lo_j, i + 1, lo_j)
        seam += [(idx[i + 1, lo_j - 1], idx[i, lo_j - 1], m), (idx[i, lo_j - 1], fine(i, lo_j), m),
                 (m, fine(i + 1, lo_j), idx[i + 1, lo_j - 1])]
        m = mid(i, hi_j, i + 1, hi_j)
        seam += [(idx[i, hi_j + 1], idx[i + 1, hi_j + 1], m), (fine(i, hi_j), idx[i, hi_j + 1], m),
                 (m, idx[i + 1, hi_j + 1], fine(i + 1, hi_j))]
    # the cells along the seam were triangulated above as plain quads: drop those
    ring = np.zeros((ny - 1, nx - 1), dtype=bool)
    ring[lo_i - 1, lo_j:hi_j] = ring[hi_i, lo_j:hi_j] = True
    ring[lo_i:hi_i, lo_j - 1] = ring[lo_i:hi_i, hi_j] = True
    plain = keep & ~ring
    out = np.concatenate([np.stack([a[plain], b[plain], d[plain]], -1), np.stack([b[plain], c[plain], d[plain]], -1),
                          np.asarray(seam, dtype=np.int64).reshape(-1, 3)])
    return out
