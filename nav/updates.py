"""Measurement models of the navigation filter: predictions and Jacobians, one per update kind.

Every model works on the nominal pose (``q_inertial_from_body`` xyzw, ``p_i`` [m], inertial)
and returns the innovation ``r = z - h(x)``, the Jacobian ``H = dh/d(error state)`` with the
error-state conventions of :mod:`lunarsim.nav.imu_propagation` (right attitude perturbation)
and the measurement noise covariance. The filter (:mod:`lunarsim.nav.ekf`) places the columns
(core 15 states and, for the relative modes, feature points or the cloned pose).

Planet-fixed quantities (catalog craters, feature points, position fixes, the ray caster's
terrain) are rotated to the inertial frame at the measurement time with
:func:`lunarsim.datasets.orbits.rot_z` (``pf_from_inertial(t)``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from lunarsim.datasets.orbits import MOON_ROTATION_RATE

from .imu_propagation import matrix_from_quat, quat_mul, rotvec_from_quat

__all__ = [
    "inertial_from_pf",
    "star_tracker_model",
    "position_fix_model",
    "altimeter_model",
    "los_model",
    "feature_point_model",
    "epipolar_model",
    "pixel_rays_body",
    "repeated_tie_noise",
]


def inertial_from_pf(t: float) -> NDArray[np.float64]:
    """Rotation matrix (3, 3) taking planet-fixed vectors to inertial ones at time t [s]
    (:func:`lunarsim.datasets.orbits.rot_z` of ``MOON_ROTATION_RATE t``, in plain floats)."""
    a = MOON_ROTATION_RATE * float(t)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cross(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Row-wise cross products of (N, 3) arrays (np.cross costs ~30 us a call)."""
    a, b = np.broadcast_arrays(a, b)
    out = np.empty(a.shape)
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _skew_n(v: NDArray) -> NDArray[np.float64]:
    """Cross-product matrices (N, 3, 3) of (N, 3) vectors."""
    s = np.zeros(v.shape[:-1] + (3, 3))
    s[..., 0, 1], s[..., 0, 2] = -v[..., 2], v[..., 1]
    s[..., 1, 0], s[..., 1, 2] = v[..., 2], -v[..., 0]
    s[..., 2, 0], s[..., 2, 1] = -v[..., 1], v[..., 0]
    return s


# ----------------------------------------------------------------------------- absolute


def star_tracker_model(q_est: NDArray, q_meas: NDArray, cov_body: NDArray):
    """Star tracker attitude: ``r = log(q_est^-1 q_meas)`` (3,) [rad], H = [I 0 0 0 0]."""
    q_inv = q_est * np.array([-1.0, -1.0, -1.0, 1.0])
    r = rotvec_from_quat(quat_mul(q_inv, q_meas))
    h = np.zeros((3, 15))
    h[:, 0:3] = np.eye(3)
    return r, h, np.asarray(cov_body, float)


def position_fix_model(p_est: NDArray, t: float, position_pf: NDArray, cov_pf: NDArray):
    """Loose crater update: the matcher's position fix, rotated to inertial, H = [0 I 0 0 0]."""
    m = inertial_from_pf(t)
    r = m @ np.asarray(position_pf, float) - p_est
    h = np.zeros((3, 15))
    h[:, 3:6] = np.eye(3)
    return r, h, m @ np.asarray(cov_pf, float) @ m.T


def _plane_normals(origins_i, dirs_i, rho, t, raycast, mode: str, offset: float):
    """Terrain normals (N, 3) inertial at the hits ``origins + rho dirs``: the sphere's radial
    direction, or the plane through the hit and two hits of rays tilted by ``offset``."""
    hits = origins_i + rho[:, None] * dirs_i
    if mode == "sphere":
        return hits / np.linalg.norm(hits, axis=1, keepdims=True)
    m = inertial_from_pf(t)
    a = _cross(dirs_i, np.array([0.0, 0.0, 1.0]))
    bad = np.linalg.norm(a, axis=1) < 1e-6
    a[bad] = _cross(dirs_i[bad], np.array([1.0, 0.0, 0.0]))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = _cross(dirs_i, a)
    d1 = dirs_i + offset * a
    d2 = dirs_i + offset * b
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    o_pf = origins_i @ m  # m.T @ o for each row
    rr = np.asarray(raycast(np.vstack([o_pf, o_pf]), np.vstack([d1 @ m, d2 @ m])), float)
    n = len(rho)
    h1 = origins_i + rr[:n, None] * d1
    h2 = origins_i + rr[n:, None] * d2
    nrm = _cross(h1 - hits, h2 - hits)
    radial = hits / np.linalg.norm(hits, axis=1, keepdims=True)
    ok = np.isfinite(nrm).all(axis=1) & (np.linalg.norm(nrm, axis=1) > 0)
    nrm[~ok] = radial[~ok]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return np.where(np.sum(nrm * radial, axis=1, keepdims=True) < 0, -nrm, nrm)


