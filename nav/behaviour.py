"""Behavioural image-processing models: filter measurements without rendering.

A fast measurement source for Monte Carlo studies (:mod:`lunarsim.nav.montecarlo`): it turns a
truth :class:`~lunarsim.datasets.trajectory.Trajectory` and the terrain's crater population
into the records of :mod:`lunarsim.nav.measurements`, drawing the image-processing errors
from small parametric models whose defaults are the project's measured figures (demo
scoring: strict detection rate ~0.54, false-match rate ~0.08, centre noise ~1 px) and which
:func:`fit_models` refits from scored results (``lunarsim score`` folders, ``lunarsim sweep``
folders).

Two steps keep a study cheap:

1. :func:`build_scene` evaluates everything that does not depend on the run once (the truth
   at IMU steps, star-tracker and altimeter epochs and images; per image the catalog craters
   the camera resolves), giving a :class:`Scene` that is shipped to every worker.
2. :func:`generate` draws one run's measurements from a :class:`Scene` and a generator.

Craters
    Taken from the terrain's own crater population (:meth:`lunarsim.terrain.World.population`,
    the deterministic SFD cells), per diameter band only where the band reaches
    ``crater_min_diameter_px`` in the image (band ``[2^b, 2^(b+1))`` m only over ground
    closer than ``2^(b+1) f / min_px``). Building ``World.catalog`` over the ~500 km ground
    track of the powered descent costs 3-10 s per image, the band-wise population ~0.05 s.
    Landmarks lie on the reference sphere (no relief, no degradation: every population
    crater is a catalog crater; the detection model accounts for the ones a detector misses).
Altimeter
    Slant range to the reference sphere (:func:`lunarsim.datasets.navsensors.sphere_raycaster`),
    so that the filter can predict it with the same raycaster.
IMU
    Increments pre-summed at ``imu_step_s`` (default 0.1 s, the filter's propagation step)
    instead of 200 Hz samples: the sum of N white increments has sigma sqrt(N) sigma_sample
    = ARW sqrt(step), which is what is drawn; biases are turn-on constants plus first-order
    Gauss-Markov processes discretised at the step; scale factor and misalignment as
    :class:`lunarsim.datasets.navsensors.Imu`. The truth increments are exact over each step
    (rotation vector of the body change; integrated specific force, in the body axes at the
    start of the step, as the dataset IMU).
Star tracker
    Validity (Moon / Sun exclusion) from :class:`lunarsim.datasets.navsensors.StarTracker`
    on the truth; its error model (cross-boresight / roll sigma in the tracker frame) drawn
    from the run's generator.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial.transform import Rotation

from lunarsim.errors import InputError
from lunarsim.schema import Section

from .measurements import (
    AltimeterMeasurement,
    CameraModel,
    CraterLosMeasurement,
    FeatureMeasurement,
    ImuBlock,
    PositionFixMeasurement,
    StarTrackerMeasurement,
)

log = logging.getLogger(__name__)

__all__ = [
    "DetectionModel", "FalseMatchModel", "CentreNoiseModel", "MapTieModel", "TrackModel",
    "BehaviourConfig", "Scene", "RunMeasurements", "build_scene", "generate", "fit_models",
    "camera_model",
]

_ARCSEC = math.radians(1.0 / 3600.0)
#: Median of the radial error of a 2-D isotropic Gaussian, in units of its per-axis sigma.
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))
#: Median of a chi distribution with 3 degrees of freedom.
_CHI3_MEDIAN = 1.5382


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64)))


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


# ----------------------------------------------------------------------------- models


class DetectionModel(Section):
    """Probability that a resolvable catalog crater is detected and matched.

    ``logit p = logit(rate_at_ref) + diameter_slope ln(D_px / ref_diameter_px)
    + sun_slope_per_deg (sun_elevation_deg - ref_sun_elevation_deg) + blur_slope_per_px blur_px``

    Defaults: the demo's strict detection rate 0.54 at the reference (15 px, Sun 30 deg, no
    blur); diameter slope 2 per e-fold (a 5 px crater 0.2, a 40 px one 0.9); low Sun helps
    shading-based detection up to the reference and blur hurts (0.3 logit per px).
    """

    rate_at_ref: float = Field(0.54, gt=0.0, lt=1.0)
    ref_diameter_px: float = Field(15.0, gt=0.0)
    diameter_slope: float = Field(2.0, ge=0.0)
    ref_sun_elevation_deg: float = 30.0
    sun_slope_per_deg: float = 0.0
    blur_slope_per_px: float = Field(-0.3, le=0.0)
    min_diameter_px: float = Field(5.0, gt=0.0)
    """Craters smaller than this in the image are never reported."""

    def probability(self, diameter_px, sun_elevation_deg=None, blur_px=0.0) -> NDArray[np.float64]:
        """Detection probability (N,) of craters of diameter_px (N,) [px]."""
        d = np.asarray(diameter_px, dtype=np.float64)
        sun = self.ref_sun_elevation_deg if sun_elevation_deg is None else sun_elevation_deg
        z = (_logit(self.rate_at_ref) + self.diameter_slope * np.log(np.maximum(d, 1e-9) / self.ref_diameter_px)
             + self.sun_slope_per_deg * (np.asarray(sun, dtype=np.float64) - self.ref_sun_elevation_deg)
             + self.blur_slope_per_px * np.asarray(blur_px, dtype=np.float64))
        return np.where(d >= self.min_diameter_px, _sigmoid(z), 0.0)


class FalseMatchModel(Section):
    """Fraction of reported matches paired with a wrong landmark (demo: 0.08).

    ``logit rate = logit(rate) + blur_slope_per_px blur_px``; the wrong landmark is another
    catalog crater resolved in the same image, by default one of its nearest neighbours.
    """

    rate: float = Field(0.08, ge=0.0, lt=1.0)
    blur_slope_per_px: float = 0.0
    neighbours: int = Field(3, ge=0)
    """The wrong landmark is one of the ``neighbours`` craters nearest (in the image) to the
    detected one (the confusion a verified match can make); 0: any crater in the image (a
    gross outlier, which a wide prior cannot gate)."""

    def probability(self, blur_px=0.0) -> float:
        if self.rate == 0.0:
            return 0.0
        return float(_sigmoid(_logit(self.rate) + self.blur_slope_per_px * float(blur_px)))


class CentreNoiseModel(Section):
    """1-sigma crater-centre noise per axis [px]: ``sqrt(sigma_px^2 + (blur_gain blur_px)^2
    + (diameter_fraction D_px)^2)`` (demo: ~1 px)."""

    sigma_px: float = Field(1.0, gt=0.0)
    blur_gain: float = Field(0.3, ge=0.0)
    diameter_fraction: float = Field(0.02, ge=0.0)

    def sigma(self, diameter_px, blur_px=0.0) -> NDArray[np.float64]:
        d = np.asarray(diameter_px, dtype=np.float64)
        return np.sqrt(self.sigma_px**2 + (self.blur_gain * blur_px) ** 2 + (self.diameter_fraction * d) ** 2)


class MapTieModel(Section):
    """Catalog (map-tie) 1-sigma per axis of a landmark [m]: ``sigma_m + diameter_fraction D``.

    Each crater's catalog error is fixed for a run (a map error, not noise): drawn from a hash
    of (run key, crater id)."""

    sigma_m: float = Field(2.0, ge=0.0)
    diameter_fraction: float = Field(0.01, ge=0.0)
    fixed_per_crater: bool = True
    """True: a crater's catalog error is the same in every image of a run (a map error; the
    filter's default ``crater_map_tie = "repeated"`` models it); False: drawn anew in each
    image (white: pair it with the filter's ``crater_map_tie = "white"``, the default would
    be conservative)."""

    def sigma(self, diameter_m) -> NDArray[np.float64]:
        return self.sigma_m + self.diameter_fraction * np.asarray(diameter_m, dtype=np.float64)


class TrackModel(Section):
    """Feature tracks: terrain points seen by the true camera, with pixel noise.

    ``n_features`` tracks are kept; a track is lost with ``loss_probability`` per image (or
    leaving the image by ``margin_px``) and replaced by a new one at a random pixel."""

    n_features: int = Field(40, ge=0)
    sigma_px: float = Field(0.5, gt=0.0)
    loss_probability: float = Field(0.05, ge=0.0, le=1.0)
    margin_px: float = Field(8.0, ge=0.0)


class BehaviourConfig(Section):
    """Behavioural measurement source (see the module docstring)."""

    detection: DetectionModel = Field(default_factory=DetectionModel)
    false_match: FalseMatchModel = Field(default_factory=FalseMatchModel)
    centre_noise: CentreNoiseModel = Field(default_factory=CentreNoiseModel)
    map_tie: MapTieModel = Field(default_factory=MapTieModel)
    tracks: TrackModel = Field(default_factory=TrackModel)
    max_craters_per_image: int = Field(30, ge=1)
    """Reported matches are capped (a random subset of the detected ones)."""
    scene_craters_per_image: int = Field(400, ge=1)
    """The scene keeps a uniform random subset of this many resolved craters per image (the
    same distribution of reported matches as long as the detected ones exceed
    ``max_craters_per_image``; keeps the scene small)."""
    min_craters_for_fix: int = Field(3, ge=3)
    fix_attitude_sigma_arcsec: float = Field(20.0, ge=0.0)
    """Attitude knowledge of the position fix (the star tracker's) [arcsec, per axis]."""
    image_latency_s: float = Field(0.0, ge=0.0)
    """t_available - t of image measurements (image-processing latency) [s]."""
    exposure_s: float = Field(0.005, ge=0.0)
    """Exposure giving the motion blur [px] the models see."""
    imu_step_s: float = Field(0.1, gt=0.0)
    """IMU increments are pre-summed at this step (module docstring)."""
    star_tracker_rate_hz: float | None = Field(None, gt=0.0)
    """Use the scenario's star-tracker epochs decimated to about this rate (None: all). The
    filter steps at every measurement time, so high rates cost filter time."""
    altimeter_rate_hz: float | None = Field(None, gt=0.0)
    """Likewise for the altimeter (None: the scenario's rate)."""


# ----------------------------------------------------------------------------- scene


@dataclass(frozen=True)
class ImageTruth:
    """Truth of one image: camera pose and the resolvable catalog craters."""

    t: float
    position_pf: NDArray[np.float64]        # (3,) camera centre [m]
    q_pf_from_cam: NDArray[np.float64]      # (4,) xyzw
    pf_from_cam: NDArray[np.float64]        # (3, 3) the same rotation as a matrix
    crater_id: NDArray[np.int64]            # (N,)
    landmark_pf: NDArray[np.float64]        # (N, 3) [m]
    uv: NDArray[np.float64]                 # (N, 2) true projections [px]
    diameter_px: NDArray[np.float64]        # (N,)
    diameter_m: NDArray[np.float64]         # (N,)
    blur_px: float
    uid: NDArray[np.int64] | None = None    # (N,) index of each crater in Scene.crater_ids


@dataclass(frozen=True)
class Scene:
    """Run-independent truth of a behavioural study (shipped once to every worker).

    ``imu_*`` over steps k covering (imu_t[k] - step, imu_t[k]]; ``st_*`` star-tracker epochs;
    ``alt_*`` altimeter epochs; ``images`` per image."""

    t_start: float
    t_end: float
    camera: CameraModel
    sun_elevation_deg: float
    imu_step_s: float
    imu_t: NDArray[np.float64]
    imu_dtheta: NDArray[np.float64]
    imu_dv: NDArray[np.float64]
    st_t: NDArray[np.float64]
    st_q_i_from_body: NDArray[np.float64]
    st_sigma_rad: NDArray[np.float64]           # (3,) tracker-frame sigmas (x, y, roll)
    st_body_from_tracker: NDArray[np.float64]   # (3, 3)
    alt_t: NDArray[np.float64]
    alt_range_m: NDArray[np.float64]
    alt_sigma_fraction: float
    alt_boresight_body: NDArray[np.float64]
    images: tuple[ImageTruth, ...]
    imu_config: object
    radius_m: float
    crater_ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    """Sorted union of the images' crater ids (``ImageTruth.uid`` indexes it)."""


def camera_model(scenario, body_from_cam: Rotation) -> CameraModel:
    """The filter's :class:`CameraModel` from ``scenario.camera`` and the mount."""
    c = scenario.camera
    cx = (c.width_px - 1) / 2.0 if c.cx_px is None else c.cx_px
    cy = (c.height_px - 1) / 2.0 if c.cy_px is None else c.cy_px
    return CameraModel(c.fx, c.fy, cx, cy, c.width_px, c.height_px, body_from_cam)


def _project(points_pf, position_pf, pf_from_cam, cam: CameraModel):
    """(N, 2) pixels and (N,) depth of planet-fixed points (``pf_from_cam`` a Rotation or a
    3 x 3 matrix)."""
    m = pf_from_cam.as_matrix() if isinstance(pf_from_cam, Rotation) else pf_from_cam
    x = (np.asarray(points_pf) - position_pf) @ m
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([cam.fx * x[:, 0] / z + cam.cx, cam.fy * x[:, 1] / z + cam.cy], axis=1)
    return uv, z


def _rays_pf(uv, pf_from_cam, cam: CameraModel):
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    d = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))], axis=1)
    m = pf_from_cam.as_matrix() if isinstance(pf_from_cam, Rotation) else pf_from_cam
    d = d @ m.T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _image_craters(world, pos_pf, pf_from_cam: Rotation, cam: CameraModel, min_px: float, cast,
                   cache: dict | None = None):
    """Catalog craters resolved (>= min_px) inside the image, band by band (module docstring).

    ``cache`` (a dict kept by the caller across the images of one world): each band's last
    cell span with its craters (id, diameter, unit vector, landmark); consecutive images that
    visit the same cells of a band reuse them instead of gathering and mapping them again.
    The craters of a span do not depend on the box that led to it, so the result is the same."""
    uu, vv = np.meshgrid(np.linspace(0, cam.width_px - 1, 9), np.linspace(0, cam.height_px - 1, 9))
    d = _rays_pf(np.stack([uu.ravel(), vv.ravel()], 1), pf_from_cam, cam)
    s = cast(np.repeat(pos_pf[None], len(d), 0), d)
    ok = np.isfinite(s)
    empty = (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    if not ok.any() or world.sfd is None:
        return empty
    g = pos_pf + s[ok, None] * d[ok]
    X, Y = world.map.xy_from_unit(g / np.linalg.norm(g, axis=1, keepdims=True))
    s_ok = s[ok]
    f = max(cam.fx, cam.fy)
    cfg = world.config.craters
    parts = []
    b = int(math.floor(math.log2(max(cfg.d_min_m, min_px * s_ok.min() / f))))
    while 2.0**b < cfg.d_max_m:
        near = s_ok <= 2.0 ** (b + 1) * f / min_px
        if near.any():
            pad = 2.0 ** (b + 1)
            box = (X[near].min() - pad, X[near].max() + pad, Y[near].min() - pad, Y[near].max() + pad)
            parts.append(_band_craters(world, box, b, cache))
        if near.all() and 2.0**b * f / s_ok.max() > max(cam.width_px, cam.height_px):
            break
        b += 1
    if not parts:
        return empty
    ids, dm, unit, lm = (np.concatenate([p[k] for p in parts]) for k in range(4))
    uv, z = _project(lm, pos_pf, pf_from_cam, cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        dpx = dm * f / z
    keep = ((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width_px - 1) & (uv[:, 1] >= 0)
            & (uv[:, 1] <= cam.height_px - 1) & (dpx >= min_px))
    # facing the camera (not beyond the horizon)
    keep &= np.sum((pos_pf - lm) * unit, axis=1) > 0
    o = np.argsort(ids[keep], kind="stable")
    return ids[keep][o], lm[keep][o], uv[keep][o], dpx[keep][o], dm[keep][o]


def _band_craters(world, box, b: int, cache: dict | None):
    """(id, diameter [m], unit vector, landmark pf [m]) of the band-b craters [2^b, 2^(b+1)) m
    in the cells reaching ``box``, sorted by id; through ``cache`` (:func:`_image_craters`)."""
    ci, cj = world.cell_span(box, b)
    span = (ci.start, ci.stop, cj.start, cj.stop)
    if cache is not None:
        got = cache.get(b)
        if got is not None and got[0] == span:
            return got[1]
    p = world.population(box, 2.0**b, 2.0 ** (b + 1), margin=0.0)
    unit = world.map.unit_from_xy(p.X, p.Y)
    cols = (p.id, p.d, unit, unit * world.radius_m)
    if cache is not None:
        cache[b] = (span, cols)
    return cols


def _imu_truth(traj, t_end_steps: NDArray, step: float):
    from lunarsim.datasets.navsensors import _integrate_force

    ta = t_end_steps - step
    ca = traj.inertial_from_body(ta)
    cb = traj.inertial_from_body(t_end_steps)
    dtheta = (ca.inv() * cb).as_rotvec()
    dv = ca.inv().apply(_integrate_force(traj, ta, t_end_steps))
    return dtheta, dv


def _blur_px(traj, t: float, cam: CameraModel, exposure_s: float, cast) -> float:
    """Image motion of the boresight ground point over the exposure [px]."""
    if exposure_s <= 0:
        return 0.0
    t1 = min(t + exposure_s, traj.t_end)
    p0, r0 = traj.camera_pose(t)
    p1, r1 = traj.camera_pose(t1)
    return _blur_px_of_poses(p0[0], r0[0].as_matrix(), p1[0], r1[0].as_matrix(), cam, cast)


def _blur_px_of_poses(p0, m0, p1, m1, cam: CameraModel, cast) -> float:
    """:func:`_blur_px` of the camera poses at shutter open (p0 pf [m], ``pf_from_cam`` m0)
    and close (p1, m1)."""
    ray = m0[:, 2]
    s = cast(p0[None], ray[None])[0]
    if not np.isfinite(s):
        return 0.0
    uv, _ = _project((p0 + s * ray)[None], p1, m1, cam)
    return float(np.hypot(uv[0, 0] - cam.cx, uv[0, 1] - cam.cy))


def _decimate(index: NDArray, rate_hz: float, want_hz: float | None) -> NDArray[np.bool_]:
    k = 1 if want_hz is None else max(1, int(round(rate_hz / want_hz)))
    return np.asarray(index) % k == 0


def build_scene(scenario, trajectory, *, t_start: float, t_end: float, config: BehaviourConfig | None = None,
                world=None) -> Scene:
    """The run-independent truth of a behavioural study over [t_start, t_end] [s].

    Parameters
    ----------
    scenario : lunarsim.config.Scenario
        Sensors (``trajectory.sensors``), camera, images, illumination, terrain.
    trajectory : Trajectory
        The truth (:func:`lunarsim.datasets.trajectory.trajectory_from_scenario`).
    t_start, t_end : float
        Span [s] (inside the trajectory).
    world : lunarsim.terrain.World, optional
        Default ``World(scenario.terrain, scenario.seed)``.
    """
    from lunarsim.datasets.navsensors import Altimeter, StarTracker, sphere_raycaster
    from lunarsim.terrain.world import World

    config = config or BehaviourConfig()
    if not trajectory.t_start - 1e-9 <= t_start < t_end <= trajectory.t_end + 1e-9:
        raise InputError(f"span [{t_start!r}, {t_end!r}] s: expected within the trajectory "
                         f"[{trajectory.t_start!r}, {trajectory.t_end!r}] s")
    world = world or World(scenario.terrain, scenario.seed)
    sens = scenario.trajectory.sensors
    cam = camera_model(scenario, trajectory.body_from_cam)
    cast = sphere_raycaster(world.radius_m)
    step = config.imu_step_s
    n_steps = int(math.floor((t_end - t_start) / step + 1e-9))
    imu_t = t_start + step * np.arange(1, n_steps + 1)
    dtheta, dv = _imu_truth(trajectory, imu_t, step)
    t_end = float(imu_t[-1])  # the filter ends at the last IMU step: nothing later
    st = StarTracker(sens.star_tracker, seed=scenario.seed).measure(trajectory, t_start, t_end + 1e-9)
    valid = st.valid & (st.t > t_start) & (st.t <= t_end) & _decimate(st.index, sens.star_tracker.rate_hz,
                                                                       config.star_tracker_rate_hz)
    st_q = trajectory.inertial_from_body(st.t[valid]).as_quat() if valid.any() else np.zeros((0, 4))
    sc = sens.star_tracker
    alt = Altimeter(sens.altimeter, seed=scenario.seed).measure(trajectory, t_start, t_end + 1e-9, raycast=cast)
    a_ok = alt.valid & (alt.t > t_start) & (alt.t <= t_end) & _decimate(alt.index, sens.altimeter.rate_hz,
                                                                         config.altimeter_rate_hz)
    images = []
    pick = np.random.default_rng(np.random.SeedSequence(scenario.seed, spawn_key=(0xBE4A,)))
    img_dt = 1.0 / scenario.trajectory.images.frame_rate_hz
    t_img = np.arange(t_start + img_dt, t_end - config.image_latency_s - config.exposure_s, img_dt)
    if len(t_img):  # every image's pose in one evaluation (and at shutter close, for the blur)
        p_img, r_img = trajectory.camera_pose(t_img)
        q_img, m_img = r_img.as_quat(), r_img.as_matrix()
        if config.exposure_s > 0:
            p_cls, r_cls = trajectory.camera_pose(np.minimum(t_img + config.exposure_s, trajectory.t_end))
            m_cls = r_cls.as_matrix()
    bands: dict = {}  # each band's last cells, reused by the next images (_image_craters)
    for i, t in enumerate(t_img):
        cols = _image_craters(world, p_img[i], m_img[i], cam, config.detection.min_diameter_px, cast, bands)
        if len(cols[0]) > config.scene_craters_per_image:
            sel = np.sort(pick.choice(len(cols[0]), config.scene_craters_per_image, replace=False))
            cols = tuple(c[sel] for c in cols)
        ids, lm, uv, dpx, dm = cols
        blur = (_blur_px_of_poses(p_img[i], m_img[i], p_cls[i], m_cls[i], cam, cast) if config.exposure_s > 0
                else 0.0)
        images.append(ImageTruth(float(t), p_img[i], q_img[i], m_img[i], ids, lm, uv, dpx, dm, blur))
    all_ids = np.unique(np.concatenate([i.crater_id for i in images])) if images else np.zeros(0, np.int64)
    images = [replace(i, uid=np.searchsorted(all_ids, i.crater_id)) for i in images]
    log.info("behavioural scene: %d IMU steps, %d images, %.0f craters per image", n_steps, len(images),
             np.mean([len(i.crater_id) for i in images]) if images else 0.0)
    return Scene(
        t_start=float(t_start), t_end=float(t_end), camera=cam,
        sun_elevation_deg=float(scenario.illumination.sun_elevation_deg), imu_step_s=step,
        imu_t=imu_t, imu_dtheta=dtheta, imu_dv=dv, st_t=st.t[valid], st_q_i_from_body=st_q,
        st_sigma_rad=np.array([sc.sigma_arcsec, sc.sigma_arcsec, sc.roll_sigma_arcsec]) * _ARCSEC,
        st_body_from_tracker=StarTracker(sc, seed=0).body_from_st.as_matrix(),
        alt_t=alt.t[a_ok], alt_range_m=alt.true_range_m[a_ok], alt_sigma_fraction=sens.altimeter.sigma_percent / 100,
        alt_boresight_body=np.asarray(sens.altimeter.boresight_body, float) / np.linalg.norm(sens.altimeter.boresight_body),
        images=tuple(images), imu_config=sens.imu, radius_m=world.radius_m, crater_ids=all_ids,
    )


# ----------------------------------------------------------------------------- one run


@dataclass(frozen=True)
class RunMeasurements:
    """One run's measurements and the IMU truth errors (for NEES of the bias states).

    ``gyro_bias`` / ``accel_bias`` (K, 3): the true biases at ``imu.t`` [rad/s], [m/s^2];
    ``gyro_matrix`` / ``accel_matrix`` (3, 3): the true ``I + scale + misalignment``."""

    imu: ImuBlock
    gyro_bias: NDArray[np.float64]
    accel_bias: NDArray[np.float64]
    star_tracker: list[StarTrackerMeasurement]
    altimeter: list[AltimeterMeasurement]
    crater_los: list[CraterLosMeasurement]
    position_fix: list[PositionFixMeasurement]
    features: list[FeatureMeasurement]
    gyro_matrix: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    accel_matrix: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))

    def all(self, kinds: Sequence[str]) -> list:
        """Measurements of the given kinds (``star_tracker``, ``altimeter``, ``crater_los``,
        ``position_fix``, ``features``), sorted by availability time."""
        out = [m for k in kinds for m in getattr(self, k)]
        return sorted(out, key=lambda m: (m.t if m.t_available is None else m.t_available, m.t))


