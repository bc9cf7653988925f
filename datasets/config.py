"""Schemas of the ``trajectory`` and ``output`` sections (owned by lunarsim.datasets).

The ``trajectory`` section has four parts:

``motion``
    What the spacecraft does, a discriminated union on ``kind``: ``circular_orbit``,
    ``descent_orbit``, ``powered_descent``, ``mission`` (LLO -> DOI -> powered descent),
    ``csv`` and ``pangu_flight`` (imported).
``attitude``
    Where it points: ``nadir`` / ``target`` (camera boresight to nadir / the landing site),
    ``thrust`` (body +z along the thrust), ``user`` (fixed quaternion or table), ``file``
    (the imported file's attitude); ``auto`` = ``file`` for imported trajectories, else ``target``.
``images``
    Image times and exposure.
``sensors``
    Navigation sensors (IMU, star tracker, altimeter), :class:`NavSensorsConfig`.

Vehicle and sensor defaults are project assumptions (REFERENCE.md: "the thesis tables for
sensors were not available"); every one is configurable.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from lunarsim.schema import Section, nonzero_vector, require_smaller

# ----------------------------------------------------------------------------- motion parts


class VehicleConfig(Section):
    """Lander propulsion (project assumption: a ~1.6 t lander at powered-descent initiation)."""

    mass_kg: float = Field(1600.0, gt=0.0)
    """Mass at powered-descent initiation [kg]."""
    dry_mass_kg: float = Field(700.0, gt=0.0)
    """Mass below which the propellant is exhausted [kg]."""
    isp_s: float = Field(320.0, gt=0.0)
    """Specific impulse of the main engine [s]."""
    max_thrust_n: float = Field(5500.0, gt=0.0)
    """Maximum thrust [N]; the guidance command is clipped to it."""

    @model_validator(mode="after")
    def _masses(self):
        require_smaller("dry_mass_kg", self.dry_mass_kg, "mass_kg", self.mass_kg)
        return self


class GuidanceConfig(Section):
    """Powered-descent phases (Apollo-style quartic targeting, see lunarsim.datasets.guidance).

    braking (periapsis -> high gate, pitch-over there) -> approach (high gate -> low gate
    above the site) -> vertical terminal descent at ``terminal_speed_m_s`` to touchdown.
    """

    braking_duration_s: float | None = Field(None, gt=0.0)
    """Braking phase duration; None: from ``braking_throttle`` and the vehicle's thrust."""
    braking_throttle: float = Field(0.75, gt=0.0, le=1.0)
    """Fraction of the initial maximum acceleration the braking phase starts with (when
    ``braking_duration_s`` is None)."""
    high_gate_altitude_m: float = Field(2000.0, gt=0.0)
    high_gate_speed_m_s: float = Field(60.0, gt=0.0)
    """Horizontal speed towards the site at the high gate."""
    approach_duration_s: float = Field(120.0, gt=0.0)
    low_gate_altitude_m: float = Field(30.0, gt=0.0)
    """Altitude above the site where the vertical terminal descent starts."""
    terminal_speed_m_s: float = Field(1.0, gt=0.0)
    """Constant descent rate of the terminal phase (= touchdown speed)."""

    @model_validator(mode="after")
    def _gates(self):
        if self.low_gate_altitude_m >= self.high_gate_altitude_m:
            raise ValueError(
                f"low_gate_altitude_m = {self.low_gate_altitude_m!r} must be below "
                f"high_gate_altitude_m = {self.high_gate_altitude_m!r}"
            )
        return self

    @property
    def terminal_duration_s(self) -> float:
        return self.low_gate_altitude_m / self.terminal_speed_m_s


class _PlaneMixin(Section):
    inclination_deg: float = Field(90.0, ge=0.0, le=180.0)
    ascending: bool = True
    """Fly over the site northbound (True) or southbound (False)."""
    j2: bool = False
    """Include the J2 zonal harmonic in the gravity model (point mass otherwise)."""


