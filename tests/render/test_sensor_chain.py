"""EMVA 1288 detector chain: mean and variance against the linear model, saturation,
fixed pattern vs temporal seeding, blooming, smear, dark current, defects."""

from __future__ import annotations

import numpy as np
import pytest

from lunarsim.render.sensor import Sensor, full_well
from lunarsim.render.sensor_config import SensorConfig

Z = 5.0  # z-score bound for per-pixel / per-level statistical checks


def make(shape=(64, 64), seed=7, **over) -> Sensor:
    base = dict(
        quantum_efficiency=0.6,
        full_well_e=20_000.0,
        read_noise_e=6.0,
        gain_dn_per_e=0.2,
        bits=12,
        black_level_dn=64.0,
        dsnu_e=3.0,
        prnu_percent=2.0,
        dark_current_e_per_s=1000.0,
        exposure_s=0.01,
        psf={"kind": "none"},
        optics={"vignetting": "none"},
    )
    base.update(over)
    return Sensor(SensorConfig(**base), shape=shape, focal_length_px=1000.0, seed=seed)


def test_mean_of_many_frames_equals_noise_free_expectation():
    s = make(shape=(24, 24))
    cfg = s.config
    mu_p = np.linspace(0.0, 0.9 * cfg.full_well_e / s.eta, s.shape[0] * s.shape[1]).reshape(s.shape)
    n = 300
    frames = [s.detect(mu_p, exposure_s=cfg.exposure_s, frame_index=k, expected=(k == 0)) for k in range(n)]
    exp_e = frames[0].expected_e.astype(np.float64)
    mean_dn = np.mean([f.dn for f in frames], axis=0)
    want = cfg.gain_dn_per_e * exp_e + cfg.black_level_dn
    # per-pixel temporal variance of the linear model: K^2 (Poisson mean + read^2) + 1/12
    poisson_mean = exp_e - s.pattern.dsnu_e
    sd = np.sqrt(cfg.gain_dn_per_e**2 * (poisson_mean + cfg.read_noise_e**2) + 1 / 12)
    z = (mean_dn - want) / (sd / np.sqrt(n))
    assert np.abs(z).max() < Z
    assert abs(z.mean()) < Z / np.sqrt(z.size) * 2  # no overall bias (rounding is unbiased)


@pytest.mark.parametrize("mu_p", [0.0, 200.0, 3000.0, 15000.0, 30000.0])
def test_temporal_variance_is_shot_plus_read_plus_quantisation(mu_p):
    s = make(shape=(128, 128))
    cfg = s.config
    img = np.full(s.shape, mu_p)
    a = s.detect(img, exposure_s=cfg.exposure_s, frame_index=1).dn.astype(float)
    b = s.detect(img, exposure_s=cfg.exposure_s, frame_index=2).dn.astype(float)
    var = 0.5 * np.var(a - b)
    dark_e = cfg.dark_current_at_temperature * cfg.exposure_s
    shot = s.eta * mu_p * s.pattern.prnu.mean() + dark_e
    K = cfg.gain_dn_per_e
    want = K**2 * (shot + cfg.read_noise_e**2) + 1 / 12
    assert K * np.sqrt(cfg.read_noise_e**2 + dark_e) >= 1.0  # resolvable (REFERENCE.md)
    rel_sd = np.sqrt(2.0 / a.size)
    assert var == pytest.approx(want, rel=Z * rel_sd)


@pytest.mark.parametrize("blooming", [True, False])
def test_flat_field_above_full_well_reads_saturation_everywhere(blooming):
    # full well reached before the ADC range: every pixel reads round(K * FW + black)
    s = make(blooming=blooming)
    assert s.config.saturation_dn < s.config.max_dn
    img = np.full(s.shape, 2.0 * s.config.full_well_e / s.eta)
    dn = s.detect(img, exposure_s=0.01, frame_index=3).dn
    assert np.all(dn == s.config.saturation_dn)
    # ADC range exhausted before the full well: 2^bits - 1 everywhere
    s = make(gain_dn_per_e=0.5, blooming=blooming)
    assert s.config.saturation_dn == s.config.max_dn == 4095
    dn = s.detect(np.full(s.shape, 1e6), exposure_s=0.01, frame_index=4).dn
    assert np.all(dn == 4095)


