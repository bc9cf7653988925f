"""Schema of the ``terrain`` section (owned by lunarsim.terrain).

Every field has a default, so an empty YAML validates. Lengths are metres, ages Gyr, angles in
fields whose name ends in ``_deg`` are degrees (SI radians via properties).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from lunarsim.schema import Section, require_smaller

#: Relief presets (Rosenburg et al. 2011, LOLA): Hurst exponent, median slope [deg] at 17 m.
RELIEF_PRESETS: dict[str, tuple[float, float]] = {
    "mare": (0.76, 2.0),
    "highlands": (0.95, 7.5),
}

#: Median of |N(0, 1)|: median |slope| = 0.6745 * RMS slope for Gaussian increments.
MEDIAN_ABS_GAUSSIAN = 0.6744897501960817


class ReliefConfig(Section):
    """Fractional Brownian base relief (self-affine, Rosenburg et al. 2011)."""

    enabled: bool = True
    preset: Literal["mare", "highlands", "custom"] = "mare"
    """mare: H = 0.76, 2.0 deg median slope at 17 m; highlands: H = 0.95, 7.5 deg."""
    hurst: float | None = Field(None, gt=0.0, lt=1.0)
    """Hurst exponent H (preset value when omitted)."""
    median_slope_deg: float | None = Field(None, gt=0.0, lt=60.0)
    """Median |slope| at ``baseline_m`` (preset value when omitted)."""
    baseline_m: float = Field(17.0, gt=0.0)
    outer_scale_m: float = Field(1024.0, gt=0.0, le=1.0e6)
    """Largest octave wavelength (lattice spacing); the relief is self-affine below it."""
    min_scale_m: float = Field(0.01, gt=0.0)
    """Smallest octave lattice spacing ever generated (detail floor)."""
    roughness_target: Literal["total", "relief"] = "total"
    """total: relief + craters together have the preset's median slope and Hurst exponent
    (the relief completes the world's own crater roughness, lunarsim.terrain.roughness);
    relief: the relief alone has them."""

    @model_validator(mode="after")
    def _custom(self):
        if self.preset == "custom" and (self.hurst is None or self.median_slope_deg is None):
            raise ValueError("preset = 'custom' needs both hurst and median_slope_deg")
        require_smaller("min_scale_m", self.min_scale_m, "outer_scale_m", self.outer_scale_m)
        return self

    @property
    def hurst_value(self) -> float:
        """The Hurst exponent in use (explicit value or preset)."""
        if self.hurst is not None:
            return float(self.hurst)
        return RELIEF_PRESETS[self.preset][0]

    @property
    def median_slope_rad(self) -> float:
        """Median |slope| angle at the baseline [rad]."""
        deg = self.median_slope_deg if self.median_slope_deg is not None else RELIEF_PRESETS[self.preset][1]
        return math.radians(deg)

    @property
    def rms_slope(self) -> float:
        """RMS slope nu(baseline)/baseline [-]: tan(median slope) / 0.6745 (Gaussian increments)."""
        return math.tan(self.median_slope_rad) / MEDIAN_ABS_GAUSSIAN


class CraterConfig(Section):
    """Crater population (size-frequency distribution), degradation and level of detail."""

    enabled: bool = True
    sfd: Literal["neukum", "power_law", "table"] = "neukum"
    """neukum: Neukum production function and chronology for ``surface_age_gyr``; power_law:
    N(>=D) = C D^K; table: a CSV of N(>=D). Without the equilibrium cap, power_law and table
    are the *visible* population (PANGU's convention)."""
    surface_age_gyr: float = Field(3.5, gt=0.0, le=4.5)
    d_min_m: float = Field(0.5, gt=0.0)
    """Smallest crater [m]; patches stamp craters of at least ``lod_min_cells`` cells."""
    d_max_m: float = Field(100_000.0, gt=0.0)
    """Largest crater [m]: 100 km covers the complex craters with central peaks (peak-ring
    basins, above ~150 km, are not modelled)."""
    power_law_c: float = Field(0.1, gt=0.0)
    """C of N(>=D) = C D^K per m^2, D in m (PANGU's form)."""
    power_law_k: float = Field(-2.0, lt=0.0)
    table_path: str | None = None
    """CSV with columns D_m, N_cum_per_m2 (cumulative per m^2), for sfd = 'table'."""
    equilibrium_cap: bool | None = None
    """Cap at Trask equilibrium 10^-1.1 D^-2; default: on for neukum, off otherwise."""
    max_axis_ratio: float = Field(1.1, ge=1.0, le=1.3)
    """Largest rim-ellipse axis ratio a/b (mild ellipticity)."""
    degradation: bool = True
    """Diffuse each crater by k t (Fassett & Thomson 2014); False: every crater fresh."""
    diffusivity: Literal["equilibrium", "fassett"] = "equilibrium"
    """k(D) of the impact-driven diffusion. equilibrium: the k at which a crater's d/D reaches
    ``visible_depth_to_diameter`` at the end of its visible lifetime N_eq / (dN/dt), so that
    the recognisable population is in equilibrium (Minton et al. 2019); fassett: the measured
    values (Fassett's small-crater fits below 125 m, Fassett & Thomson 2014 above)."""
    diffusivity_m2_myr: float = Field(5.5, ge=0.0)
    """fassett: k at D = 1 km [m^2/Myr], scaling as D^0.9 above 125 m."""
    visible_depth_to_diameter: float = Field(0.05, gt=0.0, lt=0.2)
    """d/D below which a crater is no longer recognisable (catalog ``visible``; sets the
    visible lifetime)."""
    ghost_depth_to_diameter: float = Field(0.02, gt=0.0, lt=0.2)
    """Older craters stay in the terrain as subtle 'ghost' relief until their d/D falls to
    this; still older ones are left to the base relief."""
    lod_min_cells: float = Field(2.0, gt=0.0)
    """Craters smaller than this many grid cells are not stamped into a patch."""
    ghost_lod_min_cells: float = Field(4.0, gt=0.0)
    """Ghost (no longer recognisable) and obliterated craters smaller than this many cells
    are not stamped either: their few-centimetre relief is below the grid's own roughness."""

    @model_validator(mode="after")
    def _range(self):
        require_smaller("d_min_m", self.d_min_m, "d_max_m", self.d_max_m)
        require_smaller("ghost_depth_to_diameter", self.ghost_depth_to_diameter,
                        "visible_depth_to_diameter", self.visible_depth_to_diameter)
        if self.d_min_m < 0.125:
            raise ValueError(f"d_min_m = {self.d_min_m!r}: expected >= 0.125 m")
        if self.d_max_m > 1.0e6:
            raise ValueError(f"d_max_m = {self.d_max_m!r}: expected <= 1e6 m")
        if self.sfd == "table" and not self.table_path:
            raise ValueError("sfd = 'table' needs table_path (CSV with D_m, N_cum_per_m2)")
        return self

    @property
    def cap_equilibrium(self) -> bool:
        """Whether the Trask equilibrium cap is applied."""
        return self.sfd == "neukum" if self.equilibrium_cap is None else bool(self.equilibrium_cap)


class BoulderConfig(Section):
    """Boulders: rock fields on young craters' walls and ejecta, a sparse background."""

    enabled: bool = True
    model: Literal["nominal", "low", "high"] = "nominal"
    """SFD N(>=D) per m^2 (synthterrain / VIPER): 3.0e-4 D^-2.482 (nominal),
    1.0e-4 D^-1.75457 (low), 2.0e-3 D^-2.6607 (high)."""
    d_min_m: float = Field(0.1, gt=0.0)
    d_max_m: float = Field(10.0, gt=0.0)
    ejecta_enhancement: float = Field(20.0, ge=0.0)
    """Density on a fresh crater's walls and ejecta (rho 0.6-2 R), in units of the SFD."""
    lifetime_myr: float = Field(300.0, gt=0.0)
    """Rocky ejecta survive about 40-300 Myr; the density decays as exp(-age/lifetime)."""
    background_fraction: float = Field(0.02, ge=0.0)
    """Density of isolated boulders away from young craters, in units of the SFD."""
    height_ratio: float = Field(0.5, gt=0.0, le=1.0)
    """Boulder height / diameter (half-spheroid)."""
    min_host_crater_m: float = Field(20.0, gt=0.0)
    """Smallest crater that excavates blocks (several regolith thicknesses deep)."""
    lod_min_cells: float = Field(2.0, gt=0.0)

    @model_validator(mode="after")
    def _range(self):
        require_smaller("d_min_m", self.d_min_m, "d_max_m", self.d_max_m)
        return self


class MaturityConfig(Section):
    """Optical maturity: fresh craters and their ejecta are brighter than the mature regolith
    and fade as space weathering and gardening mature them (albedo multiplier of the patch)."""

    enabled: bool = True
    fresh_brightening: float = Field(0.8, ge=0.0, le=5.0)
    """Albedo increase of a fresh crater's interior and proximal ejecta (0.8: 1.8 x the mature
    albedo; fresh mare craters are 1.5-2x brighter in LROC WAC normal albedo), for craters of
    200 m and more; smaller ones as sqrt(D / 200 m) (thin, patchy ejecta). Assumption."""
    timescale_gyr: float = Field(1.0, gt=0.0, le=10.0)
    """e-folding time of the brightening of a crater >= 1 km; smaller ones mature faster, in
    proportion to D / 1 km (thin ejecta are gardened sooner: ~10 Myr for 10 m). Project
    assumption: Copernican rays fade in ~1 Gyr."""
    ray_min_brightening: float = Field(0.3, ge=0.0)
    """Craters whose current brightening exceeds this (and at least ray_min_diameter_m
    across) also carry rays."""
    ray_min_diameter_m: float = Field(100.0, ge=0.0)
    rays: int = Field(10, ge=0, le=64)
    """Rays per rayed crater (random azimuths from the crater's stream)."""
    ray_extent: float = Field(10.0, ge=2.0, le=30.0)
    """Ray length in crater radii."""
    dark_halo_fraction: float = Field(0.0, ge=0.0, le=1.0)
    """Share of craters that excavated darker material (dark-halo craters): their halo darkens."""


class DemConfig(Section):
    """A real DEM base layer: float raster on a simple-cylindrical (lat/lon) grid.

    Pixel centres span [lat_min_deg, lat_max_deg] x [lon_min_deg, lon_max_deg]; row 0 is the
    northern edge. Heights (after ``scale`` and ``offset``) are metres above the reference sphere.
    """

    path: str
    lat_min_deg: float = Field(ge=-90.0, le=90.0)
    lat_max_deg: float = Field(ge=-90.0, le=90.0)
    lon_min_deg: float = Field(ge=-360.0, le=360.0)
    lon_max_deg: float = Field(ge=-360.0, le=360.0)
    scale: float = 1.0
    offset_m: float = 0.0
    nodata: float | None = None

    @model_validator(mode="after")
    def _bounds(self):
        if not self.lat_min_deg < self.lat_max_deg:
            raise ValueError(f"lat_min_deg = {self.lat_min_deg!r} must be < lat_max_deg = {self.lat_max_deg!r}")
        if not self.lon_min_deg < self.lon_max_deg:
            raise ValueError(f"lon_min_deg = {self.lon_min_deg!r} must be < lon_max_deg = {self.lon_max_deg!r}")
        return self


class TerrainConfig(Section):
    """The procedural world."""

    site_lat_deg: float = Field(0.0, ge=-90.0, le=90.0)
    """World site: origin of the world map on which relief lattices and crater cells are keyed."""
    site_lon_deg: float = Field(0.0, ge=-180.0, le=360.0)
    relief: ReliefConfig = Field(default_factory=ReliefConfig)
    craters: CraterConfig = Field(default_factory=CraterConfig)
    boulders: BoulderConfig = Field(default_factory=BoulderConfig)
    maturity: MaturityConfig = Field(default_factory=MaturityConfig)
    dem: DemConfig | None = None
    max_patch_memory_gb: float | None = Field(None, gt=0.0)
    """Refuse patches whose estimated working memory exceeds this (default: 80 % of RAM)."""

    @property
    def site_lat_rad(self) -> float:
        return math.radians(self.site_lat_deg)

    @property
    def site_lon_rad(self) -> float:
        return math.radians(self.site_lon_deg)
