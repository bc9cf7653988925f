"""Compiled terrain kernels (numba): crater stamping on grids and points, fBm relief.

Every kernel is deterministic: a grid node or a point is written by exactly one thread, and
its contributions are applied in a fixed order (craters in stamping order, octaves in
order), so results do not depend on the thread count. Kernels are compiled on first use and
cached on disk (numba's ``cache=True``).

Geometry is intrinsic to the sphere, so that a planet-fixed point gets the same value from
any patch: nodes are given in a site frame (origin o, axes E, N, U) as (x, y, z), the point
on the reference sphere being p = o + x E + y N + z U; a crater's normalised ellipse
coordinates are u = p . e_major / a, v = p . e_minor / b (its own tangent axes at its
centre), i.e. ``u = A0 + Ax x + Ay y + Az z`` (and v likewise), and rho^2 = u^2 + v^2.

Crater parameters (one row per crater, in stamping order, oldest first) are packed by
:func:`pack_craters` into a float64 array ``P`` (columns ``C_*``) and an int32 array ``I``
(columns ``I_*``). A crater changes a node where rho < rw:
``h <- h + W(rho) (cref - h) + cd C(rho) + cr A(rho) (+ its complex row)``
with C, A, W the degraded bases of its width bin (:func:`lunarsim.terrain.craters.basis_tables`).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from .craters import NRHO, RHO_STEP

(C_A0, C_AX, C_AY, C_AZ, C_B0, C_BX, C_BY, C_BZ, C_RW, C_CX, C_CY, C_HW, C_CD, C_CR, C_CREF, C_D,
 C_UA, C_UB, C_UC, C_VA, C_VB, C_VC, C_RE, NCOLS) = range(24)
I_SB, I_ROW, I_RANK, I_PROF, NICOLS = range(5)

_JIT = dict(nogil=True, cache=True, fastmath=False, error_model="numpy")


def pack_craters(A: NDArray, B: NDArray, rw: NDArray, cx: NDArray, cy: NDArray, hw: NDArray,
                 cd: NDArray, cr: NDArray, cref: NDArray, d: NDArray, sbin: NDArray, row: NDArray,
                 rank: NDArray, radius_m: float, erase_rho: NDArray | None = None) -> tuple[NDArray, NDArray]:
    """Pack per-crater arrays into the kernels' (P (n, NCOLS) float64, I (n, NICOLS) int32).

    A, B : (n, 4) coefficients (A0, Ax, Ay, Az) of u and v; rw : window radius (rho units);
    cx, cy : site-frame position of the centre [m]; hw : half-width of the window's bounding
    square [m]; cd, cr : basis coefficients [m]; cref : reference level [m]; d : diameter;
    sbin, row, rank : width bin, complex row (-1: none), stamping rank;
    erase_rho : radius (rho units) beyond which the erase weight is zero (default: rw).
    Also stores u, v linearised about the centre (z ~ z_c + dz/dx dx + dz/dy dy) for the row
    spans of :func:`stamp_grid`.
    """
    n = len(cx)
    P = np.empty((n, NCOLS))
    P[:, C_A0:C_AZ + 1] = A
    P[:, C_B0:C_BZ + 1] = B
    for c, v in ((C_RW, rw), (C_CX, cx), (C_CY, cy), (C_HW, hw), (C_CD, cd), (C_CR, cr), (C_CREF, cref), (C_D, d),
                 (C_RE, rw if erase_rho is None else np.minimum(erase_rho, rw))):
        P[:, c] = v
    R = float(radius_m)
    zc = np.sqrt(np.maximum(R * R - cx * cx - cy * cy, 0.0)) - R
    zx, zy = -cx / (R + zc), -cy / (R + zc)
    for (ca, cb, cc), K in (((C_UA, C_UB, C_UC), A), ((C_VA, C_VB, C_VC), B)):
        P[:, ca] = K[:, 0] + K[:, 3] * (zc - zx * cx - zy * cy)
        P[:, cb] = K[:, 1] + K[:, 3] * zx
        P[:, cc] = K[:, 2] + K[:, 3] * zy
    I = np.empty((n, NICOLS), dtype=np.int32)
    I[:, I_SB], I[:, I_ROW], I[:, I_RANK], I[:, I_PROF] = sbin, row, rank, -1
    return P, I


@numba.njit(**_JIT)
def _rho2(P, k, x, y, z):
    u = P[k, C_A0] + P[k, C_AX] * x + P[k, C_AY] * y + P[k, C_AZ] * z
    v = P[k, C_B0] + P[k, C_BX] * x + P[k, C_BY] * y + P[k, C_BZ] * z
    return u * u + v * v


@numba.njit(**_JIT, inline="always")
def _lookup(h, rho, sb, cd, cr, cref, r, tabs, crows):
    """One crater's update of the value h at normalised radius rho (width bin sb, basis
    coefficients cd, cr, reference level cref, complex row r or -1)."""
    f = rho * (1.0 / RHO_STEP)
    i = int(f)
    if i > NRHO - 2:
        i = NRHO - 2
    t = f - i
    c0 = tabs[sb, 0, i]
    a0 = tabs[sb, 1, i]
    w0 = tabs[sb, 2, i]
    c = c0 + t * (tabs[sb, 0, i + 1] - c0)
    a = a0 + t * (tabs[sb, 1, i + 1] - a0)
    w = w0 + t * (tabs[sb, 2, i + 1] - w0)
    p = cd * c + cr * a
    if r >= 0:
        v0 = crows[r, i]
        p += v0 + t * (crows[r, i + 1] - v0)
    return h + w * (cref - h) + p


@numba.njit(**_JIT, inline="always")
def _apply(h, rho, P, I, k, tabs, crows):
    """One crater's (row k of P, I) update of the value h at normalised radius rho."""
    return _lookup(h, rho, I[k, I_SB], P[k, C_CD], P[k, C_CR], P[k, C_CREF], I[k, I_ROW], tabs, crows)


