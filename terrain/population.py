"""Crater populations: sampling per world-map cell, resolution (overprinting), kernel parameters.

* Sampling (:func:`sample_cell`): band b holds 2^b <= D < 2^(b+1) m; its cells are squares of
  64 x 2^b m on the world map, and cell (i, j) draws from
  ``rng_for(seed, "terrain.craters", b + 16, zigzag(i), zigzag(j))``: a Poisson number of
  craters at the history's sampled density (visible + ghost craters,
  :class:`~lunarsim.terrain.degradation.CraterHistory`), uniform positions on the sphere,
  diameters by inverse CDF, mild ellipticity, ages uniform in rate time. A crater therefore
  exists, with the same id and parameters, whichever patch or catalog query asks for it.
* Resolution (:func:`resolve`): stamping order (oldest first, ties by id); each crater's
  reference level ``cref``, the level of the surface it formed on, is the layer its hosts
  (craters at least twice its size whose window contains its centre) older than it built
  at its centre, each host with its own reference level, evaluated largest first; younger
  hosts lift it (``lift``) or, when its centre lies inside a younger host's cavity
  (rho < 0.9), obliterate it. Everything is evaluated from the analytic (LOD-free) profiles,
  so it is a property of the crater, not of a patch. The population queried for a region
  extends by twice the largest window of each band, enough for every chain of hosts.
* Kernel parameters (:func:`kernel_params`): per crater the coefficients of its ellipse
  coordinates in a site frame, its width bin and window at a resolution, packed for
  :mod:`lunarsim.terrain.kernels`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from lunarsim.frames import SiteFrame

from . import craters as morph
from . import kernels
from .degradation import CraterHistory, visibility_threshold

BAND_OFFSET = 16
CELL_DIAMETERS = 64.0
OBLITERATION_RHO = 0.9
#: Window reach of a band in units of 2^b (the largest semi-axis is 2^b sqrt(q_max)).
WINDOW_REACH = morph.WINDOW_MAX
#: Profiles of the analytic (LOD-free) evaluation are cut where they change the surface by
#: less than this fraction of the crater's fresh depth.
ANALYTIC_TAIL = 1e-3


@dataclass
class Population:
    """Crater population arrays (all length n) of a world-map region."""

    id: NDArray[np.int64]
    X: NDArray[np.float64]
    Y: NDArray[np.float64]
    d: NDArray[np.float64]
    q: NDArray[np.float64]
    angle: NDArray[np.float64]
    age_gyr: NDArray[np.float64]
    tau_gyr: NDArray[np.float64]
    """Age in rate time [rate-Gyr] (sets the degradation)."""

    @classmethod
    def concat(cls, parts: list[Population]) -> Population:
        if not parts:
            z = np.zeros(0)
            return cls(np.zeros(0, np.int64), z, z, z, z, z, z, z)
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))

    def take(self, m) -> Population:
        return Population(*(getattr(self, f.name)[m] for f in fields(self)))

    def __len__(self) -> int:
        return self.id.size


def sample_cell(history: CraterHistory, world_map, b: int, i: int, j: int, rng: np.random.Generator,
                max_axis_ratio: float) -> Population:
    """The craters of cell (i, j) of band b, drawn from that cell's stream ``rng``."""
    L = CELL_DIAMETERS * 2.0**b
    lam = history.band_density(2.0**b, 2.0 ** (b + 1)) * L * L
    n = int(rng.poisson(lam)) if lam > 0 else 0
    if n >= 1 << 15:
        from lunarsim.errors import ConfigError

        raise ConfigError(
            f"terrain.craters: {n} craters in one {L:g} m cell of band {2.0**b:g} m; the SFD is "
            "denser than the catalog ids allow (< 32768 per cell); lower the density or raise d_min_m"
        )
    u = rng.random((n, 7))
    X = (i + u[:, 0]) * L
    Y = (j + u[:, 1]) * L
    keep = (np.hypot(X, Y) < world_map.max_radius_m) & (u[:, 2] < world_map.area_factor(X, Y))
    d = history.sample_diameters(u[:, 3], 2.0**b, 2.0 ** (b + 1))
    q = 1.0 + (max_axis_ratio - 1.0) * u[:, 4] ** 2
    age, tau = history.sample_ages(u[:, 6], d)
    from lunarsim.rng import zigzag

    ids = ((b + BAND_OFFSET) << 57) | (zigzag(i) << 36) | (zigzag(j) << 15)
    return Population(id=np.int64(ids) + np.arange(n, dtype=np.int64), X=X, Y=Y, d=d, q=q,
                      angle=np.pi * u[:, 5], age_gyr=age, tau_gyr=tau).take(keep)


