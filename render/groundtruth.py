"""Exact per-pixel ground-truth layers from ``scene.ray_intersect`` at pixel centres.

The rays are the camera model's own rays through the **centre** of each (distorted) pixel
(:meth:`lunarsim.render.camera.Camera.rays`), traced once each: no AOV integrator (which in
Mitsuba 3.9 re-renders radiance and averages integer AOVs over samples).

Layers (``H x W``; NaN, -1 or False where the ray misses the terrain)

``range_m`` float32
    Distance camera centre -> surface point along the ray [m].
``depth_m`` float32
    z-depth in the OpenCV camera frame, ``range * cos(angle to the boresight)`` [m].
``position_pf`` float64 (H, W, 3)
    Planet-fixed surface point [m], composed in float64 through the site origin.
``normal_site`` float32 (H, W, 3)
    Unit shading normal (interpolated vertex normals, what the BSDF uses) in the site frame.
``incidence_rad``, ``emission_rad`` float32
    Angles between that normal and the directions to the Sun centre / to the camera.
``lit`` bool
    The Sun's **centre** is above the local surface (cos i > 0) and a shadow ray from the
    point towards the Sun centre escapes the terrain. Penumbra pixels are lit or not by
    that single ray; the radiance layer carries the partial disk.
``crater_id`` int64
    Id of the catalog crater whose rim ellipse contains the point (orthogonal projection on
    the crater's rim plane); where rims are nested the **smallest** crater (by rim-ellipse
    area, in practice the younger superposed one) wins. -1 outside every crater.
``hit`` bool
    The pixel-centre ray hits the terrain.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lunarsim.frames import SiteFrame

from .camera import Camera, Pose
from .sun import SHADOW_RAY_MAX_M, Sun

#: Names of the layers, in the order :meth:`GroundTruth.layers` returns them.
LAYER_NAMES = (
    "range_m",
    "depth_m",
    "position_pf",
    "normal_site",
    "incidence_rad",
    "emission_rad",
    "lit",
    "crater_id",
    "hit",
)


@dataclass
class GroundTruth:
    """Ground-truth layers of one frame (see the module docstring for each)."""

    range_m: NDArray[np.float32]
    depth_m: NDArray[np.float32]
    normal_site: NDArray[np.float32]
    incidence_rad: NDArray[np.float32]
    emission_rad: NDArray[np.float32]
    lit: NDArray[np.bool_]
    crater_id: NDArray[np.int64]
    hit: NDArray[np.bool_]
    position_site: NDArray[np.float64] = field(repr=False)
    """(H, W, 3) float64 surface points in the site frame (NaN on misses)."""
    site: SiteFrame = field(repr=False)
    """The patch's site frame (georeference of ``position_site``)."""

    @cached_property
    def position_pf(self) -> NDArray[np.float64]:
        """(H, W, 3) float64 planet-fixed surface points, composed through the site origin
        (computed on first use: 24 MB per megapixel that most frames never need)."""
        return self.site.to_pf(self.position_site)

    @property
    def shadow(self) -> NDArray[np.bool_]:
        """Terrain pixels whose Sun centre is hidden (hit & ~lit)."""
        return self.hit & ~self.lit

    def layers(self) -> dict[str, NDArray]:
        """The layers by name (:data:`LAYER_NAMES`)."""
        return {k: getattr(self, k) for k in LAYER_NAMES}


@lru_cache(maxsize=4)
def pixel_center_rays_cam(camera: Camera) -> NDArray[np.float64]:
    """(H*W, 3) unit rays through every pixel centre, OpenCV camera frame (cached per camera)."""
    r = camera.unproject(camera.pixel_centers())
    r.setflags(write=False)
    return r


