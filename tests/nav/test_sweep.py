"""``lunarsim sweep``: planning (grid, Latin hypercube), end to end on synthetic frames, resume,
bad input, and the ready sweep files of configs/sweeps."""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
import sweep_producer  # noqa: E402, F401

from lunarsim.cli import main  # noqa: E402
from lunarsim.errors import ConfigError  # noqa: E402
from lunarsim.nav.sweep import SweepConfig, load_sweep, plan_points  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
TIMES = ("detect_time_s", "match_time_s", "generate_time_s")


def write_sweep(tmp: Path, name: str = "s.yaml", **over) -> Path:
    doc = {"base": str(REPO / "configs" / "demo.yaml"), "set": ["camera.width_px=48", "camera.height_px=48"],
           "parameters": {"illumination.sun_elevation_deg": {"values": [25, 60]}},
           "frames_per_point": 2, "start_s": [700, 720], "producer": "sweep_producer:SweepSynthProducer",
           "seed": 5, **over}
    p = tmp / name
    p.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return p


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def no_times(rs):
    return [{k: v for k, v in r.items() if k not in TIMES} for r in rs]


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    sw = write_sweep(tmp)
    out = tmp / "out"
    assert main(["sweep", str(sw), "-o", str(out)]) == 0
    return sw, out


def test_end_to_end_table_and_figures(done):
    sw, out = done
    rs = rows(out / "results.csv")
    assert [(int(r["point"]), int(r["frame"])) for r in rs] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert [float(r["illumination.sun_elevation_deg"]) for r in rs] == [25, 25, 60, 60]
    # common random numbers: frame k has the same seed and image time at every point, frames differ
    assert rs[0]["seed"] == rs[2]["seed"] != rs[1]["seed"] and rs[1]["start_s"] == rs[3]["start_s"]
    assert all(700 <= float(r["start_s"]) <= 720 for r in rs)
    for r in rs:
        tp, fp, fn = int(r["tp"]), int(r["fp"]), int(r["fn"])
        assert tp + fn > 0 and float(r["detection_rate"]) == pytest.approx(tp / (tp + fn))
        assert int(r["n_detections"]) >= tp + fp
        assert r["matching_rate"] == ""  # not scored: empty, not a made-up 0
        assert float(r["generate_time_s"]) > 0 and float(r["detect_time_s"]) > 0
    # the two points' datasets differ (sun), frames of one point too
    assert len({r["dataset"] for r in rs}) == 4
    pts = rows(out / "points.csv")
    tp = sum(int(r["tp"]) for r in rs[:2])
    fn = sum(int(r["fn"]) for r in rs[:2])
    assert int(pts[0]["frames"]) == 2 and float(pts[0]["detection_rate"]) == pytest.approx(tp / (tp + fn))
    import pyarrow.parquet as pq

    t = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["tp"] for r in t] == [int(r["tp"]) for r in rs] and "illumination.sun_elevation_deg" in t[0]
    figs = out / "figures"
    for name in ("a_detection_matching", "b_false_rates", "c_crater_accuracy", "e_execution_time", "contact_sheet"):
        assert (figs / f"{name}.png").stat().st_size > 5000 and (figs / f"{name}.pdf").stat().st_size > 1000
    assert not (figs / "d_position_fix.png").exists()  # no fix scored
    meta = json.loads((out / "sweep.json").read_text())
    assert len(meta["points"]) == 2 and len(meta["sha256"]) == 64


def test_resume_keeps_first_point(done, tmp_path):
    sw, full = done
    out = tmp_path / "out"
    assert main(["sweep", str(sw), "-o", str(out), "--max-points", "1", "--no-figures"]) == 0
    first = out / "points" / "0000" / "frame_0000.json"
    before = (first.stat().st_mtime_ns, first.read_bytes())
    assert len(rows(out / "results.csv")) == 2
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 0
    assert (first.stat().st_mtime_ns, first.read_bytes()) == before  # not recomputed
    assert no_times(rows(out / "results.csv")) == no_times(rows(full / "results.csv"))
    # a finished sweep run again scores nothing and rewrites the same table
    table = (out / "results.csv").read_bytes()
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 0
    assert (out / "results.csv").read_bytes() == table


