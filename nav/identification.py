"""Scoring identifications (detections carrying a ``catalog_id``) and absolute position fixes.

Identification is scored once per frame, apart from detection scoring: it does not depend on
the strict / lenient setting nor on the one-to-one assignment of
:func:`lunarsim.nav.scoring.score_frame`.

Which crater a detection images
-------------------------------
The label with the least match cost ``(d^2/r_min^2)/centre_t + (|r1 - r2|/r_min)/radius_t``
among the labels that pass the match test at ``NavConfig.identification`` (default 1.8 / 1.0,
the lenient values, but a setting of its own), cared-for and don't-care labels alike. A
detection that the detection assignment gave to a neighbour, or left over as a duplicate, still
images the crater it lies on; a detection located too imprecisely for the strict test still
images its crater.

Outcome of an identification ``c = catalog_id >= 0``
----------------------------------------------------
* **correct**: the detection images a label whose ``crater_id`` is ``c``;
* **wrong**: it images a label with another ``crater_id``, or it images no label while ``c`` is
  a crater of the frame's label table (the named crater is listed and the detection is not on
  it);
* **unverifiable**: the truth cannot tell: the label table has no ``crater_id`` column, or the
  detection images no label and ``c`` names no crater of the table. lunarsim's label tables
  list every catalog crater at least 1 px across in front of the camera, so with them such an
  id names a crater out of view; ``false_match_rate_max`` counts these as wrong.

Metrics (REFERENCE.md): ``matching_rate`` = correct / detections; ``false_match_rate`` = wrong /
identifications; ``false_match_rate_max`` = (wrong + unverifiable) / identifications. A ratio
with a zero denominator is NaN (JSON null); with detections but no identification the matching
rate is 0.

Position fixes
--------------
``position_error_m`` = |fix - truth| [m]. With the fix covariance (position block, the first
three rows / columns) the normalised estimation error squared ``nees = e^T P^-1 e`` follows
chi2(3) for a consistent covariance: ``within_3sigma`` (nees < 9) should hold for 97.1 % of
the fixes, and the mean NEES of M fixes should lie within
``[chi2_3M(0.025), chi2_3M(0.975)] / M`` (REFERENCE.md, navigation anchors; given as
``nees_mean_bounds``). Fixes carry the matcher's ``quality`` (``good`` / ``weak``); the summary
reports all fixes and the good ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import NavConfig
from .detections import CraterDetections
from .scoring import _err_stats, _ratio, as_labels, match_cost

CORRECT, WRONG, UNVERIFIABLE, NOT_IDENTIFIED = 1, 0, -1, -2
#: P(chi2(3) < 9): the share of fixes inside their 3-sigma ellipsoid for a consistent covariance.
WITHIN_3SIGMA_IDEAL = 0.9707


@dataclass
class IdentificationScore:
    """Identifications and the position fix of one frame.

    Attributes
    ----------
    det_outcome : (N,) int8
        1 correct, 0 wrong, -1 unverifiable, -2 not identified (caller's order).
    det_imaged_label : (N,) int64
        Index of the label an identified detection images, -1 for none (or not identified).
    position_error_m : float
        |fix - truth| [m] (NaN without a fix).
    nees : float
        e^T P^-1 e of the position fix (NaN without a fix or a covariance).
    fix_quality : str
        ``good`` / ``weak`` as given by the matcher; "" without a fix.
    fix_sigma_px, fix_gdop : float
        Pixel noise of the fix's measurement model and its geometric dilution of precision
        (:class:`lunarsim.nav.matching.MatchResult`), NaN when not given.
    """

    frame: str
    n_detections: int
    identified: int
    correct: int
    wrong: int
    unverifiable: int
    det_outcome: np.ndarray
    det_imaged_label: np.ndarray
    position_error_m: float = math.nan
    nees: float = math.nan
    fix_quality: str = ""
    fix_sigma_px: float = math.nan
    fix_gdop: float = math.nan
    n_matches: int = 0
    match_time_s: float = math.nan

    def rates(self) -> dict[str, float]:
        return id_rates(self.n_detections, self.identified, self.correct, self.wrong, self.unverifiable)

    def row(self) -> dict[str, Any]:
        """One tidy row (``identification.csv``)."""
        r = {"frame": self.frame, "n_detections": self.n_detections, "identified": self.identified,
             "correct": self.correct, "wrong": self.wrong, "unverifiable": self.unverifiable}
        r.update(self.rates())
        r.update({"n_matches": self.n_matches, "fix_quality": self.fix_quality, "fix_sigma_px": self.fix_sigma_px,
                  "fix_gdop": self.fix_gdop, "position_error_m": self.position_error_m, "nees": self.nees,
                  "match_time_s": self.match_time_s})
        return r


def id_rates(n_detections: int, identified: int, correct: int, wrong: int, unverifiable: int) -> dict[str, float]:
    """matching_rate, false_match_rate, false_match_rate_max (module docstring)."""
    return {"matching_rate": _ratio(correct, n_detections), "false_match_rate": _ratio(wrong, identified),
            "false_match_rate_max": _ratio(wrong + unverifiable, identified)}


def imaged_labels(detections: CraterDetections, labels, thresholds) -> np.ndarray:
    """(N,) int64: per detection the label it images (least cost passing ``thresholds``), -1 none."""
    lab = as_labels(labels)
    out = np.full(len(detections), -1, np.int64)
    if len(detections) == 0 or len(lab) == 0:
        return out
    cost, ok = match_cost(detections.u_px[:, None] - lab["u_px"][None], detections.v_px[:, None] - lab["v_px"][None],
                          detections.radius_px[:, None], lab.radius_px[None], thresholds)
    cost = np.where(ok, cost, np.inf)
    # ties (identical labels) go to the smaller crater_id, whatever the order of the table
    order = np.lexsort((np.arange(len(lab)), lab["crater_id"]))
    best = order[np.argmin(cost[:, order], axis=1)]
    hit = ok.any(1)
    out[hit] = best[hit]
    return out


def score_identification(detections: CraterDetections, labels, *, config: NavConfig | None = None,
                         frame: str = "", position_fix_m=None, true_position_m=None, covariance=None,
                         fix_quality: str = "", fix_sigma_px: float = math.nan, fix_gdop: float = math.nan,
                         n_matches: int = 0, match_time_s: float | None = None) -> IdentificationScore:
    """Score one frame's identifications (and position fix) against its labels.

    Parameters
    ----------
    detections : CraterDetections
        N detections; ``catalog_id >= 0`` marks identifications.
    labels : CraterLabels or mapping of columns
        The frame's label table.
    config : NavConfig, optional
        ``identification`` thresholds; default NavConfig().
    position_fix_m, true_position_m : (3,) float, optional
        Absolute position fix and the truth, same frame [m].
    covariance : (3, 3) or (6, 6) float, optional
        Covariance of the fix; its first three rows / columns are the position [m^2].
    fix_quality : str
        The matcher's quality flag of the fix.
    """
    cfg = config if config is not None else NavConfig()
    lab = as_labels(labels)
    cid = detections.catalog_id
    ided = np.flatnonzero(cid >= 0)
    img = np.full(len(detections), -1, np.int64)
    img[ided] = imaged_labels(detections.subset(ided), lab, cfg.identification)
    outcome = np.full(len(detections), NOT_IDENTIFIED, np.int8)
    if lab.ids_given:
        ids = lab["crater_id"]
        seen = img[ided] >= 0
        truth = np.where(seen, ids[np.maximum(img[ided], 0)] if len(lab) else -1, -1)
        listed = np.isin(cid[ided], ids)
        outcome[ided] = np.where(seen, np.where(truth == cid[ided], CORRECT, WRONG),
                                 np.where(listed, WRONG, UNVERIFIABLE))
    else:
        outcome[ided] = UNVERIFIABLE
    pos_err = nees = math.nan
    if position_fix_m is not None and true_position_m is not None:
        e = np.asarray(position_fix_m, float).reshape(3) - np.asarray(true_position_m, float).reshape(3)
        pos_err = float(np.linalg.norm(e))
        if covariance is not None:
            nees = position_nees(e, covariance)
    return IdentificationScore(
        frame=str(frame), n_detections=len(detections), identified=int(ided.size),
        correct=int((outcome == CORRECT).sum()), wrong=int((outcome == WRONG).sum()),
        unverifiable=int((outcome == UNVERIFIABLE).sum()), det_outcome=outcome, det_imaged_label=img,
        position_error_m=pos_err, nees=nees, fix_quality=fix_quality if position_fix_m is not None else "",
        fix_sigma_px=float(fix_sigma_px), fix_gdop=float(fix_gdop),
        n_matches=int(n_matches), match_time_s=math.nan if match_time_s is None else float(match_time_s))


def position_nees(error_m, covariance) -> float:
    """e^T P^-1 e with P the position block (first 3 x 3) of ``covariance``; NaN if singular."""
    p = np.asarray(covariance, dtype=np.float64)[:3, :3]
    e = np.asarray(error_m, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(p)):
        return math.nan
    try:
        return float(e @ np.linalg.solve(p, e))
    except np.linalg.LinAlgError:
        return math.nan


def nees_mean_bounds(m: int, n: int = 3, p: float = 0.95) -> tuple[float, float]:
    """Two-sided ``p`` acceptance interval of the mean NEES of ``m`` n-dof errors (REFERENCE.md)."""
    from scipy.stats import chi2

    if m < 1:
        return (math.nan, math.nan)
    a = (1.0 - p) / 2.0
    return (float(chi2.ppf(a, m * n) / m), float(chi2.ppf(1.0 - a, m * n) / m))


def _fix_stats(scores: Sequence[IdentificationScore], prefix: str) -> dict[str, Any]:
    pe = np.array([s.position_error_m for s in scores])
    nees = np.array([s.nees for s in scores])
    nees = nees[np.isfinite(nees)]
    out: dict[str, Any] = {f"{prefix}fixes": int(np.isfinite(pe).sum())}
    out.update(_err_stats(pe[np.isfinite(pe)], f"{prefix}position_error_m"))
    out[f"{prefix}nees_mean"] = float(nees.mean()) if nees.size else math.nan
    out[f"{prefix}nees_mean_bounds"] = list(nees_mean_bounds(int(nees.size)))
    out[f"{prefix}within_3sigma"] = float(np.mean(nees < 9.0)) if nees.size else math.nan
    return out


def summarise_identification(scores: Sequence[IdentificationScore], config: NavConfig | None = None) -> dict[str, Any]:
    """Pooled identification counts and rates, and the position-fix statistics."""
    cfg = config if config is not None else NavConfig()
    n = sum(s.n_detections for s in scores)
    c = {k: sum(getattr(s, k) for s in scores) for k in ("identified", "correct", "wrong", "unverifiable")}
    out: dict[str, Any] = {"frames": len(scores), "n_detections": n, **c}
    out.update(id_rates(n, c["identified"], c["correct"], c["wrong"], c["unverifiable"]))
    out["gate"] = cfg.identification.model_dump()
    fixes = [s for s in scores if np.isfinite(s.position_error_m)]
    out.update(_fix_stats(fixes, ""))
    out.update(_fix_stats([s for s in fixes if s.fix_quality == "good"], "good_"))
    out["weak_fixes"] = sum(s.fix_quality == "weak" for s in fixes)
    out["within_3sigma_ideal"] = WITHIN_3SIGMA_IDEAL
    mt = np.array([s.match_time_s for s in scores if np.isfinite(s.match_time_s)])
    out["match_time_s_median"] = float(np.median(mt)) if mt.size else math.nan
    return out


def identification_rule(config: NavConfig | None = None) -> str:
    """The identification rule in words (``rules.identification`` in summary.json)."""
    g = (config if config is not None else NavConfig()).identification
    return ("an identified detection images the label of least match cost passing centre_t = "
            f"{g.centre_t:g}, radius_t = {g.radius_t:g} (nav.identification; any label, independent of the "
            "strict/lenient setting and of the one-to-one assignment); correct: that label's crater_id is the "
            "catalog_id; wrong: another crater_id, or no label imaged while the catalog_id is a label of the "
            "frame; unverifiable: no crater_id in the labels, or neither imaged nor listed; matching_rate = "
            "correct / detections, false_match_rate = wrong / identified, false_match_rate_max = (wrong + "
            "unverifiable) / identified")
