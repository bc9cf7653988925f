"""Benchmark: one frame of the demo scenario at 0, 30, 45 and 60 deg off-nadir (issue 11 item 7).

Each angle builds the frame plan and then produces frame 1 (t = 707 s: auto-exposure meters
frame 0, as every frame after the first of a dataset does) with the real producer and no
terrain cache, so the terrain, mesh and scene are built for every run. The per-stage times
come from timers wrapped around the library's functions:

plan        frame plan (trajectory, footprints, patch schedule)
terrain     ``World.patch`` of every level, or ``World.patches`` of a clipmap's (heights,
            craters, albedo)
catalog     ``World.patch_catalog`` (the craters the terrain shows)
meshing     ``HeightPatch.to_mesh`` / the clipmap's one mesh
scene       the rest of ``Renderer.__init__`` (albedo map, BSDF, Mitsuba scene and BVH)
render      ``Renderer.render`` (the frame and the auto-exposure metering render)
sensor      ``Sensor.capture``
labels      ``Renderer.ground_truth`` + ``Renderer.labels``
static      ``SequenceProducer.produce_static`` (catalog, truth, IMU, star tracker and the
            altimeter, whose terrain raycast is timed on its own as ``altimeter``)

After one warm-up frame (drjit kernel cache) every angle runs ``--repeats`` times; the
medians are printed with the ratio to the nadir frame (total, and without the plan, which a
dataset builds once) and the load average before each run. ``--frames N``: instead, frames
1..N of one plan through one producer (its terrain cache on, as ``lunarsim generate``), the
mean time per frame (terrain built once per clipmap and reused). ``--config PATH``: a
scenario YAML instead of the demo (e.g. a sweep frame's resolved scenario, its
``manifest.json`` "scenario" written as YAML), whose own image times are kept: frames
0..count-1 are produced, as ``lunarsim generate`` does.
Run: ``.venv/bin/python benchmarks/bench_oblique.py [--angles 0,30,45,60] [--repeats 2] [--frames N]
[--config PATH]``.

Measured 2026-12-22 (2 cores shared, load 5-7; one run each, back to back), the viewing-angle
sweep's frame at t = 726.06 s (1.35-1.55 km, spp 1, layers and labels), ``--config`` its
resolved scenario: before (the altimeter's horizontal ray marched 50 km over craters down to
7 m, per-level crater resolution) 0/45/60 deg 11.5 / 47.6 / 21.8 s wall (altimeter 3.7 /
36.4 / 11.8 s); after 13.7 / 12.5 / 14.2 s (0.92x / 1.04x). ``lunarsim generate`` of the same
frames, CPU (user + sys): before 15.9 / 41.4 / 26.5 s, after 17.0 / 16.7 / 19.3 s.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from collections import defaultdict
from pathlib import Path

DEMO = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"


class StageTimer:
    """Wall time per stage [s], accumulated by wrapped functions (nested stages subtracted
    from their parent where the parent is given)."""

    def __init__(self) -> None:
        self.t: dict[str, float] = defaultdict(float)
        self._undo: list = []

    def wrap(self, owner, name: str, stage: str, *, minus: tuple[str, ...] = ()) -> None:
        fn = getattr(owner, name)
        timer = self

        @functools.wraps(fn)
        def timed(*a, **k):
            inner0 = sum(timer.t[s] for s in minus)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                timer.t[stage] += dt - (sum(timer.t[s] for s in minus) - inner0)

        setattr(owner, name, timed)
        self._undo.append((owner, name, fn))

    def restore(self) -> None:
        for owner, name, fn in reversed(self._undo):
            setattr(owner, name, fn)


def instrument() -> StageTimer:
    from lunarsim.datasets import navsensors, sequence
    from lunarsim.render.renderer import Renderer
    from lunarsim.render.sensor import Sensor
    from lunarsim.terrain import clipmap, patch, world

    st = StageTimer()
    st.wrap(world.World, "patch", "terrain")
    if hasattr(world.World, "patches"):  # a clipmap's levels, their craters resolved once
        st.wrap(world.World, "patches", "terrain")
    st.wrap(world.World, "patch_catalog", "catalog")
    st.wrap(patch.HeightPatch, "to_mesh", "meshing")
    st.wrap(clipmap.Clipmap, "to_mesh", "meshing")
    st.wrap(Renderer, "__init__", "scene", minus=("meshing",))
    st.wrap(Renderer, "render", "render")
    st.wrap(Sensor, "capture", "sensor")
    st.wrap(Renderer, "ground_truth", "labels")
    st.wrap(Renderer, "labels", "labels")
    st.wrap(sequence, "_build_plan", "plan")
    st.wrap(sequence.SequenceProducer, "produce_static", "static", minus=("altimeter", "catalog", "terrain"))
    st.wrap(navsensors.Altimeter, "measure", "altimeter")
    return st


def one_frame(angle_deg: float, sets: list[str], st: StageTimer, frames: int = 1,
              config: Path | None = None) -> dict[str, float]:
    from lunarsim.config import load_scenario
    from lunarsim.datasets.cache import TerrainCache
    from lunarsim.datasets.sequence import SequenceProducer

    if config is None:
        scenario = load_scenario(DEMO, [f"trajectory.attitude.off_nadir_deg={angle_deg}", "trajectory.images.start_s=706",
                                        f"trajectory.images.count={frames + 1}", *sets])
        first = 1
    else:
        scenario = load_scenario(config, [f"trajectory.attitude.off_nadir_deg={angle_deg}", *sets])
        first, frames = 0, scenario.trajectory.images.count
    st.t.clear()
    t0 = time.perf_counter()
    prod = SequenceProducer(cache=TerrainCache(0 if frames == 1 else 2))
    ctx = prod.prepare(scenario)
    for k in range(first, first + frames):
        out = prod.produce(ctx, scenario, k)
    prod.produce_static(scenario, (first, first + frames))
    total = time.perf_counter() - t0
    r = {k: v / frames for k, v in st.t.items()}
    r["plan"] = st.t.get("plan", 0.0)
    r["total"] = (total - r["plan"]) / frames + r["plan"]
    r["patches"] = len(prod._plan(scenario)["patches"])
    r["levels"] = out.record["patch_levels"]
    r["triangles"] = len(ctx["renderer"][1].mesh.faces)
    return r


STAGES = ("plan", "terrain", "catalog", "meshing", "scene", "render", "sensor", "labels", "static", "altimeter")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--angles", default="0,30,45,60")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--frames", type=int, default=1, help="frames per run (mean per frame)")
    ap.add_argument("--set", action="append", default=[], help="extra scenario overrides")
    ap.add_argument("--config", type=Path, default=None, help="scenario YAML instead of the demo (its image times kept)")
    args = ap.parse_args()
    from lunarsim.render import backend

    backend.init(threads=1)
    st = instrument()
    angles = [float(a) for a in args.angles.split(",")]
    print(f"one {'demo' if args.config is None else args.config} frame (spp from the scenario), "
          f"{os.cpu_count()} cores, drjit 1 thread")
    one_frame(angles[0], args.set, st, config=args.config)  # warm-up: kernel cache
    med: dict[float, dict[str, float]] = {}
    for a in angles:
        runs = []
        for _ in range(args.repeats):
            load = os.getloadavg()[0]
            runs.append(one_frame(a, args.set, st, args.frames, args.config))
            print(f"  {a:4.0f} deg: {runs[-1]['total']:6.2f} s (load {load:.2f})", flush=True)
        med[a] = {k: statistics.median(r.get(k, 0.0) for r in runs)
                  for k in (*STAGES, "total", "levels", "triangles", "patches")}
    base = med.get(0.0) or med[angles[0]]
    print(f"\nmedians [s{' per frame, ' + str(args.frames) + ' frames' if args.frames > 1 else ''}]   "
          + " ".join(f"{s:>8}" for s in (*STAGES, "total")) + "   ratio (no plan) levels triangles patches")
    for a, m in med.items():
        print(f"  {a:4.0f} deg   " + " ".join(f"{m[s]:8.2f}" for s in (*STAGES, "total"))
              + f"   {m['total'] / base['total']:5.2f} ({(m['total'] - m['plan']) / (base['total'] - base['plan']):4.2f})"
              + f" {m['levels']:6.0f} {m['triangles']:9,.0f} {m['patches']:7.0f}")
    print(f"load average now: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    st.restore()


if __name__ == "__main__":
    main()