def test_datasets_sharing_a_frame_run_together(tmp_path):
    """Frame k of every point (same seed and image time: common random numbers) forms one
    bundle, run in one worker so the terrain is built once; few bundles are split."""
    from lunarsim.nav.sweep import _bundles, _groups

    sw = load_sweep(write_sweep(tmp_path, parameters={"illumination.sun_elevation_deg": {"values": [10, 40, 70]}},
                                frames_per_point=2))
    todo = [(i, f) for f in range(2) for i in range(3)]
    tasks = _groups(sw, tmp_path, todo, None)
    b = _bundles(tasks, workers=1)
    assert [[(t["rows"][0]["point"], t["rows"][0]["frame"]) for t in g] for g in b] == \
        [[(0, 0), (1, 0), (2, 0)], [(0, 1), (1, 1), (2, 1)]]
    split = _bundles(tasks, workers=2)  # 2 bundles < 2 x 2 workers: halves, still one frame each
    assert [len(g) for g in split] == [2, 1, 2, 1]
    assert all(len({t["rows"][0]["frame"] for t in g}) == 1 for g in split)
    assert sorted(id(t) for g in split for t in g) == sorted(id(t) for t in tasks)
    own = load_sweep(write_sweep(tmp_path, "crn.yaml", common_random_numbers=False))
    assert len(_bundles(_groups(own, tmp_path, [(0, 0), (1, 0)], None), workers=1)) == 2  # nothing shared


def _cfg(**over) -> SweepConfig:
    doc = {"base": "x.yaml", "parameters": {"a.x_deg": {"range": [0, 10], "count": 3},
                                            "b.y_m": {"values": [1, 2]}}, **over}
    return SweepConfig.model_validate(doc)


def test_grid_and_lhs_designs():
    g = plan_points(_cfg())
    assert len(g) == 6 and g[0] == {"a.x_deg": 0.0, "b.y_m": 1} and g[-1] == {"a.x_deg": 10.0, "b.y_m": 2}
    n = 8
    cfg = SweepConfig.model_validate({"base": "x.yaml", "design": "lhs", "points": n,
                                      "parameters": {"a.x_deg": {"range": [2, 90]}, "b.y_m": {"range": [0, 1]}}})
    pts = plan_points(cfg)
    assert len(pts) == n and pts == plan_points(cfg)  # deterministic
    for k, (lo, hi) in (("a.x_deg", (2, 90)), ("b.y_m", (0, 1))):
        strata = sorted(int((p[k] - lo) / (hi - lo) * n) for p in pts)
        assert strata == list(range(n)), (k, strata)  # one value in each stratum
    x = np.array([p["a.x_deg"] for p in pts])
    y = np.array([p["b.y_m"] for p in pts])
    assert not np.array_equal(np.argsort(x), np.argsort(y))  # the columns are permuted independently
    with pytest.raises(ValueError, match="points"):
        SweepConfig.model_validate({"base": "x", "design": "lhs", "parameters": {"a": {"range": [0, 1]}}})


