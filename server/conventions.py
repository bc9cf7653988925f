"""PANGU's frames and angles against lunarsim's, converted here and nowhere else.

=====================  ============================================  =======================================
quantity               PANGU wire (as lunarsim serves it)            lunarsim inside
=====================  ============================================  =======================================
world frame            model x, y, z; z up                           ``site`` ENU frame of the terrain: x east,
                                                                     y north, z up; origin on the reference
                                                                     sphere at ``camera.view`` target
lengths                model units = metres                          metres
camera base axes       yaw = pitch = roll = 0: boresight +y (north),  OpenCV ``cam``: x right, y down,
                       right +x (east), up +z                        z boresight
yaw, pitch, roll       intrinsic Z-X'-Y'': yaw about +z (counter-    ``site_from_cam`` Rotation
                       clockwise seen from above), then pitch about
                       the camera's right axis (positive raises the
                       boresight; -90 deg looks straight down), then
                       roll about the boresight (right-handed)
angles                 degrees (``*_by_degrees*``, fov-by-degrees)   radians
                       or radians (``*_by_radians``)
quaternion             [q0, q1, q2, q3], scalar first: the rotation  scipy scalar-last (x, y, z, w)
                       from the camera base axes to the world (the
                       same rotation as yaw/pitch/roll); identity =
                       yaw = pitch = roll = 0
field of view          full width across the image [deg/rad];        ``fx = (W / 2) / tan(fov / 2)``
                       aspect ratio = angular width / height of a    ``fy = aspect * fx``
                       pixel
Sun                    (r, azimuth, elevation): r distance [m];      :class:`lunarsim.render.sun.Sun`,
                       azimuth from +y (north) towards +x (east);    distance in AU (r / 1 au)
                       elevation above the x-y plane
pixel look-up          (x, y) in [0, 1]: (0, 0) bottom-left image    pixel (u, v) = (column, row), centre of
                       corner, (1, 1) top-right corner               the top-left pixel (0, 0)
elevation              camera height above the surface straight      metres, site z
                       below it (along -z); surface elevation = site
                       z of the terrain at (x, y)
=====================  ============================================  =======================================

Evidence from public sources: z up and "pitch -90 looks straight down" (the sample client of
the PANGU client library puts the camera over the model at yaw 0, pitch -90), and a camera at
(192.257, 192.257, 126.785) with yaw 135, pitch -25 looking at the model's origin (exactly
25.0 deg below the horizon). Yaw "zero along +y, counter-clockwise" (chosen) and "zero along
+x, clockwise" both fit that sample; they differ for every yaw other than 135 and -45 (mod
180). *Not* confirmed by any public source: that yaw choice, the sense of roll, the
quaternion's direction (camera-to-world here), the Sun azimuth's origin and sense and the
aspect-ratio definition. These are lunarsim's choices, the same for ``lunarsim generate``'s
PANGU flight files (:mod:`lunarsim.datasets.trajio`) and the server.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from lunarsim.errors import bad_value
from lunarsim.render.camera import Pose

#: Columns: OpenCV camera x (right), y (down), z (boresight) in PANGU's camera base axes
#: (x right, y boresight, z up).
PANBASE_FROM_CV = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_PANBASE_FROM_CV = Rotation.from_matrix(PANBASE_FROM_CV)

#: Largest accepted coordinate magnitude of a viewpoint or ray origin [m] (float32 renders
#: carry positions relative to the terrain; beyond this they would overflow or lose meaning).
MAX_COORD_M = 1e10

#: Astronomical unit [m] (IAU 2012).
AU_M = 149_597_870_700.0


def _finite(name: str, values: ArrayLike) -> NDArray[np.float64]:
    v = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise bad_value(name, np.asarray(values).tolist(), "finite numbers")
    return v


def position(values: ArrayLike, name: str = "viewpoint position") -> NDArray[np.float64]:
    """Finite site coordinates [m] no larger than :data:`MAX_COORD_M` in magnitude."""
    p = _finite(name, values)
    if np.any(np.abs(p) > MAX_COORD_M):
        raise bad_value(name, p.tolist(), f"coordinates within +-{MAX_COORD_M:g} m")
    return p


def pose_from_euler(position_site: ArrayLike, yaw_rad: float, pitch_rad: float, roll_rad: float) -> Pose:
    """PANGU viewpoint (position [m], yaw/pitch/roll [rad]) -> :class:`Pose`.

    The angles are those of PANGU flight files, converted by the one function lunarsim has for
    them, :func:`lunarsim.datasets.trajio.site_from_cam_pangu`.
    """
    from lunarsim.datasets.trajio import site_from_cam_pangu

    p = position(position_site).reshape(3)
    yaw, pitch, roll = np.degrees(_finite("yaw/pitch/roll", [yaw_rad, pitch_rad, roll_rad]))
    return Pose(site_from_cam_pangu(yaw, pitch, roll)[0], p)


def pose_from_quaternion(position_site: ArrayLike, q_scalar_first: ArrayLike) -> Pose:
    """PANGU viewpoint (position [m], [q0, q1, q2, q3] scalar first) -> :class:`Pose`."""
    p = position(position_site).reshape(3)
    q = _finite("quaternion", q_scalar_first).reshape(4)
    big = float(np.max(np.abs(q)))
    if not big > 0:
        raise bad_value("quaternion", q.tolist(), "a non-zero quaternion [q0, q1, q2, q3]")
    q = q / big  # scaled first: no overflow or underflow in the norm
    q = q / np.linalg.norm(q)
    return Pose(Rotation.from_quat([q[1], q[2], q[3], q[0]]) * _PANBASE_FROM_CV, p)


def quaternion_of_pose(pose: Pose) -> NDArray[np.float64]:
    """[q0, q1, q2, q3] (scalar first) of a pose, as PANGU's quaternion messages take it."""
    x, y, z, w = (pose.site_from_cam * _PANBASE_FROM_CV.inv()).as_quat()
    return np.array([w, x, y, z]) * (1.0 if w >= 0 else -1.0)


