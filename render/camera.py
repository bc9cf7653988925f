"""The camera model: THE projection module of lunarsim (renderer, labels and nav use it).

Conventions
-----------
* Camera frame ``cam`` is OpenCV's: x right, y down, z along the boresight.
* Pixel coordinates ``(u, v)`` = (column, row); the **centre** of the top-left pixel is
  ``(0, 0)``, so the image spans ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.
* Intrinsics are OpenCV's ``fx, fy, cx, cy`` [px] and Brown-Conrady distortion
  ``(k1, k2, p1, p2, k3)`` acting on normalised coordinates ``(x, y) = (X/Z, Y/Z)``::

      r2 = x^2 + y^2,   R = 1 + k1 r2 + k2 r2^2 + k3 r2^3
      xd = x R + 2 p1 x y + p2 (r2 + 2 x^2)
      yd = y R + p1 (r2 + 2 y^2) + 2 p2 x y
      u  = fx xd + cx,  v = fy yd + cy

* A pose is ``site_from_cam`` (scipy Rotation) plus the camera position in the site frame
  (:class:`Pose`); ``pf_from_cam`` follows through :class:`lunarsim.frames.SiteFrame`.
* Mitsuba's camera axes differ (x left, y up, z forward); :data:`MITSUBA_FROM_OPENCV` is the
  only place where lunarsim converts between the two.

The distortion helpers :func:`distort_normalized` / :func:`undistort_normalized` use only
arithmetic, so the same code runs on numpy arrays here and on drjit arrays inside the render
kernel (:mod:`lunarsim.render.mitsuba_sensor`): the renderer and the labels share one model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from lunarsim.errors import InputError, bad_value
from lunarsim.frames import SiteFrame, look_at

from . import tolerances as tol

#: Mitsuba camera axes from OpenCV camera axes (the ONE conversion in lunarsim).
#: OpenCV ``cam``: x right, y down, z boresight. Mitsuba sensors (``look_at``/``to_world``):
#: x left, y up, z boresight. The same physical vector has ``v_mi = MITSUBA_FROM_OPENCV @ v_cv``
#: and a Mitsuba ``to_world`` rotation is ``world_from_cv @ MITSUBA_FROM_OPENCV`` (the matrix
#: is its own inverse).
MITSUBA_FROM_OPENCV = np.diag([-1.0, -1.0, 1.0])


# --------------------------------------------------------------------------- distortion


def distort_normalized(x: Any, y: Any, k: tuple[float, float, float, float, float]):
    """Apply Brown-Conrady distortion to normalised coordinates (numpy or drjit arrays).

    Parameters
    ----------
    x, y : array
        Undistorted normalised coordinates ``X/Z, Y/Z``.
    k : (k1, k2, p1, p2, k3)

    Returns
    -------
    xd, yd : array
        Distorted normalised coordinates.
    """
    k1, k2, p1, p2, k3 = k
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort_normalized(xd: Any, yd: Any, k: tuple[float, float, float, float, float], iterations: int):
    """Invert :func:`distort_normalized` by Newton's method (numpy or drjit arrays).

    Starts at the distorted point and takes a fixed number of Newton steps with the analytic
    Jacobian (no data-dependent control flow, so it traces into a drjit kernel unchanged).
    Convergence is *checked* by the caller (:meth:`Camera.undistort`).
    """
    k1, k2, p1, p2, k3 = k
    x, y = xd, yd
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        j00 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j01 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j11 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        inv_det = 1.0 / (j00 * j11 - j01 * j01)  # the Jacobian is symmetric
        x = x - (j11 * fx - j01 * fy) * inv_det
        y = y - (j00 * fy - j01 * fx) * inv_det
    return x, y


# --------------------------------------------------------------------------- camera


def _as_n2(pixels: ArrayLike, name: str = "pixels") -> NDArray[np.float64]:
    a = np.asarray(pixels, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InputError(f"{name} has shape {a.shape}: expected (N, 2)")
    return a


def _as_n3(points: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} has shape {a.shape}: expected (N, 3)")
    return a


#: Camera attribute -> the scenario field it comes from (for error messages).
_FIELD_PATHS = {"cx": "camera.cx_px", "cy": "camera.cy_px", **{
    k: f"camera.distortion.{k}" for k in ("k1", "k2", "p1", "p2", "k3")}}


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV intrinsics and Brown-Conrady distortion.

    Attributes
    ----------
    fx, fy : float
        Focal lengths [px] (fx != fy allowed: non-square pixels).
    cx, cy : float
        Principal point [px] in the pixel convention of this module (top-left centre = 0).
    width, height : int
        Image size [px].
    k1, k2, p1, p2, k3 : float
        Distortion coefficients (OpenCV order).

    Raises
    ------
    InputError
        Non-positive focal length or size, or a distortion that folds the image (the radial
        mapping is not monotonic out to the image corners, or the iterative inverse does not
        converge on the image).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise bad_value(f"camera.{name}", v, "a finite focal length > 0 [px]")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise bad_value(f"camera.{name}", v, "an integer >= 1 [px]")
        for name, field in _FIELD_PATHS.items():
            if not math.isfinite(getattr(self, name)):
                raise bad_value(field, getattr(self, name), "a finite number")
        if self.has_distortion:
            self._check_no_fold()
            self._check_undistort_converges()

    # ---------------------------------------------------------------- constructors

    @classmethod
    def from_fov(
        cls,
        width: int,
        height: int,
        fov_x_rad: float,
        *,
        fov_y_rad: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        distortion: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> Camera:
        """Camera from the horizontal (and optionally vertical) field of view [rad].

        ``fx = (width / 2) / tan(fov_x / 2)``: the FOV spans the full image width (pixel edges).
        Square pixels unless ``fov_y_rad`` is given. The principal point defaults to the image
        centre ``((width - 1) / 2, (height - 1) / 2)``.
        """
        for name, fov in (("fov_x_rad", fov_x_rad), ("fov_y_rad", fov_y_rad)):
            if fov is not None and not (math.isfinite(fov) and 0.0 < fov < math.pi):
                raise bad_value(name, fov, "a field of view in (0, pi) rad, i.e. (0, 180) deg")
        fx = 0.5 * width / math.tan(0.5 * fov_x_rad)
        fy = fx if fov_y_rad is None else 0.5 * height / math.tan(0.5 * fov_y_rad)
        return cls._make(fx, fy, width, height, cx, cy, distortion)

    @classmethod
    def from_focal_length(
        cls,
        focal_length_m: float,
        pixel_pitch_m: float,
        width: int,
        height: int,
        *,
        pixel_pitch_y_m: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        distortion: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> Camera:
        """Camera from the lens focal length and the detector pixel pitch [m]."""
        for name, v in (
            ("focal_length_m", focal_length_m),
            ("pixel_pitch_m", pixel_pitch_m),
            ("pixel_pitch_y_m", pixel_pitch_y_m),
        ):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise bad_value(name, v, "a length > 0 [m]")
        fx = focal_length_m / pixel_pitch_m
        fy = focal_length_m / (pixel_pitch_y_m or pixel_pitch_m)
        return cls._make(fx, fy, width, height, cx, cy, distortion)

    @classmethod
    def from_config(cls, config: Any) -> Camera:
        """Camera from a :class:`lunarsim.render.config.CameraConfig`."""
        d = config.distortion
        return cls._make(
            config.fx,
            config.fy,
            config.width_px,
            config.height_px,
            config.cx_px,
            config.cy_px,
            (d.k1, d.k2, d.p1, d.p2, d.k3),
        )

    @classmethod
    def _make(cls, fx, fy, width, height, cx, cy, distortion) -> Camera:
        dist = np.asarray(distortion, dtype=np.float64).reshape(-1)
        if dist.shape != (5,):
            raise bad_value("distortion", distortion, "five coefficients (k1, k2, p1, p2, k3)")
        k1, k2, p1, p2, k3 = (float(v) for v in dist)
        return cls(
            fx=float(fx),
            fy=float(fy),
            cx=(width - 1) / 2.0 if cx is None else float(cx),
            cy=(height - 1) / 2.0 if cy is None else float(cy),
            width=int(width),
            height=int(height),
            k1=k1,
            k2=k2,
            p1=p1,
            p2=p2,
            k3=k3,
        )

    # ---------------------------------------------------------------- properties

    @property
    def distortion(self) -> tuple[float, float, float, float, float]:
        """(k1, k2, p1, p2, k3)."""
        return (self.k1, self.k2, self.p1, self.p2, self.k3)

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    @property
    def K(self) -> NDArray[np.float64]:
        """(3, 3) intrinsic matrix (pinhole part, pixel convention of this module)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fov_x(self) -> float:
        """Horizontal field of view of the pinhole part [rad] (pixel edges)."""
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    @property
    def fov_y(self) -> float:
        return 2.0 * math.atan(0.5 * self.height / self.fy)

    def corner_pixels(self) -> NDArray[np.float64]:
        """(4, 2) outer corners of the image [px] (pixel edges)."""
        w, h = self.width - 0.5, self.height - 0.5
        return np.array([[-0.5, -0.5], [w, -0.5], [-0.5, h], [w, h]])

    # ---------------------------------------------------------------- validation

    def _check_no_fold(self) -> None:
        """The radial mapping r -> r R(r) must increase out to the image corners."""
        c = self.corner_pixels()
        rd_max = float(np.max(np.hypot((c[:, 0] - self.cx) / self.fx, (c[:, 1] - self.cy) / self.fy)))
        r = np.linspace(0.0, 4.0 * rd_max + 1.0, 20001)
        r2 = r * r
        rd = r * (1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3)))
        slope = 1.0 + r2 * (3.0 * self.k1 + r2 * (5.0 * self.k2 + 7.0 * self.k3 * r2))
        reach = np.nonzero(rd >= rd_max)[0]
        fold = np.nonzero(slope <= 0.0)[0]
        if reach.size == 0 or (fold.size and fold[0] <= reach[0]):
            where = f"at normalised radius {r[fold[0]]:.4g}" if fold.size else "before the corners"
            raise InputError(
                f"camera.distortion = {self.distortion!r}: folds the image (the radial mapping "
                f"r -> r(1 + k1 r^2 + k2 r^4 + k3 r^6) stops increasing {where}, inside the "
                f"image diagonal, normalised radius {rd_max:.4g}); expected a distortion that "
                "is monotonic over the image"
            )

    def _check_undistort_converges(self) -> None:
        n = tol.UNDISTORT_CHECK_GRID
        u, v = np.meshgrid(
            np.linspace(-0.5, self.width - 0.5, n), np.linspace(-0.5, self.height - 0.5, n)
        )
        px = np.column_stack([u.ravel(), v.ravel()])
        xn = (px[:, 0] - self.cx) / self.fx
        yn = (px[:, 1] - self.cy) / self.fy
        x, y = undistort_normalized(xn, yn, self.distortion, tol.UNDISTORT_ITERATIONS_KERNEL)
        xd, yd = distort_normalized(x, y, self.distortion)
        err = np.hypot((xd - xn) * self.fx, (yd - yn) * self.fy)
        if not np.all(np.isfinite(err)) or err.max() > tol.UNDISTORT_RESIDUAL_PX:
            raise InputError(
                f"camera.distortion = {self.distortion!r}: the lens model cannot be inverted "
                f"over the image (residual {np.nanmax(err):.3g} px after "
                f"{tol.UNDISTORT_ITERATIONS_KERNEL} Newton steps); expected a milder distortion"
            )

    # ---------------------------------------------------------------- projection

    def distort(self, pixels_undistorted: ArrayLike) -> NDArray[np.float64]:
        """Ideal pinhole pixels (N, 2) -> distorted (observed) pixels (N, 2) [px]."""
        p = _as_n2(pixels_undistorted, "pixels_undistorted")
        x = (p[:, 0] - self.cx) / self.fx
        y = (p[:, 1] - self.cy) / self.fy
        xd, yd = distort_normalized(x, y, self.distortion)
        return np.column_stack([self.fx * xd + self.cx, self.fy * yd + self.cy])

    def undistort(self, pixels: ArrayLike, *, check: bool = True) -> NDArray[np.float64]:
        """Distorted (observed) pixels (N, 2) -> ideal pinhole pixels (N, 2) [px].

        Newton iteration; with ``check`` an :class:`InputError` is raised when any finite
        input does not converge to :data:`~lunarsim.render.tolerances.UNDISTORT_RESIDUAL_PX`.
        """
        p = _as_n2(pixels)
        if not self.has_distortion:
            return p.copy()
        xn = (p[:, 0] - self.cx) / self.fx
        yn = (p[:, 1] - self.cy) / self.fy
        x, y = undistort_normalized(xn, yn, self.distortion, tol.UNDISTORT_ITERATIONS)
        if check:
            xd, yd = distort_normalized(x, y, self.distortion)
            err = np.hypot((xd - xn) * self.fx, (yd - yn) * self.fy)
            bad = np.isfinite(xn + yn) & ~(err <= tol.UNDISTORT_RESIDUAL_PX)
            if bad.any():
                raise InputError(
                    f"pixels: undistortion did not converge for {int(bad.sum())} of {len(p)} "
                    f"points (e.g. {p[bad][0].tolist()!r}, residual {np.nanmax(err[bad]):.3g} px); "
                    "expected pixels on or near the image"
                )
        return np.column_stack([self.fx * x + self.cx, self.fy * y + self.cy])

    def project(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        """Project camera-frame points onto the (distorted) image.

        Parameters
        ----------
        points_cam : (N, 3) float
            Points in the OpenCV camera frame [m].

        Returns
        -------
        pixels : (N, 2) float64
            (u, v) [px]; NaN for points with z <= 0 (behind the camera).
        """
        p = _as_n3(points_cam, "points_cam")
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
            x, y = p[:, 0] / z, p[:, 1] / z
        xd, yd = distort_normalized(x, y, self.distortion) if self.has_distortion else (x, y)
        return np.column_stack([self.fx * xd + self.cx, self.fy * yd + self.cy])

    def project_pinhole(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        """Like :meth:`project` without lens distortion (the ideal pinhole image)."""
        p = _as_n3(points_cam, "points_cam")
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
            return np.column_stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy])

    def unproject(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Observed pixels (N, 2) -> unit ray directions (N, 3) in the OpenCV camera frame."""
        p = self.undistort(pixels)
        d = np.column_stack(
            [(p[:, 0] - self.cx) / self.fx, (p[:, 1] - self.cy) / self.fy, np.ones(len(p))]
        )
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def rays(self, pixels: ArrayLike, pose: Pose) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Rays through observed pixels, in the frame of ``pose`` (site frame).

        Returns
        -------
        origins : (N, 3) float64 [m]
        directions : (N, 3) float64, unit
        """
        d_cam = self.unproject(pixels)
        d = pose.site_from_cam.apply(d_cam)
        return np.broadcast_to(pose.position_site, d.shape).copy(), d

    def pixel_centers(self) -> NDArray[np.float64]:
        """(height * width, 2) pixel centres (u, v) in row-major order."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)

    def in_image(self, pixels: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """(N,) True where a pixel position lies on the image (edges included, +margin)."""
        p = _as_n2(pixels)
        m = margin_px + 0.5
        return (
            (p[:, 0] >= -m)
            & (p[:, 0] <= self.width - 1 + m)
            & (p[:, 1] >= -m)
            & (p[:, 1] <= self.height - 1 + m)
        )


# --------------------------------------------------------------------------- pose


@dataclass(frozen=True)
class Pose:
    """Camera pose in a site frame.

    Attributes
    ----------
    site_from_cam : Rotation
        Rotation of OpenCV camera vectors into site (ENU) vectors.
    position_site : (3,) float64
        Camera centre in the site frame [m].
    """

    site_from_cam: Rotation
    position_site: NDArray[np.float64]

    def __post_init__(self) -> None:
        p = np.asarray(self.position_site, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise bad_value("pose.position_site", self.position_site, "three finite numbers [m]")
        if not isinstance(self.site_from_cam, Rotation) or not self.site_from_cam.single:
            raise bad_value("pose.site_from_cam", self.site_from_cam, "a single scipy Rotation")
        object.__setattr__(self, "position_site", p)

    @classmethod
    def look_at(cls, eye_site: ArrayLike, target_site: ArrayLike, up: ArrayLike = (0.0, 1.0, 0.0)) -> Pose:
        """Camera at ``eye_site`` looking at ``target_site``; image up as close to ``up``."""
        return cls(look_at(eye_site, target_site, up), np.asarray(eye_site, dtype=np.float64))

    @classmethod
    def from_view(
        cls,
        target_site: ArrayLike,
        altitude_m: float,
        off_nadir_rad: float = 0.0,
        azimuth_rad: float = 0.0,
    ) -> Pose:
        """Camera ``altitude_m`` above ``target_site`` (along site up), looking at it.

        The camera is displaced horizontally by ``altitude_m * tan(off_nadir)`` opposite to
        ``azimuth`` (from north towards east), so it looks towards ``azimuth``; the image top
        points towards ``azimuth`` (north for a nadir view with azimuth 0).
        """
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise bad_value("view.altitude_m", altitude_m, "a height > 0 [m]")
        if not (0.0 <= off_nadir_rad < math.radians(89.0)):
            raise bad_value("view.off_nadir", off_nadir_rad, "an angle in [0, 89) deg")
        t = np.asarray(target_site, dtype=np.float64).reshape(3)
        horiz = np.array([math.sin(azimuth_rad), math.cos(azimuth_rad), 0.0])
        eye = t + np.array([0.0, 0.0, altitude_m]) - altitude_m * math.tan(off_nadir_rad) * horiz
        return cls.look_at(eye, t, up=horiz)

    @classmethod
    def from_pf(cls, site: SiteFrame, pf_from_cam: Rotation, position_pf: ArrayLike) -> Pose:
        """Pose from a planet-fixed attitude and position (float64)."""
        return cls(
            site.pf_from_site.inv() * pf_from_cam,
            site.from_pf(np.asarray(position_pf, dtype=np.float64).reshape(3)),
        )

    def pf_from_cam(self, site: SiteFrame) -> Rotation:
        """Rotation of camera vectors into planet-fixed vectors."""
        return site.pf_from_site * self.site_from_cam

    def position_pf(self, site: SiteFrame) -> NDArray[np.float64]:
        """Camera centre in the planet-fixed frame [m], float64."""
        return site.to_pf(self.position_site)

    def cam_from_site(self, points_site: ArrayLike) -> NDArray[np.float64]:
        """Site points (N, 3) -> OpenCV camera-frame points (N, 3) [m]."""
        p = _as_n3(points_site, "points_site")
        return self.site_from_cam.inv().apply(p - self.position_site)

    def interpolate(self, other: Pose, t: float) -> Pose:
        """Pose at fraction ``t`` from ``self`` (0) to ``other`` (1): slerp + lerp."""
        rots = Rotation.concatenate([self.site_from_cam, other.site_from_cam])
        r = Slerp([0.0, 1.0], rots)([t])[0]
        return Pose(r, (1.0 - t) * self.position_site + t * other.position_site)

    def mitsuba_to_world(self, offset_site: ArrayLike = (0.0, 0.0, 0.0)) -> NDArray[np.float64]:
        """(4, 4) Mitsuba sensor ``to_world`` in the render frame ``site - offset_site``.

        Columns: Mitsuba's x (left), y (up), z (forward) axes and the camera position, via
        :data:`MITSUBA_FROM_OPENCV`.
        """
        m = np.eye(4)
        m[:3, :3] = self.site_from_cam.as_matrix() @ MITSUBA_FROM_OPENCV
        m[:3, 3] = self.position_site - np.asarray(offset_site, dtype=np.float64)
        return m
