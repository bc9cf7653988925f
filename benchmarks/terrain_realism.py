"""Terrain realism figures: what issue 10 asks to report, measured on the generated terrain.

Prints (and writes figures of) the demo world (configs/demo.yaml: mare, 3.5 Gyr, seed 2026):

1. the visible crater density per km^2 at D >= 10, 20, 50, 100 m, as the DEM shows it
   (``lunarsim.terrain.analysis``: d/D >= 0.05 measured on radial profiles) and as the catalog
   counts it, against Trask's equilibrium;
2. the DEM depth and rim height of craters 5-10, 10-20 and > 50 cells across relative to the
   same craters on a 4x finer DEM;
3. patch agreement: the same planet-fixed point from two patches and from ``height_at``, and
   a coarse patch against the area average of a fine one;
4. roughness of the whole terrain (median slope at 17 m, Hurst exponent 17-272 m) for the mare
   and highland presets against Rosenburg et al. (2011);
5. the visible SFD / min(production, equilibrium) from 10 m to 5 km for surface ages 0.1-3.9 Gyr.

    .venv/bin/python benchmarks/terrain_realism.py -o out/realism
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from lunarsim.config import load_scenario
from lunarsim.frames import pf_to_latlon
from lunarsim.terrain import World
from lunarsim.terrain import analysis as A
from lunarsim.terrain.sfd import equilibrium

HERE = Path(__file__).resolve().parent.parent


def demo_world(**override) -> World:
    sc = load_scenario(HERE / "configs" / "demo.yaml")
    cfg = sc.terrain.model_dump()
    for k, v in override.items():
        cfg[k] = {**cfg.get(k, {}), **v}
    return World(cfg, sc.seed, body=sc.body.body())


def visible_densities(w: World, out: Path) -> dict:
    c = (w.config.site_lat_rad, w.config.site_lon_rad)
    p = w.patch(c, 1024.0, 1.0)
    stats = A.terrain_report(w, p, p.catalog, out / "demo_1m", sun_elevation_deg=20.0, sun_azimuth_deg=100.0)
    res = {"dem": stats["craters"], "catalog_visible_per_km2": {}}
    for d in (10.0, 20.0, 50.0, 100.0):
        radius = 600.0 if d < 50 else 2000.0
        cat = w.catalog(c, radius, min_diameter_m=d)
        res["catalog_visible_per_km2"][f"{d:g}"] = round(len(cat) / (math.pi * radius**2) * 1e6, 1)
    res["trask_per_km2"] = {f"{d:g}": round(float(equilibrium(d)) * 1e6, 1) for d in (10.0, 20.0, 50.0, 100.0)}
    return res


def lod_ratios() -> dict:
    w = demo_world(boulders={"enabled": False}, maturity={"enabled": False})
    c = (w.config.site_lat_rad, w.config.site_lon_rad)
    out = {}
    for res, ext, bins in ((1.0, 512.0, ((5, 10), (10, 20))), (4.0, 4096.0, ((50, 200),))):
        coarse = w.patch(c, ext, res)
        fine = w.patch(c, ext, res / 4)
        cat = coarse.catalog
        cells = cat.diameter_m / res
        cat = cat.subset(A.count_in_patch(coarse, cat) & (cells >= 5) & (cells < 200))
        cells = cat.diameter_m / res
        mc = A.measure_craters(coarse, cat, crest="mean")
        mf = A.measure_craters(fine, cat, crest="mean")
        ok = mc.valid & mf.valid & (mf.depth_m > 0.02 * cat.diameter_m)
        for lo, hi in bins:
            m = ok & (cells >= lo) & (cells < hi)
            out[f"{lo}-{hi} cells"] = dict(
                n=int(m.sum()), depth=round(float(np.median(mc.depth_m[m] / mf.depth_m[m])), 3),
                rim=round(float(np.median(mc.rim_height_m[m] / mf.rim_height_m[m])), 3),
                label_over_dem_depth=round(float(np.median(cat.depth_m[m] / mc.depth_m[m])), 3))
    return out


def agreement() -> dict:
    w = demo_world(boulders={"enabled": False})
    R = w.radius_m
    c = (w.config.site_lat_rad, w.config.site_lon_rad)
    a = w.patch(c, 512.0, 1.0)
    b = w.patch(c, 1024.0, 1.0)
    same = np.abs(a.heights.astype(np.float64) - b.heights[256:769, 256:769])
    rng = np.random.default_rng(0)
    ii, jj = rng.integers(0, 513, 2000), rng.integers(0, 513, 2000)
    z = np.sqrt(R**2 - a.x_m[jj] ** 2 - a.y_m[ii] ** 2) - R
    lat, lon, _ = pf_to_latlon(a.site.to_pf(np.stack([a.x_m[jj], a.y_m[ii], z], -1)), radius_m=R)
    zp = a.heights[ii, jj].astype(np.float64)
    hr = np.sqrt(a.x_m[jj] ** 2 + a.y_m[ii] ** 2 + (R + zp) ** 2) - R
    d_at = np.abs(hr - w.height_at(lat, lon, 1.0))
    fine = A.surface_heights(b)
    coarse = A.surface_heights(w.patch(c, 1024.0, 4.0))
    from scipy.ndimage import correlate

    w1 = np.array([0.5, 1, 1, 1, 0.5]) / 4.0
    avg = correlate(fine, np.outer(w1, w1), mode="nearest")[::4, ::4]
    dav = (avg - coarse)[2:-2, 2:-2]
    dpt = (fine[::4, ::4] - coarse)[2:-2, 2:-2]
    return {"patch_vs_patch_max_m": float(same.max()), "patch_vs_height_at_max_m": float(d_at.max()),
            "patch_vs_height_at_rms_m": float(np.sqrt(np.mean(d_at**2))),
            "coarse_vs_area_average_rms_m": float(np.sqrt(np.mean(dav**2))),
            "coarse_vs_point_sample_rms_m": float(np.sqrt(np.mean(dpt**2))),
            "nu_coarse_cell_m": float(A.deviogram(coarse, 4.0, np.array([1]))[0])}


def roughness() -> dict:
    out = {}
    for preset, age in (("mare", 3.5), ("highlands", 3.9)):
        w = demo_world(relief={"preset": preset}, craters={"surface_age_gyr": age}, maturity={"enabled": False})
        cfg = w.config.relief
        res = cfg.baseline_m / 4
        lags = np.array([4, 8, 16, 32, 64])
        meds, nus = [], []
        lat0, lon0 = w.config.site_lat_deg, w.config.site_lon_deg
        for dlat, dlon in ((0.6, 0.3), (-0.6, 0.2), (0.1, -0.7)):
            p = w.patch((math.radians(lat0 + dlat), math.radians(lon0 + dlon)), 4096.0, res)
            h = A.surface_heights(p)
            meds.append(A.median_slope_deg(h, res, cfg.baseline_m, detrend=True))
            nus.append(A.deviogram(h, res, lags, detrend=True))
        nu = np.sqrt(np.mean(np.square(nus), axis=0))
        out[preset] = dict(median_slope_deg=round(float(np.mean(meds)), 3),
                           target_median_slope_deg=round(math.degrees(cfg.median_slope_rad), 3),
                           hurst=round(float(np.polyfit(np.log(lags * res), np.log(nu), 1)[0]), 3),
                           target_hurst=cfg.hurst_value,
                           crater_median_slope_deg=round(w.roughness["crater_median_slope_deg"], 3))
    return out


def sfd_sweep() -> dict:
    bins = ((10.0, 250.0), (30.0, 700.0), (100.0, 2500.0), (300.0, 9000.0), (1000.0, 40000.0), (5000.0, 250000.0))
    out = {}
    for age in (0.1, 1.0, 3.5, 3.9):
        w = World({"relief": {"enabled": False}, "boulders": {"enabled": False}, "maturity": {"enabled": False},
                   "craters": {"surface_age_gyr": age, "d_min_m": 2.0}}, 3)
        row = {}
        for d, radius in bins:
            n = len(w.catalog((0.0, 0.0), radius, min_diameter_m=d))
            want = float(np.minimum(w.sfd.production(d), equilibrium(d)) - w.sfd.production(1e5)) * math.pi * radius**2
            row[f"{d:g}"] = round(n / want, 2)
        out[f"{age:g} Gyr"] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("-o", "--output", default="out/terrain_realism")
    args = ap.parse_args()
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    report = {}
    for name, fn in (("visible", lambda: visible_densities(demo_world(), out)), ("lod", lod_ratios),
                     ("agreement", agreement), ("roughness", roughness), ("sfd_visible_over_target", sfd_sweep)):
        t = time.perf_counter()
        report[name] = fn()
        print(f"{name} ({time.perf_counter() - t:.0f} s): {json.dumps(report[name])}", flush=True)
    (out / "terrain_realism.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
