"""Camera sensor: scene radiance -> photons -> electrons -> digital numbers (EMVA 1288).

Chain, per frame (``Sensor.capture``):

1. **Optics radiometry.** Image-plane irradiance ``E = pi L T_opt / (1 + (2 N)^2) * V(u, v)``
   for scene radiance L [W m^-2 sr^-1] (broadband, as the renderer gives it), transmission
   T_opt, working f-number N and vignetting V (``cos^4`` of the field angle, a map, or 1).
   Mean photons per pixel ``mu_p = A E t lambda / (h c)`` with pixel area A = pitch^2 and
   exposure t. In ``solar_qe`` band mode ``lambda / (h c)`` is replaced by the photons per
   joule of a blackbody solar spectrum inside the band, and eta by the QE curve averaged
   over those photons (see :func:`solar_band_factors`).
2. **PSF** (:mod:`lunarsim.render.psf`) on the mean photon image, energy-conserving.
3. **Detector** in the order of EMVA 1288 / REFERENCE.md::

       n   ~ Poisson(eta * PRNU_map * mu_p + smear + mu_I(T) * dark_map * t)   # one draw
       e   = n + DSNU_map + N(0, sigma_read^2)                                 # [e-]
       e   = full_well(e)            # clip at the full well; excess blooms along columns
       y   = clip(floor(K * e + black_level + 0.5), 0, 2^bits - 1)            # DN

   The photo and dark electrons are independent Poisson variables, so a single Poisson draw
   of the summed mean is exactly their sum (no double Poisson). The temporal dark noise of
   the standard is therefore ``sigma_d^2 = sigma_read^2 + mu_I t`` and the DN variance is
   ``K^2 sigma_d^2 + K^2 eta mu_p + 1/12`` (quantisation by rounding to nearest, half up).
   Stuck pixels then replace their DN by a fixed value.

Seeding: the fixed-pattern maps (PRNU, DSNU, defects) belong to the detector, like a real
one: they are a function of the camera ``serial`` and the absolute pixel coordinate on the
detector alone, not of the scenario seed or the read-out size (see :func:`fixed_pattern`), so
hot pixels stay put between Monte Carlo seeds and a smaller read-out is a crop of the same
pattern. Temporal noise of frame k comes from ``rng_for(seed, "sensor.temporal", k, serial)``
(the serial is part of the key so that two cameras of one rig do not share noise).

Extreme charges: a Poisson mean above :data:`POISSON_MAX_E` (1e18 e-, far beyond any full
well) is read without shot noise (relative noise below 1e-9), so any finite radiance or dark
current gives a (saturated) image instead of numpy's "lam value too large".

Exposure: ``fixed`` uses ``exposure_s``; ``auto`` asks an :class:`AutoExposure` that scales
the previous frame's DN percentile onto a target (see :func:`next_exposure`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lunarsim.errors import InputError, bad_value
from lunarsim.rng import generators_for, rng_for

from . import psf as _psf
from .sensor_config import AutoExposureConfig, SensorConfig

log = logging.getLogger(__name__)

H_PLANCK = 6.62607015e-34  # J s
C_LIGHT = 299_792_458.0  # m / s
K_BOLTZMANN = 1.380649e-23  # J / K
SIGMA_SB = 5.670374419e-8  # W m^-2 K^-4

#: Largest Poisson mean drawn as such [e-]; above it the charge is its mean (numpy refuses
#: means above ~9.2e18, and the relative shot noise there is below 1e-9).
POISSON_MAX_E = 1e18
_MAX_CHARGE_E = 1e300
#: Side [px] of the square tiles the fixed pattern is drawn in; tile (i, j) of map m is the
#: stream ``rng_for(serial, "sensor.fixed_pattern", m, i, j)`` (part of the byte contract).
PATTERN_TILE_PX = 64
#: Map codes of the fixed-pattern streams (append only).
_PATTERN_MAPS = {"prnu": 0, "dsnu": 1, "defect": 2, "kind": 3, "stuck": 4}


# --------------------------------------------------------------------------- input checks


def check_exposure(exposure_s: Any, name: str = "exposure_s") -> float:
    """Validate an exposure time [s] (finite, > 0)."""
    try:
        t = float(exposure_s)
    except (TypeError, ValueError):
        raise bad_value(name, exposure_s, "a finite number of seconds > 0") from None
    if not (math.isfinite(t) and t > 0):
        raise bad_value(name, exposure_s, "a finite number of seconds > 0")
    return t


def check_layer(values: Any, shape: tuple[int, int], layer: str, unit: str) -> np.ndarray:
    """Validate an image layer: (H, W) (or (H, W, 1), squeezed), finite, >= 0.

    Errors name the layer, count the bad pixels and show the first one.
    """
    a = np.asarray(values)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2 or a.shape != tuple(shape):
        raise InputError(f"{layer} layer: shape {a.shape}: expected {tuple(shape)} (height, width)")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise InputError(f"{layer} layer: dtype {a.dtype}: expected real numbers [{unit}]")
    bad = ~np.isfinite(a) if np.issubdtype(a.dtype, np.floating) else None
    if bad is not None and bad.any():
        r, c = np.argwhere(bad)[0]
        raise InputError(
            f"{layer} layer: {int(bad.sum())} pixel(s) are NaN or infinite (first at row {r}, "
            f"column {c}, value {a[r, c]!r}): expected finite values >= 0 [{unit}]"
        )
    if a.size and a.min() < 0:
        neg = a < 0
        r, c = np.argwhere(neg)[0]
        raise InputError(
            f"{layer} layer: {int(neg.sum())} pixel(s) are negative (first at row {r}, column {c}, "
            f"value {float(a[r, c])!r}): expected finite values >= 0 [{unit}]"
        )
    return a


# --------------------------------------------------------------------------- spectral band


def planck_spectral(wavelength_m: np.ndarray, temperature_k: float) -> np.ndarray:
    """Blackbody spectral radiance B_lambda [W m^-2 sr^-1 m^-1]."""
    lam = np.asarray(wavelength_m, dtype=np.float64)
    a = 2.0 * H_PLANCK * C_LIGHT**2 / lam**5
    return a / np.expm1(H_PLANCK * C_LIGHT / (lam * K_BOLTZMANN * temperature_k))


def solar_band_factors(
    cfg: SensorConfig, *, samples: int = 2001
) -> tuple[float, float, float]:
    """Photons per joule and effective QE of the ``solar_qe`` band model.

    The broadband radiance is given the spectral shape of a blackbody at
    ``optics.solar_temperature_k``, normalised over all wavelengths
    (``S(lambda) = pi B_lambda / (sigma T^4)``, integral 1). Over the band [band_min, band_max]:

    - photons per joule of broadband energy: ``P = int S(l) l / (h c) dl``
    - effective quantum efficiency: ``eta = int S QE l dl / int S l dl`` with
      ``QE(l) = quantum_efficiency * exp(-4 ln2 (l - l_peak)^2 / fwhm^2)``
    - effective wavelength (photon-weighted mean): ``int S l^2 dl / int S l dl``

    Returns
    -------
    photons_per_joule : float [1/J]
    eta : float
    wavelength_m : float
    """
    o = cfg.optics
    lam = np.linspace(o.band_min_nm, o.band_max_nm, samples) * 1e-9
    s = np.pi * planck_spectral(lam, o.solar_temperature_k) / (SIGMA_SB * o.solar_temperature_k**4)
    qe = cfg.quantum_efficiency * np.exp(
        -4.0 * math.log(2.0) * ((lam - o.qe_peak_nm * 1e-9) / (o.qe_fwhm_nm * 1e-9)) ** 2
    )
    photons = np.trapezoid(s * lam, lam) / (H_PLANCK * C_LIGHT)
    eta = np.trapezoid(s * qe * lam, lam) / np.trapezoid(s * lam, lam)
    lam_eff = np.trapezoid(s * lam**2, lam) / np.trapezoid(s * lam, lam)
    return float(photons), float(eta), float(lam_eff)


# --------------------------------------------------------------------------- fixed pattern


@dataclass(frozen=True)
class FixedPattern:
    """Per-camera (per-serial) fixed-pattern maps, all (H, W).

    Attributes
    ----------
    prnu : float64
        Relative photo response (mean ~1, std = PRNU; 0 on dead pixels).
    dsnu_e : float64
        Offset map [e-] (mean ~0, std = dsnu_e).
    dark_factor : float64
        Dark-current multiplier (1; hot pixels hot_dark_factor; dead 0).
    hot, dead, stuck : bool
        Defect masks (disjoint).
    stuck_dn : float64
        DN read by stuck pixels (meaningful where ``stuck``).
    """

    prnu: np.ndarray
    dsnu_e: np.ndarray
    dark_factor: np.ndarray
    hot: np.ndarray
    dead: np.ndarray
    stuck: np.ndarray
    stuck_dn: np.ndarray

    def crop(self, rows: slice, cols: slice) -> FixedPattern:
        """The maps of a window of the detector."""
        return FixedPattern(**{k: getattr(self, k)[rows, cols] for k in self.__dataclass_fields__})


def pattern_field(serial: int, name: str, shape: tuple[int, int], origin: tuple[int, int] = (0, 0),
                  *, normal: bool) -> np.ndarray:
    """One standard fixed-pattern field of detector ``serial`` over a window.

    Pixel (r, c) of the detector (absolute coordinates, r, c >= 0) takes value
    ``(r % T, c % T)`` of the T x T tile ``(r // T, c // T)`` drawn from
    ``rng_for(serial, "sensor.fixed_pattern", map, r // T, c // T)`` (T =
    :data:`PATTERN_TILE_PX`), so the value of a pixel depends on nothing but the serial, the
    map and its coordinate: any window of the detector is a crop of the same field.

    Parameters
    ----------
    serial : int
        Camera serial (``camera.sensor.serial``).
    name : str
        Map: ``prnu``, ``dsnu`` (standard normal), ``defect``, ``kind``, ``stuck`` (uniform [0, 1)).
    shape : (int, int)
        Window (height, width) [px].
    origin : (int, int)
        Detector (row, column) of the window's top-left pixel.
    normal : bool
        Standard normal (True) or uniform (False) values.

    Returns
    -------
    (H, W) float64
    """
    (h, w), (r0, c0), t = shape, origin, PATTERN_TILE_PX
    if r0 < 0 or c0 < 0:
        raise bad_value("sensor origin", origin, "(row, column) >= 0 on the detector")
    rows = range(r0 // t, (r0 + h - 1) // t + 1)
    cols = range(c0 // t, (c0 + w - 1) // t + 1)
    index = [(_PATTERN_MAPS[name], i, j) for i in rows for j in cols]
    out = np.empty((len(rows) * t, len(cols) * t))
    for (_, i, j), g in zip(index, generators_for(serial, "sensor.fixed_pattern", index), strict=True):
        tile = g.standard_normal((t, t)) if normal else g.random((t, t))
        out[(i - rows[0]) * t:(i - rows[0] + 1) * t, (j - cols[0]) * t:(j - cols[0] + 1) * t] = tile
    dr, dc = r0 - rows[0] * t, c0 - cols[0] * t
    return out[dr:dr + h, dc:dc + w]


def fixed_pattern(cfg: SensorConfig, shape: tuple[int, int], origin: tuple[int, int] = (0, 0)) -> FixedPattern:
    """The fixed-pattern maps of detector ``cfg.serial`` over the window ``shape`` whose
    top-left pixel is detector pixel ``origin`` (row, column).

    A function of (serial, absolute pixel coordinate) only (:func:`pattern_field`): the
    scenario seed and the read-out size play no part. The same five standard fields are
    always used, so changing an amplitude (PRNU, DSNU, defect probability) rescales the same
    pattern.
    """
    def field(name: str, normal: bool) -> np.ndarray:
        return pattern_field(cfg.serial, name, shape, origin, normal=normal)

    z_prnu = field("prnu", True)
    z_dsnu = field("dsnu", True)
    u_def = field("defect", False)
    u_kind = field("kind", False)
    u_stuck = field("stuck", False)
    d = cfg.defects
    damaged = u_def < d.probability
    total = d.hot_fraction + d.dead_fraction + d.stuck_fraction
    if total > 0:
        hot = damaged & (u_kind < d.hot_fraction / total)
        dead = damaged & ~hot & (u_kind < (d.hot_fraction + d.dead_fraction) / total)
        stuck = damaged & ~hot & ~dead
    else:
        hot = dead = stuck = np.zeros(shape, dtype=bool)
    prnu = np.maximum(1.0 + cfg.prnu * z_prnu, 0.0)
    prnu[dead] = 0.0
    dark = np.ones(shape)
    dark[hot] = d.hot_dark_factor
    dark[dead] = 0.0
    stuck_dn = np.full(shape, d.stuck_dn) if d.stuck_dn is not None else np.floor(u_stuck * (cfg.max_dn + 1))
    stuck_dn = np.minimum(stuck_dn, cfg.max_dn)
    return FixedPattern(prnu, cfg.dsnu_e * z_dsnu, dark, hot, dead, stuck, stuck_dn)


# --------------------------------------------------------------------------- full well


def _spill(half: np.ndarray, room: np.ndarray) -> np.ndarray:
    """Charge taken by each pixel when ``half`` travels down the columns (axis 0).

    The carried charge obeys the Lindley recursion ``C_i = max(0, C_(i-1) + half_i - room_i)``
    whose solution is ``C = S - min(0, cummin(S))`` with ``S = cumsum(half - room)``; pixel i
    takes ``C_(i-1) + half_i - C_i`` (<= room_i). Charge still carried past the last row is lost.
    """
    s = np.cumsum(half - room, axis=0)
    c = s - np.minimum(np.minimum.accumulate(s, axis=0), 0.0)
    prev = np.vstack([np.zeros((1, c.shape[1])), c[:-1]])
    return np.maximum(prev + half - c, 0.0)


def full_well(e: np.ndarray, capacity: float, *, blooming: bool) -> np.ndarray:
    """Limit the charge of each pixel to the full well, in place.

    With ``blooming`` the excess of an overfull pixel is split in halves that travel down and
    up its column, filling the first pixels with room (down-going charge first); charge
    leaving the array is drained (lost). Without blooming the excess is discarded.

    Parameters
    ----------
    e : (H, W) float64
        Charge [e-], modified in place and returned.
    capacity : float
        Full well [e-].
    """
    if not blooming or e.max() <= capacity:
        np.minimum(e, capacity, out=e)
        return e
    cols = np.flatnonzero((e > capacity).any(axis=0))
    sub = e[:, cols]
    half = 0.5 * np.maximum(sub - capacity, 0.0)
    np.minimum(sub, capacity, out=sub)
    sub += _spill(half, np.maximum(capacity - sub, 0.0))
    up = _spill(half[::-1], np.maximum(capacity - sub[::-1], 0.0))
    sub += up[::-1]
    e[:, cols] = sub
    return e


# --------------------------------------------------------------------------- exposure


def target_dn(cfg: SensorConfig) -> float:
    """The DN auto-exposure aims the percentile at."""
    ae = cfg.auto_exposure
    if ae.target_dn is not None:
        return float(ae.target_dn)
    return cfg.black_level_dn + ae.target_fraction * (cfg.saturation_dn - cfg.black_level_dn)


def next_exposure(prev_dn: np.ndarray, prev_exposure_s: float, cfg: SensorConfig) -> float:
    """Exposure for the next frame from the previous frame's DN image.

    The ``auto_exposure.target_percentile`` of ``prev_dn`` minus the black level is scaled
    linearly onto ``target_dn - black_level``; a saturated percentile at least halves the
    exposure; the change is limited to ``max_step_ratio`` per frame and the result clamped
    to [min_exposure_s, max_exposure_s].

    Parameters
    ----------
    prev_dn : (H, W) int
        Previous frame [DN].
    prev_exposure_s : float
        Its exposure [s].
    cfg : SensorConfig

    Returns
    -------
    float, seconds.
    """
    t = check_exposure(prev_exposure_s, "prev_exposure_s")
    ae: AutoExposureConfig = cfg.auto_exposure
    p = float(np.percentile(np.asarray(prev_dn), ae.target_percentile))
    signal = p - cfg.black_level_dn
    goal = target_dn(cfg) - cfg.black_level_dn
    ratio = ae.max_step_ratio if signal <= 0.5 else goal / signal
    if p >= cfg.saturation_dn - 0.5:
        ratio = min(ratio, 0.5)
    ratio = min(max(ratio, 1.0 / ae.max_step_ratio), ae.max_step_ratio)
    return float(min(max(t * ratio, ae.min_exposure_s), ae.max_exposure_s))


class AutoExposure:
    """Stateful auto-exposure loop (frames must be fed in order).

    ``exposure_s`` is the exposure to use for the next frame; :meth:`update` feeds the frame
    taken with it and returns the following exposure.
    """

    def __init__(self, cfg: SensorConfig, initial_exposure_s: float | None = None):
        self.cfg = cfg
        t0 = cfg.exposure_s if initial_exposure_s is None else check_exposure(initial_exposure_s)
        ae = cfg.auto_exposure
        self.exposure_s = float(min(max(t0, ae.min_exposure_s), ae.max_exposure_s))
        self.history: list[float] = []

    def update(self, dn: np.ndarray) -> float:
        """Record the frame taken at ``exposure_s`` and return the next exposure."""
        self.history.append(self.exposure_s)
        self.exposure_s = next_exposure(dn, self.exposure_s, self.cfg)
        return self.exposure_s


# --------------------------------------------------------------------------- frame


@dataclass
class SensorFrame:
    """One read-out frame.

    Attributes
    ----------
    dn : (H, W) uint16 (bits <= 16) or uint32
        Digital numbers.
    exposure_s : float
        Exposure used [s].
    frame_index : int
        Temporal-noise stream index.
    serial : int
        Camera serial.
    expected_e : (H, W) float32 or None
        Noise-free expected charge [e-] (mean photo + dark + smear electrons plus the DSNU
        map, through the full-well limit); ``K * expected_e + black_level`` is the expected
        DN before quantisation and ADC clipping.
    saturated_fraction : float
        Share of pixels at or above the saturation DN.
    """

    dn: np.ndarray
    exposure_s: float
    frame_index: int
    serial: int
    expected_e: np.ndarray | None = None
    saturated_fraction: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def record(self) -> dict[str, Any]:
        """JSON-ready summary of the exposure for manifests."""
        return {
            "frame_index": self.frame_index,
            "serial": self.serial,
            "exposure_s": self.exposure_s,
            "saturated_fraction": self.saturated_fraction,
            **self.extra,
        }


# --------------------------------------------------------------------------- sensor


class Sensor:
    """An EMVA 1288 camera: optics radiometry, PSF, detector and ADC.

    Parameters
    ----------
    config : SensorConfig
        The ``camera.sensor`` section.
    shape : (int, int)
        Detector (height, width) [px].
    focal_length_px : float
        Focal length in pixels (``CameraConfig.fx``); the physical focal length is
        ``focal_length_px * pixel_pitch``. Used by cos^4 vignetting and to turn an aperture
        diameter into an f-number.
    principal_point_px : (float, float), optional
        (cx, cy) [px]; default the image centre ((W - 1) / 2, (H - 1) / 2).
    seed : int
        Root scenario seed (temporal noise only; the fixed pattern belongs to the serial).
    origin_px : (int, int)
        Detector (row, column) of the read-out's top-left pixel (default (0, 0)): the fixed
        pattern of this sensor is that window of the detector's.

    Use :meth:`from_camera` to build one from a ``CameraConfig``.
    """

    def __init__(
        self,
        config: SensorConfig,
        *,
        shape: tuple[int, int],
        focal_length_px: float,
        principal_point_px: tuple[float, float] | None = None,
        seed: int = 0,
        origin_px: tuple[int, int] = (0, 0),
        _pattern: FixedPattern | None = None,
    ):
        self.config = config
        h, w = (int(shape[0]), int(shape[1]))
        if h < 1 or w < 1:
            raise bad_value("sensor shape", shape, "(height, width) with both >= 1")
        self.shape = (h, w)
        if not (focal_length_px > 0 and math.isfinite(focal_length_px)):
            raise bad_value("focal_length_px", focal_length_px, "a finite value > 0")
        self.focal_length_px = float(focal_length_px)
        cx, cy = principal_point_px if principal_point_px is not None else ((w - 1) / 2, (h - 1) / 2)
        self.principal_point_px = (float(cx), float(cy))
        self.seed = int(seed)
        self.origin_px = (int(origin_px[0]), int(origin_px[1]))
        o = config.optics
        self.pixel_pitch_m = o.pixel_pitch_m
        self.focal_length_m = self.focal_length_px * self.pixel_pitch_m
        self.f_number = o.f_number_for(self.focal_length_m)
        self.aperture_diameter_m = self.focal_length_m / self.f_number
        if o.band == "solar_qe":
            self.photons_per_joule, self.eta, self.wavelength_m = solar_band_factors(config)
        else:
            self.wavelength_m = o.wavelength_m
            self.photons_per_joule = self.wavelength_m / (H_PLANCK * C_LIGHT)
            self.eta = config.quantum_efficiency
        self.pattern = _pattern if _pattern is not None else fixed_pattern(config, self.shape, self.origin_px)
        self._response = self.eta * self.pattern.prnu
        self._vignetting = self._vignetting_map()
        self._irr: np.ndarray | float | None = None
        self._kernel: np.ndarray | None = None
        self.auto = AutoExposure(config) if config.exposure_mode == "auto" else None

    @classmethod
    def from_camera(cls, camera, *, seed: int = 0) -> Sensor:
        """Build from a :class:`lunarsim.render.config.CameraConfig` (width, height, fx, cx, cy)."""
        cx = camera.cx_px if camera.cx_px is not None else (camera.width_px - 1) / 2
        cy = camera.cy_px if camera.cy_px is not None else (camera.height_px - 1) / 2
        return cls(
            camera.sensor,
            shape=(camera.height_px, camera.width_px),
            focal_length_px=camera.fx,
            principal_point_px=(cx, cy),
            seed=seed,
        )

    def window(self, rows: slice, cols: slice) -> Sensor:
        """A sensor for a window of this detector (same fixed pattern, cropped)."""
        pat = self.pattern.crop(rows, cols)
        cx, cy = self.principal_point_px
        r0, c0 = rows.start or 0, cols.start or 0
        return Sensor(
            self.config,
            shape=pat.prnu.shape,
            focal_length_px=self.focal_length_px,
            principal_point_px=(cx - c0, cy - r0),
            seed=self.seed,
            origin_px=(self.origin_px[0] + r0, self.origin_px[1] + c0),
            _pattern=pat,
        )

    # ------------------------------------------------------------------ optics

    def _vignetting_map(self) -> np.ndarray | float:
        o = self.config.optics
        if o.vignetting == "none":
            return 1.0
        if o.vignetting == "cos4":
            h, w = self.shape
            cx, cy = self.principal_point_px
            u = np.arange(w) - cx
            v = np.arange(h) - cy
            r2 = v[:, None] ** 2 + u[None, :] ** 2
            f2 = self.focal_length_px**2
            return (f2 / (f2 + r2)) ** 2
        path = Path(o.vignetting_map)
        try:
            m = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise InputError(f"camera.sensor.optics.vignetting_map = {str(path)!r}: file not found") from None
        except (OSError, ValueError) as e:
            raise InputError(
                f"camera.sensor.optics.vignetting_map = {str(path)!r}: not a readable .npy array ({e})"
            ) from None
        return np.asarray(check_layer(m, self.shape, f"vignetting map {str(path)!r}", "relative"), dtype=np.float64)

    @property
    def irradiance_per_radiance(self) -> np.ndarray | float:
        """Image-plane irradiance per scene radiance, ``pi T / (1 + (2N)^2) * V`` [sr];
        (H, W) float64 with vignetting, else a float."""
        if self._irr is None:
            o = self.config.optics
            self._irr = math.pi * o.transmission / (1.0 + (2.0 * self.f_number) ** 2) * self._vignetting
        return self._irr

    @property
    def psf_kernel(self) -> np.ndarray:
        """The normalised PSF kernel (built on first use)."""
        if self._kernel is None:
            self._kernel = _psf.kernel_from_config(
                self.config.psf,
                wavelength_m=self.wavelength_m,
                f_number=self.f_number,
                pixel_pitch_m=self.pixel_pitch_m,
            )
        return self._kernel

    def photons(self, radiance: np.ndarray, exposure_s: float, *, layer: str = "radiance") -> np.ndarray:
        """Mean photons per pixel ``mu_p`` on the detector, PSF applied.

        Parameters
        ----------
        radiance : (H, W) float
            Scene radiance [W m^-2 sr^-1], finite and >= 0.
        exposure_s : float
            Exposure [s].

        Returns
        -------
        (H, W) float64, photons per pixel per exposure.
        """
        t = check_exposure(exposure_s)
        L = check_layer(radiance, self.shape, layer, "W m^-2 sr^-1")
        mu_p = np.multiply(L, self.irradiance_per_radiance, dtype=np.float64)
        mu_p *= self.pixel_pitch_m**2 * t * self.photons_per_joule
        return _psf.apply_psf(mu_p, self.psf_kernel)

    # ------------------------------------------------------------------ detector

    def _mean_electrons(self, mu_p: np.ndarray, t: float) -> np.ndarray:
        """Mean of the Poisson charge: photo (incl. smear) + dark electrons [e-]."""
        cfg = self.config
        lam = mu_p * self._response
        if cfg.smear and cfg.transfer_time_s > 0:
            lam += lam.sum(axis=0) * (cfg.transfer_time_s / (self.shape[0] * t))
        dark = cfg.dark_current_at_temperature * t
        if dark > 0:
            lam += dark * self.pattern.dark_factor
        return lam

    def expected_electrons(self, mu_p: np.ndarray, exposure_s: float) -> np.ndarray:
        """Noise-free expected charge [e-] (mean electrons + DSNU map, full-well limited)."""
        t = check_exposure(exposure_s)
        mu_p = check_layer(mu_p, self.shape, "photons", "photons per pixel")
        e = self._mean_electrons(np.asarray(mu_p, dtype=np.float64), t) + self.pattern.dsnu_e
        return full_well(e, self.config.full_well_e, blooming=self.config.blooming)

    def detect(
        self,
        mu_p: np.ndarray,
        *,
        exposure_s: float,
        frame_index: int,
        expected: bool = False,
        layer: str = "photons",
    ) -> SensorFrame:
        """Read out one frame from a mean photon image (optics and PSF already applied).

        Parameters
        ----------
        mu_p : (H, W) float
            Mean photons per pixel during the exposure, >= 0.
        exposure_s : float
            Exposure [s] (dark current and smear scale with it).
        frame_index : int
            Index of the temporal-noise stream (>= 0).
        expected : bool
            Also return the noise-free expected-electrons layer.

        Returns
        -------
        SensorFrame
        """
        t = check_exposure(exposure_s)
        mu_p = np.asarray(check_layer(mu_p, self.shape, layer, "photons per pixel"), dtype=np.float64)
        return self._detect(mu_p, t, int(frame_index), expected)

    def _detect(self, mu_p: np.ndarray, t: float, frame_index: int, expected: bool) -> SensorFrame:
        """:meth:`detect` without the input checks (mu_p: validated float64 photons)."""
        cfg = self.config
        rng = rng_for(self.seed, "sensor.temporal", frame_index, cfg.serial)
        lam = self._mean_electrons(mu_p, t)
        e = rng.poisson(np.minimum(lam, POISSON_MAX_E)).astype(np.float64)
        huge = lam > POISSON_MAX_E
        if huge.any():  # shot noise below 1e-9 relative: the mean is the charge (kept finite
            e[huge] = np.minimum(lam[huge], _MAX_CHARGE_E)  # so blooming sums cannot overflow)
        e += self.pattern.dsnu_e
        if cfg.read_noise_e > 0:
            e += cfg.read_noise_e * rng.standard_normal(self.shape, dtype=np.float32)
        full_well(e, cfg.full_well_e, blooming=cfg.blooming)
        dn = self._adc(e)
        exp_e = None
        if expected:
            exp_e = full_well(lam + self.pattern.dsnu_e, cfg.full_well_e, blooming=cfg.blooming)
            exp_e = exp_e.astype(np.float32)
        sat = float(np.count_nonzero(dn >= cfg.saturation_dn)) / dn.size
        return SensorFrame(dn, t, frame_index, cfg.serial, exp_e, sat, {"mode": cfg.exposure_mode})

    def _adc(self, e: np.ndarray) -> np.ndarray:
        """Gain, black level, round to nearest (half up), clip to [0, 2^bits - 1]; in place on e."""
        cfg = self.config
        e *= cfg.gain_dn_per_e
        e += cfg.black_level_dn + 0.5
        np.floor(e, out=e)
        np.clip(e, 0, cfg.max_dn, out=e)
        dn = e.astype(np.uint16 if cfg.bits <= 16 else np.uint32)
        if self.pattern.stuck.any():
            dn[self.pattern.stuck] = self.pattern.stuck_dn[self.pattern.stuck]
        return dn

    def capture(
        self,
        radiance: np.ndarray,
        *,
        frame_index: int,
        exposure_s: float | None = None,
        expected: bool = False,
        layer: str = "radiance",
    ) -> SensorFrame:
        """Radiance image -> DN frame (optics, PSF, detector, ADC).

        Parameters
        ----------
        radiance : (H, W) float
            Scene radiance seen by each pixel [W m^-2 sr^-1] (the renderer's output).
        frame_index : int
            Frame number (temporal-noise stream).
        exposure_s : float, optional
            Override; default: ``config.exposure_s`` (fixed) or the auto-exposure state.
        expected : bool
            Also return the noise-free expected-electrons layer.

        Returns
        -------
        SensorFrame; ``exposure_s`` is the exposure used. In auto mode the loop is advanced
        and ``record()`` includes ``next_exposure_s``.
        """
        if exposure_s is None:
            exposure_s = self.auto.exposure_s if self.auto is not None else self.config.exposure_s
        t = check_exposure(exposure_s)
        mu_p = self.photons(radiance, t, layer=layer)
        frame = self._detect(mu_p, t, int(frame_index), expected)
        if self.auto is not None:
            self.auto.exposure_s = frame.exposure_s
            frame.extra["next_exposure_s"] = self.auto.update(frame.dn)
        return frame

    # ------------------------------------------------------------------ nominal figures

    def nominal(self, exposure_s: float | None = None) -> dict[str, float]:
        """The EMVA 1288 parameters this configuration should measure as (flat field)."""
        cfg = self.config
        t = check_exposure(cfg.exposure_s if exposure_s is None else exposure_s)
        dark_e = cfg.dark_current_at_temperature * t
        return {
            "K_dn_per_e": cfg.gain_dn_per_e,
            "eta": self.eta,
            "sigma_d_e": math.sqrt(cfg.read_noise_e**2 + dark_e),
            "dark_signal_e": dark_e,
            "full_well_e": cfg.full_well_e,
            "dsnu_e": cfg.dsnu_e,
            "prnu_percent": cfg.prnu_percent,
            "saturation_dn": cfg.saturation_dn,
        }
