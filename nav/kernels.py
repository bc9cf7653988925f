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

Navigation filter (:mod:`lunarsim.nav.ekf`): :func:`propagate_covariance` (one covariance step),
:func:`sparse_update` (a Joseph-form update whose Jacobian has few non-zero columns),
:func:`crater_los_batch` (the tight crater update of an image: prediction, gating, data
snooping, Gauss-Newton iterations) and :func:`epipolar_batch`; the numpy code of
:mod:`lunarsim.nav.ekf` / :mod:`lunarsim.nav.updates` is their reference (the same decisions,
the same numbers to rounding: the linear solves and the order of the sums differ).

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


@numba.njit(**_JIT)
def _inv_into(a, out):  # pragma: no cover - compiled
    """``out = a^-1`` (m, m) by Gauss-Jordan elimination with partial pivoting (LAPACK's
    getrf pivoting rule); False (out undefined) for an exactly singular matrix, where
    ``np.linalg.inv`` raises."""
    m = a.shape[0]
    w = a.copy()
    for i in range(m):
        for j in range(m):
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(m):
        piv = c
        best = abs(w[c, c])
        for r in range(c + 1, m):
            v = abs(w[r, c])
            if v > best:
                best, piv = v, r
        if best == 0.0 or not math.isfinite(best):
            return False
        if piv != c:
            for j in range(m):
                w[c, j], w[piv, j] = w[piv, j], w[c, j]
                out[c, j], out[piv, j] = out[piv, j], out[c, j]
        d = 1.0 / w[c, c]
        for j in range(m):
            w[c, j] *= d
            out[c, j] *= d
        for r in range(m):
            if r != c:
                f = w[r, c]
                if f != 0.0:
                    for j in range(m):
                        w[r, j] -= f * w[c, j]
                        out[r, j] -= f * out[c, j]
    return True


@numba.njit(**_JIT)
def _lu_solve(a, b):  # pragma: no cover - compiled
    """``a^-1 b`` (m, k) by Gaussian elimination with partial pivoting (a (m, m) and b (m, k)
    are left unchanged); ok False for an exactly singular ``a`` (where ``np.linalg.inv`` raises)."""
    m = a.shape[0]
    kk = b.shape[1]
    w = a.copy()
    x = b.copy()
    for c in range(m):
        piv = c
        best = abs(w[c, c])
        for r in range(c + 1, m):
            v = abs(w[r, c])
            if v > best:
                best, piv = v, r
        if best == 0.0 or not math.isfinite(best):
            return False, x
        if piv != c:
            for j in range(c, m):
                w[c, j], w[piv, j] = w[piv, j], w[c, j]
            for j in range(kk):
                x[c, j], x[piv, j] = x[piv, j], x[c, j]
        d = 1.0 / w[c, c]
        for r in range(c + 1, m):
            f = w[r, c] * d
            if f != 0.0:
                for j in range(c + 1, m):
                    w[r, j] -= f * w[c, j]
                for j in range(kk):
                    x[r, j] -= f * x[c, j]
    for c in range(m - 1, -1, -1):
        d = 1.0 / w[c, c]
        for j in range(kk):
            acc = x[c, j]
            for l in range(c + 1, m):
                acc -= w[c, l] * x[l, j]
            x[c, j] = acc * d
    return True, x


@numba.njit(**_JIT)
def _joseph_lowrank(p, left, right, ma, mb):  # pragma: no cover - compiled
    """The Joseph posterior ``P - A - A' + K S K'`` (:func:`lunarsim.nav.ekf._posterior`) of a
    Jacobian H (m, n) that is non-zero only on c columns, with ``P_c = P[:, cols]`` (n, c) and
    ``G = S^-1 H_c`` (m, c): K = ``left`` G' with ``left`` = P_c (consider rows zeroed), so
    ``A = left (G' H_c) right'`` (``right`` = P_c, ``ma = G' H_c``) and ``K S K' = left (G' S G)
    left'`` (``mb``): n^2 c work instead of n^2 m. Symmetrised."""
    n, c = left.shape
    ta = left @ ma
    tb = left @ mb
    post = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            a_ij = 0.0
            a_ji = 0.0
            b = 0.0
            for u in range(c):
                a_ij += ta[i, u] * right[j, u]
                a_ji += ta[j, u] * right[i, u]
                b += tb[i, u] * left[j, u]
            post[i, j] = p[i, j] - a_ij - a_ji + b
    out = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (post[i, j] + post[j, i])
    return out


@numba.njit(**_JIT)
def _lowrank_terms(h, g, sm):  # pragma: no cover - compiled
    """(G' H, G' S G) (c, c) of H (m, c), G = S^-1 H (m, c) and S (m, m)."""
    ma = g.T @ h
    mb = g.T @ (sm @ g)
    return ma, mb