class CircularOrbitMotion(_PlaneMixin):
    """Circular orbit; by default placed so that it passes over the site at ``site_pass_s``."""

    kind: Literal["circular_orbit"] = "circular_orbit"
    altitude_km: float = Field(100.0, gt=0.0)
    raan_deg: float | None = None
    """Right ascension of the ascending node in the Moon-centred inertial frame (= pf at
    t = 0). None (with ``arg_latitude_deg`` None): chosen to overfly the site."""
    arg_latitude_deg: float | None = None
    """Argument of latitude at t = 0 (give with ``raan_deg``)."""
    site_pass_s: float = 0.0
    """Time of the pass over the site when the orbit is placed automatically."""
    duration_s: float | None = Field(None, gt=0.0)
    """Trajectory length; None: one orbital period."""

    @model_validator(mode="after")
    def _both(self):
        if (self.raan_deg is None) != (self.arg_latitude_deg is None):
            raise ValueError("give both raan_deg and arg_latitude_deg, or neither")
        return self


class DescentOrbitMotion(_PlaneMixin):
    """Descent orbit (~100 x 15 km) from the DOI point (t = 0, apoapsis) through periapsis."""

    kind: Literal["descent_orbit"] = "descent_orbit"
    apoapsis_altitude_km: float = Field(100.0, gt=0.0)
    periapsis_altitude_km: float = Field(15.0, gt=0.0)
    periapsis_uprange_km: float | None = None
    """Surface distance of the periapsis uprange of the site (negative: downrange). None: the
    powered-descent ground range of ``vehicle``/``guidance`` (periapsis = PDI point)."""
    duration_s: float | None = Field(None, gt=0.0)
    """None: half a period (apoapsis to periapsis)."""
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    guidance: GuidanceConfig = Field(default_factory=GuidanceConfig)

    @model_validator(mode="after")
    def _apsides(self):
        if self.periapsis_altitude_km > self.apoapsis_altitude_km:
            raise ValueError(
                f"periapsis_altitude_km = {self.periapsis_altitude_km!r} must not exceed "
                f"apoapsis_altitude_km = {self.apoapsis_altitude_km!r}"
            )
        return self


class PoweredDescentMotion(DescentOrbitMotion):
    """Powered descent from the descent-orbit periapsis (t = 0, PDI) to touchdown at the site."""

    kind: Literal["powered_descent"] = "powered_descent"  # type: ignore[assignment]
    hold_after_touchdown_s: float = Field(0.0, ge=0.0)
    """Keep the lander resting on the site this long after touchdown."""


class MissionMotion(_PlaneMixin):
    """Reference mission: circular LLO coast -> DOI (impulsive) -> descent orbit -> powered descent."""

    kind: Literal["mission"] = "mission"
    orbit_altitude_km: float = Field(100.0, gt=0.0)
    periapsis_altitude_km: float = Field(15.0, gt=0.0)
    coast_s: float = Field(600.0, ge=0.0)
    """Coast in the circular orbit before the DOI burn (t = 0 is the start of this coast)."""
    powered_descent: bool = True
    """False: stop at periapsis (orbit + descent orbit only)."""
    hold_after_touchdown_s: float = Field(0.0, ge=0.0)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    guidance: GuidanceConfig = Field(default_factory=GuidanceConfig)

    @model_validator(mode="after")
    def _apsides(self):
        if self.periapsis_altitude_km >= self.orbit_altitude_km:
            raise ValueError(
                f"periapsis_altitude_km = {self.periapsis_altitude_km!r} must be below "
                f"orbit_altitude_km = {self.orbit_altitude_km!r}"
            )
        return self


class CsvMotion(Section):
    """Imported CSV: columns ``t, x, y, z, qx, qy, qz, qw`` (header optional, '#' comments).

    Position [m] in ``frame``; quaternion scalar-last ``<frame>_from_<attitude_of>``. Velocity
    and acceleration come from a cubic spline through the positions.
    """

    kind: Literal["csv"] = "csv"
    file: str
    frame: Literal["pf", "site", "inertial"] = "pf"
    """pf: planet-fixed; site: ENU at the trajectory site; inertial: Moon-centred inertial
    (= pf at t = 0)."""
    attitude_of: Literal["body", "camera"] = "body"


