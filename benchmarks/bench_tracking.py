"""Feature tracking speed (and, given a dataset, its scores): ms per frame of the baseline KLT.

Synthetic frames: a smoothed random texture (12-bit DN) zoomed 2 % and shifted ~(3, 2) px
per frame (a descent), so every stage runs: detection, frame-to-frame and warped-anchor
Kanade-Lucas, forward-backward check, RANSAC, template NCC, replenishment. Prints, per size,
the median and 90th percentile wall time of ``KltTracker.step`` after a warm-up (the first
frame, detection only, is not counted), the mean number of tracks, the load average, and the
OpenCV thread count. With ``--dataset DIR`` it also runs ``track_dataset`` on it and prints
the tracking scores (summary of :mod:`lunarsim.nav.tracking`).

    .venv/bin/python benchmarks/bench_tracking.py [--frames 20] [--sizes 512 1024] [--dataset DIR]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import cv2
import numpy as np
from scipy import ndimage as ndi

from lunarsim.nav.tracking import KltTracker, TrackerConfig, summary_table, track_dataset


def frames(size: int, n: int, rng):
    """``n`` uint16 frames of a zooming, translating texture."""
    g = ndi.gaussian_filter(rng.normal(size=(size, size)), 2.0).astype(np.float32)
    g = (g - g.min()) / np.ptp(g) * 3000.0 + 400.0
    c = (size - 1) / 2
    for k in range(n):
        s = 1.02**k
        a = np.array([[s, 0, (1 - s) * c + 3.0 * k], [0, s, (1 - s) * c + 2.0 * k]], np.float32)
        yield cv2.warpAffine(g, a, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).astype(
            np.uint16)


def bench(size: int, n: int, config: TrackerConfig, rng) -> dict:
    tr = KltTracker(config)
    times, counts = [], []
    for k, img in enumerate(frames(size, n, rng)):
        t0 = time.perf_counter()
        ft = tr.step(img, float(k))
        if k >= 2:  # frame 0: detection only; frame 1: warm-up
            times.append(time.perf_counter() - t0)
            counts.append(len(ft))
    return {"size": size, "median_ms": 1e3 * statistics.median(times),
            "p90_ms": 1e3 * float(np.percentile(times, 90)), "tracks": float(np.mean(counts))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--max-features", type=int, default=300)
    ap.add_argument("--dataset", default=None, help="also score the baseline on this dataset")
    ap.add_argument("--predict", action="store_true", help="with --dataset: truth prediction")
    args = ap.parse_args(argv)
    cfg = TrackerConfig(max_features=args.max_features)
    rng = np.random.default_rng(0)
    print(f"load average {os.getloadavg()}, cv2 {cv2.__version__} threads {cv2.getNumThreads()}, "
          f"max_features {cfg.max_features}")
    for size in args.sizes:
        r = bench(size, args.frames, cfg, rng)
        print(f"{size:5d}^2: {r['median_ms']:7.1f} ms/frame median, {r['p90_ms']:7.1f} ms p90, "
              f"{r['tracks']:.0f} tracks")
    if args.dataset:
        res = track_dataset(args.dataset, config=cfg, predict=args.predict)
        print(f"{args.dataset}: baseline{' with truth prediction' if args.predict else ''}")
        print(summary_table(res["summary"]))
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