def _gauss_markov(rng, n: int, sigma: float, tau: float, step: float) -> NDArray:
    phi = math.exp(-step / tau)
    w = rng.standard_normal((n, 3)) * sigma * math.sqrt(1.0 - phi * phi)
    w[0] = rng.standard_normal(3) * sigma
    from scipy.signal import lfilter

    return lfilter([1.0], [1.0, -phi], w, axis=0)


def _error_matrix(rng, scale_ppm: float, misalign_urad: float) -> NDArray:
    m = np.eye(3) + np.diag(rng.standard_normal(3) * scale_ppm * 1e-6)
    off = rng.standard_normal(6) * misalign_urad * 1e-6
    m[0, 1], m[0, 2], m[1, 0], m[1, 2], m[2, 0], m[2, 1] = off
    return m


def imu_block(scene: Scene, rng: np.random.Generator, *, matrices: bool = False) -> tuple:
    """Pre-summed IMU increments with errors (module docstring) and the true biases
    ``(imu, bg, ba)``; with ``matrices`` also the true sensor matrices ``(..., mg, ma)``."""
    c = scene.imu_config
    n, step = len(scene.imu_t), scene.imu_step_s
    bg = rng.standard_normal(3) * c.gyro_bias + _gauss_markov(rng, n, c.gyro_bias_instability, c.gyro_bias_correlation_s, step)
    ba = rng.standard_normal(3) * c.accel_bias + _gauss_markov(rng, n, c.accel_bias_instability, c.accel_bias_correlation_s, step)
    mg = _error_matrix(rng, c.gyro_scale_factor_ppm, c.gyro_misalignment_urad)
    ma = _error_matrix(rng, c.accel_scale_factor_ppm, c.accel_misalignment_urad)
    gyro = scene.imu_dtheta @ mg.T + bg * step + rng.standard_normal((n, 3)) * c.gyro_arw * math.sqrt(step)
    accel = scene.imu_dv @ ma.T + ba * step + rng.standard_normal((n, 3)) * c.accel_vrw * math.sqrt(step)
    if matrices:
        return ImuBlock(scene.imu_t.copy(), gyro, accel, "increments"), bg, ba, mg, ma
    return ImuBlock(scene.imu_t.copy(), gyro, accel, "increments"), bg, ba


