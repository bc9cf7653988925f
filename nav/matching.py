"""Crater matching to the catalog and the absolute position (and attitude) fix.

Given one frame's detections, the catalog rim ellipses in a site frame
(:class:`lunarsim.render.labels.CraterGeometry`), the camera model and a predicted pose with
its uncertainty:

1. **Search-space reduction.** Every catalog crater is projected with the predicted pose
   (exact image conic of its rim, :func:`lunarsim.render.labels.image_conics`). Only craters
   in front of the camera, predicted inside the image grown by the uncertainty region and at
   least ``min_diameter_px`` across are kept. A detection and a catalog crater are a candidate
   correspondence when the predicted centre lies within ``search_k`` sigma of the detection
   (sigma = f sqrt(sigma_pos^2 / range^2 + sigma_att^2) pixels) and their radii agree to a
   factor ``radius_ratio_max``. Conics are computed only for craters a conservative bound
   (:func:`_may_be_searched`) does not rule out, pairs are found with k-d trees
   (:func:`_candidates`).
2. **Crater-centre correction.** Under perspective the centre of the rim's image ellipse is
   not the image of the crater centre. The offset predicted by the conic (ellipse centre minus
   projected 3-D centre) is subtracted from each detected centre, so that the measurements
   are images of known 3-D points. It is recomputed at every refined pose.
3. **Hypothesise and verify.** Random minimal sets of two correspondences (distinct
   detections and craters; the second drawn among those whose image offset agrees with the
   first's, :func:`_guided_pairs`) give a position hypothesis with the predicted attitude (the point
   closest to the two bearing lines); hypotheses outside the position prior are dropped; each
   is verified by reprojecting all candidates and counting detections that land within
   ``inlier_px + inlier_rel * r``. The best one (most inliers, then least residual) wins.
   False detections and catalog gaps only lower the count of a hypothesis. The draws and the
   verification run as compiled loops (:mod:`lunarsim.nav.kernels`) with the decisions of the
   dense formulation; with ``stop_confidence`` > 0 the loop ends early once an all-inlier
   set has been drawn with that confidence (RANSAC bound, :func:`_draws_needed`).
4. **Absolute measurement.** Non-linear least squares on the reprojection of the corrected
   centres: position and attitude (6 dof) with at least ``min_inliers_attitude`` matches,
   else position only. Verification and refinement alternate ``refine_rounds`` times (and on
   while the matches change); the verification gate grows with the estimated noise
   (``inlier_k_sigma``) so that noisy centres are not truncated.
5. **Covariance and quality.** A measurement model, :func:`fix_covariance`: pixel noise
   estimated from the residuals with the degrees-of-freedom correction (floored at
   ``centre_sigma_px``), catalog position error ``catalog_sigma_m``, a common detector centre
   bias ``centre_bias_px`` and, for position-only fixes, the attitude prior, propagated through
   the projection Jacobian (sandwich covariance of the least-squares fix). Fixes from fewer than
   ``min_matches_good`` matches, with a geometric dilution of precision above ``max_gdop``,
   a pixel noise above ``max_sigma_px`` or farther from the prediction than the prior allows
   (``max_prior_nees``) are ``weak`` (flagged, or rejected with ``weak_fixes = "reject"``). Checked by a NEES test
   over Monte Carlo runs (tests/nav/test_fix_consistency.py).

All image measurements are undistorted first (:meth:`Camera.undistort`), so the geometry is
that of the pinhole camera.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from lunarsim.errors import InputError

from .config import MatchConfig
from .detections import CraterDetections

log = logging.getLogger(__name__)


@dataclass
class MatchResult:
    """Matches and the absolute fix of one frame.

    Attributes
    ----------
    det_index, catalog_index : (K,) int64
        Matched detection rows and catalog rows (of the geometry given).
    catalog_id : (N,) int64
        Per detection: the matched catalog id, -1 where unmatched.
    outlier : (N,) bool
        Detections that had candidates but were rejected by the verification.
    success : bool
        A fix was computed (at least ``min_inliers`` matches).
    position_site : (3,) float64 or None
        Camera centre [m], site frame.
    site_from_cam : Rotation or None
        Attitude (estimated when ``attitude_estimated``, else the prediction).
    covariance : (3, 3) or (6, 6) float64 or None
        Of (position [m]) or (position [m], attitude error rotation vector in the camera
        frame [rad]).
    residual_rms_px : float
    quality : str
        ``good``, or ``weak`` (fewer than ``min_matches_good`` matches or a geometric dilution
        of precision above ``max_gdop``; ``quality_reason`` says which); "" without a fix.
    sigma_px : float
        Pixel noise of the measurement model (estimated from the residuals, floored) [px].
    dof : int
        Degrees of freedom of the residuals, 2 n_matches - n_parameters.
    gdop : float
        sqrt(trace((J^T J)^-1)_pos) in units of range / fx: position sigma [m] per pixel of
        noise, in ground footprints of one pixel.
    time_s : float
    n_candidates : int
        Candidate correspondences after search-space reduction.
    """

    det_index: np.ndarray
    catalog_index: np.ndarray
    catalog_id: np.ndarray
    outlier: np.ndarray
    success: bool
    position_site: np.ndarray | None = None
    site_from_cam: Rotation | None = None
    covariance: np.ndarray | None = None
    attitude_estimated: bool = False
    residual_rms_px: float = math.nan
    time_s: float = math.nan
    n_candidates: int = 0
    reason: str = ""
    extra: dict = field(default_factory=dict)
    quality: str = ""
    quality_reason: str = ""
    sigma_px: float = math.nan
    dof: int = 0
    gdop: float = math.nan

    @property
    def n_matches(self) -> int:
        return int(self.det_index.size)

    def identified(self, detections: CraterDetections) -> CraterDetections:
        """The detections with ``catalog_id`` set from the matches (for scoring)."""
        t = detections.to_table()
        t["catalog_id"] = self.catalog_id
        return CraterDetections(**t)


def centre_points(geom, depth_fraction: float) -> np.ndarray:
    """The 3-D point (frame of ``geom``) a detected crater centre images: the rim centre
    lowered into the bowl by ``depth_fraction`` of the crater's current depth
    (``MatchConfig.centre_depth_fraction``; 0 or no depths: the rim centre)."""
    x = geom.center_site
    if depth_fraction > 0 and geom.depth_to_diameter is not None:
        fresh_d = 2.0 * np.sqrt(geom.a_m * geom.b_m) / (1.0 if geom.crest_scale is None else geom.crest_scale)
        depth = np.nan_to_num(geom.depth_to_diameter * fresh_d)
        x = x - depth_fraction * depth[:, None] * geom.up_site
    return x


def _pinhole_predictions(geom, camera, pose, keep=None):
    """Predicted ellipse centre, projected 3-D centre, radius [px] and range [m] (pinhole).

    ``keep`` : (K,) bool, optional
        Craters whose image conic is computed; the others get NaN ellipses and ``ok`` False
        (their centres and ranges are still given).
    """
    from lunarsim.render.labels import ellipse_from_conic, image_conics

    p_cam = pose.cam_from_site(geom.center_site)
    rng_m = np.linalg.norm(p_cam, axis=1)
    front = p_cam[:, 2] > 0
    ctr = camera.project_pinhole(p_cam)
    sub = geom if keep is None else geom.subset(np.flatnonzero(keep))
    with np.errstate(invalid="ignore", divide="ignore"):
        e = ellipse_from_conic(image_conics(sub, camera, pose))
    ell = np.stack([e["u"], e["v"]], 1)
    r = np.sqrt(e["a"] * e["b"])
    if keep is not None:
        ell_all, r_all = np.full((len(geom), 2), np.nan), np.full(len(geom), np.nan)
        ell_all[keep], r_all[keep] = ell, r
        ell, r = ell_all, r_all
    ok = front & np.all(np.isfinite(ell), axis=1) & np.isfinite(r) & np.all(np.isfinite(ctr), axis=1)
    return ell, ctr, r, rng_m, ok


def _may_be_searched(geom, camera, pose, margin_px: np.ndarray, min_diameter_px: float) -> np.ndarray:
    """(K,) bool: craters that can pass the search-space test (a superset of those that do).

    A rim point X = C + D (|D| <= A, A the larger semi-axis) images within
    ``B = f A (1 + |c_xy| / c_z) / (c_z - A)`` pixels of the image of the centre C (camera
    coordinates c, c_z > A), so the rim's image ellipse - its centre, and its semi-axes - lie
    within B of it. Craters whose centre image is farther than ``margin + B`` outside the image,
    or with ``2 B`` below ``min_diameter_px``, are left out before their conics are computed;
    craters with c_z <= A are kept (no bound: the exact test decides).
    """
    c = pose.cam_from_site(geom.center_site)
    a = np.maximum(geom.a_m, geom.b_m)
    f = max(camera.fx, camera.fy)
    with np.errstate(invalid="ignore", divide="ignore"):
        near = ~(c[:, 2] > 1.001 * a + 1e-9)
        zc = np.where(near, 1.0, c[:, 2])
        b = f * a * (1.0 + np.hypot(c[:, 0], c[:, 1]) / zc) / np.where(near, 1.0, zc - a)
        u, v = camera.fx * c[:, 0] / zc + camera.cx, camera.fy * c[:, 1] / zc + camera.cy
        g = margin_px + b + 1.0
        inside = (u > -g) & (u < camera.width - 1 + g) & (v > -g) & (v < camera.height - 1 + g)
    return near | (inside & (2.0 * b + 1.0 >= min_diameter_px))


def _candidates(det_px, det_r, ell, r_pred, search_px, ratio_max: float):
    """Candidate correspondences: pairs (detection i, crater j) with
    ``|det_i - ell_j| < search_px_j + det_r_i / 2`` and radius ratio within ``ratio_max``.

    Found with k-d trees (pairs within the largest reach), then tested with the exact
    expressions. Returns ``(cand_d, cand_j)`` sorted by
    detection, then crater (the order of ``np.nonzero`` on the dense test).
    """
    from scipy.spatial import cKDTree

    if len(ell) == 0 or len(det_px) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    reach = float(np.max(search_px)) + 0.5 * float(np.max(det_r))
    near = cKDTree(det_px).sparse_distance_matrix(cKDTree(ell), reach * (1.0 + 1e-9) + 1e-9, output_type="ndarray")
    d, j = near["i"].astype(np.int64), near["j"].astype(np.int64)
    dist = np.hypot(det_px[d, 0] - ell[j, 0], det_px[d, 1] - ell[j, 1])
    ratio = det_r[d] / r_pred[j]
    ok = (dist < search_px[j] + 0.5 * det_r[d]) & (ratio < ratio_max) & (ratio > 1.0 / ratio_max)
    d, j = d[ok], j[ok]
    order = np.lexsort((j, d))
    return d[order], j[order]


def _bearings(points_px: np.ndarray, camera, site_from_cam: Rotation) -> np.ndarray:
    d = np.column_stack([(points_px[:, 0] - camera.cx) / camera.fx, (points_px[:, 1] - camera.cy) / camera.fy,
                         np.ones(len(points_px))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return site_from_cam.apply(d)


def _project(points_site: np.ndarray, camera, site_from_cam: Rotation, position: np.ndarray) -> np.ndarray:
    return _project_m(points_site, camera, site_from_cam.as_matrix(), position)


def _project_m(points_site: np.ndarray, camera, site_from_cam: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Pinhole projection with the rotation as a (3, 3) matrix site_from_cam."""
    p = (points_site - position) @ site_from_cam  # = R^T (X - c) per row
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
        return np.column_stack([camera.fx * p[:, 0] / z + camera.cx, camera.fy * p[:, 1] / z + camera.cy])