@numba.njit(**_JIT)
def tile_rows_of(cy, hw, y0, res, ny, tile_rows):
    """CSR (ptr, idx) of the items (centre row coordinate cy, half-height hw [m]) whose rows
    meet each tile of ``tile_rows`` grid rows, in item order."""
    n = cy.size
    ntiles = (ny + tile_rows - 1) // tile_rows
    cnt = np.zeros(ntiles + 1, dtype=np.int64)
    t0s = np.empty(n, dtype=np.int64)
    t1s = np.empty(n, dtype=np.int64)
    for k in range(n):
        lo = int(np.ceil((cy[k] - hw[k] - y0) / res))
        hi = int(np.floor((cy[k] + hw[k] - y0) / res))
        if lo < 0:
            lo = 0
        if hi > ny - 1:
            hi = ny - 1
        if hi < lo:
            t0s[k], t1s[k] = 0, -1
            continue
        t0s[k], t1s[k] = lo // tile_rows, hi // tile_rows
        for t in range(t0s[k], t1s[k] + 1):
            cnt[t + 1] += 1
    ptr = np.cumsum(cnt)
    fill = ptr[:-1].copy()
    idx = np.empty(ptr[-1], dtype=np.int64)
    for k in range(n):
        for t in range(t0s[k], t1s[k] + 1):
            idx[fill[t]] = k
            fill[t] += 1
    return ptr, idx


def tile_lists(P, y0, res, ny, tile_rows):
    """CSR (ptr, idx) of the craters whose window rows meet each row tile, in crater order."""
    return tile_rows_of(np.ascontiguousarray(P[:, C_CY]), np.ascontiguousarray(P[:, C_HW]), y0, res, ny, tile_rows)


@numba.njit(parallel=True, **_JIT)
def stamp_bumps(h, x0, y0, res, bx, by, br, bh, ptr, idx, tile_rows):
    """Add half-spheroid bumps (centres bx, by, radii br, heights bh [m]) to the grid h
    (nodes x0 + j res, y0 + i res), row tiles in parallel, bumps in order."""
    ny, nx = h.shape
    for t in numba.prange(ptr.size - 1):
        r0 = t * tile_rows
        r1 = min(ny, r0 + tile_rows)
        for e in range(ptr[t], ptr[t + 1]):
            k = idx[e]
            r = br[k]
            lo = max(r0, int(np.ceil((by[k] - r - y0) / res)))
            hi = min(r1 - 1, int(np.floor((by[k] + r - y0) / res)))
            for i in range(lo, hi + 1):
                dy = y0 + i * res - by[k]
                w2 = r * r - dy * dy
                if w2 <= 0.0:
                    continue
                w = np.sqrt(w2)
                j0 = max(0, int(np.ceil((bx[k] - w - x0) / res)))
                j1 = min(nx - 1, int(np.floor((bx[k] + w - x0) / res)))
                for j in range(j0, j1 + 1):
                    dx = x0 + j * res - bx[k]
                    q = 1.0 - (dx * dx + dy * dy) / (r * r)
                    if q > 0.0:
                        h[i, j] += bh[k] * np.sqrt(q)


