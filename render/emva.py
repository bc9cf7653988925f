"""EMVA 1288 photon-transfer characterisation of a simulated camera (lunarsim's own code).

Measurement (:func:`simulate_series`): the sensor is flat-field illuminated (optics, PSF and
vignetting bypassed, as in the standard's lens-less set-up) at a fixed exposure time with
``n_levels`` equally spaced irradiances from just above dark to beyond saturation, one
frame pair per level, plus a dark pair. Because the standard reads the saturation at the
variance peak, the interval around the coarse peak is then refined with ``n_refine`` more
levels (pairs). Finally stacks of L frames are taken dark and at 50 % of saturation for the
spatial (non-uniformity) figures.

Analysis (:func:`analyze`), with the equations of EMVA 1288 (R3.1 / 4.0):

- per pair A, B (N pixels): ``mu_y = (<y_A> + <y_B>) / 2``,
  ``sigma_y^2 = <(y_A - y_B)^2> / 2 - (<y_A> - <y_B>)^2 / 2``;
- saturation: the level with the largest ``sigma_y^2`` (``mu_p.sat``, ``mu_y.sat``);
- fit range: ``0 < mu_y - mu_y.dark <= 0.7 (mu_y.sat - mu_y.dark)``;
- system gain K: slope of ``sigma_y^2 - sigma_y.dark^2`` against ``mu_y - mu_y.dark``;
- responsivity R: slope of ``mu_y - mu_y.dark`` against ``mu_p``; ``eta = R / K``;
- temporal dark noise ``sigma_d = sqrt(sigma_y.dark^2 - 1/12) / K`` (if ``sigma_y.dark^2 <
  0.24 DN^2`` it cannot be resolved and ``0.40 / K`` is reported as an upper limit);
- saturation capacity ``mu_e.sat = eta mu_p.sat``;
- absolute sensitivity threshold ``mu_p.min = (sigma_y.dark / K + 1/2) / eta``; dynamic range
  ``mu_p.sat / mu_p.min``; ``SNR_max = sqrt(mu_e.sat)``;
- stacks: spatial variance of the L-frame mean minus the residual temporal part,
  ``s_y^2 = var_xy(<y>_L) - sigma_y,stack^2 / L``; ``DSNU = s_y.dark / K`` [e-],
  ``PRNU = sqrt(s_y.50^2 - s_y.dark^2) / (mu_y.50 - mu_y.dark)``;
- linearity error: half the spread of the relative deviations from a straight-line fit of
  ``mu_y - mu_y.dark`` against ``mu_p`` over 5-95 % of the saturation range.

Spatial figures are computed over the whole window (no high-pass filtering: the simulated
flat field is exactly uniform); defect pixels, if configured, are included.

Validity (:func:`check_measurable`, run by :func:`characterize` before simulating): the
method needs an unclipped dark signal (black level at least :data:`DARK_CLIP_SIGMA` standard
deviations of the dark pixels above 0 DN and below 2^bits - 1; otherwise the clipped dark
variance inflates K, e.g. +127 % at gain 50 DN/e- and 12 bits) and a window of at least
:data:`MIN_PIXELS` pixels. The pair variance uses the unbiased ``N / (N - 1)`` form (the
standard's formula is low by 1/N: -25 % on a 2 x 2 window), and the result carries the
standard error of K from the photon-transfer fit; above :data:`MAX_K_REL_ERROR` a warning
says the figures are uncertain.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lunarsim.errors import InputError, OutputError, bad_value

from .sensor import Sensor, check_exposure

log = logging.getLogger(__name__)

#: Quantisation noise variance of an ideal ADC [DN^2].
SIGMA_Q2 = 1.0 / 12.0
#: Below this dark variance [DN^2] the standard considers sigma_d unresolvable.
MIN_DARK_VARIANCE_DN2 = 0.24
#: Fit range upper limit as a fraction of the saturation signal.
FIT_FRACTION = 0.7
#: The dark signal of every pixel must lie this many standard deviations (temporal and DSNU)
#: inside the ADC range; clipping the dark noise biases the variance and with it K.
DARK_CLIP_SIGMA = 3.0
#: Smallest measured window [pixels] (16 x 16): fewer give K no better than ~+-5 %.
MIN_PIXELS = 256
#: Relative standard error of K above which the result comes with a warning.
MAX_K_REL_ERROR = 0.02


def pair_statistics(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Mean and temporal variance [DN, DN^2] of a frame pair (EMVA 1288 difference method)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise InputError(f"frame pair shapes {a.shape}, {b.shape}: expected two equal (H, W) images")
    if a.size < 2:
        raise InputError(f"frame pair of {a.size} pixel: expected at least 2 pixels")
    # = N / (N - 1) [<(y_A - y_B)^2> / 2 - (<y_A> - <y_B>)^2 / 2]: the standard's formula
    # without its -1/N bias (negligible on a full detector, -25 % on 2 x 2 pixels)
    return 0.5 * float(a.mean() + b.mean()), 0.5 * float(np.var(a - b, ddof=1))


def stack_statistics(stack: np.ndarray) -> tuple[float, float, float]:
    """Mean, temporal variance and corrected spatial variance of an (L, H, W) stack.

    Returns ``(mu_y, sigma_y^2, s_y^2)`` with ``s_y^2 = var_xy(<y>_L) - sigma_y^2 / L``.
    """
    s = np.asarray(stack, dtype=np.float64)
    if s.ndim != 3 or s.shape[0] < 2:
        raise InputError(f"frame stack shape {s.shape}: expected (L, H, W) with L >= 2")
    L = s.shape[0]
    mean_img = s.mean(axis=0)
    temporal = float(s.var(axis=0, ddof=1).mean())
    spatial = float(mean_img.var(ddof=1)) - temporal / L
    return float(mean_img.mean()), temporal, spatial


@dataclass
class MeasurementSeries:
    """Statistics of a simulated EMVA 1288 measurement (photon counts per pixel per frame)."""

    exposure_s: float
    mu_p: np.ndarray
    """(n,) mean photons per pixel of each level."""
    mu_y: np.ndarray
    """(n,) mean DN of each level (pair)."""
    var_y: np.ndarray
    """(n,) temporal variance of each level [DN^2]."""
    mu_y_dark: float
    var_y_dark: float
    stack_length: int
    dark_stack: tuple[float, float, float]
    """(mu_y, sigma_y^2, s_y^2) of the dark stack."""
    bright_stack: tuple[float, float, float]
    bright_mu_p: float
    shape: tuple[int, int]
    frames: int = 0


@dataclass
class EmvaResult:
    """Recovered EMVA 1288 parameters, curves and (optionally) the configured values."""

    K_dn_per_e: float
    eta: float
    responsivity_dn_per_photon: float
    sigma_y_dark_dn: float
    sigma_d_e: float
    sigma_d_upper_limit: bool
    mu_y_dark_dn: float
    mu_p_sat: float
    mu_y_sat_dn: float
    saturation_capacity_e: float
    dsnu_e: float
    prnu_percent: float
    mu_p_min: float
    dynamic_range: float
    dynamic_range_db: float
    dynamic_range_bits: float
    snr_max: float
    snr_max_db: float
    linearity_error_percent: float
    K_rel_std_error: float
    """Relative standard error of K from the photon-transfer fit (scatter of the levels)."""
    exposure_s: float
    stack_length: int
    shape: tuple[int, int]
    frames: int
    curves: dict[str, list[float]] = field(default_factory=dict)
    nominal: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The scalar figures (no curves)."""
        d = asdict(self)
        d.pop("curves")
        return d

    def snr_model(self, mu_p: np.ndarray) -> np.ndarray:
        """Linear-model SNR ``eta mu_p / sqrt(sigma_d^2 + sigma_q^2 / K^2 + eta mu_p)``."""
        return linear_snr(self.eta * np.asarray(mu_p, dtype=np.float64), self.sigma_d_e**2, self.K_dn_per_e)