def _one_to_one(cand_d, cand_k, res, ok):
    """Greedy one-to-one selection of inlier pairs by increasing residual."""
    idx = np.flatnonzero(ok)
    idx = idx[np.lexsort((cand_k[idx], cand_d[idx], res[idx]))]
    used_d, used_k, sel = set(), set(), []
    for j in idx:
        if cand_d[j] not in used_d and cand_k[j] not in used_k:
            used_d.add(int(cand_d[j]))
            used_k.add(int(cand_k[j]))
            sel.append(j)
    return np.asarray(sel, dtype=np.int64)


def _chunks() -> int:
    """Work units of the parallel matching kernels: 4 per numba thread (load balance)."""
    import numba

    return 4 * numba.get_num_threads()


#: Draws of the hypothesise-and-verify loop are made, verified and checked for the early stop
#: in blocks of this many.
_DRAW_BLOCK = 64


def _guided_pairs(rng, n: int, cand_d, cand_k, det_px, ell, tol, rng_m, position_sigma_m: float,
                  attitude_sigma_rad: float, k: float, radius_px=None):
    """All blocks of :func:`_guided_pair_blocks`, concatenated: ``(a, b)``, (M,) int64 each."""
    blocks = list(_guided_pair_blocks(rng, n, cand_d, cand_k, det_px, ell, tol, rng_m, position_sigma_m,
                                      attitude_sigma_rad, k, radius_px=radius_px))
    return tuple(np.concatenate([x[i] for x in blocks]) if blocks else np.zeros(0, np.int64) for i in (0, 1))


