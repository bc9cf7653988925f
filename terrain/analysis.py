"""Independent measurements on a DEM: crater morphometry, roughness, SFD, report figures.

These are the measurements a planetary scientist makes on a height model, written as pure
functions of arrays (a :class:`~lunarsim.terrain.patch.HeightPatch` is only a container of
arrays and a site frame; a :class:`~lunarsim.terrain.catalog.CraterCatalog` only supplies
crater centres and ellipses). Nothing here knows how the terrain was generated, so the same
code checks a procedural patch, a real DEM, or a synthetic test surface.

Curvature
    ``HeightPatch.heights`` are along the site up axis and include the drop of the sphere
    below the tangent plane. :func:`surface_heights` turns them into heights above the
    reference sphere exactly: a node (x, y, z) of the site frame lies at distance
    sqrt(x^2 + y^2 + (R + z)^2) = R + h from the centre, R = |site origin| (the site origin is
    on the reference sphere). Every patch-level measurement here uses h, so neither crater
    heights nor slopes are biased by the curvature (on the Moon the drop is (x^2 + y^2) / 2R,
    0.29 m at 1 km, a tilt of r / R = 0.03 deg at 1 km from the patch centre).

Crater morphometry (:func:`measure_craters`)
    The topographic-profile method (Pike 1977; Stopar et al. 2017): radial profiles in the
    crater's ellipse metric, rim crest = per-profile maximum, floor = minimum of the mean
    profile, surroundings = median far-field height. Definitions in the function docstring.

Roughness (:func:`deviogram`, :func:`hurst_fit`, :func:`slopes`)
    Rosenburg et al. 2011: nu(dx) = sqrt(<(z(x + dx) - z(x))^2>) ~ dx^H; bidirectional
    point-to-point slopes at a baseline.

Crater statistics (:func:`cumulative_sfd`, :func:`r_plot`)
    Crater Analysis Techniques Working Group (1979): cumulative N(>=D) and the relative (R)
    plot in sqrt(2) diameter bins, Poisson error bars.

Figures are :class:`matplotlib.figure.Figure` objects (never pyplot: no global backend
state); :func:`save_figure` writes one atomically as PNG. :func:`terrain_report` writes them
all plus ``terrain_stats.json``.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import map_coordinates

from lunarsim.errors import InputError, OutputError
from lunarsim.frames import direction_from_elevation_azimuth

log = logging.getLogger(__name__)

#: Rim-crest search window of a radial profile, rho = r / R in the ellipse metric (diffusion
#: moves the crest of a degraded crater out to ~1.8 R).
CREST_RHO = (0.6, 2.0)
#: The floor is sought in the azimuthally averaged profile over rho <= FLOOR_RHO_MAX.
FLOOR_RHO_MAX = 0.5
#: Far-field ("surroundings") annulus, rho in [SURROUNDINGS_RHO[0], SURROUNDINGS_RHO[1]].
SURROUNDINGS_RHO = (2.5, 3.0)
#: A crater is measurable when its diameter spans at least this many cells.
MIN_CELLS_ACROSS = 3.0
#: Samples per chunk of craters in measure_craters (bounds the working memory, ~100 MB).
_CHUNK_SAMPLES = 2_000_000
#: Fresh small-crater d/D (Stopar et al. 2017): (D_min [m], D_max [m], d/D).
STOPAR_FRESH_DD = ((0.0, 10.0, 0.10), (10.0, 40.0, 0.11), (40.0, 100.0, 0.13), (100.0, 200.0, 0.15),
                   (200.0, 400.0, 0.17), (400.0, math.inf, 0.21))
#: Gaussian-increment ratio median |slope| / RMS slope (median of |N(0, 1)|).
MEDIAN_ABS_GAUSSIAN = 0.6744897501960817


# --------------------------------------------------------------------------- geometry


def surface_heights(patch) -> NDArray[np.float64]:
    """Heights above the reference sphere of a patch, the curvature drop removed exactly.

    Parameters
    ----------
    patch : HeightPatch
        Heights along the site up axis (including the sphere's drop), site origin on the
        reference sphere.

    Returns
    -------
    h : (ny, nx) float64
        Height [m] above the sphere of radius R = |patch.site.origin_pf| of the surface point
        at each node: R + h = sqrt(x^2 + y^2 + (R + z)^2).
    """
    radius = float(np.linalg.norm(patch.site.origin_pf))
    return remove_curvature(patch.heights, patch.x_m, patch.y_m, radius)


def remove_curvature(heights: ArrayLike, x_m: ArrayLike, y_m: ArrayLike, radius_m: float) -> NDArray[np.float64]:
    """Site-frame heights z (along the site up axis) -> heights h above a sphere [m].

    Parameters
    ----------
    heights : (ny, nx) float
        z [m] at nodes (x_m[j], y_m[i]) of a site frame whose origin lies on the sphere.
    x_m : (nx,) float
    y_m : (ny,) float
    radius_m : float
        Sphere radius R [m].

    Returns
    -------
    h : (ny, nx) float64
        h = sqrt(x^2 + y^2 + (R + z)^2) - R, evaluated as
        (r^2 + 2 R z + z^2) / (sqrt(r^2 + (R + z)^2) + R) (no cancellation at R ~ 1.7e6 m).
    """
    z = np.asarray(heights, dtype=np.float64)
    x, y = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
    if z.shape != (y.size, x.size):
        raise InputError(f"heights has shape {z.shape}: expected (len(y_m), len(x_m)) = {(y.size, x.size)}")
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise InputError(f"radius_m = {radius_m!r}: expected a finite radius > 0 m")
    r2 = x[None, :] ** 2 + y[:, None] ** 2
    R = float(radius_m)
    return (r2 + z * (2.0 * R + z)) / (np.sqrt(r2 + (R + z) ** 2) + R)


def _site_ellipses(patch, catalog) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """Crater centres (x, y) [m], semi-axes a, b [m] and major-axis angle [rad] in the patch
    site frame (angle from +x (east) towards +y (north))."""
    c_pf = np.asarray(catalog.center_pf, dtype=np.float64).reshape(-1, 3)
    c = patch.site.from_pf(c_pf)
    u = c_pf / np.linalg.norm(c_pf, axis=1, keepdims=True)
    lat = np.arcsin(np.clip(u[:, 2], -1.0, 1.0))
    lon = np.arctan2(u[:, 1], u[:, 0])
    east = np.stack([-np.sin(lon), np.cos(lon), np.zeros_like(lon)], -1)
    north = np.stack([-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)], -1)
    ang = np.asarray(catalog.angle_rad, dtype=np.float64)
    major = patch.site.vector_from_pf(np.cos(ang)[:, None] * east + np.sin(ang)[:, None] * north)
    theta = np.arctan2(major[:, 1], major[:, 0])
    return c[:, 0], c[:, 1], np.asarray(catalog.a_m, float), np.asarray(catalog.b_m, float), theta


def _rho_grid(rho_step: float, rho_max: float) -> NDArray[np.float64]:
    if not (math.isfinite(rho_step) and 0.0 < rho_step <= 0.25):
        raise InputError(f"rho_step = {rho_step!r}: expected a step in (0, 0.25]")
    if not (math.isfinite(rho_max) and SURROUNDINGS_RHO[0] + rho_step <= rho_max <= 10.0):
        raise InputError(f"rho_max = {rho_max!r}: expected {SURROUNDINGS_RHO[0] + rho_step:g} .. 10 "
                         f"(the surroundings are sampled at rho {SURROUNDINGS_RHO[0]:g}-{SURROUNDINGS_RHO[1]:g})")
    return rho_step * np.arange(int(math.floor(rho_max / rho_step + 1e-9)) + 1)


def _azimuths(n_azimuth: int) -> NDArray[np.float64]:
    if isinstance(n_azimuth, bool) or not isinstance(n_azimuth, int | np.integer) or n_azimuth < 4:
        raise InputError(f"n_azimuth = {n_azimuth!r}: expected an integer >= 4")
    return 2.0 * np.pi * np.arange(int(n_azimuth)) / int(n_azimuth)


def _sample(h, patch, ell, rho, phi) -> tuple[NDArray, NDArray]:
    """Bilinear samples (n, n_az, n_rho) of h along the radial profiles, and whether every
    sample of a crater lies inside the patch (n,)."""
    cx, cy, a, b, theta = (v[:, None, None] for v in ell)
    u = a * np.cos(phi)[None, :, None] * rho[None, None, :]
    v = b * np.sin(phi)[None, :, None] * rho[None, None, :]
    ct, st = np.cos(theta), np.sin(theta)
    col = (cx + u * ct - v * st - patch.x_m[0]) / patch.resolution_m
    row = (cy + u * st + v * ct - patch.y_m[0]) / patch.resolution_m
    ny, nx = h.shape
    eps = 1e-9
    ok = (col >= -eps) & (col <= nx - 1 + eps) & (row >= -eps) & (row <= ny - 1 + eps)
    z = map_coordinates(h, [row.ravel(), col.ravel()], order=1, mode="nearest")
    return z.reshape(col.shape), ok.all(axis=(1, 2))


# --------------------------------------------------------------------------- craters


@dataclass(frozen=True)
class CraterMeasurements:
    """DEM-measured crater morphometry, one row per catalog crater (all arrays length N).

    Heights are above the reference sphere [m] (curvature removed, see :func:`surface_heights`).

    Attributes
    ----------
    id : (N,) int64
        Catalog ids.
    x_m, y_m : (N,) float64
        Crater centre in the patch site frame [m].
    a_m, b_m : (N,) float64
        Catalog rim-ellipse semi-axes [m].
    theta_rad : (N,) float64
        Major-axis direction in the site frame, from east towards north [rad].
    diameter_m : (N,) float64
        Catalog rim diameter 2 sqrt(a b) [m] (rho = 1 on the catalog rim ellipse).
    crest_height_m : (N,) float64
        Rim-crest height, mean over the azimuths of each profile's maximum [m].
    crest_rho : (N,) float64
        Median over azimuths of the rho of each profile's maximum [-].
    floor_m : (N,) float64
        Minimum of the azimuthally averaged profile over rho <= 0.5 [m].
    surroundings_m : (N,) float64
        Median of all samples with 2.5 <= rho <= 3.0 [m].
    depth_m, rim_height_m : (N,) float64
        crest - floor and crest - surroundings [m].
    depth_to_diameter : (N,) float64
        depth_m / diameter_m [-].
    crest_diameter_m : (N,) float64
        diameter_m x crest_rho [m].
    cells_across : (N,) float64
        diameter_m / resolution [-].
    inside : (N,) bool
        Every profile sample lies inside the patch (else edge values were used). For craters
        under 3 cells, which are not sampled: the disc of radius rho_max a lies inside.
    valid : (N,) bool
        inside and cells_across >= 3: only these rows are measurements (NaN under 3 cells).
    """

    id: NDArray[np.int64]
    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    a_m: NDArray[np.float64]
    b_m: NDArray[np.float64]
    theta_rad: NDArray[np.float64]
    diameter_m: NDArray[np.float64]
    crest_height_m: NDArray[np.float64]
    crest_rho: NDArray[np.float64]
    floor_m: NDArray[np.float64]
    surroundings_m: NDArray[np.float64]
    depth_m: NDArray[np.float64]
    rim_height_m: NDArray[np.float64]
    depth_to_diameter: NDArray[np.float64]
    crest_diameter_m: NDArray[np.float64]
    cells_across: NDArray[np.float64]
    inside: NDArray[np.bool_]
    valid: NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.id.shape[0])

    def subset(self, mask: ArrayLike) -> CraterMeasurements:
        """Rows selected by a boolean mask or an index array."""
        m = np.asarray(mask)
        return type(self)(**{f.name: getattr(self, f.name)[m] for f in fields(self)})


def _crest(z: NDArray, rho: NDArray) -> tuple[NDArray, NDArray]:
    """Per-profile rim crest (height, rho) of samples z (..., n_rho): the maximum over CREST_RHO."""
    win = np.nonzero((rho >= CREST_RHO[0] - 1e-9) & (rho <= CREST_RHO[1] + 1e-9))[0]
    k = win[0] + np.argmax(z[..., win], axis=-1)
    return np.take_along_axis(z, k[..., None], -1)[..., 0], rho[k]


def _reduce(z: NDArray, rho: NDArray, crest: str = "profile") -> dict[str, NDArray]:
    """Crest, floor and surroundings of profiles z (n, n_az, n_rho)."""
    mean_profile = z.mean(axis=1)
    if crest not in ("profile", "mean"):
        raise ValueError(f"crest = {crest!r}: expected 'profile' or 'mean'")
    if crest == "mean":
        ch, cr = _crest(mean_profile[:, None, :], rho)
    else:
        ch, cr = _crest(z, rho)
    floor = mean_profile[:, rho <= FLOOR_RHO_MAX + 1e-9].min(axis=1)
    ring = (rho >= SURROUNDINGS_RHO[0] - 1e-9) & (rho <= SURROUNDINGS_RHO[1] + 1e-9)
    sur = np.median(z[:, :, ring].reshape(z.shape[0], -1), axis=1)
    return dict(crest_height_m=ch.mean(axis=1), crest_rho=np.median(cr, axis=1), floor_m=floor,
                surroundings_m=sur)


def measure_craters(patch, catalog, *, n_azimuth: int = 16, rho_step: float = 0.05,
                    rho_max: float = 3.0, crest: str = "profile") -> CraterMeasurements:
    """Measure depth, rim height, d/D and crest diameter of catalog craters on a DEM patch.

    The topographic-profile method (Pike 1977; Stopar et al. 2017). For each crater the
    catalog centre ``center_pf`` (on its rim plane) and major axis (``angle_rad`` from the
    local east towards north at the crater) are taken into the patch site frame; its
    ``n_azimuth`` radial profiles at azimuths phi_k = 2 pi k / n_azimuth sample the heights
    above the sphere (:func:`surface_heights`) by bilinear interpolation at the points
    centre + rho (a cos phi e_major + b sin phi e_minor), rho = 0, rho_step, ..., rho_max.

    * rim crest of a profile: its largest sample over 0.6 <= rho <= 2.0 (so crest rho is a
      multiple of rho_step: crest diameters carry up to +-rho_step/2 quantisation; on the demo
      terrain rho_step 0.05 gives 1.2 % rms against rho_step 0.01, 0.025 gives 0.4 %);
    * crest height = mean over azimuths of the crest heights; crest rho = their median
      (``crest="mean"``: the crest of the azimuthally averaged profile instead: less biased
      upward by small-scale roughness, which lifts each profile's maximum);
    * floor = minimum over rho <= 0.5 of the azimuthally averaged profile;
    * surroundings = median of all samples with 2.5 <= rho <= 3.0;
    * depth = crest height - floor; rim height = crest height - surroundings;
      d/D = depth / (2 sqrt(a b)); crest diameter = 2 sqrt(a b) x crest rho;
    * valid = every sample inside the patch and 2 sqrt(a b) >= 3 cells. Craters under 3 cells
      are not sampled: their values are NaN.

    Parameters
    ----------
    patch : HeightPatch
    catalog : CraterCatalog
        Any craters (those not in the patch come back ``valid = False``).
    n_azimuth : int, optional
        Profiles per crater (>= 4).
    rho_step, rho_max : float, optional
        Profile sampling in rho = r / R of the rim ellipse (rho_max >= 2.5 + rho_step).

    Returns
    -------
    CraterMeasurements
        One row per catalog row, in catalog order.
    """
    rho = _rho_grid(rho_step, rho_max)
    phi = _azimuths(n_azimuth)
    h = surface_heights(patch)
    ell = _site_ellipses(patch, catalog)
    d = 2.0 * np.sqrt(ell[2] * ell[3])
    cells = d / patch.resolution_m
    names = ("crest_height_m", "crest_rho", "floor_m", "surroundings_m")
    out = {k: np.full(d.size, np.nan) for k in names}
    # craters under 3 cells are not sampled (NaN); for them `inside` is the bounding-circle test
    reach = rho[-1] * ell[2]
    inside = ((ell[0] - reach >= patch.x_m[0]) & (ell[0] + reach <= patch.x_m[-1])
              & (ell[1] - reach >= patch.y_m[0]) & (ell[1] + reach <= patch.y_m[-1]))
    todo = np.nonzero(cells >= MIN_CELLS_ACROSS)[0]
    step = max(1, _CHUNK_SAMPLES // (phi.size * rho.size))
    for k0 in range(0, todo.size, step):
        sl = todo[k0:k0 + step]
        z, inside[sl] = _sample(h, patch, [e[sl] for e in ell], rho, phi)
        for k, v in _reduce(z, rho, crest).items():
            out[k][sl] = v
    depth = out["crest_height_m"] - out["floor_m"]
    return CraterMeasurements(
        id=np.asarray(catalog.id, np.int64), x_m=ell[0], y_m=ell[1], a_m=ell[2], b_m=ell[3],
        theta_rad=ell[4], diameter_m=d,
        depth_m=depth, rim_height_m=out["crest_height_m"] - out["surroundings_m"],
        depth_to_diameter=depth / d, crest_diameter_m=d * out["crest_rho"], cells_across=cells,
        inside=inside, valid=inside & (cells >= MIN_CELLS_ACROSS), **out)


def radial_profile(patch, catalog, row: int = 0, *, n_azimuth: int = 16, rho_step: float = 0.05,
                   rho_max: float = 3.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The radial profiles :func:`measure_craters` uses for one crater (for plots).

    Parameters
    ----------
    patch : HeightPatch
    catalog : CraterCatalog
        A catalog; ``row`` picks the crater (a one-row catalog with the default row 0).
    row : int, optional
        Catalog row index.

    Returns
    -------
    rho : (n_rho,) float64
        r / R in the rim-ellipse metric [-].
    profiles : (n_azimuth, n_rho) float64
        Heights above the sphere [m] along azimuths 2 pi k / n_azimuth from the major axis.
    """
    n = len(catalog)
    if isinstance(row, bool) or not isinstance(row, int | np.integer) or not -n <= row < n:
        raise InputError(f"row = {row!r}: expected an index into the catalog of {n} craters")
    rho = _rho_grid(rho_step, rho_max)
    one = catalog.subset(np.array([int(row)]))
    z, _ = _sample(surface_heights(patch), patch, _site_ellipses(patch, one), rho, _azimuths(n_azimuth))
    return rho, z[0]


def count_in_patch(patch, catalog) -> NDArray[np.bool_]:
    """Craters whose centre lies inside the patch (the node rectangle, edges included).

    A patch catalog also lists craters centred outside that reach in; crater densities are
    counts of the craters centred inside.

    Returns
    -------
    mask : (N,) bool
    """
    xy = patch.site.from_pf(np.asarray(catalog.center_pf, dtype=np.float64).reshape(-1, 3))
    return ((xy[:, 0] >= patch.x_m[0]) & (xy[:, 0] <= patch.x_m[-1])
            & (xy[:, 1] >= patch.y_m[0]) & (xy[:, 1] <= patch.y_m[-1]))


# --------------------------------------------------------------------------- roughness


def _check_heights(heights: ArrayLike, resolution_m: float) -> NDArray[np.float64]:
    z = np.asarray(heights, dtype=np.float64)
    if z.ndim != 2 or min(z.shape) < 2:
        raise InputError(f"heights has shape {z.shape}: expected a 2-D grid of at least 2 x 2 nodes")
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise InputError(f"resolution_m = {resolution_m!r}: expected a finite node spacing > 0 m")
    return z


def detrend_plane(heights: ArrayLike) -> NDArray[np.float64]:
    """Heights minus their least-squares plane z = c0 + c1 col + c2 row.

    Returns
    -------
    (ny, nx) float64
    """
    z = np.asarray(heights, dtype=np.float64)
    ny, nx = z.shape
    jj, ii = np.meshgrid(np.arange(nx) - (nx - 1) / 2, np.arange(ny) - (ny - 1) / 2)
    ok = np.isfinite(z)
    A = np.column_stack([np.ones(ok.sum()), jj[ok], ii[ok]])
    c = np.linalg.lstsq(A, z[ok], rcond=None)[0]
    return z - (c[0] + c[1] * jj + c[2] * ii)


def _lag_cells(lags_cells: ArrayLike, shape: tuple[int, int]) -> NDArray[np.int64]:
    lag = np.atleast_1d(np.asarray(lags_cells))
    if lag.ndim != 1 or lag.size == 0 or not np.all(np.isfinite(lag)) or np.any(lag != np.round(lag)):
        raise InputError(f"lags_cells = {np.asarray(lags_cells).tolist()!r}: expected whole numbers of cells")
    lag = lag.astype(np.int64)
    if np.any(lag < 1) or np.any(lag >= max(shape)):
        raise InputError(f"lags_cells = {lag.tolist()!r}: expected 1 .. {max(shape) - 1} for a {shape} grid")
    return lag


def _pooled_sq_diffs(z: NDArray, k: int) -> tuple[float, int]:
    """Sum and count of finite squared differences at lag k along rows and columns."""
    s, n = 0.0, 0
    for d in (z[:, k:] - z[:, :-k], z[k:] - z[:-k]):
        d = d[np.isfinite(d)]
        s += float(np.dot(d, d))
        n += d.size
    return s, n


def deviogram(heights: ArrayLike, resolution_m: float, lags_cells: ArrayLike, *,
              detrend: bool = False) -> NDArray[np.float64]:
    """RMS height difference nu(dx) at whole-cell lags (Rosenburg et al. 2011).

    nu(dx) = sqrt(<(z(x + dx) - z(x))^2>), the mean over every pair of nodes dx apart along
    rows (east) and along columns (north), pooled (one mean over both directions).

    Parameters
    ----------
    heights : (ny, nx) float
        Heights [m]; pass :func:`surface_heights` of a patch (curvature removed). NaN nodes
        are left out.
    resolution_m : float
        Node spacing [m] (lag dx = lags_cells x resolution_m).
    lags_cells : (L,) int
        Lags [cells], 1 .. max(ny, nx) - 1 (a lag longer than one axis uses the other only).
    detrend : bool, optional
        Remove the least-squares plane first (default False).

    Returns
    -------
    nu : (L,) float64
        [m]; NaN where no pair exists.
    """
    z = _check_heights(heights, resolution_m)
    z = detrend_plane(z) if detrend else z
    out = []
    for k in _lag_cells(lags_cells, z.shape):
        s, n = _pooled_sq_diffs(z, int(k))
        out.append(math.sqrt(s / n) if n else math.nan)
    return np.asarray(out, dtype=np.float64)


def hurst_fit(lags_m: ArrayLike, nu: ArrayLike, *, reference_m: float = 1.0) -> tuple[float, float]:
    """Least-squares fit of log nu = log nu0 + H log(lag / reference).

    Parameters
    ----------
    lags_m : (L,) float
        Lags [m], > 0, at least two distinct.
    nu : (L,) float
        Deviogram [m], > 0.
    reference_m : float, optional
        Lag at which nu0 is given [m] (default 1 m).

    Returns
    -------
    H : float
        Hurst exponent [-].
    nu0 : float
        Fitted nu(reference_m) [m].
    """
    x = np.asarray(lags_m, dtype=np.float64).ravel()
    y = np.asarray(nu, dtype=np.float64).ravel()
    ok = (x.shape == y.shape) and np.all(np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0))
    if not ok or np.unique(x).size < 2:
        raise InputError(f"hurst_fit: lags_m = {x.tolist()!r}, nu = {y.tolist()!r}: expected matching arrays "
                         "of > 0 finite values with at least two distinct lags")
    H, c = np.polyfit(np.log(x / reference_m), np.log(y), 1)
    return float(H), float(math.exp(c))


def baseline_cells(resolution_m: float, baseline_m: float) -> int:
    """The whole number of cells slopes are taken over: round(baseline / resolution), >= 1."""
    if not (math.isfinite(baseline_m) and baseline_m > 0):
        raise InputError(f"baseline_m = {baseline_m!r}: expected a finite baseline > 0 m")
    return max(1, int(round(baseline_m / resolution_m)))


def slopes(heights: ArrayLike, resolution_m: float, baseline_m: float, *,
           detrend: bool = False) -> NDArray[np.float64]:
    """Bidirectional point-to-point slope angles at a baseline (Rosenburg et al. 2011).

    The baseline is rounded to whole cells, k = max(1, round(baseline_m / resolution_m)), so
    the slopes are at k x resolution_m (see :func:`baseline_cells`): arctan(|z(x + k) - z(x)|
    / (k res)) for every pair k cells apart along rows (east) and along columns (north).

    Parameters
    ----------
    heights : (ny, nx) float
        Heights [m]; pass :func:`surface_heights` of a patch so the curvature drop does not
        add a slope of r / R.
    resolution_m, baseline_m : float
        Node spacing and baseline [m].
    detrend : bool, optional
        Remove the least-squares plane first (default False).

    Returns
    -------
    slope : (N,) float64
        [rad]: first the ny (nx - k) along-row slopes (row-major), then the (ny - k) nx
        along-column ones; NaN pairs are left out.
    """
    z = _check_heights(heights, resolution_m)
    k = baseline_cells(resolution_m, baseline_m)
    if k >= max(z.shape):
        raise InputError(f"baseline_m = {baseline_m!r}: {k} cells, longer than the {z.shape} grid")
    z = detrend_plane(z) if detrend else z
    d = np.concatenate([(z[:, k:] - z[:, :-k]).ravel(), (z[k:] - z[:-k]).ravel()])
    return np.arctan(np.abs(d[np.isfinite(d)]) / (k * resolution_m))


def median_slope_deg(heights: ArrayLike, resolution_m: float, baseline_m: float, *,
                     detrend: bool = False) -> float:
    """Median of :func:`slopes` [deg]."""
    return float(np.degrees(np.median(slopes(heights, resolution_m, baseline_m, detrend=detrend))))


def hillshade(heights: ArrayLike, resolution_m: float, *, sun_azimuth_deg: float = 315.0,
              sun_elevation_deg: float = 30.0) -> NDArray[np.float64]:
    """Lambertian shaded relief cos(incidence) clipped to [0, 1].

    Parameters
    ----------
    heights : (ny, nx) float
        Heights [m], row i at north coordinate y_m[i] ascending.
    resolution_m : float
        Node spacing [m].
    sun_azimuth_deg, sun_elevation_deg : float, optional
        Sun direction: azimuth from north towards east, elevation above the horizon [deg].

    Returns
    -------
    shade : (ny, nx) float64
        Rows from north (top) to south, ready for an image.
    """
    gy, gx = np.gradient(np.asarray(heights, dtype=np.float64), resolution_m)
    n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    s = direction_from_elevation_azimuth(math.radians(sun_elevation_deg), math.radians(sun_azimuth_deg))
    return np.clip(n @ s, 0, 1)[::-1]


# --------------------------------------------------------------------------- crater statistics


def _diameters_and_weights(diameters_m: ArrayLike, area_m2: ArrayLike) -> tuple[NDArray, NDArray]:
    d = np.asarray(diameters_m, dtype=np.float64).ravel()
    a = np.broadcast_to(np.asarray(area_m2, dtype=np.float64), d.shape) if d.size else np.zeros(0)
    if not np.all(np.isfinite(d) & (d > 0)):
        raise InputError(f"diameters_m = {d[~(np.isfinite(d) & (d > 0))][:3].tolist()!r}: expected finite diameters > 0 m")
    if np.ndim(area_m2) > 1 or not np.all(np.isfinite(a) & (a > 0)):
        raise InputError(f"area_m2 = {np.asarray(area_m2).ravel()[:3].tolist()!r}: expected a count area > 0 m^2 "
                         "(a number, or one per crater)")
    return d, 1.0 / a


def cumulative_sfd(diameters_m: ArrayLike, area_m2: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cumulative crater density N(>=D) at each crater's diameter.

    Parameters
    ----------
    diameters_m : (N,) float
        Diameters [m].
    area_m2 : float or (N,) float
        Count area [m^2], or each crater's own count area (e.g. the area over which a crater
        of its size could have been measured); N(>=D) = sum of 1 / area over D_i >= D.

    Returns
    -------
    d : (N,) float64
        Diameters sorted descending [m].
    n_cum : (N,) float64
        N(>=d) [m^-2] (ties count every crater of that size).
    """
    d, w = _diameters_and_weights(diameters_m, area_m2)
    order = np.argsort(-d, kind="stable")
    d, w = d[order], w[order]
    csum = np.cumsum(w)
    last = np.searchsorted(-d, -d, side="right") - 1  # last index of each tie group
    return d, csum[last] if d.size else csum


def r_bin_edges(d_lo_m: float, d_hi_m: float, bins_per_octave: int = 2) -> NDArray[np.float64]:
    """Standard R-plot bin edges 2^(k / bins_per_octave) km (CATWG 1979: sqrt(2) bins through
    1 km), in m, covering [d_lo_m, d_hi_m]."""
    if isinstance(bins_per_octave, bool) or not isinstance(bins_per_octave, int | np.integer) or bins_per_octave < 1:
        raise InputError(f"bins_per_octave = {bins_per_octave!r}: expected an integer >= 1 (2: sqrt(2) bins)")
    k_lo = math.floor(math.log2(d_lo_m / 1000.0) * bins_per_octave + 1e-9)
    k_hi = math.floor(math.log2(d_hi_m / 1000.0) * bins_per_octave + 1e-9) + 1
    return 1000.0 * 2.0 ** (np.arange(k_lo, k_hi + 1) / bins_per_octave)


def r_plot(diameters_m: ArrayLike, area_m2: ArrayLike, *, bins_per_octave: int = 2
           ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Relative size-frequency (R) plot values (Crater Analysis Techniques Working Group 1979).

    R = D_bar^3 n / (A (D_b - D_a)) in bins [D_a, D_b) with D_b / D_a = 2^(1 / bins_per_octave)
    (sqrt(2) by default; edges at 2^(k / bins_per_octave) km), D_bar = sqrt(D_a D_b); D in m
    and A in m^2, so R is dimensionless. With per-crater areas n / A becomes the sum of 1 / A_i.
    Error bar R / sqrt(n) (Poisson). Empty bins are left out.

    Parameters
    ----------
    diameters_m : (N,) float
        Diameters [m].
    area_m2 : float or (N,) float
        Count area [m^2], or one per crater (see :func:`cumulative_sfd`).
    bins_per_octave : int, optional
        2: the standard sqrt(2) bins.

    Returns
    -------
    d_bar : (B,) float64
        Geometric bin centres [m].
    r : (B,) float64
        R values [-].
    r_err : (B,) float64
        Poisson 1-sigma errors [-].
    """
    d, w = _diameters_and_weights(diameters_m, area_m2)
    if d.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    edges = r_bin_edges(d.min(), d.max(), bins_per_octave)
    k = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, edges.size - 2)
    n = np.bincount(k, minlength=edges.size - 1)
    dens = np.bincount(k, weights=w, minlength=edges.size - 1)
    da, db = edges[:-1], edges[1:]
    dbar = np.sqrt(da * db)
    r = dbar**3 * dens / (db - da)
    keep = n > 0
    return dbar[keep], r[keep], r[keep] / np.sqrt(n[keep])


