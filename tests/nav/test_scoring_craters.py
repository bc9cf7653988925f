"""Scoring: exact counts on hand-made cases, don't-care labels, order invariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lunarsim.errors import InputError
from lunarsim.nav.config import MatchThresholds, NavConfig
from lunarsim.nav.detections import CraterDetections
from lunarsim.nav.identification import score_identification, summarise_identification
from lunarsim.nav.scoring import CraterLabels, assign, score_frame, summarise


def labels(u, v, r, **extra):
    u, v, r = (np.asarray(x, float) for x in (u, v, r))
    t = {"crater_id": np.arange(u.size) + 100, "u_px": u, "v_px": v, "a_px": r, "b_px": r,
         "diameter_px": 2 * r, "visible": np.ones(u.size, bool)}
    t.update(extra)
    return t


def dets(u, v, r, **kw):
    return CraterDetections.from_arrays(u, v, r, r, **kw)


LAB = labels([50, 150, 250], [50, 60, 70], [10, 20, 15])


def test_perfect_detections():
    s = score_frame(dets(LAB["u_px"], LAB["v_px"], LAB["a_px"]), LAB)
    assert (s.tp, s.fp, s.fn, s.ignored) == (3, 0, 0, 0)
    r = s.rates()
    assert r["detection_rate"] == 1.0 and r["false_detection_rate"] == 0.0
    assert r["precision"] == r["recall"] == r["f1"] == r["quality"] == 1.0
    assert np.all(s.centre_err_px == 0) and np.all(s.radius_err_px == 0)


def test_shift_beyond_strict_within_lenient():
    # d = 8 px on r = 10: d^2 / r^2 = 0.64 > 0.5 (strict) but < 1.8 (lenient)
    lab = labels([50], [50], [10])
    d = dets([58], [50], [10])
    s = score_frame(d, lab, setting="strict")
    assert (s.tp, s.fp, s.fn) == (0, 1, 1)
    s = score_frame(d, lab, setting="lenient")
    assert (s.tp, s.fp, s.fn) == (1, 0, 0)
    assert s.centre_err_px[0] == pytest.approx(8.0)


def test_radius_test_uses_r_min_and_strict_inequality():
    lab = labels([50], [50], [10])
    # r = 12.4: |dr| / r_min = 0.24 < 0.25 -> match; r = 13: 0.3 -> no match (strict)
    assert score_frame(dets([50], [50], [12.4]), lab).tp == 1
    assert score_frame(dets([50], [50], [13.0]), lab).tp == 0
    # smaller detection: r_min is the detection's; r = 8: 2/8 = 0.25, not < 0.25
    assert score_frame(dets([50], [50], [8.0]), lab).tp == 0
    assert score_frame(dets([50], [50], [8.1]), lab).tp == 1
    # lenient radius 1.0: r = 5 -> 5/5 = 1.0 fails, 5.1 passes
    assert score_frame(dets([50], [50], [5.0]), lab, setting="lenient").tp == 0
    assert score_frame(dets([50], [50], [5.1]), lab, setting="lenient").tp == 1


def test_radius_is_geometric_mean_of_axes():
    lab = labels([50], [50], [10])
    # a = 16, b = 6.25: sqrt(ab) = 10 -> exact radius, although (a+b)/2 = 11.1
    s = score_frame(CraterDetections.from_arrays([50], [50], [16.0], [6.25]), lab)
    assert s.tp == 1 and s.radius_err_px[0] == pytest.approx(0.0)


def test_duplicated_missing_extra_by_hand():
    # labels: A(50,50,r10), B(150,60,r20), C(250,70,r15)
    # detections: two on A (one exact, one 1 px off), none on B, one on C 3 px off,
    # one far from everything.
    d = dets([50, 51, 253, 400], [50, 50, 70, 400], [10, 10, 15, 8])
    s = score_frame(d, LAB)
    assert (s.tp, s.fp, s.fn, s.ignored) == (2, 2, 1, 0)
    r = s.rates()
    assert r["detection_rate"] == pytest.approx(2 / 3)
    assert r["false_detection_rate"] == pytest.approx(2 / 4)
    assert r["quality"] == pytest.approx(2 / 5)
    assert r["f1"] == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    # the exact detection wins A (minimum cost), the 1-px duplicate is the FP
    np.testing.assert_array_equal(s.det_status, [1, 0, 1, 0])
    np.testing.assert_array_equal(s.det_label, [0, -1, 2, -1])
    assert s.duplicates == 1 and s.det_duplicate.tolist() == [False, True, False, False]
    np.testing.assert_allclose(np.sort(s.centre_err_px), [0.0, 3.0])


def test_hungarian_maximises_matches_where_greedy_would_not():
    # strict, r = 10 (match if d < 7.07): det 0 (x=2) is closest to label 0 (x=0) but also
    # matches label 1 (x=6); det 1 (x=-5) matches only label 0. Greedy by distance would
    # take (det 0, label 0) and leave det 1 unmatched.
    lab = labels([0, 6], [0, 0], [10, 10])
    s = score_frame(dets([2.0, -5.0], [0, 0], [10, 10]), lab, setting="strict")
    assert (s.tp, s.fp, s.fn) == (2, 0, 0)
    np.testing.assert_array_equal(s.det_label, [1, 0])
    di, li = assign(np.array([2.0, -5.0]), np.zeros(2), np.full(2, 10.0), np.array([0.0, 6.0]),
                    np.zeros(2), np.full(2, 10.0), MatchThresholds(centre_t=0.5, radius_t=0.25))
    assert sorted(zip(di.tolist(), li.tolist(), strict=True)) == [(0, 1), (1, 0)]


def test_dont_care_labels():
    lab = labels([50, 150, 250, 350], [50, 50, 50, 50], [10, 20, 4, 10],
                 visible=np.array([True, False, True, True]))
    # label 1 invisible, label 2 below min diameter (8 px < 10 px): both don't care
    d = dets([50, 150, 150.5, 250, 500], [50, 50, 50, 50, 50], [10, 20, 20, 4, 10])
    s = score_frame(d, lab, config=NavConfig())
    assert s.n_dont_care == 2
    # one detection per don't-care label is ignored; the second one on label 1 is a duplicate
    # (issue 11 item 5: it used to be ignored as well, so duplicates on don't-cares were free)
    assert (s.tp, s.fp, s.fn, s.ignored, s.duplicates) == (1, 2, 1, 2, 1)
    np.testing.assert_array_equal(s.det_status, [1, -1, 0, -1, 0])
    np.testing.assert_array_equal(s.det_duplicate, [False, False, True, False, False])
    assert s.tp + s.fp + s.ignored == len(d)
    # nothing detected: don't-care labels are not misses
    s = score_frame(CraterDetections.empty(), lab)
    assert (s.tp, s.fp, s.fn) == (0, 0, 2)
    # min diameter is configurable
    s = score_frame(CraterDetections.empty(), lab, config=NavConfig(min_diameter_px=5.0))
    assert s.fn == 3


def test_care_label_preferred_over_dont_care():
    lab = labels([50, 52], [50, 50], [10, 10], visible=np.array([False, True]))
    s = score_frame(dets([50], [50], [10]), lab)
    assert (s.tp, s.fp, s.fn, s.ignored) == (1, 0, 0, 0)


def test_identification_rates_and_position_error():
    d = dets([50, 150, 250, 400], [50, 60, 70, 400], [10, 20, 15, 8],
             catalog_id=[100, 999, -1, 7])
    s = score_identification(d, LAB, position_fix_m=[3.0, 4.0, 0.0], true_position_m=[0, 0, 0])
    # 100 on label 100: correct; 999 on label 101: wrong; 7 on nothing, not a label: unverifiable
    assert (s.identified, s.correct, s.wrong, s.unverifiable) == (3, 1, 1, 1)
    row = s.row()
    assert row["matching_rate"] == pytest.approx(1 / 4)
    assert row["false_match_rate"] == pytest.approx(1 / 3) and row["false_match_rate_max"] == pytest.approx(2 / 3)
    assert row["position_error_m"] == pytest.approx(5.0)
    assert score_frame(d, LAB, time_s=0.02).row()["time_s"] == 0.02


def test_summary_pools_frames_and_breaks_down_by_size():
    s1 = score_frame(dets([50, 150], [50, 60], [10, 20]), LAB, frame="0")  # 2 TP, 1 FN (r 15)
    s2 = score_frame(dets([50, 400], [50, 400], [10, 6]), LAB, frame="1")  # 1 TP, 1 FP, 2 FN
    out = summarise([s1, s2])
    assert (out["tp"], out["fp"], out["fn"]) == (3, 1, 3)
    assert out["detection_rate"] == pytest.approx(0.5)
    bins = {(b["bin_lo"], b["bin_hi"]): b for b in out["by_diameter_px"]}
    assert bins[(20.0, 30.0)]["n_labels"] == 2 and bins[(20.0, 30.0)]["tp"] == 2  # r = 10
    assert bins[(30.0, 50.0)]["n_labels"] == 4 and bins[(30.0, 50.0)]["tp"] == 1  # r 15, 20
    assert bins[(10.0, 15.0)]["fp"] == 1 and bins[(10.0, 15.0)]["false_detection_rate"] == 1.0


def test_empty_ratios_are_nan():
    s = score_frame(CraterDetections.empty(), labels([], [], []))
    assert math.isnan(s.rates()["detection_rate"]) and math.isnan(s.rates()["false_detection_rate"])


def test_labels_validation():
    with pytest.raises(InputError, match="u_px"):
        CraterLabels.from_table({"v_px": [1.0], "diameter_px": [3.0]})
    with pytest.raises(InputError, match="diameter_px"):
        CraterLabels.from_table({"u_px": [1.0], "v_px": [1.0]})
    with pytest.raises(InputError, match="setting"):
        score_frame(CraterDetections.empty(), LAB, setting="medium")


def test_labels_from_csv(tmp_path):
    p = tmp_path / "labels.csv"
    p.write_text("crater_id,u_px,v_px,a_px,b_px,diameter_px,visible\n"
                 "5,50,50,10,10,20,True\n6,150,60,20,20,40,False\n")
    lab = CraterLabels.from_csv(p)
    assert len(lab) == 2 and lab["visible"].tolist() == [True, False]
    s = score_frame(dets([50], [50], [10]), lab)
    assert (s.tp, s.fn, s.n_dont_care) == (1, 0, 1)


@st.composite
def scenes(draw):
    n = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    lu, lv = rng.uniform(0, 200, n), rng.uniform(0, 200, n)
    lr = rng.uniform(3, 20, n)
    m = draw(st.integers(0, 15))
    pick = rng.integers(0, n, m)
    du = lu[pick] + rng.normal(0, 3, m)
    dv = lv[pick] + rng.normal(0, 3, m)
    dr = lr[pick] * rng.uniform(0.7, 1.4, m)
    vis = rng.random(n) > 0.2
    perm_d, perm_l = rng.permutation(m), rng.permutation(n)
    return labels(lu, lv, lr, visible=vis), dets(du, dv, dr), perm_d, perm_l


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_order_invariance(scene):
    lab, d, perm_d, perm_l = scene
    s0 = score_frame(d, lab, setting="lenient")
    lab_p = {k: np.asarray(v)[perm_l] for k, v in lab.items()}
    s1 = score_frame(d.subset(perm_d), lab_p, setting="lenient")
    assert (s0.tp, s0.fp, s0.fn, s0.ignored) == (s1.tp, s1.fp, s1.fn, s1.ignored)
    np.testing.assert_array_equal(s0.centre_err_px, s1.centre_err_px)
    np.testing.assert_array_equal(s0.radius_err_px, s1.radius_err_px)
    np.testing.assert_array_equal(s0.det_status[perm_d], s1.det_status)
    # the matched label of each detection is the same crater
    cid0 = np.where(s0.det_label >= 0, lab["crater_id"][np.maximum(s0.det_label, 0)], -1)[perm_d]
    cid1 = np.where(s1.det_label >= 0, lab_p["crater_id"][np.maximum(s1.det_label, 0)], -1)
    np.testing.assert_array_equal(cid0, cid1)
    assert s0.tp + s0.fp + s0.ignored == len(d)
    assert s0.tp + s0.fn == int(lab["visible"][lab["diameter_px"] >= 10].sum())


@pytest.mark.parametrize("catalog_id", [-1, 7])
def test_frame_without_labels_scores_every_detection_as_fp(catalog_id):
    # issue 11 item 2: zero labels and any detection raised IndexError in score_frame
    empty = labels([], [], [])
    s = score_frame(dets([50, 80], [50, 90], [10, 6], catalog_id=catalog_id), empty)
    assert (s.tp, s.fp, s.fn, s.ignored, s.n_labels) == (0, 2, 0, 0, 0)
    np.testing.assert_array_equal(s.det_label, [-1, -1])
    assert s.rates()["false_detection_rate"] == 1.0 and math.isnan(s.rates()["detection_rate"])
    out = summarise([s])
    assert out["fp"] == 2 and sum(b["fp"] for b in out["by_diameter_px"]) == 2
    i = score_identification(dets([50, 80], [50, 90], [10, 6], catalog_id=catalog_id), empty)
    assert (i.identified, i.unverifiable) == ((0, 0) if catalog_id < 0 else (2, 2))


def test_labels_from_csv_keep_int64_ids_exactly(tmp_path):
    # issue 11 item 5: ids were parsed as float64, so 4,213 distinct large ids collapsed to 43
    ids = (2**62 + 3 + np.arange(4213) * 5).astype(np.int64)
    p = tmp_path / "labels.csv"
    rows = [f"{i},{k % 100},{k // 100},5,5,10,1" for k, i in enumerate(ids.tolist())]
    p.write_text("crater_id,u_px,v_px,a_px,b_px,diameter_px,visible\n" + "\n".join(rows) + "\n")
    lab = CraterLabels.from_csv(p)
    assert lab["crater_id"].dtype == np.int64 and np.array_equal(lab["crater_id"], ids)
    assert np.unique(lab["crater_id"]).size == 4213
    # an identification of one of them is checked against the exact id
    d = dets([7.0], [3.0], [5.0], catalog_id=[int(ids[307])])
    assert score_frame(d, lab).tp == 1
    # ids that are not integers are an error naming the file, line and value
    p.write_text("crater_id,u_px,v_px,diameter_px\n5,1,1,10\n5.5,1,1,10\n")
    with pytest.raises(InputError, match=r"labels.csv, line 3: crater_id = '5.5'"):
        CraterLabels.from_csv(p)
    p.write_text(f"crater_id,u_px,v_px,diameter_px\n5,1,1,10\n{2**63},1,1,10\n")
    with pytest.raises(InputError, match=r"line 3: crater_id = '9223372036854775808'.*int64"):
        CraterLabels.from_csv(p)
    p.write_text("crater_id,u_px,v_px,diameter_px\n5,1,x,10\n")
    with pytest.raises(InputError, match=r"line 2: v_px = 'x'"):
        CraterLabels.from_csv(p)
    with pytest.raises(InputError, match=r"crater_id\[0\] = 1.5"):
        CraterLabels.from_table({"crater_id": [1.5], "u_px": [1.0], "v_px": [1.0], "diameter_px": [3.0]})


def test_size_breakdown_counts_every_detection_and_label():
    # issue 11 item 5: the first size bin started at 10 px, so smaller detections were dropped
    lab = labels([50, 150, 250], [50, 60, 70], [3, 20, 15])  # label 0: 6 px, don't care
    d = dets([50, 150, 400, 300], [50, 60, 400, 300], [3, 20, 3, 2])  # 6 px ignored, TP, 6 px FP, 4 px FP
    s = score_frame(d, lab)
    assert (s.tp, s.fp, s.ignored) == (1, 2, 1)
    out = summarise([s])
    bins = out["by_diameter_px"]
    assert sum(b["n_detections"] for b in bins) == s.tp + s.fp
    assert sum(b["fp"] for b in bins) == s.fp
    assert sum(b["n_labels"] for b in bins) == s.tp + s.fn
    assert bins[0]["bin_lo"] == 0.0 and bins[0]["fp"] == 2
    # edges that leave values out are extended with open bins (bin_hi None: no upper limit)
    cfg = NavConfig.model_validate({"scoring": {"size_bins_px": [10.0, 30.0]}})
    bins = summarise([s], cfg)["by_diameter_px"]
    assert [(b["bin_lo"], b["bin_hi"]) for b in bins] == [(0.0, 10.0), (10.0, 30.0), (30.0, math.inf)]
    assert sum(b["n_detections"] for b in bins) == s.tp + s.fp


def test_matching_rate_is_zero_when_nothing_is_identified():
    # issue 11 item 5: matching rate = correct ids / detections read NaN with no identification
    s = score_identification(dets(LAB["u_px"], LAB["v_px"], LAB["a_px"]), LAB)
    assert s.row()["matching_rate"] == 0.0 and math.isnan(s.row()["false_match_rate"])
    assert summarise_identification([s])["matching_rate"] == 0.0
    # no detections at all: no rate
    assert math.isnan(score_identification(CraterDetections.empty(), LAB).row()["matching_rate"])


def test_duplicates_on_dont_care_labels_are_false_positives_and_counted():
    # issue 11 item 5: any number of detections on a don't-care label was ignored
    lab = labels([100], [100], [20], visible=np.array([False]))
    d = dets([100, 101, 99, 100], [100, 100, 101, 300], [20, 20, 21, 20])
    s = score_frame(d, lab, setting="lenient")
    assert (s.tp, s.fp, s.fn, s.ignored, s.duplicates) == (0, 3, 0, 1, 2)
    out = summarise([s])
    assert out["duplicates"] == 2 and out["fp"] == 3 and s.row()["duplicates"] == 2


def test_scoring_rules_are_stated_with_the_thresholds_in_use():
    from lunarsim.nav.scoring import scoring_rules

    cfg = NavConfig.model_validate({"strict": {"centre_t": 0.4}, "min_diameter_px": 12})
    rules = scoring_rules(cfg)
    text = " ".join(rules.values())
    assert set(rules) >= {"match", "assignment", "dont_care", "duplicates"}
    assert "0.4" in text and "0.25" in text and "1.8" in text and "12" in text
    assert "don't care" in rules["dont_care"] and "false positive" in rules["duplicates"]