def test_fixed_pattern_identical_across_frames_and_differs_across_serials():
    kw = dict(read_noise_e=0.0, dark_current_e_per_s=0.0, dsnu_e=20.0, gain_dn_per_e=1.0)
    s1, s1b, s2 = make(serial=11, **kw), make(serial=11, **kw), make(serial=12, **kw)
    dark = np.zeros(s1.shape)
    frames = [s1.detect(dark, exposure_s=0.01, frame_index=k).dn for k in range(3)]
    # no temporal noise left: a dark frame is the DSNU pattern itself, the same every frame
    assert all(np.array_equal(frames[0], f) for f in frames[1:])
    assert frames[0].std() > 10
    assert np.array_equal(frames[0], s1b.detect(dark, exposure_s=0.01, frame_index=9).dn)
    other = s2.detect(dark, exposure_s=0.01, frame_index=0).dn
    assert np.corrcoef(frames[0].ravel(), other.ravel())[0, 1] < 0.1
    for name in ("prnu", "dsnu_e"):
        assert np.array_equal(getattr(s1.pattern, name), getattr(s1b.pattern, name))
        assert not np.array_equal(getattr(s1.pattern, name), getattr(s2.pattern, name))


def test_temporal_noise_differs_per_frame_and_is_reproducible():
    s = make()
    img = np.full(s.shape, 5000.0)
    a = s.detect(img, exposure_s=0.01, frame_index=5).dn
    b = s.detect(img, exposure_s=0.01, frame_index=6).dn
    assert not np.array_equal(a, b)
    assert np.array_equal(a, make().detect(img, exposure_s=0.01, frame_index=5).dn)
    assert not np.array_equal(a, make(seed=8).detect(img, exposure_s=0.01, frame_index=5).dn)


def _naive_bloom(e, cap):
    e = e.copy()
    n, m = e.shape
    half = 0.5 * np.maximum(e - cap, 0)
    e = np.minimum(e, cap)
    for rows in (range(n), range(n - 1, -1, -1)):
        carry = np.zeros(m)
        for i in rows:
            carry += half[i]
            take = np.minimum(carry, np.maximum(cap - e[i], 0))
            e[i] += take
            carry -= take
    return e


def test_blooming_spills_along_columns_and_conserves_charge():
    cap = 100.0
    e = np.full((41, 5), 10.0)
    e[20, 2] = 10.0 + 900.0  # 810 e- above the full well
    out = full_well(e.copy(), cap, blooming=True)
    assert out.max() <= cap
    assert out.sum() == pytest.approx(e.sum())  # nothing reached the array edges
    np.testing.assert_array_equal(out[:, [0, 1, 3, 4]], e[:, [0, 1, 3, 4]])  # columns only
    col = out[:, 2]
    np.testing.assert_allclose(col, col[::-1])  # symmetric spill up and down
    # 405 e- each way fill 4 pixels of 90 e- room and half of the 5th
    assert np.count_nonzero(col == cap) == 1 + 2 * 4
    assert col[15] == col[25] == pytest.approx(10.0 + 45.0)
    np.testing.assert_allclose(out, _naive_bloom(e, cap))
    rng = np.random.default_rng(0)
    r = rng.uniform(-20, 150, (30, 9))
    np.testing.assert_allclose(full_well(r.copy(), cap, blooming=True), _naive_bloom(r, cap))
    clipped = full_well(e.copy(), cap, blooming=False)
    assert clipped[20, 2] == cap and clipped.sum() == pytest.approx(e.sum() - 810.0)


def test_smear_adds_column_integral_during_transfer():
    s = make(shape=(32, 8), smear=True, transfer_time_s=1e-3, dark_current_e_per_s=0.0, dsnu_e=0.0,
             prnu_percent=0.0)
    t = 0.01
    img = np.zeros(s.shape)
    img[5, 3] = 10000.0
    e = s.expected_electrons(img, t)
    smear = s.eta * 10000.0 * 1e-3 / (32 * t)
    np.testing.assert_allclose(e[:, 3], smear + np.where(np.arange(32) == 5, s.eta * 10000.0, 0.0))
    assert np.all(e[:, [0, 1, 2, 4, 5, 6, 7]] == 0)


def test_dark_current_doubles_every_doubling_interval():
    kw = dict(dsnu_e=0.0, dark_current_e_per_s=100.0, dark_reference_temperature_c=20.0, dark_doubling_k=7.0)
    zero = np.zeros((64, 64))
    e0 = make(temperature_c=20.0, **kw).expected_electrons(zero, 0.5)
    e1 = make(temperature_c=27.0, **kw).expected_electrons(zero, 0.5)
    e2 = make(temperature_c=6.0, **kw).expected_electrons(zero, 0.5)
    np.testing.assert_allclose(e0, 50.0)
    np.testing.assert_allclose(e1, 100.0)
    np.testing.assert_allclose(e2, 12.5)