def _star_tracker(scene: Scene, rng) -> list[StarTrackerMeasurement]:
    r = scene.st_body_from_tracker
    cov_body = r @ np.diag(scene.st_sigma_rad**2) @ r.T
    e = Rotation.from_rotvec((rng.standard_normal((len(scene.st_t), 3)) * scene.st_sigma_rad) @ r.T)
    if not len(scene.st_t):
        return []
    q = (Rotation.from_quat(scene.st_q_i_from_body) * e).as_quat()
    return [StarTrackerMeasurement(float(t), q[k], cov_body) for k, t in enumerate(scene.st_t)]


def _altimeter(scene: Scene, rng) -> list[AltimeterMeasurement]:
    r = scene.alt_range_m
    meas = r * (1.0 + rng.standard_normal(len(r)) * scene.alt_sigma_fraction)
    return [AltimeterMeasurement(float(t), float(m), float(s * scene.alt_sigma_fraction), scene.alt_boresight_body)
            for t, m, s in zip(scene.alt_t, meas, r, strict=True)]


def _hash_normals(key: int, ids: NDArray[np.int64], dim: int) -> NDArray[np.float64]:
    """Standard normals (N, dim), a fixed function of (key, id) (splitmix64 + Box-Muller)."""
    def mix(x):
        x = (x + np.uint64(0x9E3779B97F4A7C15))
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))

    with np.errstate(over="ignore"):
        base = mix(ids.astype(np.uint64) ^ mix(np.uint64(key & 0xFFFFFFFFFFFFFFFF)))
        cols = []
        for j in range((dim + 1) // 2):
            a = mix(base + np.uint64(2 * j + 1))
            b = mix(base + np.uint64(2 * j + 2))
            u1 = ((a >> np.uint64(11)).astype(np.float64) + 0.5) / 2.0**53
            u2 = ((b >> np.uint64(11)).astype(np.float64) + 0.5) / 2.0**53
            rad = np.sqrt(-2.0 * np.log(u1))
            cols += [rad * np.cos(2 * np.pi * u2), rad * np.sin(2 * np.pi * u2)]
    return np.stack(cols[:dim], axis=1) if len(ids) else np.zeros((0, dim))


def crater_measurement(img: ImageTruth, config: BehaviourConfig, sun_elevation_deg: float,
                       rng: np.random.Generator, *, map_key: int,
                       tie_normals: NDArray | None = None) -> CraterLosMeasurement | None:
    """One image's matched craters: detected with the modelled probability, centre noise,
    map-tie error fixed per (map_key, crater), a fraction replaced by false matches
    (``crater_id = -1``, landmark of another crater in the image). ``tie_normals``: the
    run's ``_hash_normals(map_key, scene.crater_ids, 3)`` computed once (same values)."""
    n = len(img.crater_id)
    if n == 0:
        return None
    p = config.detection.probability(img.diameter_px, sun_elevation_deg, img.blur_px)
    det = np.nonzero(rng.random(n) < p)[0]
    if len(det) > config.max_craters_per_image:
        det = np.sort(rng.choice(det, config.max_craters_per_image, replace=False))
    if len(det) == 0:
        return None
    sig_px = config.centre_noise.sigma(img.diameter_px[det], img.blur_px)
    uv = img.uv[det] + rng.standard_normal((len(det), 2)) * sig_px[:, None]
    tie = config.map_tie.sigma(img.diameter_m[det])
    ids = img.crater_id[det].copy()
    if not config.map_tie.fixed_per_crater:
        z = rng.standard_normal((len(det), 3))
    elif tie_normals is not None:
        z = tie_normals[img.uid[det]]
    else:
        z = _hash_normals(map_key, ids, 3)
    lm = img.landmark_pf[det] + z * tie[:, None]
    wrong = rng.random(len(det)) < config.false_match.probability(img.blur_px)
    if n > 1:
        nb = config.false_match.neighbours
        for k in np.nonzero(wrong)[0]:
            if nb > 0:
                d2 = np.sum((img.uv - img.uv[det[k]]) ** 2, axis=1)
                d2[det[k]] = np.inf
                near = np.argpartition(d2, min(nb, n - 1) - 1)[:min(nb, n - 1)]
                j = int(near[rng.integers(len(near))])
            else:
                j = int(rng.integers(n - 1))
                j += j >= det[k]
            lm[k] = img.landmark_pf[j]
            ids[k] = -1
    return CraterLosMeasurement(img.t, uv, sig_px, lm, tie, ids.astype(np.int64),
                                t_available=img.t + config.image_latency_s)


def _rotvec_matrix(w: NDArray) -> NDArray[np.float64]:
    """Rodrigues: the rotation matrix of rotation vector w (3,) [rad]."""
    th = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + math.sin(th) / th * k + (1.0 - math.cos(th)) / th**2 * (k @ k)


def position_fix(los: CraterLosMeasurement, img: ImageTruth, cam: CameraModel, config: BehaviourConfig,
                 rng: np.random.Generator) -> PositionFixMeasurement | None:
    """Weighted least-squares camera position fix from matched craters, the attitude known to
    ``fix_attitude_sigma_arcsec`` (the true attitude perturbed).

    The matcher's consensus (RANSAC) set is modelled as the craters whose lines of sight pass
    within 3 sigma (chi-square(2) < 11.8) of the true camera centre; the fix is the
    closed-form least-squares point of those lines, weighted by the per-crater variance
    ``(range sigma_px / f)^2 + landmark_sigma^2 + (range sigma_att)^2``, and its covariance
    the inverse normal matrix. Fewer than ``min_craters_for_fix`` inliers: no fix.
    """
    if los is None or len(los.uv) < config.min_craters_for_fix:
        return None
    sa = config.fix_attitude_sigma_arcsec * _ARCSEC
    b = _rays_pf(los.uv, img.pf_from_cam @ _rotvec_matrix(rng.standard_normal(3) * sa), cam)
    f = max(cam.fx, cam.fy)
    rng_m = np.linalg.norm(los.landmark_pf - img.position_pf, axis=1)
    var = (rng_m * los.sigma_px / f) ** 2 + los.landmark_sigma_m**2 + (rng_m * sa) ** 2
    proj = np.eye(3)[None] - b[:, :, None] * b[:, None, :]
    res = np.einsum("nij,nj->ni", proj, los.landmark_pf - img.position_pf)
    keep = np.sum(res * res, axis=1) / var < 11.8
    if keep.sum() < config.min_craters_for_fix:
        return None
    w = proj[keep] / var[keep, None, None]
    a = np.sum(w, axis=0)
    try:
        c = np.linalg.solve(a, np.einsum("nij,nj->i", w, los.landmark_pf[keep]))
        cov = np.linalg.inv(a)
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(c))):
        return None
    return PositionFixMeasurement(img.t, c, 0.5 * (cov + cov.T), t_available=img.t + config.image_latency_s)


