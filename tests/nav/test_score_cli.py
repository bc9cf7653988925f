"""``lunarsim score DATASET`` and ``lunarsim detect IMAGE`` end to end on synthetic frames."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import nav_producer  # noqa: E402, F401
from nav_synthetic import make_frame  # noqa: E402

import lunarsim.datasets as lds  # noqa: E402
from lunarsim.cli import main  # noqa: E402
from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.nav.detections import CraterDetections  # noqa: E402
from lunarsim.nav.evaluate import frame_meta, score_dataset  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("navds") / "ds"
    lds.generate(load_scenario(None, ["seed=3"]), d, producer="nav_producer:NavSynthProducer",
                 workers=1, progress=False, fsync=False)
    return d


def test_frame_meta_reads_sun_direction(dataset):
    ds = lds.open(dataset)
    m = frame_meta(ds[0].record, ds.scenario)
    assert m.sun_dir_px == pytest.approx((np.cos(np.radians(40.0)), np.sin(np.radians(40.0))), abs=1e-9)


def test_score_baseline_cli(dataset, tmp_path, capsys):
    # fresh synthetic bowls: the pairing method's home ground (the default, the shading
    # template, is scored on realistic renders in test_detector_realistic.py)
    out = tmp_path / "res"
    assert main(["score", str(dataset), "-o", str(out), "--set", "nav.detector.method=pairs"]) == 0
    text = capsys.readouterr().out
    assert "detection_rate" in text and "strict" in text
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert summary["strict"]["frames"] == 3
    assert summary["strict"]["detection_rate"] >= 0.8 and summary["strict"]["false_detection_rate"] <= 0.1
    rows = list(csv.DictReader((out / "frames.csv").open()))
    assert len(rows) == 6 and {r["setting"] for r in rows} == {"strict", "lenient"}
    assert all(float(r["time_s"]) > 0 for r in rows)
    assert (out / "rates_vs_size.png").stat().st_size > 0 and (out / "errors.png").stat().st_size > 0


def test_score_external_detections(dataset, tmp_path):
    ds = lds.open(dataset)
    ext = tmp_path / "mydet"
    ext.mkdir()
    for k, f in enumerate(ds):
        lab = f.labels
        d = CraterDetections.from_arrays(lab["u_px"], lab["v_px"], lab["a_px"], lab["b_px"],
                                         catalog_id=lab["crater_id"])
        d.write(ext / (f"{f.index:06d}.json" if k % 2 else f"{f.index:06d}.csv"))
    res = score_dataset(dataset, detector=str(ext))
    s = res["summary"]["strict"]
    assert s["detection_rate"] == 1.0 and s["false_detection_rate"] == 0.0 and s["matching_rate"] == 1.0
    (ext / "000001.json").unlink()
    assert main(["score", str(dataset), "--detector", str(ext), "-o", str(tmp_path / "r2"), "--no-plots"]) == 2


def test_detect_cli(tmp_path, capsys):
    import skimage.io

    f = make_frame(seed=4, size=(160, 160), n=8, az_deg=-60.0, el_deg=40.0)
    img = tmp_path / "img.png"
    skimage.io.imsave(img, f.image, check_contrast=False)
    assert main(["detect", str(img), "-o", str(tmp_path / "ov.png"), "--sun-azimuth-deg", "-60"]) == 0
    d = CraterDetections.read(tmp_path / "ov.json")
    assert len(d) >= 6
    ov = skimage.io.imread(tmp_path / "ov.png")
    assert ov.shape == (160, 160, 3) and (ov[..., 0] == 255).any()
    assert main(["detect", str(tmp_path / "missing.png")]) == 2
    assert "missing.png" in capsys.readouterr().err