@dataclass
class CraterSet:
    """A resolved population (arrays of length n, population order).

    Attributes
    ----------
    pop : Population
    unit, e_major, e_minor : (n, 3) float64
        Centre direction (planet-fixed unit vector) and the rim ellipse's tangent axes.
    a, b : (n,) float64
        Semi-axes [m].
    kt : (n,) float64
        Degradation k t [m^2].
    rank : (n,) int64
        Stamping order (0 = oldest).
    morph : Morphology
    s_true : (n,) float64
        Analytic total width (diffusion and fresh rounding, no level of detail).
    cref, lift : (n,) float64
        Reference level and later change of the crater layer at the centre [m].
    obliterated : (n,) bool
    depth, rim, crest_rho : (n,) float64
        Analytic measured depth and rim height [m], rim-crest radius / R.
    visible : (n,) bool
        Recognisable: measured d/D at or above the visibility threshold, not obliterated.
    """

    pop: Population
    unit: NDArray[np.float64]
    e_major: NDArray[np.float64]
    e_minor: NDArray[np.float64]
    a: NDArray[np.float64]
    b: NDArray[np.float64]
    kt: NDArray[np.float64]
    rank: NDArray[np.int64]
    morph: morph.Morphology
    s_true: NDArray[np.float64]
    cref: NDArray[np.float64]
    lift: NDArray[np.float64]
    obliterated: NDArray[np.bool_]
    depth: NDArray[np.float64]
    rim: NDArray[np.float64]
    crest_rho: NDArray[np.float64]
    visible: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.pop)

    def take(self, idx: NDArray) -> CraterSet:
        """The craters ``idx`` (in that order) with the values resolved for the whole set
        (a crater's resolution does not depend on which others are taken with it)."""
        idx = np.asarray(idx, dtype=np.int64)
        return CraterSet(pop=self.pop.take(idx), morph=_sub_morph(self.morph, idx),
                         **{f.name: getattr(self, f.name)[idx] for f in fields(self) if f.name not in ("pop", "morph")})


def _axes(world_map, pop: Population) -> tuple[NDArray, NDArray, NDArray]:
    unit = world_map.unit_from_xy(pop.X, pop.Y)
    lat = np.arcsin(np.clip(unit[:, 2], -1, 1))
    lon = np.arctan2(unit[:, 1], unit[:, 0])
    east = np.stack([-np.sin(lon), np.cos(lon), np.zeros_like(lon)], -1)
    north = np.stack([-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)], -1)
    ca, sa = np.cos(pop.angle)[:, None], np.sin(pop.angle)[:, None]
    return unit, ca * east + sa * north, ca * north - sa * east


def site_coords(site: SiteFrame, unit: NDArray, radius_m: float) -> NDArray[np.float64]:
    """Site-frame (x, y, z) of points R x unit on the reference sphere (z: the sphere's drop)."""
    u = np.asarray(unit, dtype=np.float64) * radius_m - np.asarray(site.origin_pf, dtype=np.float64)
    M = site.pf_from_site.as_matrix()
    return np.stack([u[..., 0] * M[0, k] + u[..., 1] * M[1, k] + u[..., 2] * M[2, k] for k in range(3)], axis=-1)