def _guided_pair_blocks(rng, n: int, cand_d, cand_k, det_px, ell, tol, rng_m, position_sigma_m: float,
                        attitude_sigma_rad: float, k: float, radius_px=None, block: int = _DRAW_BLOCK):
    """``n`` minimal sets (a, b) of candidate correspondences (distinct detections and craters).

    Both are drawn with the weight radius / (candidates of its detection): a detection is
    picked in proportion to its radius (``radius_px``, uniform without), then one of its
    candidates uniformly, so distinctive detections (large craters, which the radius test
    leaves few candidates) lead. The second is drawn among the candidates whose image offset
    (detection minus predicted centre) agrees with the first's: under the prior a pose error
    moves all predictions by nearly one common shift, plus a scale change (range error, at
    most k sigma_pos / range) and a roll (k sigma_att) growing with the distance between the
    two detections. Two correct correspondences always pass, so the draw keeps every
    hypothesis uniform sampling can make while drawing a wrong second one far less often
    (in a crowded crater field uniform pairs are almost never both right).

    The agreement tests, the cumulative weights and the inverse-CDF draw of the second pair run
    in a compiled kernel (:func:`lunarsim.nav.kernels.guided_second`: once per distinct
    first pair, the draws that repeat it bisect its cumulative weights), with the same
    arithmetic and random numbers as the dense formulation over all pairs.

    All random numbers are drawn at the call (the first pairs, then one uniform number per draw
    in chunks of ``_DRAW_BLOCK``); the second pairs are computed ``block`` draws at a time as
    the iterator is consumed, so a caller that stops early skips their cost, and the draws do
    not depend on ``block``.

    Returns
    -------
    iterator of (a, b), (M,) int64 each
        Per block of draws: indices into the candidate pairs, M <= the block's draws (first
        pairs without a compatible second one are dropped).
    """
    from .kernels import guided_second

    npair = cand_d.size
    off = det_px[cand_d] - ell[cand_k, :2]
    rel = k * np.hypot(position_sigma_m / np.maximum(rng_m[cand_k], 1e-9), attitude_sigma_rad)
    per_det = np.bincount(cand_d, minlength=int(cand_d.max()) + 1)[cand_d]
    size = np.ones(npair) if radius_px is None else np.maximum(np.asarray(radius_px, dtype=np.float64)[cand_d], 1e-6)
    w = size / per_det
    a = rng.choice(npair, size=n, p=w / w.sum())
    thr = np.concatenate([rng.random(min(_DRAW_BLOCK, n - s0)) for s0 in range(0, n, _DRAW_BLOCK)])
    sep = np.hypot(det_px[None, :, 0] - det_px[:, None, 0], det_px[None, :, 1] - det_px[:, None, 1])
    args = (np.ascontiguousarray(cand_d, dtype=np.int64), np.ascontiguousarray(cand_k, dtype=np.int64),
            np.ascontiguousarray(off[:, 0]), np.ascontiguousarray(off[:, 1]),
            np.ascontiguousarray(tol[cand_d], dtype=np.float64), rel, sep, w)

    def blocks():
        for s0 in range(0, n, block):
            aa = a[s0:s0 + block]
            order = np.argsort(aa, kind="stable")
            second = np.empty(aa.size, np.int64)
            second[order] = guided_second(aa[order], thr[s0:s0 + block][order], *args, _chunks())
            has = second >= 0
            yield aa[has].astype(np.int64), second[has]

    return blocks()