def test_damaged_pixels_hot_dead_stuck():
    s = make(shape=(128, 128), defects={"probability": 0.02, "hot_fraction": 1, "dead_fraction": 1,
                                        "stuck_fraction": 1, "hot_dark_factor": 50.0, "stuck_dn": 777})
    p = s.pattern
    frac = (p.hot | p.dead | p.stuck).mean()
    n = p.prnu.size
    assert frac == pytest.approx(0.02, abs=Z * np.sqrt(0.02 * 0.98 / n))
    for m in (p.hot, p.dead, p.stuck):
        assert m.mean() == pytest.approx(0.02 / 3, abs=Z * np.sqrt(0.0067 / n))
    assert not (p.hot & p.dead).any() and not (p.hot & p.stuck).any() and not (p.dead & p.stuck).any()
    img = np.full(s.shape, 10000.0)
    f = s.detect(img, exposure_s=0.01, frame_index=0, expected=True)
    assert np.all(f.dn[p.stuck] == 777)
    # dead: no photo response and no dark current -> black level + DSNU + read noise only
    assert np.abs(f.dn[p.dead].astype(float) - 64.0).max() < 0.2 * (6 * 6 + 6 * 3)
    e = f.expected_e
    dark_e = 1000.0 * 0.01
    normal = ~(p.hot | p.dead | p.stuck)
    np.testing.assert_allclose(
        (e[p.hot] - e[normal].mean()).mean(), 49 * dark_e, rtol=0.05
    )


def test_output_dtype_and_range():
    s = make(bits=12)
    f = s.detect(np.full(s.shape, 1e9), exposure_s=0.01, frame_index=0)
    assert f.dn.dtype == np.uint16 and f.dn.max() <= 4095
    s = make(bits=20, gain_dn_per_e=100.0)
    f = s.detect(np.full(s.shape, 1e9), exposure_s=0.01, frame_index=0, expected=True)
    assert f.dn.dtype == np.uint32 and f.dn.max() == 2**20 - 1
    assert f.expected_e.dtype == np.float32 and f.expected_e.shape == s.shape
    assert f.saturated_fraction == 1.0
    s = make(bits=32, gain_dn_per_e=1e6, full_well_e=1e5)
    assert s.detect(np.full(s.shape, 1e9), exposure_s=0.01, frame_index=0).dn.max() == 2**32 - 1


DEFECTS = {"probability": 0.01, "hot_fraction": 1, "dead_fraction": 1, "stuck_fraction": 1}


def _maps(s: Sensor) -> dict[str, np.ndarray]:
    return {k: getattr(s.pattern, k) for k in s.pattern.__dataclass_fields__}


def test_fixed_pattern_belongs_to_the_serial_not_the_scenario_seed():
    a = make(shape=(96, 80), seed=1, serial=5, defects=DEFECTS)
    b = make(shape=(96, 80), seed=2, serial=5, defects=DEFECTS)
    assert a.pattern.hot.sum() > 10  # hot pixels to compare
    for name, m in _maps(a).items():
        np.testing.assert_array_equal(m, _maps(b)[name], err_msg=name)
    # temporal noise still follows the scenario seed
    img = np.full(a.shape, 3000.0)
    assert not np.array_equal(a.detect(img, exposure_s=0.01, frame_index=0).dn,
                              b.detect(img, exposure_s=0.01, frame_index=0).dn)


@pytest.mark.parametrize("small", [(70, 90), (64, 64), (1, 200), (130, 3)])
def test_a_smaller_readout_is_a_crop_of_the_same_pattern(small):
    big = make(shape=(200, 210), serial=5, defects=DEFECTS)
    s = make(shape=small, serial=5, defects=DEFECTS)
    for name, m in _maps(s).items():
        np.testing.assert_array_equal(m, _maps(big)[name][: small[0], : small[1]], err_msg=name)


def test_a_window_is_the_detector_at_its_absolute_position():
    big = make(shape=(200, 210), serial=5, defects=DEFECTS)
    rows, cols = slice(37, 150), slice(70, 201)
    win = big.window(rows, cols)
    assert win.origin_px == (37, 70)
    direct = Sensor(big.config, shape=(113, 131), focal_length_px=1000.0, seed=7, origin_px=(37, 70))
    for name, m in _maps(direct).items():
        np.testing.assert_array_equal(m, _maps(big)[name][rows, cols], err_msg=name)
        np.testing.assert_array_equal(m, _maps(win)[name], err_msg=name)
    # a window of a window keeps counting from the detector's corner
    assert win.window(slice(3, 10), slice(2, 5)).origin_px == (40, 72)


@pytest.mark.parametrize("what", ["radiance", "dark"])
def test_absurd_but_finite_charge_saturates_instead_of_crashing(what):
    s = make(shape=(16, 16), dark_current_e_per_s=1e30 if what == "dark" else 100.0)
    img = np.full(s.shape, 1e30 if what == "radiance" else 0.0)
    f = s.detect(img, exposure_s=0.01, frame_index=0, expected=True)
    assert np.all(f.dn == s.config.saturation_dn) and f.saturated_fraction == 1.0
    assert np.all(np.isfinite(f.expected_e))
    lens = make(shape=(16, 16), psf={"kind": "airy"}, dark_current_e_per_s=s.config.dark_current_e_per_s)
    assert np.all(lens.capture(img, frame_index=1).dn == s.config.saturation_dn)
