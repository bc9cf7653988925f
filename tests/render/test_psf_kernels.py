"""PSF kernels: normalisation, analytic moments, Airy FWHM / encircled energy, convolution."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage, special

from lunarsim.errors import InputError
from lunarsim.render import psf
from lunarsim.render import tolerances as tol
from lunarsim.render.sensor_config import PsfConfig

REL_MOMENT = 0.01  # relative tolerance on kernel second moments
REL_FWHM = 0.01  # Airy FWHM against 1.029 lambda N


def axis_variance(k: np.ndarray) -> float:
    """Second moment along axis 0 of a centred kernel [px^2]."""
    r = k.shape[0] // 2
    y = np.arange(-r, r + 1)
    return float((k.sum(axis=1) * y**2).sum())


def fwhm_of_profile(profile: np.ndarray, spacing: float) -> float:
    """Full width at half maximum of a symmetric, centred 1-D profile (linear interpolation)."""
    c = profile.size // 2
    half = profile[c:] / profile[c]
    i = int(np.argmax(half < 0.5))
    x0, x1 = i - 1, i
    frac = (half[x0] - 0.5) / (half[x0] - half[x1])
    return 2.0 * (x0 + frac) * spacing


@pytest.mark.parametrize(
    "kernel",
    [
        psf.gaussian_kernel(0.7),
        psf.multi_gaussian_kernel([(0.7, 0.5), (0.3, 2.0)]),
        psf.airy_kernel(600e-9, 8.0, 5.5e-6),
        psf.pillbox_kernel(5.0),
    ],
)
def test_kernels_are_normalised_nonnegative_odd(kernel):
    assert kernel.shape[0] % 2 == 1 and kernel.shape[1] % 2 == 1
    assert kernel.min() >= 0
    assert kernel.sum() == pytest.approx(1.0, abs=1e-12)
    # centred and symmetric
    np.testing.assert_allclose(kernel, kernel[::-1, ::-1], atol=1e-12)


@pytest.mark.parametrize("sigma", [0.8, 1.3, 2.5])  # smooth enough for the box correction
def test_gaussian_variance_is_sigma2_plus_pixel_box(sigma):
    k = psf.gaussian_kernel(sigma, radius_px=int(np.ceil(7 * sigma)))
    assert axis_variance(k) == pytest.approx(sigma**2 + 1 / 12, rel=REL_MOMENT)


def test_multi_gaussian_variance_is_weighted_sum():
    g = [(3.0, 0.6), (1.0, 2.0)]  # weights normalised to 0.75 / 0.25
    k = psf.multi_gaussian_kernel(g, radius_px=14)
    want = 0.75 * (0.36 + 1 / 12) + 0.25 * (4.0 + 1 / 12)
    assert axis_variance(k) == pytest.approx(want, rel=REL_MOMENT)


@pytest.mark.parametrize("wavelength, fnum", [(550e-9, 4.0), (800e-9, 11.0)])
def test_airy_fwhm_is_1p03_lambda_n(wavelength, fnum):
    lam_n = wavelength * fnum
    pitch = lam_n / 40.0  # fine sampling, point-sampled
    k = psf.airy_kernel(wavelength, fnum, pitch, radius_px=80, oversample=1)
    fwhm = fwhm_of_profile(k[k.shape[0] // 2], pitch)
    assert fwhm == pytest.approx(1.029 * lam_n, rel=REL_FWHM)


def test_airy_encircled_energy_matches_bessel_formula():
    # EE(x) = 1 - J0(x)^2 - J1(x)^2 with x = pi r / (lambda N); the kernel is truncated
    # at the 5th dark ring and renormalised, so compare EE(1st ring) / EE(5th ring).
    wavelength, fnum = 600e-9, 5.0
    pitch = wavelength * fnum / 12.0
    k = psf.airy_kernel(wavelength, fnum, pitch, oversample=3)
    r = k.shape[0] // 2
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    rho = np.hypot(x, y) * pitch / (wavelength * fnum)  # in units of lambda N
    first = float(k[rho <= psf.AIRY_DARK_RINGS[0]].sum())

    def ee(z):
        v = np.pi * z
        return 1 - special.j0(v) ** 2 - special.j1(v) ** 2

    want = ee(psf.AIRY_DARK_RINGS[0]) / ee(psf.AIRY_DARK_RINGS[-1])
    assert first == pytest.approx(want, rel=0.02)


def test_pillbox_second_moment_is_r2_over_4_plus_box():
    d = 9.0
    k = psf.pillbox_kernel(d, oversample=16)
    assert axis_variance(k) == pytest.approx((d / 2) ** 2 / 4 + 1 / 12, rel=0.02)
    assert psf.pillbox_kernel(0.0).shape == (1, 1)


def test_defocus_adds_variance_to_base_kernel():
    cfg = PsfConfig(kind="gaussian", sigma_px=1.0, radius_px=7, defocus_diameter_um=55.0)
    k = psf.kernel_from_config(cfg, wavelength_m=6e-7, f_number=8.0, pixel_pitch_m=5.5e-6)
    base = psf.gaussian_kernel(1.0, radius_px=7)
    disk = psf.pillbox_kernel(10.0, oversample=5)
    assert axis_variance(k) == pytest.approx(axis_variance(base) + axis_variance(disk), rel=REL_MOMENT)


def test_blur_circle_geometry():
    assert psf.blur_circle_diameter_m(0.01, 0.05, 10.0, 10.0) == 0.0
    far = psf.blur_circle_diameter_m(0.01, 0.05, 10.0, 1e12)
    assert far == pytest.approx(0.01 * 0.05 / (10.0 - 0.05), rel=1e-6)


def test_user_kernel_is_loaded_and_normalised(tmp_path):
    p = tmp_path / "k.npy"
    raw = np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], float)
    np.save(p, raw)
    cfg = PsfConfig(kind="kernel", kernel_path=str(p))
    k = psf.kernel_from_config(cfg, wavelength_m=6e-7, f_number=8.0, pixel_pitch_m=5.5e-6)
    np.testing.assert_allclose(k, raw / 8.0)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.ones((2, 3)), "odd"),
        (np.array([[0, -1, 0], [0, 1, 0], [0, 0, 0]], float), "negative"),
        (np.full((3, 3), np.nan), "NaN"),
        (np.zeros((3, 3)), "sum"),
    ],
)
def test_bad_user_kernel_names_the_file(tmp_path, bad, match):
    p = tmp_path / "bad.npy"
    np.save(p, bad)
    with pytest.raises(InputError, match=match) as e:
        psf.load_kernel(p)
    assert "bad.npy" in str(e.value)


def test_missing_kernel_file():
    with pytest.raises(InputError, match="not found"):
        psf.load_kernel("/nonexistent/kernel.npy")


def test_apply_psf_conserves_energy_and_matches_direct_convolution():
    k = psf.airy_kernel(600e-9, 8.0, 5.5e-6)
    img = np.zeros((64, 64))
    img[30, 33] = 1000.0
    img[20, 20] = 10.0
    out = psf.apply_psf(img, k)
    assert out.sum() == pytest.approx(img.sum(), rel=1e-5)
    direct = ndimage.convolve(img, k, mode="mirror")
    np.testing.assert_allclose(out, direct, atol=1e-3)
    flat = np.full((40, 50), 123.0)
    np.testing.assert_allclose(psf.apply_psf(flat, k), flat, rtol=1e-5)


@pytest.mark.parametrize("kernel", ["airy", "gaussian", "defocused"])
@pytest.mark.parametrize("where", [(128, 128), (0, 0), (3, 250), (255, 17)])
def test_point_source_keeps_its_photons_anywhere_on_the_image(kernel, where):
    k = {
        "airy": lambda: psf.airy_kernel(600e-9, 8.0, 5.5e-6),
        "gaussian": lambda: psf.gaussian_kernel(1.5),
        "defocused": lambda: psf.combine(psf.gaussian_kernel(0.7), psf.pillbox_kernel(6.0)),
    }[kernel]()
    img = np.zeros((256, 256))
    img[where] = 1e6
    out = psf.apply_psf(img, k)
    assert abs(out.sum() / img.sum() - 1.0) < tol.PSF_ENERGY_REL
    assert out.min() >= 0.0
    # no light appears outside the kernel's reach (the float32 FFT spread round-off there)
    r = k.shape[0] // 2
    far = np.ones(img.shape, bool)
    far[max(where[0] - r, 0):where[0] + r + 1, max(where[1] - r, 0):where[1] + r + 1] = False
    assert out[far].sum() < tol.PSF_ENERGY_REL * img.sum() * 1e-3