@numba.njit(parallel=True, **_JIT)
def stamp_grid(h, z, x0, y0, res, P, I, tabs, crows, prof, ptr, idx, tile_rows):
    """Stamp craters onto the grid h (ny, nx) float64 in place (nodes x0 + j res, y0 + i res
    with sphere drops z (ny, nx)), row tiles in parallel, each applying its craters in order.

    The columns of a row are found from the linearised ellipse, inflated by 1 % and two
    cells (more than the linearisation error), and every node is then tested exactly.
    Beyond its erase radius a crater only adds its profile; craters with I_PROF >= 0 read
    it from their precomputed row ``prof[I_PROF]`` (float64, including any complex part)."""
    ny, nx = h.shape
    ntiles = ptr.size - 1
    for t in numba.prange(ntiles):
        r0 = t * tile_rows
        r1 = min(ny, r0 + tile_rows)
        for e in range(ptr[t], ptr[t + 1]):
            k = idx[e]
            rw = P[k, C_RW]
            rw2 = rw * rw
            cy, hw = P[k, C_CY], P[k, C_HW]
            ub, vb = P[k, C_UB], P[k, C_VB]
            qa = ub * ub + vb * vb
            wide = rw * 1.01 + 2.0 * res * np.sqrt(qa)
            a0, ax, ay, az = P[k, C_A0], P[k, C_AX], P[k, C_AY], P[k, C_AZ]
            b0, bx, by, bz = P[k, C_B0], P[k, C_BX], P[k, C_BY], P[k, C_BZ]
            sb, cd, cr, cref, row = I[k, I_SB], P[k, C_CD], P[k, C_CR], P[k, C_CREF], I[k, I_ROW]
            re2 = P[k, C_RE] * P[k, C_RE]
            pk = I[k, I_PROF]
            lo = max(r0, int(np.ceil((cy - hw - y0) / res)))
            hi = min(r1 - 1, int(np.floor((cy + hw - y0) / res)))
            for i in range(lo, hi + 1):
                y = y0 + i * res
                pu = P[k, C_UA] + P[k, C_UC] * y
                pv = P[k, C_VA] + P[k, C_VC] * y
                qb = 2.0 * (ub * pu + vb * pv)
                qc = pu * pu + pv * pv - wide * wide
                disc = qb * qb - 4.0 * qa * qc
                if disc <= 0.0:
                    continue
                sq = np.sqrt(disc)
                j0 = max(0, int(np.ceil(((-qb - sq) / (2.0 * qa) - x0) / res)))
                j1 = min(nx - 1, int(np.floor(((-qb + sq) / (2.0 * qa) - x0) / res)))
                ur = a0 + ay * y
                vr = b0 + by * y
                for j in range(j0, j1 + 1):
                    x = x0 + j * res
                    zz = z[i, j]
                    u = ur + ax * x + az * zz
                    v = vr + bx * x + bz * zz
                    q = u * u + v * v
                    if q < re2:
                        h[i, j] = _lookup(h[i, j], np.sqrt(q), sb, cd, cr, cref, row, tabs, crows)
                    elif q < rw2:
                        f = np.sqrt(q) * (1.0 / RHO_STEP)
                        m = int(f)
                        if m > NRHO - 2:
                            m = NRHO - 2
                        t = f - m
                        if pk >= 0:
                            p0 = prof[pk, m]
                            h[i, j] += p0 + t * (prof[pk, m + 1] - p0)
                        else:
                            c0 = tabs[sb, 0, m]
                            a0_ = tabs[sb, 1, m]
                            h[i, j] += cd * (c0 + t * (tabs[sb, 0, m + 1] - c0)) + cr * (a0_ + t * (tabs[sb, 1, m + 1] - a0_))


