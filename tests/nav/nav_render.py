"""Realistic detector frames: default terrain -> Mitsuba render -> EMVA sensor -> crest labels.

Shared by the detector tests (``test_detector_real_render.py``) and the condition benchmark
(``benchmarks/detect_conditions.py``). Nothing is idealised: the terrain is the default
realistic world (Neukum population capped at equilibrium, diffusive degradation, complex
craters, maturity albedo, calibrated roughness, boulders) of the chosen surface, rendered with
the default Hapke photometry and a finite Sun, captured by the default sensor with an
exposure set from the radiance (the auto-exposure target). Labels are the rim crests the
terrain shows (``render.labels``), scored with the label table's own visibility.

Conditions
----------
``surface``: ``mare`` (mare relief, 3.5 Gyr), ``highlands`` (highland relief, 3.9 Gyr,
highland albedo), ``young`` (mare relief, 0.5 Gyr: fresher, brighter craters, more boulders).
``sun_el_deg``: Sun elevation; the Sun azimuth changes with the seed so that no result rests
on one image axis. ``off_nadir_deg``: camera tilt (looking at the site from the side).
``snr``: ``nominal`` (exposure at the auto-exposure target) or ``low`` (1/25 of it and 3x the
read noise: ~250 e- in the mid-tones, SNR ~7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

SURFACES = {  # scenario overrides per surface
    "mare": ["terrain.relief.preset=mare", "terrain.craters.surface_age_gyr=3.5",
             "render.photometry.albedo_map.mare_fraction=1.0"],
    "highlands": ["terrain.relief.preset=highlands", "terrain.craters.surface_age_gyr=3.9",
                  "render.photometry.albedo_map.mare_fraction=0.0"],
    "young": ["terrain.relief.preset=mare", "terrain.craters.surface_age_gyr=0.5",
              "render.photometry.albedo_map.mare_fraction=1.0"],
}  # fmt: skip

#: low-SNR sensor: exposure factor and read noise [e-]
LOW_SNR_EXPOSURE = 1.0 / 25.0
LOW_SNR_READ_NOISE_E = 30.0


@dataclass(frozen=True)
class Condition:
    """One imaging condition (see the module docstring)."""

    surface: str = "mare"
    sun_el_deg: float = 30.0
    off_nadir_deg: float = 0.0
    snr: str = "nominal"
    size_px: int = 384
    fov_deg: float = 30.0
    altitude_m: float = 1000.0

    @property
    def name(self) -> str:
        view = "nadir" if self.off_nadir_deg == 0 else f"obl{self.off_nadir_deg:g}"
        return f"{self.surface}/sun{self.sun_el_deg:g}/{view}/{self.snr}/{self.size_px}px"


@dataclass
class RealFrame:
    """A captured frame, what the detector may know about it, and its labels."""

    dn: np.ndarray
    """(H, W) uint16 DN image."""
    sun_dir_px: np.ndarray
    """(2,) unit vector towards the Sun in the image (from the camera-frame sun vector)."""
    labels: dict
    """The frame's label table (columns)."""
    exposure_s: float
    condition: Condition
    seed: int

    def meta(self):
        from lunarsim.nav.detections import DetectionMeta

        return DetectionMeta(sun_dir_px=self.sun_dir_px, exposure_s=self.exposure_s)


def sun_azimuth_deg(seed: int) -> float:
    """Sun azimuth of a seed's frames [deg from north towards east]: spread over the circle."""
    return float((110.0 + 137.5 * seed) % 360.0)


def scenario(cond: Condition, seed: int):
    from lunarsim.config import load_scenario

    if cond.surface not in SURFACES:
        raise ValueError(f"surface = {cond.surface!r}: expected one of {', '.join(SURFACES)}")
    over = [*SURFACES[cond.surface], f"seed={seed}", f"illumination.sun_elevation_deg={cond.sun_el_deg}",
            f"illumination.sun_azimuth_deg={sun_azimuth_deg(seed)}", f"camera.width_px={cond.size_px}",
            f"camera.height_px={cond.size_px}", f"camera.fov_deg={cond.fov_deg}", "render.spp=4"]
    if cond.snr == "low":
        over.append(f"camera.sensor.read_noise_e={LOW_SNR_READ_NOISE_E}")
    elif cond.snr != "nominal":
        raise ValueError(f"snr = {cond.snr!r}: expected 'nominal' or 'low'")
    return load_scenario(None, over)