def _features(scene: Scene, config: BehaviourConfig, rng: np.random.Generator) -> list[FeatureMeasurement]:
    from lunarsim.datasets.navsensors import sphere_raycaster

    tm = config.tracks
    cam = scene.camera
    if tm.n_features == 0:
        return []
    cast = sphere_raycaster(scene.radius_m)
    ids = np.zeros(0, np.int64)
    pts = np.zeros((0, 3))
    next_id = 0
    out = []
    m = tm.margin_px
    for img in scene.images:
        r = img.pf_from_cam
        uv, z = _project(pts, img.position_pf, r, cam) if len(pts) else (np.zeros((0, 2)), np.zeros(0))
        alive = ((z > 0) & (uv[:, 0] >= m) & (uv[:, 0] <= cam.width_px - 1 - m) & (uv[:, 1] >= m)
                 & (uv[:, 1] <= cam.height_px - 1 - m) & (rng.random(len(ids)) >= tm.loss_probability))
        ids, pts, uv = ids[alive], pts[alive], uv[alive]
        need = tm.n_features - len(ids)
        if need > 0:
            new_uv = np.stack([rng.uniform(m, cam.width_px - 1 - m, need), rng.uniform(m, cam.height_px - 1 - m, need)], 1)
            d = _rays_pf(new_uv, r, cam)
            s = cast(np.repeat(img.position_pf[None], need, 0), d)
            ok = np.isfinite(s) & (s > 0)
            ids = np.concatenate([ids, next_id + np.arange(int(ok.sum()), dtype=np.int64)])
            next_id += int(ok.sum())
            pts = np.concatenate([pts, img.position_pf + s[ok, None] * d[ok]])
            uv = np.concatenate([uv, new_uv[ok]])
        if len(ids):
            noisy = uv + rng.standard_normal(uv.shape) * tm.sigma_px
            out.append(FeatureMeasurement(img.t, ids.copy(), noisy, tm.sigma_px,
                                          t_available=img.t + config.image_latency_s))
    return out


