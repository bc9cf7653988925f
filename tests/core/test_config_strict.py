"""Scenario validation trusts no number and no key: NaN / infinity in any float field, a key
given twice, an empty file, a zero direction vector (issue 12, items 4 and 5)."""

from __future__ import annotations

import logging
import math
import subprocess
import sys

import pytest

from lunarsim.cli import main
from lunarsim.config import Scenario, load_scenario, validate
from lunarsim.errors import ConfigError


def _float_leaves(tree, prefix=()):
    """(path, value) of every float in a JSON tree (list items by position)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _float_leaves(v, (*prefix, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _float_leaves(v, (*prefix, i))
    elif isinstance(tree, float):
        yield prefix, tree


def _set(tree, path, value):
    node = tree
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value


DEFAULTS = Scenario().model_dump(mode="json")
LEAVES = [p for p, _ in _float_leaves(DEFAULTS)]


def test_every_float_field_refuses_nan_and_infinity_with_its_full_path():
    assert len(LEAVES) > 100  # the whole schema, not a handful of fields
    accepted = []
    for path in LEAVES:
        for bad in (math.nan, math.inf, -math.inf):
            tree = Scenario().model_dump(mode="json")
            _set(tree, path, bad)
            try:
                validate(tree, source="s.yaml")
            except ConfigError as e:
                dotted = ".".join(str(k) for k in path)
                assert f"s.yaml: {dotted} = {bad!r}" in str(e), str(e)
                assert "finite" in str(e)
            else:
                accepted.append((path, bad))
    assert accepted == []


@pytest.mark.parametrize(
    "override, path",
    [
        ("camera.distortion.k1=.nan", "camera.distortion.k1 = nan"),
        ("camera.cx_px=.inf", "camera.cx_px = inf"),
        ("camera.fx_px=.inf", "camera.fx_px = inf"),
        ("trajectory.sensors.star_tracker.boresight_body=[0, 0, .nan]",
         "trajectory.sensors.star_tracker.boresight_body.2 = nan"),
        ("illumination.sun_direction_pf=[1, .inf, 0]", "illumination.sun_direction_pf.1 = inf"),
        ("camera.view.step_m=-.inf", "camera.view.step_m = -inf"),
    ],
)
def test_cli_names_the_full_field_path_of_a_non_finite_value(override, path, tmp_path, capsys):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 1\n")
    assert main(["config", "validate", str(cfg), "--set", override]) == 2
    err = capsys.readouterr().err
    assert path in err and "finite" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "text, line, key",
    [
        ("seed: 1\nname: a\nseed: 2\n", 3, "'seed'"),
        ("camera:\n  fov_deg: 40\n  width_px: 64\n  fov_deg: 50\n", 4, "'fov_deg'"),
        ("output: {layers: [range], layers: [normal]}\n", 1, "'layers'"),
    ],
)
def test_duplicate_keys_name_the_key_file_and_line(text, line, key, tmp_path):
    cfg = tmp_path / "dup.yaml"
    cfg.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_scenario(cfg)
    msg = str(e.value)
    assert str(cfg) in msg and f"line {line}," in msg and f"duplicate key {key}" in msg


def test_yaml_merge_keys_are_not_duplicates(tmp_path):
    cfg = tmp_path / "merge.yaml"
    cfg.write_text("seed: 4\nx-sensor: &s {bits: 10, gain_dn_per_e: 0.3}\n")
    tree = "camera:\n  sensor:\n    <<: {bits: 10, gain_dn_per_e: 0.3}\n    bits: 12\n"
    cfg.write_text(tree)
    assert load_scenario(cfg).camera.sensor.bits == 12


def test_duplicate_key_in_a_set_value(tmp_path):
    with pytest.raises(ConfigError, match="duplicate key 'bits'"):
        load_scenario(None, ["camera.sensor={bits: 10, bits: 12}"])


@pytest.mark.parametrize("text", ["", "# only a comment\n", "\n\n"])
def test_empty_file_validates_as_defaults_but_says_so(text, tmp_path, caplog):
    cfg = tmp_path / "empty.yaml"
    cfg.write_text(text)
    with caplog.at_level(logging.WARNING, logger="lunarsim.config"):
        s = load_scenario(cfg)
    assert s == Scenario()
    warned = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and str(cfg) in warned[0].getMessage()
    assert "empty" in warned[0].getMessage()


def test_empty_file_warning_reaches_the_cli(tmp_path):
    cfg = tmp_path / "empty.yaml"
    cfg.write_text("")
    r = subprocess.run([sys.executable, "-m", "lunarsim", "config", "validate", str(cfg)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "valid" in r.stdout
    assert r.stderr.count("\n") == 1 and "empty" in r.stderr and str(cfg) in r.stderr


@pytest.mark.parametrize(
    "section, field",
    [
        ("trajectory.sensors.star_tracker", "boresight_body"),
        ("trajectory.sensors.altimeter", "boresight_body"),
    ],
)
def test_zero_boresight_is_a_config_error(section, field):
    with pytest.raises(ConfigError) as e:
        load_scenario(None, [f"{section}.{field}=[0, 0, 0]"])
    assert f"{section}.{field} = [0, 0, 0]: expected a non-zero vector" in str(e.value)


@pytest.mark.parametrize(
    "override", ["trajectory.attitude.camera_mount_xyzw=[0, 0, 0, 0]",
                 "trajectory.attitude.quaternion_xyzw=[0, 0, 0, 0]"],
)
def test_zero_quaternions_are_config_errors(override):
    with pytest.raises(ConfigError, match="expected a non-zero vector"):
        load_scenario(None, [override, "trajectory.attitude.kind=user"])
