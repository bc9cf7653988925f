"""``lunarsim terrain CONFIG -o DIR``: DEM (EXR) + shaded relief (PNG) + catalog (CSV) + SFD plot;
``--plots`` adds the DEM measurement report (lunarsim.terrain.analysis.terrain_report)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from lunarsim.errors import OutputError

log = logging.getLogger(__name__)


def write_exr(path: Path, heights: np.ndarray) -> None:
    """Write a float32 height raster as a single-channel OpenEXR (channel ``Y``)."""
    import OpenEXR

    tmp = path.with_name(path.name + ".tmp.exr")
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {"Y": np.ascontiguousarray(heights[::-1], dtype=np.float32)}) as f:
        f.write(str(tmp))
    tmp.replace(path)


def sfd_plot(path: Path, world, catalog, area_m2: float) -> None:
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    fig = Figure(figsize=(5, 4))
    ax = fig.add_subplot()
    d = np.sort(catalog.diameter_m)[::-1]
    if d.size:
        ax.step(d, np.arange(1, d.size + 1) / area_m2, where="post", label=f"generated ({d.size})")
        grid = np.geomspace(d.min(), max(d.max(), d.min() * 1.01), 100)
        ax.loglog(grid, world.sfd.visible(grid) - world.sfd.visible(world.config.craters.d_max_m), "k--",
                  label=f"requested ({world.config.craters.sfd})")
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel("diameter D [m]")
    ax.set_ylabel("cumulative N(>=D) [m$^{-2}$]")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def view(path: Path, patch) -> None:
    """Offscreen pyvista screenshot of the patch mesh (optional extra ``view``)."""
    try:
        import pyvista as pv
    except ImportError:
        raise OutputError("--view needs pyvista (pip install lunarsim[view])") from None
    m = patch.to_mesh()
    faces = np.hstack([np.full((m.faces.shape[0], 1), 3), m.faces]).ravel()
    mesh = pv.PolyData(m.vertices, faces)
    pl = pv.Plotter(off_screen=True, window_size=(1024, 768))
    pl.add_mesh(mesh, scalars=m.vertices[:, 2], cmap="gray")
    pl.screenshot(str(path))
    pl.close()


def _run(args: argparse.Namespace) -> int:
    from lunarsim.cli import print_json
    from lunarsim.config import load_scenario

    from .analysis import count_in_patch, hillshade, terrain_report
    from .world import World

    sc = load_scenario(args.config, args.sets)
    world = World(sc.terrain, sc.seed, body=sc.body.body())
    out = Path(args.output)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"-o {out}: cannot create directory ({e})") from None
    center = (sc.terrain.site_lat_rad, sc.terrain.site_lon_rad)
    patch = world.patch(center, args.extent_m, args.resolution_m)
    cat = world.patch_catalog(patch)
    write_exr(out / "dem.exr", patch.heights)
    import matplotlib.image as mpimg  # no pyplot: no global backend state

    mpimg.imsave(out / "shaded.png", hillshade(patch.heights, patch.resolution_m), cmap="gray", vmin=0, vmax=1)
    cat.to_csv(out / "catalog.csv")
    if world.sfd:
        # The catalog also lists craters centred outside the patch that reach into it; the
        # SFD is the density of the craters centred inside it.
        sfd_plot(out / "sfd.png", world, cat.subset(count_in_patch(patch, cat)),
                 float(np.ptp(patch.x_m) * np.ptp(patch.y_m)))
    meta = dict(origin_pf=patch.site.origin_pf.tolist(), pf_from_site_quat_xyzw=patch.site.pf_from_site.as_quat().tolist(),
                x0_m=float(patch.x_m[0]), y0_m=float(patch.y_m[0]), resolution_m=patch.resolution_m,
                shape=list(patch.shape), exr_row0="north", lod=patch.lod, seed=sc.seed)
    (out / "patch.json").write_text(json.dumps(meta, indent=2))
    if args.view:
        view(out / "view.png", patch)
    summary = {"output": str(out), "shape": list(patch.shape), "craters": len(cat)}
    if args.plots:
        stats = terrain_report(world, patch, cat, out)
        summary["report"] = {"stats": str(out / "terrain_stats.json"),
                             "median_slope_deg": stats["slopes"]["median_deg"], "hurst": stats["hurst"]["H"],
                             "median_depth_to_diameter": stats["depth_to_diameter"]["median_measured"]}
    print_json(summary)
    return 0


def add_parsers(sub) -> None:
    from lunarsim.cli import add_scenario_arguments

    p = sub.add_parser("terrain", help="build a terrain patch at the scenario site: DEM, shaded relief, catalog, SFD plot")
    add_scenario_arguments(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output directory")
    p.add_argument("--extent-m", type=float, default=2000.0, help="patch side [m] (default 2000)")
    p.add_argument("--resolution-m", type=float, default=2.0, help="node spacing [m] (default 2)")
    p.add_argument("--view", action="store_true", help="also write an offscreen pyvista view (view.png)")
    p.add_argument("--plots", action="store_true",
                   help="also measure the DEM (crater d/D, SFD and R plot, slopes, deviogram) and write the "
                        "figures and terrain_stats.json")
    p.set_defaults(func=_run)