def kernel_params(cs: CraterSet, sel: NDArray, site: SiteFrame, radius_m: float, *,
                  res_m: float | None, tail_m: NDArray | float,
                  cref: NDArray | None = None, coefficients=None) -> tuple[NDArray, NDArray, NDArray]:
    """Kernel parameters (P, I, complex rows) of craters ``sel`` (in the given order) in a
    site frame, at the level of detail of a grid of cell ``res_m`` (None: analytic).
    ``coefficients``: :func:`ellipse_coefficients` of the whole population in this site
    frame, when already computed."""
    sel = np.asarray(sel, dtype=np.int64)
    mo = cs.morph
    r = cs.pop.d[sel] / 2
    lod = 0.0 if res_m is None else morph.cell_sigma(res_m)
    s = morph.total_width(cs.kt[sel], r, lod) if res_m is not None else cs.s_true[sel]
    sub = _sub_morph(mo, sel)
    sb = morph.s_bin(s)
    rows = np.zeros((0, morph.NRHO), dtype=np.float32)
    row = np.full(sel.size, -1, dtype=np.int32)
    if sub.complex_index.size:
        rows = sub.complex_rows(morph.S_GRID[sb[sub.complex_index]])
        row[sub.complex_index] = np.arange(sub.complex_index.size, dtype=np.int32)
    rw = sub.windows(morph.S_GRID[sb], tail_m, rows if sub.complex_index.size else None)
    if coefficients is None:
        A, B, c = ellipse_coefficients(cs, sel, site, radius_m)
    else:
        A, B, c = (v[sel] for v in coefficients)
    hw = cs.a[sel] * rw * 1.01 + 2.0 * (res_m or 0.0)
    P, I = kernels.pack_craters(A, B, rw, c[:, 0], c[:, 1], hw, sub.cd, sub.cr,
                                cs.cref[sel] if cref is None else cref, cs.pop.d[sel], sb, row,
                                cs.rank[sel], radius_m, erase_rho=morph.erase_radius_table()[sb])
    return P, I, np.ascontiguousarray(rows, dtype=np.float32)


def profile_rows(P: NDArray, I: NDArray, crows: NDArray, res_m: float, min_cells: float = 32.0) -> NDArray[np.float64]:
    """Precompute the combined profile rows of the craters whose window is at least
    ``min_cells`` cells in radius (their many nodes read one row instead of two bases):
    sets I[:, I_PROF] and returns the rows (m, NRHO) float64."""
    big = np.nonzero(P[:, kernels.C_HW] >= min_cells * res_m)[0]
    tabs = morph.basis_tables()
    sb = I[big, kernels.I_SB]
    rows = P[big, kernels.C_CD, None] * tabs[sb, morph.BASIS_DEPTH] + P[big, kernels.C_CR, None] * tabs[sb, morph.BASIS_RIM]
    cx = I[big, kernels.I_ROW]
    has = cx >= 0
    rows[has] += crows[cx[has]]
    I[big, kernels.I_PROF] = np.arange(big.size, dtype=np.int32)
    return np.ascontiguousarray(rows, dtype=np.float64)


def ellipse_coefficients(cs: CraterSet, sel: NDArray, site: SiteFrame, radius_m: float) -> tuple[NDArray, NDArray, NDArray]:
    """(A (n, 4), B (n, 4), site coordinates of the centres (n, 3)) of craters ``sel``: their
    normalised ellipse coordinates u = A0 + Ax x + Ay y + Az z, v = B0 + ... at site-frame
    sphere points (x, y, z) (:mod:`lunarsim.terrain.kernels`)."""
    o = np.asarray(site.origin_pf, dtype=np.float64)
    M = site.pf_from_site.as_matrix()  # columns E, N, U
    A = np.empty((sel.size, 4))
    B = np.empty((sel.size, 4))
    for K, e, s in ((A, cs.e_major, cs.a), (B, cs.e_minor, cs.b)):
        v = e[sel]
        inv = 1.0 / s[sel]
        # (n, 3) x (3, 3) by columns: BLAS is slow on tall thin products
        for col, w in enumerate((o, M[:, 0], M[:, 1], M[:, 2])):
            K[:, col] = (v[:, 0] * w[0] + v[:, 1] * w[1] + v[:, 2] * w[2]) * inv
    u = cs.unit[sel] * radius_m - o
    c = np.stack([u[:, 0] * M[0, k] + u[:, 1] * M[1, k] + u[:, 2] * M[2, k] for k in range(3)], axis=-1)
    return A, B, c


def _sub_morph(mo: morph.Morphology, sel: NDArray) -> morph.Morphology:
    sub = morph.Morphology.__new__(morph.Morphology)
    for k in ("d", "w_complex", "depth_fresh", "rim_fresh", "cd", "cr"):
        setattr(sub, k, getattr(mo, k)[sel])
    sub.g = mo.g
    sub.complex_index = np.nonzero(sub.w_complex > 0)[0]
    return sub


