"""Crater morphology: fresh profiles, degradation by topographic diffusion, profile tables.

Which published relation applies where (rim-crest diameter D):

* depth (rim crest to floor), fresh:
  D < 400 m: Stopar et al. (2017) small-crater classes d/D = 0.10 (< 10 m), 0.11 (10-40 m),
  0.13 (40-100 m), 0.15 (100-200 m), 0.17 (200-400 m);
  400 m <= D < transition: Pike (1977) simple d = 0.196 D^1.010 (km);
  complex: Pike d = 1.044 D^0.301 (km).
* rim height above the surroundings: Pike simple 0.036 D^1.014 for D >= 400 m; below, where
  the depth follows Stopar, the rim keeps Pike's rim-to-depth ratio (0.184 D^0.004), so small
  fresh craters are self-similar; complex 0.236 D^0.399 (km).
* complex floor diameter 0.187 D^1.249 (km), central peak height 0.032 D^0.900 (km), rim flank
  width 0.467 D^0.836 (km).
* simple-to-complex transition at D_t = 18 km x (1.62 / g): a smoothstep blend (in log D) of
  the two profiles from D_t / 1.15 to 1.15 D_t (15.7-20.7 km on the Moon), so depth is
  continuous.

Fresh simple profile (rho = r / R in the crater's ellipse metric, R the rim-crest radius):
a paraboloid bowl ``h = rim - depth (1 - rho^2)`` inside the rim and ``rim (rho)^-3`` outside
(McGetchin et al. 1973's decay of ejecta thickness; the rim height includes the structural
uplift), tapered to zero between 5 R and 7 R. With Pike's rim-to-depth ratio the volume above
the pre-impact surface (rim + ejecta) balances the cavity volume within 4 %
(:func:`volume_balance`). The fresh rim crest is rounded by a diffusion width of
``FRESH_ROUNDING`` = 0.03 R, and the depth/rim coefficients are normalised so that the rounded
fresh profile has exactly the published depth and rim height.

Degradation is the analytic solution of dh/dt = k lap(h) (Fassett & Thomson 2014): the
profile convolved with a 2-D Gaussian of sigma = sqrt(2 k t). For radial profiles this is a
multiplication of the Hankel transform by exp(-s^2 q^2 / 2), s = sigma / R; the degraded
bases are tabulated on rho in [0, RHO_MAX] (step 1/64) for s on a log grid. The level of
detail of a patch adds the cell-average filter in quadrature: a grid cell of size dx averages
the surface like a Gaussian of the same second moment, sigma = dx / sqrt(12).

Overprinting (:mod:`lunarsim.terrain.kernels`): each crater replaces the older crater
topography inside its cavity by its reference level, with weight W(rho) = 1 inside 0.8 R,
cosine-tapered to 0 at R (degraded like the profile), and adds its profile.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import j0, j1, jn_zeros, roots_legendre

RHO_STEP = 1.0 / 64.0
RHO_MAX = 10.0
RHO = np.arange(0.0, RHO_MAX + RHO_STEP / 2, RHO_STEP)
NRHO = RHO.size
#: Diffusion widths s = sigma / R of the tables (log grid; every crater has s >= FRESH_ROUNDING).
S_MIN, S_MAX, N_S = 0.03, 1.5, 256
S_GRID = np.geomspace(S_MIN, S_MAX, N_S)
FRESH_ROUNDING = S_MIN
#: Exterior: rim (rho)^-3, tapered (smoothstep) to zero over [EJECTA_TAPER, EJECTA_END].
EJECTA_TAPER, EJECTA_END = 3.0, 4.0
TRANSITION_D_M = 18_000.0
TRANSITION_WIDTH = 1.15
LUNAR_G = 1.62
INHERIT_IN, INHERIT_OUT = 0.8, 1.0
#: Window radius beyond which a profile is cut (rho units): tail of the widest table + margin.
WINDOW_MAX = RHO_MAX - 2 * RHO_STEP
#: Erase weights below this are outside a crater's window.
ERASE_TAIL = 1e-3
#: Basis indices in the tables.
BASIS_DEPTH, BASIS_RIM, BASIS_ERASE = 0, 1, 2

#: Pike's simple rim-to-depth ratio at 1 km (36 / 196).
RIM_TO_DEPTH = 36.0 / 196.0

_STOPAR = ((10.0, 0.10), (40.0, 0.11), (100.0, 0.13), (200.0, 0.15), (400.0, 0.17))


# --------------------------------------------------------------------------- published relations


def stopar_depth_ratio(d_m: ArrayLike) -> NDArray[np.float64]:
    """Stopar et al. 2017 fresh d/D for D < 400 m (NaN at and above 400 m)."""
    d = np.asarray(d_m, dtype=np.float64)
    out = np.full(d.shape, np.nan)
    lo = 0.0
    for hi, r in _STOPAR:
        out[(d >= lo) & (d < hi)] = r
        lo = hi
    return out


def pike_simple(d_m: ArrayLike) -> tuple[NDArray, NDArray]:
    """Pike 1977 simple craters: (depth, rim height) [m] for rim diameter D [m]."""
    dk = np.asarray(d_m, dtype=np.float64) / 1000.0
    return 196.0 * dk**1.010, 36.0 * dk**1.014


def pike_complex(d_m: ArrayLike) -> tuple[NDArray, NDArray]:
    """Pike 1977 complex craters: (depth, rim height) [m]."""
    dk = np.asarray(d_m, dtype=np.float64) / 1000.0
    return 1044.0 * dk**0.301, 236.0 * dk**0.399


def transition_diameter_m(gravity_m_s2: float = LUNAR_G) -> float:
    """Simple-to-complex transition diameter, 18 km on the Moon, scaling as 1/g."""
    return TRANSITION_D_M * LUNAR_G / gravity_m_s2


def complex_weight(d_m: ArrayLike, gravity_m_s2: float = LUNAR_G) -> NDArray[np.float64]:
    """Blend weight of the complex profile: 0 below D_t/1.15, 1 above 1.15 D_t (smoothstep in log D)."""
    dt = transition_diameter_m(gravity_m_s2)
    w = np.log(TRANSITION_WIDTH)
    x = np.clip((np.log(np.asarray(d_m, float) / dt) + w) / (2 * w), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def fresh_simple(d_m: ArrayLike) -> tuple[NDArray, NDArray]:
    """Fresh simple-crater (depth, rim height) [m]: depth after Stopar below 400 m and Pike
    above; rim = RIM_TO_DEPTH x depth (Pike's ratio at 1 km; within 1 % of Pike's own rim
    relation from 0.4 to 18 km)."""
    d = np.asarray(d_m, dtype=np.float64)
    depth, _ = pike_simple(d)
    ratio = stopar_depth_ratio(d)
    depth = np.where(np.isnan(ratio), depth, ratio * d)
    return depth, RIM_TO_DEPTH * depth


def fresh_depth_rim(d_m: ArrayLike, gravity_m_s2: float = LUNAR_G) -> tuple[NDArray, NDArray]:
    """Published fresh (depth, rim height) [m], blended through the complex transition."""
    ds, rs = fresh_simple(d_m)
    dc, rc = pike_complex(d_m)
    w = complex_weight(d_m, gravity_m_s2)
    return (1 - w) * ds + w * dc, (1 - w) * rs + w * rc


def fassett_diffusivity_m2_myr(d_m: ArrayLike, k1_m2_myr: float = 5.5) -> NDArray[np.float64]:
    """Measured topographic diffusivity k(D) [m^2/Myr].

    Small craters (C. Fassett's values as used in NASA synthterrain; D in m):
    0.0155 (D <= 11.2 m), 1.55e-3 D^0.974 (11.2-45 m), 1.23e-3 D^0.8386 (45-125 m); above
    125 m Fassett & Thomson (2014) k1 (D / 1 km)^0.9 with k1 = 5.5 m^2/Myr (discontinuous at
    125 m, as the published fits are).
    """
    d = np.asarray(d_m, dtype=np.float64)
    return np.select(
        [d <= 11.2, d <= 45.0, d <= 125.0],
        [np.full(d.shape, 0.0155), 1.55e-3 * d**0.974, 1.23e-3 * d**0.8386],
        k1_m2_myr * (d / 1000.0) ** 0.9,
    )


# --------------------------------------------------------------------------- fresh profiles


def _taper(rho: NDArray) -> NDArray:
    t = np.clip((rho - EJECTA_TAPER) / (EJECTA_END - EJECTA_TAPER), 0.0, 1.0)
    return 1.0 - t * t * (3 - 2 * t)


def exterior(rho: NDArray) -> NDArray:
    """Exterior shape of the rim basis: rho^-3 for rho >= 1, tapered to 0 at EJECTA_END."""
    r = np.maximum(rho, 1.0)
    return np.where(rho < EJECTA_END, r**-3.0 * _taper(r), 0.0)


def fresh_bases(rho: NDArray) -> NDArray[np.float64]:
    """Unrounded fresh bases (..., 3): depth (bowl, -(1 - rho^2) inside), rim (1 inside, the
    exterior shape outside) and the erase weight W (1 inside 0.8, cosine to 0 at 1)."""
    rho = np.asarray(rho, dtype=np.float64)
    inside = rho <= 1.0
    c = np.where(inside, -(1.0 - rho * rho), 0.0)
    a = np.where(inside, 1.0, exterior(rho))
    t = np.clip((rho - INHERIT_IN) / (INHERIT_OUT - INHERIT_IN), 0.0, 1.0)
    w = 0.5 * (1 + np.cos(np.pi * t))
    return np.stack([c, a, w], axis=-1)


def complex_fresh(d_m: float, rho: NDArray = RHO, *, depth_m: float | None = None,
                  rim_m: float | None = None) -> NDArray[np.float64]:
    """Unrounded fresh complex profile on ``rho`` [m]: flat floor, central peak, terraced wall,
    rim, rho^-3 exterior (Pike 1977 complex relations; depth and rim overridable)."""
    dk = d_m / 1000.0
    depth, rim = pike_complex(d_m)
    depth = float(depth if depth_m is None else depth_m)
    rim = float(rim if rim_m is None else rim_m)
    rho_f = min(0.187 * dk**1.249 / dk, 0.7)
    peak_h = 32.0 * dk**0.900
    rho_p = min(0.2, 0.7 * rho_f)
    floor = rim - depth
    t = np.clip((rho - rho_f) / (1.0 - rho_f), 0.0, 1.0)
    n_terr, amp = 3, 0.6
    t_terr = t - amp * np.sin(2 * np.pi * n_terr * t) / (2 * np.pi * n_terr)
    h = floor + (rim - floor) * t_terr**1.5
    h = h + np.where(rho < rho_p, peak_h * np.cos(np.pi * rho / (2 * rho_p)) ** 2, 0.0)
    return np.where(rho <= 1.0, h, rim * exterior(rho))


def _complex_breaks(d_m: float) -> tuple[float, ...]:
    dk = d_m / 1000.0
    rho_f = min(0.187 * dk**1.249 / dk, 0.7)
    rho_p = min(0.2, 0.7 * rho_f)
    return (0.0, rho_p, rho_f, 1.0, EJECTA_TAPER, EJECTA_END)


def _complex_parts(d_m: float, rho: NDArray) -> NDArray[np.float64]:
    """The fresh complex profile is linear in its depth and rim parameters:
    ``depth x part0 + rim x part1 + part2`` (part2 = the central peak) -> (3, len(rho))."""
    one = complex_fresh(d_m, rho, depth_m=1.0, rim_m=0.0)
    two = complex_fresh(d_m, rho, depth_m=0.0, rim_m=1.0)
    base = complex_fresh(d_m, rho, depth_m=0.0, rim_m=0.0)
    return np.stack([one - base, two - base, base])


@functools.lru_cache(maxsize=1)
def _exterior_coefficients() -> NDArray[np.float64]:
    """Fourier-Bessel coefficients of the exterior shape (rho > 1) alone."""
    r, w = _gauss_nodes((1.0, EJECTA_TAPER, EJECTA_END))
    return _coefficients(exterior(r)[None], r, w)[0]


@functools.lru_cache(maxsize=1)
def _interior_kernel() -> NDArray[np.float64]:
    """Quadrature of the Fourier-Bessel coefficients over the interior (rho <= 1) on fixed
    Gauss-Legendre nodes (32 segments of 32 nodes; the floor and peak kinks of complex
    profiles fall inside segments, which costs < 1e-8 relative): (nodes, kernel (n, N_K))."""
    r, w = _gauss_nodes(tuple(np.linspace(0.0, 1.0, 33)))
    norm = 2.0 / (_R_DOMAIN**2 * j1(_K * _R_DOMAIN) ** 2)
    return r, j0(r[:, None] * _K[None, :]) * (r * w)[:, None] * norm[None, :]


_COMPLEX_CACHE: dict[float, NDArray] = {}


def _complex_coefficients(d_m: NDArray) -> NDArray[np.float64]:
    """Fourier-Bessel coefficients (m, N_K) of the normalised fresh complex profiles of
    diameters d_m (m,): depth and rim parameters chosen so that each profile, rounded by
    FRESH_ROUNDING, measures Pike's complex depth and rim height. Cached per diameter."""
    d = np.asarray(d_m, dtype=np.float64)
    todo = sorted({float(v) for v in d} - _COMPLEX_CACHE.keys())
    if todo:
        r, kern = _interior_kernel()
        parts = np.concatenate([_complex_parts(v, r) for v in todo]) @ kern  # (3m, N_K)
        parts = parts.reshape(len(todo), 3, -1)
        parts[:, 1] += _exterior_coefficients()
        damp = np.exp(-0.5 * (FRESH_ROUNDING * _K) ** 2)
        rows = ((parts * damp).reshape(-1, _K.size) @ _inverse_matrix()).reshape(len(todo), 3, -1)
        want_d, want_r = pike_complex(np.array(todo))
        dp, rp = want_d.copy(), want_r.copy()
        for _ in range(6):
            dep, rim, _ = measure_rows(dp[:, None] * rows[:, 0] + rp[:, None] * rows[:, 1] + rows[:, 2])
            dp *= want_d / dep
            rp *= want_r / rim
        coef = dp[:, None] * parts[:, 0] + rp[:, None] * parts[:, 1] + parts[:, 2]
        if len(_COMPLEX_CACHE) > 20000:
            _COMPLEX_CACHE.clear()
        _COMPLEX_CACHE.update(zip(todo, coef, strict=True))
    return np.stack([_COMPLEX_CACHE[float(v)] for v in d]) if d.size else np.zeros((0, _K.size))


def complex_diffused(d_m: ArrayLike, s: ArrayLike) -> NDArray[np.float64]:
    """Normalised fresh complex profiles of diameters d_m (m,) diffused by widths s (m,) -> (m, NRHO)."""
    d = np.atleast_1d(np.asarray(d_m, dtype=np.float64))
    s = np.broadcast_to(np.asarray(s, dtype=np.float64), d.shape)
    c = _complex_coefficients(d)
    return (c * np.exp(-0.5 * (s[:, None] * _K[None, :]) ** 2)) @ _inverse_matrix()


# --------------------------------------------------------------------------- diffusion (Hankel)

#: Fourier-Bessel series on [0, _R_DOMAIN] (Dirichlet at the edge, far outside every window):
#: f(r) = sum_n c_n J0(k_n r), k_n = j_{0,n} / _R_DOMAIN; diffusion by s multiplies c_n by
#: exp(-s^2 k_n^2 / 2); terms up to k = 7 / S_MIN (their weight < 4e-11 at s = S_MIN).
_R_DOMAIN = 16.0
_K = jn_zeros(0, int(np.ceil(7.0 / S_MIN * _R_DOMAIN / np.pi)) + 1) / _R_DOMAIN
_BASIS_BREAKS = (0.0, INHERIT_IN, 1.0, EJECTA_TAPER, EJECTA_END)


@functools.lru_cache(maxsize=1)
def _inverse_matrix() -> NDArray[np.float64]:
    """(N_K, NRHO) J0(k_n rho) of the series' evaluation on RHO."""
    return j0(_K[:, None] * RHO[None, :])


@functools.lru_cache(maxsize=64)
def _legendre(n: int) -> tuple[NDArray, NDArray]:
    return roots_legendre(n)


def _gauss_nodes(breaks) -> tuple[NDArray, NDArray]:
    """Gauss-Legendre nodes and weights on the segments between ``breaks`` (profile kinks),
    enough per segment for J0(k r) at the largest k (~0.7 nodes per radian + 24, rounded up
    to a multiple of 32)."""
    xs, ws = [], []
    kmax = float(_K[-1])
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        if b <= a:
            continue
        n = -(-(int(0.7 * kmax * (b - a)) + 24) // 32) * 32
        x, w = _legendre(n)
        xs.append(0.5 * (b - a) * x + 0.5 * (a + b))
        ws.append(0.5 * (b - a) * w)
    return np.concatenate(xs), np.concatenate(ws)


def _coefficients(values: NDArray, r: NDArray, w: NDArray) -> NDArray[np.float64]:
    """Fourier-Bessel coefficients (k, N_K) of profiles sampled at quadrature nodes (k, n)."""
    kern = j0(r[:, None] * _K[None, :]) * (r * w)[:, None]  # (n, N_K)
    norm = 2.0 / (_R_DOMAIN**2 * j1(_K * _R_DOMAIN) ** 2)
    return (np.atleast_2d(values) @ kern) * norm


def diffuse(profile, breaks, s: ArrayLike) -> NDArray[np.float64]:
    """Radial profiles diffused by Gaussians of widths s (m,) [rho units], on RHO.

    Parameters
    ----------
    profile : callable
        ``profile(rho) -> (k, len(rho))`` fresh profiles (zero beyond EJECTA_END), smooth
        between ``breaks``.
    breaks : sequence of float
        Kinks of the profiles (segment ends of the quadrature), from 0 to EJECTA_END.

    Returns
    -------
    (k, m, NRHO) float64
    """
    r, w = _gauss_nodes(tuple(breaks))
    c = _coefficients(np.atleast_2d(profile(r)), r, w)  # (k, N_K)
    s = np.atleast_1d(np.asarray(s, dtype=np.float64))
    damp = np.exp(-0.5 * (s[:, None] * _K[None, :]) ** 2)  # (m, N_K)
    return (c[:, None, :] * damp[None]) @ _inverse_matrix()


@functools.lru_cache(maxsize=1)
def basis_tables() -> NDArray[np.float32]:
    """Degraded bases (N_S, 3, NRHO) float32: depth, rim, erase weight at every S_GRID width."""
    tab = diffuse(lambda r: fresh_bases(r).T, _BASIS_BREAKS, S_GRID)  # (3, N_S, NRHO)
    tab = np.swapaxes(tab, 0, 1)
    tab[:, BASIS_ERASE] = np.clip(tab[:, BASIS_ERASE], 0.0, 1.0)
    return np.ascontiguousarray(tab, dtype=np.float32)


def s_bin(s: ArrayLike) -> NDArray[np.intp]:
    """Nearest S_GRID bin (in log s) of normalised diffusion widths s = sigma / R (clipped)."""
    s = np.asarray(s, dtype=np.float64)
    ls = np.log(np.clip(s, S_MIN, S_MAX))
    k = np.rint((ls - np.log(S_MIN)) / (np.log(S_MAX / S_MIN) / (N_S - 1)))
    return np.clip(k, 0, N_S - 1).astype(np.intp)


def measure_rows(rows: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """(depth, rim height, crest rho) of radial profile rows (..., NRHO) relative to the
    pre-impact surface: crest = max over rho in [0.5, 3], floor = min inside rho <= 1."""
    band = (RHO >= 0.5) & (RHO <= 3.0)
    sub = rows[..., band]
    k = np.argmax(sub, axis=-1)
    crest = np.take_along_axis(sub, k[..., None], axis=-1)[..., 0]
    floor = rows[..., RHO <= 1.0].min(axis=-1)
    return (crest - floor).astype(np.float64), crest.astype(np.float64), RHO[band][k]


@functools.lru_cache(maxsize=1)
def _simple_shape() -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The simple family (rim = RIM_TO_DEPTH x depth) measured on the tables: per S_GRID bin the
    measured depth, rim and crest rho of the unit-depth profile, plus the coefficient
    normalisation (depth factor, rim factor) that makes the rounded fresh profile measure
    exactly (1, RIM_TO_DEPTH)."""
    tab = basis_tables().astype(np.float64)
    ratio = RIM_TO_DEPTH
    # Solve (cd, cr) so that the fresh (s = S_MIN) profile measures depth 1, rim `ratio`.
    cd, cr = 1.0, ratio
    for _ in range(8):
        dep, rim, _ = measure_rows(cd * tab[0, 0] + cr * tab[0, 1])
        cd *= 1.0 / (dep + 0.0)
        cr *= ratio / rim
    rows = cd * tab[:, 0] + cr * tab[:, 1]
    dep, rim, crest = measure_rows(rows)
    return dep, rim, crest, np.array(cd), np.array(cr)


def depth_fraction(s: ArrayLike) -> NDArray[np.float64]:
    """Measured depth of a degraded simple crater relative to its fresh depth, at total width s."""
    dep = _simple_shape()[0]
    ls = np.log(np.clip(np.asarray(s, dtype=np.float64), S_MIN, S_MAX))
    return np.interp(ls, np.log(S_GRID), dep)


def s_for_depth_fraction(frac: ArrayLike) -> NDArray[np.float64]:
    """Total width s at which a simple crater's measured depth is ``frac`` of its fresh depth
    (S_MAX where it never gets that shallow on the tables)."""
    dep = _simple_shape()[0]
    f = np.asarray(frac, dtype=np.float64)
    # dep decreases with s: interpolate log s against -dep
    return np.exp(np.interp(-f, -dep, np.log(S_GRID)))


@functools.lru_cache(maxsize=1)
def _envelopes() -> NDArray[np.float64]:
    """max_{rho' >= rho} |basis(rho')| per width bin (N_S, 3, NRHO)."""
    a = np.abs(basis_tables().astype(np.float64))
    return np.maximum.accumulate(a[:, :, ::-1], axis=2)[:, :, ::-1].copy()


@functools.lru_cache(maxsize=1)
def _simple_envelope() -> tuple[NDArray, NDArray]:
    """Per width bin, the decreasing envelope (N_S, NRHO) of |C + (cr/cd) A| of the simple
    family (unit depth coefficient) past the rim, and the first index where the erase
    weight is below ERASE_TAIL."""
    _, _, _, ncd, ncr = _simple_shape()
    tab = basis_tables().astype(np.float64)
    prof = np.abs(tab[:, BASIS_DEPTH] + (float(ncr) / float(ncd)) * tab[:, BASIS_RIM])
    env = np.maximum.accumulate(prof[:, ::-1], axis=1)[:, ::-1]
    w_env = _envelopes()[:, BASIS_ERASE]
    first = int(np.searchsorted(RHO, INHERIT_OUT))
    e_idx = np.maximum(np.argmax(w_env < ERASE_TAIL, axis=1), first)
    return env, e_idx


def _simple_window_index(sb: NDArray, rel_tail: NDArray) -> NDArray[np.intp]:
    """First RHO index past which a simple crater of width bin sb changes the surface by less
    than rel_tail x its depth coefficient (and its erase weight is negligible)."""
    env, e_idx = _simple_envelope()
    out = np.empty(sb.size, dtype=np.intp)
    first = int(np.searchsorted(RHO, INHERIT_OUT))
    order = np.argsort(sb, kind="stable")
    bounds = np.searchsorted(sb[order], np.arange(N_S + 1))
    for k in range(N_S):
        idx = order[bounds[k]:bounds[k + 1]]
        if idx.size == 0:
            continue
        e = env[k]  # decreasing: count nodes with e >= threshold from the start
        n_ge = np.searchsorted(-e, -rel_tail[idx], side="right")
        out[idx] = np.clip(np.maximum(n_ge, max(first, int(e_idx[k]))), first, NRHO - 3)
    return out


@functools.lru_cache(maxsize=1)
def erase_radius_table() -> NDArray[np.float64]:
    """Per width bin, the rho beyond which the degraded erase weight is below ERASE_TAIL."""
    env = _envelopes()[:, BASIS_ERASE]
    idx = np.argmax(env < ERASE_TAIL, axis=1)
    return RHO[np.minimum(idx, NRHO - 1)] + RHO_STEP


def volume_balance() -> tuple[float, float]:
    """(cavity volume, rim + ejecta volume) of the stamped fresh simple profile (before the
    rim rounding, with the coefficients that make the rounded one measure Pike's depth and
    rim) of unit depth and radius, in units of R^2 x depth."""
    r = np.linspace(0.0, EJECTA_END, 700_001)
    b = fresh_bases(r)
    _, _, _, ncd, ncr = _simple_shape()
    h = float(ncd) * b[:, 0] + float(ncr) * b[:, 1]
    dv = 2 * np.pi * r * h * (r[1] - r[0])
    return float(-dv[h < 0].sum()), float(dv[h > 0].sum())


class Morphology:
    """Per-crater fresh morphometry and the coefficients of its degraded profile.

    The profile of crater k at total width s is
    ``cd[k] C_s(rho) + cr[k] A_s(rho) (+ w_complex[k] x its own complex row)``, with
    C, A the tabulated depth and rim bases (:func:`basis_tables`).

    Parameters
    ----------
    diameter_m : (n,) float64
        Rim-crest diameters [m].
    gravity_m_s2 : float
    """

    def __init__(self, diameter_m: ArrayLike, gravity_m_s2: float = LUNAR_G):
        d = np.asarray(diameter_m, dtype=np.float64)
        self.d = d
        self.g = gravity_m_s2
        self.w_complex = complex_weight(d, gravity_m_s2)
        self.depth_fresh, self.rim_fresh = fresh_depth_rim(d, gravity_m_s2)
        ds, _ = fresh_simple(d)
        _, _, _, ncd, ncr = _simple_shape()
        ws = 1.0 - self.w_complex
        self.cd = ws * ds * float(ncd)
        self.cr = ws * ds * float(ncr)
        self.complex_index = np.nonzero(self.w_complex > 0)[0]

    def complex_rows(self, s: ArrayLike, idx: NDArray | None = None) -> NDArray[np.float32]:
        """Degraded complex parts (weight included) of complex craters ``idx`` (default all,
        ``complex_index``) at their total widths s (same length) -> (len(idx), NRHO)."""
        s = np.asarray(s, dtype=np.float64)
        idx = self.complex_index if idx is None else np.asarray(idx)
        rows = complex_diffused(self.d[idx], s) * self.w_complex[idx, None]
        return rows.astype(np.float32)

    def rows(self, s: ArrayLike, idx: NDArray | None = None) -> NDArray[np.float64]:
        """Full degraded profile rows (len(idx), NRHO) [m] of craters ``idx`` (default all) at
        total widths s (same length; for measurement, the stamping kernels combine the
        tables themselves)."""
        idx = np.arange(self.d.size) if idx is None else np.asarray(idx)
        s = np.broadcast_to(np.asarray(s, dtype=np.float64), idx.shape)
        tab = basis_tables()
        sb = s_bin(s)
        rows = self.cd[idx, None] * tab[sb, BASIS_DEPTH] + self.cr[idx, None] * tab[sb, BASIS_RIM]
        cx = np.nonzero(self.w_complex[idx] > 0)[0]
        if cx.size:
            rows[cx] += self.complex_rows(S_GRID[sb[cx]], idx[cx])
        return rows

    def measured(self, s: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """(depth, rim height, crest rho) of the degraded profiles at total widths s (on the
        tables' width bins, as stamped), measured like a DEM profile (:func:`measure_rows`).
        The simple craters are one family: their values come from the per-bin table."""
        s = np.broadcast_to(np.asarray(s, dtype=np.float64), self.d.shape)
        sb = s_bin(s)
        dep, rim, crest, ncd, _ = _simple_shape()
        unit = self.cd / float(ncd)  # fresh depth of the simple part
        out = np.stack([unit * dep[sb], unit * rim[sb], crest[sb]])
        cx = np.nonzero(self.w_complex > 0)[0]
        for k0 in range(0, cx.size, 256):
            idx = cx[k0:k0 + 256]
            out[:, idx] = measure_rows(self.rows(s[idx], idx))
        return out[0], out[1], out[2]

    def windows(self, s: ArrayLike, tail_m: ArrayLike, rows: NDArray | None = None) -> NDArray[np.float64]:
        """Window radius rho_w (n,) beyond which a crater changes the surface by less than
        ``tail_m`` [m] (profile) and its erase weight is below ERASE_TAIL; at least just
        outside the rim, at most WINDOW_MAX. ``rows``: the complex rows (complex_index order)
        already computed for these widths."""
        s = np.broadcast_to(np.asarray(s, dtype=np.float64), self.d.shape)
        tail = np.broadcast_to(np.asarray(tail_m, dtype=np.float64), self.d.shape)
        sb = s_bin(s)
        env = _envelopes()
        lo = np.full(self.d.size, int(np.searchsorted(RHO, INHERIT_OUT)), dtype=np.intp)
        hi = np.full(self.d.size, NRHO - 3, dtype=np.intp)
        cx = self.complex_index
        simple = np.ones(self.d.size, dtype=bool)
        simple[cx] = False
        # the simple family has cr / cd fixed: one envelope per width bin, inverted on a table
        si = np.nonzero(simple)[0]
        if si.size:
            hi[si] = _simple_window_index(sb[si], tail[si] / np.maximum(np.abs(self.cd[si]), 1e-300))
        if cx.size:
            crs = self.complex_rows(s[cx]) if rows is None else rows
            cenv = np.maximum.accumulate(np.abs(crs)[:, ::-1], axis=1)[:, ::-1]
            acd, acr = np.abs(self.cd[cx]), np.abs(self.cr[cx])
            sc = sb[cx]
            lc, hc = lo[cx], hi[cx]
            # smallest index i with bound(i) < tail (bound decreases with i): bisection
            for _ in range(11):
                mid = (lc + hc) // 2
                b = acd * env[sc, BASIS_DEPTH, mid] + acr * env[sc, BASIS_RIM, mid] + cenv[np.arange(cx.size), mid]
                ok = (b < tail[cx]) & (env[sc, BASIS_ERASE, mid] < ERASE_TAIL)
                hc = np.where(ok, mid, hc)
                lc = np.where(ok, lc, mid + 1)
            hi[cx] = hc
        return np.minimum(RHO[np.minimum(hi, NRHO - 1)] + RHO_STEP, WINDOW_MAX)


def total_width(kt_m2: ArrayLike, radius_m: ArrayLike, lod_sigma_m: float = 0.0) -> NDArray[np.float64]:
    """Total normalised width s = sqrt(2 k t + (FRESH_ROUNDING R)^2 + sigma_lod^2) / R."""
    r = np.asarray(radius_m, dtype=np.float64)
    return np.sqrt(2.0 * np.asarray(kt_m2, dtype=np.float64) + (FRESH_ROUNDING * r) ** 2 + lod_sigma_m**2) / r


def cell_sigma(resolution_m: float) -> float:
    """Gaussian width with the second moment of a grid cell's average: dx / sqrt(12)."""
    return float(resolution_m) / np.sqrt(12.0)
