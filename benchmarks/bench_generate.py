"""Benchmark: end-to-end dataset generation (trajectory -> terrain -> render -> sensor -> labels
-> files) with the real producer, on 1 and 2 pool workers, the default choice and Dask.

Cases
-----
small
    The demo descent at 128 x 128, 8 frames: the job where spawning workers used to cost more
    than it gains (issue 12: 1 worker 15 s, 2 workers 56 s, Dask 71 s on 2 cores).
demo
    The built-in demo scenario (512 x 512, 30 frames, motion blur, labels).
descent-1024
    The same descent at 1024 x 1024, 16 spp, every ground-truth layer, ``--frames`` frames.

Each run is a fresh subprocess (``lunarsim generate``), after one warm-up run that fills the
drjit kernel cache. For each executor it reports the wall time, frames per second, the CPU
time of the whole process tree and the peak resident memory of the largest process
(``ru_maxrss`` of the children), with the load average before the run: on a shared machine
compare runs made at the same load.

Run: ``.venv/bin/python benchmarks/bench_generate.py [--cases small,demo] [--frames 8]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo.yaml"
ALL_LAYERS = "[radiance,range,depth,normal,position,incidence,emission,shadow,crater_id]"

#: executor label -> extra ``lunarsim generate`` arguments
EXECUTORS = {
    "1 worker": ["--workers", "1"],
    "2 workers": ["--workers", "2"],
    "default": [],
    "Dask 2": ["--scheduler", "local", "--workers", "2"],
}


def run(sets: list[str], extra: list[str], out: Path) -> dict[str, float]:
    """Wall time, CPU time, peak RSS of the largest process and frames of one `lunarsim generate`."""
    argv = [sys.executable, "-m", "lunarsim", "generate", str(DEMO), "-o", str(out), "-q", "--force", *extra]
    for s in sets:
        argv += ["--set", s]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    n = len(json.loads((out / "manifest.json").read_text())["frames"])
    return {"wall_s": wall, "cpu_s": cpu, "peak_mib": max(after.ru_maxrss, before.ru_maxrss) / 1024.0, "frames": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="small,demo")
    ap.add_argument("--executors", default=",".join(EXECUTORS), help=f"subset of {list(EXECUTORS)}")
    ap.add_argument("--frames", type=int, default=8, help="frames of the 1024^2 case")
    args = ap.parse_args()
    cases = {
        "small": ["camera.width_px=128", "camera.height_px=128", "trajectory.images.count=8"],
        "demo": [],
        "descent-1024": ["camera.width_px=1024", "camera.height_px=1024", "render.spp=16",
                         f"output.layers={ALL_LAYERS}", f"trajectory.images.count={args.frames}",
                         "output.patches.max_cells=2049"],
    }  # fmt: skip
    print(f"end-to-end generation, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(","):
            sets = cases[name]
            run(sets + ["trajectory.images.count=1"], ["--workers", "1"], Path(tmp) / "warm")  # kernel cache
            for label in args.executors.split(","):
                load = os.getloadavg()[0]
                r = run(sets, EXECUTORS[label], Path(tmp) / f"{name}-{label.replace(' ', '_')}")
                print(f"  {name:<13} {label:<10} {r['frames']:3d} frames in {r['wall_s']:6.1f} s = "
                      f"{r['frames'] / r['wall_s']:5.2f} frames/s (CPU {r['cpu_s']:6.1f} s, peak RSS of the "
                      f"largest process {r['peak_mib']:,.0f} MiB, load {load:.1f})", flush=True)


if __name__ == "__main__":
    main()
