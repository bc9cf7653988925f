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
    assert s["detection_rate"] == 1.0 and s["false_detection_rate"] == 0.0
    assert res["identification"]["summary"]["matching_rate"] == 1.0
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


def test_detection_file_naming_another_frame_is_an_error(dataset, tmp_path, capsys):
    # issue 11 item 5: a JSON 'frame' contradicting the file name scored silently
    ds = lds.open(dataset)
    ext = tmp_path / "dets"
    ext.mkdir()
    for f in ds:
        lab = f.labels
        d = CraterDetections.from_arrays(lab["u_px"], lab["v_px"], lab["a_px"], lab["b_px"])
        d.to_json(ext / f"{f.index:06d}.json", frame=f"{(f.index + 1) % len(ds):06d}" if f.index == 1 else str(f.index))
    assert main(["score", str(dataset), "--detector", str(ext), "-o", str(tmp_path / "r"), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "000001.json" in err and "frame = '000002'" in err and "frame 1" in err and "Traceback" not in err


def _shifted_detections(dataset, root, shift_frac):
    """The labels moved by shift_frac * r along u (d^2 / r^2 = shift_frac^2)."""
    ds = lds.open(dataset)
    root.mkdir()
    for f in ds:
        lab = f.labels
        r = np.sqrt(lab["a_px"] * lab["b_px"])
        CraterDetections.from_arrays(lab["u_px"] + shift_frac * r, lab["v_px"], lab["a_px"], lab["b_px"]).write(
            root / f"{f.index:06d}.csv")
    return root


def test_score_set_overrides_the_dataset_scenario(dataset, tmp_path):
    # issue 11 item 5: --set was ignored without --config, and the help's own example failed
    # (nav.strict.radius_t: required field is missing)
    import re

    from lunarsim.cli import build_parser

    ext = _shifted_detections(dataset, tmp_path / "dets", 0.67)  # d^2/r^2 = 0.45: strict TP at 0.5, not at 0.4
    help_text = build_parser()._subparsers._group_actions[0].choices["score"].format_help()
    example = re.search(r"e\.g\.\s+--set\s+(nav\.\S+=\S+)", help_text).group(1)
    assert example == "nav.strict.centre_t=0.4"
    runs = {}
    for name, extra in [("default", []), ("set", ["--set", example]),
                        ("config", ["--config", str(_yaml(tmp_path)), "--set", example])]:
        out = tmp_path / name
        assert main(["score", str(dataset), "--detector", str(ext), "-o", str(out), "--no-plots", *extra]) == 0
        runs[name] = json.loads((out / "summary.json").read_text())
    assert runs["default"]["summary"]["strict"]["detection_rate"] == 1.0
    for name in ("set", "config"):
        assert runs[name]["summary"]["strict"]["tp"] == 0
        assert runs[name]["thresholds"]["strict"] == {"centre_t": 0.4, "radius_t": 0.25}
        assert runs[name]["thresholds"]["lenient"] == {"centre_t": 1.8, "radius_t": 1.0}
    # a partial lenient override keeps the lenient default of the other threshold
    cfg = load_scenario(None, ["nav.lenient.radius_t=0.5"]).nav
    assert (cfg.lenient.centre_t, cfg.lenient.radius_t, cfg.strict.radius_t) == (1.8, 0.5, 0.25)


def test_score_set_errors(dataset, tmp_path, capsys):
    out = str(tmp_path / "r")
    assert main(["score", str(dataset), "-o", out, "--set", "nav.strict.centre_t=-1"]) == 2
    err = capsys.readouterr().err
    assert "nav.strict.centre_t" in err and "-1" in err and "Traceback" not in err
    assert main(["score", str(dataset), "-o", out, "--set", "camera.fov_deg=30"]) == 2
    err = capsys.readouterr().err
    assert "camera.fov_deg" in err and "nav." in err


def _yaml(tmp_path):
    p = tmp_path / "nav.yaml"
    p.write_text("seed: 3\n")
    return p


def test_rules_and_duplicates_in_the_results(dataset, tmp_path, capsys):
    # issue 11 item 5: the don't-care rule was undocumented in the output, duplicates uncounted
    ds = lds.open(dataset)
    ext = tmp_path / "dets"
    ext.mkdir()
    n_care = 0
    for f in ds:
        lab = f.labels
        care = np.asarray(lab["diameter_px"]) >= 10
        n_care += int(care.sum())
        u, v, a, b = (np.r_[lab[k], lab[k][care]] for k in ("u_px", "v_px", "a_px", "b_px"))
        CraterDetections.from_arrays(u + np.r_[np.zeros(len(lab["u_px"])), np.full(int(care.sum()), 0.5)], v, a, b).write(
            ext / f"{f.index:06d}.json")
    out = tmp_path / "r"
    assert main(["score", str(dataset), "--detector", str(ext), "-o", str(out), "--no-plots"]) == 0
    text = capsys.readouterr().out
    doc = json.loads((out / "summary.json").read_text())
    s = doc["summary"]["strict"]
    assert s["tp"] == n_care and s["duplicates"] == n_care and s["fp"] == n_care
    assert set(doc["rules"]) >= {"match", "assignment", "dont_care", "duplicates"}
    assert "rules:" in text and "duplicate" in text and "don't care" in text
    assert "dont_care" in (out / "summary.txt").read_text()