def linear_snr(mu_e, sigma_d2_e2, gain_dn_per_e):
    """EMVA 1288 linear-model SNR of a pixel holding ``mu_e`` mean photo-electrons:
    ``mu_e / sqrt(sigma_d^2 + sigma_q^2 / K^2 + mu_e)`` (``sigma_d^2`` [e-^2]: dark temporal
    variance, read noise and dark-current shot noise; ``sigma_q^2`` = 1/12 DN^2)."""
    return mu_e / np.sqrt(sigma_d2_e2 + SIGMA_Q2 / gain_dn_per_e**2 + mu_e)


def _fit(x: np.ndarray, y: np.ndarray, what: str) -> tuple[float, float, float]:
    """Straight-line fit: (slope, offset, standard error of the slope)."""
    if x.size < 2 or np.ptp(x) <= 0:
        raise InputError(
            f"{what}: {x.size} usable level(s) in the fit range: expected >= 2 distinct (is the "
            "sensor saturated or its dark signal clipped? see lunarsim.render.emva.check_measurable)"
        )
    slope, offset = np.polyfit(x, y, 1)
    se = math.inf
    if x.size > 2:
        resid = y - (slope * x + offset)
        se = math.sqrt(float(resid @ resid) / (x.size - 2) / float(((x - x.mean()) ** 2).sum()))
    return float(slope), float(offset), se


