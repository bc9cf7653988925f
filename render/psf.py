"""Point-spread functions of the camera optics, applied to the photon image.

Every kernel is a (2r+1, 2r+1) float64 array, centred on its middle element, integrated over
the (square, 100 % fill factor) pixel and normalised to sum to 1, so convolving with it
conserves the number of photons. Coordinates are in pixels of the detector.

Kinds: Gaussian (exact pixel integral with erf), Airy (diffraction of a circular aperture,
``I(r) = [2 J1(x) / x]^2`` with ``x = pi r / (lambda N)``; FWHM = 1.029 lambda N), a weighted
sum of Gaussians, a user kernel from a ``.npy`` file, and geometric defocus (a uniform disk,
"pillbox", of the blur-circle diameter) that can be convolved onto any of them.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from scipy import signal, special

from lunarsim.errors import InputError, bad_value

from .sensor_config import PsfConfig

log = logging.getLogger(__name__)

#: First five zeros of J1 divided by pi: dark rings of the Airy pattern at r = z * lambda N.
AIRY_DARK_RINGS = (1.2197, 2.2331, 3.2383, 4.2411, 5.2428)


def _grid(radius: int, oversample: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel sample offsets [px] of a (2r+1)^2 kernel, shape (n, n) with n = (2r+1) * s."""
    s = int(oversample)
    n = (2 * radius + 1) * s
    x = (np.arange(n) + 0.5) / s - (radius + 0.5)
    return np.meshgrid(x, x, indexing="ij")


def _bin(samples: np.ndarray, oversample: int) -> np.ndarray:
    """Average s x s blocks of sub-samples into pixels."""
    s = int(oversample)
    n = samples.shape[0] // s
    return samples.reshape(n, s, n, s).mean(axis=(1, 3))


def normalize(kernel: np.ndarray, *, name: str = "psf kernel") -> np.ndarray:
    """Check a kernel (2-D, odd sides, finite, >= 0, positive sum) and scale it to sum 1."""
    k = np.asarray(kernel, dtype=np.float64)
    if k.ndim != 2 or k.shape[0] % 2 == 0 or k.shape[1] % 2 == 0:
        raise bad_value(f"{name} shape", k.shape, "a 2-D array with odd height and width")
    if not np.all(np.isfinite(k)) or np.any(k < 0):
        raise InputError(f"{name}: has NaN, infinite or negative values: expected finite values >= 0")
    total = k.sum()
    if total <= 0:
        raise bad_value(f"{name} sum", float(total), "> 0")
    return k / total


def gaussian_kernel(sigma_px: float, *, radius_px: int | None = None) -> np.ndarray:
    """Pixel-integrated isotropic Gaussian.

    Parameters
    ----------
    sigma_px : float
        Standard deviation of the continuous Gaussian [px], > 0.
    radius_px : int, optional
        Half-size; default ceil(4 sigma), at least 1.

    Returns
    -------
    (2r+1, 2r+1) float64, sums to 1. Its variance per axis is sigma^2 + 1/12 (pixel box).
    """
    if not sigma_px > 0:
        raise bad_value("psf.sigma_px", sigma_px, "> 0")
    r = max(1, math.ceil(4.0 * sigma_px)) if radius_px is None else int(radius_px)
    edges = (np.arange(-r, r + 2) - 0.5) / (math.sqrt(2.0) * sigma_px)
    g = 0.5 * np.diff(special.erf(edges))
    return normalize(np.outer(g, g))


def multi_gaussian_kernel(
    gaussians: list[tuple[float, float]], *, radius_px: int | None = None
) -> np.ndarray:
    """Weighted sum of pixel-integrated Gaussians ``[(weight, sigma_px), ...]`` (weights normalised)."""
    if not gaussians:
        raise bad_value("psf.gaussians", gaussians, "at least one (weight, sigma_px) pair")
    r = max(1, math.ceil(4.0 * max(s for _, s in gaussians))) if radius_px is None else int(radius_px)
    total = sum(w for w, _ in gaussians)
    out = np.zeros((2 * r + 1, 2 * r + 1))
    for w, s in gaussians:
        if not (w > 0 and s > 0):
            raise bad_value("psf.gaussians entry", (w, s), "weight > 0 and sigma_px > 0")
        out += (w / total) * gaussian_kernel(s, radius_px=r)
    return normalize(out)


def airy_intensity(r: np.ndarray, wavelength_m: float, f_number: float) -> np.ndarray:
    """Normalised Airy pattern ``[2 J1(x)/x]^2``, ``x = pi r / (lambda N)``; r in metres, I(0) = 1."""
    x = np.pi * np.asarray(r, dtype=np.float64) / (wavelength_m * f_number)
    out = np.ones_like(x)
    nz = x > 1e-12
    out[nz] = (2.0 * special.j1(x[nz]) / x[nz]) ** 2
    return out


