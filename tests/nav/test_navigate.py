"""lunarsim navigate: closed loop on a small rendered descent (detection, matching from the
filter's own prediction, EKF with IMU / star tracker / altimeter from the dataset tables)."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from lunarsim.cli import main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("nav_ds") / "ds"
    sets = ["camera.width_px=256", "camera.height_px=256", "render.spp=1", "trajectory.images.count=6",
            "trajectory.images.frame_rate_hz=1.0", "output.layers=[range]"]
    rc = main(["generate", str(ROOT / "configs" / "demo.yaml"), "-o", str(out), *[a for s in sets for a in ("--set", s)]])
    assert rc == 0
    return out


def _rows(p: Path) -> list[dict[str, str]]:
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


def test_closed_loop_loose_fixes_bring_the_filter_from_its_prior_to_metres(dataset, tmp_path):
    out = tmp_path / "nav"
    rc = main(["navigate", str(dataset), "-o", str(out), "--sensors", "crater,star_tracker,altimeter",
               "--set", "nav.filter.crater_mode=loose", "--no-plots"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    frames = _rows(out / "frames.csv")
    assert len(frames) == 6
    assert sum(f["fix"] == "good" for f in frames) >= 3
    series = _rows(out / "series.csv")
    e0 = np.linalg.norm([float(series[0][f"position_error_{a}_m"]) for a in "enu"])
    # the prior is 100 m per axis (nav.matching.pose_error_m); crater fixes bring it to metres
    assert e0 > 20.0
    assert s["final_position_error_m"] < 10.0
    assert s["updates"]["crater"]["accepted"] >= 3
    assert s["updates"]["star_tracker"]["accepted"] > 0 and s["updates"]["altimeter"]["accepted"] > 0
    # consistency over the run: the position error stays inside the filter's 3-sigma most of the time
    inside = [all(abs(float(r[f"position_error_{a}_m"])) <= 3 * float(r[f"position_sigma_{a}_m"]) for a in "enu")
              for r in series]
    assert np.mean(inside) > 0.8
    tum = np.loadtxt(out / "trajectory_pf.tum")
    assert tum.shape[1] == 8 and np.all(np.diff(tum[:, 0]) > 0)
    assert np.allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-6)


def test_bad_inputs_exit_2_and_leave_folders_alone(dataset, tmp_path, capsys):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    assert main(["navigate", str(dataset), "-o", str(foreign)]) == 2
    assert "notes.txt" in capsys.readouterr().err
    assert (foreign / "notes.txt").read_text() == "keep" and len(list(foreign.iterdir())) == 1
    assert main(["navigate", str(dataset), "-o", str(tmp_path / "o"), "--sensors", "crater,lidar"]) == 2
    assert "lidar" in capsys.readouterr().err
    assert main(["navigate", str(dataset), "-o", str(tmp_path / "o"), "--latency-s", "-1"]) == 2
    # a dataset without its IMU table
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    m = json.loads((broken / "manifest.json").read_text())
    del m["tables"]["imu"]
    (broken / "manifest.json").write_text(json.dumps(m))
    assert main(["navigate", str(broken), "-o", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "tables/imu" in err and "Traceback" not in err
    assert not (tmp_path / "o2").exists()


def test_latency_applies_image_updates_at_their_capture_time(dataset, tmp_path):
    out = tmp_path / "nav"
    rc = main(["navigate", str(dataset), "-o", str(out), "--sensors", "crater,star_tracker,altimeter",
               "--set", "nav.filter.crater_mode=loose", "--latency-s", "0.4", "--no-plots"])
    assert rc == 0
    ups = [u for u in _rows(out / "updates.csv") if u["kind"] == "crater"]
    assert ups and all(abs(float(u["t_available"]) - float(u["t"]) - 0.4) < 1e-9 for u in ups)
    assert sum(u["status"] == "accepted" for u in ups) >= 3
    assert json.loads((out / "summary.json").read_text())["final_position_error_m"] < 10.0
