"""Ground-plane rectification of oblique views for the crater detector (issue 11, item 6).

A camera that looks at a planar ground from the side sees its circular craters as ellipses
(about 1 : cos(off-nadir) at the image centre), which the detector's circular shading
templates miss. Where the attitude of the camera relative to the local vertical is known
(``DetectionMeta.up_cam``: a flight system knows it from its star tracker and navigation
state), the image is warped with the pure-rotation homography

    H = K_v R K^-1

to a virtual camera at the same centre looking along the local vertical (nadir). R rotates
the camera frame onto the virtual one (the smallest rotation taking the nadir direction
-up_cam to the boresight +z); K the camera's intrinsics, K_v those of the virtual camera. A
planar ground perpendicular to the vertical then images fronto-parallel: circles stay circles
at one scale, so the detector runs as at nadir, and each detected circle C_v (3 x 3 conic,
x^T C x = 0) maps back exactly to the original image's ellipse C = G^T C_v G, G the full
original -> rectified pixel map (H, then the shift into the output raster).

The virtual focal length is f cos(theta), theta the off-nadir angle of the boresight: at the
image centre a ground circle then keeps its original major axis (the axis across the tilt,
unforeshortened) and its minor axis is stretched by 1 / cos(theta) to match. Rays more than
``max_ray_deg`` from nadir (towards the horizon: tiny, smeared ground) are left out of the
raster; where the raster would exceed ``max_area_ratio`` times the original pixel count the
virtual focal length is reduced to fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .ellipse import ellipse_conic


@dataclass(frozen=True)
class Rectification:
    """An original -> rectified pixel map and its output raster.

    Attributes
    ----------
    G : (3, 3) float64
        Homography taking homogeneous original pixels (u, v, 1) to rectified raster pixels.
    shape : (rows, columns) of the rectified raster.
    off_nadir_rad : float
        Angle between the camera boresight and the nadir [rad].
    rays : (3, 3) float64
        Original pixel -> ray in the virtual nadir camera's frame (R K^-1).
    cos_max_ray : float
        Cosine of the largest angle from nadir of the rays the raster covers.
    """

    G: np.ndarray
    shape: tuple[int, int]
    off_nadir_rad: float
    rays: np.ndarray | None = None
    cos_max_ray: float = -1.0
    nadir_px: tuple[float, float] = (0.0, 0.0)
    f_px: float = 1.0

    def tan_from_nadir(self, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tan of the angle from nadir, unit radial direction du, dv) of rectified raster
        pixels: the radial is the horizontal direction of the view there (away from nadir)."""
        du, dv = np.asarray(u, dtype=np.float64) - self.nadir_px[0], np.asarray(v, dtype=np.float64) - self.nadir_px[1]
        rho = np.hypot(du, dv)
        safe = np.where(rho > 0, rho, 1.0)
        return rho / self.f_px, np.where(rho > 0, du / safe, 0.0), np.where(rho > 0, dv / safe, 0.0)

    def covered(self, u, v) -> np.ndarray:
        """Bool: original pixels whose rays lie within the raster's angle from nadir."""
        if self.rays is None:
            return np.ones(np.shape(u), bool)
        u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
        r = self.rays
        x, y, z = (r[i, 0] * u + r[i, 1] * v + r[i, 2] for i in range(3))
        return z >= self.cos_max_ray * np.sqrt(x * x + y * y + z * z)

    def uncovered_box(self, shape: tuple[int, int], margin_px: int, grid: int = 65):
        """(row0, row1, col0, col1) of the original pixels outside the raster's angle, grown by
        ``margin_px`` and clipped to the image, or None where every pixel is covered."""
        h, w = int(shape[0]), int(shape[1])
        uu, vv = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
        out = ~self.covered(uu, vv)
        if not out.any():
            return None
        u, v = uu[out], vv[out]
        step_u, step_v = (w - 1) / (grid - 1), (h - 1) / (grid - 1)
        c0 = max(0, int(math.floor(u.min() - step_u)) - margin_px)
        c1 = min(w, int(math.ceil(u.max() + step_u)) + margin_px + 1)
        r0 = max(0, int(math.floor(v.min() - step_v)) - margin_px)
        r1 = min(h, int(math.ceil(v.max() + step_v)) + margin_px + 1)
        return r0, r1, c0, c1

    def warp(self, image: np.ndarray) -> np.ndarray:
        """The rectified image (bilinear; outside the original: reflected, float32)."""
        import cv2

        img = np.asarray(image)
        if img.ndim == 3:
            img = img[..., :3].mean(axis=2)
        img = np.ascontiguousarray(img, dtype=np.float32)
        h, w = self.shape
        return cv2.warpPerspective(img, self.G, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)

    def map_points(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Original pixels -> rectified raster pixels."""
        return apply_homography(self.G, u, v)

    def direction(self, at_u: float, at_v: float, d) -> np.ndarray:
        """Unit image direction in the rectified raster of the original direction ``d`` at pixel
        (at_u, at_v) (the Jacobian of the map there)."""
        d = np.asarray(d, dtype=np.float64)
        x = self.G @ np.array([at_u, at_v, 1.0])
        J = (self.G[:2, :2] * x[2] - np.outer(x[:2], self.G[2, :2])) / x[2] ** 2
        out = J @ d
        return out / np.linalg.norm(out)

    def ellipses_back(self, ell: np.ndarray) -> np.ndarray:
        """(M, 5) rectified-raster ellipses (u, v, a, b, angle) -> original-image ellipses
        (C = G^T C_v G); rows whose conic is not a real ellipse come back NaN."""
        ell = np.asarray(ell, dtype=np.float64).reshape(-1, 5)
        if ell.shape[0] == 0:
            return ell.copy()
        C = ellipse_conic(*ell.T)
        return conics_to_ellipses(np.einsum("ji,mjk,kl->mil", self.G, C, self.G))


def apply_homography(H: np.ndarray, u, v) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    x = H[0, 0] * u + H[0, 1] * v + H[0, 2]
    y = H[1, 0] * u + H[1, 1] * v + H[1, 2]
    z = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    return x / z, y / z


def transform_ellipses(H: np.ndarray, ell: np.ndarray) -> np.ndarray:
    """(M, 5) ellipses mapped by the point homography H (x' = H x): C' = H^-T C H^-1."""
    Hi = np.linalg.inv(H)
    C = ellipse_conic(*np.asarray(ell, dtype=np.float64).reshape(-1, 5).T)
    return conics_to_ellipses(np.einsum("ji,mjk,kl->mil", Hi, C, Hi))


def conics_to_ellipses(C: np.ndarray) -> np.ndarray:
    """(M, 3, 3) symmetric conic matrices -> (M, 5) ellipses (u, v, a >= b, angle in [0, pi));
    NaN rows where the conic is not a real ellipse (:func:`lunarsim.render.labels.ellipse_from_conic`,
    the labels' own conversion, as columns)."""
    from lunarsim.render.labels import ellipse_from_conic

    C = np.asarray(C, dtype=np.float64).reshape(-1, 3, 3)
    if C.shape[0] == 0:
        return np.zeros((0, 5))
    e = ellipse_from_conic(C)
    return np.column_stack([e["u"], e["v"], e["a"], e["b"], e["angle"]])


def nadir_rotation(up_cam) -> np.ndarray:
    """(3, 3) R taking camera-frame vectors to the virtual nadir camera's frame: the smallest
    rotation taking the nadir -up_cam to the boresight +z (identity at nadir)."""
    n = -np.asarray(up_cam, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(n, z)
    s, c = float(np.linalg.norm(axis)), float(n @ z)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        return np.diag([1.0, -1.0, -1.0])  # looking straight up: a half turn about x
    k = axis / s
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * Kx + (1.0 - c) * (Kx @ Kx)


def off_nadir_rad(up_cam) -> float:
    """Angle between the boresight (+z) and the nadir -up_cam [rad]."""
    u = np.asarray(up_cam, dtype=np.float64)
    return float(math.acos(float(np.clip(-u[2] / np.linalg.norm(u), -1.0, 1.0))))


def rectification(up_cam, fx: float, fy: float, cx: float, cy: float, shape: tuple[int, int], *,
                  max_ray_deg: float = 75.0, max_area_ratio: float = 4.0, grid: int = 65) -> Rectification | None:
    """The rectification of an image of ``shape`` (rows, columns), or None where no ray of
    the image lies within ``max_ray_deg`` of nadir.

    The raster covers the original pixels whose rays lie within ``max_ray_deg`` of nadir
    (sampled on a ``grid`` x ``grid`` lattice of the image, padded by 2 px).
    """
    h, w = int(shape[0]), int(shape[1])
    R = nadir_rotation(up_cam)
    theta = off_nadir_rad(up_cam)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    Ki = np.linalg.inv(K)
    uu, vv = np.meshgrid(np.linspace(-0.5, w - 0.5, grid), np.linspace(-0.5, h - 0.5, grid))
    rays = R @ Ki @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    cos_max = math.cos(math.radians(max_ray_deg))
    keep = rays[2] >= cos_max * np.linalg.norm(rays, axis=0)
    if not keep.any():
        return None
    x, y = rays[0, keep] / rays[2, keep], rays[1, keep] / rays[2, keep]  # virtual normalised coords
    scale = math.cos(theta)
    fxv, fyv = fx * scale, fy * scale
    span_x, span_y = float(x.max() - x.min()), float(y.max() - y.min())
    area = (fxv * span_x + 5.0) * (fyv * span_y + 5.0)
    if area > max_area_ratio * w * h:
        shrink = math.sqrt(max_area_ratio * w * h / area)
        fxv, fyv = fxv * shrink, fyv * shrink
    u0, v0 = fxv * float(x.min()) - 2.0, fyv * float(y.min()) - 2.0
    wv = int(math.ceil(fxv * float(x.max()) + 2.0 - u0)) + 1
    hv = int(math.ceil(fyv * float(y.max()) + 2.0 - v0)) + 1
    Kv = np.array([[fxv, 0.0, -u0], [0.0, fyv, -v0], [0.0, 0.0, 1.0]])
    return Rectification(G=Kv @ R @ Ki, shape=(hv, wv), off_nadir_rad=theta, rays=R @ Ki, cos_max_ray=cos_max,
                         nadir_px=(-u0, -v0), f_px=math.sqrt(fxv * fyv))
