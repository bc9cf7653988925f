"""Scoring crater detections against the per-frame crater labels (REFERENCE.md metrics).

Match test
----------
A detection and a label match when ``d^2 / r_min^2 < centre_t`` and
``|r1 - r2| / r_min < radius_t``, with ``d`` the distance between the ellipse centres (label
``u_px, v_px``: the rim-ellipse centre), ``r = sqrt(a b)`` the equivalent radius of each ellipse
(the label's ``diameter_px / 2``) and ``r_min = min(r1, r2)``. Defaults: ``NavConfig.strict``
(0.5 / 0.25) and ``NavConfig.lenient`` (DeepMoon's 1.8 / 1.0).

Assignment
----------
One-to-one, maximum number of matches, then minimum total cost ``(d^2/r_min^2)/centre_t +
(|dr|/r_min)/radius_t`` (Hungarian algorithm, :func:`scipy.optimize.linear_sum_assignment`
on a cost that is prohibitive where the test fails). Inputs are put in a canonical order
first (detections by (u, v, a, b, angle, confidence, catalog_id); labels by (crater_id, u, v)),
so every result is invariant to the order of the detections and of the labels.

"Don't care" labels
-------------------
A label is "don't care" when the truth says it cannot be expected: ``visible`` is False
(outside the image, rim_visible_fraction < 0.5, fully shadowed, occluded, below the
renderer's minimum size, or too shallow to be seen: depth_to_diameter below
``render.label_min_depth_to_diameter``, see :mod:`lunarsim.render.labels`) or ``diameter_px < min_diameter_px`` (``NavConfig.min_diameter_px``).
Detections are first assigned to the *cared-for* labels; the detections left over are then
assigned the same way (one-to-one) to the don't-care labels, and those are *ignored*: neither
TP nor FP. Don't-care labels are never FN. Hence TP + FP + ignored = detections and TP + FN =
cared-for labels.

Duplicates
----------
A detection still left over that passes the match test with some label - one already taken by
a TP or by an ignored detection - is a *duplicate*: it counts as FP and is also counted in
``duplicates``. So a second detection of a crater is penalised whether or not the crater is
cared for. (Before issue 11 every detection on a don't-care label was ignored; at the lenient
setting don't-care labels absorbed 18 % of random detections in the demo.) The rules, with
the thresholds in use, are written into the results (:func:`scoring_rules`).

Metrics
-------
detection rate = recall = TP / (TP + FN); false detection rate = FP / (TP + FP);
precision = TP / (TP + FP); F1 = 2 P R / (P + R); quality = TP / (TP + FP + FN). A ratio with
a zero denominator is NaN (JSON: null). Identifications (``catalog_id``) are scored apart, once
per frame and independently of the strict/lenient setting: :mod:`lunarsim.nav.identification`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from lunarsim.errors import InputError

from .config import MatchThresholds, NavConfig
from .detections import INT64_MAX, INT64_MIN, INT64_RANGE, CraterDetections, as_int64_ids

LABEL_COLUMNS = ("crater_id", "u_px", "v_px", "a_px", "b_px", "angle_rad", "diameter_px",
                 "rim_visible_fraction", "shadow_fraction", "incidence_deg", "range_m", "visible",
                 "depth_to_diameter")


# -- labels -------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CraterLabels:
    """The per-frame crater label table (columns of length L) as far as scoring needs it.

    Required: ``u_px, v_px`` and either ``a_px, b_px`` or ``diameter_px``. Optional (defaults):
    ``crater_id`` (0..L-1), ``diameter_px`` (2 sqrt(a b)), ``visible`` (True),
    ``incidence_deg``, ``rim_visible_fraction``, ``shadow_fraction``, ``range_m``,
    ``depth_to_diameter`` (NaN; label tables written before that column existed lack it).
    ``ids_given`` is False when the table had no ``crater_id`` (identifications cannot be
    checked against it).
    """

    columns: dict[str, np.ndarray]
    ids_given: bool = True

    @classmethod
    def from_table(cls, table: Mapping[str, Any], *, source: str = "labels") -> CraterLabels:
        """From any mapping of columns (dict of arrays, the dataset reader's table, CSV rows)."""
        def get(k):
            try:
                return np.asarray(table[k]).reshape(-1)
            except (KeyError, ValueError, IndexError):
                return None

        u, v = get("u_px"), get("v_px")
        if u is None or v is None:
            raise InputError(f"{source}: crater labels lack u_px / v_px: expected the label table columns {', '.join(LABEL_COLUMNS)}")
        n = u.size
        cols: dict[str, np.ndarray] = {"u_px": u.astype(np.float64), "v_px": v.astype(np.float64)}
        a, b, d = get("a_px"), get("b_px"), get("diameter_px")
        if a is None or b is None:
            if d is None:
                raise InputError(f"{source}: crater labels lack a_px/b_px and diameter_px: expected one of them")
            a = b = 0.5 * d.astype(np.float64)
        cols["a_px"], cols["b_px"] = a.astype(np.float64), b.astype(np.float64)
        cols["diameter_px"] = (2.0 * np.sqrt(cols["a_px"] * cols["b_px"]) if d is None else d.astype(np.float64))
        cid = get("crater_id")
        try:
            cols["crater_id"] = np.arange(n, dtype=np.int64) if cid is None else as_int64_ids(cid, "crater_id")
        except InputError as e:
            raise InputError(f"{source}: {e}") from None
        vis = get("visible")
        cols["visible"] = np.ones(n, bool) if vis is None else _as_bool(vis, source)
        for k in ("angle_rad", "incidence_deg", "rim_visible_fraction", "shadow_fraction", "range_m",
                  "depth_to_diameter"):
            c = get(k)
            cols[k] = np.full(n, np.nan) if c is None else c.astype(np.float64)
        for k, c in cols.items():
            if c.shape != (n,):
                raise InputError(f"{source}: column {k} has {c.size} values: expected {n}")
        for k in ("u_px", "v_px", "a_px", "b_px", "diameter_px"):
            bad = ~np.isfinite(cols[k])
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise InputError(f"{source}: row {i}: {k} = {cols[k][i]!r}: expected a finite number")
        return cls(cols, ids_given=cid is not None)

    @classmethod
    def from_csv(cls, path: str | Path) -> CraterLabels:
        """Read a label CSV (the dataset writer's per-frame table)."""
        path = Path(path)
        try:
            with path.open(newline="", encoding="utf-8") as f:
                reader = csv.DictReader(f)
                rows, lines = [], []
                for r in reader:
                    rows.append(r)
                    lines.append(reader.line_num)
        except OSError as e:
            raise InputError(f"{path}: cannot read crater labels: {e}") from None
        names = rows[0].keys() if rows else []
        table = {}
        for k in names:
            vals = [r[k] for r in rows]
            if k == "visible":
                table[k] = np.array([str(x).strip().lower() in ("1", "true", "yes") for x in vals])
            elif k == "crater_id":  # int64, exactly: float64 merges ids above 2**53
                table[k] = np.array([_csv_int(path, ln, k, x) for ln, x in zip(lines, vals, strict=True)], dtype=np.int64)
            elif k in LABEL_COLUMNS:
                table[k] = np.array([_csv_float(path, ln, k, x) for ln, x in zip(lines, vals, strict=True)])
            else:  # extra columns (c00.., u_center_px, ...) are kept when numeric
                try:
                    table[k] = np.array([float(x) for x in vals])
                except (TypeError, ValueError):
                    continue
        if not rows:
            table = {"u_px": np.zeros(0), "v_px": np.zeros(0), "diameter_px": np.zeros(0)}
        return cls.from_table(table, source=str(path))

    def __len__(self) -> int:
        return int(self.columns["u_px"].size)

    def __getitem__(self, k: str) -> np.ndarray:
        return self.columns[k]

    @property
    def radius_px(self) -> np.ndarray:
        return 0.5 * self.columns["diameter_px"]

    def care(self, min_diameter_px: float) -> np.ndarray:
        """(L,) bool: labels a detector is expected to find (the rest are "don't care")."""
        return self.columns["visible"] & (self.columns["diameter_px"] >= min_diameter_px)

    def canonical_order(self) -> np.ndarray:
        c = self.columns
        return np.lexsort((c["b_px"], c["a_px"], c["v_px"], c["u_px"], c["crater_id"]))


def _csv_int(path: Path, line: int, key: str, text) -> int:
    try:
        v = int(str(text).strip())
    except ValueError:
        raise InputError(f"{path}, line {line}: {key} = {text!r}: expected {INT64_RANGE}") from None
    if not INT64_MIN <= v <= INT64_MAX:
        raise InputError(f"{path}, line {line}: {key} = {text!r}: expected {INT64_RANGE}")
    return v


def _csv_float(path: Path, line: int, key: str, text) -> float:
    s = str(text).strip()
    if s == "":
        return math.nan
    try:
        return float(s)
    except ValueError:
        raise InputError(f"{path}, line {line}: {key} = {text!r}: expected a number") from None


def _as_bool(x: np.ndarray, source: str) -> np.ndarray:
    if x.dtype == bool:
        return x
    if x.dtype.kind in "iuf":
        return x.astype(np.float64) != 0
    return np.array([str(s).strip().lower() in ("1", "true", "yes") for s in x])


def as_labels(labels) -> CraterLabels:
    return labels if isinstance(labels, CraterLabels) else CraterLabels.from_table(labels)


# -- matching -----------------------------------------------------------------------------------


def match_cost(du, dv, r1, r2, thresholds: MatchThresholds):
    """Normalised cost and pass/fail of the match test (broadcasting arrays)."""
    rmin = np.minimum(r1, r2)
    dc = (du * du + dv * dv) / (rmin * rmin)
    dr = np.abs(r1 - r2) / rmin
    ok = (dc < thresholds.centre_t) & (dr < thresholds.radius_t)
    return dc / thresholds.centre_t + dr / thresholds.radius_t, ok


def assign(det_u, det_v, det_r, lab_u, lab_v, lab_r, thresholds: MatchThresholds):
    """One-to-one assignment passing the match test (max cardinality, then min cost).

    Returns
    -------
    di, li : (K,) int64
        Matched detection and label indices (in the order given).
    """
    nd, nl = det_u.size, lab_u.size
    if nd == 0 or nl == 0:
        z = np.zeros(0, np.int64)
        return z, z
    cost, ok = match_cost(det_u[:, None] - lab_u[None], det_v[:, None] - lab_v[None],
                          det_r[:, None], lab_r[None], thresholds)
    rows, cols = np.flatnonzero(ok.any(1)), np.flatnonzero(ok.any(0))
    if rows.size == 0:
        z = np.zeros(0, np.int64)
        return z, z
    sub_c, sub_ok = cost[np.ix_(rows, cols)], ok[np.ix_(rows, cols)]
    big = 4.0 * (min(rows.size, cols.size) + 1)  # > any sum of feasible costs (each < 2)
    r, c = linear_sum_assignment(np.where(sub_ok, sub_c, big))
    good = sub_ok[r, c]
    return rows[r[good]].astype(np.int64), cols[c[good]].astype(np.int64)


# -- per frame ------------------------------------------------------------------------------------

TP, FP, IGNORED = 1, 0, -1


@dataclass
class FrameScore:
    """Score of one frame at one threshold setting.

    Attributes
    ----------
    det_status : (N,) int8
        1 TP, 0 FP, -1 ignored (matched to a don't-care label), in the caller's order.
    det_label : (N,) int64
        Index of the matched label (TP or ignored), -1 for FP.
    det_duplicate : (N,) bool
        FP that passes the match test with a label already taken by another detection (a
        matched label or a don't-care label that already absorbed one); ``duplicates`` counts
        them.
    label_care : (L,) bool
        False for don't-care labels.
    label_found : (L,) bool
        Cared-for label matched by a TP, or don't-care label matched by an ignored detection.
    centre_err_px, radius_err_px : (TP,) float64
        Centre distance and |r_det - r_label| of the true positives [px].
    """

    frame: str
    setting: str
    tp: int
    fp: int
    fn: int
    ignored: int
    duplicates: int
    det_duplicate: np.ndarray
    n_detections: int
    n_labels: int
    n_dont_care: int
    det_status: np.ndarray
    det_label: np.ndarray
    label_care: np.ndarray
    label_found: np.ndarray
    centre_err_px: np.ndarray
    radius_err_px: np.ndarray
    det_diameter_px: np.ndarray
    labels: CraterLabels = field(repr=False)
    time_s: float = math.nan

    def rates(self) -> dict[str, float]:
        return rates(self.tp, self.fp, self.fn)

    def row(self) -> dict[str, Any]:
        """One tidy row (frame, setting, counts, rates, errors, detector time)."""
        r = {"frame": self.frame, "setting": self.setting, "n_detections": self.n_detections,
             "n_labels": self.n_labels, "n_dont_care": self.n_dont_care, "tp": self.tp, "fp": self.fp,
             "fn": self.fn, "ignored": self.ignored, "duplicates": self.duplicates}
        r.update(self.rates())
        r.update(_err_stats(self.centre_err_px, "centre_err_px"))
        r.update(_err_stats(self.radius_err_px, "radius_err_px"))
        r["time_s"] = self.time_s
        return r


def score_frame(detections: CraterDetections, labels, *, setting: str = "strict",
                thresholds: MatchThresholds | None = None, config: NavConfig | None = None,
                frame: str = "", time_s: float | None = None) -> FrameScore:
    """Score one frame's detections against its labels (see the module docstring).

    Parameters
    ----------
    detections : CraterDetections
        N detections (their ``catalog_id`` is scored by
        :func:`lunarsim.nav.identification.score_identification`, not here).
    labels : CraterLabels or mapping of columns
        The frame's label table.
    setting : {"strict", "lenient"}
        Which thresholds of ``config`` to use (ignored when ``thresholds`` is given).
    config : NavConfig, optional
        Thresholds and ``min_diameter_px``; default NavConfig().
    time_s : float, optional
        Execution time of the detector on this frame [s].
    """
    cfg = config if config is not None else NavConfig()
    if thresholds is None:
        if setting not in ("strict", "lenient"):
            raise InputError(f"setting = {setting!r}: expected 'strict' or 'lenient'")
        thresholds = getattr(cfg, setting)
    lab = as_labels(labels)
    dord, lord = detections.canonical_order(), lab.canonical_order()
    d = detections.subset(dord)
    du, dv, dr = d.u_px, d.v_px, d.radius_px
    lu, lv, lr = lab["u_px"][lord], lab["v_px"][lord], lab.radius_px[lord]
    care = lab.care(cfg.min_diameter_px)[lord]
    ci = np.flatnonzero(care)
    di, li = assign(du, dv, dr, lu[ci], lv[ci], lr[ci], thresholds)
    li = ci[li]
    status = np.zeros(len(d), np.int8)
    dlab = np.full(len(d), -1, np.int64)
    status[di], dlab[di] = TP, li
    found = np.zeros(len(lab), bool)
    found[li] = True
    # leftover detections on don't-care labels are ignored, one per label (same assignment)
    rest, dc = np.flatnonzero(status == FP), np.flatnonzero(~care)
    ri, dj = assign(du[rest], dv[rest], dr[rest], lu[dc], lv[dc], lr[dc], thresholds)
    status[rest[ri]], dlab[rest[ri]] = IGNORED, dc[dj]
    found[dc[dj]] = True
    # what is left and still matches a label (taken by another detection) is a duplicate: FP
    rest = np.flatnonzero(status == FP)
    dup = np.zeros(len(d), bool)
    if rest.size and len(lab):
        _, ok = match_cost(du[rest, None] - lu[None], dv[rest, None] - lv[None], dr[rest, None], lr[None], thresholds)
        dup[rest] = ok.any(1)
    cerr = np.hypot(du[di] - lu[li], dv[di] - lv[li])
    rerr = np.abs(dr[di] - lr[li])
    # back to the callers' order
    inv_d = np.empty_like(dord)
    inv_d[dord] = np.arange(dord.size)
    st_out, dl_out, dup_out = status[inv_d], np.full(len(d), -1, np.int64), dup[inv_d]
    hit_out = dlab[inv_d] >= 0
    dl_out[hit_out] = lord[dlab[inv_d][hit_out]]
    care_out = np.empty(len(lab), bool)
    care_out[lord] = care
    found_out = np.empty(len(lab), bool)
    found_out[lord] = found
    tp, fp = int((status == TP).sum()), int((status == FP).sum())
    return FrameScore(
        frame=str(frame), setting=setting, tp=tp, fp=fp, fn=int(care.sum()) - tp,
        ignored=int((status == IGNORED).sum()), duplicates=int(dup.sum()), det_duplicate=dup_out,
        n_detections=len(d), n_labels=len(lab),
        n_dont_care=int((~care).sum()), det_status=st_out, det_label=dl_out, label_care=care_out,
        label_found=found_out, centre_err_px=np.sort(cerr), radius_err_px=np.sort(rerr),
        det_diameter_px=detections.diameter_px, labels=lab, time_s=math.nan if time_s is None else float(time_s),
    )


def scoring_rules(config: NavConfig | None = None) -> dict[str, str]:
    """The scoring rules in words, with the thresholds of ``config`` (``rules`` in summary.json)."""
    cfg = config if config is not None else NavConfig()
    st, le = cfg.strict, cfg.lenient
    return {
        "match": ("a detection and a label match when d^2 / r_min^2 < centre_t and |r1 - r2| / r_min < radius_t "
                  "(d: distance of the ellipse centres, r = sqrt(a b), r_min = min(r1, r2)); "
                  f"strict: centre_t = {st.centre_t:g}, radius_t = {st.radius_t:g}; "
                  f"lenient: centre_t = {le.centre_t:g}, radius_t = {le.radius_t:g}"),
        "assignment": ("one-to-one between detections and cared-for labels, the most matches, then the least "
                       "total cost (Hungarian); TP = matched detections, FN = cared-for labels left unmatched"),
        "dont_care": (f"a label is don't care when it is not visible or its diameter_px < {cfg.min_diameter_px:g}; "
                      "it is never a miss; the detections left over are assigned one-to-one to the don't-care "
                      "labels and those are ignored (neither TP nor FP)"),
        "duplicates": ("a detection left over after both assignments that matches an already matched label or an "
                       "already used don't-care label is a duplicate; it counts as a false positive and in "
                       "'duplicates'; every other left-over detection is a false positive too"),
        "rates": ("detection_rate = recall = TP / (TP + FN); false_detection_rate = FP / (TP + FP); precision = "
                  "TP / (TP + FP); quality = TP / (TP + FP + FN); a ratio with a zero denominator is null"),
    }


# -- aggregation -------------------------------------------------------------------------------------


def _ratio(a: float, b: float) -> float:
    return float(a) / float(b) if b else math.nan


def rates(tp: int, fp: int, fn: int) -> dict[str, float]:
    """detection_rate (= recall), false_detection_rate, precision, recall, f1, quality."""
    p, r = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    f1 = 2 * p * r / (p + r) if (p + r) > 0 else math.nan
    return {"detection_rate": r, "false_detection_rate": _ratio(fp, tp + fp), "precision": p,
            "recall": r, "f1": f1, "quality": _ratio(tp, tp + fp + fn)}


def _err_stats(x: np.ndarray, name: str) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {f"{name}_median": math.nan, f"{name}_p90": math.nan}
    return {f"{name}_median": float(np.median(x)), f"{name}_p90": float(np.percentile(x, 90))}


def breakdown(scores: Sequence[FrameScore], column: str, edges: Sequence[float]) -> list[dict[str, Any]]:
    """Rates per bin of a label column (``diameter_px``, ``incidence_deg``, ...).

    Detection rate per bin counts cared-for labels in the bin; for ``diameter_px`` the false
    detection rate per bin uses the detections' own diameters (2 sqrt(a b)). Bins are
    [lo, hi). Every value is counted: open bins are added below the first edge (from 0, or
    -inf for negative values) and above the last (to inf, ``None`` in JSON) where values
    fall outside; NaN values (unknown) are in no bin.
    """
    edges = np.asarray(edges, dtype=np.float64)
    vals = [s.labels[column][s.label_care] for s in scores]
    if column == "diameter_px":
        vals += [s.det_diameter_px for s in scores]
    vals = np.concatenate(vals) if vals else np.zeros(0)
    vals = vals[np.isfinite(vals)]
    if vals.size and vals.min() < edges[0]:
        edges = np.r_[0.0 if vals.min() >= 0 else -np.inf, edges]
    if vals.size and vals.max() >= edges[-1]:
        edges = np.r_[edges, np.inf]
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        n_lab = n_found = n_det = n_fp = n_tp_det = 0
        for s in scores:
            x = s.labels[column]
            inb = (x >= lo) & (x < hi) & s.label_care
            n_lab += int(inb.sum())
            n_found += int((inb & s.label_found).sum())
            if column == "diameter_px":
                dd = s.det_diameter_px
                dinb = (dd >= lo) & (dd < hi) & (s.det_status != IGNORED)
                n_det += int(dinb.sum())
                n_fp += int((dinb & (s.det_status == FP)).sum())
                n_tp_det += int((dinb & (s.det_status == TP)).sum())
        row = {"bin_lo": float(lo), "bin_hi": float(hi), "n_labels": n_lab, "tp": n_found,
               "detection_rate": _ratio(n_found, n_lab)}
        if column == "diameter_px":
            row.update({"n_detections": n_det, "fp": n_fp, "false_detection_rate": _ratio(n_fp, n_det)})
        out.append(row)
    return out


def visibility_breakdown(scores: Sequence[FrameScore]) -> dict[str, Any]:
    """How often visible and invisible (don't-care) labels are found."""
    vis_n = vis_f = inv_n = inv_f = 0
    for s in scores:
        v = s.labels["visible"]
        vis_n += int(v.sum())
        vis_f += int((v & s.label_found).sum())
        inv_n += int((~v).sum())
        inv_f += int((~v & s.label_found).sum())
    return {"visible": {"n_labels": vis_n, "found": vis_f, "found_rate": _ratio(vis_f, vis_n)},
            "invisible": {"n_labels": inv_n, "found": inv_f, "found_rate": _ratio(inv_f, inv_n)}}


def summarise(scores: Sequence[FrameScore], config: NavConfig | None = None) -> dict[str, Any]:
    """Pooled metrics over frames (all at one setting): counts, rates, errors, breakdowns."""
    cfg = config if config is not None else NavConfig()
    tp = sum(s.tp for s in scores)
    fp = sum(s.fp for s in scores)
    fn = sum(s.fn for s in scores)
    out: dict[str, Any] = {"setting": scores[0].setting if scores else "", "frames": len(scores),
                           "n_detections": sum(s.n_detections for s in scores),
                           "n_labels": sum(s.n_labels for s in scores),
                           "n_dont_care": sum(s.n_dont_care for s in scores),
                           "tp": tp, "fp": fp, "fn": fn, "ignored": sum(s.ignored for s in scores),
                           "duplicates": sum(s.duplicates for s in scores)}
    out.update(rates(tp, fp, fn))
    cerr = np.concatenate([s.centre_err_px for s in scores]) if scores else np.zeros(0)
    rerr = np.concatenate([s.radius_err_px for s in scores]) if scores else np.zeros(0)
    out.update(_err_stats(cerr, "centre_err_px"))
    out.update(_err_stats(rerr, "radius_err_px"))
    ts = np.array([s.time_s for s in scores if np.isfinite(s.time_s)])
    out["time_s_median"] = float(np.median(ts)) if ts.size else math.nan
    out["time_s_mean"] = float(np.mean(ts)) if ts.size else math.nan
    sc = cfg.scoring
    out["by_diameter_px"] = breakdown(scores, "diameter_px", sc.size_bins_px)
    out["by_incidence_deg"] = breakdown(scores, "incidence_deg", sc.incidence_bins_deg)
    out["by_rim_visible_fraction"] = breakdown(scores, "rim_visible_fraction", sc.visibility_bins)
    out["by_visibility"] = visibility_breakdown(scores)
    return out


def jsonable(obj):
    """Replace NaN / inf by None and numpy scalars by Python ones, recursively."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
