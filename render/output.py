"""Single-scenario rendering for ``lunarsim render``: world patch (or clipmap), pose, files.

Files per frame ``k`` (in the output directory):

``frame_k.png``          tone-mapped 8-bit preview (radiance / 99.5th percentile, gamma 2.2)
``frame_k.exr``          float32 layers: ``radiance`` [W m^-2 sr^-1], ``range_m``, ``depth_m``,
                         ``normal.X/Y/Z`` (site), ``incidence_rad``, ``emission_rad``, ``lit``
                         (0/1), ``crater_id`` (-1: none; exact below 2^24),
                         ``position_site.X/Y/Z`` [m] (site frame of the patch; EXR has no float64)
``frame_k_position_pf.npy``  float64 (H, W, 3) planet-fixed surface points (NaN: no terrain)
``frame_k_labels.csv``   crater label table (lunarsim.render.labels)
``frame_k_overlay.png``  preview with the labelled rim ellipses (green: visible, red: not)
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from lunarsim.errors import InputError, OutputError
from lunarsim.frames import SiteFrame

from .camera import Pose
from .labels import write_labels_csv

log = logging.getLogger(__name__)


def tone_map(radiance: np.ndarray) -> np.ndarray:
    """(H, W) float radiance -> (H, W) uint8 preview (99.5th percentile white, gamma 2.2)."""
    finite = radiance[np.isfinite(radiance)]
    white = float(np.percentile(finite, 99.5)) if finite.size else 0.0
    x = np.clip(radiance / white, 0.0, 1.0) if white > 0 else np.zeros_like(radiance)
    return np.round(255.0 * x ** (1 / 2.2)).astype(np.uint8)


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write ({e})") from None


def write_exr(path: Path, channels: dict[str, np.ndarray]) -> None:
    """Write float32 channels (name -> (H, W)) to one scanline OpenEXR file (ZIP)."""
    import OpenEXR

    chans = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in channels.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    _atomic(path, lambda tmp: OpenEXR.File(header, chans).write(tmp))


def write_preview(path: Path, image_u8: np.ndarray) -> None:
    import matplotlib.image as mpimg

    _atomic(path, lambda tmp: mpimg.imsave(tmp, image_u8, cmap="gray", vmin=0, vmax=255, format="png"))


def draw_labels(ax, table: dict[str, np.ndarray], *, min_diameter_px: float = 0.0,
                color=(0.2, 1.0, 0.2, 0.9), linewidth: float = 0.8) -> int:
    """Draw the rim ellipses of the visible labels at least ``min_diameter_px`` wide on a
    matplotlib axes in pixel coordinates (u right, v down). Returns how many were drawn."""
    from matplotlib.collections import EllipseCollection

    if len(table["crater_id"]) == 0:
        return 0
    keep = np.asarray(table["visible"], dtype=bool) & (np.asarray(table["diameter_px"]) >= min_diameter_px)
    keep &= np.isfinite(np.asarray(table["a_px"], dtype=np.float64))
    if keep.any():
        col = lambda c: np.asarray(table[c], dtype=np.float64)[keep]  # noqa: E731
        ax.add_collection(EllipseCollection(
            2 * col("a_px"), 2 * col("b_px"), np.degrees(col("angle_rad")), units="xy",
            offsets=np.column_stack([col("u_px"), col("v_px")]), offset_transform=ax.transData,
            facecolors="none", edgecolors=[color], linewidths=linewidth,
        ))  # fmt: skip
    return int(keep.sum())


def write_overlay(path: Path, image_u8: np.ndarray, table: dict[str, np.ndarray], *,
                  min_diameter_px: float = 0.0) -> None:
    """Preview with the visible labels' rim ellipses drawn (matplotlib, off-screen)."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    h, w = image_u8.shape
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(image_u8, cmap="gray", vmin=0, vmax=255, extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    draw_labels(ax, table, min_diameter_px=min_diameter_px)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.axis("off")
    _atomic(path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))