@numba.njit(**_JIT)
def cell_lists(P, gx0, gy0, g, ncx, ncy, sel=None):
    """CSR (ptr, idx) of the craters (rows ``sel`` of P, default all, in that order) whose
    window bounding boxes meet each cell of a grid of ncx x ncy square cells of side g from
    (gx0, gy0); idx holds P row numbers."""
    n = P.shape[0] if sel is None else sel.size
    cnt = np.zeros(ncx * ncy + 1, dtype=np.int64)
    box = np.empty((n, 4), dtype=np.int64)
    for e in range(n):
        k = e if sel is None else sel[e]
        i0 = max(0, int(np.floor((P[k, C_CY] - P[k, C_HW] - gy0) / g)))
        i1 = min(ncy - 1, int(np.floor((P[k, C_CY] + P[k, C_HW] - gy0) / g)))
        j0 = max(0, int(np.floor((P[k, C_CX] - P[k, C_HW] - gx0) / g)))
        j1 = min(ncx - 1, int(np.floor((P[k, C_CX] + P[k, C_HW] - gx0) / g)))
        box[e, 0], box[e, 1], box[e, 2], box[e, 3] = i0, i1, j0, j1
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                cnt[i * ncx + j + 1] += 1
    ptr = np.cumsum(cnt)
    fill = ptr[:-1].copy()
    idx = np.empty(ptr[-1], dtype=np.int64)
    for e in range(n):
        k = e if sel is None else sel[e]
        for i in range(box[e, 0], box[e, 1] + 1):
            for j in range(box[e, 2], box[e, 3] + 1):
                c = i * ncx + j
                idx[fill[c]] = k
                fill[c] += 1
    return ptr, idx


@numba.njit(**_JIT, inline="always")
def _update(h, q, P, I, k, tabs, crows):
    """One crater's update at squared normalised radius q < rw^2, exactly as stamp_grid does
    it: erase and profile inside the erase radius, the profile alone beyond it."""
    re = P[k, C_RE]
    if q < re * re:
        return _apply(h, np.sqrt(q), P, I, k, tabs, crows)
    f = np.sqrt(q) * (1.0 / RHO_STEP)
    m = int(f)
    if m > NRHO - 2:
        m = NRHO - 2
    t = f - m
    sb = I[k, I_SB]
    c0 = tabs[sb, 0, m]
    a0 = tabs[sb, 1, m]
    p = P[k, C_CD] * (c0 + t * (tabs[sb, 0, m + 1] - c0)) + P[k, C_CR] * (a0 + t * (tabs[sb, 1, m + 1] - a0))
    r = I[k, I_ROW]
    if r >= 0:
        v0 = crows[r, m]
        p += v0 + t * (crows[r, m + 1] - v0)
    return h + p


@numba.njit(parallel=True, **_JIT)
def stamp_points(px, py, pz, cell, P, I, tabs, crows, ptr, idx):
    """Crater layer at site-frame points (px, py, pz) [m] (their cells ``cell`` of the grid
    of :func:`cell_lists`): the same sequence of updates :func:`stamp_grid` applies to a node
    at that position."""
    n = px.size
    out = np.zeros(n)
    for p in numba.prange(n):
        c = cell[p]
        v = 0.0
        for e in range(ptr[c], ptr[c + 1]):
            k = idx[e]
            q = _rho2(P, k, px[p], py[p], pz[p])
            rw = P[k, C_RW]
            if q < rw * rw:
                v = _update(v, q, P, I, k, tabs, crows)
        out[p] = v
    return out


@numba.njit(parallel=True, **_JIT)
def resolve_guests(guests, gx, gy, gz, cell, P, I, tabs, crows, ptr, idx, cref, lift, obliterated,
                   obliteration_rho):
    """Reference level, lift and obliteration of guest craters from their hosts.

    Guest ``guests[e]`` (an index into P) has its centre at site-frame (gx, gy, gz)[e] in
    cell ``cell[e]``. Its hosts are the craters at least twice its diameter whose window
    contains that centre. ``cref[G]`` = the layer the hosts older than G build there (each
    with its own, already resolved, cref); ``lift[G]`` = how much the younger hosts change
    that point afterwards; ``obliterated[G]`` when the centre lies inside the cavity
    (rho < obliteration_rho) of a younger host. Writes cref[G] (read by smaller guests later).
    """
    for e0 in numba.prange(guests.size):
        gk = guests[e0]
        gd, grank = P[gk, C_D], I[gk, I_RANK]
        c = cell[e0]
        v = 0.0
        before = 0.0
        done = False
        obl = False
        for e in range(ptr[c], ptr[c + 1]):
            k = idx[e]
            if P[k, C_D] < 2.0 * gd:
                continue
            q = _rho2(P, k, gx[e0], gy[e0], gz[e0])
            rw = P[k, C_RW]
            if q >= rw * rw:
                continue
            if I[k, I_RANK] > grank and not done:
                before = v
                done = True
            if done and q < obliteration_rho * obliteration_rho:
                obl = True
            v = _update(v, q, P, I, k, tabs, crows)
        if not done:
            before = v
        cref[gk] = before
        lift[gk] = v - before
        obliterated[gk] = obl