def generate(scene: Scene, config: BehaviourConfig, rng: np.random.Generator | int | None = None, *,
             map_key: int = 0, fixes: bool = True, features: bool = True) -> RunMeasurements:
    """One run's measurements of every kind (the filter picks the kinds it uses).

    Parameters
    ----------
    scene : Scene
        :func:`build_scene`'s output.
    config : BehaviourConfig
    rng : Generator or seed
        The run's generator (each kind draws from its own child stream, so switching one
        kind's model does not change the others' noise).
    map_key : int
        Key of the run's map-tie errors.
    fixes, features : bool
        Draw the loose position fixes / the feature tracks (False: empty lists, for a filter
        that does not use them; the other kinds' values do not change).
    """
    rng = np.random.default_rng(rng)
    r_imu, r_st, r_alt, r_cr, r_fix, r_ft = rng.spawn(6)
    imu, bg, ba, mg, ma = imu_block(scene, r_imu, matrices=True)
    los, fix_list = [], []
    tie = _hash_normals(map_key, scene.crater_ids, 3)
    for img in scene.images:
        m = crater_measurement(img, config, scene.sun_elevation_deg, r_cr, map_key=map_key,
                               tie_normals=tie if img.uid is not None else None)
        if m is None:
            continue
        los.append(m)
        fx = position_fix(m, img, scene.camera, config, r_fix) if fixes else None
        if fx is not None:
            fix_list.append(fx)
    return RunMeasurements(imu, bg, ba, _star_tracker(scene, r_st), _altimeter(scene, r_alt), los, fix_list,
                           _features(scene, config, r_ft) if features else [], mg, ma)


