"""Schemas of the ``camera``, ``illumination`` and ``render`` sections (owned by lunarsim.render)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from lunarsim.schema import Section

from .photometry_config import PhotometryConfig
from .sensor_config import SensorConfig


class DistortionConfig(Section):
    """Brown-Conrady distortion, OpenCV's (k1, k2, p1, p2, k3)."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0


class ViewConfig(Section):
    """A single-frame camera pose for ``lunarsim render`` (the dataset uses trajectories).

    The camera sits ``altitude_m`` above the target point (the terrain site unless
    ``target_lat_deg``/``target_lon_deg`` are given), displaced opposite to ``azimuth_deg`` so
    that it looks towards that azimuth at ``off_nadir_deg`` from nadir; the image top points
    towards ``azimuth_deg`` (north for a nadir view with azimuth 0). ``step_m`` moves the camera
    horizontally along the azimuth between the frames of ``lunarsim render --frames N``.
    """

    altitude_m: float = Field(2000.0, gt=0.0)
    off_nadir_deg: float = Field(0.0, ge=0.0, lt=89.0)
    azimuth_deg: float = Field(0.0, ge=0.0, lt=360.0)
    """Look direction, from north towards east."""
    target_lat_deg: float | None = Field(None, ge=-90.0, le=90.0)
    target_lon_deg: float | None = Field(None, ge=-180.0, le=360.0)
    step_m: float = 0.0
    """Horizontal camera displacement per frame (along the look azimuth) [m]."""

    @property
    def off_nadir(self) -> float:
        return math.radians(self.off_nadir_deg)

    @property
    def azimuth(self) -> float:
        return math.radians(self.azimuth_deg)


class CameraConfig(Section):
    """Pinhole camera with OpenCV intrinsics; give ``fov_deg`` or ``fx_px``/``fy_px``."""

    width_px: int = Field(1024, ge=2, le=32768)
    height_px: int = Field(1024, ge=2, le=32768)
    fov_deg: float | None = Field(60.0, gt=0.0, lt=180.0)
    """Horizontal field of view (used when fx_px is not given)."""
    fx_px: float | None = Field(None, gt=0.0)
    fy_px: float | None = Field(None, gt=0.0)
    cx_px: float | None = None
    """Principal point column (default: image centre, (width - 1) / 2)."""
    cy_px: float | None = None
    distortion: DistortionConfig = Field(default_factory=DistortionConfig)
    sensor: SensorConfig = Field(default_factory=SensorConfig)
    view: ViewConfig = Field(default_factory=ViewConfig)
    """Pose of single-frame renders (``lunarsim render``)."""

    @model_validator(mode="after")
    def _focal(self):
        if self.fx_px is None and self.fov_deg is None:
            raise ValueError("give fov_deg or fx_px")
        return self

    @property
    def fx(self) -> float:
        """Focal length in pixels along x."""
        if self.fx_px is not None:
            return self.fx_px
        return 0.5 * self.width_px / math.tan(0.5 * math.radians(self.fov_deg))

    @property
    def fy(self) -> float:
        """Focal length in pixels along y (square pixels unless fy_px is given)."""
        return self.fy_px if self.fy_px is not None else self.fx


class IlluminationConfig(Section):
    """The Sun, in the site frame (or as a planet-fixed direction)."""

    sun_elevation_deg: float = Field(30.0, ge=-90.0, le=90.0)
    sun_azimuth_deg: float = Field(90.0, ge=0.0, lt=360.0)
    """Azimuth measured from north towards east."""
    sun_distance_au: float = Field(1.0, gt=0.0)
    sun_model: Literal["disk", "point"] = "disk"
    """disk: finite 0.53 deg solar disk (penumbrae); point: faster, hard shadows."""
    sun_direction_pf: tuple[float, float, float] | None = None
    """Planet-fixed vector towards the Sun (any length); overrides elevation/azimuth."""
    bounces: int = Field(1, ge=1, le=16)
    """1: direct light only; > 1: interreflections (path tracing)."""

    @model_validator(mode="after")
    def _sun_vector(self):
        v = self.sun_direction_pf
        if v is not None and not (math.isfinite(sum(v)) and math.hypot(*v) > 0):
            raise ValueError(f"sun_direction_pf = {list(v)!r}: expected a finite non-zero vector")
        return self

    @property
    def sun_elevation(self) -> float:
        return math.radians(self.sun_elevation_deg)

    @property
    def sun_azimuth(self) -> float:
        return math.radians(self.sun_azimuth_deg)


class RenderConfig(Section):
    """Backend and sampling."""

    variant: Literal["auto", "cuda_ad_mono", "llvm_ad_mono", "scalar_rgb"] = "auto"
    """Mitsuba variant; auto probes (CUDA, else LLVM >= 17, else scalar). $LUNARSIM_VARIANT wins."""
    spp: int = Field(16, ge=1, le=65536)
    threads: int | None = Field(None, ge=1)
    """drjit threads per process (default: all cores)."""
    photometry: PhotometryConfig = Field(default_factory=PhotometryConfig)
    """Reflectance model and its parameters (``photometry: hapke`` is short for
    ``{model: hapke}``; see lunarsim.render.photometry_config)."""
    far_clip_m: float = Field(1e12, gt=0.0)
    """Longest camera ray [m] (Mitsuba's perspective default, 1e4 m, is far too short)."""
    sampler: Literal["independent", "stratified", "multijitter"] = "independent"
    label_min_diameter_px: float = Field(3.0, ge=0.0)
    """Craters smaller than this in the image are labelled visible = False."""
    label_min_depth_to_diameter: float | None = Field(None, ge=0.0, le=1.0)
    """Craters whose current (degraded) depth / diameter is below this are labelled
    visible = False: their steepest wall, atan(4 d/D) (11.3 deg at 0.05), would be no steeper
    than the background relief, so they neither cast shadows nor shade distinctly
    (lunarsim.render.labels, "Why a depth-to-diameter floor"). Default (None): the catalog's
    own ``visible`` (terrain.craters.visible_depth_to_diameter, 0.05, or half the fresh d/D of
    the shallow large complex craters; obliterated craters excluded). 0 disables the test."""
    patch_extent_m: float = Field(8000.0, gt=0.0)
    """Side of the terrain patch ``lunarsim render`` builds around the view target [m]."""
    patch_resolution_m: float = Field(8.0, gt=0.0)
    """Grid spacing of that patch [m]."""
    terrain_lod: Literal["auto", "patch", "clipmap"] = "auto"
    """Terrain of ``lunarsim render``: one patch; a clipmap (that patch as the finest level, the
    cell doubling per level, out to the farthest ground the image border sees, to the horizon
    for a near-horizon view: lunarsim.terrain.clipmap); auto: the clipmap when the view reaches
    beyond the patch (oblique views), else the patch."""
