"""Crater size-frequency distributions, chronology, equilibrium and sampling.

All cumulative densities here are N(>=D) per m^2 with D in metres, for the whole surface age.

* Neukum production function (Neukum, Ivanov & Hartmann 2001): the 1 Gyr polynomial in
  log10 D [km] with a0 = -3.0876 (the value in REFERENCE.md; some codes use -3.0768), valid
  10 m - 300 km and extended outside that range by a power law with the end slopes; scaled to
  the surface age T by the chronology N1(T) / N1(1 Gyr), N1(T) = 5.44e-14 (exp(6.93 T) - 1)
  + 8.38e-4 T per km^2.
* Power law N = C D^K (PANGU's form), D in m, per m^2.
* A user table (CSV, columns D_m, N_cum_per_m2), interpolated log-log.
* Trask (1966) equilibrium N_eq = 10^-1.1 D^-2; the visible density is min(production, N_eq).

Ages and degradation are in :mod:`lunarsim.terrain.degradation`.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lunarsim.errors import ConfigError, InputError

from .config import CraterConfig

#: Neukum et al. 2001 production-function coefficients (1 Gyr, D in km, N per km^2).
NEUKUM_A = np.array([
    -3.0876, -3.557528, 0.781027, 1.021521, -0.156012, -0.444058,
    0.019977, 0.086850, -0.005874, -0.006809, 8.25e-4, 5.54e-5,
])
NEUKUM_VALID_KM = (0.01, 300.0)
#: Trask equilibrium N(>=D) = 10^-1.1 D^-2.
EQUILIBRIUM_C = 10.0 ** -1.1


def chronology_n1(age_gyr: ArrayLike) -> NDArray[np.float64]:
    """N(>=1 km) per km^2 accumulated on a surface of age T [Gyr] (Neukum chronology)."""
    t = np.asarray(age_gyr, dtype=np.float64)
    return 5.44e-14 * np.expm1(6.93 * t) + 8.38e-4 * t


def _neukum_log_km(logd: NDArray) -> NDArray:
    return np.polynomial.polynomial.polyval(logd, NEUKUM_A)


def neukum_production_1gyr(d_m: ArrayLike) -> NDArray[np.float64]:
    """Neukum 1 Gyr production N(>=D) per m^2, D in m (power-law extension outside 10 m-300 km)."""
    logd = np.log10(np.asarray(d_m, dtype=np.float64) / 1000.0)
    lo, hi = np.log10(NEUKUM_VALID_KM[0]), np.log10(NEUKUM_VALID_KM[1])
    deriv = np.polynomial.polynomial.polyder(NEUKUM_A)
    s_lo = np.polynomial.polynomial.polyval(lo, deriv)
    s_hi = np.polynomial.polynomial.polyval(hi, deriv)
    inside = _neukum_log_km(np.clip(logd, lo, hi))
    logn = inside + np.where(logd < lo, (logd - lo) * s_lo, 0.0) + np.where(logd > hi, (logd - hi) * s_hi, 0.0)
    return 10.0 ** logn * 1e-6


def equilibrium(d_m: ArrayLike) -> NDArray[np.float64]:
    """Trask equilibrium N(>=D) = 10^-1.1 D^-2 per m^2 (D in m)."""
    return EQUILIBRIUM_C * np.asarray(d_m, dtype=np.float64) ** -2


def read_table(path: str | Path) -> tuple[NDArray, NDArray]:
    """Read a cumulative SFD table (CSV: D_m, N_cum_per_m2), checked and sorted by D."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise ConfigError(f"terrain.craters.table_path = {str(path)!r}: cannot read ({e})") from None
    try:
        d = np.array([float(r["D_m"]) for r in rows])
        n = np.array([float(r["N_cum_per_m2"]) for r in rows])
    except (KeyError, ValueError, TypeError):
        raise ConfigError(
            f"terrain.craters.table_path = {str(path)!r}: expected CSV columns D_m, N_cum_per_m2 with numbers"
        ) from None
    if d.size < 2 or np.any(d <= 0) or np.any(n <= 0):
        raise ConfigError(
            f"terrain.craters.table_path = {str(path)!r}: expected >= 2 rows with D_m > 0 and N_cum_per_m2 > 0"
        )
    order = np.argsort(d)
    d, n = d[order], n[order]
    if np.any(np.diff(d) <= 0) or np.any(np.diff(n) > 0):
        raise ConfigError(
            f"terrain.craters.table_path = {str(path)!r}: D_m must be distinct and N_cum_per_m2 non-increasing in D"
        )
    return d, n


#: Present-day rate of the chronology, dN(>=1 km)/dt at t = 0 [per km^2 per Gyr].
RATE_N1_NOW = 5.44e-14 * 6.93 + 8.38e-4


