"""Fractional Brownian base relief as a function of planet-fixed position.

The relief is a sum of octaves z = sum_o A_o f_o, lattice spacing L_o = outer_scale 2^-o,
amplitude A_o = A_0 (L_o / outer_scale)^H. Each f_o is cubic B-spline value noise: B-spline
coefficients N(0, 1/beta7(0)^2) on a lattice in world-map coordinates (geo.WorldMap), rotated and
shifted per octave. Lattice values come in 64 x 64 tiles, each drawn from
``rng_for(seed, "terrain.relief", 1, octave, zigzag(tile_i), zigzag(tile_j))``, so the relief is
keyed by absolute position and never by patch. Its structure function is known in closed form,

    nu^2(dx) = sum_o A_o^2 2 (1 - rho(dx / L_o)),  rho(t) = <beta7(t cos phi) beta7(t sin phi)>_phi / beta7(0)^2,

(the top octave carries the dx^2 share of the octaves above the outer scale), which fixes A_0 so that the RMS slope nu(baseline)/baseline equals the configured value
(median |slope| = 0.6745 RMS slope for Gaussian increments); the octave sum makes nu ~ dx^H.

The amplitudes above are the preset's relief on its own (``roughness_target = relief``); by
default :mod:`lunarsim.terrain.roughness` replaces them with the ones that complete the
crater population's roughness to the preset's.

Level of detail: a grid of cell size dx holds the cell average of the relief. Each octave is
weighted by the RMS transfer of that average, w(dx / L_o) = sqrt(<|box|^2>) over the octave's
spectrum (:func:`cell_average_weight`; 0.97 at L = 2 dx, 0.90 at L = dx); the octaves finer
than the cell are not evaluated and their cell-averaged variance is folded into the finest
evaluated one. Points are evaluated exactly from their world-map position
(:func:`lunarsim.terrain.kernels.relief_points`); on patch grids the long octaves are sampled
at >= 16 points per lattice spacing and interpolated (:meth:`Relief.on_grid`, < 0.1 mm), so
a planet-fixed point gets the same height from any patch or point query of the same
resolution.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.interpolate import BSpline

from lunarsim.rng import generators_for, rng_for, zigzag

from . import kernels
from .config import ReliefConfig

#: Beyond this many lattice cells (and 64 per point) octave() evaluates points sparsely.
SPARSE_LATTICE_CELLS = 4_000_000
TILE = 64


@functools.lru_cache(maxsize=1)
def _beta7() -> BSpline:
    return BSpline.basis_element(np.arange(9, dtype=float) - 4.0, extrapolate=False)


def _b7(t: NDArray) -> NDArray:
    return np.nan_to_num(_beta7()(t))


def rho_bar(t: NDArray) -> NDArray:
    """Azimuthally averaged autocorrelation of unit 2-D cubic B-spline noise at lag t (lattice units)."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    phi = (np.arange(64) + 0.5) * (np.pi / 2 / 64)
    v = _b7(t[:, None] * np.cos(phi)) * _b7(t[:, None] * np.sin(phi))
    return v.mean(axis=1) / _b7(np.zeros(1))[0] ** 2


@functools.lru_cache(maxsize=1)
def _transfer_table() -> tuple[NDArray, NDArray]:
    """(r = dx / L, w(r)) of :func:`cell_average_weight` on a log grid."""
    # spectrum of unit B-spline noise on the lattice: sinc^8 per axis (cubic B-spline FT ^2),
    # on [-2 pi, 2 pi]^2 (the rest holds < 1e-5 of the variance)
    def sinc(x):
        x = np.pi * x
        return np.sin(x) / np.where(x == 0, 1.0, x) + (x == 0)

    k = np.linspace(-1.0, 1.0, 65)
    ku, kv = np.meshgrid(k, k, indexing="ij")
    spec = (sinc(ku) * sinc(kv)) ** 8
    r = np.concatenate([[0.0], np.geomspace(1e-3, 8.0, 64)])
    phis = (np.arange(4) + 0.5) * (np.pi / 2 / 4)
    w2 = np.zeros(r.size)
    for ph in phis:  # box axes at angle ph to the lattice, averaged
        kx = (ku * np.cos(ph) - kv * np.sin(ph)).ravel()
        ky = (ku * np.sin(ph) + kv * np.cos(ph)).ravel()
        t = (sinc(np.outer(r, kx)) * sinc(np.outer(r, ky))) ** 2
        w2 += t @ spec.ravel()
    return r, np.sqrt(w2 / phis.size / spec.sum())