# ----------------------------------------------------------------------------- fitting


def _f(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _blur(row: dict) -> float:
    if "blur_px" in row and math.isfinite(_f(row["blur_px"])):
        return _f(row["blur_px"])
    parts = [_f(row.get(k)) for k in ("blur_translation_px", "blur_rotation_px", "blur_zoom_px")]
    parts = [p for p in parts if math.isfinite(p)]
    return math.sqrt(sum(p * p for p in parts)) if parts else 0.0


def _sun(row: dict) -> float:
    for k in ("illumination.sun_elevation_deg", "sun_elevation_deg"):
        if k in row and math.isfinite(_f(row[k])):
            return _f(row[k])
    return math.nan


def read_scored_rows(paths: Sequence[str | Path]) -> list[dict]:
    """Per-frame rows of scored results: a sweep folder (``results.csv``; of a sweep of several
    detectors the first detector's rows) or a ``lunarsim score`` folder (``frames.csv``, setting ``strict``; plus the per-frame identification /
    fix rows of ``identification.csv``, else the ``summary.json`` identification counts as
    one row)."""
    rows: list[dict] = []
    for p in map(Path, paths):
        if (p / "results.csv").is_file() and (p / "sweep.json").is_file():
            with (p / "results.csv").open(encoding="utf-8") as f:
                got = list(csv.DictReader(f))
            names = list(dict.fromkeys(r.get("detector", "baseline") for r in got))
            if len(names) > 1:  # a sweep of several detectors: fit one, not their mixture
                log.warning("--fit %s: the sweep scored detectors %s; fitting the first, %r", p, names, names[0])
                got = [r for r in got if r.get("detector", "baseline") == names[0]]
            rows += got
        elif (p / "frames.csv").is_file() and (p / "summary.json").is_file():
            with (p / "frames.csv").open(encoding="utf-8") as f:
                rows += [r for r in csv.DictReader(f) if r.get("setting", "strict") == "strict"]
            if (p / "identification.csv").is_file():  # per-frame identifications and fixes
                with (p / "identification.csv").open(encoding="utf-8") as f:
                    rows += [{k: r.get(k) for k in ("identified", "wrong", "correct", "position_error_m")}
                             | ({} if r.get("fix_quality", "good") == "good" else {"position_error_m": ""})
                             for r in csv.DictReader(f)]
            else:
                ident = json.loads((p / "summary.json").read_text(encoding="utf-8")).get("identification") or {}
                if ident.get("identified"):
                    rows.append({"identified": ident["identified"], "wrong": ident.get("wrong", 0)})
        else:
            raise InputError(f"--fit {str(p)!r}: expected a sweep folder (results.csv, sweep.json) or a "
                             "`lunarsim score` folder (frames.csv, summary.json)")
    return rows


def fit_detection(rows: Sequence[dict], base: DetectionModel | None = None) -> DetectionModel:
    """Binomial logistic fit of the detection rate (tp of tp + fn per frame) against Sun
    elevation and blur; the frame rows carry no per-crater size, so the diameter slope keeps
    ``base``'s value and the intercept is taken at its reference diameter."""
    from scipy.optimize import minimize

    base = base or DetectionModel()
    data = [(int(_f(r["tp"])), int(_f(r["tp"]) + _f(r["fn"])), _sun(r), _blur(r)) for r in rows
            if math.isfinite(_f(r.get("tp"))) and math.isfinite(_f(r.get("fn"))) and _f(r["tp"]) + _f(r["fn"]) > 0]
    if not data:
        return base
    k, n, sun, blur = (np.array(c, dtype=np.float64) for c in zip(*data, strict=True))
    sun = np.where(np.isfinite(sun), sun, base.ref_sun_elevation_deg) - base.ref_sun_elevation_deg
    free = [True, np.ptp(sun) > 0, np.ptp(blur) > 0]
    x0 = np.array([_logit(np.clip(k.sum() / n.sum(), 1e-3, 1 - 1e-3)), base.sun_slope_per_deg if free[1] else 0.0,
                   base.blur_slope_per_px if free[2] else 0.0])
    fixed = np.array([0.0, base.sun_slope_per_deg, base.blur_slope_per_px])

    def nll(x):
        x = np.where(free, x, fixed)
        z = x[0] + x[1] * sun + x[2] * blur
        return float(np.sum(n * np.logaddexp(0.0, z) - k * z))

    x = minimize(nll, x0, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000}).x
    x = np.where(free, x, fixed)
    return base.model_copy(update={"rate_at_ref": float(np.clip(_sigmoid(x[0]), 1e-4, 1 - 1e-4)),
                                   "sun_slope_per_deg": float(x[1]), "blur_slope_per_px": float(min(x[2], 0.0))})


