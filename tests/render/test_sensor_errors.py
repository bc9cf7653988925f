"""Bad input to the sensor gives clear errors naming the field or layer."""

from __future__ import annotations

import numpy as np
import pytest

from lunarsim.config import validate
from lunarsim.errors import ConfigError, InputError
from lunarsim.render.sensor import Sensor, next_exposure
from lunarsim.render.sensor_config import SensorConfig


def sensor() -> Sensor:
    return Sensor(SensorConfig(psf={"kind": "none"}), shape=(6, 7), focal_length_px=100.0)


@pytest.mark.parametrize("t", [-1e-3, 0.0, float("nan"), float("inf"), "abc"])
def test_bad_exposure_is_rejected(t):
    s = sensor()
    with pytest.raises(InputError, match="exposure_s"):
        s.capture(np.ones((6, 7)), frame_index=0, exposure_s=t)
    with pytest.raises(InputError, match="exposure_s"):
        s.detect(np.ones((6, 7)), exposure_s=t, frame_index=0)
    with pytest.raises(InputError, match="exposure_s"):
        next_exposure(np.ones((6, 7)), t, SensorConfig())


@pytest.mark.parametrize(
    "field, value",
    [
        ("bits", 0), ("bits", 33), ("quantum_efficiency", 0.0), ("quantum_efficiency", 1.2),
        ("gain_dn_per_e", 0.0), ("gain_dn_per_e", -0.1), ("exposure_s", -1.0),
        ("full_well_e", 0.0), ("read_noise_e", -1.0),
    ],
)
def test_bad_config_values_name_the_field(field, value):
    with pytest.raises(ConfigError) as e:
        validate({"camera": {"sensor": {field: value}}}, source="x.yaml")
    msg = str(e.value)
    assert f"camera.sensor.{field}" in msg and repr(value) in msg


def test_bad_optics_combinations():
    with pytest.raises(ConfigError, match="f_number or aperture_diameter_mm"):
        validate({"camera": {"sensor": {"optics": {"f_number": 4, "aperture_diameter_mm": 2}}}})
    with pytest.raises(ConfigError, match="vignetting_map"):
        validate({"camera": {"sensor": {"optics": {"vignetting": "map"}}}})
    with pytest.raises(ConfigError, match="kernel_path"):
        validate({"camera": {"sensor": {"psf": {"kind": "kernel"}}}})
    with pytest.raises(ConfigError, match="min_exposure_s"):
        validate({"camera": {"sensor": {"auto_exposure": {"min_exposure_s": 1, "max_exposure_s": 0.1}}}})


@pytest.mark.parametrize(
    "value, match",
    [(np.nan, "NaN"), (np.inf, "infinite"), (-0.5, "negative")],
)
def test_bad_radiance_names_the_layer_and_pixel(value, match):
    L = np.ones((6, 7))
    L[2, 3] = value
    with pytest.raises(InputError, match=match) as e:
        sensor().capture(L, frame_index=0)
    msg = str(e.value)
    assert "radiance layer" in msg and "row 2" in msg and "column 3" in msg
    with pytest.raises(InputError, match="my_layer layer"):
        sensor().capture(L, frame_index=0, layer="my_layer")
    with pytest.raises(InputError, match="photons layer"):
        sensor().detect(L, exposure_s=1e-3, frame_index=0)


def test_bad_radiance_shape_and_frame_index():
    with pytest.raises(InputError, match=r"radiance layer: shape \(7, 6\)"):
        sensor().capture(np.ones((7, 6)), frame_index=0)
    with pytest.raises(InputError, match="index"):
        sensor().capture(np.ones((6, 7)), frame_index=-1)


def test_single_channel_radiance_is_accepted():
    s = sensor()
    a = s.capture(np.ones((6, 7, 1)), frame_index=0).dn
    assert np.array_equal(a, s.capture(np.ones((6, 7)), frame_index=0).dn)


def test_black_level_must_leave_room_in_the_adc_range():
    with pytest.raises(ConfigError, match=r"camera.sensor: black_level_dn = 4095.0 must be below .* 2\^bits - 1 = 4095"):
        validate({"camera": {"sensor": {"black_level_dn": 4095, "bits": 12}}})
    validate({"camera": {"sensor": {"black_level_dn": 4094, "bits": 12}}})
    with pytest.raises(ConfigError, match="auto_exposure.target_dn = 50"):
        validate({"camera": {"sensor": {"auto_exposure": {"target_dn": 50}}}})


def test_dark_current_that_overflows_is_a_config_error():
    with pytest.raises(ConfigError, match=r"temperature_c = 200.0.*dark_doubling_k = 0.001.*2\^180000"):
        validate({"camera": {"sensor": {"temperature_c": 200, "dark_doubling_k": 0.001}}})
    cfg = validate({"camera": {"sensor": {"temperature_c": 200, "dark_doubling_k": 0.001,
                                          "dark_current_e_per_s": 0}}}).camera.sensor
    assert cfg.dark_current_at_temperature == 0.0
