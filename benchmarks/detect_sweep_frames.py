"""Crater detector quality on the frames of earlier sweeps, per swept condition (issue 11, item 6).

Each sweep folder (``lunarsim sweep`` output: ``frames.csv`` maps each frame to its dataset
and its swept value) holds one-image lunarsim datasets rendered at one condition each: orbit
frames at 50 / 15 / 10 km, the demo approach with the Sun at 2-90 deg over mare and
highlands, 0-60 deg off nadir, read noise 1-1000 e-. For a sample of frames per swept value
the default detector runs twice: with the Sun direction of ``tables/poses.csv``
(``sun_dir_cam``, as a flight system knows it) and with the Sun direction estimated from the
image. Printed per condition (labels >= ``nav.min_diameter_px`` cared for, the rest don't
care; ``lunarsim.nav.scoring``):

* strict and lenient detection rate / false detection rate and strict quality at the
  detector's operating point (``DetectorConfig.min_confidence``, ``keep_relative``);
* AP: strict average precision of the confidence ranking (all candidates, the operating
  point ignored; area under the precision-recall curve, recall over the cared-for labels);
* the best strict F1 over confidence thresholds and the threshold reaching it;
* the centre offset along the Sun axis of the lenient matches [px], median (negative:
  towards the anti-sun side), and the median of that offset / the detected radius (``/r``).

Frames are split by terrain seed: the sweeps share their seed list, frame k of every swept
value has seed k. ``--frames`` (default 0-4) are the evaluation frames; ``--tune`` prints the
pooled strict F1 / quality of a grid of global confidence thresholds on other frames
(default 5-9): the tuning set of the default operating point. Detections (all candidates, no
confidence cut) are cached per frame under ``--cache`` keyed by the detector configuration
and the source of the detector modules, so a rerun only scores.

    .venv/bin/python benchmarks/detect_sweep_frames.py --json out/sweep_before.json
    .venv/bin/python benchmarks/detect_sweep_frames.py --before out/sweep_before.json
    .venv/bin/python benchmarks/detect_sweep_frames.py --tune --frames 5 6 7 8 9
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import logging
import os
import subprocess
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np  # noqa: E402

import lunarsim.datasets as lds  # noqa: E402
from lunarsim.nav.config import NavConfig  # noqa: E402
from lunarsim.nav.detections import CraterDetections  # noqa: E402
from lunarsim.nav.detector import BaselineDetector, operating_point  # noqa: E402
from lunarsim.nav.evaluate import frame_meta  # noqa: E402
from lunarsim.nav.scoring import CraterLabels, rates, score_frame  # noqa: E402

#: Where the sweep folders are: ``$LUNARSIM_SWEEPS`` (default /tmp). Make them with
#: ``lunarsim sweep configs/sweeps/<file> -o $LUNARSIM_SWEEPS/<folder> --workers 2`` for
#: position_knowledge.yaml -> sw_position_knowledge, sun_elevation.yaml -> sweep_sun_main,
#: sun_elevation_highlands.yaml -> sweep_sun_high, viewing_angle.yaml (frames_per_point=5)
#: -> sw_viewing_angle5, image_noise.yaml -> sw_image_noise; a missing folder is skipped.
SWEEP_ROOT = os.environ.get("LUNARSIM_SWEEPS", "/tmp")
#: name -> (sweep folder, swept column of frames.csv, short label of the value)
SWEEPS = {
    "orbit_mare": (f"{SWEEP_ROOT}/sw_position_knowledge", "trajectory.motion.altitude_km", "alt_km"),
    "sun_mare": (f"{SWEEP_ROOT}/sweep_sun_main", "illumination.sun_elevation_deg", "sun_deg"),
    "sun_highlands": (f"{SWEEP_ROOT}/sweep_sun_high", "illumination.sun_elevation_deg", "sun_deg"),
    "off_nadir": (f"{SWEEP_ROOT}/sw_viewing_angle5", "trajectory.attitude.off_nadir_deg", "off_deg"),
    "read_noise": (f"{SWEEP_ROOT}/sw_image_noise", "camera.sensor.read_noise_e", "noise_e"),
}
TUNE_POINTS = (*(("threshold", t) for t in (0.0, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)),
               *(("expected_f1", t) for t in (0.0, 0.4, 0.5, 0.6)))
MODES = ("given", "estimated")
#: detector settings that keep every candidate (the operating point off)
CANDIDATES = {"min_confidence": 0.0, "keep_rule": "threshold"}


def sweep_frames(folder: str, column: str, frames) -> dict[str, list[str]]:
    """Swept value -> dataset folders of the wanted frame indices (one per terrain seed)."""
    root = Path(folder)
    out: dict[str, dict[int, str]] = defaultdict(dict)
    with open(root / "frames.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            k = int(row["frame"])
            if k in frames:
                out[row[column]].setdefault(k, str(root / "datasets" / row["dataset"]))
    key = (lambda v: float(v)) if all(_isnum(v) for v in out) else str
    return {v: [out[v][k] for k in sorted(out[v])] for v in sorted(out, key=key)}


def _isnum(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def detector_key(det: BaselineDetector) -> str:
    """Hash of the configuration (without the operating point) and of the source of the
    detector and of what it is given (``DetectionMeta``, ``frame_meta``)."""
    cfg = det.config.model_dump(exclude=set(CANDIDATES))
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode())
    here = Path(__file__).resolve().parents[1] / "nav"
    for name in ("detector.py", "kernels.py", "ellipse.py", "detections.py", "evaluate.py", "rectify.py"):
        h.update((here / name).read_bytes())
    return h.hexdigest()[:16]


def all_candidates(det: BaselineDetector, path: str, mode: str, cache: Path, key: str):
    """(detections with every candidate kept, labels, sun direction given, detection time [s])."""
    f = cache / key / f"{Path(path).name}_{mode}.npz"
    ds = lds.open(path)
    frame = ds[0]
    labels = matchable(CraterLabels.from_table(frame.labels, source=f"{path} labels"), det.config.min_diameter_px)
    meta = frame_meta(frame.record, ds.scenario)
    if f.is_file():
        z = np.load(f)
        return CraterDetections.from_arrays(*z["ell"].T, confidence=z["conf"]), labels, meta, float(z["time_s"])
    img = frame.image
    # estimated: the Sun direction is not given, the rest of what the flight system knows is
    # (the intrinsics and the local vertical in the camera frame: the oblique rectification)
    d = det.detect(img, meta if mode == "given" else dataclasses.replace(meta, sun_dir_px=None))
    ell = np.stack([d.u_px, d.v_px, d.a_px, d.b_px, d.angle_rad], 1)
    f.parent.mkdir(parents=True, exist_ok=True)
    np.savez(f, ell=ell, conf=d.confidence, time_s=det.last.time_s)
    return d, labels, meta, det.last.time_s


def matchable(labels: CraterLabels, min_diameter_px: float) -> CraterLabels:
    """The labels a detection of diameter >= ``min_diameter_px`` can match at the lenient
    setting (|r1 - r2| / r_min < 1 needs r_label > r_det / 2): the scores are those of the
    full table, the dense match test much cheaper (orbit frames hold ~14,000 tiny labels)."""
    sel = labels["diameter_px"] >= 0.5 * min_diameter_px
    return CraterLabels.from_table({k: v[sel] for k, v in labels.columns.items()})


def average_precision(conf: np.ndarray, status: np.ndarray, n_care: int) -> tuple[float, float, float]:
    """Strict AP, best F1 and its threshold from the ranking of all candidates.

    ``status`` of each detection scored with every candidate kept (1 TP, 0 FP, -1 ignored):
    a threshold removes detections without re-assigning the rest (an approximation: a
    dropped TP could free its label for a lower-ranked one).
    """
    sel = status >= 0
    c, t = conf[sel], (status[sel] == 1).astype(float)
    if n_care == 0 or c.size == 0:
        return float("nan"), float("nan"), float("nan")
    order = np.argsort(-c, kind="stable")
    c, t = c[order], t[order]
    tp = np.cumsum(t)
    prec = tp / np.arange(1, t.size + 1)
    ap = float(np.sum(prec * t) / n_care)
    f1 = 2 * tp / (np.arange(1, t.size + 1) + n_care)
    k = int(np.argmax(f1))
    return ap, float(f1[k]), float(c[k])


def evaluate(items, nav: NavConfig, det: BaselineDetector) -> dict:
    """Pooled scores of (all-candidate detections, labels, meta, time) items at the operating point."""
    counts = {s: [0, 0, 0] for s in ("strict", "lenient")}
    along, radius, confs, stats, times, n_care, n_det = [], [], [], [], [], 0, 0
    for d, labels, meta, t in items:
        full = score_frame(d, labels, setting="strict", config=nav)
        confs.append(d.confidence)
        stats.append(full.det_status)
        n_care += int(labels.care(nav.min_diameter_px).sum())
        kept = d.subset(np.flatnonzero(operating_point(d.confidence, det.config)))
        n_det += len(kept)
        times.append(t)
        for s in counts:
            sc = score_frame(kept, labels, setting=s, config=nav)
            counts[s][0] += sc.tp
            counts[s][1] += sc.fp
            counts[s][2] += sc.fn
            if s == "lenient" and meta.sun_dir_px is not None:
                tp = np.flatnonzero(sc.det_status == 1)
                li = sc.det_label[tp]
                du = kept.u_px[tp] - labels["u_px"][li]
                dv = kept.v_px[tp] - labels["v_px"][li]
                along.append(du * meta.sun_dir_px[0] + dv * meta.sun_dir_px[1])
                radius.append(kept.a_px[tp])
    out = {s: rates(*counts[s]) | dict(zip(("tp", "fp", "fn"), counts[s], strict=True)) for s in counts}
    ap, f1, thr = average_precision(np.concatenate(confs), np.concatenate(stats), n_care)
    a = np.concatenate(along) if along else np.zeros(0)
    ar = a / np.concatenate(radius) if along else np.zeros(0)
    out.update(ap=ap, best_f1=f1, best_f1_conf=thr, bias_px=float(np.median(a)) if a.size else float("nan"),
               bias_r=float(np.median(ar)) if ar.size else float("nan"),
               n_care=n_care, n_kept=n_det, frames=len(items), time_s_median=float(np.median(times)))
    return out


def _row(name: str, r: dict, b: dict | None) -> str:
    def part(x):
        s, le = x["strict"], x["lenient"]
        return (f"{s['detection_rate']:.2f}/{s['false_detection_rate']:.2f} {s['quality']:.2f}  "
                f"{le['detection_rate']:.2f}/{le['false_detection_rate']:.2f}  {x['ap']:.2f} {x['best_f1']:.2f}"
                f"@{x['best_f1_conf']:.2f} {x['bias_px']:+.2f} {x.get('bias_r', float('nan')):+.3f} "
                f"{x['n_kept'] / max(x['frames'], 1):5.0f}")
    return f"{name:<28s}{r['n_care'] / max(r['frames'], 1):5.0f}  {part(r)}" + (f"  | {part(b)}" if b else "")


def report(results: dict, before: dict | None) -> None:
    head = "strict DR/FDR  Q   lenient    AP  bestF1@c  bias  /r     kept"
    for mode in MODES:
        if mode not in results:
            continue
        print(f"\nSun direction {mode}:")
        print(f"{'condition':<28s}{'care':>5s}  {head}" + (f"  | before: {head}" if before else ""))
        for name, r in results[mode]["conditions"].items():
            b = before.get(mode, {}).get("conditions", {}).get(name) if before else None
            print(_row(name, r, b))
        b = before.get(mode, {}).get("pooled") if before else None
        print(_row("pooled", results[mode]["pooled"], b))
    print(f"\nload: {results['uptime']}")


def tune(groups: dict, nav: NavConfig, det: BaselineDetector) -> None:
    """Per operating point (rule, global threshold): pooled strict F1 / quality / FDR / DR and
    the mean and worst per-condition strict quality (pooled quality = F1 / (2 - F1): the
    same optimum as F1)."""
    print(f"{'rule':>12s} {'min_conf':>8s}  {'F1':>5s} {'Q':>5s} {'FDR':>5s} {'DR':>5s}  {'meanQ':>5s} {'minQ':>5s}  worst")
    for rule, thr in TUNE_POINTS:
        cfg = det.config.model_copy(update={"min_confidence": thr, "keep_rule": rule})
        tot, qs = np.zeros(3), {}
        for name, items in groups.items():
            c = np.zeros(3)
            for d, labels, _, _ in items:
                kept = d.subset(np.flatnonzero(operating_point(d.confidence, cfg)))
                sc = score_frame(kept, labels, setting="strict", config=nav)
                c += (sc.tp, sc.fp, sc.fn)
            tot += c
            qs[name] = rates(*c)["quality"]
        r = rates(*tot)
        worst = min(qs, key=lambda k: qs[k])
        print(f"{rule:>12s} {thr:8.2f}  {r['f1']:.3f} {r['quality']:.3f} {r['false_detection_rate']:.3f} "
              f"{r['detection_rate']:.3f}  {np.nanmean(list(qs.values())):.3f} {qs[worst]:.3f}  {worst}", flush=True)


def _value(text: str):
    """A --set value: JSON (numbers, lists) where it parses, else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, nargs="+", default=[0, 1, 2, 3, 4],
                   help="frame indices (terrain seeds) per swept value to evaluate")
    p.add_argument("--cache", type=Path, default=Path("/tmp/det_sweep_cache"))
    p.add_argument("--only", default="", help="substring filter on sweep names")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--json", type=Path)
    p.add_argument("--before", type=Path)
    p.add_argument("--tune", action="store_true", help="print the global-threshold table (Sun given)")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="detector config overrides (JSON values), e.g. min_confidence=0.8")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    nav = NavConfig()
    over = {k: _value(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    det = BaselineDetector(nav.detector.model_validate({**nav.detector.model_dump(), **over}))
    # every candidate is detected (and cached) once; the operating point is applied afterwards
    cand = BaselineDetector(det.config.model_copy(update=CANDIDATES))
    key = detector_key(cand)
    results: dict = {"frames": a.frames, "detector": det.config.model_dump()}
    for mode in a.modes if not a.tune else ["given"]:
        groups = {}
        for sweep, (folder, column, short) in SWEEPS.items():
            if a.only not in sweep or not Path(folder).is_dir():
                continue
            for value, paths in sweep_frames(folder, column, set(a.frames)).items():
                groups[f"{sweep} {short}={value}"] = [all_candidates(cand, pth, mode, a.cache, key) for pth in paths]
        if a.tune:
            tune(groups, nav, det)
            return
        conds = {name: evaluate(items, nav, det) for name, items in groups.items()}
        pooled = evaluate([it for items in groups.values() for it in items], nav, det)
        results[mode] = {"conditions": conds, "pooled": pooled}
    results["uptime"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    before = json.loads(a.before.read_text()) if a.before else None
    report(results, before)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