def cell_average_weight(wavelength_m: NDArray, res_m: float | NDArray) -> NDArray:
    """RMS transfer of a cell average of size res for an octave of lattice spacing L (0 where
    it is below 0.05: the octave is dropped)."""
    r, w = _transfer_table()
    x = np.asarray(res_m, dtype=np.float64) / np.asarray(wavelength_m, dtype=np.float64)
    out = np.interp(x, r, w)
    return np.where(out < MIN_WEIGHT, 0.0, out)


#: Octaves whose cell-average weight is below this are dropped.
MIN_WEIGHT = 0.05


class Relief:
    """Octave fBm relief on the world map.

    Parameters
    ----------
    cfg : ReliefConfig
    seed : int
        Root scenario seed.
    """

    def __init__(self, cfg: ReliefConfig, seed: int):
        self.cfg = cfg
        self.seed = int(seed)
        self.hurst = cfg.hurst_value
        n_oct = int(math.floor(math.log2(cfg.outer_scale_m / cfg.min_scale_m))) + 1
        self.wavelengths = cfg.outer_scale_m * 2.0 ** -np.arange(n_oct)
        self.theta = np.empty(n_oct)
        self.shift = np.empty((n_oct, 2))
        for o in range(n_oct):
            r = rng_for(self.seed, "terrain.relief", 0, o)
            self.theta[o] = r.uniform(0, 2 * np.pi)
            self.shift[o] = r.uniform(0, 1, 2)
        rel = (self.wavelengths / cfg.outer_scale_m) ** self.hurst
        # Octaves above the outer scale would add a smooth (dx^2) term that converges slowly for
        # H near 1; fold it into the top octave (amplitude^2 x 1/(1 - 2^(2H-2))) so that
        # nu ~ dx^H holds up to ~outer_scale/4 instead of rolling off far below it.
        rel[0] = rel[0] / math.sqrt(1.0 - 2.0 ** (2 * self.hurst - 2))
        target = cfg.rms_slope * cfg.baseline_m
        nu1 = np.sqrt(np.sum(rel**2 * 2 * (1 - rho_bar(cfg.baseline_m / self.wavelengths))))
        self.amplitudes = rel * (target / nu1) if cfg.enabled else rel * 0.0
        self.coef_sigma = 1.0 / _b7(np.zeros(1))[0]
        self._tiles: dict[tuple[int, int, int], NDArray] = {}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_tiles"] = {}  # a per-process cache of lattice tiles
        return state

    # ------------------------------------------------------------------ theory
    def deviogram(self, lag_m: NDArray, res_m: float | None = None, dem_res_m: float | None = None) -> NDArray:
        """Expected deviogram nu(lag) [m] of the relief sampled at ``res_m`` (None: all octaves)."""
        lag = np.atleast_1d(np.asarray(lag_m, dtype=np.float64))
        w = self.weights(res_m, dem_res_m)
        terms = (w * self.amplitudes) ** 2 * 2 * (1 - rho_bar((lag[:, None] / self.wavelengths).ravel()).reshape(lag.size, -1))
        return np.sqrt(terms.sum(axis=1))

    def weights(self, res_m: float | None, dem_res_m: float | None = None) -> NDArray:
        """LOD weight of every octave for a grid resolution (and above a DEM's resolution).

        Octaves with a lattice spacing below the cell size are not evaluated; their
        cell-averaged variance is folded into the finest evaluated octave (L >= res), so the
        grid keeps the relief's variance at the cell scale.
        """
        if res_m is None:
            w = np.ones(self.wavelengths.size)
            if dem_res_m is not None:
                w = w * np.clip(1.0 - np.log2(self.wavelengths / dem_res_m), 0.0, 1.0)
            return np.where(self.amplitudes > 0, w, 0.0)
        return self.weight_matrix(np.array([float(res_m)]), dem_res_m)[:, 0]

    def weight_matrix(self, res_m: NDArray, dem_res_m: float | None = None) -> NDArray:
        """:meth:`weights` for many resolutions at once -> (n_octaves, len(res_m))."""
        res = np.asarray(res_m, dtype=np.float64).ravel()
        L = self.wavelengths[:, None]
        A = self.amplitudes[:, None]
        w = cell_average_weight(L, res[None, :])
        below = L < res[None, :] * (1 - 1e-9)
        kept = ~below & (A > 0)
        # finest kept octave per resolution (octaves are ordered coarse to fine)
        f = np.where(kept.any(axis=0), kept.shape[0] - 1 - np.argmax(kept[::-1], axis=0), -1)
        extra = np.sum(np.where(below, (w * A) ** 2, 0.0), axis=0)
        cols = np.nonzero(f >= 0)[0]
        wf = w[f[cols], cols]
        w[f[cols], cols] = np.sqrt(wf**2 + extra[cols] / np.maximum(self.amplitudes[f[cols]], 1e-300) ** 2)
        w = np.where(below, 0.0, w)
        if dem_res_m is not None:
            w = w * np.clip(1.0 - np.log2(L / dem_res_m), 0.0, 1.0)
        return np.where(A > 0, w, 0.0)

    # ------------------------------------------------------------------ lattice
    def _tile(self, o: int, ti: int, tj: int) -> NDArray:
        key = (o, ti, tj)
        t = self._tiles.get(key)
        if t is None:
            r = rng_for(self.seed, "terrain.relief", 1, o, zigzag(ti), zigzag(tj))
            t = r.standard_normal((TILE, TILE)) * self.coef_sigma
            if len(self._tiles) < 20000:
                self._tiles[key] = t
        return t

    def lattice(self, o: int, i0: int, i1: int, j0: int, j1: int) -> NDArray:
        """Lattice coefficients of octave o, rows i0..i1-1 (V) and columns j0..j1-1 (U)."""
        out = np.empty((i1 - i0, j1 - j0))
        tis = range(i0 // TILE, (i1 - 1) // TILE + 1)
        tjs = range(j0 // TILE, (j1 - 1) // TILE + 1)
        missing = [(ti, tj) for ti in tis for tj in tjs if (o, ti, tj) not in self._tiles]
        fresh = {}
        if missing:
            # the streams of all missing tiles in one vectorised batch (same streams as rng_for)
            keys = np.array([(1, o, zigzag(ti), zigzag(tj)) for ti, tj in missing], dtype=np.int64)
            for (ti, tj), r in zip(missing, generators_for(self.seed, "terrain.relief", keys), strict=True):
                t = r.standard_normal((TILE, TILE)) * self.coef_sigma
                fresh[(ti, tj)] = t
                if len(self._tiles) < 20000:
                    self._tiles[(o, ti, tj)] = t
        for ti in tis:
            for tj in tjs:
                t = fresh.get((ti, tj))
                if t is None:
                    t = self._tiles[(o, ti, tj)]
                a0, a1 = max(i0, ti * TILE), min(i1, (ti + 1) * TILE)
                b0, b1 = max(j0, tj * TILE), min(j1, (tj + 1) * TILE)
                out[a0 - i0:a1 - i0, b0 - j0:b1 - j0] = t[a0 - ti * TILE:a1 - ti * TILE, b0 - tj * TILE:b1 - tj * TILE]
        return out

    def octave(self, o: int, X: NDArray, Y: NDArray) -> NDArray:
        """Unit-variance noise f_o at world-map points (X, Y) [m] (any equal shapes)."""
        c, s = math.cos(self.theta[o]), math.sin(self.theta[o])
        inv = 1.0 / self.wavelengths[o]
        U = (c * X + s * Y) * inv + self.shift[o, 0]
        V = (c * Y - s * X) * inv + self.shift[o, 1]
        i0, i1 = int(np.floor(V.min())) - 2, int(np.floor(V.max())) + 4
        j0, j1 = int(np.floor(U.min())) - 2, int(np.floor(U.max())) + 4
        if (i1 - i0) * (j1 - j0) > max(SPARSE_LATTICE_CELLS, 64 * X.size):
            # Few points scattered over a region far larger than this octave's wavelength
            # (a catalog query over 100 km): gather each point's 4 x 4 coefficients instead of
            # building the dense lattice over the bounding box.
            return self._octave_sparse(o, U, V)
        lat = self.lattice(o, i0, i1, j0, j1)
        coords = np.stack([(V - i0).ravel(), (U - j0).ravel()])
        out = ndimage.map_coordinates(lat, coords, order=3, prefilter=False, mode="nearest")
        return out.reshape(X.shape)

    def _octave_sparse(self, o: int, U: NDArray, V: NDArray) -> NDArray:
        """:meth:`octave` by direct cubic B-spline evaluation (the same function as
        ``map_coordinates(order=3, prefilter=False)`` on the lattice, to rounding)."""
        iv, ju = np.floor(V).astype(np.int64), np.floor(U).astype(np.int64)
        fv, fu = V - iv, U - ju

        def basis(f):
            return ((1 - f) ** 3 / 6, (3 * f**3 - 6 * f**2 + 4) / 6,
                    (-3 * f**3 + 3 * f**2 + 3 * f + 1) / 6, f**3 / 6)  # fmt: skip

        wv, wu = basis(fv.ravel()), basis(fu.ravel())
        iv, ju = iv.ravel(), ju.ravel()
        out = np.zeros(iv.size)
        for a in range(4):
            for b in range(4):
                out += wv[a] * wu[b] * self._coefficients(o, iv + a - 1, ju + b - 1)
        return out.reshape(U.shape)

    def _coefficients(self, o: int, I: NDArray, J: NDArray) -> NDArray:
        """Lattice coefficients of octave o at integer (row I, column J) arrays."""
        ti, tj = I // TILE, J // TILE
        keys, inv = np.unique(ti * (1 << 32) + (tj + (1 << 31)), return_inverse=True)
        kti = keys >> 32
        ktj = (keys & 0xFFFFFFFF) - (1 << 31)
        missing = [(int(a), int(b)) for a, b in zip(kti, ktj, strict=True) if (o, int(a), int(b)) not in self._tiles]
        fresh = {}
        if missing:
            idx = np.array([(1, o, zigzag(a), zigzag(b)) for a, b in missing], dtype=np.int64)
            for key, r in zip(missing, generators_for(self.seed, "terrain.relief", idx), strict=True):
                fresh[key] = r.standard_normal((TILE, TILE)) * self.coef_sigma
                if len(self._tiles) < 20000:
                    self._tiles[(o, *key)] = fresh[key]
        stack = np.stack([fresh.get((int(a), int(b))) if (int(a), int(b)) in fresh else self._tiles[(o, int(a), int(b))]
                          for a, b in zip(kti, ktj, strict=True)])
        inv = inv.ravel()
        return stack[inv, I - kti[inv] * TILE, J - ktj[inv] * TILE]

    # ------------------------------------------------------------------ evaluation
    def at_points(self, X: NDArray, Y: NDArray, res_m: NDArray | float, dem_res_m: float | None = None) -> NDArray:
        """Relief [m] at world-map points, each band-limited at its own resolution ``res_m``
        (the same values as :meth:`on_grid` at equal resolution)."""
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        out = np.zeros(X.shape)
        if X.size == 0:
            return out
        res = np.broadcast_to(np.asarray(res_m, dtype=np.float64), X.shape).ravel()
        uniq, inv = np.unique(res, return_inverse=True)
        W = self.weight_matrix(uniq, dem_res_m)[:, inv.ravel()]  # (n_oct, n)
        flat = out.reshape(-1)
        Xf, Yf = X.ravel(), Y.ravel()
        for o in range(self.wavelengths.size):
            sel = np.nonzero(W[o] > 0)[0]
            if sel.size:
                flat[sel] += self.amplitudes[o] * W[o, sel] * self.octave(o, Xf[sel], Yf[sel])
        return out

    def _lattices(self, xs: NDArray, ys: NDArray, amp: NDArray) -> tuple:
        """Dense lattices (flat, with offsets, first rows/columns and widths) of the octaves
        with amp > 0 covering the world-map box [xs] x [ys] (min, max)."""
        cu, su = np.cos(self.theta), np.sin(self.theta)
        parts, off, i0s, j0s, ncol = [], [0], [], [], []
        for o in range(amp.size):
            if amp[o] == 0:
                i0s.append(0)
                j0s.append(0)
                ncol.append(1)
                off.append(off[-1])
                continue
            U = (cu[o] * xs[:, None] + su[o] * ys[None, :]) / self.wavelengths[o] + self.shift[o, 0]
            V = (cu[o] * ys[None, :] - su[o] * xs[:, None]) / self.wavelengths[o] + self.shift[o, 1]
            a0, a1 = int(np.floor(V.min())) - 2, int(np.floor(V.max())) + 4
            b0, b1 = int(np.floor(U.min())) - 2, int(np.floor(U.max())) + 4
            lat = self.lattice(o, a0, a1, b0, b1)
            parts.append(lat.ravel())
            i0s.append(a0)
            j0s.append(b0)
            ncol.append(b1 - b0)
            off.append(off[-1] + lat.size)
        flat = np.concatenate(parts) if parts else np.zeros(1)
        return (amp, cu, su, 1.0 / self.wavelengths, self.shift[:, 0].copy(), self.shift[:, 1].copy(), flat,
                np.asarray(off, np.int64), np.asarray(i0s, np.int64), np.asarray(j0s, np.int64),
                np.asarray(ncol, np.int64))

    def _kernel(self, X: NDArray, Y: NDArray, amp: NDArray) -> NDArray[np.float64]:
        """sum_o amp[o] f_o at world-map points (X, Y) by the compiled kernel."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        lat = self._lattices(np.array([X.min(), X.max()]), np.array([Y.min(), Y.max()]), amp)
        return kernels.relief_points(X.ravel(), Y.ravel(), *lat).reshape(X.shape)

    def on_grid(self, xy_of, x: NDArray, y: NDArray, res_m: float, dem_res_m: float | None = None) -> NDArray[np.float64]:
        """Relief [m] on a regular patch grid (len(y), len(x)), band-limited at ``res_m``.

        ``xy_of(xs, ys) -> (X, Y)`` gives the world-map coordinates of the grid nodes
        (xs[None, :], ys[:, None]); a :class:`~lunarsim.terrain.geo.SiteGridMap` lets the
        kernel compute them per node. Octaves with a lattice spacing L of at least
        OVERSAMPLE x 2^m cells are evaluated exactly on the sub-grid of step 2^m cells, and
        the sub-grids are merged coarse to fine by 2x interpolation with the 8-tap
        Dubuc-Deslauriers filter; as every octave is sampled at >= OVERSAMPLE points per
        lattice spacing, that reproduces the exact values (:meth:`at_points`) to ~1e-5 of
        their amplitude (< 0.1 mm for the presets), whatever the patch. Finer octaves are
        evaluated at every node.
        """
        nx, ny = x.size, y.size
        amp = self.amplitudes * self.weights(res_m, dem_res_m)
        active = np.nonzero(amp > 0)[0]
        if active.size == 0:
            return np.zeros((ny, nx))
        level = np.maximum(np.floor(np.log2(self.wavelengths / (OVERSAMPLE * res_m))), 0).astype(int)
        top = int(level[active].max())
        acc = None
        pad = _PAD
        geo = getattr(xy_of, "geometry", None)
        for m in range(top, -1, -1):
            f = 2**m
            jx = np.arange(-pad, -(-(nx - 1) // f) + pad + 1)
            jy = np.arange(-pad, -(-(ny - 1) // f) + pad + 1)
            here = active[level[active] == m]
            if here.size:
                xs, ys = x[0] + jx * f * res_m, y[0] + jy * f * res_m
                a = np.where(np.isin(np.arange(amp.size), here), amp, 0.0)
                # the lattices must cover the map box of the sub-grid: its edges suffice
                ex = np.concatenate([xs[:: max(1, xs.size // 32)], xs[-1:]])
                ey = np.concatenate([ys[:: max(1, ys.size // 32)], ys[-1:]])
                bx = np.concatenate([xy_of(ex, ys[[0, -1]])[0].ravel(), xy_of(xs[[0, -1]], ey)[0].ravel()])
                by = np.concatenate([xy_of(ex, ys[[0, -1]])[1].ravel(), xy_of(xs[[0, -1]], ey)[1].ravel()])
                lat = self._lattices(np.array([bx.min(), bx.max()]), np.array([by.min(), by.max()]), a)
                if geo is not None:
                    cur = kernels.relief_grid(float(xs[0]), float(ys[0]), f * res_m, xs.size, ys.size, geo, *lat)
                else:
                    X, Y = xy_of(xs, ys)
                    cur = kernels.relief_points(X.ravel(), Y.ravel(), *lat).reshape(X.shape)
            else:
                cur = np.zeros((jy.size, jx.size))
            if acc is not None:
                cur += _upsample2(acc)[pad:pad + jy.size, pad:pad + jx.size]
            acc = cur
        return acc[pad:pad + ny, pad:pad + nx]


#: Octaves are sampled at least this many times per lattice spacing on patch sub-grids.
OVERSAMPLE = 16
_PAD = 4

#: Half-sample interpolation taps (8-tap windowed-sinc, Dubuc-Deslauriers order 8).
_HALF_TAPS = np.array([-5.0, 49.0, -245.0, 1225.0]) / 2048.0


def _up1(a: NDArray, axis: int) -> NDArray:
    """2x upsampling along one axis (slices along that axis, no transposed copies)."""
    n = a.shape[axis]

    def s(i0, i1, step=1):
        idx = [slice(None)] * a.ndim
        idx[axis] = slice(i0, i1, step)
        return tuple(idx)

    shape = list(a.shape)
    shape[axis] = 2 * n - 1
    out = np.empty(shape)
    out[s(0, None, 2)] = a
    mid = out[s(1, None, 2)]  # view: midpoints written in place
    np.add(a[s(0, n - 1)], a[s(1, n)], out=mid)
    mid *= 0.5
    if n >= 8:
        t = _HALF_TAPS
        k = n - 1  # number of midpoints; interior ones j = 3 .. k-4 use a[j-3 .. j+4]
        m = np.add(a[s(3, n - 4)], a[s(4, n - 3)])
        m *= t[3]
        tmp = np.empty_like(m)
        for tap, lo, hi in ((t[2], (2, n - 5), (5, n - 2)), (t[1], (1, n - 6), (6, n - 1)),
                            (t[0], (0, n - 7), (7, n))):
            np.add(a[s(*lo)], a[s(*hi)], out=tmp)
            tmp *= tap
            m += tmp
        mid[s(3, k - 3)] = m
    if n >= 4:
        for j in (1, 2, k - 3, k - 2) if n >= 8 else range(1, n - 2):
            if 1 <= j <= n - 3:
                mid[s(j, j + 1)] = (9.0 * (a[s(j, j + 1)] + a[s(j + 1, j + 2)]) - (a[s(j - 1, j)] + a[s(j + 2, j + 3)])) / 16.0
    return out


def _upsample2(a: NDArray) -> NDArray:
    """2x upsampling of a grid (nodes kept, midpoints by 4-tap Keys cubic)."""
    return _up1(_up1(a, 1), 0)