class PanguFlightMotion(Section):
    """Imported PANGU flight file: ``start X Y Z yaw pitch roll`` lines, one per frame.

    X, Y, Z [m] in the site (ENU) frame; yaw, pitch, roll [deg] of the camera (convention in
    lunarsim.datasets.trajio). Line k is at time ``k / frame_rate_hz``.
    """

    kind: Literal["pangu_flight"] = "pangu_flight"
    file: str
    frame_rate_hz: float = Field(1.0, gt=0.0)


Motion = Annotated[
    CircularOrbitMotion
    | DescentOrbitMotion
    | PoweredDescentMotion
    | MissionMotion
    | CsvMotion
    | PanguFlightMotion,
    Field(discriminator="kind"),
]

# ----------------------------------------------------------------------------- attitude


class AttitudeConfig(Section):
    """Attitude profile and camera mount.

    Body frame: +z_body is the thrust axis (the engine pushes the vehicle along +z_body; "up"
    through the deck when landed). For ``thrust`` the roll about z_body puts +y_body along
    the cross-track direction (orbit normal). The camera mount ``body_from_cam`` is the
    quaternion ``camera_mount_xyzw`` or, when None, the boresight along -z_body tilted by
    ``camera_tilt_deg`` towards -x_body (image x along +y_body).
    """

    kind: Literal["auto", "nadir", "target", "thrust", "user", "file"] = "auto"
    camera_tilt_deg: float = Field(45.0, ge=0.0, le=90.0)
    """Project assumption: forward-down view in braking, off-nadir in the terminal phase."""
    camera_mount_xyzw: tuple[float, float, float, float] | None = None
    """body_from_cam quaternion (scalar-last); overrides camera_tilt_deg."""
    off_nadir_deg: float = Field(0.0, ge=0.0, lt=90.0)
    """nadir: the boresight tilted this far from nadir towards the flight direction (a
    forward-looking oblique view; the viewing-angle study). 0: straight down. The laws point
    the camera itself, so ``camera_tilt_deg`` (the mount) does not change the view."""
    quaternion_xyzw: tuple[float, float, float, float] | None = None
    """user: fixed ``<frame>_from_body`` quaternion (scalar-last)."""
    table: list[tuple[float, float, float, float, float]] | None = None
    """user: rows (t [s], qx, qy, qz, qw) of ``<frame>_from_body``, interpolated by slerp."""
    frame: Literal["pf", "inertial"] = "pf"
    """Frame of the user quaternions."""

    _nonzero = field_validator("camera_mount_xyzw", "quaternion_xyzw")(nonzero_vector)

    @model_validator(mode="after")
    def _user(self):
        for row in self.table or ():
            if not 0.0 < math.hypot(*row[1:]) < math.inf:
                raise ValueError(f"table row at t = {row[0]!r}: expected a non-zero quaternion")
        if self.off_nadir_deg > 0 and self.kind != "nadir":
            raise ValueError(f"off_nadir_deg = {self.off_nadir_deg!r} applies to kind 'nadir' only "
                             f"(kind = {self.kind!r}): set kind: nadir or off_nadir_deg: 0")
        if self.kind == "user" and (self.quaternion_xyzw is None) == (self.table is None):
            raise ValueError("attitude kind 'user' needs exactly one of quaternion_xyzw or table")
        if self.table is not None:
            ts = [row[0] for row in self.table]
            if len(ts) < 2 or any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
                raise ValueError("table needs >= 2 rows with strictly increasing times")
        return self


# ----------------------------------------------------------------------------- image times


#: Largest prescribed blur of each kind [px] (the schema's range); the scenario also keeps each
#: below MAX_BLUR_IMAGE_FRACTION x the smaller image side (the margin of a frame's own terrain
#: patch around its footprint covers that much extra view; the producer warns when the blurred
#: view leaves a patch reused from an earlier frame).
MAX_BLUR_PX = 256.0
MAX_BLUR_IMAGE_FRACTION = 0.1


