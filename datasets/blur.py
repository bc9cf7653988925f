"""Prescribed motion blur: the camera motion over an exposure that gives a blur of N pixels.

The thesis's motion-blur studies (§10.2) sweep translational, rotational and zoom blur in
image pixels at constant image brightness. :func:`blurred_poses` adds to the trajectory's own
shutter-open and -close poses a camera motion sized from ``trajectory.images.blur``
(:class:`~lunarsim.datasets.config.ImageBlurConfig`), symmetric about the mid-exposure pose:

* position: ``open = m - h - d / 2``, ``close = m + h + d / 2`` (``m`` the mid position, ``h``
  half the trajectory's displacement over the exposure, ``d`` the prescribed displacement);
* attitude: ``open = M G^-1``, ``close = M G`` with ``M`` the mid attitude and ``G`` the
  rotation whose vector is the trajectory's half rotation (camera frame) plus half the
  prescribed roll about the boresight.

Both are exact for the interpolation the renderer and the labels use (slerp + lerp,
:meth:`lunarsim.render.camera.Pose.interpolate`): the pose half way from open to close is
``(M, m)``, the trajectory's, so labels and ground truth do not move; the exposure is not
touched. Sizes (``Z`` the depth of the boresight ground point on the sphere of radius
``ground_radius_m`` from the mid pose, ``f`` the focal length [px], ``r = hypot(W, H) / 2`` the
corner radius [px]): translation ``N Z / f`` parallel to the image plane; roll
``2 asin(N / 2r)`` (the corner's chord); zoom ``N Z / r`` along the boresight (towards the
ground). :func:`lunarsim.nav.sweep.blur_px` measures the same three quantities from the poses.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from lunarsim.errors import ConfigError

#: Below this length the velocity's image-plane component gives no direction [m/s].
_MIN_IMAGE_PLANE_SPEED_M_S = 1e-9


def corner_radius_px(width_px: int, height_px: int) -> float:
    """Distance from the image centre to its outer corner [px]."""
    return 0.5 * math.hypot(width_px, height_px)


def boresight_depth_m(position_pf: NDArray, boresight_pf: NDArray, ground_radius_m: float) -> float | None:
    """Distance [m] from the camera along the (unit) boresight to the sphere of radius
    ``ground_radius_m`` (the nearer intersection), None when the boresight misses it."""
    o = np.asarray(position_pf, dtype=np.float64)
    d = np.asarray(boresight_pf, dtype=np.float64)
    b = float(o @ d)
    disc = b * b - (float(o @ o) - ground_radius_m**2)
    if disc < 0.0:
        return None
    t = -b - math.sqrt(disc)
    return t if t > 0.0 else None


def blur_motion_cam(blur, camera, depth_m: float, velocity_cam: NDArray | None = None):
    """The prescribed motion over the whole exposure in the mid-exposure camera frame.

    Parameters
    ----------
    blur : ImageBlurConfig
    camera : lunarsim.render.camera.Camera
        Intrinsics (``fx``, ``fy``, ``width``, ``height``).
    depth_m : float
        Depth of the boresight ground point [m].
    velocity_cam : (3,) float, optional
        Camera velocity in the camera frame [m/s] (the default translation direction).

    Returns
    -------
    displacement_cam : (3,) float64
        Camera displacement from shutter open to close [m], OpenCV camera frame.
    roll_rad : float
        Roll about the boresight (+z) from open to close [rad].
    """
    d = np.zeros(3)
    if blur.translation_blur_px > 0.0:
        if blur.translation_direction_deg is not None:
            phi = math.radians(blur.translation_direction_deg)
            e = np.array([math.cos(phi), math.sin(phi)])
        else:
            v = np.zeros(2) if velocity_cam is None else np.asarray(velocity_cam, dtype=np.float64)[:2]
            n = float(np.linalg.norm(v))
            e = v / n if n > _MIN_IMAGE_PLANE_SPEED_M_S else np.array([1.0, 0.0])
        # a shift (dx, dy) moves a point at depth Z by -(fx dx, fy dy) / Z pixels
        d[:2] = blur.translation_blur_px * depth_m * np.array([e[0] / camera.fx, e[1] / camera.fy])
    r = corner_radius_px(camera.width, camera.height)
    if blur.zoom_blur_px > 0.0:
        d[2] = blur.zoom_blur_px * depth_m / r
    roll = 2.0 * math.asin(blur.rotation_blur_px / (2.0 * r)) if blur.rotation_blur_px > 0.0 else 0.0
    return d, roll


def blurred_poses(p_open, p_close, blur, camera, site, *, ground_radius_m: float, velocity_pf=None, frame=None):
    """Shutter-open and -close poses with the prescribed blur added (module documentation).

    Parameters
    ----------
    p_open, p_close : lunarsim.render.camera.Pose
        The trajectory's poses at shutter open and close (site frame ``site``).
    blur : ImageBlurConfig
    camera : lunarsim.render.camera.Camera
    site : lunarsim.frames.SiteFrame
    ground_radius_m : float
        Radius of the ground sphere (the site's terrain level) [m].
    velocity_pf : (3,) float, optional
        Camera velocity, planet-fixed [m/s] (default translation direction).
    frame : int, optional
        Frame index, for the error message.

    Returns
    -------
    (Pose, Pose)
        Open and close poses; ``p_open`` and ``p_close`` unchanged when ``blur`` is off.
    """
    from lunarsim.render.camera import Pose

    if not blur.enabled:
        return p_open, p_close
    mid = p_open.interpolate(p_close, 0.5)
    pf_from_cam = mid.pf_from_cam(site)
    depth = boresight_depth_m(mid.position_pf(site), pf_from_cam.apply([0.0, 0.0, 1.0]), ground_radius_m)
    if depth is None:
        where = "" if frame is None else f" of frame {frame}"
        raise ConfigError(
            f"trajectory.images.blur = {blur.model_dump()!r}: the boresight{where} misses the ground, "
            "and a prescribed blur is sized at the boresight's ground point: expected a camera "
            "that looks at the ground (or no prescribed blur)"
        )
    v_cam = None if velocity_pf is None else pf_from_cam.inv().apply(np.asarray(velocity_pf, dtype=np.float64))
    d_cam, roll = blur_motion_cam(blur, camera, depth, v_cam)
    half_rot = mid.site_from_cam.inv() * p_close.site_from_cam  # trajectory's half rotation, cam frame
    g = Rotation.from_rotvec(half_rot.as_rotvec() + np.array([0.0, 0.0, 0.5 * roll]))
    half_pos = 0.5 * (p_close.position_site - p_open.position_site) + 0.5 * mid.site_from_cam.apply(d_cam)
    return (Pose(mid.site_from_cam * g.inv(), mid.position_site - half_pos),
            Pose(mid.site_from_cam * g, mid.position_site + half_pos))  # fmt: skip
