"""Crater ages and degradation: which craters a surface holds and how worn each one is.

The model is one statement made twice (REFERENCE.md, "Crater populations"): a crater is
*recognisable* (its measured depth/diameter at least ``visible_depth_to_diameter``, default
0.05, or half its fresh d/D for the shallow large complex craters) for a visible lifetime
tau_vis(D), and in equilibrium the recognisable craters are those formed during the last
tau_vis(D), the ratio of the equilibrium's and the production's *differential* densities
(:meth:`~.sfd.CraterSFD.equilibrium_lifetime_gyr`), so that their cumulative density is
N_eq(>=D) where that is below the production, and the production where it is not.

* Degradation is impact-driven topographic diffusion (Fassett & Thomson 2014; Minton et al.
  2019): each crater's profile is the fresh one convolved with a Gaussian of width
  sqrt(2 k t). Because impacts drive it, t is *rate time* (:class:`~.sfd.CraterSFD`): the
  early bombardment wore craters down as much as it made them.
* ``diffusivity = equilibrium`` (default) sets k(D) so that the measured d/D of a crater
  reaches the visibility threshold exactly at tau_vis(D): k = (k t)_vis(D) / tau_vis(D).
  Measured diffusivities are the check: this k is within a factor 0.6-2.2 of Fassett's
  small-crater values from 10 to 100 m (:func:`diffusivity_comparison`). ``fassett`` uses the
  measured values instead, and the recognisable population then follows from them.
* A crater older than its visible lifetime is not removed: it stays in the terrain as subtle
  'ghost' relief until its d/D falls to ``ghost_depth_to_diameter`` (default 0.02, after
  about 2.8 visible lifetimes); the catalog flags it as not visible. Older craters are part of
  the base relief.

So the population sampled per unit area and rate time is the production; each diameter is
sampled over the window [0, tau_max(D)], tau_max = min(surface rate age, ghost lifetime),
with ages uniform in rate time (constant rate, by definition).
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import craters as morph
from .config import CraterConfig
from .sfd import CraterSFD

_PER_OCTAVE = 64
#: Large complex craters are shallow when fresh (d/D 0.04 at 100 km): a crater counts as
#: recognisable down to min(visible_depth_to_diameter, VISIBLE_SHARE x its fresh d/D), and as
#: ghost relief down to min(ghost_depth_to_diameter, GHOST_SHARE x its fresh d/D).
VISIBLE_SHARE, GHOST_SHARE = 0.5, 0.2


def visibility_threshold(depth_to_diameter: float, fresh_depth_to_diameter: ArrayLike) -> NDArray[np.float64]:
    """d/D below which a crater with the given fresh d/D is no longer recognisable."""
    return np.minimum(depth_to_diameter, VISIBLE_SHARE * np.asarray(fresh_depth_to_diameter, dtype=np.float64))


class CraterHistory:
    """Sampling density, ages and degradation state of a surface's craters.

    Parameters
    ----------
    cfg : CraterConfig
    sfd : CraterSFD
    gravity_m_s2 : float
    """

    def __init__(self, cfg: CraterConfig, sfd: CraterSFD, gravity_m_s2: float = morph.LUNAR_G):
        self.cfg = cfg
        self.sfd = sfd
        self.g = float(gravity_m_s2)
        lo, hi = float(cfg.d_min_m), float(cfg.d_max_m)
        n = max(int(np.ceil(np.log2(hi / lo) * _PER_OCTAVE)), 2) + 1
        self._d = np.geomspace(lo, hi, n)
        self._logd = np.log(self._d)
        self._kt_vis = self._kt_table(cfg.visible_depth_to_diameter, VISIBLE_SHARE)
        self._kt_ghost = self._kt_table(cfg.ghost_depth_to_diameter, GHOST_SHARE)
        self._k = self._diffusivity_table()
        self._tau_max = self._tau_max_table()
        # cumulative sampled density S(>= D) per m^2: production increments x window
        rate = sfd.production_rate(self._d)
        inc = rate[:-1] - rate[1:]
        mid = np.sqrt(self._d[:-1] * self._d[1:])
        w = np.interp(np.log(mid), self._logd, self._tau_max)
        self._cum = np.concatenate([np.cumsum((inc * w)[::-1])[::-1], [0.0]])

    # ------------------------------------------------------------------ tables on the D grid
    def _kt_table(self, dd: float, share: float) -> NDArray[np.float64]:
        """k t [m^2] at which the measured d/D of a crater falls to min(dd, share x its fresh
        d/D), on the D grid."""
        d = self._d
        mo = morph.Morphology(d, self.g)
        fresh = mo.depth_fresh / d
        dd = np.minimum(dd, share * fresh)
        frac = dd / fresh
        s = morph.s_for_depth_fraction(frac)
        cx = mo.w_complex > 0
        if np.any(cx):
            logd, logs_dd, ratio = _complex_depth_table(float(d[cx][0]), float(d[cx][-1]), self.g)
            # per grid diameter, the log s at which d/D (decreasing in s) falls to dd
            want = np.interp(logd, self._logd, dd)
            at = np.array([np.interp(-want[i], -ratio[:, i], logs_dd) for i in range(logd.size)])
            s[cx] = np.exp(np.interp(self._logd[cx], logd, at))
        r = d / 2
        kt = 0.5 * np.maximum(s * s - morph.FRESH_ROUNDING**2, 0.0) * r * r
        return np.where(frac >= 1.0, 0.0, kt)

    def _diffusivity_table(self) -> NDArray[np.float64]:
        cfg = self.cfg
        if not cfg.degradation:
            return np.zeros_like(self._d)
        if cfg.diffusivity == "fassett":
            return morph.fassett_diffusivity_m2_myr(self._d, cfg.diffusivity_m2_myr)
        return self._kt_vis / (1000.0 * self.sfd.equilibrium_lifetime_gyr(self._d))

    def _tau_max_table(self) -> NDArray[np.float64]:
        t_surface = self.sfd.surface_rate_age_gyr
        if not self.cfg.degradation:
            # fresh craters never fade: only those in the visible lifetime are kept
            return np.minimum(t_surface, self.sfd.equilibrium_lifetime_gyr(self._d))
        with np.errstate(divide="ignore"):
            life = np.where(self._k > 0, self._kt_ghost / (1000.0 * np.maximum(self._k, 1e-300)), np.inf)
        return np.minimum(t_surface, life)

    def _at(self, table: NDArray, d_m: ArrayLike) -> NDArray[np.float64]:
        return np.interp(np.log(np.asarray(d_m, dtype=np.float64)), self._logd, table)

    # ------------------------------------------------------------------ public
    def diffusivity_m2_myr(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """k(D) [m^2 per rate-Myr]."""
        return self._at(self._k, d_m)

    def kt_visible_m2(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """k t [m^2] at which a crater's measured d/D reaches the visibility threshold."""
        return self._at(self._kt_vis, d_m)

    def visible_lifetime_gyr(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Rate time [rate-Gyr] a crater stays recognisable (inf: always)."""
        k = self.diffusivity_m2_myr(d_m)
        with np.errstate(divide="ignore"):
            return np.where(k > 0, self.kt_visible_m2(d_m) / (1000.0 * np.maximum(k, 1e-300)), np.inf)

    def tau_max_gyr(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Sampling window [rate-Gyr]: craters younger than this are in the terrain."""
        return self._at(self._tau_max, d_m)

    def sampled(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Cumulative density of sampled (visible + ghost) craters S(>= D) per m^2, D <= d_max."""
        logd = np.log(np.clip(np.asarray(d_m, dtype=np.float64), self._d[0], self._d[-1]))
        # piecewise log-linear in log S where both ends are positive
        c = self._cum
        pos = c > 0
        logc = np.log(np.where(pos, c, 1.0))
        out = np.exp(np.interp(logd, self._logd[pos], logc[pos]))
        last = self._d[pos][-1] if np.any(pos) else self._d[0]
        return np.where(logd > np.log(last), np.interp(logd, self._logd, c), out)

    def band_density(self, d_lo: float, d_hi: float) -> float:
        """Sampled craters per m^2 with d_lo <= D < d_hi (clipped to the configured range)."""
        lo, hi = max(d_lo, self._d[0]), min(d_hi, self._d[-1])
        if lo >= hi:
            return 0.0
        return float(self.sampled(lo) - self.sampled(hi))

    def sample_diameters(self, u: NDArray, d_lo: float, d_hi: float) -> NDArray[np.float64]:
        """Inverse CDF of the sampled density: uniforms u in [0, 1) -> D in [d_lo, d_hi) [m]."""
        lo, hi = max(d_lo, self._d[0]), min(d_hi, self._d[-1])
        s_lo, s_hi = float(self.sampled(lo)), float(self.sampled(hi))
        target = s_hi + (1.0 - np.asarray(u, dtype=np.float64)) * (s_lo - s_hi)
        i0 = int(np.searchsorted(self._d, lo, side="right")) - 1
        i1 = int(np.searchsorted(self._d, hi, side="left")) + 1
        dg = np.concatenate([[lo], self._d[i0 + 1:i1 - 1], [hi]])
        sg = self.sampled(dg)
        # sg decreases with D: interpolate log D against -S
        d = np.exp(np.interp(-target, -sg, np.log(dg)))
        return np.clip(d, lo, hi * (1 - 1e-12))

    def sample_ages(self, u: NDArray, d_m: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(clock age [Gyr], rate age [rate-Gyr]) of craters: uniform in rate time over
        [0, tau_max(D)]."""
        tau = np.asarray(u, dtype=np.float64) * self.tau_max_gyr(d_m)
        return self.sfd.clock_age_gyr(tau), tau

    def kt_m2(self, d_m: ArrayLike, rate_age_gyr: ArrayLike) -> NDArray[np.float64]:
        """Degradation state k t [m^2] of craters of diameter D and rate age tau."""
        return self.diffusivity_m2_myr(d_m) * 1000.0 * np.asarray(rate_age_gyr, dtype=np.float64)


@functools.lru_cache(maxsize=16)
def _complex_depth_table(d_lo: float, d_hi: float, gravity: float) -> tuple[NDArray, NDArray, NDArray]:
    """Measured d/D of craters through and above the complex transition (their profiles are
    not one family): (log D (n,), log s (m,), d/D (m, n)) on 4 diameters per octave and
    every other S_GRID width."""
    n = max(int(np.ceil(np.log2(d_hi / d_lo) * 4)), 1) + 1
    d = np.geomspace(d_lo, d_hi, n)
    s = morph.S_GRID[::2]
    mo = morph.Morphology(d, gravity)
    tab = morph.basis_tables()[::2].astype(np.float64)
    ratio = np.empty((s.size, n))
    for i in range(n):
        rows = mo.cd[i] * tab[:, morph.BASIS_DEPTH] + mo.cr[i] * tab[:, morph.BASIS_RIM]
        if mo.w_complex[i] > 0:
            rows = rows + mo.w_complex[i] * morph.complex_diffused(np.full(s.size, d[i]), s)
        ratio[:, i] = morph.measure_rows(rows)[0] / d[i]
    return np.log(d), np.log(s), ratio


def diffusivity_comparison(history: CraterHistory, d_m: ArrayLike) -> NDArray[np.float64]:
    """Ratio of the model's k(D) to the measured (Fassett) diffusivity at diameters D."""
    d = np.asarray(d_m, dtype=np.float64)
    return history.diffusivity_m2_myr(d) / morph.fassett_diffusivity_m2_myr(d, history.cfg.diffusivity_m2_myr)
