"""Several detectors in one sweep: frames generated once and scored per detector (the baseline,
named variants with nav overrides, folders of detection files), per-detector rows, resume
and folder protection, pooled points and one curve per detector."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
import sweep_producer  # noqa: E402, F401

from lunarsim.cli import main  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
#: a variant that can detect nothing (every crater is smaller than its minimum diameter)
BLIND = {"name": "blind", "set": ["nav.detector.min_diameter_px=100000"]}
#: a variant that changes nothing the detector computes (its thread count)
SAME = {"name": "one-thread", "set": ["nav.detector.threads=1"]}


def write_sweep(tmp: Path, name: str = "d.yaml", **over) -> Path:
    doc = {"base": str(REPO / "configs" / "demo.yaml"), "set": ["camera.width_px=64", "camera.height_px=64"],
           "parameters": {"illumination.sun_elevation_deg": {"values": [25, 60]}},
           "frames_per_point": 2, "start_s": [700, 720], "producer": "sweep_producer:SweepSynthProducer",
           "seed": 5, "detector": ["baseline", SAME, BLIND], **over}
    p = tmp / name
    p.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return p


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def mtimes(out: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in (out / "points").rglob("frame_*.json")}


@pytest.fixture(scope="module")
def several(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep_dets")
    sw = write_sweep(tmp)
    out = tmp / "out"
    assert main(["sweep", str(sw), "-o", str(out)]) == 0
    return sw, out


def test_one_dataset_per_frame_scored_by_every_detector(several):
    sw, out = several
    rs = rows(out / "results.csv")
    assert [(r["point"], r["frame"], r["detector"]) for r in rs] == [
        (p, f, d) for p in "01" for f in "01" for d in ("baseline", "one-thread", "blind")]
    assert len(list((out / "datasets").glob("*/manifest.json"))) == 4  # generated once, not per detector
    by = {(r["point"], r["frame"], r["detector"]): r for r in rs}
    for p in "01":
        for f in "01":
            base, same, blind = (by[(p, f, d)] for d in ("baseline", "one-thread", "blind"))
            assert base["dataset"] == same["dataset"] == blind["dataset"]
            assert base["generate_time_s"] == blind["generate_time_s"]  # the same generation
            for k in ("n_detections", "tp", "fp", "fn"):
                assert base[k] == same[k]
            assert int(base["n_detections"]) > 0 and int(blind["n_detections"]) == 0
            assert int(blind["fn"]) == int(base["tp"]) + int(base["fn"])  # every label missed
    pts = rows(out / "points.csv")
    assert [(p["point"], p["detector"]) for p in pts] == [(p, d) for p in "01" for d in ("baseline", "one-thread",
                                                                                          "blind")]
    for p in pts:
        mine = [r for r in rs if r["point"] == p["point"] and r["detector"] == p["detector"]]
        tp, fn = sum(int(r["tp"]) for r in mine), sum(int(r["fn"]) for r in mine)
        assert float(p["detection_rate"]) == pytest.approx(tp / (tp + fn))
    assert (out / "figures" / "a_detection_matching.png").stat().st_size > 5000
    assert (out / "figures" / "contact_sheet.png").is_file()
    # the variant's rows have their own files; the baseline's stay where a one-detector sweep has them
    assert (out / "points" / "0000" / "frame_0000.json").is_file()
    assert len(list((out / "points" / "0000").glob("det-blind-*/frame_*.json"))) == 2


def test_one_curve_per_detector():
    from lunarsim.nav.sweep import SweepConfig
    from lunarsim.nav.sweep_figures import axes_of, curves

    cfg = SweepConfig.model_validate({"base": "x.yaml", "parameters": {"a.x_deg": {"values": [1, 2]}},
                                      "detector": ["baseline", BLIND]})
    rs = [{"a.x_deg": x, "detector": d, "tp": tp, "fn": "2", "fp": "0", "snr": "5"}
          for x in ("1", "2") for d, tp in (("baseline", "6"), ("blind", "0"))]
    _, x, others = axes_of(rs, cfg)
    assert x == "a.x_deg" and others == ["detector"]
    c = curves(rs, x, others, "detection_rate")
    assert sorted(c) == ["detector = baseline", "detector = blind"]
    assert list(c["detector = baseline"][1]) == [0.75, 0.75] and list(c["detector = blind"][1]) == [0.0, 0.0]
    one = [r for r in rs if r["detector"] == "baseline"]
    assert axes_of(one, cfg)[2] == []  # one detector in the table: no detector curves


def test_resume_per_detector_and_added_or_dropped_detectors(several, tmp_path, capsys):
    import shutil

    sw, done = several
    out = tmp_path / "out"
    shutil.copytree(done, out)
    blind_row = next((out / "points" / "0001").glob("det-blind-*/frame_0001.json"))
    blind_row.unlink()
    before = mtimes(out)
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 0
    assert "1 scored now" in capsys.readouterr().out
    assert blind_row.is_file() and all(mtimes(out)[p] == t for p, t in before.items())
    # adding a detector keeps every row and scores only the new one
    more = write_sweep(tmp_path, "more.yaml", detector=["baseline", SAME, BLIND, {"name": "strict-conf",
                                                                                   "set": ["nav.detector.min_confidence=0.5"]}])
    before = mtimes(out)
    assert main(["sweep", str(more), "-o", str(out), "--no-figures"]) == 0
    assert "4 scored now" in capsys.readouterr().out
    assert all(mtimes(out)[p] == t for p, t in before.items())
    assert {r["detector"] for r in rows(out / "results.csv")} == {"baseline", "one-thread", "blind", "strict-conf"}
    # dropping a detector with rows, or redefining one, is refused: nothing changes
    files = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    fewer = write_sweep(tmp_path, "fewer.yaml", detector=["baseline", SAME, BLIND])
    assert main(["sweep", str(fewer), "-o", str(out), "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "strict-conf" in err and "not in this sweep's detectors" in err and "--force" in err, err
    other = write_sweep(tmp_path, "other.yaml", detector=["baseline", SAME, {"name": "blind", "set": [
        "nav.detector.min_diameter_px=50000"]}, {"name": "strict-conf", "set": ["nav.detector.min_confidence=0.5"]}])
    assert main(["sweep", str(other), "-o", str(out), "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "'blind'" in err and "defined differently" in err, err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == files
    # --force removes the dropped detector's rows only
    assert main(["sweep", str(fewer), "-o", str(out), "--no-figures", "--force"]) == 0
    assert "0 scored now" in capsys.readouterr().out
    assert {r["detector"] for r in rows(out / "results.csv")} == {"baseline", "one-thread", "blind"}
    assert not list((out / "points").glob("*/det-strict-conf-*/frame_*.json"))


@pytest.mark.parametrize("det, needle", [
    (["baseline", {"name": "v", "set": ["nav.detector.nope=1"]}], "detector[1] (v).set"),
    (["baseline", {"name": "v", "set": ["nav.detector.min_confidence=2"]}], "min_confidence"),
    (["baseline", {"name": "v", "set": ["camera.fov_deg=30"]}], "expected nav.PATH=VALUE"),
    (["baseline", "baseline"], "more than once"),
    ([{"name": "baseline", "set": ["nav.detector.threads=1"]}], "plain baseline"),
    ([], "at least one detector"),
    (["baseline", {"name": "f", "folder": "nowhere"}], "detector 'f'"),
])
def test_bad_detector_lists_exit_2(tmp_path, capsys, det, needle):
    sw = write_sweep(tmp_path, detector=det)
    assert main(["sweep", str(sw), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()


def test_a_folder_detector_beside_the_baseline(tmp_path):
    import lunarsim.datasets as lds
    from lunarsim.nav.detections import CraterDetections

    sw = write_sweep(tmp_path, frames_per_point=1, detector=["baseline", {"name": "perfect", "folder": "mine"}])
    out = tmp_path / "out"
    assert main(["sweep", str(sw), "-o", str(out), "--frames-only"]) == 0
    for r in rows(out / "frames.csv"):  # "detect" perfectly: the labels themselves
        lab = lds.open(out / "datasets" / r["dataset"])[0].labels
        (tmp_path / "mine" / r["dataset"]).mkdir(parents=True)
        CraterDetections.from_arrays(lab["u_px"], lab["v_px"], lab["a_px"], lab["b_px"]).write(
            tmp_path / "mine" / r["detections"])
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 0
    rs = rows(out / "results.csv")
    assert [r["detector"] for r in rs] == ["baseline", "perfect"] * 2
    for r in rs[1::2]:
        assert float(r["detection_rate"]) == 1.0 and float(r["false_detection_rate"]) == 0.0


def test_behaviour_fit_reads_one_detector_of_a_sweep(several):
    from lunarsim.nav.behaviour import read_scored_rows

    _, out = several
    got = read_scored_rows([out])
    assert len(got) == 4 and {r["detector"] for r in got} == {"baseline"}  # not the blind variant's misses


def test_a_folder_of_the_one_detector_version_resumes(tmp_path, capsys):
    """A results folder written before detector lists (sweep.json ``detector: "baseline"``, rows
    without ``detector`` / ``snr``) resumes as the baseline's: nothing rescored, the tables get
    the detector column."""
    import json

    sw = write_sweep(tmp_path, frames_per_point=1, detector="baseline")
    out = tmp_path / "out"
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 0
    meta = json.loads((out / "sweep.json").read_text())
    meta["detector"] = "baseline"
    meta.pop("tracker")
    (out / "sweep.json").write_text(json.dumps(meta))
    for p in (out / "points").rglob("frame_*.json"):
        row = json.loads(p.read_text())
        p.write_text(json.dumps({k: v for k, v in row.items() if k not in ("detector", "snr", "signal_e")}))
    capsys.readouterr()
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 0
    assert "0 scored now" in capsys.readouterr().out
    rs = rows(out / "results.csv")
    assert [r["detector"] for r in rs] == ["baseline", "baseline"] and "snr" not in rs[0]  # kept as scored
    assert json.loads((out / "sweep.json").read_text())["detector"] == [{"name": "baseline", "kind": "baseline"}]