def fit_false_match(rows: Sequence[dict], base: FalseMatchModel | None = None) -> FalseMatchModel:
    """Pooled false-match rate: wrong / identified."""
    base = base or FalseMatchModel()
    ident = sum(_f(r["identified"]) for r in rows if math.isfinite(_f(r.get("identified"))))
    wrong = sum(_f(r["wrong"]) for r in rows if math.isfinite(_f(r.get("wrong"))) and math.isfinite(_f(r.get("identified"))))
    if ident <= 0:
        return base
    return base.model_copy(update={"rate": float(min(wrong / ident, 0.99))})


def fit_centre_noise(rows: Sequence[dict], base: CentreNoiseModel | None = None) -> CentreNoiseModel:
    """Per-axis sigma from each frame's median centre error (Rayleigh median), then
    sigma^2 = s0^2 + (g blur)^2 by non-negative least squares (diameter term kept)."""
    from scipy.optimize import nnls

    base = base or CentreNoiseModel()
    data = [(_f(r["centre_err_px_median"]) / _RAYLEIGH_MEDIAN, _blur(r)) for r in rows
            if math.isfinite(_f(r.get("centre_err_px_median")))]
    if not data:
        return base
    s, b = (np.array(c) for c in zip(*data, strict=True))
    a = np.stack([np.ones_like(b), b * b], axis=1) if np.ptp(b) > 0 else np.ones((len(b), 1))
    coef, _ = nnls(a, s * s)
    upd = {"sigma_px": float(max(math.sqrt(coef[0]), 1e-3))}
    if len(coef) > 1:
        upd["blur_gain"] = float(math.sqrt(coef[1]))
    return base.model_copy(update=upd)