def _degenerate(what: str, value: float) -> InputError:
    return InputError(
        f"photon transfer analysis: {what} = {value!r}: the measurement is degenerate (dark "
        "signal clipped, no usable signal range or too few pixels); check the sensor with "
        "lunarsim.render.emva.check_measurable"
    )


def analyze(series: MeasurementSeries) -> EmvaResult:
    """Photon-transfer analysis of a measurement series (equations in the module docstring)."""
    order = np.argsort(series.mu_p)
    mu_p = np.asarray(series.mu_p, dtype=np.float64)[order]
    mu_y = np.asarray(series.mu_y, dtype=np.float64)[order]
    var_y = np.asarray(series.var_y, dtype=np.float64)[order]
    if mu_p.size < 3:
        raise bad_value("number of irradiance levels", mu_p.size, ">= 3 (the standard asks for >= 50)")
    mu_d, var_d = series.mu_y_dark, series.var_y_dark
    isat = int(np.argmax(var_y))
    mu_y_sat, mu_p_sat = float(mu_y[isat]), float(mu_p[isat])
    sig = mu_y - mu_d
    top = FIT_FRACTION * (mu_y_sat - mu_d)
    sel = (sig > 0) & (sig <= top) & (np.arange(mu_p.size) <= isat)
    K, _, K_se = _fit(sig[sel], (var_y - var_d)[sel], "photon transfer (K) fit")
    if not (K > 0 and math.isfinite(K)):
        raise InputError(f"photon transfer fit gave K = {K!r}: expected > 0 (is the series saturated?)")
    R, _, _ = _fit(mu_p[sel], sig[sel], "responsivity fit")
    eta = R / K
    if not (eta > 0 and math.isfinite(eta)):
        raise _degenerate("eta", eta)
    if not (var_d >= 0 and math.isfinite(var_d)):
        raise _degenerate("dark variance sigma_y.dark^2", var_d)
    upper = var_d < MIN_DARK_VARIANCE_DN2
    sigma_d = 0.40 / K if upper else math.sqrt(var_d - SIGMA_Q2) / K
    mu_e_sat = eta * mu_p_sat
    mu_p_min = (math.sqrt(var_d) / K + 0.5) / eta
    dr = mu_p_sat / mu_p_min
    if not (dr > 0 and math.isfinite(dr)):
        raise _degenerate("dynamic range", dr)
    d_mu, d_t, d_s = series.dark_stack
    b_mu, b_t, b_s = series.bright_stack
    dsnu = math.sqrt(max(d_s, 0.0)) / K
    prnu = math.sqrt(max(b_s - d_s, 0.0)) / (b_mu - d_mu) * 100.0 if b_mu > d_mu else float("nan")
    le = _linearity_error(mu_p, sig, mu_y_sat - mu_d, isat)
    snr = np.where(var_y > 0, sig / np.sqrt(np.maximum(var_y, 1e-300)), 0.0)
    res = EmvaResult(
        K_dn_per_e=K,
        eta=eta,
        responsivity_dn_per_photon=R,
        sigma_y_dark_dn=math.sqrt(var_d),
        sigma_d_e=sigma_d,
        sigma_d_upper_limit=bool(upper),
        mu_y_dark_dn=mu_d,
        mu_p_sat=mu_p_sat,
        mu_y_sat_dn=mu_y_sat,
        saturation_capacity_e=mu_e_sat,
        dsnu_e=dsnu,
        prnu_percent=prnu,
        mu_p_min=mu_p_min,
        dynamic_range=dr,
        dynamic_range_db=20.0 * math.log10(dr),
        dynamic_range_bits=math.log2(dr),
        snr_max=math.sqrt(max(mu_e_sat, 0.0)),
        snr_max_db=10.0 * math.log10(max(mu_e_sat, 1e-300)),
        linearity_error_percent=le,
        K_rel_std_error=K_se / K,
        exposure_s=series.exposure_s,
        stack_length=series.stack_length,
        shape=tuple(series.shape),
        frames=series.frames,
    )
    res.curves = {
        "mu_p": mu_p.tolist(),
        "mu_y_dn": mu_y.tolist(),
        "var_y_dn2": var_y.tolist(),
        "snr": snr.tolist(),
        "snr_model": res.snr_model(mu_p).tolist(),
        "in_fit": sel.tolist(),
    }
    return res