@numba.njit(**_JIT)
def sparse_update(cov, cols, hc, rm, r, gate, consider):  # pragma: no cover - compiled
    """One Joseph-form Kalman update whose Jacobian is non-zero only on the columns ``cols``
    (:meth:`lunarsim.nav.ekf.NavigationFilter._update`, one compiled call).

    Parameters
    ----------
    cov : (n, n) prior covariance; cols : (c,) int64 columns of ``hc`` (m, c) in the state.
    rm : (m, m) noise covariance; r : (m,) innovation; gate : NIS threshold.
    consider : first consider state (Schmidt: gain rows from it on are zero), -1: none.

    Returns
    -------
    status : 0 accepted, 1 gated (NIS outside [0, gate]), 2 singular innovation covariance.
    nis : float (NaN when singular).
    cov_post : (n, n) posterior (the prior itself unless accepted).
    dx : (n,) correction (zeros unless accepted).
    """
    n = cov.shape[0]
    m, c = hc.shape
    phc = np.empty((c, m))  # the rows cols of P H'
    for i in range(c):
        for l in range(m):
            a = 0.0
            for j in range(c):
                a += cov[cols[i], cols[j]] * hc[l, j]
            phc[i, l] = a
    sm = np.empty((m, m))
    for l1 in range(m):
        for l2 in range(m):
            a = 0.0
            for j in range(c):
                a += hc[l1, j] * phc[j, l2]
            sm[l1, l2] = a + rm[l1, l2]
    dx = np.zeros(n)
    rhs = np.empty((m, c + 1))
    for l in range(m):
        rhs[l, 0] = r[l]
        for j in range(c):
            rhs[l, 1 + j] = hc[l, j]
    ok, sol = _lu_solve(sm, rhs)  # [S^-1 r, G = S^-1 H_c]
    if not ok:
        return 2, np.nan, cov, dx
    nis = 0.0
    for l in range(m):
        nis += r[l] * sol[l, 0]
    if not (0.0 <= nis <= gate):
        return 1, nis, cov, dx
    right = np.empty((n, c))
    for i in range(n):
        for j in range(c):
            right[i, j] = cov[i, cols[j]]
    left = right.copy()
    if consider >= 0:
        left[consider:] = 0.0
    g = np.ascontiguousarray(sol[:, 1:])
    hw = hc.T @ np.ascontiguousarray(sol[:, 0])  # H_c' S^-1 r
    dx = left @ hw  # K r
    ma, mb = _lowrank_terms(hc, g, sm)
    return 0, nis, _joseph_lowrank(cov, left, right, ma, mb), dx


