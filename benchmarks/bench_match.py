"""Crater matching + absolute fix: seconds per frame (median after warm-up).

Two modes:

* ``DATASET`` given: the frames of a lunarsim dataset (e.g. ``lunarsim demo``'s
  ``OUT/dataset``), detected once with the baseline detector of the dataset's nav section,
  then matched as ``lunarsim score --match`` does (:func:`lunarsim.nav.evaluate.match_frame`:
  perturbed true pose, the dataset's catalog);
* no dataset: synthetic crater fields (the generator of ``tests/nav/test_matching_pose.py``)
  seen by a 60 deg 1024^2 camera, the predicted pose off by 100 m and 1 deg.

Prints per frame the detections, candidates, matches and time, and the median. ``--save
FILE`` writes the per-frame times and results (matched pairs, fix, covariance) as JSON;
``--baseline FILE`` compares with such a file: speed-up of the medians and whether every
frame's accepted matches and fix are the same. Run the baseline with the code before a change,
e.g. from another worktree's environment with this script.

    .venv/bin/python benchmarks/bench_match.py [DATASET] [--frames N] [--repeat 3]
        [--save after.json] [--baseline before.json] [--set stop_confidence=0]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "nav"))

import numpy as np  # noqa: E402


def _record(res, dets_n: int, times: tuple[list[float], list[float]], err_m: float) -> dict:
    return {"detections": dets_n, "candidates": int(res.n_candidates), "matches": int(res.n_matches),
            "time_s": statistics.median(times[0]), "times_s": times[0], "cpu_s": statistics.median(times[1]),
            "success": bool(res.success),
            "quality": res.quality, "reason": res.reason,
            "pairs": [[int(d), int(k)] for d, k in zip(res.det_index, res.catalog_index, strict=True)],
            "position_site": None if res.position_site is None else [float(x) for x in res.position_site],
            "covariance": None if res.covariance is None else np.asarray(res.covariance).tolist(),
            "position_error_m": err_m}


def _timed(fn, repeat: int):
    """(last result, ([wall s], [cpu s])) of ``repeat`` calls after a warm-up (0: the warm-up itself)."""
    ts, cs, out = [], [], None
    for i in range(repeat + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        if i > 0 or repeat == 0:
            ts.append(time.perf_counter() - t0)
            cs.append(time.process_time() - c0)
    return out, (ts, cs)


def dataset_frames(path: str, frames: int | None, repeat: int, sets: dict | None = None) -> list[dict]:
    """Per-frame records of matching the frames of the dataset at ``path`` (``sets``: nav.matching
    fields to override, as strings)."""
    from lunarsim.datasets import open_dataset
    from lunarsim.nav.detector import BaselineDetector
    from lunarsim.nav.evaluate import _CatalogPf, frame_meta, match_frame
    from lunarsim.render.camera import Camera

    ds = open_dataset(path)
    cfg = ds.scenario.nav
    if sets:
        m = type(cfg.matching).model_validate({**cfg.matching.model_dump(), **sets})
        cfg = cfg.model_copy(update={"matching": m})
    det = BaselineDetector(cfg.detector)
    catalog_pf = _CatalogPf(ds.crater_catalog(), ds.scenario.render.label_min_depth_to_diameter)
    camera = Camera.from_config(ds.scenario.camera)
    pe, ae = cfg.matching.pose_error_m, cfg.matching.attitude_error_deg
    out = []
    for pos in range(len(ds) if frames is None else min(frames, len(ds))):
        frame = ds[pos]
        dets = det.detect(frame.image, frame_meta(frame.record, ds.scenario))

        def run(dets=dets, frame=frame):
            return match_frame(dets, frame.record, catalog_pf, camera, cfg, ds.scenario.seed, frame.index,
                               pose_error_m=pe, attitude_error_deg=ae)

        (res, p_true), ts = _timed(run, repeat)
        err = float(np.linalg.norm(res.position_site - p_true)) if res.success else math.nan
        out.append({"frame": int(frame.index), **_record(res, len(dets), ts, err)})
        print(f"  frame {frame.index:3d}: {len(dets):4d} detections, {res.n_candidates:5d} candidates, "
              f"{res.n_matches:4d} matches ({res.reason or res.quality}), error {err:7.2f} m, "
              f"{1e3 * statistics.median(ts[0]):7.1f} ms wall, {1e3 * statistics.median(ts[1]):7.1f} ms cpu", flush=True)
    return out


def synthetic_frames(repeat: int) -> list[dict]:
    """Per-frame records of matching two synthetic 1024^2 frames (1500 and 3000 craters)."""
    from test_matching_pose import crater_field, observe, perturbed

    from lunarsim.nav.matching import match_craters
    from lunarsim.render.camera import Camera, Pose

    cam = Camera.from_fov(1024, 1024, math.radians(60.0))
    out = []
    for seed, alt, off, n in ((0, 5000.0, 0.0, 1500), (1, 3000.0, 30.0, 3000)):
        rng = np.random.default_rng(seed)
        geom = crater_field(rng, n=n, half_m=1.5 * alt)
        truth = Pose.from_view([0.0, 0.0, 0.0], alt, math.radians(off), 0.3)
        dets, _, _ = observe(geom, cam, truth, rng, n_false=40)
        pred = perturbed(truth, rng, 100.0, math.radians(1.0))

        def run(seed=seed, geom=geom, dets=dets, pred=pred):
            return match_craters(dets, geom, cam, pred, position_sigma_m=100.0,
                                 attitude_sigma_rad=math.radians(1.0), rng=seed)

        res, ts = _timed(run, repeat)
        err = float(np.linalg.norm(res.position_site - truth.position_site)) if res.success else math.nan
        out.append({"frame": seed, **_record(res, len(dets), ts, err)})
        print(f"  alt {alt:.0f} m off-nadir {off:.0f} deg: {len(dets)} detections, {len(geom)} catalog craters, "
              f"{res.n_candidates} candidates, {res.n_matches} matches, error {err:.2f} m, "
              f"{1e3 * statistics.median(ts[0]):.1f} ms wall, {1e3 * statistics.median(ts[1]):.1f} ms cpu", flush=True)
    return out


def compare(rows: list[dict], base: list[dict]) -> None:
    """Print the speed-up of the median time and the frames whose results differ."""
    by = {r["frame"]: r for r in base}
    same, diff = 0, []
    for r in rows:
        b = by.get(r["frame"])
        if b is None:
            continue
        eq = r["pairs"] == b["pairs"] and r["success"] == b["success"] and r["quality"] == b["quality"]
        if eq and r["position_site"] is not None:
            eq = np.allclose(r["position_site"], b["position_site"], rtol=0, atol=1e-6) and np.allclose(
                r["covariance"], b["covariance"], rtol=1e-6, atol=1e-12)
        same += eq
        if not eq:
            diff.append(r["frame"])
    pairs = [(r, by[r["frame"]]) for r in rows if r["frame"] in by]
    for key in ("time_s", "cpu_s"):
        t, tb = (statistics.median(p[i][key] for p in pairs) for i in (0, 1))
        print(f"{key[:-2]}: baseline median {1e3 * tb:.1f} ms -> {1e3 * t:.1f} ms ({tb / t:.1f}x)")
    print(f"{same} frames with the same matches and fix, differing: {diff or 'none'}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dataset", nargs="?", help="dataset directory (default: synthetic frames)")
    p.add_argument("--frames", type=int, help="first N frames of the dataset")
    p.add_argument("--repeat", type=int, default=3, help="timed runs per frame after one warm-up (0: time the warm-up)")
    p.add_argument("--save", help="write the per-frame records to this JSON file")
    p.add_argument("--baseline", help="JSON file of an earlier --save to compare with")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a nav.matching field of the dataset's scenario (repeatable)")
    a = p.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    sets = dict(x.split("=", 1) for x in a.set)
    rows = dataset_frames(a.dataset, a.frames, a.repeat, sets) if a.dataset else synthetic_frames(a.repeat)
    ts, cs = [r["time_s"] for r in rows], [r["cpu_s"] for r in rows]
    print(f"median {1e3 * statistics.median(ts):.1f} ms wall (max {1e3 * max(ts):.1f}), "
          f"{1e3 * statistics.median(cs):.1f} ms cpu per frame over {len(rows)} frames; "
          f"load average {os.getloadavg()[0]:.2f}")
    if a.save:
        Path(a.save).write_text(json.dumps(rows, indent=1))
    if a.baseline:
        compare(rows, json.loads(Path(a.baseline).read_text()))


if __name__ == "__main__":
    main()