@numba.njit(parallel=True, **_JIT)
def relief_points(X, Y, amp, cos_t, sin_t, inv_l, shift_u, shift_v, lat, off, i0, j0, ncol):
    """fBm relief sum_o amp[o] f_o(X, Y) at world-map points (flat arrays) [m].

    Octave o is cubic B-spline value noise with lattice coordinates
    U = (cos X + sin Y) / L + shift_u, V = (cos Y - sin X) / L + shift_v; its coefficients are
    the flat ``lat[off[o]:off[o+1]]`` (rows i0[o].., columns j0[o].., ncol[o] per row).
    """
    n = X.size
    out = np.empty(n)
    for p in numba.prange(n):
        out[p] = _octaves(X[p], Y[p], amp, cos_t, sin_t, inv_l, shift_u, shift_v, lat, off, i0, j0, ncol)
    return out


@numba.njit(**_JIT, inline="always")
def _octaves(x, y, amp, cos_t, sin_t, inv_l, shift_u, shift_v, lat, off, i0, j0, ncol):
    acc = 0.0
    sixth = 1.0 / 6.0
    for o in range(amp.size):
        if amp[o] == 0.0:
            continue
        u = (cos_t[o] * x + sin_t[o] * y) * inv_l[o] + shift_u[o]
        v = (cos_t[o] * y - sin_t[o] * x) * inv_l[o] + shift_v[o]
        fu = np.floor(u)
        fv = np.floor(v)
        a = u - fu
        b = v - fv
        a2, b2 = a * a, b * b
        a3, b3 = a2 * a, b2 * b
        u0 = (1.0 - a) * (1.0 - a) * (1.0 - a) * sixth
        u1 = (3.0 * a3 - 6.0 * a2 + 4.0) * sixth
        u2 = (-3.0 * a3 + 3.0 * a2 + 3.0 * a + 1.0) * sixth
        u3 = a3 * sixth
        v0 = (1.0 - b) * (1.0 - b) * (1.0 - b) * sixth
        v1 = (3.0 * b3 - 6.0 * b2 + 4.0) * sixth
        v2 = (-3.0 * b3 + 3.0 * b2 + 3.0 * b + 1.0) * sixth
        v3 = b3 * sixth
        nc = ncol[o]
        r = off[o] + (np.int64(fv) - 1 - i0[o]) * nc + (np.int64(fu) - 1 - j0[o])
        s0 = u0 * lat[r] + u1 * lat[r + 1] + u2 * lat[r + 2] + u3 * lat[r + 3]
        r += nc
        s1 = u0 * lat[r] + u1 * lat[r + 1] + u2 * lat[r + 2] + u3 * lat[r + 3]
        r += nc
        s2 = u0 * lat[r] + u1 * lat[r + 1] + u2 * lat[r + 2] + u3 * lat[r + 3]
        r += nc
        s3 = u0 * lat[r] + u1 * lat[r + 1] + u2 * lat[r + 2] + u3 * lat[r + 3]
        acc += amp[o] * (v0 * s0 + v1 * s1 + v2 * s2 + v3 * s3)
    return acc


@numba.njit(parallel=True, **_JIT)
def relief_grid(x0, y0, step, nx, ny, geo, amp, cos_t, sin_t, inv_l, shift_u, shift_v, lat, off, i0, j0, ncol):
    """:func:`relief_points` on the site-frame grid x0 + j step, y0 + i step (ny, nx), with
    the world-map coordinates of each node computed in place (azimuthal equidistant, as
    :meth:`lunarsim.terrain.geo.WorldMap.xy_from_site_grid`): ``geo`` = (R, then the map-axis
    components of origin / R and of the site axes E, N, U over R: 12 numbers)."""
    out = np.empty((ny, nx))
    R = geo[0]
    for i in numba.prange(ny):
        y = y0 + i * step
        for j in range(nx):
            x = x0 + j * step
            z = np.sqrt(max(R * R - x * x - y * y, 0.0)) - R
            pe = geo[1] + x * geo[4] + y * geo[7] + z * geo[10]
            pn = geo[2] + x * geo[5] + y * geo[8] + z * geo[11]
            pu = geo[3] + x * geo[6] + y * geo[9] + z * geo[12]
            rh = np.sqrt(pe * pe + pn * pn)
            f = np.arctan2(rh, pu) / rh * R if rh > 1e-300 else R
            out[i, j] = _octaves(pe * f, pn * f, amp, cos_t, sin_t, inv_l, shift_u, shift_v, lat, off, i0, j0, ncol)
    return out