def altimeter_model(
    q_est: NDArray, p_est: NDArray, t: float, range_m: float, sigma_m: float, boresight_body: NDArray,
    raycast, *, normal: str = "rays", offset_rad: float = 0.01,
):
    """Altimeter slant range along ``boresight_body`` to the terrain.

    The prediction ray-casts from the estimated pose; the Jacobian is that of the range to the
    local terrain plane (normal n, unit direction u = R b): ``d rho / dp = -n' / (n'u)``,
    ``d rho / dtheta = rho / (n'u) n' R [b x]``.

    Returns
    -------
    (r (1,), H (1, 15), R (1, 1)), or None when the ray misses the terrain.
    """
    r_ib = matrix_from_quat(q_est)
    b = np.asarray(boresight_body, float)
    b = b * (1.0 / math.sqrt(b @ b))
    u = r_ib @ b
    m = inertial_from_pf(t)
    rho = float(np.asarray(raycast((m.T @ p_est)[None], (m.T @ u)[None]), float).reshape(-1)[0])
    if not np.isfinite(rho) or rho <= 0.0:
        return None
    if normal == "sphere":
        hit = p_est + rho * u
        n = hit * (1.0 / math.sqrt(hit @ hit))
    else:
        n = _plane_normals(p_est[None], u[None], np.array([rho]), t, raycast, normal, offset_rad)[0]
    nu = float(n @ u)
    if abs(nu) < 1e-3:
        return None
    h = np.zeros((1, 15))
    h[0, 3:6] = -n / nu
    bx = np.array([[0.0, -b[2], b[1]], [b[2], 0.0, -b[0]], [-b[1], b[0], 0.0]])
    h[0, 0:3] = rho / nu * (n @ r_ib @ bx)
    return np.array([range_m - rho]), h, np.array([[sigma_m**2]])


# ----------------------------------------------------------------------------- optical


