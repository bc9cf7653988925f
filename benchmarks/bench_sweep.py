"""Benchmark: where a sweep frame's time goes, with and without the shared terrain cache.

Runs the first ``--points`` points x ``--frames`` frames of a sweep (default the thesis's
sun-elevation sweep, ``configs/sweeps/sun_elevation.yaml``: 512 x 512, 1 spp) in this
process, in the order the sweep's workers run them (frame k of every point together), once
with a :class:`lunarsim.datasets.sequence.TerrainCache` shared by the frames (what a sweep
worker does) and once with a fresh cache per frame (every frame rebuilds its world, patch,
mesh and Mitsuba scene). One warm-up frame first (imports, numba and drjit kernel caches).

Per stage it prints the median over the frames [s] and the ratio without / with the cache:

``plan``        world, trajectory and patch schedule (``_build_plan``; shared: only the Sun)
``static``      catalog, truth and navigation-sensor tables (``produce_static``)
``scene``       terrain patch, crater catalog, mesh and Mitsuba scene (``_renderer``)
``render``      radiance (Mitsuba); ``ground_truth``, ``labels``, ``sensor`` (EMVA)
``write``       frame files (PNG, EXR, CSV)
``generate``    the whole one-frame dataset (``_ensure_dataset``)
``detect``      baseline crater detector; ``match`` crater matching and the position fix

The machine is shared: the load average before and after is printed; compare runs made at
the same load.

Measured (2-core reference machine, load average 0.65 -> 1.20, 3 points x 2 frames): per
frame, generate 1.16 s with the cache vs 3.77 s without (x3.2: plan 0.000 vs 0.60 s, static
tables 0.006 vs 1.69 s, terrain + scene 0.001 vs 0.73 s, ground truth 0.08 vs 0.18 s; render
0.07, labels 0.13, sensor 0.02, files 0.11 s either way); detection 0.05 s and matching 1.6 s
per frame are unchanged, so a frame takes 3.8 s vs 6.1 s. (The no-cache column still reuses
the relief calibration of terrain.world's per-process cache: a sweep worker's first frame of a
new seed costs more, 20 s median in the full sun-elevation sweep at load 5-9.)

Run: ``nice .venv/bin/python benchmarks/bench_sweep.py [--points 3 --frames 2]``.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

SWEEP = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "sun_elevation.yaml"
STAGES = ("plan", "static", "scene", "render", "ground_truth", "labels", "sensor", "write", "generate",
          "detect", "match")


def _timed(times: dict[str, float], name: str, f):
    @functools.wraps(f)
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            times[name] += time.perf_counter() - t0

    return wrapper


def instrument(times: dict[str, float]) -> None:
    """Wrap the stage functions (this benchmark process only) so each adds its wall time."""
    from lunarsim.datasets import sequence, writer
    from lunarsim.nav import detector, evaluate, sweep
    from lunarsim.render import renderer, sensor

    sequence._build_plan = _timed(times, "plan", sequence._build_plan)
    P = sequence.SequenceProducer
    P.produce_static = _timed(times, "static", P.produce_static)
    P._renderer = _timed(times, "scene", P._renderer)
    R = renderer.Renderer
    R.render = _timed(times, "render", R.render)
    R.ground_truth = _timed(times, "ground_truth", R.ground_truth)
    R.labels = _timed(times, "labels", R.labels)
    sensor.Sensor.capture = _timed(times, "sensor", sensor.Sensor.capture)
    writer.write_frame = _timed(times, "write", writer.write_frame)
    sweep._ensure_dataset = _timed(times, "generate", sweep._ensure_dataset)
    detector.BaselineDetector.detect = _timed(times, "detect", detector.BaselineDetector.detect)
    evaluate.match_frame = _timed(times, "match", evaluate.match_frame)


def run(sweep_file: Path, points: int, frames: int, *, shared: bool, out: Path, sets: list[str],
        times: dict[str, float]) -> list[dict]:
    """Per-frame stage times of the first ``points`` x ``frames`` of a sweep (``times``: the
    dict :func:`instrument` fills)."""
    from lunarsim.datasets.cache import TerrainCache
    from lunarsim.datasets.producer import DEFAULT_PRODUCER, load_producer
    from lunarsim.nav import sweep as sw

    s = sw.load_sweep(sweep_file, [f"frames_per_point={frames}", *sets])
    sw._prepare_dir(out, s.doc(), force=True)
    todo = [(i, f) for f in range(frames) for i in range(min(points, len(s.points)))]  # as run_sweep
    tasks = sw._groups(s, out, todo, None)
    producer = load_producer(s.config.producer or DEFAULT_PRODUCER)  # the one generate uses here
    producer.cache = TerrainCache()
    per_frame = []
    for b in sw._bundles(tasks, 1):
        for t in b:
            if not shared:
                producer.cache = TerrainCache(0)
            times.clear()
            t0 = time.perf_counter()
            sw.run_group(t)
            per_frame.append({**times, "total": time.perf_counter() - t0})
    producer.cache = TerrainCache()
    return per_frame


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", type=Path, default=SWEEP)
    ap.add_argument("--points", type=int, default=3)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="sweep-file override (PATH=VALUE)")
    a = ap.parse_args()
    from lunarsim.render import backend

    backend.init()
    times: dict[str, float] = defaultdict(float)
    instrument(times)
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        load0 = os.getloadavg()[0]
        run(a.sweep, 1, 1, shared=False, out=Path(tmp) / "warm", sets=a.set,
            times=times)  # imports, kernel caches
        res = {}
        for shared in (True, False):
            res[shared] = run(a.sweep, a.points, a.frames, shared=shared, out=Path(tmp) / f"s{int(shared)}",
                              sets=a.set, times=times)
        load1 = os.getloadavg()[0]
    n = len(res[True])
    print(f"{a.sweep.name}: {a.points} points x {a.frames} frames ({n} frames per run), "
          f"load average {load0:.2f} -> {load1:.2f} on {os.cpu_count()} cores")
    print(f"{'stage':<14}{'cache [s]':>10}{'no cache [s]':>14}{'ratio':>8}")
    for st in (*STAGES, "total"):
        m = [statistics.median(r.get(st, 0.0) for r in res[s]) for s in (True, False)]
        ratio = m[1] / m[0] if m[0] > 0 else float("nan")
        print(f"{st:<14}{m[0]:>10.3f}{m[1]:>14.3f}{ratio:>8.2f}")
    tot = [sum(r["total"] for r in res[s]) for s in (True, False)]
    print(f"{'sum of totals':<14}{tot[0]:>10.2f}{tot[1]:>14.2f}{tot[1] / tot[0]:>8.2f}")


if __name__ == "__main__":
    main()
