"""The ``snr`` column of a sweep row (:mod:`lunarsim.nav.snr`): the EMVA 1288 formula on known
cases, the signal from a frame's radiance layer against the radiometry by hand, the model
against the simulated sensor's own noise, and figures against the SNR."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
import sweep_producer  # noqa: E402, F401

from lunarsim.cli import main  # noqa: E402
from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.nav.snr import frame_snr, temporal_snr  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
H, C = 6.62607015e-34, 299_792_458.0
FLAT = ["camera.sensor.optics.vignetting=none", "camera.sensor.psf.kind=none", "camera.sensor.exposure_mode=fixed"]


def test_emva_formula_on_known_cases():
    # 10000 e-, 50 e- dark, 10 e- read, K = 0.2 DN/e-: sqrt(10000 + 50 + 100 + (1/12) / 0.04)
    assert temporal_snr(10_000.0, dark_e=50.0, read_noise_e=10.0, gain_dn_per_e=0.2) == pytest.approx(
        10_000.0 / math.sqrt(10_152.083333333334), rel=1e-12)
    assert temporal_snr(1e8, dark_e=0.0, read_noise_e=0.0, gain_dn_per_e=1.0) == pytest.approx(1e4, rel=1e-9)  # shot
    assert temporal_snr(1.0, dark_e=0.0, read_noise_e=100.0, gain_dn_per_e=1.0) == pytest.approx(0.01, rel=1e-4)
    assert temporal_snr(0.0, dark_e=5.0, read_noise_e=3.0, gain_dn_per_e=0.5) == 0.0


def test_signal_from_the_radiance_layer_is_the_radiometry(tmp_path):
    sc = load_scenario(None, ["camera.width_px=40", "camera.height_px=30", "camera.sensor.exposure_s=0.0004",
                              "camera.sensor.read_noise_e=25", *FLAT])
    s = sc.camera.sensor
    L = 50.0  # W m^-2 sr^-1
    rad = np.full((30, 40), L, np.float32)
    rad[:, :10] = 0.0  # sky: no terrain there (range NaN), left out of the mean
    rng_m = np.full((30, 40), 2000.0, np.float32)
    rng_m[:, :10] = np.nan
    frame = SimpleNamespace(record={"exposure_s": 0.0004}, layers={"radiance": rad, "range": rng_m}, image=None)
    # mu_p = A E t lambda / (h c), E = pi L T / (1 + (2 N)^2), default N = 8, T = 0.9, 5.5 um, 600 nm
    mu_p = (5.5e-6) ** 2 * math.pi * L * 0.9 / (1 + 16**2) * 0.0004 * 600e-9 / (H * C)
    mu_e = s.quantum_efficiency * mu_p
    dark = s.dark_current_e_per_s * 0.0004
    got = frame_snr(frame, sc)
    assert got["signal_e"] == pytest.approx(mu_e, rel=1e-6)
    assert got["snr"] == pytest.approx(mu_e / math.sqrt(mu_e + dark + 25.0**2 + 1 / 12 / 0.2**2), rel=1e-6)
    # beyond the full well the signal is the full well less the dark charge
    frame.layers["radiance"] = np.full((30, 40), 1e4, np.float32)
    assert frame_snr(frame, sc)["signal_e"] == pytest.approx(s.full_well_e - dark, rel=1e-9)
    # no radiance layer: read from the image, (DN - black) / K - dark
    img = np.full((30, 40), 64 + 0.2 * (3000.0 + dark))
    got = frame_snr(SimpleNamespace(record={"exposure_s": 0.0004}, layers={}, image=img), sc)
    assert got["signal_e"] == pytest.approx(3000.0, rel=1e-9)
    assert math.isnan(frame_snr(SimpleNamespace(record={}, layers={}, image=img), sc)["snr"])


def test_model_snr_matches_the_simulated_sensor_noise():
    """Two frames of a flat field from the sensor model: the pair difference gives the temporal
    noise (fixed pattern cancels); its SNR is the model's within the sampling error (~0.5 %)."""
    from lunarsim.render.sensor import Sensor

    sc = load_scenario(None, ["camera.width_px=128", "camera.height_px=128", "camera.sensor.read_noise_e=30",
                              "camera.sensor.exposure_s=0.0002", *FLAT])
    s = sc.camera.sensor
    sensor = Sensor.from_camera(sc.camera, seed=4)
    rad = np.full((128, 128), 50.0)
    a, b = (sensor.capture(rad, frame_index=k).dn.astype(float) for k in (0, 1))
    dark = s.dark_current_at_temperature * s.exposure_s
    mu_e = (0.5 * (a.mean() + b.mean()) - s.black_level_dn) / s.gain_dn_per_e - dark
    sigma_e = math.sqrt(np.var(a - b) / 2) / s.gain_dn_per_e
    want = frame_snr(SimpleNamespace(record={"exposure_s": s.exposure_s}, layers={"radiance": rad}, image=None), sc)
    assert 2000 < want["signal_e"] < 10_000 and want["signal_e"] == pytest.approx(mu_e, rel=0.02)
    assert want["snr"] == pytest.approx(mu_e / sigma_e, rel=0.03)


def test_sweep_rows_carry_snr_and_figures_against_it(tmp_path):
    from lunarsim.nav.sweep import load_sweep
    from lunarsim.nav.sweep_figures import SNR_X, axes_of

    doc = {"base": str(REPO / "configs" / "demo.yaml"), "set": ["camera.width_px=48", "camera.height_px=48"],
           "parameters": {"camera.sensor.read_noise_e": {"values": [1, 300]}}, "x": "snr",
           "frames_per_point": 2, "start_s": [700, 720], "producer": "sweep_producer:SweepSynthProducer", "seed": 2}
    sw = tmp_path / "n.yaml"
    sw.write_text(yaml.safe_dump(doc), encoding="utf-8")
    out = tmp_path / "out"
    assert main(["sweep", str(sw), "-o", str(out)]) == 0
    with (out / "results.csv").open(newline="") as f:
        rs = list(csv.DictReader(f))
    lo = [float(r["snr"]) for r in rs if r["camera.sensor.read_noise_e"] == "1"]
    hi = [float(r["snr"]) for r in rs if r["camera.sensor.read_noise_e"] == "300"]
    assert min(lo) > 3 * max(hi) > 0  # read noise 300 e- against a few thousand signal electrons
    with (out / "points.csv").open(newline="") as f:
        pts = list(csv.DictReader(f))
    assert float(pts[0]["snr_median"]) == pytest.approx(np.median(lo))
    rows2, x, others = axes_of(rs, load_sweep(sw).config)
    assert x == SNR_X and others == [] and {r[SNR_X] for r in rows2} == {f"{np.median(v):.6g}" for v in (lo, hi)}
    assert (out / "figures" / "a_detection_matching.png").stat().st_size > 5000
    noise = load_sweep(REPO / "configs" / "sweeps" / "image_noise.yaml")
    assert noise.config.x == "snr"
