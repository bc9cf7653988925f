"""The procedural Moon: a deterministic function of planet-fixed position.

``World(terrain_config, seed)`` combines

* base relief (relief.Relief: octave fBm keyed on the world map) and an optional real DEM;
* a crater population (:mod:`.population`) sampled per world-map cell and diameter band from
  the surface's history (:mod:`.degradation`): visible and 'ghost' craters, with ages and
  degradation k t; resolved for overprinting (each crater excavated from the surface its
  older hosts left, obliterated inside younger hosts' cavities);
* boulders (boulders.py).

The height at a point is a function of its planet-fixed position and the resolution alone:
every patch node and every point query evaluates the same sequence (relief octaves from the
node's world-map position; craters in stamping order, oldest first, from the node's position
on the sphere; :mod:`.kernels`). Patches are grids in the site (ENU) frame at the patch
centre; heights include the sphere's curvature. Level of detail: a grid holds cell averages
(relief octaves weighted by the cell-average transfer, crater profiles widened by the cell's
second moment, dx / sqrt(12)); craters smaller than ``lod_min_cells`` cells are not stamped,
boulders below ``lod_min_cells`` cells are left out.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import ValidationError

from lunarsim.errors import ConfigError, InputError
from lunarsim.frames import MOON, Body, SiteFrame, latlon_to_pf, pf_to_latlon
from lunarsim.rng import generators_for, zigzag

from . import craters as morph
from . import kernels
from . import population as popm
from .catalog import CraterCatalog
from .config import TerrainConfig
from .degradation import CraterHistory, visibility_threshold
from .geo import SiteGridMap, WorldMap
from .patch import HeightPatch
from .population import BAND_OFFSET, CELL_DIAMETERS, CraterSet, Population
from .relief import Relief
from .sfd import CraterSFD

log = logging.getLogger(__name__)

BYTES_PER_NODE = 96  # map coordinates, sphere drop, relief, crater layer, heights, temporaries
TAIL_CELLS = 5e-3  # profile tails below 5e-3 cell are cut (per crater, same at every patch)
TILE_ROWS = 16
#: Hosts of hosts lie within twice the largest window of a band: population margin in 2^b.
HOST_MARGIN = 2.0 * popm.WINDOW_REACH
#: Calibrated relief amplitudes per (terrain config, seed, radius), shared by the worlds of a
#: process (a pure function of those).
_ROUGHNESS_CACHE: dict[tuple, tuple[dict, NDArray]] = {}


def _as_config(terrain_config: TerrainConfig | Mapping[str, Any] | None) -> TerrainConfig:
    if terrain_config is None:
        return TerrainConfig()
    if isinstance(terrain_config, TerrainConfig):
        return terrain_config
    if isinstance(terrain_config, Mapping):
        from lunarsim.config import format_validation_error

        try:
            return TerrainConfig.model_validate(dict(terrain_config))
        except ValidationError as e:
            raise ConfigError(format_validation_error(e, terrain_config, "terrain", TerrainConfig)) from None
    raise InputError(f"terrain_config = {type(terrain_config).__name__}: expected a TerrainConfig or a mapping")


def available_memory_bytes() -> int:
    """Physical memory available now (MemAvailable), else total RAM."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def _crest_heights(h: NDArray, x: NDArray, y: NDArray, res: float, c: NDArray, e1: NDArray,
                   e2: NDArray, a: NDArray, b: NDArray, n_az: int = 12) -> NDArray[np.float64]:
    """Mean height of the grid h (radial heights, nodes x, y) along ellipses (site centre c,
    axes e1, e2 of semi-axes a, b): NaN where the ellipse leaves the grid."""
    from scipy.ndimage import map_coordinates

    phi = 2 * np.pi * np.arange(n_az) / n_az
    px = c[:, 0, None] + a[:, None] * np.cos(phi) * e1[:, 0, None] + b[:, None] * np.sin(phi) * e2[:, 0, None]
    py = c[:, 1, None] + a[:, None] * np.cos(phi) * e1[:, 1, None] + b[:, None] * np.sin(phi) * e2[:, 1, None]
    fj, fi = (px - x[0]) / res, (py - y[0]) / res
    inside = ((fj >= 0) & (fj <= x.size - 1) & (fi >= 0) & (fi <= y.size - 1)).all(axis=1)
    out = np.full(c.shape[0], np.nan)
    if np.any(inside):
        v = map_coordinates(h, [fi[inside].ravel(), fj[inside].ravel()], order=1, mode="nearest")
        out[inside] = v.reshape(-1, n_az).mean(axis=1)
    return out


def _points(lat_rad: ArrayLike, lon_rad: ArrayLike, world_map):
    """Flattened float64 (lat, lon), unit vectors, map (X, Y) and the broadcast shape."""
    lat, lon = np.broadcast_arrays(np.asarray(lat_rad, dtype=np.float64), np.asarray(lon_rad, dtype=np.float64))
    shape = lat.shape
    lat, lon = lat.ravel(), lon.ravel()
    unit = latlon_to_pf(lat, lon, 0.0, radius_m=1.0)
    X, Y = world_map.xy_from_unit(unit)
    return lat, lon, unit, X, Y, shape


