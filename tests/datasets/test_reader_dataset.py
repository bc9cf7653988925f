"""lunarsim.datasets.open: lazy, indexable access that returns exactly what was produced."""

from __future__ import annotations

import builtins
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "support"))
import lunarsim_synth as synth  # noqa: E402

import lunarsim.datasets as lds  # noqa: E402
from lunarsim.cli import main  # noqa: E402
from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.datasets import formats, writer  # noqa: E402
from lunarsim.errors import InputError  # noqa: E402

SETS = ["seed=5", "output.layers=[radiance,range,normal,crater_id]"]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    scenario = load_scenario(None, SETS)
    d = tmp_path_factory.mktemp("rd") / "ds"
    lds.generate(scenario, d, producer=synth.SPEC, workers=1, progress=False, fsync=False)
    return scenario, d


def _truth(scenario, index):
    p = synth.SynthProducer()
    return p.produce(p.prepare(scenario), scenario, index)


def test_open_is_exported_without_shadowing_builtins(made):
    _, d = made
    assert lds.open is lds.open_dataset and builtins.open is not lds.open
    with builtins.open(d / "manifest.json") as f:  # the module did not break open()
        assert json.load(f)["status"] == "complete"


def test_frames_hold_exactly_what_the_producer_made(made):
    scenario, d = made
    ds = lds.open(d)
    assert len(ds) == 8 and ds.indices == list(range(8))
    for k in (0, 5, 7):
        f, t = ds[k], _truth(scenario, k)
        assert f.index == k
        assert f.image.dtype == np.uint16
        np.testing.assert_array_equal(f.image, t.image)
        assert sorted(f.layers) == sorted(t.layers)
        for name, arr in t.layers.items():
            got = f.layers[name]
            assert got.dtype == arr.dtype and got.shape == arr.shape
            np.testing.assert_array_equal(got, arr)
        for col, arr in t.tables["labels"].items():
            assert f.labels[col].dtype == np.asarray(arr).dtype
            np.testing.assert_array_equal(f.labels[col], arr)  # exact floats
        rec = writer.canonical_record(t.record, "truth")
        assert f.record == {"frame": k, **rec}
        assert f.pose is f.record
        assert f.seeds == t.seeds
    assert ds[-1].index == 7 and [f.index for f in ds[2:5]] == [2, 3, 4]
    with pytest.raises(IndexError, match="dataset has 8 frames"):
        ds[8]
    with pytest.raises(KeyError, match="layer 'depth'"):
        ds[0].layers["depth"]


def test_sequence_tables_catalog_and_scenario(made):
    scenario, d = made
    ds = lds.open(d)
    assert ds.scenario == scenario
    assert ds.table_names == ["catalog", "imu", "poses"] and ds.frame_tables == ["labels"]
    static = synth.SynthProducer().produce_static(scenario)
    cat = ds.catalog
    assert cat.n_rows == 5 and cat["id"].dtype == np.int64
    np.testing.assert_array_equal(np.stack([cat[f"center_pf_{c}"] for c in "xyz"], axis=1), static["catalog"]["center_pf"])
    np.testing.assert_array_equal(ds.table("imu")["gyro_rad_s_y"], static["imu"]["gyro_rad_s"][:, 1])
    poses = ds.poses
    assert poses.n_rows == 8 and poses["patch_id"][3] == "p1" and poses["lit"].dtype == bool
    assert ds.table("imu") is ds.table("imu")  # cached
    with pytest.raises(KeyError, match="table 'altimeter'"):
        ds.table("altimeter")


def test_torch_style_adapter(made):
    scenario, d = made
    ds = lds.open(d)
    tds = ds.torch_style(layers=["range"], scale=1 / 4095)
    assert len(tds) == 8
    image, target = tds[3]
    assert image.dtype == np.float32 and image.shape == (12, 16)
    np.testing.assert_allclose(image, _truth(scenario, 3).image / 4095, rtol=1e-6)
    assert target["index"] == 3 and set(target["layers"]) == {"range"}
    assert set(target["labels"]) >= {"crater_id", "u_px", "v_px", "a_px", "b_px"}
    assert target["record"]["frame"] == 3
    assert "torch" not in sys.modules
    flipped = lds.FrameDataset(ds, transform=lambda im, t: (im[::-1], t["index"]))
    assert flipped[1][1] == 1


def test_subset_keeps_sequence_indices(tmp_path):
    scenario = load_scenario(None, SETS)
    d = tmp_path / "sub"
    res = lds.generate(scenario, d, producer=synth.SPEC, frames=(2, 5), workers=1, progress=False, fsync=False)
    assert res.n_frames == 3
    ds = lds.open(d)
    assert ds.indices == [2, 3, 4] and ds[0].index == 2 and ds.frame(4).position == 2
    np.testing.assert_array_equal(ds.frame(3).image, _truth(scenario, 3).image)
    assert ds.manifest["selection"] == {"start": 2, "stop": 5, "sequence_frames": 8}


