"""Identification scoring (issue 11 item 3): against the crater the detection images, once per frame."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import nav_producer  # noqa: E402, F401

import lunarsim.datasets as lds  # noqa: E402
from lunarsim.cli import main  # noqa: E402
from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.nav.config import NavConfig  # noqa: E402
from lunarsim.nav.detections import CraterDetections  # noqa: E402
from lunarsim.nav.evaluate import score_dataset  # noqa: E402
from lunarsim.nav.identification import (  # noqa: E402
    CORRECT,
    NOT_IDENTIFIED,
    UNVERIFIABLE,
    WRONG,
    nees_mean_bounds,
    score_identification,
    summarise_identification,
)


def labels(u, v, r, ids=None, **extra):
    u, v, r = (np.asarray(x, float) for x in (u, v, r))
    t = {"crater_id": np.arange(u.size) + 100 if ids is None else np.asarray(ids), "u_px": u, "v_px": v,
         "a_px": r, "b_px": r, "diameter_px": 2 * r, "visible": np.ones(u.size, bool)}
    t.update(extra)
    return t


def dets(u, v, r, **kw):
    return CraterDetections.from_arrays(u, v, r, r, **kw)


def test_imprecise_but_correct_identification_is_correct():
    # d = 8 px on r = 10: fails the strict detection test (0.64 > 0.5), images the crater all the same.
    # Before: wrong at strict (false-match rate 1.0), correct at lenient (0.0).
    lab = labels([50, 200], [50, 50], [10, 12])
    s = score_identification(dets([58, 200], [50, 51], [10, 12], catalog_id=[100, 101]), lab)
    assert (s.identified, s.correct, s.wrong, s.unverifiable) == (2, 2, 0, 0)
    assert s.rates()["false_match_rate"] == 0.0 and s.rates()["matching_rate"] == 1.0


def test_identification_follows_the_imaged_crater_not_the_assignment():
    # labels A (x=0, id 100) and B (x=6, id 101), r = 10. Detection 0 at x=2 lies on A; the
    # one-to-one strict assignment gives it to B because detection 1 (x=-5) matches only A.
    lab = labels([0, 6], [0, 0], [10, 10])
    d = dets([2.0, -5.0], [0, 0], [10, 10], catalog_id=[100, 100])
    s = score_identification(d, lab)
    assert s.det_outcome.tolist() == [CORRECT, CORRECT] and s.det_imaged_label.tolist() == [0, 0]
    # identifying detection 0 as B is wrong, although the assignment paired them (before: correct)
    s = score_identification(dets([2.0, -5.0], [0, 0], [10, 10], catalog_id=[101, 100]), lab)
    assert s.det_outcome.tolist() == [WRONG, CORRECT]


def test_wrong_and_unverifiable():
    lab = labels([50, 150], [50, 50], [10, 10], visible=np.array([True, False]))
    d = dets([50, 150, 300, 300, 400], [50, 50, 300, 300, 400], [10, 10, 10, 10, 10],
             catalog_id=[101, 101, 100, 555, -1])
    s = score_identification(d, lab)
    # 0: on 100, named 101: wrong; 1: on the don't-care label 101: correct; 2: on nothing, named a
    # listed crater: wrong; 3: on nothing, named an unlisted crater: unverifiable; 4: not identified
    assert s.det_outcome.tolist() == [WRONG, CORRECT, WRONG, UNVERIFIABLE, NOT_IDENTIFIED]
    r = s.rates()
    assert (s.identified, s.correct, s.wrong, s.unverifiable) == (4, 1, 2, 1)
    assert r["matching_rate"] == pytest.approx(1 / 5) and r["false_match_rate"] == pytest.approx(2 / 4)
    assert r["false_match_rate_max"] == pytest.approx(3 / 4)
    # without crater ids in the labels nothing can be verified
    no_ids = {k: v for k, v in lab.items() if k != "crater_id"}
    s = score_identification(d, no_ids)
    assert (s.correct, s.wrong, s.unverifiable) == (0, 0, 4)


def test_gate_is_its_own_setting_and_nearest_wins():
    lab = labels([0, 30], [0, 0], [10, 10])
    d = dets([12.0], [0.0], [10.0], catalog_id=[100])  # d^2/r^2 = 1.44: inside 1.8, outside 1.0
    assert score_identification(d, lab).correct == 1
    tight = NavConfig.model_validate({"identification": {"centre_t": 1.0}})
    s = score_identification(d, lab, config=tight)
    assert s.wrong == 1 and s.det_imaged_label.tolist() == [-1]
    # changing the detection thresholds does not change identification
    strict = NavConfig.model_validate({"strict": {"centre_t": 0.1}, "lenient": {"centre_t": 0.2}})
    assert score_identification(d, lab, config=strict).correct == 1
    # between two labels the nearest (least cost) is the imaged one
    d2 = dets([17.0], [0.0], [10.0], catalog_id=[101])
    assert score_identification(d2, lab).correct == 1


def test_order_invariance_and_ties():
    rng = np.random.default_rng(3)
    n = 40
    u, v, r = rng.uniform(0, 300, n), rng.uniform(0, 300, n), rng.uniform(4, 20, n)
    lab = labels(u, v, r)
    lab["u_px"][1], lab["v_px"][1], lab["a_px"][1], lab["b_px"][1] = u[0], v[0], r[0], r[0]  # identical twin
    lab["diameter_px"] = 2 * lab["a_px"]
    pick = rng.integers(0, n, 60)
    d = dets(u[pick] + rng.normal(0, 3, 60), v[pick] + rng.normal(0, 3, 60), r[pick],
             catalog_id=np.where(rng.random(60) < 0.8, lab["crater_id"][pick], rng.integers(0, 200, 60)))
    s0 = score_identification(d, lab)
    pd, pl = rng.permutation(60), rng.permutation(n)
    s1 = score_identification(d.subset(pd), {k: np.asarray(x)[pl] for k, x in lab.items()})
    np.testing.assert_array_equal(s0.det_outcome[pd], s1.det_outcome)
    assert (s0.correct, s0.wrong, s0.unverifiable) == (s1.correct, s1.wrong, s1.unverifiable)


def test_summary_pools_frames_and_nees_bounds():
    lab = labels([50], [50], [10])
    a = score_identification(dets([50], [50], [10], catalog_id=[100]), lab, frame="0",
                             position_fix_m=[1.0, 0, 0], true_position_m=[0, 0, 0], covariance=np.eye(3),
                             fix_quality="good")
    b = score_identification(dets([50, 90], [50, 90], [10, 5], catalog_id=[100, 3]), lab, frame="1",
                             position_fix_m=[0, 4.0, 0], true_position_m=[0, 0, 0], covariance=np.eye(6),
                             fix_quality="weak")
    out = summarise_identification([a, b])
    assert (out["identified"], out["correct"], out["unverifiable"], out["n_detections"]) == (3, 2, 1, 3)
    assert out["fixes"] == 2 and out["weak_fixes"] == 1 and out["good_fixes"] == 1
    assert out["nees_mean"] == pytest.approx((1 + 16) / 2) and out["within_3sigma"] == 0.5
    assert out["good_nees_mean"] == pytest.approx(1.0)
    assert nees_mean_bounds(50) == pytest.approx((2.36, 3.72), abs=0.01)  # REFERENCE.md
    assert out["gate"] == {"centre_t": 1.8, "radius_t": 1.0}
    assert math.isnan(summarise_identification([])["false_match_rate"])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("navid") / "ds"
    lds.generate(load_scenario(None, ["seed=5"]), d, producer="nav_producer:NavSynthProducer",
                 workers=1, progress=False, fsync=False)
    return d


def test_score_reports_identification_once_for_both_settings(dataset, tmp_path, capsys):
    # correct ids on detections 0.8 r off centre: before, the false-match rate was 1.0 strict, 0.0 lenient
    ds = lds.open(dataset)
    ext = tmp_path / "dets"
    ext.mkdir()
    n = 0
    for f in ds:
        lab = f.labels
        r = np.sqrt(lab["a_px"] * lab["b_px"])
        n += len(r)
        CraterDetections.from_arrays(lab["u_px"] + 0.8 * r, lab["v_px"], lab["a_px"], lab["b_px"],
                                     catalog_id=lab["crater_id"]).write(ext / f"{f.index:06d}.json")
    res = score_dataset(dataset, detector=str(ext))
    assert res["summary"]["strict"]["tp"] == 0 and res["summary"]["lenient"]["tp"] == n
    assert "false_match_rate" not in res["summary"]["strict"]
    ident = res["identification"]["summary"]
    assert (ident["identified"], ident["correct"], ident["wrong"]) == (n, n, 0)
    assert ident["false_match_rate"] == 0.0 and ident["matching_rate"] == 1.0
    out = tmp_path / "r"
    assert main(["score", str(dataset), "--detector", str(ext), "-o", str(out), "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "identification (gate centre_t 1.8" in text and "false_match_rate" in text
    doc = json.loads((out / "summary.json").read_text())
    assert doc["identification"]["correct"] == n and "identification" in doc["rules"]
    rows = (out / "identification.csv").read_text().splitlines()
    assert len(rows) == len(ds) + 1 and rows[0].startswith("frame,n_detections,identified,correct,wrong,unverifiable")
