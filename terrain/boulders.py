"""Boulders: SFD-driven rocks as small height bumps, clustered on young craters' ejecta.

Background boulders follow N(>=D) = C D^K per m^2 (NASA synthterrain / VIPER: nominal
3.0e-4 D^-2.482, low 1.0e-4 D^-1.75457, high 2.0e-3 D^-2.6607), sampled per world-map cell
and size band from (streams identical to) ``rng_for(seed, "terrain.boulders", 0, band, zigzag(i), zigzag(j))``.
Each crater with D >= ``min_host_crater_m`` adds boulders on its ejecta ring (1-2 R) at
``ejecta_enhancement x exp(-age / lifetime)`` times the background density (stream
``(1, band, id_hi, id_lo)``), since boulders survive only ~40-300 Myr. A boulder is a cosine
bump of height 0.5 D and base diameter D. Only boulders >= ``lod_min_cells`` cells are added.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from lunarsim.rng import generators_for, zigzag

SFD = {"nominal": (3.0e-4, -2.482), "low": (1.0e-4, -1.75457), "high": (2.0e-3, -2.6607)}
CELL_DIAMETERS = 256.0


def _sample_d(u, lo, hi, k):
    return (lo**k + u * (hi**k - lo**k)) ** (1.0 / k)


def add_boulders(world, h: NDArray, site, x: NDArray, y: NDArray, res: float, xy_of) -> int:
    """Add boulders to heights ``h`` (ny, nx) in place; returns the number added."""
    cfg = world.config.boulders
    c, k = SFD[cfg.model]
    d_lo = max(cfg.d_min_m, cfg.lod_min_cells * res)
    if d_lo >= cfg.d_max_m:
        return 0
    box = world._patch_box(xy_of, x, y)
    pts = []
    for b in range(int(math.floor(math.log2(d_lo))), int(math.floor(math.log2(cfg.d_max_m))) + 1):
        lo, hi = max(2.0**b, d_lo), min(2.0 ** (b + 1), cfg.d_max_m)
        if lo >= hi:
            continue
        dens = c * (lo**k - hi**k)
        L = CELL_DIAMETERS * 2.0**b
        cells = [(i, j) for i in range(int(math.floor(box[0] / L)) - 1, int(math.floor(box[1] / L)) + 2)
                 for j in range(int(math.floor(box[2] / L)) - 1, int(math.floor(box[3] / L)) + 2)]
        keys = np.array([(0, b + 16, zigzag(i), zigzag(j)) for i, j in cells], dtype=np.int64).reshape(-1, 4)
        for (i, j), r in zip(cells, generators_for(world.seed, "terrain.boulders", keys), strict=True):
            n = int(r.poisson(dens * L * L))
            u = r.random((n, 4))
            X, Y = (i + u[:, 0]) * L, (j + u[:, 1]) * L
            ok = u[:, 2] < world.map.area_factor(X, Y)
            pts.append(np.column_stack([X, Y, _sample_d(u[:, 3], lo, hi, k)])[ok])
        # ejecta boulders of young craters in the patch
        if world.sfd is not None and cfg.ejecta_enhancement > 0:
            pop = world.population(box, max(cfg.min_host_crater_m, world.config.craters.d_min_m), margin=2.0)
            young = pop.age_gyr * 1000.0 < 5 * cfg.lifetime_myr
            yid = pop.id[young]
            keys = np.stack([np.ones_like(yid), np.full_like(yid, b + 16), yid >> 31, yid & 0x7FFFFFFF], axis=-1)
            gens = generators_for(world.seed, "terrain.boulders", keys)
            for r, cxm, cym, dc, age in zip(gens, pop.X[young], pop.Y[young], pop.d[young],
                                            pop.age_gyr[young], strict=True):
                rc = dc / 2
                lam = cfg.ejecta_enhancement * math.exp(-age * 1000.0 / cfg.lifetime_myr) * dens * 3 * math.pi * rc * rc
                n = int(r.poisson(lam))
                if n == 0:
                    continue
                u = r.random((n, 3))
                rr = rc * np.sqrt(1 + 3 * u[:, 0])  # uniform in area over 1-2 R
                ph = 2 * np.pi * u[:, 1]
                pts.append(np.column_stack([cxm + rr * np.cos(ph), cym + rr * np.sin(ph), _sample_d(u[:, 2], lo, hi, k)]))
    if not pts:
        return 0
    p = np.concatenate(pts)
    # only boulders that may reach the box (margin: the box is sampled on the patch edges)
    pad = 0.01 * max(box[1] - box[0], box[3] - box[2]) + 1.0
    r_b = 0.5 * p[:, 2] + pad
    p = p[(p[:, 0] + r_b >= box[0]) & (p[:, 0] - r_b <= box[1]) & (p[:, 1] + r_b >= box[2]) & (p[:, 1] - r_b <= box[3])]
    if p.size == 0:
        return 0
    local = site.from_pf(world.map.unit_from_xy(p[:, 0], p[:, 1]) * world.radius_m)
    bx, by, bd = local[:, 0], local[:, 1], p[:, 2]
    rad = bd / 2
    ok = (bx + rad >= x[0]) & (bx - rad <= x[-1]) & (by + rad >= y[0]) & (by - rad <= y[-1])
    bx, by, bd, rad = bx[ok], by[ok], bd[ok], rad[ok]
    ny, nx = h.shape
    flat = h.reshape(-1)
    half = np.ceil(rad / res).astype(int)
    for hw in np.unique(half):
        g = half == hw
        off = np.arange(-hw, hw + 1)
        ic = np.rint((by[g] - y[0]) / res).astype(np.int64)
        jc = np.rint((bx[g] - x[0]) / res).astype(np.int64)
        ii = ic[:, None, None] + off[None, :, None]
        jj = jc[:, None, None] + off[None, None, :]
        dist = np.hypot(x[0] + jj * res - bx[g][:, None, None], y[0] + ii * res - by[g][:, None, None])
        t = dist / rad[g][:, None, None]
        m = (t < 1) & (ii >= 0) & (ii < ny) & (jj >= 0) & (jj < nx)
        kk = np.nonzero(m)[0]
        np.add.at(flat, (ii * nx + jj)[m], 0.5 * bd[g][kk] * np.cos(0.5 * np.pi * t[m]) ** 2)
    return int(bx.size)
