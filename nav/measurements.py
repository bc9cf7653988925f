"""Measurements the navigation filter consumes: the contract between measurement sources and
the filter.

Two sources produce them: the behavioural image-processing models (:mod:`lunarsim.nav.behaviour`,
fast Monte Carlo without rendering) and the real image processing on a rendered dataset
(closed loop: detection, matching and tracking frame by frame). The filter
(:mod:`lunarsim.nav.ekf`) reads nothing else, so a user's own detector, matcher or tracker is
scored by writing these records.

Frames and units (DESIGN.md): SI; ``i`` is the Moon-centred inertial frame of the
trajectories (:mod:`lunarsim.datasets.orbits`, ``pf_from_inertial(t)``), ``pf`` planet-fixed,
``body`` the spacecraft body, ``cam`` the camera (OpenCV: x right, y down, z boresight).
Quaternions are scalar-last (x, y, z, w). Times are trajectory times [s].

Every measurement has ``t`` (when it was taken: mid-exposure for images) and ``t_available``
(when the filter receives it, ``>= t``: image-processing latency); the filter applies a late
measurement at ``t`` by back-propagating its state (:class:`~lunarsim.nav.ekf` docs).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

__all__ = [
    "CameraModel",
    "ImuBlock",
    "StarTrackerMeasurement",
    "AltimeterMeasurement",
    "CraterLosMeasurement",
    "PositionFixMeasurement",
    "FeatureMeasurement",
    "Measurement",
]


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera of the filter's optical updates.

    Attributes
    ----------
    fx, fy, cx, cy : float
        Intrinsics [px]; pixel (u, v) = (column, row), centre of the top-left pixel (0, 0).
    width_px, height_px : int
    body_from_cam : Rotation
        Camera mount (camera axes -> body axes); the camera centre is at the body origin.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width_px: int
    height_px: int
    body_from_cam: Rotation

    @cached_property
    def body_from_cam_matrix(self) -> NDArray[np.float64]:
        """``body_from_cam`` as a 3 x 3 matrix (computed once)."""
        return self.body_from_cam.as_matrix()

    @property
    def k(self) -> NDArray[np.float64]:
        """The 3 x 3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ImuBlock:
    """IMU samples (the dataset's ``imu`` table, :class:`lunarsim.datasets.navsensors.ImuSamples`).

    Attributes
    ----------
    t : (N,) [s], increasing; sample k covers ``(t[k] - dt, t[k]]``.
    gyro : (N, 3) body axes: delta-angle [rad] (``output == "increments"``) or rate [rad/s].
    accel : (N, 3) body axes: delta-velocity [m/s] or specific force [m/s^2].
    output : ``"increments"`` or ``"rates"``.
    """

    t: NDArray[np.float64]
    gyro: NDArray[np.float64]
    accel: NDArray[np.float64]
    output: str = "increments"


@dataclass(frozen=True)
class StarTrackerMeasurement:
    """Attitude ``q_inertial_from_body`` (4,) xyzw; ``cov_body`` (3, 3) [rad^2] of the small
    rotation error about the body axes (right perturbation: measured = true * exp(e))."""

    t: float
    q_inertial_from_body: NDArray[np.float64]
    cov_body: NDArray[np.float64]
    t_available: float | None = None


@dataclass(frozen=True)
class AltimeterMeasurement:
    """Slant range [m] along ``boresight_body`` (unit, body axes) to the terrain; ``sigma_m``
    1-sigma. The filter predicts it with a raycaster over its terrain model
    (:func:`lunarsim.datasets.navsensors.sphere_raycaster` / ``terrain_raycaster``)."""

    t: float
    range_m: float
    sigma_m: float
    boresight_body: NDArray[np.float64]
    t_available: float | None = None


@dataclass(frozen=True)
class CraterLosMeasurement:
    """Tight crater update: matched craters in one image.

    Attributes
    ----------
    uv : (N, 2) [px] detected crater centres.
    sigma_px : (N,) 1-sigma centre noise per axis [px] (detector noise and bias budget).
    landmark_pf : (N, 3) [m] catalog centres of the matched craters (planet-fixed).
    landmark_sigma_m : (N,) catalog (map-tie) 1-sigma per axis [m].
    crater_id : (N,) int64 catalog ids (for scoring; ``-1`` for a false match the source
        knows to be false, e.g. a behavioural model's injected mismatch).
    """

    t: float
    uv: NDArray[np.float64]
    sigma_px: NDArray[np.float64]
    landmark_pf: NDArray[np.float64]
    landmark_sigma_m: NDArray[np.float64]
    crater_id: NDArray[np.int64]
    t_available: float | None = None


@dataclass(frozen=True)
class PositionFixMeasurement:
    """Loose crater update: the matcher's camera position fix ``position_pf`` (3,) [m] with its
    covariance ``cov_pf`` (3, 3) [m^2] (:func:`lunarsim.nav.matching.fix_covariance`)."""

    t: float
    position_pf: NDArray[np.float64]
    cov_pf: NDArray[np.float64]
    t_available: float | None = None


@dataclass(frozen=True)
class FeatureMeasurement:
    """Tracked features in one image (relative optical updates).

    Attributes
    ----------
    track_id : (N,) int64, stable across images (the tracker's ids).
    uv : (N, 2) [px] feature positions in this image.
    sigma_px : float, 1-sigma per axis [px].
    """

    t: float
    track_id: NDArray[np.int64]
    uv: NDArray[np.float64]
    sigma_px: float
    t_available: float | None = None
    meta: dict = field(default_factory=dict, compare=False)


Measurement = (
    StarTrackerMeasurement
    | AltimeterMeasurement
    | CraterLosMeasurement
    | PositionFixMeasurement
    | FeatureMeasurement
)


def available_at(m: Measurement) -> float:
    """When the filter receives ``m`` (its ``t_available``, else ``t``)."""
    return m.t if m.t_available is None else m.t_available