class ImageBlurConfig(Section):
    """Prescribed camera motion over each exposure, on top of the trajectory (blur studies).

    The thesis's motion-blur studies (§10.2) sweep the blur itself in image pixels at a fixed
    exposure (so brightness and noise do not change): this section adds, symmetrically about
    the frame's mid-exposure pose (the labels' and ground truth's pose, which stays the
    trajectory's), a camera motion that gives each kind of blur its size in pixels
    (:mod:`lunarsim.datasets.blur`). Distances refer to the boresight's ground point on the
    sphere at the site's terrain level (depth ``Z`` from the mid-exposure pose); the corner
    radius is ``r = hypot(width_px, height_px) / 2``:

    * ``translation_blur_px``: the camera translates parallel to the image plane by
      ``translation_blur_px * Z / f`` so the boresight ground point moves that many pixels;
    * ``rotation_blur_px``: the camera rolls about its boresight by
      ``2 asin(rotation_blur_px / 2r)``, so the image corners move that many pixels (the
      rotational blur of image processing: arcs about the image centre; a rotation about an
      axis in the image plane shifts the image like a translation and is the translational
      study's business);
    * ``zoom_blur_px``: the camera moves along its boresight (towards the ground) by
      ``zoom_blur_px * Z / r``, so the image corners move radially that many pixels.

    All zero (the default): the poses are the trajectory's alone, byte for byte.
    """

    translation_blur_px: float = Field(0.0, ge=0.0, le=MAX_BLUR_PX)
    translation_direction_deg: float | None = Field(None, ge=0.0, lt=360.0)
    """Direction of the camera's displacement in the image, from image +x (columns) towards +y
    (rows) [deg]; None: along the flight direction (the velocity's component in the image
    plane at shutter open; image +x when the camera moves along its boresight)."""
    rotation_blur_px: float = Field(0.0, ge=0.0, le=MAX_BLUR_PX)
    zoom_blur_px: float = Field(0.0, ge=0.0, le=MAX_BLUR_PX)

    @property
    def enabled(self) -> bool:
        """Whether any prescribed motion is added."""
        return self.translation_blur_px > 0.0 or self.rotation_blur_px > 0.0 or self.zoom_blur_px > 0.0


class ImageTimesConfig(Section):
    """Image times: ``start_s + k / frame_rate_hz`` for k < count (or up to start + duration)."""

    start_s: float = Field(0.0, ge=0.0)
    duration_s: float | None = Field(None, gt=0.0)
    """None (and count None): up to the end of the trajectory."""
    count: int | None = Field(None, ge=1)
    frame_rate_hz: float = Field(1.0, gt=0.0)
    """Images per second. The exposure (shutter open time) is the camera's:
    ``camera.sensor.exposure_s``, or up to ``auto_exposure.max_exposure_s`` in auto mode."""
    blur: ImageBlurConfig = Field(default_factory=ImageBlurConfig)
    """Prescribed motion blur [px] added over each exposure (default none)."""

    @model_validator(mode="after")
    def _one(self):
        if self.duration_s is not None and self.count is not None:
            raise ValueError("give duration_s or count, not both")
        return self


# ----------------------------------------------------------------------------- nav sensors

_DEG_H = math.radians(1.0) / 3600.0  # deg/h -> rad/s
_UG = 9.80665e-6  # micro-g -> m/s^2


class ImuConfig(Section):
    """Strapdown IMU (project assumption: tactical grade, REFERENCE.md).

    measured = (I + scale + misalignment) truth + bias + white noise; bias = turn-on constant
    + first-order Gauss-Markov (bias instability sigma, correlation time).
    """

    enabled: bool = True
    rate_hz: float = Field(200.0, ge=100.0, le=10_000.0)
    output: Literal["increments", "rates"] = "increments"
    """increments: delta-angle [rad] and delta-velocity [m/s] per sample; rates: [rad/s], [m/s^2]."""
    gyro_bias_deg_h: float = Field(1.0, ge=0.0)
    gyro_bias_instability_deg_h: float = Field(0.1, ge=0.0)
    gyro_bias_correlation_s: float = Field(300.0, gt=0.0)
    gyro_arw_deg_sqrt_h: float = Field(0.07, ge=0.0)
    gyro_scale_factor_ppm: float = Field(100.0, ge=0.0)
    gyro_misalignment_urad: float = Field(100.0, ge=0.0)
    accel_bias_ug: float = Field(200.0, ge=0.0)
    accel_bias_instability_ug: float = Field(20.0, ge=0.0)
    accel_bias_correlation_s: float = Field(300.0, gt=0.0)
    accel_vrw_m_s_sqrt_h: float = Field(0.05, ge=0.0)
    accel_scale_factor_ppm: float = Field(200.0, ge=0.0)
    accel_misalignment_urad: float = Field(100.0, ge=0.0)

    @property
    def gyro_bias(self) -> float:
        """Turn-on gyro bias 1-sigma per axis [rad/s]."""
        return self.gyro_bias_deg_h * _DEG_H

    @property
    def gyro_bias_instability(self) -> float:
        return self.gyro_bias_instability_deg_h * _DEG_H

    @property
    def gyro_arw(self) -> float:
        """Angle random walk [rad/sqrt(s)]."""
        return math.radians(self.gyro_arw_deg_sqrt_h) / 60.0

    @property
    def accel_bias(self) -> float:
        return self.accel_bias_ug * _UG

    @property
    def accel_bias_instability(self) -> float:
        return self.accel_bias_instability_ug * _UG

    @property
    def accel_vrw(self) -> float:
        """Velocity random walk [m/s/sqrt(s)]."""
        return self.accel_vrw_m_s_sqrt_h / 60.0


