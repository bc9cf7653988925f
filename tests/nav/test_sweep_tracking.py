"""``score: [..., tracking]`` in a sweep: image sequences per frame, the baseline KLT tracker and
external tracks scored against the range layer, pooled figures, and the keys of sweeps
without tracking."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
import sweep_producer  # noqa: E402, F401

from lunarsim.cli import main  # noqa: E402
from lunarsim.nav.sweep import dataset_key, load_sweep  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SIZE = 96


def write_sweep(tmp: Path, name: str = "t.yaml", **over) -> Path:
    doc = {"base": str(REPO / "configs" / "demo.yaml"), "set": [f"camera.width_px={SIZE}", f"camera.height_px={SIZE}"],
           "parameters": {"camera.sensor.read_noise_e": {"values": [0, 150]}},
           "frames_per_point": 2, "start_s": [700, 720], "producer": "sweep_producer:SweepTrackProducer",
           "score": ["detection", "tracking"], "track_images": 3, "seed": 3, **over}
    p = tmp / name
    p.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return p


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep_track")
    sw = write_sweep(tmp)
    out = tmp / "out"
    assert main(["sweep", str(sw), "-o", str(out)]) == 0
    return sw, out


def test_tracking_rows_points_and_figure(tracked):
    import lunarsim.datasets as lds

    sw, out = tracked
    rs = rows(out / "results.csv")
    assert len(rs) == 4
    for r in rs:
        ds = lds.open(out / "datasets" / r["dataset"])
        assert len(ds) == 3  # a sequence of track_images images at the frame rate (1 Hz)
        assert [float(ds[k].record["t_s"]) for k in range(3)] == pytest.approx(float(r["start_s"]) + np.arange(3))
        assert int(r["track_images"]) == 3 and int(r["track_n_tracks"]) >= 4
        assert "track_alive_after_2" in r and "track_alive_after_5" not in r  # n < 3 images only
        assert float(r["track_ms_per_frame"]) > 0
        # detection is scored on the first image of the sequence
        assert int(r["n_labels"]) > 0 and float(r["detection_rate"]) == pytest.approx(
            int(r["tp"]) / (int(r["tp"]) + int(r["fn"])))
    quiet = [r for r in rs if float(r["camera.sensor.read_noise_e"]) == 0]
    noisy = [r for r in rs if float(r["camera.sensor.read_noise_e"]) == 150]
    for r in quiet:  # a pure 2 px/frame translation of a textured plane, 1 % noise
        assert float(r["track_rms_px"]) < 0.3 and float(r["track_alive_after_1"]) > 0.8
        assert float(r["track_frac_over_1px"]) < 0.1
    assert min(float(r["track_rms_px"]) for r in noisy) > max(float(r["track_rms_px"]) for r in quiet)
    pts = rows(out / "points.csv")
    assert [(p["point"], p["detector"]) for p in pts] == [("0", "baseline"), ("1", "baseline")]
    for p, mine in ((pts[0], quiet), (pts[1], noisy)):
        n = np.array([float(r["track_n_scored"]) for r in mine])
        rms = np.array([float(r["track_rms_px"]) for r in mine])
        assert float(p["track_rms_px"]) == pytest.approx(math.sqrt(np.sum(n * rms**2) / n.sum()))
        nt = np.array([float(r["track_n_tracks_scored"]) for r in mine])
        fr = np.array([float(r["track_frac_over_1px"]) for r in mine])
        assert float(p["track_frac_over_1px"]) == pytest.approx(np.sum(nt * fr) / nt.sum())
    for ext in ("png", "pdf"):
        assert (out / "figures" / f"f_tracking.{ext}").stat().st_size > 1000
    listed = rows(out / "frames.csv")
    assert listed[0]["images"] == "3" and listed[0]["tracks"] == f"{listed[0]['dataset']}/tracks.csv"


def _truth_tracks(ds_dir: Path, offset_px: float) -> str:
    """Exact tracks of a grid of points (the producer's known motion), moved by ``offset_px``
    in u after the first frame."""
    import lunarsim.datasets as lds

    ds = lds.open(ds_dir)
    lines = ["frame,t_s,track_id,u_px,v_px"]
    grid = [(u, v) for u in (30.0, 50.5, 70.25) for v in (20.0, 48.0, 75.5)]
    for k in range(len(ds)):
        t = float(ds[k].record["t_s"])
        shift = sweep_producer.SweepTrackProducer.SHIFT_PX_PER_S * (t - float(ds[0].record["t_s"]))
        for j, (u, v) in enumerate(grid):
            lines.append(f"{k},{t!r},{j},{u - shift + (offset_px if k else 0.0)!r},{v!r}")
    return "\n".join(lines) + "\n"


def test_external_tracks_scored_against_the_truth(tmp_path, capsys):
    sw = write_sweep(tmp_path, frames_per_point=1)
    out = tmp_path / "out"
    tracks = tmp_path / "mytracks"
    assert main(["sweep", str(sw), "-o", str(out), "--frames-only"]) == 0
    listed = rows(out / "frames.csv")
    assert main(["sweep", str(sw), "-o", str(out), "--set", f"tracker={tracks}", "--no-figures"]) == 2
    assert "tracker" in capsys.readouterr().err  # no such folder
    for r, off in zip(listed, (0.0, 0.5), strict=True):
        (tracks / r["dataset"]).mkdir(parents=True)
        (tracks / r["tracks"]).write_text(_truth_tracks(out / "datasets" / r["dataset"], off))
    assert main(["sweep", str(sw), "-o", str(out), "--set", f"tracker={tracks}", "--no-figures"]) == 0
    rs = rows(out / "results.csv")
    assert int(rs[0]["track_n_tracks"]) == 9 and float(rs[0]["track_rms_px"]) == pytest.approx(0.0, abs=1e-3)  # float32 range layer
    assert float(rs[1]["track_rms_px"]) == pytest.approx(0.5, abs=1e-3)
    assert float(rs[1]["track_frac_over_1px"]) == 0.0 and float(rs[1]["track_alive_after_2"]) == 1.0
    assert rs[0]["track_ms_per_frame"] == ""  # an external tracker's time is unknown
    # rows scored with these tracks: the baseline tracker may not resume into them
    assert main(["sweep", str(sw), "-o", str(out), "--no-figures"]) == 2
    assert "tracker" in capsys.readouterr().err


def test_sweeps_without_tracking_keep_their_datasets_and_hash(tmp_path):
    plain = load_sweep(write_sweep(tmp_path, "a.yaml", score=["detection"]))
    same = load_sweep(write_sweep(tmp_path, "b.yaml", score=["detection"], track_images=7))
    assert plain.doc()["sha256"] == same.doc()["sha256"]  # track_images unused without tracking
    assert "track_images" not in plain.doc()["sweep"] and "tracker" not in plain.doc()["sweep"]
    keys = [dataset_key(fr["scenario"], plain.config.producer) for row in plain.frames for fr in row]
    assert keys == [dataset_key(fr["scenario"], same.config.producer) for row in same.frames for fr in row]
    assert all(fr["scenario"]["trajectory"]["images"]["count"] == 1 for row in plain.frames for fr in row)
    tr = load_sweep(write_sweep(tmp_path, "c.yaml"))
    assert all(fr["scenario"]["trajectory"]["images"]["count"] == 3 for row in tr.frames for fr in row)
    assert not set(keys) & {dataset_key(fr["scenario"], tr.config.producer) for row in tr.frames for fr in row}


@pytest.mark.parametrize("over, needle", [({"track_images": 1}, "track_images"),
                                          ({"score": ["tracking"], "tracker": 3}, "tracker")])
def test_bad_tracking_settings_exit_2(tmp_path, capsys, over, needle):
    sw = write_sweep(tmp_path, **over)
    assert main(["sweep", str(sw), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()