def _footprint(cond: Condition) -> tuple[float, float]:
    """Patch extent [m] around the view target and its cell [m] (the nadir pixel footprint)."""
    half = math.radians(cond.fov_deg) / 2.0 * math.sqrt(2.0)  # the corners
    tilt = math.radians(cond.off_nadir_deg)
    slant = cond.altitude_m / math.cos(tilt)
    far = cond.altitude_m * math.tan(min(tilt + half, math.radians(80.0))) - cond.altitude_m * math.tan(tilt)
    extent = 2.0 * max(far, slant * math.tan(half)) * 1.1
    pixel = cond.altitude_m * math.radians(cond.fov_deg) / cond.size_px
    return extent, pixel


def render_frame(cond: Condition, seed: int) -> RealFrame:
    """Render and capture one frame of a condition (deterministic in ``seed``)."""
    from lunarsim.nav.detections import sun_direction_in_image
    from lunarsim.render.camera import Pose
    from lunarsim.render.renderer import Renderer
    from lunarsim.render.sensor import Sensor, target_dn
    from lunarsim.terrain import World

    sc = scenario(cond, seed)
    world = World(sc.terrain, sc.seed)
    extent, res = _footprint(cond)
    centre = (sc.terrain.site_lat_rad, sc.terrain.site_lon_rad)
    patch = world.patch(centre, extent, res)
    r = Renderer(sc, patch, catalog=world.patch_catalog(patch))
    ny, nx = patch.heights.shape
    target = np.array([0.0, 0.0, float(patch.heights[ny // 2, nx // 2])])
    view_az = math.radians((sun_azimuth_deg(seed) + 60.0) % 360.0)
    pose = Pose.from_view(target, cond.altitude_m, math.radians(cond.off_nadir_deg), view_az)
    fr = r.render_frame(pose, frame=0)
    sensor, cfg = Sensor.from_camera(sc.camera, seed=sc.seed), sc.camera.sensor
    level = np.percentile(cfg.gain_dn_per_e * sensor.eta * sensor.photons(fr.radiance, cfg.exposure_s),
                          cfg.auto_exposure.target_percentile)
    exposure = cfg.exposure_s * (target_dn(cfg) - cfg.black_level_dn) / max(level, 1e-12)
    if cond.snr == "low":
        exposure *= LOW_SNR_EXPOSURE
    dn = sensor.capture(fr.radiance, frame_index=0, exposure_s=exposure).dn
    cam = r.camera
    sun_cam = pose.site_from_cam.inv().apply(r.sun.direction_site)
    sun_px = sun_direction_in_image(sun_cam, cam.fx, cam.fy, cam.cx, cam.cy)
    labels = {k: np.asarray(v) for k, v in fr.labels.items()}
    return RealFrame(dn, np.asarray(sun_px, float), labels, float(exposure), cond, seed)


@lru_cache(maxsize=64)
def cached_frame(cond: Condition, seed: int, cache_dir: str | None = None) -> RealFrame:
    """:func:`render_frame`, memoised in the process and optionally on disk (``cache_dir``)."""
    if cache_dir is None:
        return render_frame(cond, seed)
    path = Path(cache_dir) / (cond.name.replace("/", "_") + f"_s{seed}.npz")
    if path.exists():
        z = np.load(path, allow_pickle=False)
        labels = {k[4:]: z[k] for k in z.files if k.startswith("lab_")}
        return RealFrame(z["dn"], z["sun_dir_px"], labels, float(z["exposure_s"]), cond, seed)
    f = render_frame(cond, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, dn=f.dn, sun_dir_px=f.sun_dir_px, exposure_s=f.exposure_s,
                        **{f"lab_{k}": v for k, v in f.labels.items()})
    tmp.replace(path)
    return f