def render_scenario(scenario: Any, out_dir: Path, *, frames: int = 1, fit: str = "poses") -> dict:
    """Build the world patch around the view target, render ``frames`` frames, write files.
    ``fit``: what a clipmap is fitted to (:func:`scenario_terrain`; "around" renders on the
    terrain ``lunarsim serve`` builds).

    Returns a JSON-able summary (files, seeds, timings).
    """
    import time

    from .renderer import Renderer

    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot create the output directory ({e})") from None
    t0 = time.perf_counter()
    world, poses, patch = scenario_terrain(scenario, frames=frames, fit=fit)
    catalog = world.patch_catalog(patch)
    t_terrain = time.perf_counter() - t0
    renderer = Renderer(scenario, patch, catalog=catalog)
    t_build = time.perf_counter() - t0 - t_terrain
    files, seeds, times = [], [], []
    for k, pose in enumerate(poses):
        t1 = time.perf_counter()
        fr = renderer.render_frame(pose, frame=k)
        times.append(time.perf_counter() - t1)
        seeds.append(fr.mitsuba_seed)
        gt = fr.ground_truth
        stem = f"frame_{k:04d}"
        preview = tone_map(fr.radiance)
        write_preview(out_dir / f"{stem}.png", preview)
        chans = {"radiance": fr.radiance, "range_m": gt.range_m, "depth_m": gt.depth_m,
                 "incidence_rad": gt.incidence_rad, "emission_rad": gt.emission_rad,
                 "lit": gt.lit.astype(np.float32), "crater_id": gt.crater_id.astype(np.float32)}
        for i, ax in enumerate("XYZ"):
            chans[f"normal.{ax}"] = gt.normal_site[..., i]
            chans[f"position_site.{ax}"] = gt.position_site[..., i]
        write_exr(out_dir / f"{stem}.exr", chans)
        _atomic(out_dir / f"{stem}_position_pf.npy", lambda tmp, a=gt.position_pf: np.save(open(tmp, "wb"), a))
        table = fr.labels
        write_labels_csv(table, out_dir / f"{stem}_labels.csv")
        write_overlay(out_dir / f"{stem}_overlay.png", preview, table,
                      min_diameter_px=scenario.nav.min_diameter_px)
        files += [f"{stem}{s}" for s in (".png", ".exr", "_position_pf.npy", "_labels.csv", "_overlay.png")]
        log.info("frame %d: %.2f s, %d craters labelled", k, times[-1], len(table["crater_id"]))
    return {
        "output": str(out_dir), "frames": frames, "files": files, "mitsuba_seeds": seeds,
        "terrain_s": round(t_terrain, 3), "scene_build_s": round(t_build, 3),
        "frame_s": [round(t, 3) for t in times],
        "craters_in_catalog": len(catalog), "triangles": int(len(renderer.mesh.faces)),
        "terrain_levels": len(getattr(patch, "levels", [patch])),
    }  # fmt: skip


def scenario_terrain(scenario: Any, *, frames: int = 1, fit: str = "poses") -> tuple[Any, list[Pose], Any]:
    """The world, the ``frames`` poses of ``camera.view`` and the terrain (patch or clipmap)
    that ``lunarsim render`` renders them on (also the terrain of ``lunarsim serve``).

    Poses are in the site frame of the terrain (origin on the reference sphere at the view
    target, ENU axes); the first looks at the ground under the target. ``fit``: what a
    clipmap's windows are fitted to (:func:`_terrain`): ``"poses"`` the views of the poses
    (``lunarsim render``), ``"around"`` every direction from the first pose's position
    (``lunarsim serve``, whose clients turn the camera).
    """
    from lunarsim.terrain import World

    if fit not in FITS:
        raise InputError(f"fit = {fit!r}: expected one of {', '.join(FITS)}")
    view = scenario.camera.view
    rc = scenario.render
    tc = scenario.terrain
    lat = math.radians(view.target_lat_deg if view.target_lat_deg is not None else tc.site_lat_deg)
    lon = math.radians(view.target_lon_deg if view.target_lon_deg is not None else tc.site_lon_deg)
    world = World(tc, scenario.seed, body=scenario.body.body())
    ground = float(world.height_at(np.array([lat]), np.array([lon]), rc.patch_resolution_m)[0])
    horiz = np.array([math.sin(view.azimuth), math.cos(view.azimuth), 0.0])
    poses = [Pose.from_view(np.array([0.0, 0.0, ground]) + k * view.step_m * horiz, view.altitude_m,
                            view.off_nadir, view.azimuth) for k in range(frames)]  # fmt: skip
    return world, poses, _terrain(world, (lat, lon), poses, scenario, site_height_m=ground, fit=fit)


#: What :func:`scenario_terrain` fits a clipmap's windows to.
FITS = ("poses", "around")
#: Rays per side of the grid over the image (or, ``fit="around"``, over elevation x azimuth)
#: that a clipmap's windows are fitted to (as ``lunarsim generate``).
GRID_SAMPLES = 17