def _draws_needed(inliers: int, n_det: int, confidence: float, iterations: int) -> int:
    """Draws after which the hypothesise-and-verify loop stops (``MatchConfig.stop_confidence``).

    A minimal set is two correspondences; with an inlier share ``e = inliers / n_det`` (the
    best hypothesis so far, a lower bound) a uniform draw is all-inlier with probability
    ``e^2``, so ``log(1 - confidence) / log(1 - e^2)`` draws hold one with that confidence
    (the guided draw of the second correspondence only raises the chance). ``confidence`` 0:
    never stop early (``iterations``).
    """
    if not confidence > 0 or n_det <= 0:
        return iterations
    e2 = min(inliers / n_det, 1.0) ** 2
    if e2 >= 1.0:
        return 0
    if e2 <= 0.0:
        return iterations
    return min(iterations, math.ceil(math.log(1.0 - confidence) / math.log(1.0 - e2)))


def _position_hypotheses(a, b, corr_pairs, cand_k, x_site, camera, r_pred: Rotation, c_pred, gate: float):
    """(H, 3) camera centres [m] of minimal sets (a, b), with the predicted attitude.

    Each is the point closest to the two bearing lines through the craters' 3-D points; sets
    whose lines are (nearly) parallel or whose point lies farther than ``gate`` [m] from the
    predicted position ``c_pred`` are dropped.
    """
    if a.size == 0:
        return np.zeros((0, 3))
    ba = _bearings(corr_pairs[a], camera, r_pred)
    bb = _bearings(corr_pairs[b], camera, r_pred)
    eye = np.eye(3)
    pa = eye - ba[:, :, None] * ba[:, None, :]
    pb = eye - bb[:, :, None] * bb[:, None, :]
    lhs = pa + pb
    rhs = np.einsum("hij,hj->hi", pa, x_site[cand_k[a]]) + np.einsum("hij,hj->hi", pb, x_site[cand_k[b]])
    well = np.abs(np.linalg.det(lhs)) > 1e-6
    pos_h = np.linalg.solve(np.where(well[:, None, None], lhs, eye), np.where(well[:, None], rhs, 0.0)[..., None])[..., 0]
    keep = well & (np.linalg.norm(pos_h - c_pred, axis=1) < gate)
    return pos_h[keep]


def _so3_right_jacobian(phi: np.ndarray) -> np.ndarray:
    """J_r(phi): Exp(phi + d) ~ Exp(phi) Exp(J_r(phi) d)."""
    t = float(np.linalg.norm(phi))
    k = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if t < 1e-8:
        return np.eye(3) - 0.5 * k
    return np.eye(3) - (1 - math.cos(t)) / t**2 * k + (t - math.sin(t)) / t**3 * (k @ k)


