"""``lunarsim score --match`` on a tiny dataset from the real producer (render -> labels -> poses).

The detections are the frame's visible labels (perfect detector, written as external
detection files), so the test isolates the matching wiring: true pose from the frame record,
perturbation (100 m / 1 deg), catalog in the patch site frame, identification and fix scoring.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from lunarsim.cli import main
from lunarsim.config import load_scenario
from lunarsim.datasets import open as open_dataset
from lunarsim.datasets.demo import DEMO_SCENARIO
from lunarsim.datasets.writer import generate
from lunarsim.nav.detections import CraterDetections
from lunarsim.nav.evaluate import frame_truth, perturb_pose, score_dataset

TINY = [
    "camera.width_px=160", "camera.height_px=160", "render.spp=1", "trajectory.images.count=2",
    "output.layers=[radiance]", "output.patches.max_cells=257", "terrain.craters.d_min_m=20",
    "trajectory.sensors.imu.rate_hz=100",
]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("navmatch")
    generate(load_scenario(DEMO_SCENARIO, TINY), root / "ds", workers=1, progress=False)
    ds = open_dataset(root / "ds")
    det_dir = root / "dets"
    det_dir.mkdir()
    for k in range(len(ds)):
        fr = ds[k]
        lab = fr.labels
        vis = np.asarray(lab["visible"]).astype(bool) & (np.asarray(lab["diameter_px"]) >= 6)
        t = {c: np.asarray(lab[c], dtype=np.float64)[vis] for c in ("u_px", "v_px", "a_px", "b_px", "angle_rad")}
        CraterDetections(**t, confidence=np.ones(int(vis.sum()))).to_json(det_dir / f"{fr.index:06d}.json", frame=str(fr.index))
    return root / "ds", det_dir


def test_perturbation_has_the_requested_size(tiny_dataset):
    ds = open_dataset(tiny_dataset[0])
    _, truth = frame_truth(ds[0].record)
    pred = perturb_pose(truth, np.random.default_rng(1), 100.0, 1.0)
    assert np.linalg.norm(pred.position_site - truth.position_site) == pytest.approx(100.0)
    ang = np.degrees((truth.site_from_cam.inv() * pred.site_from_cam).magnitude())
    assert ang == pytest.approx(1.0)


def test_matching_on_dataset_recovers_position(tiny_dataset):
    ds_path, det_dir = tiny_dataset
    ds = open_dataset(ds_path)
    res = score_dataset(ds_path, detector=str(det_dir), match=True, pose_error_m=100.0, attitude_error_deg=1.0)
    s = res["identification"]["summary"]
    assert s["identified"] >= 6, s
    assert s["matching_rate"] >= 0.8 and s["false_match_rate"] <= 0.05, s
    gp = max(float(ds[k].record["ground_pixel_m"]) for k in range(len(ds)))
    # perfect centres: the fix is good to about a ground pixel (100 m prior error)
    assert s["fixes"] == len(ds) and s["position_error_m_p90"] < 3.0 * gp, (s, gp)
    # deterministic (rng stage nav.match per frame)
    again = score_dataset(ds_path, detector=str(det_dir), match=True)
    assert again["identification"]["summary"]["position_error_m_median"] == s["position_error_m_median"]


def test_score_cli_match_options(tiny_dataset, tmp_path, capsys):
    ds_path, det_dir = tiny_dataset
    out = tmp_path / "res"
    assert main(["score", str(ds_path), "--detector", str(det_dir), "-o", str(out), "--no-plots",
                 "--pose-error-m", "50", "--attitude-error-deg", "0.5"]) == 0
    doc = json.loads((out / "summary.json").read_text())
    assert doc["matching"] == {"pose_error_m": 50.0, "attitude_error_deg": 0.5}
    assert "position_error_m_median" in capsys.readouterr().out
    assert main(["score", str(ds_path), "-o", str(out), "--pose-error-m", "-1"]) == 2