@pytest.mark.parametrize("over, needle", [
    ({"parameters": {"illumination.sun_elev_deg": {"values": [10]}}}, "parameters.illumination.sun_elev_deg"),
    ({"parameters": {"illumination.sun_elevation_deg": {"values": [30, 120]}}},
     "parameters.illumination.sun_elevation_deg = 120"),
    ({"parameters": {}}, "parameters"),
    ({"parameters": {"illumination.sun_elevation_deg": {"values": []}}}, "parameters.illumination.sun_elevation_deg"),
    ({"parameters": {"seed": {"values": [1, 2]}}}, "parameters.seed"),
    ({"score": ["detection", "trackng"]}, "score"),  # tracking is a score now (issue 14); a typo is not
])
def test_bad_sweep_files_exit_2(tmp_path, capsys, over, needle):
    sw = write_sweep(tmp_path, **over)
    out = tmp_path / "out"
    assert main(["sweep", str(sw), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err
    assert not out.exists()


def test_foreign_results_folder_refused(done, tmp_path, capsys):
    sw, out = done
    other = write_sweep(tmp_path, "other.yaml", frames_per_point=1)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main(["sweep", str(other), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "another sweep" in err and "frames_per_point" in err, err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    assert main(["sweep", str(other), "-o", str(junk)]) == 2
    assert "holds no sweep results" in capsys.readouterr().err
    assert sorted(p.name for p in junk.iterdir()) == ["notes.txt"]


def test_ready_sweeps_validate():
    files = sorted((REPO / "configs" / "sweeps").glob("*.yaml"))
    names = {f.stem for f in files}
    assert {"sun_elevation", "image_noise", "viewing_angle", "motion_blur_translation", "motion_blur_rotation",
            "motion_blur_zoom", "position_knowledge", "execution_time"} <= names
    for f in files:
        sw = load_sweep(f)
        assert sw.points and all(len(fr) == sw.config.frames_per_point for fr in sw.frames), f
    sun = load_sweep(REPO / "configs" / "sweeps" / "sun_elevation.yaml")
    el = [p["illumination.sun_elevation_deg"] for p in sun.points]
    assert len(el) == 12 and el[0] == 2 and el[-1] == 90 and sun.config.frames_per_point == 20
    for kind in ("translation", "rotation", "zoom"):  # the blur itself is swept, in pixels
        mb = load_sweep(REPO / "configs" / "sweeps" / f"motion_blur_{kind}.yaml")
        assert [p[f"trajectory.images.blur.{kind}_blur_px"] for p in mb.points] == [0, 1, 2, 4, 8, 16]
        assert mb.config.frames_per_point == 10
    pk = load_sweep(REPO / "configs" / "sweeps" / "position_knowledge.yaml")
    assert {p["trajectory.motion.altitude_km"] for p in pk.points} == {50, 15, 10}
    assert math.isclose(pk.frames[0][0]["scenario"]["trajectory"]["motion"]["altitude_km"], 50)


def test_set_override_error_names_field(tmp_path):
    sw = write_sweep(tmp_path)
    with pytest.raises(ConfigError, match="frames_per_point"):
        load_sweep(sw, ["frames_per_point=0"])



def test_external_detector_through_detection_files(tmp_path, capsys):
    import lunarsim.datasets as lds
    from lunarsim.nav.detections import CraterDetections

    sw = write_sweep(tmp_path, frames_per_point=1)
    out = tmp_path / "out"
    dets = tmp_path / "mydet"
    assert main(["sweep", str(sw), "-o", str(out), "--set", f"detector={dets}"]) == 2  # no such folder
    assert "detector" in capsys.readouterr().err and not out.exists()
    assert main(["sweep", str(sw), "-o", str(out), "--frames-only"]) == 0
    listed = rows(out / "frames.csv")
    assert len(listed) == 2 and not (out / "results.csv").exists()
    for r in listed[:1]:  # "detect" perfectly: the labels themselves
        assert (out / r["image"]).is_file()
        lab = lds.open(out / "datasets" / r["dataset"])[0].labels
        (dets / r["dataset"]).mkdir(parents=True)
        CraterDetections.from_arrays(lab["u_px"], lab["v_px"], lab["a_px"], lab["b_px"]).write(dets / r["detections"])
    assert main(["sweep", str(sw), "-o", str(out), "--set", f"detector={dets}", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert listed[1]["dataset"] in err, err  # the second frame has no detections yet: named
    (dets / listed[1]["dataset"]).mkdir()  # and wrong ones for the second: every crater displaced
    lab = lds.open(out / "datasets" / listed[1]["dataset"])[0].labels
    CraterDetections.from_arrays(lab["u_px"] + 12, lab["v_px"], lab["a_px"], lab["b_px"]).write(
        dets / listed[1]["detections"])
    assert main(["sweep", str(sw), "-o", str(out), "--set", f"detector={dets}", "--no-figures"]) == 0
    rs = rows(out / "results.csv")
    assert float(rs[0]["detection_rate"]) == 1.0 and float(rs[0]["false_detection_rate"]) == 0.0
    assert float(rs[1]["false_detection_rate"]) > 0.5
    assert rs[0]["detect_time_s"] == ""  # an external detector's time is unknown
    # the rows are the external detector's: the baseline may not resume into them
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 2
    assert "detector" in capsys.readouterr().err
    sw = load_sweep(sw, ["parameters.illumination.sun_elevation_deg.values=[10, 20, 30]", "frames_per_point=1"])
    assert [p["illumination.sun_elevation_deg"] for p in sw.points] == [10, 20, 30]


def test_figure_curves_one_per_other_value_with_bootstrap_band():
    from lunarsim.nav.sweep_figures import axis_label, curves

    rng = np.random.default_rng(1)
    rows_ = []
    for alt in ("10", "50"):
        for err in ("10", "100", "1000"):
            for _ in range(6):
                tp = int(rng.integers(3, 10)) if alt == "10" else 1
                rows_.append({"e": err, "alt": alt, "tp": str(tp), "fn": "2", "fp": "1"})
    c = curves(rows_, "e", ["alt"], "detection_rate")
    assert sorted(c) == ["alt = 10", "alt = 50"]
    xs, est, lo, hi = c["alt = 10"]
    assert xs == ["10", "100", "1000"] and np.all(lo <= est) and np.all(est <= hi) and np.all(hi - lo > 0)
    xs, est, lo, hi = c["alt = 50"]
    assert np.allclose(est, 1 / 3) and np.allclose(lo, 1 / 3) and np.allclose(hi, 1 / 3)  # no spread, no band
    assert axis_label("nav.matching.pose_error_m") == "pose error [m]"
    assert axis_label("illumination.sun_elevation_deg") == "sun elevation [deg]"