def _linearity_error(mu_p: np.ndarray, sig: np.ndarray, sat_sig: float, isat: int) -> float:
    sel = (sig >= 0.05 * sat_sig) & (sig <= 0.95 * sat_sig) & (np.arange(mu_p.size) <= isat)
    if sel.sum() < 3:
        return float("nan")
    a, b = np.polyfit(mu_p[sel], sig[sel], 1)
    fit = a * mu_p[sel] + b
    dev = (sig[sel] - fit) / fit * 100.0
    return float(0.5 * (dev.max() - dev.min()))


# --------------------------------------------------------------------------- simulation


def simulate_series(
    sensor: Sensor,
    *,
    n_levels: int = 50,
    n_refine: int = 20,
    stack_length: int = 16,
    exposure_s: float | None = None,
    max_factor: float = 1.3,
) -> MeasurementSeries:
    """Simulate the EMVA 1288 flat-field series with ``sensor`` (see module docstring).

    Parameters
    ----------
    sensor : Sensor
        The camera (its window shape is the measured area).
    n_levels : int
        Equally spaced irradiance levels (>= 50 for a standard-conforming series).
    n_refine : int
        Extra levels inside the interval around the coarse variance peak.
    stack_length : int
        L, frames per stack for DSNU / PRNU (>= 16 recommended).
    exposure_s : float, optional
        Exposure time; default the configured one.
    max_factor : float
        Highest level as a multiple of the nominal saturation photon count.
    """
    cfg = sensor.config
    t = check_exposure(cfg.exposure_s if exposure_s is None else exposure_s)
    if n_levels < 3:
        raise bad_value("n_levels", n_levels, ">= 3 (the standard asks for >= 50)")
    if stack_length < 2:
        raise bad_value("stack_length", stack_length, ">= 2 (the standard asks for >= 16)")
    if not max_factor > 1.0:
        raise bad_value("max_factor", max_factor, "> 1 (levels must go beyond saturation)")
    index = iter(range(2**62))

    def frame(mu: float) -> np.ndarray:
        img = np.full(sensor.shape, mu)
        return sensor.detect(img, exposure_s=t, frame_index=next(index)).dn

    def pair(mu: float) -> tuple[float, float]:
        return pair_statistics(frame(mu), frame(mu))

    dark_e = cfg.dark_current_at_temperature * t
    sat_nominal = max(cfg.full_well_e - dark_e, 1.0) / sensor.eta
    sat_nominal = min(sat_nominal, (cfg.max_dn - cfg.black_level_dn) / (cfg.gain_dn_per_e * sensor.eta))
    levels = list(np.linspace(0.0, max_factor * sat_nominal, n_levels + 1)[1:])
    stats = [pair(m) for m in levels]
    mu_d, var_d = pair(0.0)
    if n_refine > 0:
        i = int(np.argmax([v for _, v in stats]))
        lo = levels[i - 1] if i > 0 else 0.0
        hi = levels[i + 1] if i + 1 < len(levels) else levels[i] * 1.05
        extra = list(np.linspace(lo, hi, n_refine + 2)[1:-1])
        levels += extra
        stats += [pair(m) for m in extra]
    mu_y = np.array([m for m, _ in stats])
    var_y = np.array([v for _, v in stats])
    mu_p_sat = levels[int(np.argmax(var_y))]
    dark = np.stack([frame(0.0) for _ in range(stack_length)])
    bright_mu = 0.5 * mu_p_sat
    bright = np.stack([frame(bright_mu) for _ in range(stack_length)])
    return MeasurementSeries(
        exposure_s=t,
        mu_p=np.array(levels),
        mu_y=mu_y,
        var_y=var_y,
        mu_y_dark=mu_d,
        var_y_dark=var_d,
        stack_length=stack_length,
        dark_stack=stack_statistics(dark),
        bright_stack=stack_statistics(bright),
        bright_mu_p=bright_mu,
        shape=sensor.shape,
        frames=next(index),
    )


