"""Scoring a detector on a generated dataset (``lunarsim score``).

The dataset is read only through :func:`lunarsim.datasets.open`. Detections come from the
baseline detector (run on each frame image) or from a directory of per-frame detection
files (:mod:`lunarsim.nav.detections` schema), looked up for frame index k as ``k:06d.json``,
``k:06d.csv``, ``k.json`` or ``k.csv`` (the first that exists), optionally under a
``detections/`` sub-directory.

Outputs in the results directory:

* ``frames.csv``: tidy table, one row per (frame, setting) with counts, rates, errors and
  detector time (:meth:`FrameScore.row`);
* ``identification.csv``: one row per frame: identifications (correct / wrong /
  unverifiable, rates) and the position fix (matches, quality, error, NEES), scored once for
  both settings (:mod:`lunarsim.nav.identification`);
* ``summary.json``: the thresholds, the scoring rules in words (``rules``,
  :func:`~lunarsim.nav.scoring.scoring_rules`), the pooled metrics per setting with
  breakdowns (``summary``, :func:`summarise`) and the pooled identification and position-fix
  metrics (``identification``, :func:`~lunarsim.nav.identification.summarise_identification`);
  ``summary.txt``: the printed text table;
* ``rates_vs_size.png`` and ``errors.png``: detection / false detection rate per crater size
  bin, and histograms of the centre and radius errors of the true positives.

Matching (``match=True``, ``lunarsim score --match``)
----------------------------------------------------
Per frame, the true camera pose is the frame record's mid-exposure pose
(``position_mid_pf_m_*``, ``q_mid_pf_from_cam_*``: the pose the labels are computed at; for
datasets of producer version 1, the interpolation half-way between the shutter-open pose
``position_pf_m_*`` / ``q_pf_from_cam_*`` and the closing pose) in the patch site frame (``patch_origin_pf_m_*``,
``q_pf_from_site_*``). A predicted pose is made from it by moving the position by
``pose_error_m`` in a random direction and rotating the attitude by ``attitude_error_deg``
about a random axis (camera frame), drawn from ``lunarsim.rng.rng_for(seed, "nav.match",
frame)``; the matcher gets those two numbers as its 1-sigma uncertainties, the dataset's
catalog (``Dataset.crater_catalog()``, without the craters shallower than
``render.label_min_depth_to_diameter``, which the camera cannot see either) and the camera
model of the scenario. Its
identifications are scored (matching rate = correct identifications / detections,
false-match rate = wrong identifications / identifications, REFERENCE.md;
:mod:`lunarsim.nav.identification`) and the position fix is compared with the true position
(``position_error_m``, metres, site frame; ``nees`` with the fix covariance).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from lunarsim.errors import InputError, OutputError

from .config import NavConfig
from .detections import CraterDetections, DetectionMeta, sun_direction_in_image
from .identification import (
    IdentificationScore,
    identification_rule,
    score_identification,
    summarise_identification,
)
from .scoring import CraterLabels, FrameScore, jsonable, score_frame, scoring_rules, summarise

log = logging.getLogger(__name__)

SETTINGS = ("strict", "lenient")


def detection_file(root: Path, index: int) -> Path:
    """The detection file of frame ``index`` under ``root`` (see the module docstring)."""
    names = [f"{index:06d}.json", f"{index:06d}.csv", f"{index}.json", f"{index}.csv"]
    for base in (root, root / "detections"):
        for name in names:
            if (base / name).is_file():
                return base / name
    raise InputError(f"--detector {root}: no detection file for frame {index}: expected one of "
                     f"{', '.join(names)} in {root} (or {root / 'detections'})")


def frame_meta(record: dict[str, Any], scenario) -> DetectionMeta:
    """What the flight system knows for one frame: intrinsics, exposure, sun direction.

    The sun direction in the image is derived from a unit sun vector in the camera frame when
    the frame record carries ``sun_dir_cam_x/y/z``; otherwise the detector estimates it. With
    the mid-exposure attitude (``q_mid_pf_from_cam_*``) and the footprint centre
    (``footprint_center_pf_m_*``, its direction from the Moon's centre: the local vertical)
    the Sun elevation at the footprint is filled in (``sun_elevation_rad``: the detector's
    centre correction), and so is the local vertical in the camera frame (``up_cam``: the
    detector rectifies oblique views with it).
    """
    cam = scenario.camera
    cx = cam.cx_px if cam.cx_px is not None else (cam.width_px - 1) / 2.0
    cy = cam.cy_px if cam.cy_px is not None else (cam.height_px - 1) / 2.0
    sun = elevation = None
    up = _local_vertical_cam(record)
    keys = ("sun_dir_cam_x", "sun_dir_cam_y", "sun_dir_cam_z")
    if all(k in record for k in keys):
        s = np.array([float(record[k]) for k in keys])
        if np.all(np.isfinite(s)) and np.linalg.norm(s) > 0:
            s = s / np.linalg.norm(s)
            if up is not None:
                elevation = float(np.arcsin(np.clip(s @ up, -1.0, 1.0)))
            try:
                sun = sun_direction_in_image(s, cam.fx, cam.fy, cx, cy)
            except InputError:
                sun = None
    exposure = record.get("exposure_s")
    return DetectionMeta(sun_dir_px=sun, fx=cam.fx, fy=cam.fy, cx=cx, cy=cy,
                         exposure_s=float(exposure) if exposure is not None else None,
                         sun_elevation_rad=elevation, up_cam=None if up is None else tuple(up))


def _local_vertical_cam(record: dict[str, Any]) -> np.ndarray | None:
    """Unit local vertical at the footprint centre in the camera frame (mid-exposure attitude),
    or None when the record lacks ``q_mid_pf_from_cam_*`` or ``footprint_center_pf_m_*``."""
    from scipy.spatial.transform import Rotation

    try:
        q = np.array([float(record[f"q_mid_pf_from_cam_{a}"]) for a in "xyzw"])
        c = np.array([float(record[f"footprint_center_pf_m_{a}"]) for a in "xyz"])
    except (KeyError, TypeError, ValueError):
        return None
    nq, nc = float(np.linalg.norm(q)), float(np.linalg.norm(c))
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(c)) and nq > 0 and nc > 0):
        return None
    return Rotation.from_quat(q / nq).inv().apply(c / nc)


def local_vertical_from_pose(pf_from_cam, position_pf, radius_m: float) -> np.ndarray:
    """Unit local vertical in the camera frame where the boresight meets the sphere of
    ``radius_m`` (the footprint centre), from an attitude (``pf_from_cam``: scipy Rotation)
    and a camera centre [m, planet-fixed]; below the camera where the boresight misses it."""
    p = np.asarray(position_pf, dtype=np.float64).reshape(3)
    d = pf_from_cam.apply([0.0, 0.0, 1.0])
    b = float(p @ d)
    disc = b * b - (float(p @ p) - radius_m * radius_m)
    t = -b - math.sqrt(disc) if disc >= 0.0 else -1.0
    g = p + t * d if t > 0.0 else p
    return pf_from_cam.inv().apply(g / np.linalg.norm(g))


def frame_truth(record: dict[str, Any]):
    """The patch site frame and the true mid-exposure camera pose of a frame record.

    Returns
    -------
    site : lunarsim.frames.SiteFrame
    pose : lunarsim.render.camera.Pose
        Camera pose in ``site`` (mid-exposure when the record has the closing pose).
    """
    from scipy.spatial.transform import Rotation

    from lunarsim.frames import SiteFrame
    from lunarsim.render.camera import Pose

    def vec(name, axes="xyz"):
        try:
            return np.array([float(record[f"{name}_{a}"]) for a in axes])
        except KeyError as e:
            raise InputError(f"frame record lacks {e.args[0]}: matching needs the true camera pose "
                             "and the patch georeference in tables/poses.csv") from None

    site = SiteFrame(origin_pf=vec("patch_origin_pf_m"), pf_from_site=Rotation.from_quat(vec("q_pf_from_site", "xyzw")))
    def has(pos, q):
        return all(f"{pos}_{a}" in record for a in "xyz") and all(f"{q}_{a}" in record for a in "xyzw")

    def pose_of(pos, q):
        return Pose.from_pf(site, Rotation.from_quat(vec(q, "xyzw")), vec(pos))

    if has("position_mid_pf_m", "q_mid_pf_from_cam"):
        return site, pose_of("position_mid_pf_m", "q_mid_pf_from_cam")
    # datasets of producer version 1: the open pose unnamed, the mid pose their interpolation
    pose = pose_of("position_pf_m", "q_pf_from_cam")
    if has("position_close_pf_m", "q_close_pf_from_cam"):
        pose = pose.interpolate(pose_of("position_close_pf_m", "q_close_pf_from_cam"), 0.5)
    return site, pose


def perturb_pose(pose, rng: np.random.Generator, position_error_m: float, attitude_error_deg: float):
    """A predicted pose: ``pose`` moved by ``position_error_m`` along a random direction and
    rotated by ``attitude_error_deg`` about a random axis of the camera frame."""
    from scipy.spatial.transform import Rotation

    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot = pose.site_from_cam * Rotation.from_rotvec(math.radians(attitude_error_deg) * axis)
    return type(pose)(rot, pose.position_site + position_error_m * d)


class _CatalogPf:
    """Catalog rim geometry computed once (planet-fixed), re-expressed per site frame.

    Craters shallower than ``min_depth_to_diameter`` (current depth / diameter; None: the
    catalog's own ``visible``) are left out: the on-board database holds the craters a camera
    can see, the same rule as the labels' ``visible`` (``render.label_min_depth_to_diameter``).
    """

    def __init__(self, catalog, min_depth_to_diameter: float | None = 0.0):
        from scipy.spatial.transform import Rotation

        from lunarsim.frames import SiteFrame
        from lunarsim.render.labels import CraterGeometry

        g = CraterGeometry.from_catalog(catalog, SiteFrame(np.zeros(3), Rotation.identity()))
        if min_depth_to_diameter is None:
            if g.recognisable is not None:
                g = g.subset(g.recognisable)
        elif g.depth_to_diameter is not None and min_depth_to_diameter > 0:
            g = g.subset(~(g.depth_to_diameter < min_depth_to_diameter))
        self.geom = g

    def in_site(self, site):
        from lunarsim.render.labels import CraterGeometry

        g = self.geom
        return CraterGeometry(g.ids, site.from_pf(g.center_site), site.vector_from_pf(g.e1_site),
                              site.vector_from_pf(g.e2_site), site.vector_from_pf(g.up_site), g.a_m, g.b_m,
                              g.depth_to_diameter, g.recognisable, g.crest_scale)


def match_frame(dets: CraterDetections, record: dict[str, Any], catalog_pf: _CatalogPf, camera, cfg: NavConfig,
                seed: int, index: int, *, pose_error_m: float, attitude_error_deg: float):
    """Match one frame's detections from a perturbed true pose.

    Returns
    -------
    result : lunarsim.nav.matching.MatchResult
    true_position_site : (3,) float64 [m]
    """
    from lunarsim.rng import rng_for

    from .matching import match_craters

    site, truth = frame_truth(record)
    rng = rng_for(seed, "nav.match", int(index))
    pred = perturb_pose(truth, rng, pose_error_m, attitude_error_deg)
    res = match_craters(dets, catalog_pf.in_site(site), camera, pred, position_sigma_m=pose_error_m,
                        attitude_sigma_rad=math.radians(attitude_error_deg), config=cfg.matching, rng=rng)
    return res, truth.position_site


def nav_config(dataset: str | Path, config: str | Path | None = None, sets=()) -> NavConfig | None:
    """The ``nav`` section to score ``dataset`` with (``lunarsim score --config/--set``).

    The scenario is ``config`` (a YAML file) when given, else the dataset's own resolved
    scenario; ``sets`` (``nav.PATH=VALUE``) override it. Only ``nav.*`` paths are accepted:
    scoring uses nothing else.
    """
    from lunarsim.config import apply_overrides, load_scenario, validate

    for item in sets:
        path = item.split("=", 1)[0].strip()
        if not path.startswith("nav."):
            raise InputError(f"--set {item!r}: {path} is not a nav field; score reads only the nav section "
                             "of the scenario: expected nav.PATH=VALUE, e.g. nav.strict.centre_t=0.4")
    if config is not None:
        return load_scenario(config, sets).nav
    if not sets:
        return None
    import lunarsim.datasets as lds

    ds = lds.open(dataset)
    tree = apply_overrides(ds.manifest["scenario"], sets)
    return validate(tree, source=f"{ds.path / 'manifest.json'} scenario with --set").nav


def score_dataset(path: str | Path, *, detector: str = "baseline", config: NavConfig | None = None,
                  max_frames: int | None = None, match: bool = False, pose_error_m: float | None = None,
                  attitude_error_deg: float | None = None) -> dict[str, Any]:
    """Detect (or load detections) and score every frame of a dataset.

    Parameters
    ----------
    match : bool
        Also match the detections to the dataset's catalog from a perturbed true pose and
        score identifications and position fixes (module docstring).
    pose_error_m, attitude_error_deg : float, optional
        Errors of the predicted pose (default ``config.matching``).

    Returns
    -------
    dict
        ``frames``: list of FrameScore per setting (``{"strict": [...], "lenient": [...]}``),
        ``summary``: pooled metrics per setting, ``detector``, ``dataset``.
    """
    import lunarsim.datasets as lds

    ds = lds.open(path)
    cfg = config if config is not None else ds.scenario.nav
    ext = None if detector == "baseline" else Path(detector)
    if ext is not None and not ext.is_dir():
        raise InputError(f"--detector = {detector!r}: expected 'baseline' or a directory of per-frame detection files")
    base = None
    if ext is None:
        from .detector import BaselineDetector

        base = BaselineDetector(cfg.detector)
    pe = cfg.matching.pose_error_m if pose_error_m is None else float(pose_error_m)
    ae = cfg.matching.attitude_error_deg if attitude_error_deg is None else float(attitude_error_deg)
    if not (math.isfinite(pe) and pe >= 0):
        raise InputError(f"--pose-error-m = {pose_error_m!r}: expected a finite distance >= 0 [m]")
    if not (math.isfinite(ae) and 0 <= ae < 90):
        raise InputError(f"--attitude-error-deg = {attitude_error_deg!r}: expected an angle in [0, 90) deg")
    catalog_pf = camera = None
    if match:
        from lunarsim.render.camera import Camera

        try:
            catalog_pf = _CatalogPf(ds.crater_catalog(), ds.scenario.render.label_min_depth_to_diameter)
        except KeyError as e:
            raise InputError(f"--match: {e.args[0]}: expected a dataset with a crater catalog") from None
        camera = Camera.from_config(ds.scenario.camera)
    scores: dict[str, list[FrameScore]] = {s: [] for s in SETTINGS}
    ids: list[IdentificationScore] = []
    n = len(ds) if max_frames is None else min(len(ds), max_frames)
    for pos in range(n):
        frame = ds[pos]
        labels = CraterLabels.from_table(frame.labels, source=f"{path} frame {frame.index} labels")
        if base is not None:
            t0 = time.perf_counter()
            dets = base.detect(frame.image, frame_meta(frame.record, ds.scenario))
            dt = time.perf_counter() - t0
        else:
            dets, dt = CraterDetections.read(detection_file(ext, frame.index), frame=frame.index), math.nan
        fix: dict[str, Any] = {}
        res = None
        if match:
            res, p_true = match_frame(dets, frame.record, catalog_pf, camera, cfg, ds.scenario.seed, frame.index,
                                      pose_error_m=pe, attitude_error_deg=ae)
            dets = res.identified(dets)
            fix = {"n_matches": res.n_matches, "match_time_s": res.time_s}
            if res.success:
                fix.update(position_fix_m=res.position_site, true_position_m=p_true, covariance=res.covariance,
                           fix_quality=res.quality, fix_sigma_px=res.sigma_px, fix_gdop=res.gdop)
        for s in SETTINGS:
            scores[s].append(score_frame(dets, labels, setting=s, config=cfg, frame=str(frame.index), time_s=dt))
        ids.append(score_identification(dets, labels, config=cfg, frame=str(frame.index), **fix))
        log.info("frame %d: %d detections, %d labels%s", frame.index, len(dets), len(labels),
                 "" if res is None else f", {res.n_matches} matches ({res.reason or res.quality + ' fix'})")
    out = {"dataset": str(path), "detector": detector, "frames": scores,
           "thresholds": {s: getattr(cfg, s).model_dump() for s in SETTINGS},
           "rules": {**scoring_rules(cfg), "identification": identification_rule(cfg)},
           "summary": {s: summarise(scores[s], cfg) for s in SETTINGS},
           "identification": {"frames": ids, "summary": summarise_identification(ids, cfg)}}
    if match:
        out["matching"] = {"pose_error_m": pe, "attitude_error_deg": ae}
    return out


def write_results(result: dict[str, Any], out: str | Path, *, plots: bool = True) -> list[Path]:
    """Write ``frames.csv``, ``summary.json`` and the plots; returns the paths written."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"-o {out}: cannot create the results directory: {e}") from None
    written = [_write_rows(out / "frames.csv", [fs.row() for s in SETTINGS for fs in result["frames"][s]],
                           ["frame", "setting"]),
               _write_rows(out / "identification.csv", [s.row() for s in result["identification"]["frames"]],
                           ["frame"])]
    p = out / "summary.json"
    doc = {"dataset": result["dataset"], "detector": result["detector"], "thresholds": result["thresholds"],
           "rules": result["rules"], "summary": result["summary"],
           "identification": result["identification"]["summary"]}
    if "matching" in result:
        doc["matching"] = result["matching"]
    p.write_text(json.dumps(jsonable(doc), indent=1) + "\n", encoding="utf-8")
    written.append(p)
    p = out / "summary.txt"
    p.write_text(f"{result['dataset']}: detector {result['detector']}\n{summary_table(result)}\n", encoding="utf-8")
    written.append(p)
    if plots:
        written += _plots(result, out)
    return written


def _write_rows(p: Path, rows: list[dict[str, Any]], empty_cols: list[str]) -> Path:
    cols = list(rows[0]) if rows else empty_cols
    with p.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()})
    return p


