"""Bodies and reference frames.

Frames (see DESIGN.md):

``pf``
    Planet-fixed Cartesian (Moon mean-Earth / polar-axis), origin at the centre of mass,
    z towards the north pole, x towards (lat 0, lon 0), metres, float64.
``site``
    Local East-North-Up tangent frame at a site origin on (or above) the reference sphere.
``cam``
    Camera frame, OpenCV convention: x right, y down, z along the boresight.

Transforms are named ``<to>_from_<from>`` and are :class:`scipy.spatial.transform.Rotation`
objects (plus an origin where there is a translation). Quaternions are **scalar-last**
``(x, y, z, w)``, as scipy writes them, everywhere lunarsim stores one.

Latitude/longitude are planetocentric on the body's reference sphere (the IAU convention for
the Moon), longitude positive east, in radians inside lunarsim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from .errors import InputError


@dataclass(frozen=True)
class Body:
    """A spherical reference body.

    Attributes
    ----------
    name : str
    radius_m : float
        Mean radius of the reference sphere [m].
    gm_m3_s2 : float
        Gravitational parameter [m^3 s^-2].
    j2 : float
        Unnormalised second zonal harmonic [-].
    surface_gravity_m_s2 : float
        Mean surface gravity [m s^-2].
    """

    name: str
    radius_m: float
    gm_m3_s2: float
    j2: float
    surface_gravity_m_s2: float


#: The Moon (REFERENCE.md): R = 1737.4 km, GM = 4902.800 km^3 s^-2, J2 = 2.03e-4, g = 1.62 m/s^2.
MOON = Body(
    name="moon",
    radius_m=1737.4e3,
    gm_m3_s2=4902.800e9,
    j2=2.03e-4,
    surface_gravity_m_s2=1.62,
)

#: Solar irradiance at 1 AU [W m^-2] (broadband).
SOLAR_CONSTANT_W_M2 = 1361.0
#: Astronomical unit [m].
AU_M = 149_597_870_700.0
#: Angular diameter of the Sun seen from 1 AU [rad] (0.53 deg).
SUN_ANGULAR_DIAMETER_RAD = np.deg2rad(0.533)


def _as_points(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise InputError(f"{name} has shape {a.shape}: expected (..., 3)")
    return a


def latlon_to_pf(
    lat_rad: ArrayLike, lon_rad: ArrayLike, height_m: ArrayLike = 0.0, *, radius_m: float
) -> NDArray[np.float64]:
    """Planetocentric latitude/longitude/height -> planet-fixed Cartesian.

    Returns
    -------
    points_pf : (..., 3) float64 [m]
    """
    lat = np.asarray(lat_rad, dtype=np.float64)
    lon = np.asarray(lon_rad, dtype=np.float64)
    r = radius_m + np.asarray(height_m, dtype=np.float64)
    cl = np.cos(lat)
    return np.stack(np.broadcast_arrays(r * cl * np.cos(lon), r * cl * np.sin(lon), r * np.sin(lat)), axis=-1)


def pf_to_latlon(
    points_pf: ArrayLike, *, radius_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Planet-fixed Cartesian -> (latitude [rad], longitude [rad] in (-pi, pi], height [m])."""
    p = _as_points(points_pf, "points_pf")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    rxy = np.hypot(x, y)
    return np.arctan2(z, rxy), np.arctan2(y, x), np.hypot(rxy, z) - radius_m


def enu_axes_pf(lat_rad: ArrayLike, lon_rad: ArrayLike) -> NDArray[np.float64]:
    """East, North and Up unit vectors (planet-fixed) at many points at once.

    Parameters
    ----------
    lat_rad, lon_rad : (N,) float
        Latitudes and longitudes [rad].

    Returns
    -------
    (N, 3, 3) float64
        Matrices whose columns are (east, north, up): ``pf_from_enu`` of each point.
    """
    lat = np.asarray(lat_rad, dtype=np.float64)
    lon = np.asarray(lon_rad, dtype=np.float64)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    east = np.stack([-so, co, np.zeros_like(so)], axis=-1)
    north = np.stack([-sl * co, -sl * so, cl], axis=-1)
    up = np.stack([cl * co, cl * so, sl], axis=-1)
    return np.stack([east, north, up], axis=-1)


def pf_from_enu(lat_rad: float, lon_rad: float) -> Rotation:
    """Rotation taking East-North-Up site vectors to planet-fixed vectors at (lat, lon)."""
    return Rotation.from_matrix(enu_axes_pf(lat_rad, lon_rad))