def _terrain(world, center, poses, scenario, *, site_height_m: float = 0.0, fit: str = "poses"):
    """The terrain of ``lunarsim render``: the patch ``render.patch_extent_m`` x
    ``render.patch_resolution_m`` around the target, or, when the views reach beyond it
    (``render.terrain_lod``: auto) or always (clipmap), a clipmap from that cell with windows
    fitted to what the views see (:func:`lunarsim.terrain.clipmap.frustum_windows`, as
    ``lunarsim generate``'s oblique frames: each level's cell at most
    ``output.patches.resolution_factor`` x ``clipmap_cell_factor`` pixels where it is used,
    the coarsest out to the horizon and beyond it by terrain.clipmap.HORIZON_RELIEF_M of
    relief, plus terrain.clipmap.VIEW_MARGIN_M of ground that may shade the view; a level
    at most ``output.patches.clipmap_cells`` (and ``max_cells``) a side)."""
    from lunarsim.terrain.clipmap import VIEW_MARGIN_M, build_windowed, frustum_windows, view_reach

    from .camera import Camera

    rc = scenario.render
    res, extent = rc.patch_resolution_m, rc.patch_extent_m
    if rc.terrain_lod == "patch":
        return world.patch(center, extent, res)
    site = SiteFrame.at_latlon(*center, body=world.body)
    cam = Camera.from_config(scenario.camera)
    rays_cam = cam.unproject(_border_pixels(cam.width, cam.height))
    reach = 0.0
    for pose in poses:
        pf_from_cam = pose.pf_from_cam(site)
        r, _ = view_reach(pose.position_pf(site), pf_from_cam.apply(rays_cam), site.origin_pf,
                          world.radius_m + site_height_m)
        reach = max(reach, r)
    if rc.terrain_lod == "auto" and reach <= 0.5 * extent:
        return world.patch(center, extent, res)
    pc = scenario.output.patches
    cells = min(pc.clipmap_cells, 4 * ((pc.max_cells - 1) // 4))  # a level's side at most, as generate's
    n = GRID_SAMPLES
    if fit == "poses":
        grid = cam.unproject(_grid_pixels(cam.width, cam.height, n))
        positions = np.stack([pose.position_pf(site) for pose in poses])
        dirs = np.stack([pose.pf_from_cam(site).apply(grid).reshape(n, n, 3) for pose in poses])
    else:
        positions = poses[0].position_pf(site)[None]
        dirs = site.vector_to_pf(_all_directions_site(n, 2 * n).reshape(-1, 3)).reshape(1, n, 2 * n, 3)
    windows, region = frustum_windows(positions, dirs, site.origin_pf, world.radius_m + site_height_m, res,
                                      max(cam.fx, cam.fy), max_cell_px=pc.resolution_factor * pc.clipmap_cell_factor,
                                      margin_m=VIEW_MARGIN_M, max_side_cells=cells,
                                      cut="far" if fit == "poses" else "around")
    clip = build_windowed(world, center, res, windows, region_site=region, region_margin_m=VIEW_MARGIN_M)
    log.info("terrain: clipmap of %d levels fitted to the %s (from %.3g m doubling), reach %.0f m",
             len(clip.levels), "views" if fit == "poses" else "views around the camera", res, reach)
    return clip


def _grid_pixels(width: int, height: int, n: int) -> np.ndarray:
    """An n x n grid of pixel positions over the image, its outer pixel edges included."""
    u, v = np.meshgrid(np.linspace(-0.5, width - 0.5, n), np.linspace(-0.5, height - 0.5, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _all_directions_site(n_elevation: int, n_azimuth: int) -> np.ndarray:
    """(n_elevation, n_azimuth, 3) unit directions (site ENU) from straight down to 10 deg above
    the horizontal, all the way round (the first and last azimuth columns coincide)."""
    el = np.radians(np.linspace(-90.0, 10.0, n_elevation))[:, None]
    az = np.linspace(0.0, 2.0 * math.pi, n_azimuth)[None, :]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)), axis=-1)


def _border_pixels(width: int, height: int, n: int = 17) -> np.ndarray:
    """Pixel positions along the image border (outer pixel edges)."""
    u = np.linspace(-0.5, width - 0.5, n)
    v = np.linspace(-0.5, height - 0.5, n)
    return np.concatenate([np.column_stack([u, np.full(n, -0.5)]), np.column_stack([u, np.full(n, height - 0.5)]),
                           np.column_stack([np.full(n, -0.5), v]), np.column_stack([np.full(n, width - 0.5), v])])
