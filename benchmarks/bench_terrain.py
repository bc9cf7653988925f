"""Terrain benchmark: seconds and peak memory of two reference patches.

1. 4097 x 4097 nodes at 1 m (4.1 km) with every crater >= 2 m stamped (default mare config:
   visible and ghost craters, boulders, maturity albedo);
2. 2049 x 2049 nodes at 50 m covering 102 km.

Each run is a fresh process (``--child``): one warm-up patch on another world (compiled kernels
from numba's cache, profile tables, imports), then a fresh World whose relief calibration
(``roughness``: the crater-only calibration patches, once per world) and patch are timed
separately (the crater cells are regenerated). Printed per case: the median wall time of the
patch and of the calibration over ``--repeat`` runs (seeds 1, 2, ...), the largest peak RSS of
those processes (ru_maxrss: imports + warm-up + calibration + patch), and, from one extra run of
seed 1 under tracemalloc (which slows numpy a lot, so it is never timed), the peak of the traced
allocations.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

CASES = (("4097^2 @ 1 m, craters >= 2 m", 4097, 1.0), ("2049^2 @ 50 m (102 km)", 2049, 50.0))


def child(n: int, res: float, seed: int, trace: bool) -> dict:
    """One timed patch in this process; returns seconds, peak RSS and (traced) peak [GiB]."""
    from lunarsim.terrain import World

    World({}, 0).patch((0.0, 0.0), 256.0, 1.0)  # warm-up: kernels, profile tables, imports
    w = World({}, seed)
    t = time.perf_counter()
    w._ready()  # the relief calibration (once per world)
    cal = time.perf_counter() - t
    if trace:
        import tracemalloc

        tracemalloc.start()
    t = time.perf_counter()
    c = time.process_time()
    p = w.patch((0.0, 0.0), (n - 1) * res, res)
    out = dict(seconds=time.perf_counter() - t, cpu_seconds=time.process_time() - c, calibration_seconds=cal,
               craters=int(p.lod["craters"]), boulders=int(p.lod["boulders"]))
    if trace:
        out["traced_peak_gib"] = tracemalloc.get_traced_memory()[1] / 2**30
        tracemalloc.stop()
    out["max_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return out


def run_child(n: int, res: float, seed: int, trace: bool = False) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", str(n), str(res), str(seed)] + (["--trace"] if trace else [])
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--child", nargs=3, metavar=("N", "RES", "SEED"))
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--no-trace-run", action="store_true", help="skip the tracemalloc run")
    args = ap.parse_args()
    if args.child:
        n, res, seed = args.child
        print(json.dumps(child(int(n), float(res), int(seed), args.trace)))
        return
    for name, n, res in CASES:
        out = [run_child(n, res, 1 + k) for k in range(args.repeat)]
        secs = [o["seconds"] for o in out]
        line = (f"{name}: median {statistics.median(secs):.2f} s over {args.repeat} "
                f"(min {min(secs):.2f}, max {max(secs):.2f}; cpu median {statistics.median(o['cpu_seconds'] for o in out):.2f} s), "
                f"relief calibration median {statistics.median(o['calibration_seconds'] for o in out):.2f} s, "
                f"peak RSS {max(o['max_rss_gib'] for o in out):.2f} GiB, craters stamped {out[0]['craters']}, "
                f"boulders {out[0]['boulders']}")
        if not args.no_trace_run:
            line += f", tracemalloc peak {run_child(n, res, 1, trace=True)['traced_peak_gib']:.2f} GiB"
        print(line, flush=True)


if __name__ == "__main__":
    main()