class StarTrackerConfig(Section):
    """Star tracker (project assumption: 10 arcsec 1-sigma cross-boresight)."""

    enabled: bool = True
    rate_hz: float = Field(5.0, gt=0.0)
    sigma_arcsec: float = Field(10.0, ge=0.0)
    """1-sigma attitude noise about each cross-boresight axis."""
    roll_sigma_arcsec: float = Field(60.0, ge=0.0)
    """1-sigma about the boresight (typically several times worse)."""
    boresight_body: tuple[float, float, float] = (0.0, 0.0, 1.0)
    moon_exclusion_deg: float = Field(15.0, ge=0.0, lt=180.0)
    """Margin beyond the Moon's angular radius (bright-limb exclusion)."""
    sun_exclusion_deg: float = Field(30.0, ge=0.0, lt=180.0)
    """Half-angle around the Sun (applied when a Sun direction is given)."""

    _nonzero = field_validator("boresight_body")(nonzero_vector)


class AltimeterConfig(Section):
    """Laser/radar altimeter (project assumption: 1 % of range)."""

    enabled: bool = True
    rate_hz: float = Field(10.0, gt=0.0)
    sigma_percent: float = Field(1.0, ge=0.0)
    max_range_m: float = Field(50_000.0, gt=0.0)
    boresight_body: tuple[float, float, float] = (0.0, 0.0, -1.0)

    _nonzero = field_validator("boresight_body")(nonzero_vector)


class NavSensorsConfig(Section):
    """Navigation sensors simulated from the truth trajectory (lunarsim.datasets.navsensors)."""

    imu: ImuConfig = Field(default_factory=ImuConfig)
    star_tracker: StarTrackerConfig = Field(default_factory=StarTrackerConfig)
    altimeter: AltimeterConfig = Field(default_factory=AltimeterConfig)


# ----------------------------------------------------------------------------- section


class TrajectoryConfig(Section):
    """Spacecraft trajectory (truth), attitude, image times and navigation sensors."""

    site_lat_deg: float | None = Field(None, ge=-90.0, le=90.0)
    """Landing site / target; None: the terrain site (terrain.site_lat_deg)."""
    site_lon_deg: float | None = Field(None, ge=-180.0, le=360.0)
    motion: Motion = Field(default_factory=CircularOrbitMotion)
    attitude: AttitudeConfig = Field(default_factory=AttitudeConfig)
    images: ImageTimesConfig = Field(default_factory=ImageTimesConfig)
    sensors: NavSensorsConfig = Field(default_factory=NavSensorsConfig)

    @model_validator(mode="after")
    def _site(self):
        if (self.site_lat_deg is None) != (self.site_lon_deg is None):
            raise ValueError("give both site_lat_deg and site_lon_deg, or neither")
        return self

    @property
    def kind(self) -> str:
        """The motion kind (``motion.kind``)."""
        return self.motion.kind

    @property
    def frame_rate_hz(self) -> float:
        return self.images.frame_rate_hz


