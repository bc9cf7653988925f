"""Detection container, CSV/JSON files, error messages, DetectionMeta."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunarsim.errors import InputError
from lunarsim.nav.detections import (
    CraterDetections,
    DetectionMeta,
    Detector,
    sun_direction_in_image,
)
from lunarsim.nav.detector import BaselineDetector


def sample():
    return CraterDetections.from_arrays(
        [10.5, 200.25, 3.0], [20.0, 1e-3, 511.75], [6.0, 12.5, 3.3], [5.5, 12.5, 1.1],
        [0.3, 3.0, 1e-9], [0.9, 0.1, 1.0], [-1, 42, 7])


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_round_trip_exact(tmp_path, suffix):
    d = sample()
    p = tmp_path / f"f{suffix}"
    d.write(p)
    e = CraterDetections.read(p)
    for k, v in d.to_table().items():
        np.testing.assert_array_equal(getattr(e, k), v)
        assert getattr(e, k).dtype == v.dtype


def test_normalisation_swaps_axes_and_wraps_angle():
    d = CraterDetections.from_arrays([0], [0], [3.0], [5.0], [0.25])
    assert (d.a_px[0], d.b_px[0]) == (5.0, 3.0)
    assert d.angle_rad[0] == pytest.approx(0.25 + math.pi / 2)
    d = CraterDetections.from_arrays([0], [0], [5.0], [3.0], [-0.5])
    assert d.angle_rad[0] == pytest.approx(math.pi - 0.5)
    assert d.diameter_px[0] == pytest.approx(2 * math.sqrt(15))


def test_optional_columns_default(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("# from my CNN\nv_px,u_px,a_px,b_px,extra\n1,2,3,3,x\n\n4,5,6,6,y\n")
    d = CraterDetections.from_csv(p)
    np.testing.assert_array_equal(d.u_px, [2, 5])
    np.testing.assert_array_equal(d.confidence, [1, 1])
    np.testing.assert_array_equal(d.catalog_id, [-1, -1])
    assert len(CraterDetections.read(_write(tmp_path / "e.csv", "u_px,v_px,a_px,b_px\n"))) == 0


def _write(p, text):
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, line, field",
    [
        ("u_px,v_px,a_px,b_px\n1,2,3,3\n1,2,abc,3\n", "line 3", "a_px = 'abc'"),
        ("u_px,v_px,a_px,b_px\n1,2,3,3\n\n1,2,3,-1\n", "line 4", "b_px = '-1'"),
        ("u_px,v_px,a_px,b_px,angle_rad\n1,2,3,3,nan\n", "line 2", "angle_rad = 'nan'"),
        ("u_px,v_px,a_px\n1,2,3\n", "line 1", "b_px"),
        ("u_px,v_px,a_px,b_px\n1,2,3\n", "line 2", "3 fields"),
        ("u_px,v_px,a_px,b_px,catalog_id\n1,2,3,3,4.5\n", "line 2", "catalog_id = '4.5'"),
    ],
)
def test_malformed_csv_names_file_line_field(tmp_path, text, line, field):
    p = _write(tmp_path / "frame_0007.csv", text)
    with pytest.raises(InputError) as e:
        CraterDetections.read(p)
    msg = str(e.value)
    assert "frame_0007.csv" in msg and line in msg and field in msg


@pytest.mark.parametrize(
    "text, line, field",
    [
        ('{"detections": [\n {"u_px": 1, "v_px": 2, "a_px": 3, "b_px": 3},\n'
         ' {"u_px": 1, "v_px": 2, "a_px": 3, "b_px": "x"}\n]}', "line 3", "detections[1].b_px = 'x'"),
        ('{"detections": [\n {"u_px": 1, "v_px": 2,\n  "a_px": 3}\n]}', "line 2", "detections[0].b_px missing"),
        ('{"detections": [\n {"u_px": 1, "v_px": 2, "a_px": 0, "b_px": 1}]}', "line 2", "detections[0].a_px = 0"),
        ('{"detections": [\n {"u_px": 1, "v_px": true, "a_px": 1, "b_px": 1}]}', "line 2", "detections[0].v_px = True"),
        ('{"detections": [\n {"u_px": 1,, }]}', "line 2", "invalid JSON"),
        ('{"schema": "other", "detections": []}', "line", "schema = 'other'"),
    ],
)
def test_malformed_json_names_file_line_field(tmp_path, text, line, field):
    p = _write(tmp_path / "frame_0003.json", text)
    with pytest.raises(InputError) as e:
        CraterDetections.read(p)
    msg = str(e.value)
    assert "frame_0003.json" in msg and line in msg and field in msg


def test_bare_json_list_and_bad_suffix(tmp_path):
    p = _write(tmp_path / "d.json", '[{"u_px": 1, "v_px": 2, "a_px": 3, "b_px": 2, "confidence": 0.5}]')
    d = CraterDetections.read(p)
    assert len(d) == 1 and d.confidence[0] == 0.5
    with pytest.raises(InputError, match="suffix"):
        CraterDetections.read(tmp_path / "d.txt")
    with pytest.raises(InputError, match="not found"):
        CraterDetections.read(tmp_path / "missing.csv")


def test_array_validation():
    with pytest.raises(InputError, match=r"a_px\[1\]"):
        CraterDetections.from_arrays([1, 2], [1, 2], [1, -1], [1, 1])
    with pytest.raises(InputError, match=r"u_px\[0\]"):
        CraterDetections.from_arrays([np.inf], [1], [1], [1])
    with pytest.raises(InputError, match="expected 2 values"):
        CraterDetections(np.zeros(2), np.zeros(3), np.ones(2), np.ones(2), np.zeros(2))


def test_meta_sun_direction():
    m = DetectionMeta.from_sun_azimuth(math.radians(120))
    assert m.sun_azimuth_px_rad == pytest.approx(math.radians(120))
    assert DetectionMeta(sun_dir_px=(3.0, 4.0)).sun_dir_px == pytest.approx((0.6, 0.8))
    with pytest.raises(InputError, match="sun_dir_px"):
        DetectionMeta(sun_dir_px=(0.0, 0.0))


def test_sun_direction_in_image():
    # at the principal point a sun vector along +x (right) shows as +u; along +y (down) as +v
    assert sun_direction_in_image([1, 0, 0], 500, 500, 512, 512) == pytest.approx((1.0, 0.0))
    s = np.array([0.3, -0.4, -0.5])
    s /= np.linalg.norm(s)
    du, dv = sun_direction_in_image(s, 800, 600, 512, 400)
    assert (du, dv) == pytest.approx((0.8 * 0.3 / math.hypot(0.8 * 0.3, 0.6 * 0.4), -0.6 * 0.4 / math.hypot(0.24, 0.24)))
    # off-axis the boresight component matters: at pixel (u, v) the direction moves
    du2, dv2 = sun_direction_in_image([0, 0, 1], 500, 500, 512, 512, at_px=(612, 512))
    assert (du2, dv2) == pytest.approx((-1.0, 0.0))  # points towards the vanishing point
    with pytest.raises(InputError):
        sun_direction_in_image([0, 0, 1], 500, 500, 512, 512)


def test_detector_protocol():
    assert isinstance(BaselineDetector(), Detector)


# -- issue 11 item 5: interface defects -------------------------------------------------------


def test_json_frame_must_agree_with_the_frame_it_is_read_for(tmp_path):
    doc = '{"frame": "%s", "detections": [{"u_px": 1, "v_px": 2, "a_px": 3, "b_px": 3}]}'
    p = _write(tmp_path / "000012.json", doc % "000013")
    with pytest.raises(InputError) as e:
        CraterDetections.read(p, frame=12)
    msg = str(e.value)
    assert "000012.json" in msg and "'000013'" in msg and "12" in msg
    for ok in ("000012", "12"):
        assert len(CraterDetections.read(_write(p, doc % ok), frame=12)) == 1
    assert len(CraterDetections.read(_write(p, doc.replace('"frame": "%s", ', "")), frame=12)) == 1
    with pytest.raises(InputError, match="frame = 'img'"):
        CraterDetections.read(_write(p, doc % "img"), frame=12)
    assert len(CraterDetections.read(_write(p, doc % "img"))) == 1  # no frame asked for: not checked
    # CSV carries no frame: nothing to check
    assert len(CraterDetections.read(_write(tmp_path / "000012.csv", "u_px,v_px,a_px,b_px\n1,2,3,3\n"), frame=12)) == 1


@pytest.mark.parametrize("value", [2**63, 2**64, -(2**63) - 1, 10**30])
@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_catalog_id_beyond_int64_is_an_input_error(tmp_path, suffix, value):
    if suffix == ".csv":
        p = _write(tmp_path / "f.csv", f"u_px,v_px,a_px,b_px,catalog_id\n1,2,3,3,7\n1,2,3,3,{value}\n")
    else:
        p = _write(tmp_path / "f.json", '{"detections": [\n{"u_px": 1, "v_px": 2, "a_px": 3, "b_px": 3, "catalog_id": 7},\n'
                   '{"u_px": 1, "v_px": 2, "a_px": 3, "b_px": 3, "catalog_id": ' + str(value) + "}]}")
    with pytest.raises(InputError) as e:
        CraterDetections.read(p)
    msg = str(e.value)
    assert "f" + suffix in msg and "line 3" in msg and f"catalog_id = {value}" in msg.replace("'", "") and "int64" in msg
    with pytest.raises(InputError, match=r"catalog_id\[1\].*int64"):
        CraterDetections.from_arrays([1, 2], [1, 2], [1, 1], [1, 1], catalog_id=[7, value])
    # the extremes of int64 are kept exactly
    big = 2**63 - 1
    d = CraterDetections.from_arrays([1, 2], [1, 2], [1, 1], [1, 1], catalog_id=[big, -(2**63)])
    assert d.catalog_id.tolist() == [big, -(2**63)]


def test_catalog_id_array_must_hold_integers():
    with pytest.raises(InputError, match=r"catalog_id\[0\] = 4.5"):
        CraterDetections.from_arrays([1], [1], [1], [1], catalog_id=[4.5])
    assert CraterDetections.from_arrays([1], [1], [1], [1], catalog_id=[4.0]).catalog_id.tolist() == [4]


@pytest.mark.parametrize("value, shown", [('{"u_px": 1}', "an object"), ('"abc"', "a string"), ("3", "a number"),
                                          ("null", "null")])
def test_json_type_errors_use_json_terms(tmp_path, value, shown):
    p = _write(tmp_path / "d.json", '{"detections": ' + value + "}")
    with pytest.raises(InputError) as e:
        CraterDetections.read(p)
    msg = str(e.value)
    assert "_LineDict" not in msg and "dict" not in msg and f"detections is {shown}" in msg and "list" in msg
    p = _write(tmp_path / "d.json", '{"detections": [' + value + "]}")
    if value.startswith("{"):
        return
    with pytest.raises(InputError) as e:
        CraterDetections.read(p)
    assert f"detections[0] is {shown}" in str(e.value) and "object" in str(e.value)
