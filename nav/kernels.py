"""Compiled kernels (numba) of the crater matcher and the template detector.

Matching: :func:`lunarsim.nav.matching._guided_pairs` and :func:`lunarsim.nav.matching._verify_pairs`
compare every hypothesis (or every first correspondence) with every candidate
correspondence: ~10^3 x 2 10^4 tests on a crowded 512^2 frame. As numpy they made a dozen
passes over (hypotheses, candidates) temporaries; here each test is one loop iteration.
The kernels make the same decisions as the array expressions they replace (the agreement
test of a guided pair, its cumulative weights - a sequential sum, as ``np.cumsum`` -, a
verification residual against its tolerance), so the draws and inlier counts are those of
the dense formulation. A residual sum of :func:`verify_positions` is accumulated
sequentially (numpy sums pairwise): it may differ in the last bits, and only breaks ties
between hypotheses with equal inlier counts.

Detection: :func:`directional_laplacian`, :func:`gaussian_columns`, :func:`stack_maxima` and
:func:`bilinear` are the template response, the column pass of the Gaussian blur, the
scale-space maxima and the profile sampling of :mod:`lunarsim.nav.detector` in one pass each
instead of one array pass per term, with the operations of the numpy / scipy code they
replace in the same order (bit-identical results).

Kernels are compiled on first use and cached on disk (``cache=True``). The two matching
kernels run chunks of first pairs / hypotheses in parallel (numba threads); every output
element is written by one thread from its own inputs, so results do not depend on the thread
count. The detector's kernels are serial (the detector runs its own second thread).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = dict(nogil=True, cache=True, fastmath=False, error_model="numpy")


@numba.njit(parallel=True, **_JIT)
def guided_second(first, thr, cand_d, cand_k, off_u, off_v, tol_p, rel, sep_det, w, chunks=8):  # pragma: no cover
    """Second correspondence of each guided minimal set (:func:`lunarsim.nav.matching._guided_pairs`).

    Parameters
    ----------
    first : (M,) int64
        First pair of each draw (index into the C candidate pairs), sorted ascending.
    thr : (M,) float64
        Uniform [0, 1) number of each draw.
    cand_d, cand_k : (C,) int64
        Detection and catalog row of each pair.
    off_u, off_v : (C,) float64
        Image offset of each pair, detection minus predicted centre [px].
    tol_p, rel : (C,) float64
        Per pair, the detection's tolerance [px] and the relative spread k sigma / range.
    sep_det : (N, N) float64
        Distance between detections [px].
    w : (C,) float64
        Draw weight of each pair.
    chunks : int
        Parallel work units (runs of equal first pairs are never split).

    Returns
    -------
    second : (M,) int64
        The drawn second pair, -1 where no pair agrees with the first (zero total weight).

    Per distinct first pair a, pair b agrees when ``hypot(off_b - off_a) < tol_b + tol_a +
    max(rel_a, rel_b) sep(a, b)`` (and detection and crater differ); the test runs on squared
    distances (a loop the compiler vectorises) and only pairs within 0.1 % of the limit are
    decided by ``hypot`` itself. The draw is the first agreeing pair whose cumulative weight
    exceeds ``thr`` times the total (bisection).
    """
    m = first.size
    c = cand_d.size
    out = np.full(m, -1, np.int64)
    # runs of equal first pairs, split into chunks (one buffer set each) run in parallel
    starts = np.empty(m + 1, np.int64)
    nr = 0
    for i in range(m):
        if i == 0 or first[i] != first[i - 1]:
            starts[nr] = i
            nr += 1
    starts[nr] = m
    nchunk = max(1, min(nr, chunks))
    for t in numba.prange(nchunk):
        idx = np.empty(c, np.int64)
        csum = np.empty(c, np.float64)
        code = np.empty(c, np.uint8)
        sep = np.empty(c)
        lim = np.empty(c)
        for run in range(t * nr // nchunk, (t + 1) * nr // nchunk):
            i = starts[run]
            a = first[i]
            da, ka = cand_d[a], cand_k[a]
            ua, va, ta, ra = off_u[a], off_v[a], tol_p[a], rel[a]
            row = sep_det[da]
            for b in range(c):
                sep[b] = row[cand_d[b]]
            for b in range(c):  # 2: inside, 1: within 0.1 % of the limit, 0: outside or excluded
                lb = tol_p[b] + ta + max(ra, rel[b]) * sep[b]
                lim[b] = lb
                d0 = off_u[b] - ua
                d1 = off_v[b] - va
                q = d0 * d0 + d1 * d1
                l2 = lb * lb
                code[b] = ((q < 0.999 * l2) + (q < 1.001 * l2)) * ((cand_d[b] != da) & (cand_k[b] != ka))
            n = 0
            s = 0.0
            for b in range(c):
                k = code[b]
                if k:
                    if k == 1 and not math.hypot(off_u[b] - ua, off_v[b] - va) < lim[b]:
                        continue
                    s += w[b]  # sequential, as np.cumsum
                    idx[n] = b
                    csum[n] = s
                    n += 1
            for j in range(i, starts[run + 1]):  # every draw of this first pair
                if n > 0 and s > 0:
                    tt = thr[j] * s
                    lo, hi = 0, n  # first position with csum > tt
                    while lo < hi:
                        mid = (lo + hi) // 2
                        if csum[mid] > tt:
                            hi = mid
                        else:
                            lo = mid + 1
                    out[j] = idx[min(lo, n - 1)]
    return out


@numba.njit(parallel=True, **_JIT)
def verify_positions(pos_h, m, fx, fy, cx, cy, x_u, inv, cand_d, corr, tol_d, n_det, chunks=8):  # pragma: no cover
    """Inlier counts and residual sums of position hypotheses (:func:`lunarsim.nav.matching._verify_pairs`).

    Parameters
    ----------
    pos_h : (H, 3) float64
        Camera centres, site frame [m].
    m : (3, 3) float64
        cam_from_site rotation matrix.
    fx, fy, cx, cy : float
        Pinhole intrinsics [px].
    x_u : (K, 3) float64
        The distinct catalog points of the pairs, site frame [m].
    inv : (C,) int64
        Row of ``x_u`` of each pair.
    cand_d : (C,) int64
        Detection of each pair.
    corr : (C, 2) float64
        Corrected detected centre of each pair [px].
    tol_d : (C,) float64
        Tolerance of each pair's detection [px].
    n_det : int
        Number of detections (bound of ``cand_d``).
    chunks : int
        Parallel work units (of consecutive hypotheses).

    Returns
    -------
    counts : (H,) int64
        Detections with at least one pair within tolerance.
    ressum : (H,) float64
        Sum of the residuals of those pairs [px].
    """
    nh, nk, nc = pos_h.shape[0], x_u.shape[0], cand_d.size
    counts = np.zeros(nh, np.int64)
    ressum = np.zeros(nh, np.float64)
    nchunk = max(1, min(nh, chunks))
    for t in numba.prange(nchunk):  # chunks of hypotheses, one buffer set each
        u = np.empty(nk)
        v = np.empty(nk)
        seen = np.full(n_det, -1, np.int64)
        for h in range(t * nh // nchunk, (t + 1) * nh // nchunk):
            c0, c1, c2 = pos_h[h, 0], pos_h[h, 1], pos_h[h, 2]
            for k in range(nk):
                e0, e1, e2 = x_u[k, 0] - c0, x_u[k, 1] - c1, x_u[k, 2] - c2
                p0 = e0 * m[0, 0] + e1 * m[0, 1] + e2 * m[0, 2]
                p1 = e0 * m[1, 0] + e1 * m[1, 1] + e2 * m[1, 2]
                z = e0 * m[2, 0] + e1 * m[2, 1] + e2 * m[2, 2]
                if z > 0:
                    u[k] = fx * p0 / z + cx
                    v[k] = fy * p1 / z + cy
                else:
                    u[k] = np.nan
                    v[k] = np.nan
            cnt = 0
            acc = 0.0
            for j in range(nc):
                tj = tol_d[j]
                du = u[inv[j]] - corr[j, 0]
                if not abs(du) < tj:  # also NaN
                    continue
                dv = v[inv[j]] - corr[j, 1]
                if not abs(dv) < tj:
                    continue
                r = math.hypot(du, dv)
                if r < tj:
                    acc += r
                    d = cand_d[j]
                    if seen[d] != h:
                        seen[d] = h
                        cnt += 1
            counts[h] = cnt
            ressum[h] = acc
    return counts, ressum


@numba.njit(**_JIT)
def directional_laplacian(img, c_u, c_v):  # pragma: no cover - compiled
    """(H, W) float32: ``c_u d/du + c_v d/dv`` (central differences, without the 1/2) of the
    5-point Laplacian of ``img`` (H, W) float32, edges replicated (``np.pad(mode="edge")``).

    ``c_u``, ``c_v`` are float32 (half the Sun direction's components)."""
    h, w = img.shape
    lap = np.empty((h + 2, w + 2), np.float32)
    four = np.float32(4.0)
    for i in range(h + 2):  # lap[i, j] is at padded (i + 1, j + 1), image (i - 1, j - 1)
        y = min(max(i - 1, 0), h - 1)
        ym = min(max(i - 2, 0), h - 1)
        yp = min(max(i, 0), h - 1)
        for j in range(w + 2):
            x = min(max(j - 1, 0), w - 1)
            xm = min(max(j - 2, 0), w - 1)
            xp = min(max(j, 0), w - 1)
            lap[i, j] = img[ym, x] + img[yp, x] + img[y, xm] + img[y, xp] - four * img[y, x]
    out = np.empty((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            du = (lap[i + 1, j + 2] - lap[i + 1, j]) * c_u
            dv = (lap[i + 2, j + 1] - lap[i, j + 1]) * c_v
            out[i, j] = du + dv
    return out


@numba.njit(**_JIT)
def gaussian_columns(img, wts):  # pragma: no cover - compiled
    """(H, W) float32: ``img`` (H, W) float32 filtered along the columns with the odd float32
    kernel ``wts`` (2r + 1), edges replicated; term order of :func:`lunarsim.nav.detector.gaussian_blur`:
    ``w_r x_y + sum_k w_k (x_(y+k-r) + x_(y+r-k))``, k = 0 .. r-1."""
    h, w = img.shape
    r = wts.size // 2
    out = np.empty((h, w), np.float32)
    for y in range(h):
        wr = wts[r]
        for x in range(w):
            out[y, x] = img[y, x] * wr
        for k in range(r):
            ya = min(max(y + k - r, 0), h - 1)
            yb = min(max(y + r - k, 0), h - 1)
            wk = wts[k]
            for x in range(w):
                out[y, x] += wk * (img[ya, x] + img[yb, x])
    return out


@numba.njit(**_JIT)
def stack_maxima(stack, threshold):  # pragma: no cover - compiled
    """Scale-space maxima of ``stack`` (S + 2, h, w): (k, v, u) int64 each, in the order of
    ``np.nonzero`` per scale k = 1..S (rows, then columns), of the points at least 2 from the
    edge above ``threshold`` that are >= their 8 neighbours in the scale and >= the 18 of the
    scales beside (:func:`lunarsim.nav.detector._stack_maxima`)."""
    ns, h, w = stack.shape
    cap = 1024
    ks = np.empty(cap, np.int64)
    vs = np.empty(cap, np.int64)
    us = np.empty(cap, np.int64)
    n = 0
    for k in range(1, ns - 1):
        for y in range(2, h - 2):
            for x in range(2, w - 2):
                c = stack[k, y, x]
                if not c > threshold:
                    continue
                ok = True
                for dk in range(-1, 2):
                    for dy in range(-1, 2):
                        for dx in range(-1, 2):
                            if (dk or dy or dx) and not c >= stack[k + dk, y + dy, x + dx]:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
                        break
                if ok:
                    if n == cap:
                        cap *= 2
                        ks2, vs2, us2 = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
                        ks2[:n], vs2[:n], us2[:n] = ks[:n], vs[:n], us[:n]
                        ks, vs, us = ks2, vs2, us2
                    ks[n], vs[n], us[n] = k, y, x
                    n += 1
    return ks[:n], vs[:n], us[:n]


@numba.njit(**_JIT)
def bilinear(img, v, u):  # pragma: no cover - compiled
    """(N,) float32 bilinear samples of ``img`` (H, W) at rows ``v``, columns ``u`` ((N,) float64),
    coordinates clamped to the image (edges replicated): ``scipy.ndimage.map_coordinates(img,
    [v, u], order=1, mode="nearest")``, with its double-precision sum of the four corner terms
    in its order (bit-identical; scipy's generic transform loop is several times slower)."""
    h, w = img.shape
    n = v.size
    out = np.empty(n, np.float32)
    for i in range(n):
        cv = min(max(v[i], 0.0), h - 1.0)
        cu = min(max(u[i], 0.0), w - 1.0)
        y0 = int(math.floor(cv))
        x0 = int(math.floor(cu))
        tv = cv - y0
        tu = cu - x0
        y1 = min(y0 + 1, h - 1)
        x1 = min(x0 + 1, w - 1)
        t = 0.0
        t += float(img[y0, x0]) * (1.0 - tv) * (1.0 - tu)
        t += float(img[y0, x1]) * (1.0 - tv) * tu
        t += float(img[y1, x0]) * tv * (1.0 - tu)
        t += float(img[y1, x1]) * tv * tu
        out[i] = t
    return out


@numba.njit(**_JIT)
def greedy_one_to_one(order, i, j, ni, nj):  # pragma: no cover - compiled
    """Positions (into ``order``'s pairs) of the greedy one-to-one selection: pairs
    ``(i[k], j[k])`` taken in ``order``, each kept when neither of its ends is used yet."""
    used_i = np.zeros(ni, np.bool_)
    used_j = np.zeros(nj, np.bool_)
    sel = np.empty(order.size, np.int64)
    n = 0
    for k in order:
        if not used_i[i[k]] and not used_j[j[k]]:
            used_i[i[k]] = True
            used_j[j[k]] = True
            sel[n] = k
            n += 1
    return sel[:n]


# ----------------------------------------------------------------------------- navigation filter


@numba.njit(**_JIT)
def propagate_covariance(cov, nc, r_ib, omega_b, f_b, grad, big_t, qc, inv_tau_g, inv_tau_a, u_g, u_a, decay):  # pragma: no cover
    """One covariance step of the EKF (:func:`lunarsim.nav.imu_propagation.discrete_transition`
    and ``Phi P Phi' + Qd`` on the core block, ``Phi P_cx`` on the cross-covariances of the
    clone / feature states), in one compiled call instead of ~40 small numpy operations.

    Parameters
    ----------
    cov : (n, n) covariance, core first (nc states: 15 + len(u_g[0])).
    r_ib : (3, 3) inertial_from_body at mid-group; omega_b, f_b : (3,) mean rate, specific force.
    grad : (3, 3) gravity gradient; big_t : group duration [s].
    qc : (nc,) continuous noise densities (zero for the IMU error states).
    inv_tau_g, inv_tau_a : 1 / Gauss-Markov correlation times (0: random walks).
    u_g, u_a : (3, nc - 15) input Jacobians of the IMU error states; decay : (nc - 15,) their
        F diagonal (-1 / tau of Gauss-Markov states, else 0).

    Returns the new (n, n) covariance (symmetrised).
    """
    n = cov.shape[0]
    nx = nc - 15
    f = np.zeros((nc, nc))
    # f[0:3, 0:3] = -[omega x]
    f[0, 1], f[0, 2] = omega_b[2], -omega_b[1]
    f[1, 0], f[1, 2] = -omega_b[2], omega_b[0]
    f[2, 0], f[2, 1] = omega_b[1], -omega_b[0]
    for i in range(3):
        f[i, 9 + i] = -1.0
        f[3 + i, 6 + i] = 1.0
        f[9 + i, 9 + i] = -inv_tau_g
        f[12 + i, 12 + i] = -inv_tau_a
    # f[6:9, 0:3] = -R [f x]
    sk = np.zeros((3, 3))
    sk[0, 1], sk[0, 2] = -f_b[2], f_b[1]
    sk[1, 0], sk[1, 2] = f_b[2], -f_b[0]
    sk[2, 0], sk[2, 1] = -f_b[1], f_b[0]
    for i in range(3):
        for j in range(3):
            a = 0.0
            for k in range(3):
                a += r_ib[i, k] * sk[k, j]
            f[6 + i, j] = -a
            f[6 + i, 3 + j] = grad[i, j]
            f[6 + i, 12 + j] = -r_ib[i, j]
        for j in range(nx):
            f[15 + j, 15 + j] = decay[j]
            f[i, 15 + j] = -u_g[i, j]
            a = 0.0
            for k in range(3):
                a += r_ib[i, k] * u_a[k, j]
            f[6 + i, 15 + j] = -a
    ft = f * big_t
    ft2 = ft @ ft
    phi = ft + 0.5 * ft2 + (ft2 @ ft) * (1.0 / 6.0)
    for i in range(nc):
        phi[i, i] += 1.0
    fq = f * qc.reshape(1, nc)
    qd = (fq + fq.T) * (0.5 * big_t * big_t) + (fq @ f.T) * (big_t ** 3 / 3.0)
    for i in range(nc):
        qd[i, i] += qc[i] * big_t
    out = np.empty((n, n))
    core = np.ascontiguousarray(cov[:nc, :nc])
    pc = phi @ core @ phi.T + 0.5 * (qd + qd.T)
    for i in range(nc):
        for j in range(nc):
            out[i, j] = 0.5 * (pc[i, j] + pc[j, i])
    if n > nc:
        cross = phi @ np.ascontiguousarray(cov[:nc, nc:])
        for i in range(nc):
            for j in range(n - nc):
                out[i, nc + j] = cross[i, j]
                out[nc + j, i] = cross[i, j]
        for i in range(nc, n):
            for j in range(nc, n):
                out[i, j] = 0.5 * (cov[i, j] + cov[j, i])
    return out