@numba.njit(parallel=True, **_JIT)
def stamp_brightness(out, z, x0, y0, res, P, amp, win, skew, ray_of, ray_phi, ray_w, ray_len, ray_amp, n_rays,
                     ptr, idx, tile_rows):
    """Add crater brightening to ``out`` (ny, nx) in place: amp[k] x (halo + rays) over the
    window rho < win[k]. Halo: 1 inside the rim, rho^-3 to 3 R, tapered to 0 at 4 R, made
    lopsided by 1 + skew[k, 0] cos(phi - skew[k, 1]); rays (craters with ray_of[k] >= 0):
    Gaussians in azimuth (centres ray_phi, widths ray_w [rad], amplitudes ray_amp) falling
    as 1 / rho and tapered to 0 at ray_len [rho] (rows of the ray tables)."""
    ny, nx = out.shape
    for t in numba.prange(ptr.size - 1):
        r0 = t * tile_rows
        r1 = min(ny, r0 + tile_rows)
        for e in range(ptr[t], ptr[t + 1]):
            k = idx[e]
            wk = win[k]
            cy, hw = P[k, C_CY], P[k, C_HW]
            a0, ax, ay, az = P[k, C_A0], P[k, C_AX], P[k, C_AY], P[k, C_AZ]
            b0, bx, by, bz = P[k, C_B0], P[k, C_BX], P[k, C_BY], P[k, C_BZ]
            ro = ray_of[k]
            ub, vb = P[k, C_UB], P[k, C_VB]
            qa = ub * ub + vb * vb
            wide = wk * 1.01 + 2.0 * res * np.sqrt(qa)
            lo = max(r0, int(np.ceil((cy - hw - y0) / res)))
            hi = min(r1 - 1, int(np.floor((cy + hw - y0) / res)))
            for i in range(lo, hi + 1):
                y = y0 + i * res
                pu = P[k, C_UA] + P[k, C_UC] * y
                pv = P[k, C_VA] + P[k, C_VC] * y
                qb = 2.0 * (ub * pu + vb * pv)
                disc = qb * qb - 4.0 * qa * (pu * pu + pv * pv - wide * wide)
                if disc <= 0.0:
                    continue
                sq = np.sqrt(disc)
                j0 = max(0, int(np.ceil(((-qb - sq) / (2.0 * qa) - x0) / res)))
                j1 = min(nx - 1, int(np.floor(((-qb + sq) / (2.0 * qa) - x0) / res)))
                for j in range(j0, j1 + 1):
                    x = x0 + j * res
                    zz = z[i, j]
                    u = a0 + ax * x + ay * y + az * zz
                    v = b0 + bx * x + by * y + bz * zz
                    q = u * u + v * v
                    if q >= wk * wk:
                        continue
                    rho = np.sqrt(q)
                    val = 0.0
                    if rho <= 1.0:
                        val = 1.0
                    else:
                        phi = np.arctan2(v, u)
                        if rho < 4.0:
                            halo = rho**-3 if rho <= 3.0 else 3.0**-3 * (4.0 - rho)
                            val = halo * (1.0 + skew[k, 0] * np.cos(phi - skew[k, 1]))
                        if ro >= 0:
                            for m in range(n_rays[ro]):
                                if rho < ray_len[ro, m]:
                                    d = phi - ray_phi[ro, m]
                                    d = d - 2.0 * np.pi * np.floor((d + np.pi) / (2.0 * np.pi))
                                    g = d / ray_w[ro, m]
                                    if g * g < 16.0:
                                        val += ray_amp[ro, m] / rho * np.exp(-0.5 * g * g) * (1.0 - rho / ray_len[ro, m])
                    out[i, j] += amp[k] * val


def set_threads(n: int | None) -> None:
    """Use ``n`` threads in the kernels (default: numba's, i.e. all cores)."""
    if n is not None:
        numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