def check_measurable(sensor: Sensor, exposure_s: float | None = None) -> None:
    """Refuse a camera the photon-transfer method cannot characterise (module docstring).

    Raises
    ------
    InputError
        A window below :data:`MIN_PIXELS` pixels, or a dark signal clipped by the ADC: the
        dark level of the pixels (black level + K x dark signal, spread by the temporal dark
        noise and the DSNU) must lie :data:`DARK_CLIP_SIGMA` sigma inside [0, 2^bits - 1].
    """
    cfg = sensor.config
    n = sensor.shape[0] * sensor.shape[1]
    if n < MIN_PIXELS:
        raise InputError(
            f"measured window {sensor.shape[0]} x {sensor.shape[1]} = {n} pixels: expected at least "
            f"{MIN_PIXELS} (e.g. --size 16 or more): the pair variances of {n} pixels give K only to "
            f"about +-{100 * math.sqrt(2.0 / n) / 3:.0f} %"
        )
    t = check_exposure(cfg.exposure_s if exposure_s is None else exposure_s)
    K = cfg.gain_dn_per_e
    dark_e = cfg.dark_current_at_temperature * t
    level = cfg.black_level_dn + K * dark_e
    spread = K * math.sqrt(cfg.read_noise_e**2 + dark_e + cfg.dsnu_e**2)
    low, high = level - DARK_CLIP_SIGMA * spread, level + DARK_CLIP_SIGMA * spread
    if low < 0 or high > cfg.max_dn:
        where = "0 DN" if low < 0 else f"2^bits - 1 = {cfg.max_dn} DN"
        raise InputError(
            f"camera.sensor: the dark signal is clipped at {where}: black_level_dn = "
            f"{cfg.black_level_dn!r} + dark {K * dark_e:.4g} DN, spread {spread:.4g} DN (gain_dn_per_e = "
            f"{K!r} x sqrt(read_noise_e^2 + dark electrons + dsnu_e^2)) at bits = {cfg.bits}; the "
            f"photon transfer method needs the dark level {DARK_CLIP_SIGMA:g} sigma inside the ADC "
            "range (clipped noise inflates K): lower gain_dn_per_e, raise black_level_dn or bits, "
            "or shorten the exposure"
        )