@numba.njit(**_JIT)
def _los_predict(q, p, lm_i, uv_meas, c_cb, fx, fy, cx, cy, b_px2, sig_l2, k_obs, repeated, res, a6, rn, z):  # pragma: no cover
    """Crater line-of-sight prediction of every point (:func:`lunarsim.nav.updates.los_model`
    and the noise of :meth:`lunarsim.nav.ekf.NavigationFilter._apply_crater`): fills
    ``res`` (N, 2) = measured - predicted pixels, ``a6`` (N, 2, 6) = [d uv / d dtheta,
    d uv / d dp], ``rn`` (N, 2, 2) the noise (white pixel + landmark, or
    :func:`lunarsim.nav.updates.repeated_tie_noise` when ``repeated``), ``z`` (N,) depth."""
    x, y, zq, wq = q[0], q[1], q[2], q[3]
    r = np.empty((3, 3))
    r[0, 0], r[0, 1], r[0, 2] = 1 - 2 * (y * y + zq * zq), 2 * (x * y - wq * zq), 2 * (x * zq + wq * y)
    r[1, 0], r[1, 1], r[1, 2] = 2 * (x * y + wq * zq), 1 - 2 * (x * x + zq * zq), 2 * (y * zq - wq * x)
    r[2, 0], r[2, 1], r[2, 2] = 2 * (x * zq - wq * y), 2 * (y * zq + wq * x), 1 - 2 * (x * x + y * y)
    # m = C R' (d x_c / d L)
    m = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            a = 0.0
            for k in range(3):
                a += c_cb[i, k] * r[j, k]
            m[i, j] = a
    xb = np.empty(3)
    xc = np.empty(3)
    jp = np.zeros((2, 3))
    sk = np.empty((3, 3))
    cs = np.empty((2, 3))
    jl = np.empty((2, 3))
    for n in range(lm_i.shape[0]):
        d0, d1, d2 = lm_i[n, 0] - p[0], lm_i[n, 1] - p[1], lm_i[n, 2] - p[2]
        for j in range(3):
            xb[j] = d0 * r[0, j] + d1 * r[1, j] + d2 * r[2, j]
        for i in range(3):
            xc[i] = xb[0] * c_cb[i, 0] + xb[1] * c_cb[i, 1] + xb[2] * c_cb[i, 2]
        zz = xc[2]
        zs = 1e-9 if abs(zz) < 1e-9 else zz
        z[n] = zz
        res[n, 0] = uv_meas[n, 0] - (fx * xc[0] / zs + cx)
        res[n, 1] = uv_meas[n, 1] - (fy * xc[1] / zs + cy)
        jp[0, 0] = fx / zs
        jp[0, 2] = -fx * xc[0] / zs**2
        jp[1, 1] = fy / zs
        jp[1, 2] = -fy * xc[1] / zs**2
        # skew(x_b)
        sk[0, 0], sk[0, 1], sk[0, 2] = 0.0, -xb[2], xb[1]
        sk[1, 0], sk[1, 1], sk[1, 2] = xb[2], 0.0, -xb[0]
        sk[2, 0], sk[2, 1], sk[2, 2] = -xb[1], xb[0], 0.0
        for i in range(2):
            for j in range(3):
                a = 0.0
                b = 0.0
                for k in range(3):
                    a += jp[i, k] * m[k, j]
                    b += jp[i, k] * c_cb[k, j]
                jl[i, j] = a
                cs[i, j] = b
        for i in range(2):
            for j in range(3):
                a = 0.0
                for k in range(3):
                    a += cs[i, k] * sk[k, j]
                a6[n, i, j] = a
                a6[n, i, 3 + j] = -jl[i, j]
        s2 = sig_l2[n]
        a00 = s2 * (jl[0, 0] * jl[0, 0] + jl[0, 1] * jl[0, 1] + jl[0, 2] * jl[0, 2])
        a01 = s2 * (jl[0, 0] * jl[1, 0] + jl[0, 1] * jl[1, 1] + jl[0, 2] * jl[1, 2])
        a11 = s2 * (jl[1, 0] * jl[1, 0] + jl[1, 1] * jl[1, 1] + jl[1, 2] * jl[1, 2])
        b = b_px2[n]
        if repeated:
            kk = k_obs[n]
            f = kk * (kk - 1.0) / b
            g = 2.0 * kk - 1.0
            rn[n, 0, 0] = f * (a00 * a00 + a01 * a01) + g * a00 + b
            rn[n, 0, 1] = f * (a00 * a01 + a01 * a11) + g * a01
            rn[n, 1, 0] = f * (a01 * a00 + a11 * a01) + g * a01
            rn[n, 1, 1] = f * (a01 * a01 + a11 * a11) + g * a11 + b
        else:
            rn[n, 0, 0] = b + a00
            rn[n, 0, 1] = a01
            rn[n, 1, 0] = a01
            rn[n, 1, 1] = b + a11


@numba.njit(**_JIT)
def _los_linearise(cov, a6, rn, res, sel, h, rm, ph, sm, r_lin):  # pragma: no cover - compiled
    """Batch of the points ``sel`` (K,): H (2K, 6) on the pose columns, block-diagonal R,
    P H' (n, 2K), S = H P H' + R and the stacked residuals (2K,)."""
    n = cov.shape[0]
    k2 = 2 * sel.size
    for u in range(sel.size):
        j = sel[u]
        for i in range(2):
            for c in range(6):
                h[2 * u + i, c] = a6[j, i, c]
            r_lin[2 * u + i] = res[j, i]
    for i in range(k2):
        for l in range(k2):
            rm[i, l] = 0.0
    for u in range(sel.size):
        j = sel[u]
        for i in range(2):
            for l in range(2):
                rm[2 * u + i, 2 * u + l] = rn[j, i, l]
    for i in range(n):
        for l in range(k2):
            a = 0.0
            for c in range(6):
                a += cov[i, c] * h[l, c]
            ph[i, l] = a
    for i in range(k2):
        for l in range(k2):
            a = 0.0
            for c in range(6):
                a += h[i, c] * ph[c, l]
            sm[i, l] = a + rm[i, l]


@numba.njit(**_JIT)
def _quat_retract(q, d):  # pragma: no cover - compiled
    """:func:`lunarsim.nav.imu_propagation.quat_retract`."""
    x, y, z = d[0], d[1], d[2]
    ang = math.sqrt(x * x + y * y + z * z)
    k = 0.5 - ang * ang / 48.0 if ang < 1e-6 else math.sin(0.5 * ang) / ang
    x1, y1, z1, w1 = k * x, k * y, k * z, math.cos(0.5 * ang)
    x0, y0, z0, w0 = q[0], q[1], q[2], q[3]
    xo = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1
    yo = w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1
    zo = w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1
    wo = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1
    nq = 1.0 / math.sqrt(xo * xo + yo * yo + zo * zo + wo * wo)
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = xo * nq, yo * nq, zo * nq, wo * nq
    return out