def sun_from_pangu(distance_m: float, azimuth_rad: float, elevation_rad: float, *, model: str = "disk"):
    """PANGU Sun (r [m], azimuth, elevation [rad]) -> :class:`lunarsim.render.sun.Sun`."""
    from lunarsim.render.sun import Sun

    r, az, el = _finite("sun (r, azimuth, elevation)", [distance_m, azimuth_rad, elevation_rad])
    if not r > 0:
        raise bad_value("sun distance r", float(r), "a distance > 0 [m]")
    if not -math.pi / 2 <= el <= math.pi / 2:
        raise bad_value("sun elevation", math.degrees(el), "an elevation in [-90, 90] deg")
    return Sun.from_elevation_azimuth(el, az % (2 * math.pi), distance_au=r / AU_M, model=model)


def focal_from_fov(width_px: int, fov_rad: float) -> float:
    """fx [px] of a full-width field of view [rad] in (0, pi)."""
    f = float(fov_rad)
    if not (math.isfinite(f) and 0.0 < f < math.pi):
        raise bad_value("field of view", math.degrees(f) if math.isfinite(f) else f, "an angle in (0, 180) deg")
    return 0.5 * width_px / math.tan(0.5 * f)


def lookup_pixels(xy_unit: ArrayLike, width: int, height: int) -> NDArray[np.float64]:
    """PANGU (x, y) in [0, 1] (origin bottom-left) -> pixel (u, v) (centre of top-left (0, 0))."""
    xy = _finite("pixel position", xy_unit).reshape(-1, 2)
    if np.any((xy < 0) | (xy > 1)):
        raise bad_value("pixel position", xy[np.any((xy < 0) | (xy > 1), axis=1)][0].tolist(),
                        "(x, y) with both in [0, 1]")  # fmt: skip
    return np.column_stack([xy[:, 0] * width - 0.5, (1.0 - xy[:, 1]) * height - 0.5])