def _site_of(unit: NDArray, radius_m: float) -> SiteFrame:
    """The site frame at the mean direction of points (unit vectors)."""
    centre = unit.mean(axis=0)
    return SiteFrame.at_pf(centre / np.linalg.norm(centre) * radius_m)


class World:
    """The terrain as a function of planet-fixed position.

    Parameters
    ----------
    terrain_config : TerrainConfig or mapping, optional
        The ``terrain`` section (validated here when a mapping).
    seed : int
        Root scenario seed.
    body : Body, optional
        Reference sphere (default the Moon).
    """

    def __init__(self, terrain_config: TerrainConfig | Mapping[str, Any] | None = None, seed: int = 0,
                 *, body: Body = MOON):
        self.config = _as_config(terrain_config)
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= int(seed) < 2**63:
            raise InputError(f"seed = {seed!r}: expected an integer in [0, 2**63 - 1]")
        self.seed = int(seed)
        self.body = body
        self.radius_m = float(body.radius_m)
        cfg = self.config
        self.map = WorldMap(cfg.site_lat_rad, cfg.site_lon_rad, self.radius_m)
        self.relief = Relief(cfg.relief, self.seed)
        self.sfd = CraterSFD(cfg.craters) if cfg.craters.enabled else None
        self.history = CraterHistory(cfg.craters, self.sfd, body.surface_gravity_m_s2) if self.sfd else None
        self.dem = None
        if cfg.dem is not None:
            from .dem import Dem

            self.dem = Dem(cfg.dem, self.radius_m)
        self._cells: dict[tuple[int, int, int], Population] = {}
        self.roughness: dict | None = None
        self._relief_ready = not (cfg.relief.enabled and self.sfd is not None
                                  and cfg.relief.roughness_target == "total")

    def __getstate__(self) -> dict:
        """Pickle without the per-process caches (crater cells): a World travels to workers
        with its calibrated relief and rebuilds the rest on demand."""
        state = self.__dict__.copy()
        state["_cells"] = {}
        return state

    def _ready(self) -> None:
        """Calibrate the relief against the crater roughness before the first height."""
        if self._relief_ready:
            return
        self._relief_ready = True
        from .roughness import calibrate

        key = (self.config.model_dump_json(), self.seed, self.radius_m)
        got = _ROUGHNESS_CACHE.get(key)
        if got is None:
            got = (calibrate(self), self.relief.amplitudes.copy())
            if len(_ROUGHNESS_CACHE) > 64:
                _ROUGHNESS_CACHE.clear()
            _ROUGHNESS_CACHE[key] = got
        self.roughness, self.relief.amplitudes = got[0], got[1].copy()

    # ------------------------------------------------------------------ geometry helpers
    def _center(self, center: ArrayLike) -> tuple[float, float]:
        c = np.asarray(center, dtype=np.float64).ravel()
        if c.size == 2 and np.all(np.isfinite(c)):
            lat, lon = float(c[0]), float(c[1])
            if abs(lat) > np.pi / 2:
                raise InputError(f"center latitude = {lat!r} rad: expected within [-pi/2, pi/2]")
            return lat, lon
        if c.size == 3 and np.all(np.isfinite(c)) and np.linalg.norm(c) > 0:
            lat, lon, _ = pf_to_latlon(c, radius_m=self.radius_m)
            return float(lat), float(lon)
        raise InputError(f"center = {np.asarray(center).tolist()!r}: expected (lat_rad, lon_rad) or a planet-fixed point (3,)")

    def _bands(self, d_min: float) -> list[int]:
        c = self.config.craters
        lo = max(d_min, c.d_min_m)
        if lo >= c.d_max_m:
            return []
        return list(range(int(math.floor(math.log2(lo))), int(math.floor(math.log2(c.d_max_m))) + 1))

    # ------------------------------------------------------------------ population
    def _cell(self, b: int, i: int, j: int, rng: np.random.Generator | None = None) -> Population:
        """Craters of cell (i, j) of band b; ``rng``, when given, must be that cell's stream."""
        key = (b, i, j)
        got = self._cells.get(key)
        if got is not None:
            return got
        if rng is None:
            from lunarsim.rng import rng_for

            rng = rng_for(self.seed, "terrain.craters", b + BAND_OFFSET, zigzag(i), zigzag(j))
        pop = popm.sample_cell(self.history, self.map, b, i, j, rng, self.config.craters.max_axis_ratio)
        if len(self._cells) < 200_000:
            self._cells[key] = pop
        return pop

    @staticmethod
    def cell_span(box: tuple[float, float, float, float], b: int, margin_m: float = 0.0) -> tuple[range, range]:
        """The cells (i range, j range) of band b that :meth:`population` visits for the
        world-map box (xmin, xmax, ymin, ymax) [m] widened by ``margin_m`` [m]."""
        x0, x1, y0, y1 = box
        L = CELL_DIAMETERS * 2.0**b
        return (range(int(math.floor((x0 - margin_m) / L)), int(math.floor((x1 + margin_m) / L)) + 1),
                range(int(math.floor((y0 - margin_m) / L)), int(math.floor((y1 + margin_m) / L)) + 1))

    def population(self, box: tuple[float, float, float, float], d_min: float, d_max: float | None = None,
                   *, margin: float = HOST_MARGIN) -> Population:
        """Craters with d_min <= D (< d_max) centred within ``margin`` x 2^b (band b) of the
        world-map box (xmin, xmax, ymin, ymax) [m], sorted by id. The default margin holds
        every crater whose window reaches the box and all of their hosts."""
        if self.sfd is None:
            return Population.concat([])
        parts = []
        x0, x1, y0, y1 = box
        qmax = math.sqrt(self.config.craters.max_axis_ratio)
        top = self.config.craters.d_max_m if d_max is None else min(d_max, self.config.craters.d_max_m)
        for b in self._bands(d_min):
            if d_max is not None and 2.0**b >= d_max:
                break
            # no crater is twice the size of the top bands': they need no room for hosts
            m = (margin if 2.0 ** (b + 1) < top else min(margin, popm.WINDOW_REACH)) * 2.0**b * qmax
            ci, cj = self.cell_span(box, b, m)
            if len(ci) * len(cj) > 4_000_000:
                raise InputError(
                    f"region of {x1 - x0:.4g} x {y1 - y0:.4g} m needs {len(ci) * len(cj)} cells of "
                    f"craters >= {2.0**b:g} m; ask for a smaller region or a larger minimum diameter"
                )
            cells = [(i, j) for i in ci for j in cj]
            for c0 in range(0, len(cells), 1 << 16):
                chunk = cells[c0:c0 + (1 << 16)]
                todo = [ij for ij in chunk if (b, *ij) not in self._cells]
                # the streams of uncached cells in one vectorised batch (same streams as rng_for)
                gens = dict(zip(todo, generators_for(
                    self.seed, "terrain.craters",
                    np.array([(b + BAND_OFFSET, zigzag(i), zigzag(j)) for i, j in todo], dtype=np.int64).reshape(-1, 3),
                ), strict=True))
                parts.extend(self._cell(b, i, j, gens.get((i, j))) for i, j in chunk)
        pop = Population.concat(parts)
        keep = pop.d >= d_min
        if d_max is not None:
            keep &= pop.d < d_max
        pop = pop.take(keep)
        return pop.take(np.argsort(pop.id, kind="stable"))

    def make_population(self, lat_rad: ArrayLike, lon_rad: ArrayLike, diameter_m: ArrayLike, age_gyr: ArrayLike, *,
                        axis_ratio: ArrayLike = 1.0, angle_rad: ArrayLike = 0.0,
                        ids: ArrayLike | None = None) -> Population:
        """A population of given craters (centres, rim diameters [m], clock ages [Gyr],
        ellipse axis ratio a/b >= 1 and major-axis angle from east toward north) for
        :meth:`patch`; ids default to 0..n-1."""
        lat, lon, d, age = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (lat_rad, lon_rad, diameter_m, age_gyr))
        lat, lon, d, age, q, ang = np.broadcast_arrays(lat, lon, d, age, np.asarray(axis_ratio, dtype=np.float64),
                                                       np.asarray(angle_rad, dtype=np.float64))
        if not (np.all(np.isfinite(d)) and np.all(d > 0)):
            raise InputError(f"diameter_m = {d[~(np.isfinite(d) & (d > 0))][:3].tolist()}: expected finite diameters > 0 m")
        if np.any(q < 1) or not np.all(np.isfinite(age)) or np.any(age < 0):
            raise InputError("make_population: expected axis_ratio >= 1 and finite ages >= 0 Gyr")
        X, Y = self.map.xy_from_unit(latlon_to_pf(lat, lon, 0.0, radius_m=1.0))
        tau = self.sfd.rate_age_gyr(age) if self.sfd is not None else age
        idv = np.arange(d.size, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64)
        return Population(id=idv, X=X, Y=Y, d=d.copy(), q=q.copy(), angle=ang.copy(), age_gyr=age.copy(),
                          tau_gyr=np.asarray(tau, dtype=np.float64))

    def resolve(self, pop: Population) -> CraterSet:
        """Overprinting, degradation and analytic morphometry of a population (:func:`population.resolve`)."""
        return popm.resolve(pop, self.history, self.map, self.radius_m)

    def _dem_res(self) -> float | None:
        return None if self.dem is None else self.dem.resolution_m

    def _d_max_stamped(self) -> float | None:
        """Craters at or above this size are taken to be in the DEM already (4 DEM pixels)."""
        return None if self.dem is None else 4.0 * self.dem.resolution_m

    # ------------------------------------------------------------------ catalog
    def _catalog_rows(self, cs: CraterSet, sel: NDArray, *, depth: NDArray, rim: NDArray, crest: NDArray,
                      visible: NDArray, rim_plane_m: NDArray | None = None) -> CraterCatalog:
        """Catalog rows; the rim-plane height is ``rim_plane_m`` where finite (measured on a
        patch), else relief (at D / 8) + DEM + reference level + lift + rim height."""
        pop = cs.pop.take(sel)
        unit = cs.unit[sel]
        lat = np.arcsin(np.clip(unit[:, 2], -1, 1))
        lon = np.arctan2(unit[:, 1], unit[:, 0])
        h = np.full(sel.size, np.nan) if rim_plane_m is None else np.array(rim_plane_m, dtype=np.float64)
        todo = np.nonzero(~np.isfinite(h))[0]
        if todo.size:
            base = self.relief.at_points(pop.X[todo], pop.Y[todo], pop.d[todo] / 8, self._dem_res())
            if self.dem is not None:
                base = base + self.dem.at(lat[todo], lon[todo])
            h[todo] = base + cs.cref[sel][todo] + cs.lift[sel][todo] + rim[todo]
        center = unit * (self.radius_m + h)[:, None]
        return CraterCatalog(id=pop.id, lat_rad=lat, lon_rad=lon, center_pf=center, diameter_m=pop.d,
                             depth_m=depth, rim_height_m=rim, age_gyr=pop.age_gyr, degradation=cs.kt[sel],
                             a_m=cs.a[sel], b_m=cs.b[sel], angle_rad=pop.angle,
                             crest_diameter_m=pop.d * crest, visible=visible)

    def catalog(self, center: ArrayLike | None = None, radius_m: float | None = None, *,
                min_diameter_m: float | None = None, visible_only: bool = True) -> CraterCatalog:
        """Catalog of the craters within ``radius_m`` of ``center`` with D >= min_diameter_m.

        ``center`` is (lat_rad, lon_rad) or a planet-fixed point; default the world site.
        ``visible_only`` (default): only the recognisable craters (the on-board database a
        mission would build); False adds the ghost and obliterated ones. Depth, rim height
        and visibility are those of the analytic (level-of-detail free) profiles. The
        catalog does not depend on which patches were built.
        """
        if self.sfd is None:
            return CraterCatalog.empty()
        self._ready()
        dmin = self.config.craters.d_min_m if min_diameter_m is None else float(min_diameter_m)
        if not dmin > 0:
            raise InputError(f"min_diameter_m = {min_diameter_m!r}: expected > 0")
        if radius_m is None or not radius_m > 0:
            raise InputError(f"radius_m = {radius_m!r}: expected a search radius > 0 m")
        lat, lon = self._center(center if center is not None else (self.config.site_lat_rad, self.config.site_lon_rad))
        c_pf = latlon_to_pf(lat, lon, 0.0, radius_m=self.radius_m)
        ang = np.linspace(0, 2 * np.pi, 33)
        site = SiteFrame.at_latlon(lat, lon, body=self.body)
        ring = site.to_pf(np.stack([radius_m * np.cos(ang), radius_m * np.sin(ang), np.zeros_like(ang)], -1))
        X, Y = self.map.xy_from_unit(np.concatenate([ring, c_pf[None]]) / self.radius_m)
        pad = 0.01 * radius_m
        pop = self.population((X.min() - pad, X.max() + pad, Y.min() - pad, Y.max() + pad), dmin, self._d_max_stamped())
        cs = self.resolve(pop)
        inside = np.nonzero((pop.d >= dmin) & (cs.visible | (not visible_only)))[0]
        cat = self._catalog_rows(cs, inside, depth=cs.depth[inside], rim=cs.rim[inside],
                                 crest=cs.crest_rho[inside], visible=cs.visible[inside])
        return cat.query(center_pf=c_pf, radius_m=radius_m)

    # ------------------------------------------------------------------ patches
    def estimate_patch_bytes(self, extent_m: float, resolution_m: float) -> int:
        """Working memory [bytes] of :meth:`patch` for a square patch."""
        n = int(round(extent_m / resolution_m)) + 1
        return n * n * BYTES_PER_NODE + (256 << 20)

    def _check_patch_args(self, extent_m, resolution_m) -> tuple[float, float, int, int]:
        try:
            res = float(resolution_m)
        except (TypeError, ValueError):
            raise InputError(f"resolution_m = {resolution_m!r}: expected a number > 0 m") from None
        if not (math.isfinite(res) and res > 0):
            raise InputError(f"resolution_m = {resolution_m!r}: expected a finite number > 0 m")
        ext = np.asarray(extent_m, dtype=np.float64).ravel()
        if ext.size == 1:
            ext = np.repeat(ext, 2)
        if ext.size != 2 or not np.all(np.isfinite(ext)) or np.any(ext <= 0):
            raise InputError(f"extent_m = {extent_m!r}: expected a size > 0 m, or (east, north) sizes")
        nx, ny = (int(round(e / res)) + 1 for e in ext)
        if ext.max() > 0.5 * np.pi * self.radius_m:
            raise InputError(f"extent_m = {extent_m!r}: a site-frame patch must be smaller than a quarter circumference "
                             f"({0.5 * np.pi * self.radius_m:.4g} m)")
        need = nx * ny * BYTES_PER_NODE + (256 << 20)
        limit_gb = self.config.max_patch_memory_gb
        limit = int(limit_gb * 2**30) if limit_gb is not None else int(0.8 * available_memory_bytes())
        if need > limit:
            raise InputError(
                f"patch of {nx} x {ny} nodes (extent {ext.tolist()} m at {res:g} m) needs about "
                f"{need / 2**30:.3g} GiB; the limit is {limit / 2**30:.3g} GiB "
                "(terrain.max_patch_memory_gb or 80 % of available RAM): use a coarser resolution or a smaller extent"
            )
        return float(ext[0]), float(ext[1]), nx, ny

    def patch(self, center: ArrayLike, extent_m: float | tuple[float, float], resolution_m: float, *,
              population: Population | None = None, offset_m: tuple[float, float] | None = None) -> HeightPatch:
        """Heights on a regular grid of the site frame at ``center``.

        Parameters
        ----------
        center : (2,) (lat_rad, lon_rad) or (3,) planet-fixed point [m]
            Patch centre; the site origin is on the reference sphere below it.
        extent_m : float or (2,)
            Side length(s) (east, north) [m]; nodes = round(extent / resolution) + 1.
        resolution_m : float
            Node spacing [m], > 0.
        population : Population, optional
            Craters to stamp instead of the world's own (e.g. a user's list from
            :meth:`make_population`); resolved (overprinting, degradation) the same way.
        offset_m : (2,) float, optional
            Centre of the grid (east, north) [m] in the site frame at ``center`` (default: its
            origin): the nodes are ``offset + (i - (n - 1) / 2) resolution_m``, so grids of
            one site frame on one lattice share their nodes (the windows of a clipmap).
        """
        self._ready()
        return self._build_patch(center, extent_m, resolution_m, population=population, offset_m=offset_m)

    def crater_patch(self, center: ArrayLike, extent_m: float | tuple[float, float], resolution_m: float) -> HeightPatch:
        """:meth:`patch` of the crater layer alone (no relief, DEM or boulders)."""
        return self._build_patch(center, extent_m, resolution_m, relief=False)

    def patches(self, center: ArrayLike, levels: list[tuple[float | tuple[float, float], float,
                                                           tuple[float, float] | None]]) -> list[HeightPatch]:
        """:meth:`patch` of several grids of one site frame (``levels``: (extent_m,
        resolution_m, offset_m) each, e.g. a clipmap's), their craters resolved once: the
        union of the populations each grid stamps (sorted by id: a function of the grids
        alone, whatever was asked before or on which worker) is resolved as one set and each
        grid stamps its own craters from it. Heights equal the grids' own :meth:`patch` to
        float rounding (a crater's overprinting is a property of the crater; only the frame
        its arithmetic is done in differs)."""
        self._ready()
        grids = [self._grid(center, ext, res, off) for ext, res, off in levels]
        if self.sfd is None:
            return [self._build_patch(center, ext, res, offset_m=off) for ext, res, off in levels]
        pops = []
        for (site, x, y), (_, res, _) in zip(grids, levels, strict=True):
            M = site.pf_from_site.as_matrix()
            box = self._patch_box(lambda xs, ys, M=M, site=site: self.map.xy_from_site_grid(site.origin_pf, M, xs, ys),
                                  x, y)
            d_lod = max(self.config.craters.lod_min_cells * float(res), self.config.craters.d_min_m)
            pops.append(self._lod_population(self.population(box, d_lod, self._d_max_stamped()), float(res)))
        union = Population.concat(pops)
        ids, first = np.unique(union.id, return_index=True)
        union = union.take(first)
        cs = self.resolve(union) if len(union) else None
        return [self._build_patch(center, ext, res, offset_m=off,
                                  resolved=None if cs is None else cs.take(np.searchsorted(ids, pop.id)))
                for (ext, res, off), pop in zip(levels, pops, strict=True)]

    def _grid(self, center, extent_m, resolution_m, offset_m=None) -> tuple[SiteFrame, NDArray, NDArray]:
        """Site frame and node coordinates (x east, y north [m]) of a patch's grid."""
        _, _, nx, ny = self._check_patch_args(extent_m, resolution_m)
        res = float(resolution_m)
        lat, lon = self._center(center)
        site = SiteFrame.at_latlon(lat, lon, body=self.body)
        x = (np.arange(nx) - (nx - 1) / 2) * res
        y = (np.arange(ny) - (ny - 1) / 2) * res
        if offset_m is not None:
            off = np.asarray(offset_m, dtype=np.float64).reshape(-1)
            if off.size != 2 or not np.all(np.isfinite(off)) or np.abs(off).max() > 0.25 * np.pi * self.radius_m:
                raise InputError(f"offset_m = {offset_m!r}: expected finite (east, north) metres within an "
                                 f"eighth of a circumference ({0.25 * np.pi * self.radius_m:.4g} m)")
            x, y = x + off[0], y + off[1]
        return site, x, y

    def _build_patch(self, center, extent_m, resolution_m, *, relief: bool = True,
                     population: Population | None = None, offset_m=None,
                     resolved: CraterSet | None = None) -> HeightPatch:
        """The patch (``relief=False``: the crater layer alone, without a catalog);
        ``resolved``: the craters it stamps, already resolved (:meth:`patches`)."""
        res = float(resolution_m)
        site, x, y = self._grid(center, extent_m, resolution_m, offset_m)
        ny, nx = y.size, x.size
        xy_of = SiteGridMap(self.map, site.origin_pf, site.pf_from_site.as_matrix())
        h = self.relief.on_grid(xy_of, x, y, res, self._dem_res()) if relief else np.zeros((ny, nx))
        if self.dem is not None and relief:
            h += self._dem_on_grid(site, x, y)
        R = self.radius_m
        zs = np.sqrt(np.maximum(R * R - x[None, :] ** 2 - y[:, None] ** 2, 0.0)) - R
        ids, ncr, cat, albedo = np.zeros(0, np.int64), 0, CraterCatalog.empty(), None
        d_lod = max(self.config.craters.lod_min_cells * res, self.config.craters.d_min_m)
        if self.sfd is not None:
            ids, cat, albedo = self._stamp_patch(h, zs, site, x, y, res, d_lod, catalog=relief, population=population,
                                                 resolved=resolved)
            ncr = ids.size
        nb = 0
        if self.config.boulders.enabled and relief:
            from .boulders import add_boulders

            nb = add_boulders(self, h, site, x, y, res, xy_of)
        r2 = x[None, :] ** 2 + y[:, None] ** 2
        h += R
        np.square(h, out=h)
        h -= r2
        np.sqrt(h, out=h)
        h -= R
        lod = dict(min_crater_diameter_m=d_lod if self.sfd is not None else None,
                   min_relief_wavelength_m=res, smoothing_sigma_m=morph.cell_sigma(res),
                   min_boulder_diameter_m=self.config.boulders.lod_min_cells * res, craters=ncr, boulders=nb)
        return HeightPatch(heights=h.astype(np.float32), x_m=x, y_m=y, resolution_m=res, site=site,
                           crater_ids=ids, lod=lod, catalog=cat, albedo=albedo)

    def _dem_on_grid(self, site, x, y):
        R = self.radius_m
        xx, yy = x[None, :], y[:, None]
        z = np.sqrt(np.maximum(R * R - xx**2 - yy**2, 0)) - R
        M = site.pf_from_site.as_matrix()
        p = [site.origin_pf[k] + xx * M[k, 0] + yy * M[k, 1] + z * M[k, 2] for k in range(3)]
        lat = np.arctan2(p[2], np.hypot(p[0], p[1]))
        lon = np.arctan2(p[1], p[0])
        return self.dem.at(lat, lon)

    def _patch_box(self, xy_of, x, y):
        edge_x = np.concatenate([x[:: max(1, x.size // 64)], x[-1:]])
        edge_y = np.concatenate([y[:: max(1, y.size // 64)], y[-1:]])
        X1, Y1 = xy_of(edge_x, y[[0, -1]])
        X2, Y2 = xy_of(x[[0, -1]], edge_y)
        Xs, Ys = np.concatenate([X1.ravel(), X2.ravel()]), np.concatenate([Y1.ravel(), Y2.ravel()])
        return Xs.min(), Xs.max(), Ys.min(), Ys.max()

    def patch_catalog(self, patch: HeightPatch) -> CraterCatalog:
        """Catalog entries of the craters stamped in ``patch``, their depth, rim height,
        rim-crest diameter and visibility measured on the profiles as stamped at the patch's
        level of detail (what its DEM shows)."""
        cat = getattr(patch, "catalog", None)
        if cat is not None:
            return cat
        return CraterCatalog.empty()

    def _lod_population(self, pop: Population, res: float) -> Population:
        """The craters a grid of cell ``res`` may stamp: at least lod_min_cells cells, and
        ghost_lod_min_cells unless still recognisable (the analytic depth; obliteration is
        decided later). Small ghosts are no host of a stamped crater (a host is at least twice
        its guest's size), so they can be left out before the population is resolved."""
        c = self.config.craters
        keep = pop.d >= c.lod_min_cells * res
        small = np.nonzero(keep & (pop.d < c.ghost_lod_min_cells * res))[0]
        if small.size:
            mo = morph.Morphology(pop.d[small], self.history.g)
            s = morph.total_width(self.history.kt_m2(pop.d[small], pop.tau_gyr[small]), pop.d[small] / 2)
            depth = mo.measured(s)[0]
            thr = visibility_threshold(c.visible_depth_to_diameter, mo.depth_fresh / pop.d[small])
            keep[small[depth < thr * pop.d[small]]] = False
        return pop.take(np.nonzero(keep)[0])

    def _stamped(self, cs: CraterSet, res: float) -> NDArray[np.bool_]:
        """Which craters of a resolved population a grid of cell ``res`` stamps: at least
        lod_min_cells cells, and ghost_lod_min_cells if no longer recognisable."""
        c = self.config.craters
        return (cs.pop.d >= c.lod_min_cells * res) & (cs.visible | (cs.pop.d >= c.ghost_lod_min_cells * res))

    def _lod_params(self, cs: CraterSet, sel: NDArray, site: SiteFrame, res: float, coefficients=None):
        """Kernel parameters at a grid resolution, in stamping order."""
        sel = sel[self._stamped(cs, res)[sel]]
        sel = sel[np.argsort(cs.rank[sel], kind="stable")]
        P, I, rows = popm.kernel_params(cs, sel, site, self.radius_m, res_m=res, tail_m=TAIL_CELLS * res,
                                        coefficients=coefficients)
        return sel, P, I, rows

    def _stamp_patch(self, h, zs, site, x, y, res, d_lod, *, catalog: bool = True, population=None,
                     resolved: CraterSet | None = None):
        """Stamp the craters into h; returns (sorted ids, patch catalog, maturity albedo or None)."""
        M = site.pf_from_site.as_matrix()

        def xy_of(xs, ys):
            return self.map.xy_from_site_grid(site.origin_pf, M, xs, ys)

        if resolved is not None:
            cs = resolved
        else:
            if population is None:
                pop = self.population(self._patch_box(xy_of, x, y), d_lod, self._d_max_stamped())
            else:
                pop = population.take(np.nonzero(population.d >= d_lod)[0])
            pop = self._lod_population(pop, res)
            cs = self.resolve(pop) if len(pop) else None
        if cs is None or len(cs) == 0:
            return np.zeros(0, np.int64), CraterCatalog.empty(), None
        coef = popm.ellipse_coefficients(cs, np.arange(len(cs)), site, self.radius_m)
        c = coef[2]
        reach = cs.a * morph.WINDOW_MAX * 1.01 + 2 * res
        near = np.nonzero((c[:, 0] + reach >= x[0]) & (c[:, 0] - reach <= x[-1]) & (c[:, 1] + reach >= y[0])
                          & (c[:, 1] - reach <= y[-1]))[0]
        sel, P, I, rows = self._lod_params(cs, near, site, res, coefficients=coef)
        hw = P[:, kernels.C_HW]
        cx, cy = P[:, kernels.C_CX], P[:, kernels.C_CY]
        inside = (cx + hw >= x[0]) & (cx - hw <= x[-1]) & (cy + hw >= y[0]) & (cy - hw <= y[-1])
        sel, P, I = sel[inside], np.ascontiguousarray(P[inside]), np.ascontiguousarray(I[inside])
        layer = np.zeros(h.shape)
        prof = popm.profile_rows(P, I, rows, res)
        ptr, idx = kernels.tile_lists(P, float(y[0]), res, h.shape[0], TILE_ROWS)
        kernels.stamp_grid(layer, zs, float(x[0]), float(y[0]), res, P, I, morph.basis_tables(), rows, prof, ptr,
                           idx, TILE_ROWS)
        h += layer
        del layer
        log.debug("stamped %d craters (D >= %.3g m)", sel.size, d_lod)
        if not catalog:
            return np.sort(cs.pop.id[sel]), CraterCatalog.empty(), None
        cat = self._lod_catalog(cs, sel, res, h, site, x, y, coef)
        order = np.argsort(cat.id, kind="stable")
        from .maturity import albedo_on_grid

        # every crater of the population whose halo or rays may reach the patch (not only the
        # stamped ones: brightening reaches further than relief)
        every = np.nonzero(cs.pop.d >= d_lod)[0]
        albedo = (albedo_on_grid(self, cs, every, site, x, y, zs, res, coefficients=coef)
                  if self.config.maturity.enabled else None)
        return np.asarray(cat.id)[order], cat.subset(order), albedo

    def _lod_catalog(self, cs: CraterSet, sel: NDArray, res: float, h: NDArray, site: SiteFrame, x: NDArray,
                     y: NDArray, coefficients) -> CraterCatalog:
        """Catalog rows of craters ``sel`` with depth/rim/crest/visibility as stamped at ``res``;
        the rim plane at the mean height of the patch along the rim crest where it is inside."""
        sub = popm._sub_morph(cs.morph, sel)
        s = morph.total_width(cs.kt[sel], cs.pop.d[sel] / 2, morph.cell_sigma(res))
        depth, rim, crest = sub.measured(s)
        thr = visibility_threshold(self.config.craters.visible_depth_to_diameter, sub.depth_fresh / sub.d)
        visible = (depth >= thr * sub.d) & ~cs.obliterated[sel]
        # the rim plane measured on the patch for craters of at least 4 cells, else analytic
        plane = np.full(sel.size, np.nan)
        wide = np.nonzero(cs.pop.d[sel] >= 4 * res)[0]
        ws = sel[wide]
        plane[wide] = _crest_heights(h, x, y, res, coefficients[2][ws], site.vector_from_pf(cs.e_major[ws]),
                                     site.vector_from_pf(cs.e_minor[ws]), cs.a[ws] * crest[wide], cs.b[ws] * crest[wide])
        return self._catalog_rows(cs, sel, depth=depth, rim=rim, crest=crest, visible=visible, rim_plane_m=plane)

    # ------------------------------------------------------------------ points
    def height_at(self, lat_rad: ArrayLike, lon_rad: ArrayLike, resolution_m: float) -> NDArray[np.float64]:
        """Heights above the reference sphere [m] at points, band-limited at ``resolution_m``.

        The same function as :meth:`patch` at that resolution (relief, DEM, craters with
        D >= lod_min_cells x resolution, stamped oldest first); boulders are not included.
        """
        res = self._point_resolution(resolution_m)
        lat, lon, unit, X, Y, shape = _points(lat_rad, lon_rad, self.map)
        out = self._base_at(lat, lon, X, Y, res)
        if self.sfd is not None and lat.size:
            out = out + self._craters_at(unit, X, Y, res)
        return out.reshape(shape)

    def height_sampler(self, lat_rad: ArrayLike, lon_rad: ArrayLike, resolution_m: float, *,
                       margin_m: float = 0.0) -> Callable[[ArrayLike, ArrayLike], NDArray[np.float64]]:
        """:meth:`height_at` for many calls near the same ground: the craters of the region
        around the points (lat_rad, lon_rad) plus ``margin_m`` (at least 5 % of its extent)
        are resolved once. The returned ``f(lat, lon)`` gives the same heights as
        ``height_at(lat, lon, resolution_m)``; points outside the region fall back to it.
        """
        res = self._point_resolution(resolution_m)
        lat, _, unit, X, Y, _ = _points(lat_rad, lon_rad, self.map)
        region = None
        if self.sfd is not None and lat.size:
            xy = popm.site_coords(_site_of(unit, self.radius_m), unit, self.radius_m)[:, :2]
            pad = max(float(margin_m), 0.05 * float(np.max(xy.max(axis=0) - xy.min(axis=0))), 4.0 * res)
            region = self._crater_region(unit, X, Y, res, pad)
        if region is None:
            return lambda la, lo: self.height_at(la, lo, res)
        site, grid, stamp = region
        x0, y0, g, ncx, ncy = grid
        up = site.pf_from_site.apply([0.0, 0.0, 1.0])

        def at(lat_q: ArrayLike, lon_q: ArrayLike) -> NDArray[np.float64]:
            la, lo, u, Xq, Yq, shape = _points(lat_q, lon_q, self.map)
            out = self._base_at(la, lo, Xq, Yq, res)
            pts = popm.site_coords(site, u, self.radius_m)
            inside = ((pts[:, 0] >= x0) & (pts[:, 0] < x0 + ncx * g) & (pts[:, 1] >= y0) & (pts[:, 1] < y0 + ncy * g)
                      & (u @ up > 0))
            if inside.any():
                out[inside] += stamp(pts[inside])
            if (~inside).any():
                out[~inside] += self._craters_at(u[~inside], Xq[~inside], Yq[~inside], res)
            return out.reshape(shape)

        return at

    def _point_resolution(self, resolution_m: float) -> float:
        res = float(resolution_m)
        if not (math.isfinite(res) and res > 0):
            raise InputError(f"resolution_m = {resolution_m!r}: expected a finite number > 0 m")
        self._ready()
        return res

    def _base_at(self, lat: NDArray, lon: NDArray, X: NDArray, Y: NDArray, res: float) -> NDArray[np.float64]:
        """Relief (+ DEM) at points, without the stamped craters."""
        out = self.relief.at_points(X, Y, res, self._dem_res())
        return out + self.dem.at(lat, lon) if self.dem is not None else out

    def _crater_region(self, unit: NDArray, X: NDArray, Y: NDArray, res: float, pad_m: float = 0.0):
        """The craters a grid of cell ``res`` stamps around points (unit vectors, map X, Y),
        resolved once: (site, cell grid over the points' site box widened by ``pad_m``,
        stamp(points_site) -> crater heights), or None without craters. The map box is
        widened by twice the pad (the map is locally isometric to well within 5 %)."""
        d_lod = max(self.config.craters.lod_min_cells * res, self.config.craters.d_min_m)
        box = (X.min() - 2 * pad_m, X.max() + 2 * pad_m, Y.min() - 2 * pad_m, Y.max() + 2 * pad_m)
        pop = self._lod_population(self.population(box, d_lod, self._d_max_stamped()), res)
        if len(pop) == 0:
            return None
        cs = self.resolve(pop)
        site = _site_of(unit, self.radius_m)
        _, P, I, rows = self._lod_params(cs, np.arange(len(pop)), site, res)
        xy = popm.site_coords(site, unit, self.radius_m)[:, :2]
        grid = popm._grid_for(np.stack([xy.min(axis=0) - pad_m, xy.max(axis=0) + pad_m]), max(res, 1e-3))
        ptr, idx = kernels.cell_lists(P, *grid)
        tables = morph.basis_tables()

        def stamp(pts: NDArray) -> NDArray[np.float64]:
            cells = popm.point_cells(pts[:, :2], grid)
            return kernels.stamp_points(pts[:, 0], pts[:, 1], pts[:, 2], cells, P, I, tables, rows, ptr, idx)

        return site, grid, stamp

    def _craters_at(self, unit: NDArray, X: NDArray, Y: NDArray, res: float) -> NDArray[np.float64]:
        region = self._crater_region(unit, X, Y, res)
        if region is None:
            return np.zeros(X.size)
        site, _, stamp = region
        return stamp(popm.site_coords(site, unit, self.radius_m))
