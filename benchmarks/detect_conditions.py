"""Crater detector on realistic rendered terrain, per imaging condition (issue 11, item 6).

Renders (once; cached as .npz under ``--cache``) a matrix of conditions on the default
realistic terrain -- mare 3.5 Gyr, highlands 3.9 Gyr, a young 0.5 Gyr surface; Sun at
5-70 deg; nadir and 40 deg off-nadir views; nominal and low SNR -- at 384 px (frames from
``tests/nav/nav_render.py``), runs the detector with the Sun direction known (as a flight
system knows it) and prints per condition:

* DR / FDR at the strict and lenient settings (``lunarsim.nav.scoring``, labels >= 10 px);
* the centre bias along the Sun axis [px] of the lenient matches (negative: towards the
  anti-sun side), median and mean;
* how well the confidence separates true from false detections: the AUC (probability that a
  random TP scores above a random FP) at the strict setting and at the lenient one (there an
  FP matches no crater at all: a relief dip, an albedo patch or noise), and the precision / recall of the
  detections kept at confidence thresholds;
* detection times (median after warm-up) on real 512^2 and 1024^2 frames, with the load.

    .venv/bin/python benchmarks/detect_conditions.py --json out/detect_after.json
    .venv/bin/python benchmarks/detect_conditions.py --before out/detect_before.json

``--before`` prints a saved run (e.g. of the previous detector) beside this one. Seeds:
``--seeds`` (default 0 1 2; the detector was tuned on other seeds, 10 and 11).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "nav"))

import numpy as np  # noqa: E402
from nav_render import Condition, cached_frame  # noqa: E402

from lunarsim.nav.config import NavConfig  # noqa: E402
from lunarsim.nav.detector import BaselineDetector  # noqa: E402
from lunarsim.nav.scoring import score_frame, summarise  # noqa: E402

C = Condition
MATRIX = [
    *(C("mare", el) for el in (5.0, 15.0, 30.0, 45.0, 70.0)),
    *(C("highlands", el) for el in (5.0, 15.0, 30.0, 45.0, 70.0)),
    *(C("young", el) for el in (15.0, 45.0, 70.0)),
    C("mare", 15.0, 40.0), C("mare", 45.0, 40.0), C("highlands", 30.0, 40.0),
    C("mare", 15.0, snr="low"), C("mare", 45.0, snr="low"), C("mare", 70.0, snr="low"),
    C("highlands", 30.0, snr="low"),
]  # fmt: skip
THRESHOLDS = (0.3, 0.5, 0.7)


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a random positive scores above a random negative), ties counted half (Mann-Whitney U)."""
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    from scipy.stats import mannwhitneyu

    return float(mannwhitneyu(pos, neg).statistic / (pos.size * neg.size))


def evaluate(frames, detector: BaselineDetector, nav: NavConfig) -> dict:
    """Pooled scores of ``frames`` (RealFrame list): rates, bias, confidence separation."""
    out: dict = {}
    along, conf_tp, conf_fp, conf_ltp, conf_lfp = [], [], [], [], []
    for setting in ("strict", "lenient"):
        scores = []
        for f in frames:
            d = detector.detect(f.dn, f.meta())
            s = score_frame(d, f.labels, setting=setting, config=nav)
            scores.append(s)
            tp = np.flatnonzero(s.det_status == 1)
            if setting == "lenient":  # centre offsets along the Sun axis
                lu, lv = f.labels["u_px"][s.det_label[tp]], f.labels["v_px"][s.det_label[tp]]
                along.append((d.u_px[tp] - lu) * f.sun_dir_px[0] + (d.v_px[tp] - lv) * f.sun_dir_px[1])
                conf_ltp.append(d.confidence[tp])
                conf_lfp.append(d.confidence[s.det_status == 0])
            else:
                conf_tp.append(d.confidence[tp])
                conf_fp.append(d.confidence[s.det_status == 0])
        m = summarise(scores, nav)
        out[setting] = {k: m[k] for k in ("tp", "fp", "fn", "detection_rate", "false_detection_rate",
                                          "quality", "centre_err_px_median", "radius_err_px_median")}
    a = np.concatenate(along) if along else np.zeros(0)
    out["bias_px_median"] = float(np.median(a)) if a.size else float("nan")
    out["bias_px_mean"] = float(np.mean(a)) if a.size else float("nan")
    ctp, cfp = np.concatenate(conf_tp), np.concatenate(conf_fp)
    out["confidence_auc"] = auc(ctp, cfp)
    out["confidence_auc_lenient"] = auc(np.concatenate(conf_ltp), np.concatenate(conf_lfp))
    out["confidence_tp_mean"] = float(ctp.mean()) if ctp.size else float("nan")
    out["confidence_fp_mean"] = float(cfp.mean()) if cfp.size else float("nan")
    out["confidence"] = {}
    n_care = out["strict"]["tp"] + out["strict"]["fn"]
    for t in THRESHOLDS:
        k_tp, k_fp = int((ctp >= t).sum()), int((cfp >= t).sum())
        out["confidence"][f"{t:g}"] = {"precision": k_tp / max(k_tp + k_fp, 1), "recall": k_tp / max(n_care, 1)}
    return out