def test_bad_paths_are_reported(tmp_path):
    with pytest.raises(InputError, match="no such dataset directory"):
        lds.open(tmp_path / "nope")
    (tmp_path / "plain").mkdir()
    with pytest.raises(InputError, match=r"not a lunarsim dataset \(manifest.json is missing\)"):
        lds.open(tmp_path / "plain")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "manifest.json").write_text('{"format": "lunarsim-dataset",\n  oops}')
    with pytest.raises(InputError, match="manifest.json: line 2: malformed JSON"):
        lds.open(tmp_path / "bad")


def test_info_command(made, capsys):
    _, d = made
    assert main(["info", str(d)]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "frames       8" in out and "labels" in out
    assert main(["info", str(d), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 8 and info["status"] == "complete" and "labels" in info["tables"]
    assert main(["info", str(d.parent / "missing")]) == 2


def test_catalog_table_matches_the_terrain_csv_contract(tmp_path):
    terrain = pytest.importorskip("lunarsim.terrain")
    rng = np.random.default_rng(4)
    n = 4
    z = rng.random(n)
    cat = terrain.CraterCatalog(
        id=np.arange(n, dtype=np.int64) * 7, lat_rad=z, lon_rad=-z, center_pf=rng.normal(0, 1.7e6, (n, 3)),
        diameter_m=z * 100, depth_m=z * 20, rim_height_m=z * 4, age_gyr=z * 3, degradation=z * 9,
        a_m=z * 50, b_m=z * 40, angle_rad=z,
    )
    cols = formats.normalize_table("catalog", lds.catalog_table(cat))
    ours = formats.encode_csv(cols)
    cat.to_csv(tmp_path / "terrain.csv")
    # the same text as CraterCatalog.to_csv (which ends lines with \r\n, the csv default)
    assert ours.replace(b"\n", b"\r\n") == (tmp_path / "terrain.csv").read_bytes()
    (tmp_path / "ours.csv").write_bytes(ours)
    back = terrain.CraterCatalog.from_csv(tmp_path / "ours.csv")
    for name in ("id", "center_pf", "diameter_m", "angle_rad"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cat, name))


@pytest.fixture()
def copy(made, tmp_path):
    import shutil

    d = tmp_path / "ds"
    shutil.copytree(made[1], d)
    return d


def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncate":
        path.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "garbage":
        path.write_bytes(b"\x00\xff" * (len(data) // 2))
    elif how == "digit":  # same size, one digit: still a valid table
        i = next(j for j in range(len(data) // 2, len(data)) if chr(data[j]).isdigit())
        data[i] = ord(str((int(chr(data[i])) + 1) % 10))
        path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncate", "garbage"])
@pytest.mark.parametrize("what", ["image", "layer"])
def test_damaged_files_are_lunarsim_errors_naming_the_file(copy, what, how):
    rel = "frames/000003.png" if what == "image" else "layers/000003_range.exr"
    _damage(copy / rel, how)
    f = lds.open(copy)[3]
    with pytest.raises(InputError, match=rf"{rel}: cannot decode the .*(PNG|OpenEXR)") as e:
        _ = f.image if what == "image" else f.layers["range"]
    assert str(copy / rel) in str(e.value) and "damaged" in str(e.value)


def test_missing_file_is_named(copy):
    (copy / "layers" / "000002_normal.exr").unlink()
    with pytest.raises(InputError, match=r"000002_normal\.exr: dataset file is missing"):
        _ = lds.open(copy)[2].layers["normal"]


@pytest.mark.parametrize("how, match", [
    ("cut", "cut short"),  # truncated inside a number: was read silently
    ("binary", "cannot decode the CSV table"),
    ("header", "header columns"),
])
def test_damaged_csv_is_not_read_silently(copy, how, match):
    p = copy / "tables" / "poses.csv"
    data = p.read_bytes()
    if how == "cut":
        p.write_bytes(data[:-3])
    elif how == "binary":
        p.write_bytes(data[:40] + b"\xff\xfe" + data[42:])
    else:
        p.write_bytes(data.replace(b"t_s", b"t_x", 1))
    with pytest.raises(InputError, match=match) as e:
        _ = lds.open(copy).poses
    assert str(p) in str(e.value)


def test_integrity_check_on_open(copy):
    _damage(copy / "labels" / "000004.csv", "digit")  # still parses: only the hash can tell
    ds = lds.open(copy)
    assert len(ds[4].labels["u_px"]) >= 0  # the default open trusts the files (speed)
    checked = lds.open(copy, check=True)
    assert checked[3].labels.columns
    with pytest.raises(InputError, match=r"labels/000004\.csv: corrupt: .*lunarsim verify"):
        _ = checked[4].labels
    from lunarsim.datasets import manifest as mf

    m = mf.read(copy)
    m["scenario"]["seed"] = 6
    mf.write(copy, m, fsync=False)
    lds.open(copy)  # unchecked
    with pytest.raises(InputError, match=r"manifest\.json: inconsistent: scenario_sha256"):
        lds.open(copy, check=True)
