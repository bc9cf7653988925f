"""Brightness that follows geology: optical maturity of craters (an albedo multiplier).

Fresh craters excavate immature regolith: their interiors, proximal ejecta and, for the
youngest, rays are brighter than the space-weathered surface around them, and they fade as
the regolith matures. Per crater of clock age t and diameter D the brightening is

    A = fresh_brightening min(1, sqrt(D / 200 m)) exp(-t / tau(D)),  tau(D) = timescale min(1, D / 1 km),

(small craters throw thin, patchy ejecta that mixes with the mature surface, and it is gardened
sooner: project assumptions, documented in ``terrain.maturity``),

spread as 1 inside the rim and (r/R)^-3 over the ejecta to 3 R (tapered to 0 at 4 R), made
lopsided by up to +-40 % (oblique impacts); craters of at least ``ray_min_diameter_m`` with
A > ray_min_brightening add ``rays`` rays (random azimuths, widths of 2-8 deg, amplitudes
0.5-2 R / r, lengths 0.3-1 x ray_extent radii) drawn from the crater's own stream
``rng_for(seed, "terrain.albedo", 2, id_hi, id_lo)``. A share ``dark_halo_fraction`` of the
craters darken instead (dark-halo craters that excavated darker material). The patch carries
the multiplier 1 + sum A x shape, with the sum saturating softly at +1.2 (and -0.5) where halos
overlap; the renderer multiplies it into the
mare/highland albedo (``render.photometry.albedo_map``). It is a function of position like the
heights (intrinsic crater geometry, fixed crater order).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lunarsim.rng import generators_for

from . import kernels
from . import population as popm

HALO_END = 4.0
#: Craters smaller than this have proportionally fainter halos (as sqrt(D / FULL_HALO_M)).
FULL_HALO_M = 200.0
MIN_AMPLITUDE = 0.02
TILE = 16


def _unit_hash(ids: NDArray[np.int64]) -> NDArray[np.float64]:
    """A uniform number in [0, 1) per id (splitmix64 finaliser): deterministic per crater."""
    z = ids.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def brightening(cfg, d_m: NDArray, age_gyr: NDArray, ids: NDArray) -> NDArray[np.float64]:
    """Current brightening A of craters (negative for dark-halo craters)."""
    d = np.asarray(d_m, dtype=np.float64)
    tau = cfg.timescale_gyr * np.minimum(1.0, d / 1000.0)
    a = cfg.fresh_brightening * np.minimum(1.0, np.sqrt(d / FULL_HALO_M)) * np.exp(-np.asarray(age_gyr) / tau)
    dark = _unit_hash(np.asarray(ids, dtype=np.int64)) < cfg.dark_halo_fraction
    return np.where(dark, -0.5 * a, a)


def albedo_on_grid(world, cs: popm.CraterSet, sel: NDArray, site, x: NDArray, y: NDArray, zs: NDArray,
                   res: float, coefficients=None) -> NDArray[np.float32]:
    """Maturity albedo multiplier (ny, nx) of a patch from its craters ``sel`` (stamping order)."""
    cfg = world.config.maturity
    out = np.zeros((y.size, x.size))
    if not cfg.enabled or cfg.fresh_brightening == 0 or sel.size == 0:
        return np.ones(out.shape, dtype=np.float32)
    amp = brightening(cfg, cs.pop.d[sel], cs.pop.age_gyr[sel], cs.pop.id[sel])
    keep = np.abs(amp) >= MIN_AMPLITUDE
    sel, amp = sel[keep], amp[keep]
    if sel.size == 0:
        return np.ones(out.shape, dtype=np.float32)
    big = cs.pop.d[sel] >= cfg.ray_min_diameter_m
    rayed = np.nonzero((amp > cfg.ray_min_brightening) & big)[0] if cfg.rays > 0 else np.zeros(0, np.int64)
    win = np.full(sel.size, HALO_END)
    n_r = max(int(cfg.rays), 1)
    ray_phi = np.zeros((max(rayed.size, 1), n_r))
    ray_w = np.ones((max(rayed.size, 1), n_r))
    ray_len = np.zeros((max(rayed.size, 1), n_r))
    ray_amp = np.zeros((max(rayed.size, 1), n_r))
    n_rays = np.zeros(max(rayed.size, 1), dtype=np.int64)
    ray_of = np.full(sel.size, -1, dtype=np.int64)
    if rayed.size:
        ids = cs.pop.id[sel[rayed]]
        keys = np.stack([np.full_like(ids, 2), ids >> 31, ids & 0x7FFFFFFF], axis=-1)
        for r_i, g in enumerate(generators_for(world.seed, "terrain.albedo", keys)):
            u = g.random((cfg.rays, 4))
            ray_phi[r_i] = 2 * np.pi * u[:, 0] - np.pi
            ray_w[r_i] = np.radians(2.0 + 6.0 * u[:, 1])
            ray_len[r_i] = cfg.ray_extent * (0.3 + 0.7 * u[:, 2])
            ray_amp[r_i] = 0.5 + 1.5 * u[:, 3]
        n_rays[:] = cfg.rays
        ray_of[rayed] = np.arange(rayed.size)
        win[rayed] = np.maximum(HALO_END, ray_len.max(axis=1))
    h = _unit_hash(cs.pop.id[sel] ^ np.int64(0x5DEECE66D))
    skew = np.column_stack([0.4 * h, 2 * np.pi * _unit_hash(cs.pop.id[sel] ^ np.int64(0x2545F491))])
    if coefficients is None:
        A, B, c = popm.ellipse_coefficients(cs, sel, site, world.radius_m)
    else:
        A, B, c = (v[sel] for v in coefficients)
    z = np.zeros(sel.size)
    P, _ = kernels.pack_craters(A, B, win, c[:, 0], c[:, 1], cs.a[sel] * win * 1.01 + 2 * res, z, z, z, z,
                                np.zeros(sel.size, np.int32), np.full(sel.size, -1, np.int32), cs.rank[sel],
                                world.radius_m)
    near = (P[:, kernels.C_CX] + P[:, kernels.C_HW] >= x[0]) & (P[:, kernels.C_CX] - P[:, kernels.C_HW] <= x[-1]) & \
           (P[:, kernels.C_CY] + P[:, kernels.C_HW] >= y[0]) & (P[:, kernels.C_CY] - P[:, kernels.C_HW] <= y[-1])
    P = np.ascontiguousarray(P[near])
    ptr, idx = kernels.tile_lists(P, float(y[0]), res, y.size, TILE)
    kernels.stamp_brightness(out, zs, float(x[0]), float(y[0]), res, P, amp[near], win[near],
                             np.ascontiguousarray(skew[near]), ray_of[near], ray_phi, ray_w, ray_len, ray_amp,
                             n_rays, ptr, idx, TILE)
    return (1.0 + _saturate(out)).astype(np.float32)


#: Overlapping halos and rays saturate at a brightening of SATURATION (fresh, immature
#: regolith is at most ~2.2x the mature albedo), dark halos at -0.5; below KNEE (one fresh
#: crater's brightening) the sum is kept as it is.
SATURATION, KNEE = 1.2, 0.8


def _saturate(b: NDArray) -> NDArray:
    """Soft limit of summed brightening b (in place): b up to KNEE, then -> SATURATION (or -0.5)."""
    span = SATURATION - KNEE
    hi = np.nonzero(b > KNEE)
    b[hi] = KNEE + span * -np.expm1(-(b[hi] - KNEE) / span)
    lo = np.nonzero(b < 0)
    b[lo] = 0.5 * np.expm1(b[lo] / 0.5)
    return b