def pixel_rays_body(uv: NDArray, camera) -> NDArray[np.float64]:
    """Body-axes rays (N, 3) (camera z = 1 scaling, not unit) of pixels (N, 2)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    x_cam = np.stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy, np.ones(len(uv))], axis=1)
    return x_cam @ camera.body_from_cam_matrix.T


def los_model(q_est: NDArray, p_est: NDArray, landmarks_i: NDArray, camera):
    """Pixel projection of inertial points (N, 3) and its Jacobians.

    Returns
    -------
    uv : (N, 2) predicted pixels.
    j_theta, j_p, j_l : (N, 2, 3) d uv / d dtheta, / d dp, / d (landmark, inertial).
    z : (N,) depth along the boresight [m] (points with z <= 0 are behind the camera).
    """
    r_ib = matrix_from_quat(q_est)
    c_cb = camera.body_from_cam_matrix.T
    x_b = (landmarks_i - p_est) @ r_ib  # R' (L - p)
    x_c = x_b @ c_cb.T
    x, y, z = x_c[:, 0], x_c[:, 1], x_c[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.stack([camera.fx * x / zs + camera.cx, camera.fy * y / zs + camera.cy], axis=1)
    jp = np.zeros((len(z), 2, 3))
    jp[:, 0, 0] = camera.fx / zs
    jp[:, 0, 2] = -camera.fx * x / zs**2
    jp[:, 1, 1] = camera.fy / zs
    jp[:, 1, 2] = -camera.fy * y / zs**2
    j_l = jp @ (c_cb @ r_ib.T)  # d x_c / d L = C R'
    j_theta = jp @ c_cb @ _skew_n(x_b)  # d x_b / d dtheta = [x_b x]
    return uv, j_theta, -j_l, j_l, z


def repeated_tie_noise(a: NDArray, b: NDArray, k: NDArray) -> NDArray[np.float64]:
    """Effective white noise of the k-th observation of a landmark whose error is fixed.

    An observation is ``z = h(x) + J e + v`` with the landmark error e the same in every
    observation (``A = J cov(e) J'``) and white noise v of covariance ``B = b I``. For k
    observations of an unchanged state the exact batch equals their mean, of covariance
    ``A + B / k``: information ``I_k = (A + B/k)^-1``, of which the k-th observation adds
    ``I_k - I_(k-1)``. B is a multiple of I, so A and B commute and, per eigenvalue a of A,
    ``1/(a + b/k) - 1/(a + b/(k-1)) = b / ((k a + b)((k-1) a + b))``: the k-th observation
    taken as white with noise

        R_k = (k A + B)((k-1) A + B) / b = k (k-1) A^2 / b + (2k - 1) A + B

    makes sequential updates carry exactly ``I_k`` after k observations (R_1 = A + B, the
    usual white model; R_k grows like k^2: the landmark error is counted once).

    Parameters
    ----------
    a : (N, d, d) landmark part A of each observation.
    b : (N,) white variance b (> 0) of each observation.
    k : (N,) observation number, >= 1.

    Returns
    -------
    (N, d, d) effective noise covariances.
    """
    a = np.asarray(a, float)
    b = np.asarray(b, float)[:, None, None]
    k = np.asarray(k, float)[:, None, None]
    out = (k * (k - 1.0) / b) * np.matmul(a, a)
    out += (2.0 * k - 1.0) * a
    d = a.shape[-1]
    out.reshape(len(a), d * d)[:, ::d + 1] += b[:, :, 0]
    return out


def feature_point_model(
    q_est: NDArray, p_est: NDArray, t: float, uv: NDArray, camera, raycast, *,
    normal: str = "rays", offset_rad: float = 0.01,
):
    """Terrain points of pixels by ray casting from the estimated pose, with Jacobians.

    ``X = p + rho u`` with rho the cast range along the pixel ray u (inertial); on the local
    terrain plane (normal n) ``dX = (I - u n' / (n'u)) (dp + rho du)``, ``du = -R [c x] dtheta``
    (c the body ray), and a height error h along n moves X by ``u h / (n'u)``.

    Returns
    -------
    x_pf : (N, 3) planet-fixed points [m] (NaN rows: no hit).
    j_theta, j_p : (N, 3, 3) d X_pf / d dtheta, / d dp.
    j_uv : (N, 3, 2) d X_pf / d (u, v) [m/px].
    j_h : (N, 3) d X_pf / d (terrain height along the normal).
    """
    r_ib = matrix_from_quat(q_est)
    c_b = pixel_rays_body(uv, camera)
    cn = np.linalg.norm(c_b, axis=1, keepdims=True)
    c_b = c_b / cn
    u = c_b @ r_ib.T
    m = inertial_from_pf(t)
    n_pts = len(u)
    o_pf = np.repeat((m.T @ p_est)[None], n_pts, axis=0)
    rho = np.asarray(raycast(o_pf, u @ m), float).reshape(-1)
    x_i = p_est + rho[:, None] * u
    ok = np.isfinite(rho) & (rho > 0)
    nrm = np.full((n_pts, 3), np.nan)
    if ok.any():
        nrm[ok] = _plane_normals(np.repeat(p_est[None], ok.sum(), 0), u[ok], rho[ok], t, raycast, normal, offset_rad)
    nu = np.sum(nrm * u, axis=1)
    proj = np.eye(3)[None] - u[:, :, None] * nrm[:, None, :] / nu[:, None, None]
    j_p = np.einsum("ij,njk->nik", m.T, proj)
    du_dth = -np.einsum("ij,njk->nik", r_ib, _skew_n(c_b))
    j_theta = j_p @ du_dth * rho[:, None, None]
    # d u / d (u_px, v_px): derivative of the normalised ray
    bfc = camera.body_from_cam_matrix
    dcb = np.stack([bfc[:, 0] / camera.fx, bfc[:, 1] / camera.fy], axis=1)  # (3, 2) unnormalised
    cperp = np.eye(3)[None] - c_b[:, :, None] * c_b[:, None, :]
    dc = cperp @ dcb / cn[:, :, None]
    j_uv = j_p @ (r_ib @ dc) * rho[:, None, None]
    j_h = (u / nu[:, None]) @ m
    x_pf = np.where(ok[:, None], x_i @ m, np.nan)
    return x_pf, j_theta, j_p, j_uv, j_h


def epipolar_model(
    q1: NDArray, p1: NDArray, q2: NDArray, p2: NDArray, uv1: NDArray, uv2: NDArray, camera,
    sigma_px: float,
):
    """Normalised epipolar residual of track pairs between a cloned pose 1 and the current 2.

    With inertial rays ``a = R1 c1``, ``b = R2 c2`` (c the body rays of the pixels, camera
    z = 1) and the unit baseline ``d = (p1 - p2) / |p1 - p2|``, the constraint is
    ``y = b . (d x a) = x2' [t x] R21 x1 = 0`` (the essential matrix with a unit translation).

    Returns
    -------
    y : (N,) predicted residual (the measurement is 0).
    j : (N, 12) dy / d [dtheta2, dp2, dtheta1, dp1].
    var : (N,) noise variance from the pixel noise of both images.
    """
    r1, r2 = matrix_from_quat(q1), matrix_from_quat(q2)
    c1, c2 = pixel_rays_body(uv1, camera), pixel_rays_body(uv2, camera)
    a, b = c1 @ r1.T, c2 @ r2.T
    base = p1 - p2
    nb = float(np.linalg.norm(base))
    d = base / nb
    dxa = _cross(d, a)
    y = np.sum(b * dxa, axis=1)
    bxd = _cross(b, d)
    j = np.zeros((len(y), 12))
    # -w' [c x] (w = R' (d x a), one row per track) = (c x w)'
    j[:, 0:3] = _cross(c2, dxa @ r2)
    j[:, 6:9] = _cross(c1, bxd @ r1)
    axb = _cross(a, b)
    dd = (axb - (axb @ d)[:, None] * d[None]) / nb
    j[:, 9:12] = dd
    j[:, 3:6] = -dd
    bfc = camera.body_from_cam_matrix
    dc = np.stack([bfc[:, 0] / camera.fx, bfc[:, 1] / camera.fy], axis=1)  # d c / d (u, v)
    g1 = bxd @ r1 @ dc  # dy/da = b x d
    g2 = dxa @ r2 @ dc
    var = sigma_px**2 * (np.sum(g1 * g1, axis=1) + np.sum(g2 * g2, axis=1))
    return y, j, var