def timings(cache: str, repeat: int, config) -> dict:
    """Median detection time [ms] on real 512^2 and 1024^2 frames (after one warm-up)."""
    res = {"load_before": os.getloadavg()[0]}
    for size in (512, 1024):
        frames = [cached_frame(C("mare", el, size_px=size, fov_deg=30.0 * size / 384), 0, cache)
                  for el in (15.0, 45.0)]
        det = BaselineDetector(config)
        ms = []
        for f in frames:
            det.detect(f.dn, f.meta())
            for _ in range(repeat):
                t0 = time.perf_counter()
                det.detect(f.dn, f.meta())
                ms.append(1e3 * (time.perf_counter() - t0))
        res[f"{size}"] = {"median_ms": statistics.median(ms), "min_ms": min(ms), "n": len(ms)}
    res["load_after"] = os.getloadavg()[0]
    res["uptime"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    return res


def _fmt(r: dict | None, key: str) -> str:
    if r is None:
        return " " * 23
    s, le = r["strict"], r["lenient"]
    if key == "rates":
        return (f"{s['detection_rate']:.2f}/{s['false_detection_rate']:.2f}  "
                f"{le['detection_rate']:.2f}/{le['false_detection_rate']:.2f}")
    return f"{r['bias_px_median']:+5.2f} {r['confidence_auc']:.2f}"


def report(results: dict, before: dict | None) -> None:
    print("condition                         labels   strict DR/FDR lenient   bias  AUC"
          + ("  | before: strict  lenient   bias  AUC" if before else ""))
    for name, r in results["conditions"].items():
        b = before["conditions"].get(name) if before else None
        n = r["strict"]["tp"] + r["strict"]["fn"]
        line = f"{name:<34s}{n:5d}   {_fmt(r, 'rates')}  {_fmt(r, 'bias')}"
        if before:
            line += f"  | {_fmt(b, 'rates')}  {_fmt(b, 'bias') if b else ''}"
        print(line)
    for tag, res in (("now", results), ("before", before)):
        if res is None:
            continue
        t = res.get("timings")
        if t:
            print(f"timing ({tag}): 512^2 median {t['512']['median_ms']:.0f} ms, 1024^2 median "
                  f"{t['1024']['median_ms']:.0f} ms (load {t['load_before']:.2f} -> {t['load_after']:.2f}; {t['uptime']})")
        pooled = res.get("pooled")
        if pooled:
            print(f"pooled ({tag}): strict DR {pooled['strict']['detection_rate']:.3f} FDR "
                  f"{pooled['strict']['false_detection_rate']:.3f}, lenient DR {pooled['lenient']['detection_rate']:.3f} "
                  f"FDR {pooled['lenient']['false_detection_rate']:.3f}; bias median {pooled['bias_px_median']:+.2f} px "
                  f"mean {pooled['bias_px_mean']:+.2f} px; confidence AUC strict {pooled['confidence_auc']:.3f} lenient "
                  f"{pooled.get('confidence_auc_lenient', float('nan')):.3f} "
                  f"(TP {pooled['confidence_tp_mean']:.2f} vs FP {pooled['confidence_fp_mean']:.2f}); "
                  + ", ".join(f"conf>={k}: P {v['precision']:.2f} R {v['recall']:.2f}" for k, v in pooled['confidence'].items()))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", default="/tmp/detect_frames")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--json", type=Path)
    p.add_argument("--before", type=Path)
    p.add_argument("--only", default="", help="substring filter on condition names")
    p.add_argument("--no-timing", action="store_true")
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="detector config overrides, e.g. method=pairs (the original baseline)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    nav = NavConfig()
    over = dict(kv.split("=", 1) for kv in a.set)
    det = BaselineDetector(nav.detector.model_validate({**nav.detector.model_dump(), **over}))
    results: dict = {"seeds": a.seeds, "detector": det.config.model_dump(), "conditions": {}}
    allf = []
    for cond in MATRIX:
        if a.only not in cond.name:
            continue
        frames = [cached_frame(cond, s, a.cache) for s in a.seeds]
        allf += frames
        results["conditions"][cond.name] = evaluate(frames, det, nav)
    results["pooled"] = evaluate(allf, det, nav)
    if not a.no_timing:
        results["timings"] = timings(a.cache, a.repeat, det.config)
    before = json.loads(a.before.read_text()) if a.before else None
    report(results, before)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
