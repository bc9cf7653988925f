"""Compiled kernels (numba) of the crater matcher's hypothesise-and-verify loop.

:func:`lunarsim.nav.matching._guided_pairs` and :func:`lunarsim.nav.matching._verify_pairs`
compare every hypothesis (or every first correspondence) with every candidate
correspondence: ~10^3 x 2 10^4 tests on a crowded 512^2 frame. As numpy they made a dozen
passes over (hypotheses, candidates) temporaries; here each test is one loop iteration.

The kernels make the same floating-point operations in the same order as the array
expressions they replace where the result decides anything (the agreement test of a guided
pair, its cumulative weights - a sequential sum, as ``np.cumsum`` -, a verification
residual against its tolerance), so the draws and inlier counts are those of the dense
formulation. A residual sum of :func:`verify_positions` is accumulated sequentially (numpy
sums pairwise): it may differ in the last bits, and only breaks ties between hypotheses with
equal inlier counts. Kernels are compiled on first use and cached on disk (``cache=True``);
they are serial (the callers' frames are small, and a detector thread may run beside them).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = dict(nogil=True, cache=True, fastmath=False, error_model="numpy")


@numba.njit(**_JIT)
def guided_second(first, thr, cand_d, cand_k, off_u, off_v, tol_p, rel, sep_det, w):  # pragma: no cover - compiled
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
    idx = np.empty(c, np.int64)
    csum = np.empty(c, np.float64)
    code = np.empty(c, np.uint8)
    sep = np.empty(c)
    lim = np.empty(c)
    i = 0
    while i < m:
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
        j = i
        while j < m and first[j] == a:  # every draw of this first pair
            if n > 0 and s > 0:
                t = thr[j] * s
                lo, hi = 0, n  # first position with csum > t
                while lo < hi:
                    mid = (lo + hi) // 2
                    if csum[mid] > t:
                        hi = mid
                    else:
                        lo = mid + 1
                out[j] = idx[min(lo, n - 1)]
            j += 1
        i = j
    return out


@numba.njit(**_JIT)
def verify_positions(pos_h, m, fx, fy, cx, cy, x_u, inv, cand_d, corr, tol_d, n_det):  # pragma: no cover - compiled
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
    u = np.empty(nk)
    v = np.empty(nk)
    seen = np.full(n_det, -1, np.int64)
    for h in range(nh):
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
            t = tol_d[j]
            du = u[inv[j]] - corr[j, 0]
            if not abs(du) < t:  # also NaN
                continue
            dv = v[inv[j]] - corr[j, 1]
            if not abs(dv) < t:
                continue
            r = math.hypot(du, dv)
            if r < t:
                acc += r
                d = cand_d[j]
                if seen[d] != h:
                    seen[d] = h
                    cnt += 1
        counts[h] = cnt
        ressum[h] = acc
    return counts, ressum