class PatchScheduleConfig(Section):
    """How ``lunarsim generate`` chooses the terrain patch of each frame (datasets.sequence).

    Each frame's footprint (the ground seen through the image border, from the shutter-open
    and -close poses) sets the patch: its cell is ``resolution_factor`` x the ground pixel size
    at the image centre, rounded down to a power of two metres; a patch is reused while it
    covers the footprint at the same level, else a new one is centred on the footprint.
    """

    resolution_factor: float = Field(0.5, gt=0.0, le=4.0)
    """Patch cell size / ground pixel size (0.5: half a pixel, as the issue asks)."""
    margin: float = Field(1.3, ge=1.0, le=4.0)
    """Patch side / footprint diameter when a new patch is built."""
    max_cells: int = Field(2049, ge=65, le=8193)
    """Nodes per patch side at most; beyond, the cell is coarsened (memory and BVH size)."""
    min_resolution_m: float = Field(0.0625, gt=0.0)
    """Finest cell ever used [m] (the last metres of a descent), rounded up to a power of two."""
    horizon_range_factor: float = Field(3.0, ge=1.0, le=100.0)
    """Single patches: rays above the horizon are clipped at this many times the boresight
    range (a clipmap reaches the horizon instead)."""
    lod: Literal["auto", "patch", "clipmap"] = "auto"
    """Terrain of a frame: one patch; a clipmap (lunarsim.terrain.clipmap: nested levels, the
    patch cell at the boresight's ground point doubling per level, each level a window fitted
    to the ground the frame sees at that cell: terrain.clipmap.frustum_windows, the horizon
    included); auto: a clipmap for oblique views (slant ranges across the image border differ
    by more than ``clipmap_range_ratio``, or part of it sees the sky), else a patch."""
    clipmap_cells: int = Field(1024, ge=16, le=8192)
    """Widest clipmap level but the coarsest [cells] (a multiple of 4): a finer level's window
    is cut on its side away from the camera to this (the next level covers the rest)."""
    clipmap_cell_factor: float = Field(1.5, gt=0.0, le=8.0)
    """Clipmap levels: wherever the frame sees the terrain its cell is at most this many times
    ``resolution_factor`` x the pixel footprint there (slant range / focal length: a cell
    projects to at most resolution_factor x clipmap_cell_factor pixels, unless clipmap_cells
    cuts a level); the finest level keeps the patch cell (rounded down: at most
    resolution_factor x the footprint at the boresight)."""
    clipmap_range_ratio: float = Field(2.0, gt=1.0)
    """auto: longest / shortest slant range to the ground across the image border beyond which
    a frame gets a clipmap."""

    @field_validator("clipmap_cells")
    @classmethod
    def _multiple_of_4(cls, v: int) -> int:
        if v % 4:
            raise ValueError(f"clipmap_cells = {v}: expected a multiple of 4")
        return v


class OutputConfig(Section):
    """What a dataset directory holds and how its files are encoded (lunarsim.datasets.writer).

    Every encoding is deterministic: the same scenario gives the same bytes.
    """

    image_format: Literal["png", "tiff"] = "png"
    """16-bit grayscale PNG (``frames/<index>.png``) or zlib TIFF."""
    layers: list[Literal["radiance", "range", "depth", "normal", "position", "incidence",
                         "emission", "shadow", "crater_id"]] = Field(
        default_factory=lambda: ["radiance", "range"]
    )
    """Float layers written as OpenEXR (``layers/<index>_<layer>.exr``)."""
    png_compression_level: int = Field(3, ge=0, le=9)
    """zlib level of the PNG images (0 = stored, 9 = smallest). Noisy 16-bit images: level 3
    is ~6x faster than 6 for ~2 % larger files (1024^2: 50 ms vs 300 ms)."""
    exr_compression: Literal["zip", "zips", "piz", "rle", "none"] = "zip"
    """OpenEXR compression of the layers (all lossless)."""
    expected_electrons: bool = False
    """Also write the sensor's noise-free expected-electrons layer (``layers/<i>_expected_e.exr``)."""
    measurement_margin_s: float = Field(1.0, ge=0.0)
    """IMU / star tracker / altimeter tables cover the image span plus this margin each side [s]."""
    truth_rate_hz: float = Field(10.0, gt=0.0, le=1000.0)
    """Rate of the trajectory truth table ``tables/truth.csv``."""
    patches: PatchScheduleConfig = Field(default_factory=PatchScheduleConfig)
