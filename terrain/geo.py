"""World map: the planet-fixed 2-D coordinates on which relief lattices and crater cells are keyed.

The world map is the azimuthal equidistant projection of the reference sphere centred on the
configured world site (``terrain.site_lat_deg/lon_deg``): ``X`` east, ``Y`` north [m]. It is a
fixed function of planet-fixed position (it never depends on a patch), covers the whole sphere
but the antipode, and its scale error is below (d/R)^2/6 at a distance d from the site
(0.05 % at 100 km, 1.4 % at 500 km). Crater positions are corrected for its area factor, so
they are uniform on the sphere exactly.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lunarsim.frames import pf_from_enu


class WorldMap:
    """Azimuthal equidistant map of a sphere of radius ``radius_m`` about (lat0, lon0)."""

    def __init__(self, lat0_rad: float, lon0_rad: float, radius_m: float):
        self.radius_m = float(radius_m)
        self.pf_from_map = pf_from_enu(lat0_rad, lon0_rad).as_matrix()  # columns: east, north, up
        self.map_from_pf = self.pf_from_map.T

    def xy_from_unit(self, u_pf: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        """Unit radial vectors (..., 3) planet-fixed -> map (X, Y) [m]."""
        m = self.map_from_pf
        pe = u_pf[..., 0] * m[0, 0] + u_pf[..., 1] * m[0, 1] + u_pf[..., 2] * m[0, 2]
        pn = u_pf[..., 0] * m[1, 0] + u_pf[..., 1] * m[1, 1] + u_pf[..., 2] * m[1, 2]
        pu = u_pf[..., 0] * m[2, 0] + u_pf[..., 1] * m[2, 1] + u_pf[..., 2] * m[2, 2]
        return self._xy(pe, pn, pu)

    def _xy(self, pe, pn, pu):
        rh = np.hypot(pe, pn)
        c = np.arctan2(rh, pu)
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.where(rh > 1e-300, c / np.maximum(rh, 1e-300), 1.0) * self.radius_m
        return pe * f, pn * f

    def xy_from_site_grid(self, origin_pf, pf_from_site: NDArray, x: NDArray, y: NDArray):
        """Map coordinates of sphere points below site-frame nodes (x[None, :], y[:, None]).

        The node (x, y) is lifted onto the reference sphere along the site up axis.
        """
        R = self.radius_m
        xx = x[None, :]
        yy = y[:, None]
        z = np.sqrt(np.maximum(R * R - xx * xx - yy * yy, 0.0)) - R
        # unit vector = (origin + x e + y n + z u) / R, expressed in the map (world ENU) axes
        o = self.map_from_pf @ (np.asarray(origin_pf, dtype=np.float64) / R)
        a = self.map_from_pf @ pf_from_site[:, 0] / R
        b = self.map_from_pf @ pf_from_site[:, 1] / R
        c = self.map_from_pf @ pf_from_site[:, 2] / R
        comp = [o[k] + xx * a[k] + yy * b[k] + z * c[k] for k in range(3)]
        return self._xy(*comp)

    def unit_from_xy(self, X: NDArray, Y: NDArray) -> NDArray[np.float64]:
        """Map (X, Y) [m] -> unit radial vectors (..., 3) planet-fixed."""
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        r = np.hypot(X, Y)
        c = r / self.radius_m
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 0, np.sin(c) / np.where(r > 0, r, 1.0), 1.0 / self.radius_m)
        e, n, u = X * s, Y * s, np.cos(c)
        m = self.pf_from_map
        return np.stack([e * m[k, 0] + n * m[k, 1] + u * m[k, 2] for k in range(3)], axis=-1)

    def area_factor(self, X: NDArray, Y: NDArray) -> NDArray[np.float64]:
        """Sphere area per map area, sin(c)/c with c the angular distance from the site (<= 1)."""
        c = np.hypot(X, Y) / self.radius_m
        return np.sinc(c / np.pi)

    @property
    def max_radius_m(self) -> float:
        """Map radius of the antipode (pi R); points beyond it are not on the map."""
        return np.pi * self.radius_m


class SiteGridMap:
    """World-map coordinates of a site frame's grid nodes: ``grid_map(xs, ys) -> (X, Y)``
    (:meth:`WorldMap.xy_from_site_grid`), plus the constants the compiled kernels use to
    compute them per node (:attr:`geometry`)."""

    def __init__(self, world_map: WorldMap, origin_pf: NDArray, pf_from_site: NDArray):
        self.world_map = world_map
        self.origin_pf = np.asarray(origin_pf, dtype=np.float64)
        self.pf_from_site = np.asarray(pf_from_site, dtype=np.float64)
        R = world_map.radius_m
        m = world_map.map_from_pf
        cols = [m @ (self.origin_pf / R)] + [m @ self.pf_from_site[:, k] / R for k in range(3)]
        #: (R, origin/R, E/R, N/R, U/R) in the map's (east, north, up) axes: 13 numbers.
        self.geometry = np.concatenate([[R], *cols])

    def __call__(self, xs: NDArray, ys: NDArray) -> tuple[NDArray, NDArray]:
        return self.world_map.xy_from_site_grid(self.origin_pf, self.pf_from_site, xs, ys)