def _cell(v, fmt: str) -> str:
    ok = v is not None and not (isinstance(v, float) and not math.isfinite(v))
    return f"{format(v, fmt):>12s}" if ok else f"{'-':>12s}"


#: Rows of the identification / position-fix block of the text summary.
ID_KEYS = [("identified", "d"), ("correct", "d"), ("wrong", "d"), ("unverifiable", "d"), ("matching_rate", ".3f"),
           ("false_match_rate", ".3f"), ("false_match_rate_max", ".3f"), ("fixes", "d"), ("weak_fixes", "d"),
           ("position_error_m_median", ".2f"), ("position_error_m_p90", ".2f"), ("nees_mean", ".2f"),
           ("within_3sigma", ".3f"), ("good_fixes", "d"), ("good_position_error_m_median", ".2f"),
           ("good_nees_mean", ".2f"), ("good_within_3sigma", ".3f"), ("match_time_s_median", ".3f")]


def summary_table(result: dict[str, Any]) -> str:
    """A small text table of the pooled metrics per setting, then identification and fixes."""
    keys = [("frames", "d"), ("tp", "d"), ("fp", "d"), ("fn", "d"), ("ignored", "d"), ("duplicates", "d"),
            ("detection_rate", ".3f"), ("false_detection_rate", ".3f"), ("precision", ".3f"),
            ("f1", ".3f"), ("quality", ".3f"), ("centre_err_px_median", ".2f"), ("centre_err_px_p90", ".2f"),
            ("radius_err_px_median", ".2f"), ("radius_err_px_p90", ".2f"), ("time_s_median", ".3f")]
    lines = [f"{'metric':<28s}" + "".join(f"{s:>12s}" for s in SETTINGS)]
    for k, fmt in keys:
        lines.append(f"{k:<28s}" + "".join(_cell(result["summary"][s].get(k), fmt) for s in SETTINGS))
    ident = result.get("identification", {}).get("summary")
    if ident and (ident["identified"] or "matching" in result):
        g = ident["gate"]
        lines.append(f"identification (gate centre_t {g['centre_t']:g}, radius_t {g['radius_t']:g}; "
                     "one score for both settings)")
        for k, fmt in ID_KEYS:
            if k in ident:
                lines.append(f"{k:<28s}" + _cell(ident[k], fmt))
        lo, hi = ident["nees_mean_bounds"]
        if lo is not None and math.isfinite(lo):
            lines.append(f"{'nees_mean 95% bounds':<28s}{lo:>12.2f}{hi:>12.2f}   (consistent covariance: inside; "
                         f"within_3sigma ideally {ident['within_3sigma_ideal']:.3f})")
    if result.get("rules"):
        import textwrap

        lines.append("rules:")
        for name, rule in result["rules"].items():
            lines += textwrap.wrap(rule, 100, initial_indent=f"  {name}: ", subsequent_indent="    ")
    return "\n".join(lines)