@numba.njit(**_JIT)
def crater_los_batch(cov, q, p, lm_i, uv_meas, c_cb, fx, fy, cx, cy, b_px2, sig_l2, k_obs, repeated, gates,
                     iterations, tol, consider, min_snoop):  # pragma: no cover - compiled
    """The tight crater update of one image in one compiled call
    (:meth:`lunarsim.nav.ekf.NavigationFilter._los_batch` with the crater prediction of
    ``_apply_crater``; the numpy path is the reference): per-point 2-dof gating, data
    snooping, the iterated (Gauss-Newton) batch on the pose columns 0:6, the batch gate and the
    Joseph posterior.

    Parameters
    ----------
    cov : (n, n) prior covariance; q (4,), p (3,) nominal attitude and position (inertial).
    lm_i, uv_meas : (N, 3) inertial landmarks [m], (N, 2) measured pixels.
    c_cb : (3, 3) cam_from_body; fx, fy, cx, cy : intrinsics [px].
    b_px2, sig_l2, k_obs : (N,) white pixel variance, landmark variance [m^2], observation count.
    repeated : bool, ``crater_map_tie = "repeated"`` noise.
    gates : (2N + 1,) chi-square thresholds by dof (index = dof).
    iterations, tol : ``los_iterations``, ``los_convergence``; consider : first consider state or -1.
    min_snoop : snooping stops at this many points.

    Returns
    -------
    status : 0 no point passed its gate, 1 batch accepted, 2 batch gated.
    nis : batch NIS (NaN if not computed); k : points in the batch; n_out : snooped out.
    use : (N,) bool points of the batch; cov_post (n, n) (the prior unless accepted); dx (n,).
    """
    n = cov.shape[0]
    nn = lm_i.shape[0]
    res = np.empty((nn, 2))
    a6 = np.empty((nn, 2, 6))
    rn = np.empty((nn, 2, 2))
    z = np.empty(nn)
    _los_predict(q, p, lm_i, uv_meas, c_cb, fx, fy, cx, cy, b_px2, sig_l2, k_obs, repeated, res, a6, rn, z)
    use = np.zeros(nn, np.bool_)
    dx = np.zeros(n)
    # per-point gate on the pose block
    kk = 0
    for j in range(nn):
        s = np.empty((2, 2))
        for i in range(2):
            for l in range(2):
                acc = 0.0
                for c1 in range(6):
                    t = 0.0
                    for c2 in range(6):
                        t += cov[c1, c2] * a6[j, l, c2]
                    acc += a6[j, i, c1] * t
                s[i, l] = acc + rn[j, i, l]
        det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
        r0, r1 = res[j, 0], res[j, 1]
        nis1 = (s[1, 1] * r0 * r0 - 2 * s[0, 1] * r0 * r1 + s[0, 0] * r1 * r1) / det
        if z[j] > 0 and det > 0 and nis1 <= gates[2]:
            use[j] = True
            kk += 1
    if kk == 0:
        return 0, np.nan, 0, 0, use, cov, dx
    sel = np.flatnonzero(use)
    k2 = 2 * kk
    h = np.empty((k2, 6))
    rm = np.empty((k2, k2))
    ph = np.empty((n, k2))
    sm = np.empty((k2, k2))
    r_lin = np.empty(k2)
    _los_linearise(cov, a6, rn, res, sel, h, rm, ph, sm, r_lin)
    # data snooping (NavigationFilter._snoop) on the block-diagonal R
    keep = np.ones(kk, np.bool_)
    nk = kk
    while nk > min_snoop:
        rows = np.empty(2 * nk, np.int64)
        c = 0
        for u in range(kk):
            if keep[u]:
                rows[c], rows[c + 1] = 2 * u, 2 * u + 1
                c += 2
        ssub = np.empty((2 * nk, 2 * nk))
        rsub = np.empty((2 * nk, 1))
        for i in range(2 * nk):
            rsub[i, 0] = r_lin[rows[i]]
            for l in range(2 * nk):
                ssub[i, l] = sm[rows[i], rows[l]]
        ok, wr2 = _lu_solve(ssub, rsub)
        if not ok:
            break
        nis_b = 0.0
        for i in range(2 * nk):
            nis_b += rsub[i, 0] * wr2[i, 0]
        if nis_b <= gates[2 * nk]:
            break
        si = np.empty((2 * nk, 2 * nk))
        if not _inv_into(ssub, si):
            break
        wr = wr2[:, 0]
        best, worst = -np.inf, -1
        for u in range(nk):  # e_j = R_j w_j, C_jj = R_j (S^-1)_jj R_j
            i0 = rows[2 * u]
            r00, r01, r10, r11 = rm[i0, i0], rm[i0, i0 + 1], rm[i0 + 1, i0], rm[i0 + 1, i0 + 1]
            e0 = r00 * wr[2 * u] + r01 * wr[2 * u + 1]
            e1 = r10 * wr[2 * u] + r11 * wr[2 * u + 1]
            s00, s01, s10, s11 = si[2 * u, 2 * u], si[2 * u, 2 * u + 1], si[2 * u + 1, 2 * u], si[2 * u + 1, 2 * u + 1]
            t00, t01 = r00 * s00 + r01 * s10, r00 * s01 + r01 * s11
            t10, t11 = r10 * s00 + r11 * s10, r10 * s01 + r11 * s11
            c00, c01 = t00 * r00 + t01 * r10, t00 * r01 + t01 * r11
            c10, c11 = t10 * r00 + t11 * r10, t10 * r01 + t11 * r11
            dc = c00 * c11 - c01 * c10
            wj = (c11 * e0 * e0 - (c01 + c10) * e0 * e1 + c00 * e1 * e1) / dc
            if wj > best:
                best, worst = wj, u
        if worst < 0:  # NaN statistics: numpy's argmax would pick the first
            worst = 0
        c = 0
        for u in range(kk):
            if keep[u]:
                if c == worst:
                    keep[u] = False
                    break
                c += 1
        nk -= 1
    n_out = kk - nk
    if n_out:
        sel2 = np.empty(nk, np.int64)
        c = 0
        for u in range(kk):
            if keep[u]:
                sel2[c] = sel[u]
                c += 1
            else:
                use[sel[u]] = False
        sel = sel2
        k2 = 2 * nk
        h = np.empty((k2, 6))
        rm = np.empty((k2, k2))
        ph = np.empty((n, k2))
        sm = np.empty((k2, k2))
        r_lin = np.empty(k2)
        _los_linearise(cov, a6, rn, res, sel, h, rm, ph, sm, r_lin)
    kk = nk
    sig = np.empty(n)
    for i in range(n):
        sig[i] = math.sqrt(max(cov[i, i], 1e-300))
    right = np.ascontiguousarray(cov[:, :6])  # P H' = P[:, :6] H': K = left G', G = S^-1 H
    left = right.copy()
    if consider >= 0:
        left[consider:] = 0.0
    have_dx = False
    nis = np.nan
    last_h, last_g, last_sm = h, h, sm
    rhs = np.empty((k2, 7))
    for it in range(iterations):
        for i in range(k2):
            rhs[i, 0] = r_lin[i]
            for c in range(6):
                rhs[i, 1 + c] = h[i, c]
        ok, sol = _lu_solve(sm, rhs)  # [S^-1 r, S^-1 H]
        if not ok:
            break
        nis = 0.0
        hw = np.zeros(6)
        for i in range(k2):
            nis += r_lin[i] * sol[i, 0]
            for c in range(6):
                hw[c] += h[i, c] * sol[i, 0]
        dx_new = left @ hw  # K r = P[:, :6] H' S^-1 r (consider rows zero)
        last_h, last_g, last_sm = h, np.ascontiguousarray(sol[:, 1:]), sm
        done = False
        if have_dx:
            mx = 0.0
            for i in range(n):
                v = abs(dx_new[i] - dx[i]) / sig[i]
                if v > mx or v != v:
                    mx = v
            done = mx <= tol
        dx = dx_new
        have_dx = True
        if done or it == iterations - 1:
            break
        q_i = _quat_retract(q, dx[0:3])
        p_i = p + dx[3:6]
        _los_predict(q_i, p_i, lm_i, uv_meas, c_cb, fx, fy, cx, cy, b_px2, sig_l2, k_obs, repeated, res, a6, rn, z)
        behind = False
        for u in range(sel.size):
            if z[sel[u]] <= 0:
                behind = True
        if behind:
            break
        h = np.empty((k2, 6))
        rm = np.empty((k2, k2))
        ph = np.empty((n, k2))
        sm = np.empty((k2, k2))
        r_lin = np.empty(k2)
        _los_linearise(cov, a6, rn, res, sel, h, rm, ph, sm, r_lin)
        for i in range(k2):
            acc = 0.0
            for c in range(6):
                acc += h[i, c] * dx[c]
            r_lin[i] += acc
    ok = have_dx and 0.0 <= nis <= gates[2 * kk]
    if not ok:
        return 2, nis, kk, n_out, use, cov, dx
    ma, mb = _lowrank_terms(last_h, last_g, last_sm)
    return 1, nis, kk, n_out, use, _joseph_lowrank(cov, left, right, ma, mb), dx