class CraterSFD:
    """The production side of a crater population: N(>=D), its rate, the surface's history.

    Time is counted in *rate time*: Gyr at the present-day impact rate. For the Neukum
    chronology a crater of (clock) age t formed N1(t) / N1'(0) rate-Gyr ago, so the early
    bombardment counts for more (a 3.9 Gyr surface is ~40 rate-Gyr old). The power-law and
    table SFDs have a constant rate: rate time = clock time. Degradation (impact-driven
    diffusion, Minton et al. 2019) advances with rate time.

    Parameters
    ----------
    cfg : CraterConfig
    """

    def __init__(self, cfg: CraterConfig):
        self.cfg = cfg
        self.age_gyr = float(cfg.surface_age_gyr)
        self.d_min, self.d_max = float(cfg.d_min_m), float(cfg.d_max_m)
        if cfg.sfd == "table":
            self._td, self._tn = read_table(cfg.table_path)
            if self.d_min < self._td[0] * (1 - 1e-9) or self.d_max > self._td[-1] * (1 + 1e-9):
                raise ConfigError(
                    f"terrain.craters: d_min_m..d_max_m = {self.d_min!r}..{self.d_max!r} m lies outside "
                    f"the table range {self._td[0]!r}..{self._td[-1]!r} m of {cfg.table_path!r}"
                )
        # Chronology table (clock age t [Gyr] -> N1(t)), monotonic.
        self._t = np.linspace(0.0, 4.6, 46001)
        self._n1 = chronology_n1(self._t)
        grid = np.geomspace(self.d_min, self.d_max, max(int(np.ceil(np.log2(self.d_max / self.d_min) * 64)), 2) + 1)
        if np.any(np.diff(np.log(self.visible(grid))) > 1e-12):
            raise ConfigError("terrain.craters: the cumulative SFD increases with D somewhere; expected non-increasing")

    @property
    def neukum(self) -> bool:
        return self.cfg.sfd == "neukum"

    def production(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Produced (uncapped) N(>=D) per m^2 on a surface of the configured age."""
        d = np.asarray(d_m, dtype=np.float64)
        c = self.cfg
        if c.sfd == "neukum":
            return neukum_production_1gyr(d) * (chronology_n1(self.age_gyr) / chronology_n1(1.0))
        if c.sfd == "power_law":
            return c.power_law_c * d**c.power_law_k
        return np.exp(np.interp(np.log(d), np.log(self._td), np.log(self._tn)))

    def visible(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Visible N(>=D) per m^2: production, capped by Trask equilibrium when configured."""
        p = self.production(d_m)
        return np.minimum(p, equilibrium(d_m)) if self.cfg.cap_equilibrium else p

    @property
    def surface_rate_age_gyr(self) -> float:
        """The surface age in rate time [rate-Gyr]."""
        return float(self.rate_age_gyr(self.age_gyr))

    def rate_age_gyr(self, age_gyr: ArrayLike) -> NDArray[np.float64]:
        """Clock age [Gyr] -> rate time [rate-Gyr] (identity without the Neukum chronology)."""
        t = np.asarray(age_gyr, dtype=np.float64)
        return chronology_n1(t) / RATE_N1_NOW if self.neukum else t

    def clock_age_gyr(self, rate_gyr: ArrayLike) -> NDArray[np.float64]:
        """Rate time [rate-Gyr] -> clock age [Gyr] (inverse of :meth:`rate_age_gyr`)."""
        tau = np.asarray(rate_gyr, dtype=np.float64)
        if not self.neukum:
            return tau
        return np.interp(tau * RATE_N1_NOW, self._n1, self._t)

    def production_rate(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Produced N(>=D) per m^2 per rate-Gyr."""
        return self.production(d_m) / self.surface_rate_age_gyr

    def production_slope(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Local slope dlog N(>=D) / dlog D of the production function (< 0)."""
        d = np.asarray(d_m, dtype=np.float64)
        c = self.cfg
        if c.sfd == "neukum":
            logd = np.log10(d / 1000.0)
            lo, hi = np.log10(NEUKUM_VALID_KM[0]), np.log10(NEUKUM_VALID_KM[1])
            deriv = np.polynomial.polynomial.polyder(NEUKUM_A)
            return np.polynomial.polynomial.polyval(np.clip(logd, lo, hi), deriv)
        if c.sfd == "power_law":
            return np.full(d.shape, float(c.power_law_k))
        ld, ln = np.log(self._td), np.log(self._tn)
        return np.interp(np.log(d), 0.5 * (ld[1:] + ld[:-1]), np.diff(ln) / np.diff(ld))

    def equilibrium_lifetime_gyr(self, d_m: ArrayLike) -> NDArray[np.float64]:
        """Visible lifetime tau_eq(D) [rate-Gyr]: the rate time over which the production of
        craters of diameter D (differential density) builds up the Trask equilibrium's.

        tau_eq = (dN_eq/dD) / (d^2 N_prod / dD dt), so that craters younger than tau_eq(D)
        make up exactly N_eq(>=D) where the production exceeds it (REFERENCE.md writes the
        ratio of the cumulative densities; that ratio is larger by |slope_prod| / 2 and would
        put ~1.6x the equilibrium density on the surface for the Neukum slope of ~-3.2).
        Without the equilibrium cap the requested SFD is the visible population and tau_eq
        is the surface's rate age."""
        d = np.asarray(d_m, dtype=np.float64)
        if not self.cfg.cap_equilibrium:
            return np.full(d.shape, self.surface_rate_age_gyr)
        slope = np.minimum(self.production_slope(d), -1e-3)
        return equilibrium(d) / self.production_rate(d) * (2.0 / -slope)


def check_diameters(d_m: ArrayLike, name: str = "diameter_m") -> NDArray[np.float64]:
    """Validate an array of diameters (finite, > 0)."""
    d = np.asarray(d_m, dtype=np.float64)
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        bad = d[~(np.isfinite(d) & (d > 0))][:3]
        raise InputError(f"{name} = {bad.tolist()!r}: expected finite diameters > 0 m")
    return d
