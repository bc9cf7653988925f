"""Schema of the ``camera.sensor`` section (owned by :mod:`lunarsim.render.sensor`).

The section describes one camera head: optics radiometry (aperture, pixel pitch, transmission,
spectral band, vignetting), PSF, the detector in the EMVA 1288 linear model (quantum
efficiency, dark current with its temperature doubling, DSNU, PRNU, damaged pixels, read
noise, full well with blooming / CCD smear, system gain, ADC) and exposure control.

Focal length: the camera section gives it in pixels (``camera.fx_px`` or ``camera.fov_deg``);
the physical focal length used for the f-number / aperture conversion is
``focal_length_m = fx_px * pixel_pitch`` (square pixels). Defaults marked *assumption* are
project assumptions (REFERENCE.md: the thesis sensor tables were not available).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from lunarsim.schema import Section

#: f-number used when neither ``optics.f_number`` nor ``optics.aperture_diameter_mm`` is given.
DEFAULT_F_NUMBER = 8.0


class OpticsConfig(Section):
    """Lens radiometry in front of the detector.

    Image-plane irradiance of a Lambertian-like scene of radiance L (W m^-2 sr^-1) on axis is
    ``E = pi L T / (1 + (2 N)^2)`` with N the working f-number and T the transmission;
    off axis it is multiplied by the vignetting factor (``cos^4`` of the field angle or a map).
    """

    f_number: float | None = Field(None, gt=0.0)
    """Working f-number N = f / D. Give this or ``aperture_diameter_mm`` (default 8.0)."""
    aperture_diameter_mm: float | None = Field(None, gt=0.0)
    """Entrance-pupil diameter D; N = focal_length / D with focal_length = fx_px * pitch."""
    pixel_pitch_um: float = Field(5.5, gt=0.0, le=1000.0)
    """Pixel pitch (square pixels, 100 % fill factor). Assumption."""
    transmission: float = Field(0.9, gt=0.0, le=1.0)
    """Optical transmission of the lens (and filters). Assumption."""
    band: Literal["effective", "solar_qe"] = "effective"
    """effective: all radiance converted to photons at ``wavelength_nm`` with the scalar QE.
    solar_qe: the broadband radiance is spread over a blackbody solar spectrum
    (``solar_temperature_k``) and photons are counted in [band_min_nm, band_max_nm]
    weighted by a Gaussian QE curve peaking at ``quantum_efficiency``."""
    wavelength_nm: float = Field(600.0, gt=0.0, le=100_000.0)
    """Effective wavelength (photon energy conversion, Airy PSF) in ``effective`` mode."""
    band_min_nm: float = Field(400.0, gt=0.0)
    band_max_nm: float = Field(1000.0, gt=0.0)
    qe_peak_nm: float = Field(600.0, gt=0.0)
    """Wavelength of the QE maximum (solar_qe mode)."""
    qe_fwhm_nm: float = Field(400.0, gt=0.0)
    """Full width at half maximum of the Gaussian QE curve (solar_qe mode)."""
    solar_temperature_k: float = Field(5778.0, gt=0.0)
    vignetting: Literal["none", "cos4", "map"] = "cos4"
    """none, natural cos^4 fall-off of the field angle, or a relative-illumination map."""
    vignetting_map: str | None = None
    """.npy file, (height, width) float, finite, >= 0 (used when vignetting = map)."""

    @model_validator(mode="after")
    def _check(self):
        if self.f_number is not None and self.aperture_diameter_mm is not None:
            raise ValueError("give f_number or aperture_diameter_mm, not both")
        if self.band_min_nm >= self.band_max_nm:
            raise ValueError(
                f"band_min_nm = {self.band_min_nm!r}, band_max_nm = {self.band_max_nm!r}: "
                "expected band_min_nm < band_max_nm"
            )
        if self.vignetting == "map" and not self.vignetting_map:
            raise ValueError("vignetting = 'map' needs vignetting_map (a .npy file)")
        return self

    @property
    def pixel_pitch_m(self) -> float:
        return self.pixel_pitch_um * 1e-6

    @property
    def wavelength_m(self) -> float:
        return self.wavelength_nm * 1e-9

    def f_number_for(self, focal_length_m: float) -> float:
        """Working f-number given the physical focal length [m]."""
        if self.aperture_diameter_mm is not None:
            return focal_length_m / (self.aperture_diameter_mm * 1e-3)
        return self.f_number if self.f_number is not None else DEFAULT_F_NUMBER


class PsfConfig(Section):
    """Point-spread function applied to the photon image before the detector.

    Kernels are pixel-integrated, truncated at ``radius_px`` and normalised to sum 1
    (energy-conserving). Defocus (a geometric blur circle) is convolved on top of any kind.
    """

    kind: Literal["none", "gaussian", "airy", "multi_gaussian", "kernel"] = "airy"
    """airy: diffraction of a circular aperture at the effective wavelength and f-number."""
    sigma_px: float = Field(0.5, gt=0.0)
    """Standard deviation of the ``gaussian`` kind."""
    gaussians: list[tuple[float, float]] = Field(default_factory=lambda: [(0.8, 0.5), (0.2, 2.0)])
    """(weight, sigma_px) pairs of the ``multi_gaussian`` kind; weights are normalised."""
    kernel_path: str | None = None
    """.npy file (odd height and width, finite, >= 0) for the ``kernel`` kind."""
    radius_px: int | None = Field(None, ge=0, le=256)
    """Kernel half-size; default: 4 sigma (Gaussian) or the 5th dark ring (Airy)."""
    oversample: int = Field(5, ge=1, le=64)
    """Sub-samples per pixel and axis used to integrate Airy / pillbox kernels over a pixel."""
    defocus_diameter_um: float = Field(0.0, ge=0.0)
    """Diameter of the geometric defocus blur circle on the focal plane (0: in focus)."""

    @model_validator(mode="after")
    def _check(self):
        if self.kind == "kernel" and not self.kernel_path:
            raise ValueError("kind = 'kernel' needs kernel_path (a .npy file)")
        if self.kind == "multi_gaussian":
            if not self.gaussians:
                raise ValueError("kind = 'multi_gaussian' needs at least one (weight, sigma_px)")
            for w, s in self.gaussians:
                if not (w > 0 and s > 0 and math.isfinite(w) and math.isfinite(s)):
                    raise ValueError(
                        f"gaussians entry ({w!r}, {s!r}): expected weight > 0 and sigma_px > 0"
                    )
        return self


class DefectsConfig(Section):
    """Damaged pixels, drawn per camera serial (fixed pattern)."""

    probability: float = Field(0.0, ge=0.0, le=1.0)
    """Probability that a pixel is damaged."""
    hot_fraction: float = Field(0.5, ge=0.0)
    """Relative share of hot pixels (dark current x ``hot_dark_factor``)."""
    dead_fraction: float = Field(0.25, ge=0.0)
    """Relative share of dead pixels (no photo response, no dark current)."""
    stuck_fraction: float = Field(0.25, ge=0.0)
    """Relative share of stuck pixels (constant DN)."""
    hot_dark_factor: float = Field(1000.0, ge=1.0)
    stuck_dn: float | None = Field(None, ge=0.0)
    """DN of stuck pixels; default: uniform random in [0, 2^bits - 1] per pixel."""

    @model_validator(mode="after")
    def _check(self):
        if self.probability > 0 and self.hot_fraction + self.dead_fraction + self.stuck_fraction <= 0:
            raise ValueError("hot_fraction + dead_fraction + stuck_fraction must be > 0")
        return self


class AutoExposureConfig(Section):
    """Flight-camera style auto exposure: the next exposure brings the previous frame's DN
    percentile onto a target (linear scaling above the black level), clamped."""

    target_percentile: float = Field(99.0, gt=0.0, le=100.0)
    target_dn: float | None = Field(None, gt=0.0)
    """Target DN of the percentile; default: black level + target_fraction of the range."""
    target_fraction: float = Field(0.8, gt=0.0, le=1.0)
    """Fraction of (saturation DN - black level) used when target_dn is not given."""
    min_exposure_s: float = Field(1e-6, gt=0.0)
    max_exposure_s: float = Field(0.1, gt=0.0)
    max_step_ratio: float = Field(8.0, ge=1.0)
    """Largest change factor from one frame to the next."""

    @model_validator(mode="after")
    def _check(self):
        if self.min_exposure_s > self.max_exposure_s:
            raise ValueError(
                f"min_exposure_s = {self.min_exposure_s!r} > max_exposure_s = "
                f"{self.max_exposure_s!r}: expected min <= max"
            )
        return self


class SensorConfig(Section):
    """Detector and ADC in the EMVA 1288 linear model, plus optics, PSF and exposure control."""

    serial: int = Field(0, ge=0, le=2**63 - 1)
    """Camera serial number: seeds the fixed-pattern maps (PRNU, DSNU, defects)."""
    quantum_efficiency: float = Field(0.5, gt=0.0, le=1.0)
    """eta at the effective wavelength (effective band) or the QE-curve peak (solar_qe)."""
    full_well_e: float = Field(20_000.0, gt=0.0)
    """Charge capacity; the accumulated charge (incl. offset map and read noise) is clipped here."""
    read_noise_e: float = Field(10.0, ge=0.0)
    """Gaussian read noise (temporal)."""
    gain_dn_per_e: float = Field(0.2, gt=0.0)
    """Overall system gain K."""
    bits: int = Field(12, ge=1, le=32)
    black_level_dn: float = Field(64.0, ge=0.0)
    """Offset added after the gain (keeps the dark signal off the ADC's zero clip)."""
    exposure_s: float = Field(2e-4, gt=0.0)
    """Exposure time (fixed mode) or the first frame's exposure (auto mode). The default puts
    a normally lit mare (~50 W m^-2 sr^-1) near 25 % of the full well with the default optics."""
    exposure_mode: Literal["fixed", "auto"] = "fixed"
    auto_exposure: AutoExposureConfig = Field(default_factory=AutoExposureConfig)
    dark_current_e_per_s: float = Field(50.0, ge=0.0)
    """Mean dark current at ``dark_reference_temperature_c``. Assumption."""
    temperature_c: float = Field(20.0, ge=-273.15, le=200.0)
    """Detector temperature."""
    dark_reference_temperature_c: float = Field(20.0, ge=-273.15, le=200.0)
    dark_doubling_k: float = Field(8.0, gt=0.0)
    """Dark current doubles every this many kelvin (REFERENCE.md: ~8 K)."""
    dsnu_e: float = Field(2.0, ge=0.0)
    """Dark signal non-uniformity: spatial standard deviation of the offset map."""
    prnu_percent: float = Field(1.0, ge=0.0, lt=100.0)
    """Photo-response non-uniformity: spatial standard deviation of the gain map."""
    blooming: bool = True
    """Charge above the full well spills to the neighbours along the column (else: clipped)."""
    smear: bool = False
    """CCD frame-transfer smear: each pixel integrates its column during the transfer."""
    transfer_time_s: float = Field(1e-3, ge=0.0)
    """Frame-transfer time (whole frame) used by the smear model."""
    defects: DefectsConfig = Field(default_factory=DefectsConfig)
    optics: OpticsConfig = Field(default_factory=OpticsConfig)
    psf: PsfConfig = Field(default_factory=PsfConfig)

    @model_validator(mode="after")
    def _cross_check(self):
        top = 2**self.bits - 1
        if self.black_level_dn >= top:
            raise ValueError(
                f"black_level_dn = {self.black_level_dn!r} must be below the largest ADC code "
                f"2^bits - 1 = {top} (bits = {self.bits}): every pixel would read {top} DN, whatever "
                "the light"
            )
        t = self.auto_exposure.target_dn
        if t is not None and not self.black_level_dn < t <= top:
            raise ValueError(
                f"auto_exposure.target_dn = {t!r} must lie above black_level_dn = "
                f"{self.black_level_dn!r} and at most 2^bits - 1 = {top} (bits = {self.bits})"
            )
        if not math.isfinite(self.dark_current_at_temperature):
            dt = self.temperature_c - self.dark_reference_temperature_c
            raise ValueError(
                f"dark current at temperature_c = {self.temperature_c!r}: dark_current_e_per_s = "
                f"{self.dark_current_e_per_s!r} doubling every dark_doubling_k = "
                f"{self.dark_doubling_k!r} K over {dt:.6g} K is 2^{dt / self.dark_doubling_k:.6g} "
                "times larger, beyond any finite number; expected a doubling interval of a few "
                "kelvin (REFERENCE.md: ~8 K) or a temperature nearer the reference"
            )
        return self

    def _dark_factor(self) -> float:
        """2^(dT / doubling) (inf when it overflows)."""
        dt = self.temperature_c - self.dark_reference_temperature_c
        try:
            return 2.0 ** (dt / self.dark_doubling_k)
        except OverflowError:
            return math.inf

    @property
    def temperature_k(self) -> float:
        return self.temperature_c + 273.15

    @property
    def dark_current_at_temperature(self) -> float:
        """Mean dark current [e-/s] at ``temperature_c`` (doubling every dark_doubling_k)."""
        if self.dark_current_e_per_s == 0:
            return 0.0
        return self.dark_current_e_per_s * self._dark_factor()

    @property
    def max_dn(self) -> int:
        """Largest ADC code, 2^bits - 1."""
        return 2**self.bits - 1

    @property
    def saturation_dn(self) -> int:
        """DN of a pixel at full well: min(2^bits - 1, round(K * full_well + black level))."""
        x = math.floor(self.gain_dn_per_e * self.full_well_e + self.black_level_dn + 0.5)
        return int(min(self.max_dn, x))

    @property
    def prnu(self) -> float:
        """PRNU as a fraction."""
        return self.prnu_percent / 100.0
