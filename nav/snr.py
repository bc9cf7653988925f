"""Signal-to-noise ratio of a dataset frame from the camera model (EMVA 1288 linear model).

The SNR of a frame is that of its mean signal level: ``mu_e`` mean photo-electrons per pixel
over the image (over the pixels that see terrain when the frame has a ``range`` layer), and
the temporal noise of a pixel at that level::

    SNR = mu_e / sqrt(mu_e + mu_dark + sigma_read^2 + sigma_q^2 / K^2)

(shot noise of the signal, dark-current shot noise ``mu_dark = mu_I(T) t``, read noise, and
the quantisation noise ``sigma_q^2 = 1/12 DN^2`` referred to the input through the system
gain K) - EMVA 1288's ``eta mu_p / sqrt(sigma_d^2 + sigma_q^2 / K^2 + eta mu_p)`` with
``sigma_d^2 = sigma_read^2 + mu_dark`` (:meth:`lunarsim.render.emva.EmvaResult.snr_model`).

``mu_e`` comes from the frame's noise-free ``radiance`` layer when the dataset has one: the
sensor's mean photons per pixel at the recorded exposure (optics, vignetting and PSF:
:meth:`lunarsim.render.sensor.Sensor.photons`) times the quantum efficiency, each pixel
limited at the full well less its dark charge; PRNU (mean 1) and DSNU (mean 0) leave the
mean unchanged. Without a radiance layer it is read from the image itself:
``(mean DN - black level) / K - mu_dark`` (noise and clipping included, so only an estimate).
"""

from __future__ import annotations

import math

import numpy as np

from lunarsim.render.emva import linear_snr


def temporal_snr(signal_e: float, *, dark_e: float, read_noise_e: float, gain_dn_per_e: float) -> float:
    """EMVA 1288 SNR of a pixel holding ``signal_e`` mean photo-electrons (module docstring;
    :func:`lunarsim.render.emva.linear_snr` with ``sigma_d^2 = sigma_read^2 + mu_dark``).

    Parameters
    ----------
    signal_e : float
        Mean photo-electrons [e-] (>= 0; 0 gives SNR 0).
    dark_e : float
        Mean dark electrons over the exposure, ``mu_I(T) t`` [e-].
    read_noise_e : float
        Read noise standard deviation [e-].
    gain_dn_per_e : float
        System gain K [DN/e-].
    """
    if not math.isfinite(signal_e):
        return math.nan
    sigma_d2 = max(float(dark_e), 0.0) + float(read_noise_e) ** 2
    return float(linear_snr(max(float(signal_e), 0.0), sigma_d2, float(gain_dn_per_e)))


def frame_snr(frame, scenario) -> dict[str, float]:
    """``{"snr", "signal_e"}`` of a dataset frame (``lunarsim.datasets`` Frame) of ``scenario``.

    NaN when the record has no exposure (``exposure_s``).
    """
    from lunarsim.render.sensor import Sensor

    cfg = scenario.camera.sensor
    t = frame.record.get("exposure_s")
    t = math.nan if t is None else float(t)
    if not (math.isfinite(t) and t > 0):
        return {"snr": math.nan, "signal_e": math.nan}
    dark_e = cfg.dark_current_at_temperature * t
    layers = frame.layers
    if "radiance" in layers:
        rad = np.nan_to_num(np.asarray(layers["radiance"], dtype=np.float64), nan=0.0, posinf=0.0)
        sensor = Sensor.from_camera(scenario.camera, seed=scenario.seed)
        sig = np.minimum(sensor.eta * sensor.photons(np.maximum(rad, 0.0), t), max(cfg.full_well_e - dark_e, 0.0))
        mask = np.isfinite(np.asarray(layers["range"])) if "range" in layers else np.ones(sig.shape, bool)
        signal = float(np.mean(sig[mask])) if mask.any() else float(np.mean(sig))
    else:
        dn = np.asarray(frame.image, dtype=np.float64)
        signal = float(np.mean(dn) - cfg.black_level_dn) / cfg.gain_dn_per_e - dark_e
    snr = temporal_snr(signal, dark_e=dark_e, read_noise_e=cfg.read_noise_e, gain_dn_per_e=cfg.gain_dn_per_e)
    return {"snr": snr, "signal_e": signal}