def r_of_cumulative(n_cum: Callable[[NDArray], NDArray], d_m: ArrayLike, *, bins_per_octave: int = 2) -> NDArray[np.float64]:
    """R of a model cumulative density N(>=D) [m^-2] in bins of the R-plot width centred
    (geometrically) on d_m: D_bar^3 (N(D_a) - N(D_b)) / (D_b - D_a), D_b / D_a = 2^(1/bpo)."""
    d = np.asarray(d_m, dtype=np.float64)
    half = 2.0 ** (0.5 / bins_per_octave)
    da, db = d / half, d * half
    return d**3 * (np.asarray(n_cum(da)) - np.asarray(n_cum(db))) / (db - da)


def stopar_fresh_dd(d_m: ArrayLike) -> NDArray[np.float64]:
    """Fresh-crater d/D of the Stopar et al. 2017 size classes (0.21 at D >= 400 m)."""
    d = np.asarray(d_m, dtype=np.float64)
    out = np.full(d.shape, np.nan)
    for lo, hi, v in STOPAR_FRESH_DD:
        out[(d >= lo) & (d < hi)] = v
    return out


def pike_simple_dd(d_m: ArrayLike) -> NDArray[np.float64]:
    """Pike 1977 fresh simple craters: d/D = 0.196 D^0.010 (D in km)."""
    return 0.196 * (np.asarray(d_m, dtype=np.float64) / 1000.0) ** 0.010