def airy_kernel(
    wavelength_m: float,
    f_number: float,
    pixel_pitch_m: float,
    *,
    radius_px: int | None = None,
    oversample: int = 5,
) -> np.ndarray:
    """Diffraction PSF of a circular aperture, integrated over square pixels.

    Parameters
    ----------
    wavelength_m : float
        Wavelength [m].
    f_number : float
        Working f-number N.
    pixel_pitch_m : float
        Sampling pitch [m] (the detector pixel pitch).
    radius_px : int, optional
        Half-size; default: out to the 5th dark ring (~98 % of the energy), at least 1.
        The truncated kernel is renormalised to 1.
    oversample : int
        Sub-samples per pixel and axis (1: point-sampled at pixel centres).

    Returns
    -------
    (2r+1, 2r+1) float64, sums to 1.
    """
    for name, v in (("wavelength_m", wavelength_m), ("f_number", f_number), ("pixel_pitch_m", pixel_pitch_m)):
        if not (v > 0 and math.isfinite(v)):
            raise bad_value(name, v, "a finite value > 0")
    scale = wavelength_m * f_number / pixel_pitch_m  # lambda N in pixels
    r = max(1, math.ceil(AIRY_DARK_RINGS[-1] * scale)) if radius_px is None else int(radius_px)
    xx, yy = _grid(r, oversample)
    rr = np.hypot(xx, yy) * pixel_pitch_m
    return normalize(_bin(airy_intensity(rr, wavelength_m, f_number), oversample))


def pillbox_kernel(diameter_px: float, *, oversample: int = 8) -> np.ndarray:
    """Uniform disk of the given diameter [px] (geometric defocus), pixel-integrated.

    A diameter below one sub-sample gives the identity kernel ``[[1.0]]``.
    """
    if not (diameter_px >= 0 and math.isfinite(diameter_px)):
        raise bad_value("defocus diameter_px", diameter_px, "a finite value >= 0")
    rad = 0.5 * diameter_px
    r = math.ceil(rad + 0.5) if rad > 0 else 0
    xx, yy = _grid(r, oversample)
    inside = (xx**2 + yy**2 <= rad**2).astype(np.float64)
    k = _bin(inside, oversample)
    if k.sum() <= 0:
        return np.ones((1, 1))
    return normalize(k)


def blur_circle_diameter_m(
    aperture_m: float, focal_length_m: float, focus_distance_m: float, object_distance_m: float
) -> float:
    """Geometric defocus blur-circle diameter on the focal plane (thin lens).

    ``c = D f |s - s_f| / (s (s_f - f))`` for an object at distance s with the lens focused
    at s_f (all in metres, s_f > f).
    """
    s, sf, f = object_distance_m, focus_distance_m, focal_length_m
    if not (sf > f > 0 and s > 0 and aperture_m > 0):
        raise bad_value("focus/object distance", (focus_distance_m, object_distance_m), "s_f > f > 0, s > 0")
    return aperture_m * f * abs(s - sf) / (s * (sf - f))


def load_kernel(path: str | Path) -> np.ndarray:
    """Read a user PSF kernel from a ``.npy`` file and normalise it (errors name the file)."""
    p = Path(path)
    try:
        k = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"psf.kernel_path = {str(p)!r}: file not found") from None
    except (OSError, ValueError) as e:
        raise InputError(f"psf.kernel_path = {str(p)!r}: not a readable .npy array ({e})") from None
    return normalize(k, name=f"psf kernel {str(p)!r}")


def combine(*kernels: np.ndarray) -> np.ndarray:
    """Convolve kernels (full overlap) into one normalised kernel."""
    out = np.ones((1, 1))
    for k in kernels:
        if k.shape != (1, 1):
            out = signal.convolve2d(out, k, mode="full")
    return normalize(out)


def kernel_from_config(
    cfg: PsfConfig, *, wavelength_m: float, f_number: float, pixel_pitch_m: float
) -> np.ndarray:
    """The (normalised) kernel a :class:`PsfConfig` describes, defocus included.

    Parameters
    ----------
    cfg : PsfConfig
    wavelength_m : float
        Effective wavelength (Airy).
    f_number : float
        Working f-number (Airy).
    pixel_pitch_m : float
        Detector pitch; converts the defocus diameter to pixels.
    """
    if cfg.kind == "none":
        base = np.ones((1, 1))
    elif cfg.kind == "gaussian":
        base = gaussian_kernel(cfg.sigma_px, radius_px=cfg.radius_px)
    elif cfg.kind == "multi_gaussian":
        base = multi_gaussian_kernel(cfg.gaussians, radius_px=cfg.radius_px)
    elif cfg.kind == "airy":
        base = airy_kernel(
            wavelength_m, f_number, pixel_pitch_m, radius_px=cfg.radius_px, oversample=cfg.oversample
        )
    else:
        base = load_kernel(cfg.kernel_path)
    defocus = pillbox_kernel(cfg.defocus_diameter_um * 1e-6 / pixel_pitch_m, oversample=max(cfg.oversample, 4))
    return combine(base, defocus)


def apply_psf(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Convolve an image with a normalised kernel, keeping its shape.

    Uses FFT convolution in float64 with symmetric (mirror) extension at the borders, so a
    flat field stays flat, and with a symmetric kernel the photons a point source sends past
    the border come back from its mirror image: the total is conserved to round-off (1e-12
    relative) anywhere on the image. The round-off values below 0 (at most ~1e-16 of the
    peak) are clipped; in float32 they added up to 1e-4 of a point source's light.

    Parameters
    ----------
    image : (H, W) float
        Photon (or irradiance) image.
    kernel : (2a+1, 2b+1) float
        Normalised kernel.

    Returns
    -------
    (H, W) float64
    """
    if kernel.shape == (1, 1):
        return np.asarray(image, dtype=np.float64) * float(kernel[0, 0])
    ry, rx = kernel.shape[0] // 2, kernel.shape[1] // 2
    padded = np.pad(np.asarray(image, dtype=np.float64), ((ry, ry), (rx, rx)), mode="symmetric")
    out = signal.fftconvolve(padded, np.asarray(kernel, dtype=np.float64), mode="valid")
    return np.maximum(out, 0.0, out=out)