@numba.njit(**_JIT)
def _cross3(a0, a1, a2, b0, b1, b2):  # pragma: no cover - compiled
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(**_JIT)
def _matrix_of_quat(q):  # pragma: no cover - compiled
    """:func:`lunarsim.nav.imu_propagation.matrix_from_quat` of one xyzw quaternion."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    r = np.empty((3, 3))
    r[0, 0], r[0, 1], r[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r[1, 0], r[1, 1], r[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r[2, 0], r[2, 1], r[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return r


@numba.njit(**_JIT)
def epipolar_batch(cov, cols, q1, p1, q2, p2, uv1, uv2, bfc, fx, fy, cx, cy, sigma_px, m1, m2, gates,
                   consider):  # pragma: no cover - compiled
    """The epipolar update of one image pair in one compiled call
    (:func:`lunarsim.nav.updates.epipolar_model`, the Jacobian's position columns taken to the
    inertial error state, per-track 1-dof gating and :func:`sparse_update` on ``cols`` =
    [pose now (6), clone (6)]; :meth:`lunarsim.nav.ekf.NavigationFilter._rel_epipolar`).

    Parameters
    ----------
    q1, p1 / q2, p2 : clone / current ``q_pf_from_body`` (4,) and planet-fixed position (3,).
    uv1, uv2 : (N, 2) pixels of the common tracks in the clone's and the current image.
    bfc : (3, 3) body_from_cam; m1, m2 : (3, 3) ``pf_from_inertial`` at the two times.
    gates : chi-square thresholds by dof (index = dof, up to N).

    Returns
    -------
    status : -1 no track passed its gate, else that of :func:`sparse_update` (0 accepted).
    nis, k (tracks in the batch), cov_post, dx.
    """
    n_tr = uv1.shape[0]
    r1, r2 = _matrix_of_quat(q1), _matrix_of_quat(q2)
    b0, b1, b2 = p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    d0, d1, d2 = b0 / nb, b1 / nb, b2 / nb
    y = np.empty(n_tr)
    jac = np.zeros((n_tr, 12))
    var = np.empty(n_tr)
    c1 = np.empty(3)
    c2 = np.empty(3)
    aa = np.empty(3)
    bb = np.empty(3)
    w2 = np.empty(3)
    w1 = np.empty(3)
    dd = np.empty(3)
    for t in range(n_tr):
        xc1 = ((uv1[t, 0] - cx) / fx, (uv1[t, 1] - cy) / fy, 1.0)
        xc2 = ((uv2[t, 0] - cx) / fx, (uv2[t, 1] - cy) / fy, 1.0)
        for i in range(3):
            c1[i] = xc1[0] * bfc[i, 0] + xc1[1] * bfc[i, 1] + xc1[2] * bfc[i, 2]
            c2[i] = xc2[0] * bfc[i, 0] + xc2[1] * bfc[i, 1] + xc2[2] * bfc[i, 2]
        for i in range(3):
            aa[i] = c1[0] * r1[i, 0] + c1[1] * r1[i, 1] + c1[2] * r1[i, 2]
            bb[i] = c2[0] * r2[i, 0] + c2[1] * r2[i, 1] + c2[2] * r2[i, 2]
        x0, x1, x2 = _cross3(d0, d1, d2, aa[0], aa[1], aa[2])  # d x a
        y[t] = bb[0] * x0 + bb[1] * x1 + bb[2] * x2
        e0, e1, e2 = _cross3(bb[0], bb[1], bb[2], d0, d1, d2)  # b x d
        for i in range(3):
            w2[i] = x0 * r2[0, i] + x1 * r2[1, i] + x2 * r2[2, i]  # (d x a) R2
            w1[i] = e0 * r1[0, i] + e1 * r1[1, i] + e2 * r1[2, i]  # (b x d) R1
        jac[t, 0], jac[t, 1], jac[t, 2] = _cross3(c2[0], c2[1], c2[2], w2[0], w2[1], w2[2])
        jac[t, 6], jac[t, 7], jac[t, 8] = _cross3(c1[0], c1[1], c1[2], w1[0], w1[1], w1[2])
        f0, f1, f2 = _cross3(aa[0], aa[1], aa[2], bb[0], bb[1], bb[2])  # a x b
        fd = f0 * d0 + f1 * d1 + f2 * d2
        dd[0], dd[1], dd[2] = (f0 - fd * d0) / nb, (f1 - fd * d1) / nb, (f2 - fd * d2) / nb
        for i in range(3):  # position columns to the inertial error: dp_pf = M dp_i
            jac[t, 9 + i] = dd[0] * m1[0, i] + dd[1] * m1[1, i] + dd[2] * m1[2, i]
            jac[t, 3 + i] = -dd[0] * m2[0, i] - dd[1] * m2[1, i] - dd[2] * m2[2, i]
        g = 0.0
        for k in range(2):
            s_k = 1.0 / fx if k == 0 else 1.0 / fy
            g1 = (w1[0] * bfc[0, k] + w1[1] * bfc[1, k] + w1[2] * bfc[2, k]) * s_k
            g2 = (w2[0] * bfc[0, k] + w2[1] * bfc[1, k] + w2[2] * bfc[2, k]) * s_k
            g += g1 * g1 + g2 * g2
        var[t] = sigma_px**2 * g
    # per-track gate: res^2 / (J P_cc J' + var)
    c = cols.size
    pcc = np.empty((c, c))
    for i in range(c):
        for j in range(c):
            pcc[i, j] = cov[cols[i], cols[j]]
    use = np.zeros(n_tr, np.bool_)
    k = 0
    for t in range(n_tr):
        acc = 0.0
        for i in range(c):
            s = 0.0
            for j in range(c):
                s += jac[t, j] * pcc[j, i]
            acc += s * jac[t, i]
        if y[t] * y[t] / (acc + var[t]) <= gates[1]:
            use[t] = True
            k += 1
    if k == 0:
        return -1, np.nan, 0, cov, np.zeros(cov.shape[0])
    hc = np.empty((k, c))
    rm = np.zeros((k, k))
    r = np.empty(k)
    u = 0
    for t in range(n_tr):
        if use[t]:
            for i in range(c):
                hc[u, i] = jac[t, i]
            rm[u, u] = var[t]
            r[u] = -y[t]
            u += 1
    status, nis, cov_post, dx = sparse_update(cov, cols, hc, rm, r, gates[k], consider)
    return status, nis, k, cov_post, dx


@numba.njit(**_JIT)
def _gravity(x, y, z, gm, j2, radius, use_j2):  # pragma: no cover - compiled
    """:func:`lunarsim.nav.imu_propagation._gravity1` (point mass + optional J2)."""
    r2 = x * x + y * y + z * z
    rn = math.sqrt(r2)
    k0 = -gm / (r2 * rn)
    gx, gy, gz = k0 * x, k0 * y, k0 * z
    if use_j2:
        z2 = z * z / r2
        k = 1.5 * j2 * gm * radius**2 / (r2 * r2 * rn)
        c = k * (5.0 * z2 - 1.0)
        gx, gy, gz = gx + c * x, gy + c * y, gz + c * z - 2.0 * k * z
    return gx, gy, gz


@numba.njit(**_JIT)
def propagate_step(cov, nc, q, p, v, dtheta, dv, dt, gm, j2, radius, use_j2, qc, sf_g, sf_a, sf_corr_s,
                   inv_tau_g, inv_tau_a, sc_g, sc_a, decay, big_t):  # pragma: no cover - compiled
    """One propagation step of the EKF in one call
    (:meth:`lunarsim.nav.ekf.NavigationFilter._step` after the IMU slice): the nominal state by
    :func:`lunarsim.nav.imu_propagation.integrate_group` (same operations), the mid-step
    attitude, mean rate and specific force, the IMU error input Jacobians
    (:meth:`~lunarsim.nav.imu_propagation.ImuErrorLayout.input_jacobians`: scatter ``sc_g`` /
    ``sc_a`` (3, k) int64 rows, columns, sources), the gravity gradient, the scale-factor
    inflation of the bias densities and :func:`propagate_covariance`.

    Parameters
    ----------
    dtheta, dv : (K, 3) corrected increments; dt : (K,) durations [s] (K >= 1).
    gm, j2, radius, use_j2 : the body's gravity; qc : (nc,) densities (copied when inflated).
    big_t : the step's duration [s] (mean rate, specific force and the covariance step).

    Returns (q, p, v, cov) at the end of the step.
    """
    x0, y0, z0, w0 = q[0], q[1], q[2], q[3]
    n = dt.size
    sx = sy = sz = 0.0
    px = py = pz = 0.0
    wt = wt2 = tau = 0.0
    wbx = wby = wbz = 0.0
    fbx = fby = fbz = 0.0
    for k in range(n):
        ax, ay, az = dtheta[k, 0], dtheta[k, 1], dtheta[k, 2]
        ux, uy, uz = dv[k, 0], dv[k, 1], dv[k, 2]
        wbx += ax
        wby += ay
        wbz += az
        fbx += ux
        fby += uy
        fbz += uz
        tx, ty, tz = 2.0 * (y0 * uz - z0 * uy), 2.0 * (z0 * ux - x0 * uz), 2.0 * (x0 * uy - y0 * ux)
        sx += ux + w0 * tx + y0 * tz - z0 * ty
        sy += uy + w0 * ty + z0 * tx - x0 * tz
        sz += uz + w0 * tz + x0 * ty - y0 * tx
        d = dt[k]
        tau += d
        w = 0.5 * (d + dt[k + 1]) if k + 1 < n else 0.5 * d
        px, py, pz = px + w * sx, py + w * sy, pz + w * sz
        wt += w * tau
        wt2 += w * tau * tau
        a2 = ax * ax + ay * ay + az * az
        if a2 < 1e-4:
            sh = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
            ch = 1.0 - a2 / 8.0 + a2 * a2 / 384.0
        else:
            ang = math.sqrt(a2)
            sh, ch = math.sin(0.5 * ang) / ang, math.cos(0.5 * ang)
        x1, y1, z1, w1 = sh * ax, sh * ay, sh * az, ch
        x0, y0, z0, w0 = (
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
        )
    nq = 1.0 / math.sqrt(x0 * x0 + y0 * y0 + z0 * z0 + w0 * w0)
    q_end = np.empty(4)
    q_end[0], q_end[1], q_end[2], q_end[3] = x0 * nq, y0 * nq, z0 * nq, w0 * nq
    wsum = tau - 0.5 * dt[0]
    c0 = 0.5 * dt[0] + wsum
    bx, by, bz = p[0] + v[0] * c0 + px, p[1] + v[1] * c0 + py, p[2] + v[2] * c0 + pz
    g0x, g0y, g0z = _gravity(p[0], p[1], p[2], gm, j2, radius, use_j2)
    g1x, g1y, g1z = _gravity(bx + g0x * wt, by + g0y * wt, bz + g0z * wt, gm, j2, radius, use_j2)
    inv2 = 1.0 / (2.0 * tau)
    dgx, dgy, dgz = (g1x - g0x) * inv2, (g1y - g0y) * inv2, (g1z - g0z) * inv2
    p_end = np.empty(3)
    v_end = np.empty(3)
    p_end[0] = bx + g0x * wt + dgx * wt2
    p_end[1] = by + g0y * wt + dgy * wt2
    p_end[2] = bz + g0z * wt + dgz * wt2
    v_end[0] = v[0] + sx + g0x * tau + dgx * (tau * tau)
    v_end[1] = v[1] + sy + g0y * tau + dgy * (tau * tau)
    v_end[2] = v[2] + sz + g0z * tau + dgz * (tau * tau)
    # mid-step attitude (the shorter arc), mean rate and specific force
    sgn = 1.0 if q[0] * q_end[0] + q[1] * q_end[1] + q[2] * q_end[2] + q[3] * q_end[3] >= 0 else -1.0
    qm = np.empty(4)
    for i in range(4):
        qm[i] = q[i] + sgn * q_end[i]
    nm = 1.0 / math.sqrt(qm[0] * qm[0] + qm[1] * qm[1] + qm[2] * qm[2] + qm[3] * qm[3])
    for i in range(4):
        qm[i] *= nm
    r_mid = _matrix_of_quat(qm)
    inv_t = 1.0 / big_t
    w_b = np.empty(3)
    f_b = np.empty(3)
    w_b[0], w_b[1], w_b[2] = wbx * inv_t, wby * inv_t, wbz * inv_t
    f_b[0], f_b[1], f_b[2] = fbx * inv_t, fby * inv_t, fbz * inv_t
    nx = nc - 15
    u_g = np.zeros((3, nx))
    u_a = np.zeros((3, nx))
    for j in range(sc_g.shape[1]):
        src = sc_g[2, j]
        u_g[sc_g[0, j], sc_g[1, j]] = 1.0 if src == 3 else w_b[src]
    for j in range(sc_a.shape[1]):
        src = sc_a[2, j]
        u_a[sc_a[0, j], sc_a[1, j]] = 1.0 if src == 3 else f_b[src]
    pmx, pmy, pmz = 0.5 * (p[0] + p_end[0]), 0.5 * (p[1] + p_end[1]), 0.5 * (p[2] + p_end[2])
    r2 = pmx * pmx + pmy * pmy + pmz * pmz
    kg = gm / (r2 * math.sqrt(r2))
    pm = (pmx, pmy, pmz)
    grad = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            grad[i, j] = (3.0 * kg / r2) * pm[i] * pm[j] - (kg if i == j else 0.0)
    if sf_g != 0.0 or sf_a != 0.0:
        qc = qc.copy()
        a = sf_g * math.sqrt(w_b[0] * w_b[0] + w_b[1] * w_b[1] + w_b[2] * w_b[2])
        b = sf_a * math.sqrt(f_b[0] * f_b[0] + f_b[1] * f_b[1] + f_b[2] * f_b[2])
        for i in range(3):
            qc[9 + i] += 2.0 * a**2 / sf_corr_s
            qc[12 + i] += 2.0 * b**2 / sf_corr_s
    cov_new = propagate_covariance(cov, nc, r_mid, w_b, f_b, grad, big_t, qc, inv_tau_g, inv_tau_a, u_g, u_a, decay)
    return q_end, p_end, v_end, cov_new
