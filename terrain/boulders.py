"""Boulders: rock fields on young craters' ejecta, and a sparse background.

* Ejecta fields: a crater at least ``min_host_crater_m`` across (deep enough to excavate
  blocks from below the regolith) scatters boulders over its walls and continuous ejecta,
  rho in [0.6, 2] R, at ``ejecta_enhancement x exp(-age / lifetime)`` times the size-frequency
  distribution N(>=D) = C D^K per m^2 (NASA synthterrain / VIPER: nominal 3.0e-4 D^-2.482,
  low 1.0e-4 D^-1.75457, high 2.0e-3 D^-2.6607): boulders are broken down in ~40-300 Myr,
  so only young craters keep rocky ejecta. The largest block of a crater of diameter D is
  0.29 D^0.66 m (Bart & Melosh 2010).
* Background: ``background_fraction`` of that SFD anywhere (isolated blocks).

Both are sampled per world-map cell of 256 x 2^b m and size band b, each from its own stream
(:func:`boulder_population`), so a boulder exists whichever patch asks for it.

A boulder of diameter d is a half-spheroid bump of height ``height_ratio x d``; only boulders
of at least ``lod_min_cells`` cells are added (:func:`lunarsim.terrain.kernels.stamp_bumps`:
rows in parallel, each node summing its boulders in a fixed order).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from lunarsim.rng import generators_for, zigzag

from . import kernels

SFD = {"nominal": (3.0e-4, -2.482), "low": (1.0e-4, -1.75457), "high": (2.0e-3, -2.6607)}
CELL_DIAMETERS = 256.0
RING_IN, RING_OUT = 0.6, 2.0


def _sample_d(u, lo, hi, k):
    return (lo**k + u * (hi**k - lo**k)) ** (1.0 / k)


def largest_block_m(crater_d_m: NDArray) -> NDArray[np.float64]:
    """Largest boulder of a crater of diameter D [m]: 0.29 D^0.66 (Bart & Melosh 2010)."""
    return 0.29 * np.asarray(crater_d_m, dtype=np.float64) ** 0.66


def boulder_population(world, box: tuple[float, float, float, float], d_lo: float) -> NDArray[np.float64]:
    """Boulders (X, Y, d) (n, 3) [m, world map] with d >= d_lo that may lie in the map box.

    Per size band b the world map is cut into cells of 256 x 2^b m. The background of a cell
    comes from ``rng_for(seed, "terrain.boulders", 0, b + 16, zigzag(i), zigzag(j))``; the
    field of a young host crater in a cell its ring overlaps from
    ``(1, b + 16, zigzag(i), zigzag(j), id_hi, id_lo)``: a Poisson number of candidates
    uniform over the part of the ring's bounding box in the cell, kept inside the ring
    (0.6-2 R) and no larger than the host's largest block. Only the cells that meet the box
    are drawn, and each draws the same boulders for any box."""
    cfg = world.config.boulders
    c, k = SFD[cfg.model]
    hi_all = cfg.d_max_m
    if d_lo >= hi_all:
        return np.zeros((0, 3))
    hx = hy = hr = henh = hcap = np.zeros(0)
    hid = np.zeros(0, np.int64)
    if world.sfd is not None and cfg.ejecta_enhancement > 0:
        pop = world.population(box, max(cfg.min_host_crater_m, world.config.craters.d_min_m), margin=RING_OUT)
        young = np.nonzero(pop.age_gyr * 1000.0 < 5 * cfg.lifetime_myr)[0]
        hx, hy, hr, hid = pop.X[young], pop.Y[young], pop.d[young] / 2, pop.id[young]
        henh = cfg.ejecta_enhancement * np.exp(-pop.age_gyr[young] * 1000.0 / cfg.lifetime_myr)
        hcap = largest_block_m(pop.d[young])
    pts = []
    for b in range(int(math.floor(math.log2(d_lo))), int(math.floor(math.log2(hi_all))) + 1):
        lo, hi = max(2.0**b, d_lo), min(2.0 ** (b + 1), hi_all)
        if lo >= hi:
            continue
        dens = c * (lo**k - hi**k)
        L = CELL_DIAMETERS * 2.0**b
        ci = range(int(math.floor(box[0] / L)), int(math.floor(box[1] / L)) + 1)
        cj = range(int(math.floor(box[2] / L)), int(math.floor(box[3] / L)) + 1)
        if cfg.background_fraction > 0:
            cells = [(i, j) for i in ci for j in cj]
            keys = np.array([(0, b + 16, zigzag(i), zigzag(j)) for i, j in cells], dtype=np.int64).reshape(-1, 4)
            for (i, j), r in zip(cells, generators_for(world.seed, "terrain.boulders", keys), strict=True):
                n = int(r.poisson(cfg.background_fraction * dens * L * L))
                u = r.random((n, 4))
                X, Y = (i + u[:, 0]) * L, (j + u[:, 1]) * L
                ok = u[:, 2] < world.map.area_factor(X, Y)
                pts.append(np.column_stack([X, Y, _sample_d(u[:, 3], lo, hi, k)])[ok])
        able = np.nonzero(hcap > lo)[0]
        pairs = []  # (host, cell i, cell j, box of the ring's bounding box in the cell)
        for h in able:
            x0, x1 = hx[h] - RING_OUT * hr[h], hx[h] + RING_OUT * hr[h]
            y0, y1 = hy[h] - RING_OUT * hr[h], hy[h] + RING_OUT * hr[h]
            for i in range(max(ci.start, int(math.floor(x0 / L))), min(ci.stop, int(math.floor(x1 / L)) + 1)):
                for j in range(max(cj.start, int(math.floor(y0 / L))), min(cj.stop, int(math.floor(y1 / L)) + 1)):
                    pairs.append((h, i, j, max(x0, i * L), min(x1, (i + 1) * L), max(y0, j * L), min(y1, (j + 1) * L)))
        if not pairs:
            continue
        keys = np.array([(1, b + 16, zigzag(i), zigzag(j), int(hid[h]) >> 31, int(hid[h]) & 0x7FFFFFFF)
                         for h, i, j, *_ in pairs], dtype=np.int64)
        for (h, _, _, ax, bx, ay, by), r in zip(pairs, generators_for(world.seed, "terrain.boulders", keys), strict=True):
            n = int(r.poisson(henh[h] * dens * (bx - ax) * (by - ay)))
            if n == 0:
                continue
            u = r.random((n, 4))
            X, Y = ax + u[:, 0] * (bx - ax), ay + u[:, 1] * (by - ay)
            rho = np.hypot(X - hx[h], Y - hy[h]) / hr[h]
            d = _sample_d(u[:, 2], lo, hi, k)
            keep = (rho >= RING_IN) & (rho <= RING_OUT) & (d <= hcap[h]) & (u[:, 3] < world.map.area_factor(X, Y))
            pts.append(np.column_stack([X, Y, d])[keep])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def add_boulders(world, h: NDArray, site, x: NDArray, y: NDArray, res: float, xy_of) -> int:
    """Add boulders to heights ``h`` (ny, nx) in place; returns the number added."""
    cfg = world.config.boulders
    d_lo = max(cfg.d_min_m, cfg.lod_min_cells * res)
    box = world._patch_box(xy_of, x, y)
    p = boulder_population(world, box, d_lo)
    if p.size == 0:
        return 0
    local = site.from_pf(world.map.unit_from_xy(p[:, 0], p[:, 1]) * world.radius_m)
    bx, by, bd = local[:, 0], local[:, 1], p[:, 2]
    rad = bd / 2
    ok = (bx + rad >= x[0]) & (bx - rad <= x[-1]) & (by + rad >= y[0]) & (by - rad <= y[-1])
    if not np.any(ok):
        return 0
    order = np.lexsort((bd[ok], by[ok], bx[ok]))  # a fixed order of summation
    bx, by, rad = bx[ok][order], by[ok][order], rad[ok][order]
    height = cfg.height_ratio * 2 * rad
    ptr, idx = kernels.tile_rows_of(by, rad, float(y[0]), res, h.shape[0], _TILE)
    kernels.stamp_bumps(h, float(x[0]), float(y[0]), res, bx, by, rad, height, ptr, idx, _TILE)
    return int(bx.size)


_TILE = 16
