"""Mitsuba scene of one terrain patch: built once, re-rendered per camera pose.

* The mesh is created **in memory** (``mi.Mesh`` + ``mi.traverse`` of its vertex, face and
  normal buffers; no temporary files).
* Coordinates are float32 in a **render frame** = the patch's site frame translated by
  ``offset_site`` (the centre of the mesh bounding box), so vertices and camera stay near the
  origin; planet-fixed positions are kept in float64 outside Mitsuba.
* Embree's robust mode (``embree_use_robust_intersections``) is on: default Embree lets a few
  rays through shared triangle edges of a heightfield.
* Per frame only the sensor's ``to_world``/``to_world_close`` change through ``mi.traverse``
  (opaque variables), so the compiled kernels are reused.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lunarsim.errors import InputError
from lunarsim.frames import SiteFrame

from .camera import Camera, Pose
from .sun import SHADOW_RAY_MAX_M, Sun, integrator_dict, load_emitter, relight, same_sun

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TerrainMesh:
    """Triangle mesh of a terrain patch in its site frame.

    Attributes
    ----------
    vertices_site : (N, 3) float64 [m]
    faces : (M, 3) int
        Counter-clockwise seen from above (normals up).
    vertex_normals : (N, 3) float32 or None
    site : SiteFrame
    resolution_m : float
        Typical edge length [m] (pixel-footprint tolerances).
    albedo : (N,) float32 or None
        Per-vertex albedo multiplier of the terrain's geology (``HeightPatch.albedo``: crater
        maturity); None: none.
    vertex_resolution_m : (N,) float64 or None
        Per-vertex cell [m] where it varies (a clipmap's levels: ``vertex_resolution_m``);
        None: ``resolution_m`` everywhere.
    """

    vertices_site: NDArray[np.float64]
    faces: NDArray[np.int64]
    vertex_normals: NDArray[np.float32] | None
    site: SiteFrame
    resolution_m: float
    albedo: NDArray[np.float32] | None = None
    vertex_resolution_m: NDArray[np.float64] | None = None

    @classmethod
    def from_patch(cls, patch: Any) -> TerrainMesh:
        """From a :class:`lunarsim.terrain.HeightPatch` (or anything with ``to_mesh()``,
        ``site`` and ``resolution_m``)."""
        for attr in ("to_mesh", "site"):
            if not hasattr(patch, attr):
                raise InputError(f"patch = {type(patch).__name__}: expected a HeightPatch (no {attr!r})")
        m = patch.to_mesh()
        v = np.asarray(m.vertices, dtype=np.float64)
        f = np.asarray(m.faces)
        n = getattr(m, "vertex_normals", None)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
            raise InputError(f"patch mesh vertices have shape {v.shape}: expected (N >= 3, 3)")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1 or f.min() < 0 or f.max() >= len(v):
            raise InputError(f"patch mesh faces have shape {f.shape}: expected (M, 3) indices into the vertices")
        res = float(getattr(patch, "resolution_m", 0.0) or _edge_length(v, f))
        alb = getattr(patch, "albedo", None)
        if alb is not None:
            alb = np.asarray(alb, dtype=np.float32).reshape(-1)
            if alb.size != len(v):
                raise InputError(f"patch albedo has {alb.size} values: expected one per vertex ({len(v)})")
        vres = getattr(patch, "vertex_resolution_m", None)
        if vres is not None:
            vres = np.asarray(vres, dtype=np.float64).reshape(-1)
            if vres.size != len(v):
                raise InputError(f"patch vertex_resolution_m has {vres.size} values: expected one per vertex ({len(v)})")
        return cls(v, f, None if n is None else np.asarray(n, dtype=np.float32), patch.site, res, alb, vres)

    def offset(self) -> NDArray[np.float64]:
        """Render-frame origin in the site frame: centre of the bounding box [m]."""
        return 0.5 * (self.vertices_site.min(axis=0) + self.vertices_site.max(axis=0))


def _edge_length(v: NDArray, f: NDArray) -> float:
    e = v[f[:, 1]] - v[f[:, 0]]
    return float(np.median(np.linalg.norm(e, axis=1)))


def make_mitsuba_mesh(mi, mesh: TerrainMesh, offset_site: NDArray, *, bsdf=None,
                      attributes: dict[str, NDArray] | None = None, name: str = "terrain"):
    """Build the ``mi.Mesh`` in memory (float32 render-frame coordinates).

    Parameters
    ----------
    mi : module
    mesh : TerrainMesh
    offset_site : (3,) float64
        Render-frame origin in the site frame [m].
    bsdf : mitsuba.BSDF, optional
        Default: Mitsuba's ``diffuse`` (reflectance 0.5).
    attributes : dict, optional
        Per-vertex float attributes (name -> (N,) or (N, k)), e.g. ``vertex_albedo``.
    """
    v = (mesh.vertices_site - np.asarray(offset_site, dtype=np.float64)).astype(np.float32)
    has_n = mesh.vertex_normals is not None
    m = mi.Mesh(name, len(v), len(mesh.faces), has_vertex_normals=has_n)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(v.ravel())
    params["faces"] = mi.UInt32(np.ascontiguousarray(mesh.faces, dtype=np.uint32).ravel())
    if has_n:
        params["vertex_normals"] = mi.Float(np.ascontiguousarray(mesh.vertex_normals, np.float32).ravel())
    params.update()
    for key, values in (attributes or {}).items():
        a = np.asarray(values, dtype=np.float32)
        m.add_attribute(key, 1 if a.ndim == 1 else a.shape[1], mi.Float(a.ravel()))
    if bsdf is not None:
        m.set_bsdf(bsdf)
    return m


def opaque_point(mi, p: NDArray):
    """A width-1 ``mi.Point3f`` holding ``p`` as data (not as kernel literals)."""
    a = np.asarray(p, dtype=np.float32).reshape(3, 1)
    return mi.Point3f(mi.Float(a[0]), mi.Float(a[1]), mi.Float(a[2]))


class TerrainScene:
    """A Mitsuba scene for one patch, camera and sun; render it for any pose.

    Parameters
    ----------
    mesh : TerrainMesh
    camera : Camera
    sun : Sun
    bsdf : mitsuba.BSDF, optional
        Terrain reflectance (default Mitsuba ``diffuse`` 0.5).
    attributes : dict, optional
        Per-vertex attributes for the BSDF (``vertex_albedo``).
    spp : int
    bounces : int
        1: direct light (``direct`` integrator, emitter sampling only); > 1: ``path``.
    far_clip : float
        Longest camera ray [m].
    """

    def __init__(
        self,
        mesh: TerrainMesh,
        camera: Camera,
        sun: Sun,
        *,
        bsdf=None,
        attributes: dict[str, NDArray] | None = None,
        spp: int = 16,
        bounces: int = 1,
        far_clip: float = 1e12,
        sampler: str = "independent",
    ) -> None:
        from . import backend
        from .mitsuba_sensor import make_sensor

        mi = backend.init()
        self.mi = mi
        self.mesh = mesh
        self.camera = camera
        self.sun = sun
        self.spp = int(spp)
        self.offset_site = mesh.offset()
        self.terrain = make_mitsuba_mesh(mi, mesh, self.offset_site, bsdf=bsdf, attributes=attributes)
        self.sensor = make_sensor(camera, spp=spp, far_clip=far_clip, sampler=sampler)
        d = {
            "type": "scene",
            "embree_use_robust_intersections": True,
            "integrator": integrator_dict(bounces, sun.model),
            "sensor": self.sensor,
            "terrain": self.terrain,
            "sun": load_emitter(mi, sun, self._probe_points()),
        }
        self.emitter = d["sun"]
        self.scene = mi.load_dict(d)
        self.params = mi.traverse(self.scene)
        self._pose: tuple[Pose, Pose | None] | None = None

    def _probe_points(self) -> NDArray[np.float64]:
        """Corners and centre of the mesh bounding box, render frame."""
        lo = self.mesh.vertices_site.min(axis=0) - self.offset_site
        hi = self.mesh.vertices_site.max(axis=0) - self.offset_site
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return np.vstack([corners, 0.5 * (lo + hi)])

    def set_sun(self, sun: Sun) -> None:
        """Light the scene with another Sun of the same model without rebuilding it.

        The disk Sun is re-pointed through opaque variables (:func:`~lunarsim.render.sun.relight`):
        no new BVH, no recompiled kernel, the bytes of a scene built with ``sun``. The point
        Sun (Mitsuba's ``directional``) cannot move: InputError unless ``sun`` equals the
        current one.
        """
        if same_sun(sun, self.sun):
            return
        if sun.model != self.sun.model:
            raise InputError(f"illumination.sun_model = {sun.model!r}: this scene was built for the "
                             f"{self.sun.model!r} Sun; build a new scene")
        relight(self.emitter, sun)
        self.sun = sun

    # ---------------------------------------------------------------- frames

    @property
    def site(self) -> SiteFrame:
        return self.mesh.site

    def to_render(self, points_site: NDArray) -> NDArray[np.float64]:
        """Site points -> render-frame points (float64)."""
        return np.asarray(points_site, dtype=np.float64) - self.offset_site

    def set_pose(self, pose_open: Pose, pose_close: Pose | None = None) -> None:
        """Update the sensor pose(s) through ``mi.traverse`` (no kernel recompilation)."""
        mi = self.mi
        a = pose_open.mitsuba_to_world(self.offset_site)
        b = a if pose_close is None else pose_close.mitsuba_to_world(self.offset_site)
        self.params["sensor.to_world"] = mi.Matrix4f(a)
        self.params["sensor.to_world_close"] = mi.Matrix4f(b)
        self.params.update()
        self.sensor.moving = not np.array_equal(a, b)
        self._pose = (pose_open, pose_close)

    def render(self, *, seed: int, spp: int | None = None) -> NDArray[np.float32]:
        """Render the current pose: (height, width) float32 radiance [W m^-2 sr^-1]."""
        img = self.mi.render(self.scene, sensor=self.sensor, seed=int(seed), spp=int(spp or self.spp))
        return np.array(img, dtype=np.float32).reshape(self.camera.height, self.camera.width)

    def terrain_above(self, position_site: NDArray) -> float | None:
        """Height [m] of terrain above a site point along +z (None when nothing is above)."""
        mi = self.mi
        o = self.to_render(np.asarray(position_site, dtype=np.float64).reshape(1, 3))[0]
        # Width-1 arrays, not Python floats: literals would compile a new kernel per pose.
        ray = mi.Ray3f(opaque_point(mi, o), mi.Vector3f(0.0, 0.0, 1.0))
        ray.maxt = SHADOW_RAY_MAX_M
        si = self.scene.ray_intersect(ray)
        t = float(np.array(si.t)[0])
        return t if bool(np.array(si.is_valid())[0]) and np.isfinite(t) else None