@dataclass(frozen=True)
class SiteFrame:
    """A local East-North-Up frame.

    Attributes
    ----------
    origin_pf : (3,) float64
        Site origin in the planet-fixed frame [m].
    pf_from_site : Rotation
        Rotation of site (ENU) vectors into planet-fixed vectors.
    """

    origin_pf: NDArray[np.float64]
    pf_from_site: Rotation

    @classmethod
    def at_latlon(
        cls, lat_rad: float, lon_rad: float, height_m: float = 0.0, *, body: Body = MOON
    ) -> SiteFrame:
        """Site frame whose origin is at (lat, lon, height) with ENU axes there."""
        origin = latlon_to_pf(lat_rad, lon_rad, height_m, radius_m=body.radius_m)
        return cls(origin_pf=origin, pf_from_site=pf_from_enu(lat_rad, lon_rad))

    @classmethod
    def at_pf(cls, point_pf: ArrayLike, *, body: Body = MOON) -> SiteFrame:
        """Site frame at a planet-fixed point (ENU axes of its latitude/longitude)."""
        p = _as_points(point_pf, "point_pf").reshape(3)
        lat, lon, _ = pf_to_latlon(p, radius_m=body.radius_m)
        return cls(origin_pf=p.copy(), pf_from_site=pf_from_enu(float(lat), float(lon)))

    def to_pf(self, points_site: ArrayLike) -> NDArray[np.float64]:
        """Site points (..., 3) -> planet-fixed points [m]."""
        p = _as_points(points_site, "points_site")
        return self.pf_from_site.apply(p.reshape(-1, 3)).reshape(p.shape) + self.origin_pf

    def from_pf(self, points_pf: ArrayLike) -> NDArray[np.float64]:
        """Planet-fixed points (..., 3) -> site points [m]."""
        p = _as_points(points_pf, "points_pf")
        d = (p - self.origin_pf).reshape(-1, 3)
        return self.pf_from_site.inv().apply(d).reshape(p.shape)

    def vector_to_pf(self, vectors_site: ArrayLike) -> NDArray[np.float64]:
        """Rotate free vectors (directions) from site to planet-fixed."""
        v = _as_points(vectors_site, "vectors_site")
        return self.pf_from_site.apply(v.reshape(-1, 3)).reshape(v.shape)

    def vector_from_pf(self, vectors_pf: ArrayLike) -> NDArray[np.float64]:
        """Rotate free vectors (directions) from planet-fixed to site."""
        v = _as_points(vectors_pf, "vectors_pf")
        return self.pf_from_site.inv().apply(v.reshape(-1, 3)).reshape(v.shape)


def direction_from_elevation_azimuth(elevation_rad: float, azimuth_rad: float) -> NDArray[np.float64]:
    """Unit vector in a site (ENU) frame towards a given elevation and azimuth.

    Azimuth is measured from north towards east (clockwise seen from above), the usual
    convention for sun azimuth.
    """
    ce = np.cos(elevation_rad)
    return np.array([ce * np.sin(azimuth_rad), ce * np.cos(azimuth_rad), np.sin(elevation_rad)])


def elevation_azimuth_from_direction(direction: ArrayLike) -> tuple[float, float]:
    """Inverse of :func:`direction_from_elevation_azimuth` (any non-zero length)."""
    d = _as_points(direction, "direction").reshape(3)
    n = np.linalg.norm(d)
    if not n > 0:
        raise InputError(f"direction = {d.tolist()!r}: expected a non-zero vector")
    d = d / n
    return float(np.arcsin(np.clip(d[2], -1, 1))), float(np.arctan2(d[0], d[1]) % (2 * np.pi))


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Rotation:
    """Attitude of an OpenCV camera at ``eye`` looking at ``target``.

    Returns the rotation ``frame_from_cam`` (cam: x right, y down, z boresight) expressed in the
    frame the points are given in. The image "up" (-y_cam) is as close to ``up`` as possible.
    """
    eye_a = np.asarray(eye, dtype=np.float64).reshape(3)
    z = np.asarray(target, dtype=np.float64).reshape(3) - eye_a
    nz = np.linalg.norm(z)
    if not nz > 0:
        raise InputError("look_at: eye and target coincide")
    z /= nz
    u = np.asarray(up, dtype=np.float64).reshape(3)
    x = np.cross(z, u)  # right = forward x up ... (see below)
    if np.linalg.norm(x) < 1e-9:
        # Looking along `up`: pick any perpendicular reference.
        ref = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, ref)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # down
    return Rotation.from_matrix(np.column_stack([x, y, z]))
