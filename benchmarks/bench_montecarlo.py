"""Behavioural Monte Carlo of the reference landing (issue 13 item 5 targets).

    nice python benchmarks/bench_montecarlo.py [--runs 100] [--workers 2] [--config YAML]
        [--out DIR] [--compare strategies|suites] [--set PATH=VALUE ...]

Prints: scene build time, per-run generation and filter times, wall time of the runs, the
touchdown position / velocity errors (3 x RMS over runs of the 3-D error, and per axis),
and the fraction of time the mean NEES of each block lies inside its two-sided 95 % bounds,
against the targets (< 100 m, < 0.1 m/s, >= 90 %, <= 60 s for 100 runs on 2 cores).
Default config: configs/montecarlo/reference_landing_fast.yaml (1 s filter step, 1 Hz star
tracker / altimeter, 0.5 Hz images). Report `uptime` with the numbers: the machine's load
changes the timings.

Measured 2026-12-22 on the 2-core box shared with other jobs, tight + epipolar, full suite,
fast preset, 100 runs, --workers 2:

=====================================  ==========  ============  =====  =====  =====  =====  ========
filter                                 pos 3s [m]  vel 3s [m/s]  NEES in: pos  vel    att    bias   runs wall
=====================================  ==========  ============  =====  =====  =====  =====  ========
7a54fe9 (15 states, inflation 1)       0.38        0.014         0.89   0.21   0.94   0.05   266 s (load 6-8)
imu_error_states all (24 extra)         0.32        0.013         0.87   0.91   0.94   0.90   192 s (load 4-5)
same, crater_map_tie white (4dc8c35)   0.32        0.013         0.867  0.907  0.939  0.898  270 s (load 4-7)
crater_map_tie repeated (default, now) 0.30        0.012         0.900  0.908  0.940  0.898  263 s (load 5-7)
=====================================  ==========  ============  =====  =====  =====  =====  ========

(scale_factor and misalignment blocks: 1.00 inside.) 3s = 3 x RMS over runs of the 3-D
touchdown error. Median CPU per run now: generation 0.21 s + filter 1.08 s (was 0.33 + 1.36 s
with 15 states; ~0.97 s filter at low load), so 100 runs on 2 free cores ~ 60-65 s CPU-bound
(+ 17-19 s scene and context, + pool start); the wall above is 2.7 x that from the other jobs.
20/40-run studies (same preset): all blocks 0.91-0.96 inside; without the IMU error states
(split fix in): velocity 0.95 but biases 0.18 (inflation 0) / velocity 0.47, biases 0.05
(inflation 1); scale factors only: velocity 0.67, biases 0.40. The over-confident approach
spike of 7a54fe9 was the split IMU sample (star tracker / altimeter between 1 s samples), fixed.
crater_map_tie (the same 100 runs, paired): the behavioural map-tie error is fixed per crater;
``white`` treats it as fresh in every image. Mean position NEES over the last 50 s 3.43 ->
3.08, overall 3.15 -> 3.11; the other windows unchanged (t - t0 in 100-150 s 3.53, 540-560 s
3.65: not map-tie; redrawing the map-tie error per image at 40 runs did not remove them in a
paired sense either). CPU of the 100 runs the same (user 175.7 s repeated at 944c195, 179.9 s white).

Speed of the whole command (``lunarsim montecarlo <fast preset> --runs 100 --workers 2``),
2026-12-22 03:15-03:24 UTC, before (91585ee) and after back to back on the 2-core box, both
under load 6-6.5 from other jobs (no idle core: the overlaps below gain little then; the
free-machine wall is ~2.5-3 x less):

==========  ===========  =========  ==========  ===================================
version     total wall   context    runs wall   CPU per run (generation + filter)
==========  ===========  =========  ==========  ===================================
91585ee     261.0 s      20.1 s     224.8 s     0.257 + 1.205 s
after       258.2 s      17.0 s     219.0 s     0.242 + 1.163 s
==========  ===========  =========  ==========  ===================================

Results: summary.json within 2.9e-9 relative (per-run errors within 1e-8 m, 4e-10 m/s,
1.2e-12 rad), from the vectorised image poses. What changed: the pool starts before the
context build (workers spawn and import while the parent builds the scene; a
ProcessPoolExecutor spawns nothing until the first submit), the context goes to each worker
once through a temporary pickle file, one BLAS thread per worker, the four figures are drawn
by the idle workers while the parent writes the tables, the scene's image poses come from
one vectorised trajectory evaluation (image truths differ from the per-image loop by
rounding only: <= 8e-16 in the rotation, 1e-12 px), one FilterConfig for the input check.
The 60 s target is not met: 100 runs x ~1.2 CPU-s / 2 cores = 60 s for the runs alone; the
per-run filter (Python overhead spread over ~1050 updates and ~1000 covariance steps) is
what remains to cut.

Compiled filter and cached context (2026-12-22 04:36-04:48 UTC, the same command back to back on
the 2-core box, load 5-7.5 from other jobs; ``cold``: an empty ``--cache-dir``, ``warm``: the
same command again):

==================  ===========  ===========  ==========  ===============================  ==============
version             total wall   context      runs wall   CPU per run (generation+filter)  user CPU total
==================  ===========  ===========  ==========  ===============================  ==============
0a62d54 (main)      377.5 s      27.1 s       320.9 s     0.269 + 1.343 s                  192.5 s
this, cold cache    140.0 s      19.5 s       97.5 s      0.241 + 0.611 s                  114.5 s
this, warm cache    154.2 s      0.16 s       136.0 s     0.231 + 0.615 s                  102.2 s
==================  ===========  ===========  ==========  ===============================  ==============

Projected on a free 2-core machine (context CPU + 100 x run CPU / 2): main 9-11 s + 80.6 s
~ 91 s; now cold 9-11 s + 42.6 s ~ 53 s, warm 0.2 s + 42.3 s ~ 43 s (plus a few seconds
of start-up and tables). The context build alone: 9.0 CPU-s cold, 0.08 CPU-s from the cache
(04:48, load 4.4). Results: summary.json within 6.8e-9 relative of main (per-run final
errors within 1.1e-9 m, 1.6e-10 m/s, 7e-11 deg; mean NEES within 1.4e-9; the same update
decisions); cold and warm bit-identical. What changed: the tight crater batch (prediction,
per-point gates, data snooping, Gauss-Newton iterations, batch gate), the epipolar update,
the generic update and the propagation step are single compiled calls
(:mod:`lunarsim.nav.kernels`), the updates work on H's non-zero columns only (S solved for
``[r, H_c]``, Joseph posterior through ``P_c``: n^2 c instead of n^2 m); the study context
(truth, scene: ~9 CPU-s, mostly the per-image crater lists and the world's tables) is kept
in a cache keyed by the scenario, the settings and a hash of the lunarsim source
(``lunarsim montecarlo --cache-dir / --no-cache``, default ~/.cache/lunarsim). What remains
per run: generation ~0.23 s (behaviour.generate), crater kernel ~0.15 s, propagation ~0.1 s,
epipolar ~0.06 s, the rest Python glue (~1000 steps, ~1050 updates).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default=str(REPO / "configs" / "montecarlo" / "reference_landing_fast.yaml"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--compare", default=None)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--scheduler", default=None, help="Dask scheduler ('local' or tcp://...), default a process pool")
    a = ap.parse_args()
    from lunarsim.config import load_scenario
    from lunarsim.nav import montecarlo as MC

    sc = load_scenario(a.config, a.sets)
    cfg = sc.nav.montecarlo.model_copy(update={"runs": a.runs})
    out = Path(a.out or tempfile.mkdtemp(prefix="bench_mc_"))
    t0 = time.perf_counter()
    if a.compare:
        MC.run_comparison(sc, cfg, out, a.compare, workers=a.workers)
        print((out / "comparison.csv").read_text())
        return
    s = MC.run_study(sc, cfg, out, workers=a.workers, scheduler=a.scheduler)
    wall = time.perf_counter() - t0
    p, v = s["final_pos_site"], s["final_vel_site"]
    load = os.getloadavg()
    times = np.array([np.load(f)["times"] for f in sorted((out / "runs").glob("run_*.npz"))])
    blocks = [b for b in MC.BLOCK_DOF if f"nees_{b}" in s]
    print(json.dumps({
        "config": a.config, "runs": a.runs, "workers": a.workers, "out": str(out),
        "scene_and_context_s": s["time_s"]["context"], "runs_wall_s": s["time_s"]["runs_wall"], "total_wall_s": wall,
        "generate_s_per_run": s["time_s"]["generate_mean"], "filter_s_per_run": s["time_s"]["filter_mean"],
        "generate_cpu_s_per_run": s["time_s"].get("generate_cpu_mean"), "filter_cpu_s_per_run": s["time_s"].get("filter_cpu_mean"),
        "cpu_bound_wall_s_runs_on_workers": a.runs * (s["time_s"].get("generate_cpu_mean", 0) + s["time_s"].get("filter_cpu_mean", 0)) / a.workers,
        "touchdown_position_3sigma_3d_m": p["three_sigma_3d_m"], "touchdown_position_3sigma_axis_m": p["three_sigma_axis_m"],
        "touchdown_velocity_3sigma_3d_m_s": v["three_sigma_3d_m_s"], "touchdown_velocity_3sigma_axis_m_s": v["three_sigma_axis_m_s"],
        "median_cpu_s_per_run": {"generate": float(np.median(times[:, 2])), "filter": float(np.median(times[:, 3]))},
        "nees_inside_fraction": {b: s[f"nees_{b}"]["inside_fraction"] for b in blocks},
        "nees_mean": {b: s[f"nees_{b}"]["mean"] for b in blocks},
        "nees_bounds": {b: s[f"nees_{b}"]["bounds"] for b in blocks},
        "targets": {"position_m": 100.0, "velocity_m_s": 0.1, "nees_inside": 0.9, "wall_s_100_runs_2_cores": 60.0},
        "loadavg": load,
    }, indent=1))
    print("uptime:", os.popen("uptime").read().strip())


if __name__ == "__main__":
    main()
