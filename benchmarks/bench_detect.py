"""Crater detection speed on realistic frames: milliseconds per 512^2 and 1024^2 frame.

Frames: the default realistic mare terrain (3.5 Gyr) rendered and captured by
``tests/nav/nav_render.py`` (Sun 15 and 45 deg, nadir, 1000 m, the 384 px frames' 1.36 m per
pixel), cached under ``--cache``. Prints, per size, the median wall and CPU time after a
warm-up of the default detector (shading template) with the Sun direction given and
estimated, of the pairing method, the template's stages, the load average, and the strict /
lenient figures on the same frames. Aim: 250 ms per frame on 2 cores.

    .venv/bin/python benchmarks/bench_detect.py [--repeat 7] [--sizes 512 1024]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "nav"))

import numpy as np  # noqa: E402
from nav_render import Condition, cached_frame  # noqa: E402

from lunarsim.nav import detector as D  # noqa: E402
from lunarsim.nav.config import DetectorConfig, NavConfig  # noqa: E402
from lunarsim.nav.scoring import score_frame, summarise  # noqa: E402


def timed(fn, repeat):
    """Median wall and CPU (process) time [ms] of ``repeat`` calls, and the last result."""
    ts, cs = [], []
    out = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return statistics.median(ts) * 1e3, out, statistics.median(cs) * 1e3


def stages(f, cfg: DetectorConfig, repeat: int) -> None:
    """Median time of each stage of the template detector on frame ``f``."""
    img = D.log_shading(f.dn, cfg)
    noise = D.log_noise_sigma(img)
    sun = np.asarray(f.sun_dir_px)
    cand = D.template_candidates(img, sun, cfg, noise=noise)
    keep = D.suppress_overlaps(cand.u, cand.v, cand.radius, cand.strength)
    c = cand.subset(keep)
    smooth = D.gaussian_blur(img, cfg.rim_smooth_px)
    rim = D.rim_profiles(smooth, c.u, c.v, c.radius, sun, cfg)
    parts = {
        "log image": lambda: D.log_shading(f.dn, cfg),
        "noise estimate": lambda: D.log_noise_sigma(img),
        f"scale space ({len(cand)} maxima)": lambda: D.template_candidates(img, sun, cfg, noise=noise),
        f"overlaps ({len(keep)} kept)": lambda: D.suppress_overlaps(cand.u, cand.v, cand.radius, cand.strength),
        "crest profiles": lambda: D.rim_profiles(D.gaussian_blur(img, cfg.rim_smooth_px), c.u, c.v, c.radius, sun, cfg),
        "confidence": lambda: D.confidence_from_features(
            D.confidence_features(c, rim, D.lobe_means(smooth, c.u, c.v, c.radius, sun), noise, cfg),
            cfg.confidence_weights),
    }
    for name, fn in parts.items():
        w, _, cpu = timed(fn, repeat)
        print(f"    {name:<28s} {w:7.1f} ms wall {cpu:7.1f} ms cpu")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", default="/tmp/detect_frames")
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    a = p.parse_args(argv)
    nav = NavConfig()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for size in a.sizes:
        frames = [cached_frame(Condition("mare", el, size_px=size, fov_deg=30.0 * size / 384), 0, a.cache)
                  for el in (15.0, 45.0)]
        print(f"{size} x {size} realistic mare frames (Sun 15, 45 deg):")
        stages(frames[0], nav.detector, a.repeat)
        for label, cfg, given in (("template, sun given", DetectorConfig(), True),
                                  ("template, sun estimated", DetectorConfig(), False),
                                  ("pairs, sun given", DetectorConfig(method="pairs"), True)):
            det = D.BaselineDetector(cfg)
            ms, cpu = [], []
            for f in frames:
                meta = f.meta() if given else None
                det.detect(f.dn, meta)  # warm-up
                w, _, c = timed(lambda f=f, meta=meta, det=det: det.detect(f.dn, meta), a.repeat)
                ms.append(w)
                cpu.append(c)
            print(f"  detect ({label}): median {statistics.median(ms):.0f} ms wall, "
                  f"{statistics.median(cpu):.0f} ms cpu per frame ({', '.join(f'{x:.0f}' for x in ms)})")
        det = D.BaselineDetector()
        for setting in ("strict", "lenient"):
            s = summarise([score_frame(det.detect(f.dn, f.meta()), f.labels, setting=setting, config=nav)
                           for f in frames], nav)
            print(f"  {setting:>8s}: TP {s['tp']} FP {s['fp']} FN {s['fn']}  DR {s['detection_rate']:.3f} "
                  f"FDR {s['false_detection_rate']:.3f}  centre err median {s['centre_err_px_median']:.2f} px, "
                  f"radius err median {s['radius_err_px_median']:.2f} px")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