def _grid_for(xy: NDArray, cell_m: float, max_cells: int = 1 << 18) -> tuple[float, float, float, int, int]:
    """A square cell grid (x0, y0, g, ncx, ncy) covering points xy (n, 2) with cells of at
    least ``cell_m`` and at most ``max_cells`` cells."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    ext = np.maximum(hi - lo, 1e-6)
    g = max(cell_m, float(np.sqrt(ext[0] * ext[1] / max_cells)), float(ext.max()) / 4096)
    ncx, ncy = int(ext[0] // g) + 1, int(ext[1] // g) + 1
    return float(lo[0]), float(lo[1]), g, ncx, ncy


def point_cells(xy: NDArray, grid: tuple[float, float, float, int, int]) -> NDArray[np.int64]:
    x0, y0, g, ncx, ncy = grid
    i = np.clip(((xy[:, 1] - y0) // g).astype(np.int64), 0, ncy - 1)
    j = np.clip(((xy[:, 0] - x0) // g).astype(np.int64), 0, ncx - 1)
    return i * ncx + j


def resolve(pop: Population, history: CraterHistory, world_map, radius_m: float) -> CraterSet:
    """Resolve a population: geometry, degradation, stamping order, reference levels, lift,
    obliteration, analytic depth/rim and visibility (see the module docstring)."""
    n = len(pop)
    r = pop.d / 2
    a, b = r * np.sqrt(pop.q), r / np.sqrt(pop.q)
    unit, e_maj, e_min = _axes(world_map, pop) if n else (np.zeros((0, 3)),) * 3
    kt = history.kt_m2(pop.d, pop.tau_gyr)
    order = np.lexsort((pop.id, -pop.age_gyr))  # oldest first, ties by id
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    mo = morph.Morphology(pop.d, history.g)
    s_true = morph.total_width(kt, r)
    cs = CraterSet(pop=pop, unit=unit, e_major=e_maj, e_minor=e_min, a=a, b=b, kt=kt, rank=rank, morph=mo,
                   s_true=s_true, cref=np.zeros(n), lift=np.zeros(n), obliterated=np.zeros(n, bool),
                   depth=np.zeros(n), rim=np.zeros(n), crest_rho=np.ones(n), visible=np.zeros(n, bool))
    if n == 0:
        return cs
    _resolve_hosts(cs, order, radius_m)
    cs.depth, cs.rim, cs.crest_rho = mo.measured(s_true)
    thr = visibility_threshold(history.cfg.visible_depth_to_diameter, mo.depth_fresh / pop.d)
    cs.visible = (cs.depth >= thr * pop.d) & ~cs.obliterated
    return cs


def _resolve_hosts(cs: CraterSet, order: NDArray, radius_m: float) -> None:
    """cref, lift, obliterated of every crater, band by band from the largest (a host is at
    least twice its guest's size, so it lies in a higher band and is resolved first)."""
    pop = cs.pop
    centre = np.mean(cs.unit, axis=0)
    site = SiteFrame.at_pf(centre / np.linalg.norm(centre) * radius_m)
    P, I, rows = kernel_params(cs, order, site, radius_m, res_m=None,
                               tail_m=ANALYTIC_TAIL * cs.morph.depth_fresh[order])
    tabs = morph.basis_tables()
    xyz = site_coords(site, cs.unit[order], radius_m)
    band = np.floor(np.log2(pop.d[order])).astype(np.int64)
    cref_col = P[:, kernels.C_CREF]
    cref_col[:] = 0.0
    lift = np.zeros(order.size)
    obl = np.zeros(order.size, dtype=np.bool_)
    for bb in np.unique(band)[::-1]:
        guests = np.nonzero(band == bb)[0]
        hosts = np.nonzero(pop.d[order] >= 2.0 ** (bb + 1))[0]
        if hosts.size == 0:
            continue
        grid = _grid_for(xyz[guests, :2], 2.0 ** (bb + 1))
        ptr, idx = kernels.cell_lists(P, *grid, hosts)
        cells = point_cells(xyz[guests, :2], grid)
        kernels.resolve_guests(guests, xyz[guests, 0], xyz[guests, 1], xyz[guests, 2], cells, P, I, tabs,
                               rows, ptr, idx, cref_col, lift, obl, OBLITERATION_RHO)
    cs.cref[order] = cref_col
    cs.lift[order] = lift
    cs.obliterated[order] = obl