def device_array(mi, values: NDArray):
    """A drjit-allocated ``mi.Float`` holding ``values`` (float32).

    Arrays built straight from numpy buffers are mapped with the buffer's own alignment,
    which is baked into the kernels that read them: a new alignment compiles a new kernel.
    One opaque add copies the data into drjit's (64-byte aligned) memory.
    """
    import drjit as dr

    x = mi.Float(np.ascontiguousarray(values, dtype=np.float32)) + dr.opaque(mi.Float, 0.0)
    dr.eval(x)
    return x


def device_vectors(mi, v: NDArray):
    """(N, 3) float array -> drjit-allocated ``mi.Vector3f`` (see :func:`device_array`)."""
    v = np.asarray(v)
    return mi.Vector3f(*(device_array(mi, v[:, k]) for k in range(3)))


_DEVICE_RAYS: dict = {}


def _pixel_rays_device(mi, camera: Camera):
    """Pixel-centre rays of ``camera`` (cam frame) as a drjit ``Vector3f`` (cached, 2 cameras)."""
    key = (mi.variant(), camera)
    if key not in _DEVICE_RAYS:
        while len(_DEVICE_RAYS) >= 2:
            _DEVICE_RAYS.pop(next(iter(_DEVICE_RAYS)))
        _DEVICE_RAYS[key] = device_vectors(mi, pixel_center_rays_cam(camera))
    return _DEVICE_RAYS[key]


def _opaque_matrix3(mi, m: NDArray):
    import drjit as dr

    r = mi.Matrix3f(np.asarray(m, dtype=np.float64))
    dr.make_opaque(r)
    return r


def _unit_angle(a, b):
    """Angle between unit drjit vectors, accurate at 0 and pi: 2 atan2(|a - b|, |a + b|)."""
    import drjit as dr

    return 2.0 * dr.atan2(dr.norm(a - b), dr.norm(a + b))


def trace_pixels(scene, camera: Camera, pose: Pose, pixels: NDArray | None = None):
    """Trace camera rays through pixel positions with ``scene.ray_intersect``.

    Parameters
    ----------
    scene : lunarsim.render.scene.TerrainScene
    camera : Camera
    pose : Pose
        Pose in the site frame.
    pixels : (N, 2) float, optional
        Observed (distorted) pixel positions; default every pixel centre (row-major).

    Returns
    -------
    hit : (N,) bool
    t : (N,) float64 range [m] (NaN on misses)
    si : mitsuba.SurfaceInteraction3f
    dirs_site : (N, 3) float64 unit ray directions
    """
    import drjit as dr

    mi = scene.mi
    from .scene import opaque_point

    o = opaque_point(mi, scene.to_render(pose.position_site[None, :])[0])
    if pixels is None:
        rot = pose.site_from_cam.as_matrix()
        dirs = pixel_center_rays_cam(camera) @ rot.T
        d = _opaque_matrix3(mi, rot) @ _pixel_rays_device(mi, camera)
    else:
        dirs = camera.rays(np.asarray(pixels, dtype=np.float64), pose)[1]
        d = device_vectors(mi, dirs)
    ray = mi.Ray3f(o, d)  # data, not literals: the kernels are reused across poses
    ray.maxt = SHADOW_RAY_MAX_M  # everything nearer than that
    si = scene.scene.ray_intersect(ray, ray_flags=+mi.RayFlags.All, coherent=True)
    valid = si.is_valid() & (si.t < SHADOW_RAY_MAX_M)
    dr.eval(si, valid)
    t = np.array(si.t, dtype=np.float64)
    hit = np.array(valid, dtype=bool) & np.isfinite(t)
    t[~hit] = np.nan
    return hit, t, si, dirs