def characterize(sensor: Sensor, **kwargs) -> EmvaResult:
    """Check the camera (:func:`check_measurable`), simulate the series
    (:func:`simulate_series` keywords) and analyse it.

    The result's ``nominal`` holds the configured values for comparison. A K standard error
    above :data:`MAX_K_REL_ERROR` is logged as a warning.
    """
    check_measurable(sensor, kwargs.get("exposure_s"))
    series = simulate_series(sensor, **kwargs)
    res = analyze(series)
    res.nominal = sensor.nominal(series.exposure_s)
    if not res.K_rel_std_error <= MAX_K_REL_ERROR:
        log.warning(
            "K = %.4g DN/e- is uncertain to +-%.1f %% (standard error of the photon-transfer fit "
            "over %d x %d pixels); measure a larger window or more levels for a reliable result",
            res.K_dn_per_e, 100 * res.K_rel_std_error, *sensor.shape,
        )
    return res


# --------------------------------------------------------------------------- report


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    return x


def write_report(result: EmvaResult, out_dir: str | Path, *, plots: bool = True) -> dict[str, str]:
    """Write ``results.json`` and the photon-transfer / SNR plots (PNG) into ``out_dir``.

    Returns
    -------
    dict
        Name -> path of each file written.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"output directory {str(out)!r}: cannot create ({e.strerror})") from None
    if not os.access(out, os.W_OK):
        raise OutputError(f"output directory {str(out)!r}: not writable")
    files = {"results": out / "results.json"}
    doc = {"standard": "EMVA 1288 (photon transfer method), lunarsim simulation", **asdict(result)}
    _atomic_write(files["results"], (json.dumps(_jsonable(doc), indent=2) + "\n").encode())
    if plots:
        files["photon_transfer"] = out / "photon_transfer.png"
        files["snr"] = out / "snr.png"
        _plot_ptc(result, files["photon_transfer"])
        _plot_snr(result, files["snr"])
    return {k: str(v) for k, v in files.items()}


def _figure(figsize=(6.4, 4.4)):
    """A pyplot-free Agg figure and axes (no global backend state; lazy import)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots()


def _save(fig, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120, format="png")
    os.replace(tmp, path)


def _plot_ptc(r: EmvaResult, path: Path) -> None:
    c = r.curves
    x = np.array(c["mu_y_dn"]) - r.mu_y_dark_dn
    y = np.array(c["var_y_dn2"]) - r.sigma_y_dark_dn**2
    fit = np.array(c["in_fit"], dtype=bool)
    fig, ax = _figure()
    ax.plot(x[~fit], y[~fit], "o", mfc="none", color="0.5", label="data")
    ax.plot(x[fit], y[fit], "o", color="C0", label="fit range")
    xx = np.linspace(0, x.max(), 2)
    ax.plot(xx, r.K_dn_per_e * xx, "-", color="C1", label=f"K = {r.K_dn_per_e:.4g} DN/e-")
    ax.axvline(r.mu_y_sat_dn - r.mu_y_dark_dn, ls="--", color="C3", label="saturation")
    ax.set_xlabel(r"$\mu_y - \mu_{y.dark}$ [DN]")
    ax.set_ylabel(r"$\sigma_y^2 - \sigma_{y.dark}^2$ [DN$^2$]")
    ax.set_title("Photon transfer")
    ax.legend()
    fig.tight_layout()
    _save(fig, path)


def _plot_snr(r: EmvaResult, path: Path) -> None:
    c = r.curves
    mu_p = np.array(c["mu_p"])
    snr = np.array(c["snr"])
    ok = (mu_p > 0) & (snr > 0)
    fig, ax = _figure()
    ax.loglog(mu_p[ok], snr[ok], "o", label="measured")
    xx = np.geomspace(max(0.5 * r.mu_p_min, 1e-6), max(r.mu_p_sat, r.mu_p_min), 200)
    ax.loglog(xx, r.snr_model(xx), "-", label="linear model")
    ax.loglog(xx, np.sqrt(r.eta * xx), ":", label="ideal (shot noise)")
    ax.axvline(r.mu_p_min, ls="--", color="C3", label=r"$\mu_{p.min}$")
    ax.axvline(r.mu_p_sat, ls="--", color="C4", label=r"$\mu_{p.sat}$")
    ax.set_xlabel(r"$\mu_p$ [photons / pixel]")
    ax.set_ylabel("SNR")
    ax.set_title("Signal-to-noise ratio")
    ax.legend()
    fig.tight_layout()
    _save(fig, path)