def fit_map_tie(rows: Sequence[dict], base: MapTieModel | None = None) -> MapTieModel:
    """Map-tie sigma per axis from the fixes' position errors: a fix from n craters with
    independent per-axis errors sigma has |e| ~ sigma sqrt(3 / n) chi_3 / sqrt(3), so sigma ~
    median(|e| sqrt(n)) / median(chi_3). An upper bound (pixel noise and geometry included)."""
    base = base or MapTieModel()
    v = [_f(r["position_error_m"]) * math.sqrt(max(_f(r.get("correct")), 1.0)) for r in rows
         if math.isfinite(_f(r.get("position_error_m")))]
    if not v:
        return base
    return base.model_copy(update={"sigma_m": float(np.median(v) / _CHI3_MEDIAN)})


def fit_models(paths: Sequence[str | Path], base: BehaviourConfig | None = None) -> tuple[BehaviourConfig, dict]:
    """Refit the detection, false-match, centre-noise and map-tie models from scored results.

    Returns the updated config and a report (rows used, fitted values)."""
    base = base or BehaviourConfig()
    rows = read_scored_rows(paths)
    cfg = base.model_copy(update={
        "detection": fit_detection(rows, base.detection), "false_match": fit_false_match(rows, base.false_match),
        "centre_noise": fit_centre_noise(rows, base.centre_noise), "map_tie": fit_map_tie(rows, base.map_tie)})
    report = {"sources": [str(p) for p in paths], "rows": len(rows),
              **{k: getattr(cfg, k).model_dump() for k in ("detection", "false_match", "centre_noise", "map_tie")}}
    return cfg, report
