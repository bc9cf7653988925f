"""``lunarsim terrain`` writes DEM, shaded relief, catalog and SFD plot; bad input -> exit 2."""

import numpy as np

from lunarsim.cli import main
from lunarsim.terrain import CraterCatalog


def test_cli_outputs(tmp_path, capsys):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 4\nterrain:\n  site_lat_deg: 10\n")
    out = tmp_path / "out"
    rc = main(["terrain", str(cfg), "-o", str(out), "--extent-m", "400", "--resolution-m", "4"])
    assert rc == 0
    for name in ("dem.exr", "shaded.png", "catalog.csv", "sfd.png", "patch.json"):
        assert (out / name).stat().st_size > 0
    cat = CraterCatalog.from_csv(out / "catalog.csv")
    assert len(cat) > 0 and np.all(cat.diameter_m >= 8.0)
    import OpenEXR

    with OpenEXR.File(str(out / "dem.exr")) as f:
        assert np.asarray(f.channels()["Y"].pixels).shape == (101, 101)


def test_cli_bad_config(tmp_path, capsys):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("terrain:\n  craters:\n    d_min_m: 50\n    d_max_m: 5\n")
    assert main(["terrain", str(cfg), "-o", str(tmp_path / "o")]) == 2
    assert "d_max_m" in capsys.readouterr().err
    assert main(["terrain", str(cfg), "-o", str(tmp_path / "o"), "--set", "terrain.craters.d_max_m=500",
                 "--resolution-m", "0"]) == 2
    assert "resolution_m" in capsys.readouterr().err


def test_cli_plots_measure_a_real_world_patch(tmp_path, capsys):
    import json

    from lunarsim.terrain.analysis import REPORT_FILES

    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 2026\nterrain:\n  site_lat_deg: 10\n  site_lon_deg: 20\n")
    out = tmp_path / "out"
    rc = main(["terrain", str(cfg), "-o", str(out), "--extent-m", "256", "--resolution-m", "2", "--plots"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["report"]["stats"] == str(out / "terrain_stats.json")
    for name in REPORT_FILES + ("dem.exr", "shaded.png", "catalog.csv", "sfd.png", "patch.json"):
        assert (out / name).stat().st_size > 0, name
    for name in REPORT_FILES[:-1]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temp files left
    stats = json.loads((out / "terrain_stats.json").read_text())
    assert {"patch", "craters", "depth_to_diameter", "slopes", "hurst", "deviogram", "files"} <= set(stats)
    c = stats["craters"]
    assert set(c["density_per_km2"]) == {"D>=10m", "D>=20m", "D>=50m", "D>=100m"}
    assert {"visible", "catalog_centred", "Trask equilibrium"} <= set(c["density_per_km2"]["D>=10m"])
    n = c["counts"]
    assert 0 <= n["visible"] <= n["measured_valid"] <= n["centred_in_patch"] <= n["catalog"]
    assert n["centred_in_patch"] > 0
    assert stats["slopes"]["baseline_m"] == 16.0 and 0.1 < stats["slopes"]["median_deg"] < 20
    assert stats["hurst"]["fit_lags_m"] == [16.0, 34.0, 68.0] and 0.3 < stats["hurst"]["H"] < 1.2
    assert len(stats["deviogram"]["lags_m"]) == len(stats["deviogram"]["nu_m"]) > 5
    assert [k["d_min_m"] for k in stats["depth_to_diameter"]["classes"]] == [0, 10, 40, 100, 200, 400]


def test_cli_plots_unwritable_output(tmp_path, capsys):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 1\n")
    (tmp_path / "file").write_text("x")
    rc = main(["terrain", str(cfg), "-o", str(tmp_path / "file"), "--extent-m", "64", "--resolution-m", "4", "--plots"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "cannot create directory" in err and "Traceback" not in err
