"""Relief calibrated so that the *whole* terrain has the preset's LOLA roughness.

Rosenburg et al. (2011) measured the roughness of the real surface, craters included: the
median bidirectional slope at a 17 m baseline and the Hurst exponent H of the deviogram
nu(dx) = sqrt(<(z(x + dx) - z(x))^2>). On a cratered surface much of that roughness *is* the
craters, so the fBm relief only supplies the rest (``relief.roughness_target = total``, the
default):

1. The world's own crater layer (no relief, no boulders) is built on four calibration patches
   of 1024 m at baseline / 8 = 2.125 m, 8 km from the site in four directions; its deviogram
   nu_c and its height differences at the baseline are measured.
2. The relief's RMS difference at the baseline, sigma, is the one for which the median of
   |crater difference + N(0, sigma^2)| equals the preset's median slope x baseline (the
   crater differences are heavy-tailed: mostly flat floors and plains, some steep walls).
3. The relief is the preset's power law (A_o = alpha L_o^H down to the cell size) with alpha
   set by that sigma, plus extra amplitude on its long octaves (>= 64 m), fitted
   (non-negative least squares on the octaves' closed-form structure functions) so that the
   whole terrain's deviogram follows nu_t(dx) = nu_t(baseline) (dx / baseline)^H at 4
   baselines to half the outer scale: the long-wavelength relief a crater population lacks
   (regional topography, long-degraded craters). As that relief also steepens the baseline
   slopes, H may be lowered by up to 10 % to keep the median slope (see
   :func:`calibrated_amplitudes`).

Where the craters alone are already as rough as the preset at some lag, the relief adds
nothing there. ``roughness_target = relief`` keeps the plain fBm tuned to the preset on its own.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import nnls

from lunarsim.frames import SiteFrame
from lunarsim.rng import rng_for

from .config import MEDIAN_ABS_GAUSSIAN
from .relief import rho_bar

log = logging.getLogger(__name__)

CAL_EXTENT_M = 2048.0
CAL_CELLS_PER_BASELINE = 4
CAL_OFFSET_M = 8000.0
#: The coarse calibration patch (large lags): extent and cells per baseline.
CAL_COARSE_EXTENT_M = 8192.0
CAL_COARSE_CELLS_PER_BASELINE = 1
#: Lags (in calibration cells) at which the crater deviogram is measured.
CAL_LAGS = np.array([1, 2, 4, 8, 16, 32, 64, 128])
#: Octaves shorter than this (lattice spacing) are the regolith's power law; longer ones up to
#: LARGE_OCTAVE_MAX_M are fitted (the relief the crater population lacks: regional
#: topography, long-degraded craters); longer still are left out.
SMALL_OCTAVE_M = 8.0
LARGE_OCTAVE_MAX_M = 256.0


def _measure(patch, lags: NDArray, k: int) -> tuple[NDArray, NDArray]:
    """(mean squared differences at ``lags`` cells, differences at ``k`` cells) of a patch's
    surface (curvature and best-fit plane removed), along rows and columns."""
    h = _surface(patch)
    h = h - _plane(h)
    sq = np.array([np.mean(np.concatenate([(h[:, m:] - h[:, :-m]).ravel(), (h[m:] - h[:-m]).ravel()]) ** 2)
                   for m in lags])
    return sq, np.concatenate([(h[:, k:] - h[:, :-k]).ravel(), (h[k:] - h[:-k]).ravel()])


def crater_roughness(world) -> dict[str, NDArray]:
    """Deviogram and baseline differences of the world's crater layer on the calibration
    patches: four fine ones (1024 m, baseline / 8 cells) 8 km from the site for the baseline
    differences and the small lags, one coarse one (8192 m, baseline / 2 cells) at the site
    for the large lags (the craters below its level of detail add their saturated variance,
    the fine patches' excess at the baseline). ``{"lags_m", "nu_m", "diffs_m"}``."""
    cfg = world.config.relief
    base = cfg.baseline_m
    res = base / CAL_CELLS_PER_BASELINE
    site = SiteFrame.at_latlon(world.config.site_lat_rad, world.config.site_lon_rad, body=world.body)
    sq, diffs = [], []
    for dx, dy in ((1, 0), (0, 1), (-1, 0), (0, -1)):
        c_pf = site.to_pf(np.array([dx * CAL_OFFSET_M, dy * CAL_OFFSET_M, 0.0]))
        m2, d = _measure(world.crater_patch(c_pf, CAL_EXTENT_M, res), CAL_LAGS, CAL_CELLS_PER_BASELINE)
        sq.append(m2)
        diffs.append(d)
    fine = np.mean(sq, axis=0)
    lags_f = CAL_LAGS * res
    kc = CAL_COARSE_CELLS_PER_BASELINE
    res_c = base / kc
    coarse, _ = _measure(world.crater_patch(site.origin_pf, CAL_COARSE_EXTENT_M, res_c), CAL_LAGS, kc)
    lags_c = CAL_LAGS * res_c
    small = max(float(np.interp(base, lags_f, fine)) - float(np.interp(base, lags_c, coarse)), 0.0)
    far = lags_c > lags_f[-1]
    lags = np.concatenate([lags_f, lags_c[far]])
    nu2 = np.concatenate([fine, coarse[far] + small])
    return {"lags_m": lags, "nu_m": np.sqrt(nu2), "diffs_m": np.concatenate(diffs)}


def _surface(patch) -> NDArray[np.float64]:
    """Heights above the sphere (the site-up heights without the curvature drop)."""
    R = float(np.linalg.norm(patch.site.origin_pf))
    x, y = patch.x_m[None, :], patch.y_m[:, None]
    z = patch.heights.astype(np.float64)
    r2 = x * x + y * y
    return (r2 + z * (2 * R + z)) / (np.sqrt(r2 + (R + z) ** 2) + R)


def _plane(h: NDArray) -> NDArray:
    ny, nx = h.shape
    yy, xx = np.mgrid[0:ny, 0:nx]
    A = np.stack([np.ones(h.size), xx.ravel(), yy.ravel()], axis=1)
    coef, *_ = np.linalg.lstsq(A, h.ravel(), rcond=None)
    return (A @ coef).reshape(h.shape)


def relief_sigma_for_median(diffs_m: NDArray, median_m: float, rng: np.random.Generator) -> float:
    """RMS sigma of Gaussian relief differences that, added to the crater differences, gives
    the target median |difference| (0 when the craters alone exceed it)."""
    c = np.asarray(diffs_m, dtype=np.float64)
    g = rng.standard_normal(c.size)

    def med(s: float) -> float:
        return float(np.median(np.abs(c + s * g)))

    if med(0.0) >= median_m:
        return 0.0
    lo, hi = 0.0, max(median_m / 0.6745, 1e-12)
    while med(hi) < median_m:
        hi *= 2.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if med(mid) < median_m else (lo, mid)
    return 0.5 * (lo + hi)


def _median_with(diffs: NDArray, g: NDArray, sigma: float) -> float:
    return float(np.median(np.abs(diffs + sigma * g)))


def calibrated_amplitudes(relief, crater: dict[str, NDArray], rng: np.random.Generator) -> tuple[NDArray, dict]:
    """Octave amplitudes of ``relief`` that complete the crater roughness to the preset's;
    also a summary dict.

    * Regolith octaves (lattice spacing below SMALL_OCTAVE_M): the preset's power law, with
      the amplitude that gives the preset's roughness at small lags,
      nu(dx) = nu_G (dx / baseline)^H, nu_G = baseline tan(median slope) / 0.6745 (scaled down
      only if they alone would make the baseline slopes steeper than the preset's median).
    * The longer octaves (up to LARGE_OCTAVE_MAX_M): non-negative amplitudes fitted so that
      the relief's variance at the baseline is what the median slope needs (sigma, given the
      craters and the regolith octaves) and the whole terrain's deviogram follows
      nu_t(dx) = nu_t(baseline) (dx / baseline)^(kappa H) from 2 baselines to 32 baselines;
      kappa = 1, or the largest value down to 0.9 that keeps the predicted median within 2 %
      of the preset's (long-wavelength relief steepens the baseline slopes too).
    """
    cfg = relief.cfg
    base = cfg.baseline_m
    median_m = math.tan(cfg.median_slope_rad) * base
    c = np.asarray(crater["diffs_m"], dtype=np.float64)
    if c.size > 400_000:
        c = rng.choice(c, 400_000, replace=False)
    gauss = rng.standard_normal(c.size)
    sigma = relief_sigma_for_median(c, median_m, rng)
    lags_c, nu_c = crater["lags_m"], crater["nu_m"]
    nu_c_base = float(np.sqrt(np.mean(np.square(c))))
    H = relief.hurst
    L = relief.wavelengths
    g_base = 2.0 * (1.0 - rho_bar(base / L))
    # regolith octaves: the preset's power law
    nu_g = base * math.tan(cfg.median_slope_rad) / MEDIAN_ABS_GAUSSIAN
    small = L < SMALL_OCTAVE_M
    unit = np.where(small, L**H, 0.0)
    lag0 = float(L[small].max()) / 4 if small.any() else base
    alpha = nu_g * (lag0 / base) ** H / max(math.sqrt(float(np.sum(unit**2 * 2 * (1 - rho_bar(lag0 / L))))), 1e-300)
    sig_small2 = float(np.sum((alpha * unit) ** 2 * g_base))
    if sig_small2 > sigma**2:
        alpha *= sigma / math.sqrt(sig_small2)
        sig_small2 = sigma**2
    mid = (L >= SMALL_OCTAVE_M) & (L <= LARGE_OCTAVE_MAX_M)
    lags = np.geomspace(2 * base, 32 * base, 16)
    nu_c2 = np.exp(np.interp(np.log(lags), np.log(lags_c), np.log(np.maximum(nu_c, 1e-12) ** 2)))
    g = 2.0 * (1.0 - rho_bar((lags[:, None] / L).ravel()).reshape(lags.size, -1))
    fixed2 = (g * (alpha * unit) ** 2).sum(axis=1)
    rest2 = max(sigma**2 - sig_small2, 0.0)
    best = None
    for kappa in np.linspace(1.0, 0.9, 11):
        nu_t_base = math.hypot(nu_c_base, sigma)
        nu_t2 = (nu_t_base * (lags / base) ** (kappa * H)) ** 2
        need = np.maximum(nu_t2 - nu_c2 - fixed2, 0.0)
        # relative residuals; the baseline row (the longer octaves' variance there is
        # sigma^2 minus the regolith's) weighted to hold almost exactly
        A = np.vstack([g[:, mid] / nu_t2[:, None], 30.0 * g_base[None, mid] / max(sigma**2, 1e-12)])
        bvec = np.concatenate([need / nu_t2, [30.0 * rest2 / max(sigma**2, 1e-12)]])
        x, _ = nnls(A, bvec)
        amp = alpha * unit
        amp[mid] = np.sqrt(x)
        sig = math.sqrt(float(np.sum(amp**2 * g_base)))
        med = _median_with(c, gauss, sig)
        best = (amp, kappa, med)
        if med <= 1.02 * median_m:
            break
    amp, kappa, med = best
    summary = {"crater_nu_baseline_m": nu_c_base, "relief_sigma_baseline_m": sigma,
               "regolith_alpha": alpha, "hurst_factor": float(kappa),
               "crater_median_slope_deg": math.degrees(math.atan(float(np.median(np.abs(c))) / base)),
               "predicted_median_slope_deg": math.degrees(math.atan(med / base))}
    return amp, summary


def calibrate(world) -> dict:
    """Set ``world.relief.amplitudes`` from the world's crater roughness; returns the summary."""
    crater = crater_roughness(world)
    rng = rng_for(world.seed, "terrain.relief", 2)
    amp, summary = calibrated_amplitudes(world.relief, crater, rng)
    world.relief.amplitudes = amp
    log.info("relief calibrated to the crater roughness: %s", {k: round(v, 4) for k, v in summary.items()})
    return summary
