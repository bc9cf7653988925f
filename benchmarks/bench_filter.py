"""Navigation filter timings (nav.ekf): one covariance propagation step, one update of each
kind, and a full powered descent (PDI to touchdown, ~855 s) with synthetic measurements
drawn from the truth (star tracker 5 Hz, altimeter 10 Hz, 12 tight craters and 15 tracked
features at 1 Hz). Medians after a warm-up; prints ``uptime`` for the load.

Usage: python benchmarks/bench_filter.py [--relative MODE] [--repeat N] [--duration S] [--dt S] [--alt-hz HZ]
    [--imu-error-states scale_factor,misalignment,bias_gauss_markov | none]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "nav"))

import numpy as np  # noqa: E402
from nav_filter_synthetic import (  # noqa: E402
    MODELLED,
    camera,
    descent,
    dispersed_init,
    errors,
    imu_block,
    initial_cov,
    measurements,
)

from lunarsim.datasets.config import ImuConfig  # noqa: E402
from lunarsim.nav.ekf import FilterConfig, NavigationFilter, run_filter  # noqa: E402


def _median_ms(fn, n: int) -> float:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(out)


def _unit_timings(traj, cam, icfg, j2, cfg, blk, ms, init):
    f = NavigationFilter(init, blk, cfg, icfg, cam, None, None, j2, traj.body, None)
    base = f.state.copy()
    t = [init.t]

    def step():
        t[0] += cfg.propagation_dt_s
        f._step(t[0])

    print(f"propagation step ({cfg.propagation_dt_s} s, {round(cfg.propagation_dt_s * icfg.rate_hz)} IMU samples): "
          f"{_median_ms(step, 300):.3f} ms")
    f.state = base.copy()
    f.advance(5.0)
    at5 = f.state.copy()
    by_kind = {}
    for m in ms:
        key = type(m).__name__
        if key not in by_kind and 5.0 < m.t:
            by_kind[key] = m
    feats = [m for m in ms if type(m).__name__ == "FeatureMeasurement" and m.t > 5.0]
    for key, m in sorted(by_kind.items()):
        start = at5
        if key == "FeatureMeasurement" and len(feats) > 1:  # the second image: clone / points exist
            f.state = at5.copy()
            f.advance(feats[0].t)
            f.process(feats[0], 0)
            f.advance(feats[1].t)
            start, m = f.state.copy(), feats[1]

        def one(m=m, start=start):
            f.state = start.copy()
            f.state.t = m.t
            f.process(m, 0)

        ms_med = _median_ms(one, 200) - _median_ms(lambda start=start: setattr(f, "state", start.copy()), 200)
        extra = f" ({cfg.relative_mode}, {len(m.track_id)} tracks)" if key == "FeatureMeasurement" else ""
        print(f"update {key}{extra}: {ms_med:.3f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--relative", default="epipolar", choices=["epipolar", "augmentation", "pseudo_absolute", "off"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--duration", type=float, default=None, help="seconds from PDI (default: to touchdown)")
    ap.add_argument("--dt", type=float, default=0.1, help="propagation_dt_s")
    ap.add_argument("--alt-hz", type=float, default=10.0, help="altimeter rate")
    ap.add_argument("--imu-error-states", default="scale_factor,misalignment,bias_gauss_markov",
                    help="FilterConfig.imu_error_states, comma-separated ('none': the 15-state filter)")
    args = ap.parse_args()
    traj = descent()
    cam = camera(traj)
    icfg = ImuConfig(rate_hz=200, **MODELLED)
    j2 = any(s.j2 for s in traj.segments)
    t1 = traj.t_end if args.duration is None else args.duration
    states = [] if args.imu_error_states == "none" else [x for x in args.imu_error_states.split(",") if x]
    cfg = FilterConfig(relative_mode=args.relative, altimeter_normal="sphere", propagation_dt_s=args.dt,
                       imu_error_states=states)
    print(f"filter: {15 + 6 * ('scale_factor' in states) + 12 * ('misalignment' in states) + 6 * ('bias_gauss_markov' in states)}"
          f" core states (imu_error_states={states}), relative {args.relative}, dt {args.dt} s")
    t0 = time.perf_counter()
    blk = imu_block(traj, icfg, 0.0, t1, seed=1)
    rng = np.random.default_rng(0)
    init, _ = dispersed_init(traj, 0.0, initial_cov(icfg), rng)
    ms = measurements(traj, cam, 0.0, float(blk.t[-1]), rng, features=15 if args.relative != "off" else 0,
                      alt_hz=args.alt_hz)
    print(f"inputs: {len(blk.t)} IMU samples, {len(ms)} measurement records over {blk.t[-1]:.0f} s "
          f"({time.perf_counter() - t0:.1f} s to generate)")
    _unit_timings(traj, cam, icfg, j2, cfg, blk, ms, init)
    run_filter(init, blk, ms[:50], config=cfg, imu_config=icfg, camera=cam, j2=j2)  # warm-up
    times, cpu = [], []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_filter(init, blk, ms, config=cfg, imu_config=icfg, camera=cam, j2=j2)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    e = errors(traj, res)
    n_steps = len(res.t)
    print(f"full run ({blk.t[-1]:.0f} s, {n_steps} outputs, {len(res.updates)} records, relative={args.relative}): "
          f"median {statistics.median(times):.3f} s wall, {statistics.median(cpu):.3f} s CPU "
          f"({1e3 * statistics.median(cpu) / n_steps:.3f} ms CPU per step incl. updates)")
    print(f"final errors: position {np.linalg.norm(e[-1, 3:6]):.2f} m, velocity {np.linalg.norm(e[-1, 6:9]):.3f} m/s, "
          f"attitude {np.degrees(np.linalg.norm(e[-1, 0:3])) * 3600:.1f} arcsec")
    print("uptime:", os.popen("uptime").read().strip())


if __name__ == "__main__":
    main()