# --------------------------------------------------------------------------- figures

#: A model cumulative density: N(>=D) [m^-2] of diameters D [m].
SFDModel = Callable[[NDArray], NDArray]
#: Crater series of a plot: label -> (diameters [m], count area [m^2], scalar or per crater).
CraterSeries = Mapping[str, tuple[ArrayLike, ArrayLike]]
#: Line styles of successive model curves (overlapping models stay distinguishable).
_MODEL_STYLES = ("--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)))


def _figure(width: float = 5.5, height: float = 4.2, **adjust):
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    fig = Figure(figsize=(width, height))
    # fixed margins, not tight_layout (which draws every figure twice)
    fig.subplots_adjust(**{"left": 0.15, "right": 0.96, "bottom": 0.13, "top": 0.92, **adjust})
    return fig


def save_figure(fig, path: str | Path, *, dpi: int = 110) -> Path:
    """Write a matplotlib Figure as PNG atomically (temp file + rename)."""
    p = Path(path)
    _write_atomic(p, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
    return p


def _write_atomic(path: Path, write: Callable[[str], Any]) -> None:
    """write(tmp) then rename onto path (a plain open, so the file gets the umask's mode)."""
    tmp = str(path.with_name(f".{path.name}.{os.getpid()}.tmp"))
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        raise OutputError(f"{path}: cannot write ({e})") from None
    finally:
        Path(tmp).unlink(missing_ok=True)


def _model_grid(series: CraterSeries, d_range_m) -> NDArray | None:
    if d_range_m is None:
        ds = [np.asarray(d, float).ravel() for d, _ in series.values()]
        ds = np.concatenate(ds) if ds else np.zeros(0)
        if ds.size == 0:
            return None
        d_range_m = (ds.min() / 1.2, ds.max() * 1.2)
    return np.geomspace(d_range_m[0], max(d_range_m[1], d_range_m[0] * 1.01), 200)


def _finish(ax, xlabel: str, ylabel: str, *, log: bool = True) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if log and ax.has_data():
        ax.set_xscale("log")
        ax.set_yscale("log")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    ax.grid(True, which="both", alpha=0.25)


def plot_sfd_cumulative(series: CraterSeries, *, models: Mapping[str, SFDModel] | None = None,
                        d_range_m: tuple[float, float] | None = None):
    """Cumulative N(>=D) per m^2 of crater series, with model curves.

    Parameters
    ----------
    series : mapping label -> (diameters_m (N,), area_m2 scalar or (N,))
    models : mapping label -> callable N(>=D) [m^-2] of D [m], optional
    d_range_m : (2,) float, optional
        Diameter range of the model curves (default: the data's).

    Returns
    -------
    matplotlib.figure.Figure
    """
    def draw(ax, label, d, area):
        ds, n = cumulative_sfd(d, area)
        if ds.size:
            ax.step(ds, n, where="post", label=f"{label} ({ds.size})")

    fig, ax = _series_and_models(series, models, d_range_m, draw, lambda f, grid: f(grid))
    _finish(ax, "diameter D [m]", "cumulative N(>=D) [m$^{-2}$]")
    return fig


def _series_and_models(series: CraterSeries, models, d_range_m, draw, curve):
    """A figure with draw(ax, label, diameters, area) per series and curve(model, grid) per model."""
    fig = _figure()
    ax = fig.add_subplot()
    for label, (d, area) in series.items():
        draw(ax, label, d, area)
    grid = _model_grid(series, d_range_m)
    for (label, f), ls in zip((models or {}).items(), _MODEL_STYLES, strict=False):
        if grid is not None:
            ax.plot(grid, curve(f, grid), linestyle=ls, lw=1.3, label=label)
    return fig, ax


def plot_r_plot(series: CraterSeries, *, models: Mapping[str, SFDModel] | None = None,
                bins_per_octave: int = 2, d_range_m: tuple[float, float] | None = None):
    """R plot (CATWG 1979) of crater series with the R of model cumulative densities.

    Parameters as :func:`plot_sfd_cumulative`; models are binned like the data
    (:func:`r_of_cumulative`).

    Returns
    -------
    matplotlib.figure.Figure
    """
    def draw(ax, label, d, area):
        dbar, r, err = r_plot(d, area, bins_per_octave=bins_per_octave)
        if dbar.size:
            lo = np.minimum(err, 0.999 * r)  # log axis: clip the lower bar above zero
            ax.errorbar(dbar, r, yerr=[lo, err], fmt="o", ms=4, capsize=2, label=label)

    fig, ax = _series_and_models(series, models, d_range_m, draw,
                                 lambda f, grid: r_of_cumulative(f, grid, bins_per_octave=bins_per_octave))
    _finish(ax, "diameter D [m]", "R = D$^3$ dN/dD [-]")
    return fig


def plot_depth_to_diameter(diameter_m: ArrayLike, depth_to_diameter: ArrayLike, *,
                           visible_dd: float = 0.05, title: str | None = None):
    """Histogram of d/D and d/D vs D, with the fresh-crater references.

    Parameters
    ----------
    diameter_m : (N,) float
        Crater diameters [m] (the caller selects the craters, e.g. D >= 10 cells).
    depth_to_diameter : (N,) float
        Measured d/D [-].
    visible_dd : float, optional
        Visibility threshold drawn on both panels.

    Returns
    -------
    matplotlib.figure.Figure
        Left: histogram; right: scatter with Stopar et al. 2017 classes and Pike 1977 simple.
    """
    d = np.asarray(diameter_m, dtype=np.float64).ravel()
    dd = np.asarray(depth_to_diameter, dtype=np.float64).ravel()
    fig = _figure(10.0, 4.2, left=0.07, right=0.98, wspace=0.25, top=0.88)
    ax1, ax2 = fig.subplots(1, 2)
    ax1.hist(dd, bins=np.linspace(min(0.0, np.nanmin(dd, initial=0.0)), max(0.3, np.nanmax(dd, initial=0.0)), 40))
    ax1.axvline(visible_dd, color="k", ls=":", label=f"visible threshold {visible_dd:g}")
    if dd.size:
        ax1.axvline(float(np.median(dd)), color="C1", label=f"median {np.median(dd):.3f}")
    ax1.set_xlabel("depth / diameter [-]")
    ax1.set_ylabel(f"craters ({dd.size})")
    ax1.legend(fontsize="small")
    ax2.scatter(d, dd, s=6, alpha=0.6, label="measured")
    lo = float(d.min()) if d.size else 1.0
    grid = np.geomspace(lo, max(float(d.max()) if d.size else 0.0, 10.0 * lo), 300)
    ax2.plot(grid, stopar_fresh_dd(grid), "k-", lw=1, label="fresh, Stopar et al. 2017")
    big = grid >= 400.0
    if big.any():
        ax2.plot(grid[big], pike_simple_dd(grid[big]), "k--", lw=1, label="fresh simple, Pike 1977")
    ax2.axhline(visible_dd, color="k", ls=":")
    ax2.set_xscale("log")
    ax2.set_xlabel("diameter D [m]")
    ax2.set_ylabel("depth / diameter [-]")
    ax2.legend(fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def plot_slopes(slopes_rad: ArrayLike, *, baseline_m: float, reference_median_deg: float | None = None):
    """Histogram of slope angles at a baseline, measured and reference medians marked.

    Returns
    -------
    matplotlib.figure.Figure
    """
    s = np.degrees(np.asarray(slopes_rad, dtype=np.float64).ravel())
    fig = _figure()
    ax = fig.add_subplot()
    top = float(np.percentile(s, 99.5)) if s.size else 10.0
    ax.hist(s, bins=np.linspace(0.0, max(top, 1.0), 60), density=True)
    if s.size:
        ax.axvline(float(np.median(s)), color="C1", label=f"median {np.median(s):.2f} deg")
    if reference_median_deg is not None:
        ax.axvline(reference_median_deg, color="k", ls="--", label=f"preset median {reference_median_deg:.2f} deg")
    ax.set_xlabel(f"slope at {baseline_m:g} m baseline [deg]")
    ax.set_ylabel("probability density [deg$^{-1}$]")
    ax.legend(fontsize="small")
    return fig


def plot_deviogram(lags_m: ArrayLike, nu_m: ArrayLike, *, hurst: float | None = None,
                   nu_ref_m: float | None = None, ref_lag_m: float = 17.0,
                   fit: tuple[float, float] | None = None):
    """Measured deviogram with the target nu_ref (lag / ref_lag)^H and a fitted line.

    Parameters
    ----------
    lags_m, nu_m : (L,) float
        Lags and deviogram [m].
    hurst, nu_ref_m : float, optional
        Target Hurst exponent and nu(ref_lag_m) [m].
    fit : (H, nu0), optional
        A :func:`hurst_fit` result with ``reference_m = ref_lag_m``.

    Returns
    -------
    matplotlib.figure.Figure
    """
    lag = np.asarray(lags_m, dtype=np.float64)
    nu = np.asarray(nu_m, dtype=np.float64)
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(lag, nu, "o-", ms=3, label="measured")
    grid = np.geomspace(lag.min(), lag.max(), 50) if lag.size else np.zeros(0)
    if hurst is not None and nu_ref_m is not None and grid.size:
        ax.plot(grid, nu_ref_m * (grid / ref_lag_m) ** hurst, "k--",
                label=f"target {nu_ref_m:.3g} m (lag/{ref_lag_m:g} m)$^{{{hurst:.2f}}}$")
    if fit is not None and grid.size:
        ax.plot(grid, fit[1] * (grid / ref_lag_m) ** fit[0], "C1:", label=f"fit H = {fit[0]:.2f}")
    _finish(ax, "lag [m]", "deviogram $\\nu$ [m]")
    return fig


def plot_hillshade(heights: ArrayLike, resolution_m: float, *, x_m: ArrayLike | None = None,
                   y_m: ArrayLike | None = None, sun_azimuth_deg: float = 315.0,
                   sun_elevation_deg: float = 30.0):
    """Shaded relief (:func:`hillshade`) with east/north axes [m], north up, black at 0 and
    white at the 99.5th percentile of cos(incidence).

    Returns
    -------
    matplotlib.figure.Figure
    """
    z = np.asarray(heights)
    ny, nx = z.shape
    x = np.asarray(x_m, float) if x_m is not None else np.arange(nx) * resolution_m
    y = np.asarray(y_m, float) if y_m is not None else np.arange(ny) * resolution_m
    fig = _figure(6.0, 6.0 * ny / nx + 0.6, left=0.14, right=0.97, bottom=0.09, top=0.94)
    ax = fig.add_subplot()
    shade = hillshade(z, resolution_m, sun_azimuth_deg=sun_azimuth_deg, sun_elevation_deg=sun_elevation_deg)
    white = max(float(np.percentile(shade, 99.5)), 1e-6)  # contrast stretch: 99.5th percentile white
    ax.imshow(shade, cmap="gray", vmin=0, vmax=white, interpolation="nearest",
              extent=(x[0] - resolution_m / 2, x[-1] + resolution_m / 2, y[0] - resolution_m / 2, y[-1] + resolution_m / 2))
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"sun azimuth {sun_azimuth_deg:g} deg, elevation {sun_elevation_deg:g} deg", fontsize="small")
    return fig


def plot_radial_profile(rho: ArrayLike, profiles: ArrayLike, *, title: str | None = None):
    """Radial profiles of one crater (:func:`radial_profile`): every azimuth and their mean.

    Returns
    -------
    matplotlib.figure.Figure
    """
    r = np.asarray(rho, dtype=np.float64)
    z = np.asarray(profiles, dtype=np.float64).reshape(-1, r.size) if r.size else np.zeros((0, 0))
    fig = _figure()
    ax = fig.add_subplot()
    for p in z:
        ax.plot(r, p, color="0.7", lw=0.6)
    if z.size:
        ax.plot(r, z.mean(axis=0), "k-", lw=1.5, label="azimuthal mean")
        ax.legend(fontsize="small")
    for v in (*CREST_RHO, FLOOR_RHO_MAX, *SURROUNDINGS_RHO):
        ax.axvline(v, color="C0", ls=":", lw=0.8)
    ax.set_xlabel("rho = r / R [-]")
    ax.set_ylabel("height above sphere [m]")
    if title:
        ax.set_title(title, fontsize="small")
    return fig


# --------------------------------------------------------------------------- report

#: Diameters [m] at which terrain_report gives cumulative densities.
REPORT_DENSITY_D_M = (10.0, 20.0, 50.0, 100.0)
#: terrain_report fits H over lags baseline x 2^k, k = 0 .. 4 (17-272 m for the 17 m baseline).
REPORT_FIT_OCTAVES = 5
#: d/D statistics use craters at least this many cells across.
REPORT_DD_MIN_CELLS = 10.0
REPORT_FILES = ("hillshade.png", "sfd_cumulative.png", "r_plot.png", "depth_to_diameter.png",
                "slopes.png", "deviogram.png", "crater_profile.png", "terrain_stats.json")


def _finite_number(name: str, v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    if not math.isfinite(f):
        raise InputError(f"{name} = {v!r}: expected a finite number")
    return f


def _jsonable(v: Any) -> Any:
    """numpy scalars/arrays -> Python; NaN/inf -> None (strict JSON)."""
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple | np.ndarray):
        return [_jsonable(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _measurable_area(meas: CraterMeasurements, patch, rho_max: float) -> NDArray[np.float64]:
    """Per-crater count area [m^2] of the craters whose whole profile disc (radius rho_max a)
    fits in the patch: the patch shrunk by rho_max a on every side; 0 where the crater's
    centre lies outside that shrunk rectangle (or it is empty)."""
    lx, ly = patch.x_m[-1] - patch.x_m[0], patch.y_m[-1] - patch.y_m[0]
    reach = rho_max * meas.a_m
    return np.where(
        (np.abs(meas.x_m - 0.5 * (patch.x_m[0] + patch.x_m[-1])) <= 0.5 * lx - reach)
        & (np.abs(meas.y_m - 0.5 * (patch.y_m[0] + patch.y_m[-1])) <= 0.5 * ly - reach),
        np.maximum(lx - 2 * reach, 0.0) * np.maximum(ly - 2 * reach, 0.0), 0.0)


def _sfd_models(world) -> dict[str, SFDModel]:
    """Production for the surface age, Trask equilibrium and their minimum (none without craters)."""
    sfd = getattr(world, "sfd", None)
    if sfd is None:
        return {}
    from .sfd import equilibrium

    c = world.config.craters
    name = f"Neukum production, {c.surface_age_gyr:g} Gyr" if c.sfd == "neukum" else f"production ({c.sfd})"
    return {name: sfd.production, "Trask equilibrium": equilibrium,
            "min(production, equilibrium)": lambda d: np.minimum(sfd.production(d), equilibrium(d))}


def _density_rows(d_vis, w_vis, d_cat, area, models, d_resolved, d_complete) -> dict[str, dict]:
    """Cumulative densities per km^2 at REPORT_DENSITY_D_M (None below what can be counted)."""
    rows = {}
    for d0 in REPORT_DENSITY_D_M:
        row = {"visible": float(w_vis[d_vis >= d0].sum()) * 1e6 if d0 >= d_resolved else None,
               "catalog_centred": float(np.count_nonzero(d_cat >= d0)) / area * 1e6 if d0 >= d_complete else None,
               "n_visible": int(np.count_nonzero(d_vis >= d0)), "n_catalog_centred": int(np.count_nonzero(d_cat >= d0))}
        row.update({label: float(np.asarray(f(np.array([d0])))[0]) * 1e6 for label, f in models.items()})
        rows[f"D>={d0:g}m"] = row
    return rows


def _dd_classes(meas: CraterMeasurements, catalog_dd: NDArray, min_cells: float) -> dict[str, Any]:
    """Median DEM-measured and catalog d/D per Stopar size class (valid craters >= min_cells)."""
    sel = meas.valid & (meas.cells_across >= min_cells)
    d, dd, cdd = meas.diameter_m[sel], meas.depth_to_diameter[sel], catalog_dd[sel]
    classes = []
    for lo, hi, fresh in STOPAR_FRESH_DD:
        m = (d >= lo) & (d < hi)
        classes.append({"d_min_m": lo, "d_max_m": hi, "n": int(m.sum()), "stopar_fresh": fresh,
                        "median_measured": float(np.median(dd[m])) if m.any() else None,
                        "median_catalog": float(np.median(cdd[m])) if m.any() else None})
    return {"min_cells_across": min_cells, "n": int(sel.sum()),
            "median_measured": float(np.median(dd)) if dd.size else None,
            "median_catalog": float(np.median(cdd)) if dd.size else None, "classes": classes}


def _crater_section(world, patch, catalog, visible_dd: float) -> dict[str, Any]:
    """Measurements, series, models and statistics of the craters centred in the patch."""
    lx, ly = patch.x_m[-1] - patch.x_m[0], patch.y_m[-1] - patch.y_m[0]
    area = float(lx * ly)
    cat_in = catalog.subset(count_in_patch(patch, catalog))
    meas = measure_craters(patch, cat_in)
    a_i = _measurable_area(meas, patch, SURROUNDINGS_RHO[1])
    vis = meas.valid & (a_i > 0) & (meas.depth_to_diameter >= visible_dd)
    models = _sfd_models(world)
    d_resolved = MIN_CELLS_ACROSS * patch.resolution_m
    d_complete = float(patch.lod.get("min_crater_diameter_m") or 0.0)
    stats = {"visible_dd_threshold": visible_dd, "min_cells_across": MIN_CELLS_ACROSS,
             "counts": {"catalog": len(catalog), "centred_in_patch": len(cat_in),
                        "measured_valid": int(meas.valid.sum()), "visible": int(vis.sum())},
             "density_per_km2": _density_rows(meas.diameter_m[vis], 1.0 / a_i[vis], cat_in.diameter_m, area,
                                              models, d_resolved, d_complete),
             "depth_to_diameter": _dd_classes(meas, cat_in.depth_m / cat_in.diameter_m, REPORT_DD_MIN_CELLS)}
    series = {f"visible (DEM d/D >= {visible_dd:g})": (meas.diameter_m[vis], a_i[vis]),
              "catalog, centred in patch": (cat_in.diameter_m, area)}
    return dict(stats=stats, series=series, models=models, meas=meas, catalog=cat_in)


def _roughness_section(world, patch, h: NDArray) -> dict[str, Any]:
    """Slopes at the preset baseline, deviogram and Hurst fit (lags the patch supports)."""
    relief, res = world.config.relief, patch.resolution_m
    base = float(relief.baseline_m)
    max_lag = (min(h.shape) - 1) // 2
    k = baseline_cells(res, base)
    s = slopes(h, res, base) if k < max(h.shape) else np.zeros(0)
    fit_cells = {int(round(base * 2**j / res)) for j in range(REPORT_FIT_OCTAVES)}
    fit_cells = np.array(sorted(c for c in fit_cells if 1 <= c <= max_lag), dtype=np.int64)
    cells = np.unique(np.concatenate([np.round(np.geomspace(1, max(max_lag, 1), 24)).astype(np.int64), fit_cells]))
    cells = cells[(cells >= 1) & (cells <= max_lag)]
    nu = deviogram(h, res, cells) if cells.size else np.zeros(0)
    fit = None
    if fit_cells.size >= 2:
        fit = hurst_fit(fit_cells * res, nu[np.searchsorted(cells, fit_cells)], reference_m=base)
    target_nu = math.tan(relief.median_slope_rad) / MEDIAN_ABS_GAUSSIAN * base
    stats = {
        "slopes": {"baseline_m": k * res, "baseline_cells": k, "n": int(s.size),
                   "median_deg": float(np.degrees(np.median(s))) if s.size else None,
                   "preset_median_deg": math.degrees(relief.median_slope_rad)},
        "hurst": {"fit_lags_m": (fit_cells * res).tolist(), "H": fit[0] if fit else None,
                  "nu_at_baseline_m": fit[1] if fit else None, "preset_H": relief.hurst_value,
                  "preset_nu_at_baseline_m": target_nu, "relief_enabled": bool(relief.enabled)},
        "deviogram": {"lags_m": (cells * res).tolist(), "nu_m": nu.tolist()},
    }
    return dict(stats=stats, slopes=s, fit=fit, target_nu=target_nu, base=base)


def _write_figures(out: Path, patch, cr: dict, rg: dict, sun_az: float, sun_el: float) -> None:
    stats = rg["stats"]
    figs = {
        "hillshade.png": plot_hillshade(patch.heights, patch.resolution_m, x_m=patch.x_m, y_m=patch.y_m,
                                        sun_azimuth_deg=sun_az, sun_elevation_deg=sun_el),
        "sfd_cumulative.png": plot_sfd_cumulative(cr["series"], models=cr["models"]),
        "r_plot.png": plot_r_plot(cr["series"], models=cr["models"]),
        "slopes.png": plot_slopes(rg["slopes"], baseline_m=stats["slopes"]["baseline_m"],
                                  reference_median_deg=stats["slopes"]["preset_median_deg"]),
        "deviogram.png": plot_deviogram(stats["deviogram"]["lags_m"], stats["deviogram"]["nu_m"],
                                        hurst=stats["hurst"]["preset_H"], nu_ref_m=rg["target_nu"],
                                        ref_lag_m=rg["base"], fit=rg["fit"]),
    }
    meas = cr["meas"]
    big = meas.valid & (meas.cells_across >= REPORT_DD_MIN_CELLS)
    figs["depth_to_diameter.png"] = plot_depth_to_diameter(
        meas.diameter_m[big], meas.depth_to_diameter[big],
        visible_dd=cr["stats"]["visible_dd_threshold"], title=f"DEM-measured, D >= {REPORT_DD_MIN_CELLS:g} cells")
    figs["crater_profile.png"] = _largest_profile(patch, cr["catalog"], meas, cr["stats"]["visible_dd_threshold"])
    for name, fig in figs.items():
        save_figure(fig, out / name)


def _largest_profile(patch, catalog, meas: CraterMeasurements, visible_dd: float):
    """Profile figure of the largest visible crater, else the largest validly measured one
    (an empty figure when there is none)."""
    idx = np.nonzero(meas.valid & (meas.depth_to_diameter >= visible_dd))[0]
    if idx.size == 0:
        idx = np.nonzero(meas.valid)[0]
    if idx.size == 0:
        return plot_radial_profile(np.zeros(0), np.zeros((0, 0)), title="no validly measured crater")
    i = int(idx[np.argmax(meas.diameter_m[idx])])
    rho, prof = radial_profile(patch, catalog, i)
    return plot_radial_profile(rho, prof, title=f"crater {int(meas.id[i])}: D = {meas.diameter_m[i]:.1f} m, "
                               f"d/D = {meas.depth_to_diameter[i]:.3f}")


def terrain_report(world, patch, catalog, out_dir: str | Path, *, sun_elevation_deg: float = 20.0,
                   sun_azimuth_deg: float = 315.0, visible_dd: float = 0.05) -> dict[str, Any]:
    """Measure a patch like a planetary scientist and write the figures and ``terrain_stats.json``.

    Writes (atomically) ``hillshade.png``, ``sfd_cumulative.png``, ``r_plot.png``,
    ``depth_to_diameter.png``, ``slopes.png``, ``deviogram.png``, ``crater_profile.png`` and
    ``terrain_stats.json`` (:data:`REPORT_FILES`).

    Craters: those centred in the patch (:func:`count_in_patch`) are measured
    (:func:`measure_craters`). *Visible* = validly measured, centred at least 3 a from every
    patch edge (the whole profile disc inside), and DEM d/D >= ``visible_dd``; each is counted
    over the patch shrunk by 3 a on every side, so the visible density is unbiased at every
    size. The second series is every catalog crater centred in the patch, over the patch area.
    Models: the world's production function for its surface age, Trask equilibrium and their
    minimum. Roughness on :func:`surface_heights` (curvature removed, no detrending): slopes at
    the relief preset's baseline (17 m), deviogram, and H fitted over lags baseline x 2^k,
    k = 0..4 (17-272 m), keeping lags up to half the patch's shorter side.

    Parameters
    ----------
    world : World
        Supplies ``world.sfd`` (None without craters) and ``world.config`` (relief preset).
    patch : HeightPatch
    catalog : CraterCatalog
        Usually ``world.patch_catalog(patch)``.
    out_dir : str or Path
        Created if missing.
    sun_elevation_deg, sun_azimuth_deg : float, optional
        Hillshade sun (azimuth from north towards east) [deg].
    visible_dd : float, optional
        d/D visibility threshold [-].

    Returns
    -------
    dict
        The contents of ``terrain_stats.json``: ``patch``, ``craters`` (``counts``,
        ``density_per_km2`` at D >= 10, 20, 50, 100 m: visible, catalog-centred and model
        values, None below 3 cells (visible) or the patch's smallest stamped crater
        (catalog), ``depth_to_diameter`` medians per Stopar size class for D >= 10 cells),
        ``slopes`` (median at the baseline [deg]), ``hurst`` (fitted H and nu(baseline) with
        the preset targets), ``deviogram`` (lags_m, nu_m) and ``files``.
    """
    sun_el = _finite_number("sun_elevation_deg", sun_elevation_deg)
    sun_az = _finite_number("sun_azimuth_deg", sun_azimuth_deg)
    visible_dd = _finite_number("visible_dd", visible_dd)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out}: cannot create directory ({e})") from None
    cr = _crater_section(world, patch, catalog, visible_dd)
    rg = _roughness_section(world, patch, surface_heights(patch))
    _write_figures(out, patch, cr, rg, sun_az, sun_el)
    ext = [float(patch.x_m[-1] - patch.x_m[0]), float(patch.y_m[-1] - patch.y_m[0])]
    stats = _jsonable({
        "patch": {"extent_m": ext, "resolution_m": patch.resolution_m, "shape": list(patch.shape),
                  "area_km2": ext[0] * ext[1] / 1e6, "origin_pf": patch.site.origin_pf},
        "craters": {k: v for k, v in cr["stats"].items() if k != "depth_to_diameter"},
        "depth_to_diameter": cr["stats"]["depth_to_diameter"],
        **rg["stats"],
        "files": [str(out / f) for f in REPORT_FILES],
    })
    text = json.dumps(stats, indent=2, allow_nan=False) + "\n"
    _write_atomic(out / "terrain_stats.json", lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    log.info("terrain report: %d files in %s", len(REPORT_FILES), out)
    return stats