def _so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix Exp(phi) (Rodrigues), as Rotation.from_rotvec(phi).as_matrix()."""
    t = float(np.linalg.norm(phi))
    k = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if t < 1e-8:
        return np.eye(3) + k
    return np.eye(3) + math.sin(t) / t * k + (1 - math.cos(t)) / t**2 * (k @ k)


def _refine(x_site, meas_px, camera, r0: Rotation, c0: np.ndarray, six_dof: bool):
    """Least-squares pose from 3-D points and their (pinhole) image points.

    Parameters: camera centre offset from ``c0`` [m] and, for 6 dof, the rotation vector
    ``phi`` of ``site_from_cam = r0 * Exp(phi)`` [rad]; analytic Jacobian, rotations as matrices.
    """
    m0 = r0.as_matrix()

    def unpack(x):
        return (m0 @ _so3_exp(x[3:]) if six_dof else m0), c0 + x[:3]

    def fun(x):
        m, c = unpack(x)
        return (_project_m(x_site, camera, m, c) - meas_px).ravel()

    def jac(x):  # d(u, v)/dc = -d(u, v)/dX; the rotation through the right Jacobian of SO(3)
        m, c = unpack(x)
        jx, jt = _point_jacobians_m(x_site, camera, m, c)
        j = -jx.reshape(-1, 3)
        if six_dof:
            j = np.hstack([j, jt.reshape(-1, 3) @ _so3_right_jacobian(x[3:])])
        return j

    x0 = np.zeros(6 if six_dof else 3)
    rng_m = float(np.median(np.linalg.norm(x_site - c0, axis=1)))
    scale = np.r_[np.full(3, max(rng_m, 1.0) / camera.fx), np.full(3 if six_dof else 0, 1.0 / camera.fx)]
    sol = least_squares(fun, x0, jac=jac, x_scale=scale, method="lm" if meas_px.size >= x0.size else "trf")
    r = r0 * Rotation.from_rotvec(sol.x[3:]) if six_dof else r0
    res = sol.fun.reshape(-1, 2)
    return r, c0 + sol.x[:3], sol.jac, res


def match_craters(detections: CraterDetections, geom, camera, pose_pred, *, position_sigma_m: float,
                  attitude_sigma_rad: float, config: MatchConfig | None = None, rng=None) -> MatchResult:
    """Match detections to catalog craters and compute the absolute pose fix.

    Parameters
    ----------
    detections : CraterDetections
        Rim ellipses in the (distorted) image.
    geom : lunarsim.render.labels.CraterGeometry
        Catalog rim ellipses in the site frame of ``pose_pred``.
    camera : lunarsim.render.camera.Camera
    pose_pred : lunarsim.render.camera.Pose
        Predicted camera pose (site frame).
    position_sigma_m : float
        1-sigma position uncertainty of the prediction (per axis) [m].
    attitude_sigma_rad : float
        1-sigma attitude uncertainty [rad].
    config : MatchConfig, optional
    rng : numpy Generator or seed, optional
        Draws of the hypothesise-and-verify loop (derive it from
        ``lunarsim.rng.rng_for(seed, "nav.match", frame)``).

    Returns
    -------
    MatchResult
    """
    t0 = time.perf_counter()
    cfg = config if config is not None else MatchConfig()
    rng = np.random.default_rng(rng)
    if not (position_sigma_m >= 0 and attitude_sigma_rad >= 0):
        raise InputError(f"position_sigma_m = {position_sigma_m!r}, attitude_sigma_rad = {attitude_sigma_rad!r}: expected >= 0")
    n = len(detections)
    empty = np.zeros(0, np.int64)

    def fail(reason, n_cand=0):
        return MatchResult(empty, empty, np.full(n, -1, np.int64), np.zeros(n, bool), False, time_s=time.perf_counter() - t0,
                           n_candidates=n_cand, reason=reason)

    if n == 0 or len(geom) == 0:
        return fail("no detections" if n == 0 else "empty catalog")
    # -- 1. search-space reduction
    rng0 = np.linalg.norm(geom.center_site - pose_pred.position_site, axis=1)
    sig_px = camera.fx * np.sqrt((position_sigma_m / np.maximum(rng0, 1e-9)) ** 2 + attitude_sigma_rad**2)
    margin = cfg.search_k * sig_px
    pre = _may_be_searched(geom, camera, pose_pred, margin, cfg.min_diameter_px)
    ell, ctr, r_pred, rng_m, ok = _pinhole_predictions(geom, camera, pose_pred, keep=pre)
    sig_px = camera.fx * np.sqrt((position_sigma_m / np.maximum(rng_m, 1e-9)) ** 2 + attitude_sigma_rad**2)
    margin = cfg.search_k * sig_px
    ok &= (ell[:, 0] > -margin) & (ell[:, 0] < camera.width - 1 + margin)
    ok &= (ell[:, 1] > -margin) & (ell[:, 1] < camera.height - 1 + margin) & (2 * r_pred >= cfg.min_diameter_px)
    kk = np.flatnonzero(ok)
    det_px = camera.undistort(np.column_stack([detections.u_px, detections.v_px]), check=False)
    det_r = detections.radius_px
    cand_d, cand_k = _candidates(det_px, det_r, ell[kk], r_pred[kk], cfg.search_k * sig_px[kk], cfg.radius_ratio_max)
    cand_k = kk[cand_k]
    if cand_d.size < 2:
        return fail("fewer than two candidate correspondences", int(cand_d.size))
    # -- 2. centre correction (predicted perspective offset of the ellipse centre)
    offset = ell - ctr  # (K, 2)
    corr_pairs = det_px[cand_d] - offset[cand_k]  # per candidate pair
    tol = cfg.inlier_px + cfg.inlier_rel * det_r
    # -- 3. hypothesise and verify (position hypotheses with the predicted attitude)
    r_pred_rot = pose_pred.site_from_cam
    c_pred = pose_pred.position_site
    x_site = centre_points(geom, cfg.centre_depth_fraction)
    npair = cand_d.size
    blocks = _guided_pair_blocks(rng, cfg.iterations, cand_d, cand_k, det_px, ell, tol, rng_m, position_sigma_m,
                                 attitude_sigma_rad, cfg.search_k, radius_px=det_r,
                                 block=_DRAW_BLOCK if cfg.stop_confidence > 0 else cfg.iterations)
    gate = cfg.search_k * math.sqrt(3.0) * math.hypot(position_sigma_m, float(np.median(rng_m[kk])) * attitude_sigma_rad) + 1.0
    n_sets = n_hyp = drawn = 0
    best_count, best_res, best_pos = -1, math.inf, None
    n_cand_det = int(np.unique(cand_d).size)
    for a, b in blocks:  # the best hypothesis: most inliers, then least residual, then drawn first
        drawn = min(drawn + (_DRAW_BLOCK if cfg.stop_confidence > 0 else cfg.iterations), cfg.iterations)
        n_sets += a.size
        pos_h = _position_hypotheses(a, b, corr_pairs, cand_k, x_site, camera, r_pred_rot, c_pred, gate)
        if pos_h.shape[0]:
            n_hyp += pos_h.shape[0]
            counts, ressum = _verify_pairs(pos_h, cand_d, cand_k, corr_pairs, tol, x_site, camera, r_pred_rot)
            j = int(np.lexsort((ressum, -counts))[0])
            if counts[j] > best_count or (counts[j] == best_count and ressum[j] < best_res):
                best_count, best_res, best_pos = int(counts[j]), float(ressum[j]), pos_h[j]
        if best_count >= cfg.min_inliers and drawn >= _draws_needed(best_count, n_cand_det, cfg.stop_confidence,
                                                                    cfg.iterations):
            break
    if n_sets == 0:
        return fail("no usable pair of correspondences", npair)
    if n_hyp == 0:
        return fail("no hypothesis inside the position prior", npair)
    if best_count < cfg.min_inliers:
        return fail(f"best hypothesis verified {best_count} matches (< {cfg.min_inliers})", npair)
    # -- 4. refine: least squares and re-verification, the gate following the estimated noise
    rot, pos = r_pred_rot, best_pos
    six = False
    sel, prev = np.zeros(0, np.int64), None
    fit = None
    sigma = cfg.centre_sigma_px
    # per-crater quantities once per distinct crater of the pairs (uk), gathered per pair (inv)
    uk, inv = np.unique(cand_k, return_inverse=True)
    geom_u, x_u, det_c, tol_c = geom.subset(uk), x_site[uk], det_px[cand_d], tol[cand_d]
    for it in range(cfg.refine_rounds + 5):
        ell_c, ctr_c, _, _, okc = _pinhole_predictions(geom_u, camera, _pose(pose_pred, rot, pos))
        corr_now = det_c - np.where(okc[:, None], ell_c - ctr_c, 0.0)[inv]
        proj = _project(x_u, camera, rot, pos)[inv]
        resid = np.hypot(*(proj - corr_now).T)
        inl = resid < tol_c
        if fit is not None:  # innovation gate: noise plus the uncertainty of the current fix
            cat_var = _catalog_var_px(x_u, camera, rot, pos, cfg.catalog_sigma_m)
            inl |= _innovation_m2(proj - corr_now, x_u, camera, rot, pos, six, fit.covariance,
                                  sigma**2 + cat_var, index=inv) < cfg.inlier_k_sigma**2
        sel = _one_to_one(cand_d, cand_k, resid, inl)
        if sel.size < cfg.min_inliers:
            break
        key = frozenset(zip(cand_d[sel].tolist(), cand_k[sel].tolist(), strict=True))
        if it >= cfg.refine_rounds and key == prev:
            break
        prev = key
        six = sel.size >= cfg.min_inliers_attitude
        rot, pos, _, _ = _refine(x_site[cand_k[sel]], corr_now[sel], camera, rot, pos, six)
        fit = fix_covariance(x_site[cand_k[sel]], corr_now[sel], camera, rot, pos, six_dof=six, config=cfg,
                             attitude_sigma_rad=attitude_sigma_rad)
        sigma = min(fit.sigma_px, cfg.max_sigma_px)
    if sel.size < cfg.min_inliers or fit is None:
        return fail(f"{sel.size} matches after refinement (< {cfg.min_inliers})", npair)
    cov, rms = fit.covariance, fit.residual_rms_px
    quality, why = fix_quality(fit, sel.size, cfg, prior_offset_m=pos - c_pred, prior_cov_m2=position_sigma_m**2 * np.eye(3))
    if quality == "weak" and cfg.weak_fixes == "reject":
        return fail(f"weak fix rejected: {why}", npair)
    det_i, cat_i = cand_d[sel], cand_k[sel]
    cid = np.full(n, -1, np.int64)
    cid[det_i] = geom.ids[cat_i]
    had = np.zeros(n, bool)
    had[cand_d] = True
    outlier = had & (cid < 0)
    order = np.argsort(det_i, kind="stable")
    log.debug("match: %d candidates, %d hypotheses, %d matches, rms %.2f px", npair, n_hyp, sel.size, rms)
    return MatchResult(det_i[order], cat_i[order], cid, outlier, True, pos, rot, cov, six, rms,
                       time.perf_counter() - t0, npair, "", {"hypotheses": n_hyp, "draws": drawn,
                                                             "best_hypothesis_inliers": best_count},
                       quality=quality, quality_reason=why, sigma_px=fit.sigma_px, dof=fit.dof, gdop=fit.gdop)


def _point_jacobians(x_site, camera, site_from_cam: Rotation, position):
    """Jacobians of the pinhole projections of points X_i (N, 3) [site, m].

    Returns
    -------
    d_point : (N, 2, 3)
        d(u, v) / dX_i [px / m]; d(u, v) / d(camera centre) is its negative.
    d_rot : (N, 2, 3)
        d(u, v) / d(theta) for site_from_cam * Exp(theta) (rotation vector in the camera frame) [px / rad].
    """
    return _point_jacobians_m(x_site, camera, site_from_cam.as_matrix(), position)


def _point_jacobians_m(x_site, camera, m: np.ndarray, position):
    """:func:`_point_jacobians` with site_from_cam as a (3, 3) matrix."""
    p = (x_site - position) @ m  # cam_from_site applied: R^T (X - c)
    x, y, z = p.T
    a = np.zeros((len(p), 2, 3))
    a[:, 0, 0], a[:, 0, 2] = camera.fx / z, -camera.fx * x / z**2
    a[:, 1, 1], a[:, 1, 2] = camera.fy / z, -camera.fy * y / z**2
    skew = np.zeros((len(p), 3, 3))  # dp/dtheta = [p]x  (p' = Exp(-theta) p)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -z, y, -x
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = z, -y, x
    return a @ m.T, a @ skew


def _catalog_var_px(x_site, camera, site_from_cam, position, sigma_m: float) -> np.ndarray:
    """(N,) per-axis pixel variance of the projection of a catalog error of sigma_m per axis."""
    if sigma_m <= 0:
        return np.zeros(len(x_site))
    jx, _ = _point_jacobians(x_site, camera, site_from_cam, position)
    return 0.5 * sigma_m**2 * np.einsum("nij,nij->n", jx, jx)


def _innovation_m2(res_px, x_site, camera, site_from_cam, position, six_dof: bool, cov, var_px,
                   index=None) -> np.ndarray:
    """(N,) squared Mahalanobis norm of residuals (N, 2) under S = var_px I + J P J^T.

    With ``index`` ((N,) int), ``x_site`` and ``var_px`` are given per distinct point and
    residual n belongs to point ``index[n]`` (S is formed once per point).
    """
    jx, jt = _point_jacobians(x_site, camera, site_from_cam, position)
    j = np.concatenate([-jx, jt], axis=2) if six_dof else -jx
    s = np.einsum("nij,jk,nlk->nil", j, cov, j) + np.broadcast_to(np.asarray(var_px, dtype=np.float64),
                                                                  (len(x_site),))[:, None, None] * np.eye(2)
    if index is not None:
        s = s[index]
    det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
    a, b = res_px[:, 0], res_px[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        m2 = (s[:, 1, 1] * a * a - (s[:, 0, 1] + s[:, 1, 0]) * a * b + s[:, 0, 0] * b * b) / det
    return np.where(np.isfinite(m2), m2, np.inf)


@dataclass
class FixFit:
    """Measurement model and covariance of one least-squares fix (:func:`fix_covariance`)."""

    covariance: np.ndarray
    sigma_px: float
    dof: int
    residual_rms_px: float
    gdop: float


def fix_covariance(x_site, meas_px, camera, site_from_cam: Rotation, position, *, six_dof: bool,
                   config: MatchConfig | None = None, attitude_sigma_rad: float = 0.0) -> FixFit:
    """Covariance of the least-squares fix from its measurement model.

    The n centre measurements z (2n, pinhole pixels) are the projections of the catalog points
    plus noise of covariance ``R = s^2 I + R_cat + R_bias (+ R_att)``:

    * ``s``: pixel noise per axis, estimated from the residuals r with the degrees-of-freedom
      correction, ``s^2 = (r^T r - tr((I - H) R_o)) / (2n - p)`` (H the hat matrix of the fit, p
      the parameters, R_o the other terms; this is E[r^T r] = tr((I - H) R) solved for s^2),
      and floored at ``centre_sigma_px``; an estimated ``s^2`` (above the floor) enters R
      multiplied by ``nu / (nu - 2)``, nu = 2n - p, the variance factor of a Student t, so that
      the mean NEES stays nominal for fixes from few matches;
    * ``R_cat``: ``catalog_sigma_m`` per axis at each crater, through d(u, v)/dX_i (blocks);
    * ``R_bias``: ``centre_bias_px`` common to all detections (fully correlated);
    * ``R_att``: position-only fixes (3 dof) keep the predicted attitude, whose error of
      ``attitude_sigma_rad`` per axis moves all points together (through d(u, v)/dtheta).

    The fix is the (unweighted) least-squares solution, so its covariance is the sandwich
    ``G R G^T`` with ``G = (J^T J)^-1 J^T``, J the Jacobian of the projections with respect to
    the parameters (camera centre [m], and for 6 dof the attitude error rotation vector in the
    camera frame [rad]).
    """
    cfg = config if config is not None else MatchConfig()
    n = len(x_site)
    jx, jt = _point_jacobians(x_site, camera, site_from_cam, position)
    jac = -jx.reshape(2 * n, 3)
    if six_dof:
        jac = np.hstack([jac, jt.reshape(2 * n, 3)])
    p = jac.shape[1]
    r = (_project(x_site, camera, site_from_cam, position) - meas_px).reshape(-1)
    try:
        info_inv = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        nan = np.full((p, p), np.nan)
        return FixFit(nan, math.nan, 2 * n - p, float(np.sqrt(np.mean(r**2))), math.inf)
    # Everything below is O(n p^2): R_o is never formed (2n x 2n would not fit for many matches).
    g = (info_inv @ jac.T).reshape(p, n, 2)  # G, split into its (p, 2) blocks per match
    jb = jac.reshape(n, 2, p)
    # catalog: blocks C_i = s_c^2 Jx_i Jx_i^T
    c = cfg.catalog_sigma_m**2 * jx @ jx.transpose(0, 2, 1)  # (n, 2, 2)
    gc = np.einsum("pnk,nkl->pnl", g, c)
    cov_o = np.einsum("pnl,qnl->pq", gc, g)
    tr_o = float(np.trace(c, axis1=1, axis2=2).sum())
    tr_ho = float(np.einsum("pnl,nlp->", gc, jb))  # tr(H R_cat) = tr(G R_cat J)
    # common centre bias: R_b = s_b^2 (1 kron I2)(1 kron I2)^T
    gb, jsum = g.sum(axis=1), jb.sum(axis=0)  # (p, 2), (2, p)
    cov_o += cfg.centre_bias_px**2 * gb @ gb.T
    tr_o += cfg.centre_bias_px**2 * 2 * n
    tr_ho += cfg.centre_bias_px**2 * float(np.trace(gb @ jsum))
    if not six_dof and attitude_sigma_rad > 0:  # predicted attitude: R_a = s_a^2 Jt Jt^T
        jtt = jt.reshape(2 * n, 3)
        gt = g.reshape(p, 2 * n) @ jtt
        cov_o += attitude_sigma_rad**2 * gt @ gt.T
        tr_o += attitude_sigma_rad**2 * float(np.sum(jtt**2))
        tr_ho += attitude_sigma_rad**2 * float(np.trace(gt @ (jtt.T @ jac)))
    dof = 2 * n - p
    s2 = (float(r @ r) - (tr_o - tr_ho)) / dof if dof > 0 else math.nan
    sigma = max(cfg.centre_sigma_px, math.sqrt(s2) if s2 > 0 else 0.0)
    # s^2 has dof degrees of freedom: the error normalised by it is Student-t like, whose
    # variance is dof / (dof - 2) times larger; inflating the noise term by that factor keeps
    # the mean NEES at its nominal value (it matters for fixes from a few matches)
    infl = dof / (dof - 2.0) if dof > 2 and s2 > cfg.centre_sigma_px**2 else 1.0
    cov = infl * sigma**2 * info_inv + cov_o
    cov = 0.5 * (cov + cov.T)
    rng_m = float(np.median(np.linalg.norm(x_site - position, axis=1)))
    gdop = math.sqrt(max(float(np.trace(info_inv[:3, :3])), 0.0)) / (rng_m / camera.fx)
    return FixFit(cov, sigma, dof, float(np.sqrt(np.mean(r**2))), gdop)


def fix_quality(fit: FixFit, n_matches: int, config: MatchConfig, *, prior_offset_m=None,
                prior_cov_m2=None) -> tuple[str, str]:
    """("good" | "weak", reason) of a fix (MatchConfig.min_matches_good, max_gdop, max_sigma_px
    and, given the fix's offset from the predicted position and the prior covariance,
    max_prior_nees)."""
    why = []
    if not fit.sigma_px <= config.max_sigma_px:
        why.append(f"pixel noise {fit.sigma_px:.3g} px (> max_sigma_px = {config.max_sigma_px:g})")
    if prior_offset_m is not None and prior_cov_m2 is not None:
        e = np.asarray(prior_offset_m, dtype=np.float64)
        try:
            m2 = float(e @ np.linalg.solve(np.asarray(prior_cov_m2) + fit.covariance[:3, :3], e))
        except np.linalg.LinAlgError:
            m2 = math.inf
        if not m2 <= config.max_prior_nees:
            why.append(f"{math.sqrt(m2):.3g} sigma from the predicted position "
                       f"(squared > max_prior_nees = {config.max_prior_nees:g})")
    if n_matches < config.min_matches_good:
        why.append(f"{n_matches} matches (< min_matches_good = {config.min_matches_good})")
    if not fit.gdop <= config.max_gdop:
        why.append(f"geometric dilution of precision {fit.gdop:.3g} (> max_gdop = {config.max_gdop:g})")
    if not np.all(np.isfinite(fit.covariance)):
        why.append("singular normal matrix")
    return ("weak" if why else "good"), "; ".join(why)


def _verify_pairs(pos_h, cand_d, cand_k, corr_pairs, tol, x_site, camera, r_pred: Rotation):
    """Inlier counts and residual sums of position hypotheses (with the predicted attitude).

    Parameters
    ----------
    pos_h : (H, 3) float64
        Hypothesised camera centres, site frame [m].
    cand_d, cand_k : (C,) int64
        Candidate pairs: detection and catalog rows.
    corr_pairs : (C, 2) float64
        Per pair, the detected centre corrected by the crater's predicted centre offset [px].
    tol : (N,) float64
        Inlier tolerance of each detection [px].

    Returns
    -------
    counts : (H,) int64
        Detections with at least one pair reprojecting within its tolerance.
    ressum : (H,) float64
        Sum of the residuals [px] of all such pairs.

    Compiled (:func:`lunarsim.nav.kernels.verify_positions`): each catalog point is
    projected once per hypothesis, not once per pair, and a pair is tested with one loop step.
    """
    from .kernels import verify_positions

    m = np.ascontiguousarray(r_pred.inv().as_matrix())
    uk, inv = np.unique(cand_k, return_inverse=True)
    n_det = int(cand_d.max()) + 1 if cand_d.size else 0
    return verify_positions(np.ascontiguousarray(pos_h, dtype=np.float64), m, float(camera.fx), float(camera.fy),
                            float(camera.cx), float(camera.cy), np.ascontiguousarray(x_site[uk], dtype=np.float64),
                            inv.astype(np.int64), np.ascontiguousarray(cand_d, dtype=np.int64),
                            np.ascontiguousarray(corr_pairs, dtype=np.float64),
                            np.ascontiguousarray(tol[cand_d], dtype=np.float64), n_det, _chunks())


def _pose(template, rot: Rotation, pos: np.ndarray):
    return type(template)(rot, np.asarray(pos, dtype=np.float64))