def _frame_layers(scene, camera: Camera, pose: Pose, sun: Sun) -> dict[str, NDArray]:
    """One drjit kernel for a frame's per-pixel layers (float32, NaN on misses).

    The camera and shadow rays are traced and the angles computed in the same kernel; the
    inputs are the cached pixel rays plus an opaque pose and Sun, so it compiles once per camera.
    """
    import drjit as dr

    mi = scene.mi
    from .scene import opaque_point

    rays = _pixel_rays_device(mi, camera)
    o = opaque_point(mi, scene.to_render(pose.position_site[None, :])[0])
    d = _opaque_matrix3(mi, pose.site_from_cam.as_matrix()) @ rays
    ray = mi.Ray3f(o, d)
    ray.maxt = SHADOW_RAY_MAX_M
    si = scene.scene.ray_intersect(ray, ray_flags=mi.RayFlags.Minimal | mi.RayFlags.ShadingFrame, coherent=True)
    hit = si.is_valid() & (si.t < SHADOW_RAY_MAX_M)
    n = si.sh_frame.n
    s = dr.opaque(mi.Vector3f, tuple(float(x) for x in sun.direction_site))  # data: one kernel for every Sun
    facing = hit & (dr.dot(n, s) > 0.0)
    sray = si.spawn_ray(s)  # spawn_ray offsets the origin off the surface
    sray.maxt = SHADOW_RAY_MAX_M
    lit = facing & ~scene.scene.ray_test(sray, facing)
    nan = mi.Float(float("nan"))
    t = dr.select(hit, si.t, nan)
    out = {
        "t": t,
        "depth": t * rays.z,  # cos of the angle to the boresight = the cam-frame z of the ray
        "n": dr.select(hit, n, mi.Vector3f(nan)),
        "inc": dr.select(hit, _unit_angle(n, s), nan),
        "emi": dr.select(hit, _unit_angle(n, -d), nan),
        "lit": lit,
        "hit": hit,
    }
    dr.eval(out)
    return {k: np.array(v) for k, v in out.items()}


def compute_ground_truth(
    scene,
    camera: Camera,
    pose: Pose,
    sun: Sun,
    *,
    catalog: Any = None,
    crater_geometry: Any = None,
    crater_id: NDArray[np.int64] | None = None,
) -> GroundTruth:
    """All ground-truth layers of one frame.

    Parameters
    ----------
    scene : lunarsim.render.scene.TerrainScene
    camera : Camera
    pose : Pose
        Camera pose in the patch's site frame.
    sun : Sun
    catalog : CraterCatalog, optional
        For the ``crater_id`` layer (all -1 without it).
    crater_geometry : lunarsim.render.labels.CraterGeometry, optional
        Precomputed geometry of (a subset of) the catalog in this site frame.
    crater_id : (H, W) int64, optional
        The crater-id layer of this very pose and scene, computed before (it does not depend
        on the Sun); used as is instead of ``catalog`` / ``crater_geometry``.
    """
    h, w = camera.height, camera.width
    g = _frame_layers(scene, camera, pose, sun)
    hit = g["hit"].astype(bool, copy=False)
    # float64 composition of the surface points: float32 range x float64 direction.
    p_site = pixel_center_rays_cam(camera) @ pose.site_from_cam.as_matrix().T
    p_site *= g["t"].astype(np.float64)[:, None]
    p_site += pose.position_site
    if crater_id is not None:
        crater_id = np.asarray(crater_id, dtype=np.int64).reshape(-1)
    else:
        crater_id = np.full(len(hit), -1, dtype=np.int64)
        if crater_geometry is None and catalog is not None and len(catalog):
            from .labels import CraterGeometry

            crater_geometry = CraterGeometry.from_catalog(catalog, scene.site)
        if crater_geometry is not None and len(crater_geometry.ids):
            crater_id[hit] = crater_geometry.id_at(p_site[hit])
    return GroundTruth(
        range_m=g["t"].reshape(h, w),
        depth_m=g["depth"].reshape(h, w),
        normal_site=np.ascontiguousarray(g["n"].T).reshape(h, w, 3),
        incidence_rad=g["inc"].reshape(h, w),
        emission_rad=g["emi"].reshape(h, w),
        lit=g["lit"].astype(bool, copy=False).reshape(h, w),
        crater_id=crater_id.reshape(h, w),
        hit=hit.reshape(h, w),
        position_site=p_site.reshape(h, w, 3),
        site=scene.site,
    )