def _plots(result: dict[str, Any], out: Path) -> list[Path]:
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    paths = []
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots(1, 2)
    for s, mk in zip(SETTINGS, ("o-", "s--"), strict=True):
        bins = result["summary"][s]["by_diameter_px"]
        x = np.arange(len(bins))
        ax[0].plot(x, [np.nan if b["detection_rate"] is None else b["detection_rate"] for b in bins], mk, label=s)
        ax[1].plot(x, [np.nan if b["false_detection_rate"] is None else b["false_detection_rate"] for b in bins], mk, label=s)
    labels = [f"{b['bin_lo']:g}-{b['bin_hi']:g}" if b["bin_hi"] < 1e8 else f">{b['bin_lo']:g}"
              for b in result["summary"]["strict"]["by_diameter_px"]]
    for a, t in zip(ax, ("detection rate", "false detection rate"), strict=True):
        a.set_xticks(range(len(labels)), labels, rotation=30)
        a.set_xlabel("crater diameter [px]")
        a.set_ylabel(t)
        a.set_ylim(-0.02, 1.02)
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    paths.append(out / "rates_vs_size.png")
    fig.savefig(paths[-1], dpi=100)
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots(1, 2)
    ce = np.concatenate([f.centre_err_px for f in result["frames"]["strict"]] or [np.zeros(0)])
    re = np.concatenate([f.radius_err_px for f in result["frames"]["strict"]] or [np.zeros(0)])
    for a, e, t in zip(ax, (ce, re), ("centre error [px]", "radius error [px]"), strict=True):
        if e.size:
            a.hist(e, bins=40)
        a.set_xlabel(t)
        a.set_ylabel("true positives (strict)")
        a.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "errors.png")
    fig.savefig(paths[-1], dpi=100)
    return paths
