"""EMVA 1288 characterisation recovers the configured sensor; the analysis itself is checked
on analytic photon-transfer data."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy import stats

from lunarsim.cli import main
from lunarsim.errors import InputError
from lunarsim.render import emva
from lunarsim.render.sensor import Sensor
from lunarsim.render.sensor_config import SensorConfig

TOL_K_ETA = 0.02  # issue 5: K and eta within 2 %
TOL_NOISE = 0.05  # read noise (sigma_d), DSNU, PRNU within 5 %
TOL_SAT = 0.02  # saturation capacity within 2 %

CAMERA_16BIT = dict(
    quantum_efficiency=0.6, full_well_e=100_000.0, read_noise_e=12.0, gain_dn_per_e=0.5, bits=16,
    black_level_dn=100.0, dsnu_e=5.0, prnu_percent=0.3, dark_current_e_per_s=100.0, exposure_s=0.01,
    serial=4, psf={"kind": "none"}, optics={"vignetting": "none"},
)
CAMERA_12BIT = dict(
    quantum_efficiency=0.45, full_well_e=40_000.0, read_noise_e=12.0, gain_dn_per_e=0.1, bits=12,
    black_level_dn=60.0, dsnu_e=8.0, prnu_percent=1.0, dark_current_e_per_s=300.0, exposure_s=0.01,
    serial=9, psf={"kind": "none"}, optics={"vignetting": "none"},
)


def characterize(params, shape=(128, 128), seed=5):
    s = Sensor(SensorConfig(**params), shape=shape, focal_length_px=1000.0, seed=seed)
    return s, emva.characterize(s)


def clipped_normal_variance(mu, sd, c):
    a = (c - mu) / sd
    Phi, phi = stats.norm.cdf(a), stats.norm.pdf(a)
    m1 = mu * Phi - sd * phi + c * (1 - Phi)
    m2 = (mu**2 + sd**2) * Phi - sd * phi * (mu + c) + c**2 * (1 - Phi)
    return m2 - m1**2


def predicted_saturation_capacity(cfg: SensorConfig) -> float:
    """eta mu_p at the peak of the pixel-averaged variance of min(charge, full well):
    charge ~ N(g m + d, g m + d + sigma_r^2) with PRNU gain g ~ N(1, prnu) (Gauss-Hermite)."""
    x, w = np.polynomial.hermite_e.hermegauss(80)
    w = w / w.sum()
    g = 1 + cfg.prnu * x
    d = cfg.dark_current_at_temperature * cfg.exposure_s
    m = np.linspace(0.85, 1.02, 6001) * cfg.full_well_e
    mu = g[None, :] * m[:, None] + d
    var = (clipped_normal_variance(mu, np.sqrt(mu + cfg.read_noise_e**2), cfg.full_well_e) * w).sum(1)
    return float(m[np.argmax(var)])


def test_characterisation_recovers_configured_16bit_camera():
    s, r = characterize(CAMERA_16BIT, shape=(256, 256))  # 65k px: variance peak to ~0.5 %
    n = r.nominal
    assert r.K_dn_per_e == pytest.approx(n["K_dn_per_e"], rel=TOL_K_ETA)
    assert r.eta == pytest.approx(n["eta"], rel=TOL_K_ETA)
    assert r.sigma_d_e == pytest.approx(n["sigma_d_e"], rel=TOL_NOISE)
    assert not r.sigma_d_upper_limit
    assert r.dsnu_e == pytest.approx(n["dsnu_e"], rel=TOL_NOISE)
    assert r.prnu_percent == pytest.approx(n["prnu_percent"], rel=TOL_NOISE)
    assert r.saturation_capacity_e == pytest.approx(n["full_well_e"] - n["dark_signal_e"], rel=TOL_SAT)
    assert r.saturation_capacity_e == pytest.approx(predicted_saturation_capacity(s.config), rel=TOL_SAT)
    assert r.linearity_error_percent < 0.5
    assert len(r.curves["mu_p"]) >= 50 and r.stack_length >= 16
    assert max(r.curves["mu_p"]) > 1.2 * r.mu_p_sat  # series goes beyond saturation
    # derived figures follow from the recovered ones
    assert r.dynamic_range == pytest.approx(r.mu_p_sat / r.mu_p_min)
    assert r.snr_max == pytest.approx(np.sqrt(r.saturation_capacity_e))


def test_characterisation_of_12bit_camera_with_strong_prnu():
    # With 1 % PRNU the standard's saturation point (variance peak) sits ~3 % below the full
    # well: the brightest pixels saturate first. Compare with the model's prediction.
    s, r = characterize(CAMERA_12BIT)
    n = r.nominal
    assert n["K_dn_per_e"] * n["sigma_d_e"] >= 1.0
    assert r.K_dn_per_e == pytest.approx(n["K_dn_per_e"], rel=TOL_K_ETA)
    assert r.eta == pytest.approx(n["eta"], rel=TOL_K_ETA)
    assert r.sigma_d_e == pytest.approx(n["sigma_d_e"], rel=TOL_NOISE)
    assert r.dsnu_e == pytest.approx(n["dsnu_e"], rel=TOL_NOISE)
    assert r.prnu_percent == pytest.approx(n["prnu_percent"], rel=TOL_NOISE)
    want = predicted_saturation_capacity(s.config)
    assert want < 0.98 * n["full_well_e"]
    assert r.saturation_capacity_e == pytest.approx(want, rel=TOL_SAT)


def analytic_series(K=0.3, eta=0.55, sigma_d=9.0, sat_e=30_000.0, dark_dn=80.0):
    mu_p = np.linspace(0, 1.3 * sat_e / eta, 61)[1:]
    mu_e = eta * mu_p
    mu_y = dark_dn + K * np.minimum(mu_e, sat_e)
    var_y = K**2 * sigma_d**2 + 1 / 12 + K**2 * mu_e
    var_y[mu_e > sat_e] = 0.0
    s = emva.MeasurementSeries(
        exposure_s=1e-3, mu_p=mu_p, mu_y=mu_y, var_y=var_y, mu_y_dark=dark_dn,
        var_y_dark=K**2 * sigma_d**2 + 1 / 12, stack_length=16,
        dark_stack=(dark_dn, 1.0, (K * 4.0) ** 2),
        bright_stack=(dark_dn + K * 15000.0, 2.0, (K * 4.0) ** 2 + (K * 15000.0 * 0.02) ** 2),
        bright_mu_p=15000.0 / eta, shape=(10, 10),
    )
    return s, mu_p[np.argmax(np.where(mu_e <= sat_e, mu_e, -1))]


def test_analysis_is_exact_on_analytic_photon_transfer_data():
    series, mu_p_sat = analytic_series()
    r = emva.analyze(series)
    assert r.K_dn_per_e == pytest.approx(0.3, rel=1e-9)
    assert r.eta == pytest.approx(0.55, rel=1e-9)
    assert r.sigma_d_e == pytest.approx(9.0, rel=1e-9)
    assert r.mu_p_sat == pytest.approx(mu_p_sat)
    assert r.dsnu_e == pytest.approx(4.0, rel=1e-9)
    assert r.prnu_percent == pytest.approx(2.0, rel=1e-9)
    assert r.mu_p_min == pytest.approx((np.sqrt(0.09 * 81 + 1 / 12) / 0.3 + 0.5) / 0.55)
    assert r.linearity_error_percent == pytest.approx(0.0, abs=1e-9)


def test_unresolvable_dark_noise_is_reported_as_upper_limit():
    series, _ = analytic_series(K=0.02, sigma_d=5.0)  # sigma_y.dark^2 = 0.093 DN^2 < 0.24
    r = emva.analyze(series)
    assert r.sigma_d_upper_limit and r.sigma_d_e == pytest.approx(0.40 / 0.02)


def test_pair_and_stack_statistics():
    rng = np.random.default_rng(0)
    fixed = rng.normal(0, 3.0, (200, 200))
    stack = 50 + fixed + rng.normal(0, 2.0, (16, 200, 200))
    mu, temporal, spatial = emva.stack_statistics(stack)
    assert temporal == pytest.approx(4.0, rel=0.02)
    assert spatial == pytest.approx(fixed.var(ddof=1), rel=0.02)
    m, v = emva.pair_statistics(stack[0], stack[1] + 1.0)
    assert m == pytest.approx(stack[:2].mean() + 0.5)
    assert v == pytest.approx(4.0, rel=0.03)  # fixed pattern and offset difference cancel


def test_cli_characterize_writes_results_and_plots(tmp_path, capsys):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 3\ncamera:\n  sensor:\n    read_noise_e: 8.0\n")
    out = tmp_path / "out"
    code = main(["sensor", "characterize", str(cfg), "-o", str(out), "--size", "48",
                 "--set", "camera.sensor.gain_dn_per_e=0.25"])
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["K_dn_per_e"] == pytest.approx(0.25, rel=0.05)
    assert res["nominal"]["K_dn_per_e"] == 0.25 and res["shape"] == [48, 48]
    for key in ("eta", "sigma_d_e", "saturation_capacity_e", "dsnu_e", "prnu_percent",
                "dynamic_range", "curves"):
        assert key in res
    assert (out / "photon_transfer.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "snr.png").stat().st_size > 1000
    printed = json.loads(capsys.readouterr().out)
    assert printed["files"]["results"] == str(out / "results.json")


def test_cli_characterize_bad_input_exits_2(tmp_path, capsys):
    code = main(["sensor", "characterize", "-o", str(tmp_path), "--set", "camera.sensor.bits=40",
                 str(tmp_path / "missing.yaml")])
    assert code == 2
    code = main(["sensor", "characterize", "-o", str(tmp_path / "o"), "--levels", "2",
                 "--set", "camera.sensor.bits=12", str(_empty(tmp_path))])
    assert code == 2
    err = capsys.readouterr().err
    assert "missing.yaml" in err and "--levels" in err


def _empty(tmp_path):
    p = tmp_path / "empty.yaml"
    p.write_text("{}\n")
    return p


@pytest.mark.parametrize(
    "over, where",
    [
        ({"gain_dn_per_e": 50.0}, "clipped at 0 DN"),  # before: exit 0 with K +127 %
        ({"gain_dn_per_e": 1e6}, "clipped at 0 DN"),  # before: a math error or a bad fit
        ({"dark_current_e_per_s": 1e30}, "clipped at 2^bits - 1 = 4095 DN"),  # Poisson 'lam too large'
        ({"black_level_dn": 2.0}, "clipped at 0 DN"),
    ],
)
def test_unmeasurable_cameras_are_refused_before_simulating(over, where):
    s = Sensor(SensorConfig(**{**CAMERA_12BIT, **over}), shape=(32, 32), focal_length_px=1000.0)
    with pytest.raises(InputError, match=re.escape(where)) as e:
        emva.characterize(s, n_levels=5, n_refine=0, stack_length=2)
    assert "camera.sensor" in str(e.value) and "gain_dn_per_e" in str(e.value)


def test_tiny_window_is_refused(capsys, tmp_path):
    s = Sensor(SensorConfig(**CAMERA_12BIT), shape=(2, 2), focal_length_px=1000.0)
    with pytest.raises(InputError, match=r"2 x 2 = 4 pixels: expected at least 256"):
        emva.characterize(s)
    assert main(["sensor", "characterize", str(_empty(tmp_path)), "-o", str(tmp_path / "o"),
                 "--size", "2"]) == 2
    err = capsys.readouterr().err
    assert "--size = 2" in err and "Traceback" not in err


def test_pair_variance_is_unbiased_on_few_pixels():
    # the standard's formula is low by 1/N: -25 % with 4 pixels (issue 12: K -17..-30 %)
    rng = np.random.default_rng(3)
    a, b = rng.normal(100.0, 2.0, (2, 20_000, 2, 2))
    v = np.mean([emva.pair_statistics(x, y)[1] for x, y in zip(a, b, strict=True)])
    assert v == pytest.approx(4.0, rel=0.02)


def test_uncertain_result_says_so(caplog):
    s = Sensor(SensorConfig(**CAMERA_12BIT), shape=(16, 16), focal_length_px=1000.0)
    with caplog.at_level("WARNING", logger="lunarsim.render.emva"):
        r = emva.characterize(s, n_levels=20, n_refine=0, stack_length=4)
    assert r.K_rel_std_error > emva.MAX_K_REL_ERROR
    assert any("uncertain" in m for m in caplog.messages)
    _, big = characterize(CAMERA_16BIT, shape=(128, 128))
    assert 0 < big.K_rel_std_error < emva.MAX_K_REL_ERROR


@pytest.mark.parametrize(
    "sets",
    [["camera.sensor.gain_dn_per_e=50"], ["camera.sensor.gain_dn_per_e=1e6"],
     ["camera.sensor.dark_current_e_per_s=1e30"],
     ["camera.sensor.temperature_c=200", "camera.sensor.dark_doubling_k=0.001"],
     ["camera.sensor.black_level_dn=4095"]],
)
def test_cli_refuses_meaningless_sensors_in_one_line(sets, tmp_path, capsys):
    argv = ["sensor", "characterize", str(_empty(tmp_path)), "-o", str(tmp_path / "o"), "--size", "32",
            "--no-plots"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lunarsim: error:") and "negative" not in err
    assert not (tmp_path / "o").exists()
