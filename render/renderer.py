"""The renderer: one terrain patch, any number of frames (radiance, ground truth, labels).

Typical use (the dataset engine)::

    from lunarsim.render import Renderer, Pose

    r = Renderer(scenario, patch)              # builds the Mitsuba scene once
    pose = Pose.from_pf(patch.site, pf_from_cam, position_pf)
    radiance = r.render(pose, frame=k)         # (H, W) float32 W m^-2 sr^-1
    gt = r.ground_truth(pose)                  # GroundTruth layers
    table = r.labels(pose, catalog, ground_truth=gt)

Poses are expressed in the patch's site frame (:class:`~lunarsim.render.camera.Pose`), with
``Pose.from_pf`` for planet-fixed trajectories. Motion blur: ``render(pose_open, pose_close)``
integrates over the exposure with per-sample poses (slerp/lerp).

Seeds: frame ``k`` renders with Mitsuba seed ``int_seed(seed, "render.mitsuba", k)`` (logged),
``seed`` being the scenario's root seed unless given.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lunarsim.errors import InputError
from lunarsim.rng import int_seed

from .camera import Camera, Pose
from .config import CameraConfig, IlluminationConfig, RenderConfig
from .groundtruth import GroundTruth, compute_ground_truth
from .labels import CraterGeometry, crater_labels
from .scene import TerrainMesh, TerrainScene
from .sun import Sun

log = logging.getLogger(__name__)


@dataclass
class Frame:
    """Everything rendered for one pose."""

    radiance: NDArray[np.float32]
    ground_truth: GroundTruth
    labels: dict[str, NDArray] | None
    mitsuba_seed: int


def _bsdf_for(render: RenderConfig, mesh: TerrainMesh, seed: int):
    """BSDF object + per-vertex attributes for ``render.photometry`` (see photometry.py).

    Falls back to Mitsuba's ``diffuse`` (the Lambert albedo) when the photometry module is
    not importable.
    """
    from . import backend

    mi = backend.init()
    phot = render.photometry
    try:
        from . import photometry
    except ImportError as e:  # pragma: no cover - the module ships with lunarsim
        warnings.warn(f"photometry unavailable ({e}); rendering with Lambert", RuntimeWarning, stacklevel=3)
        return mi.load_dict({"type": "diffuse", "reflectance": {"type": "uniform", "value": 0.12}}), {}
    attrs: dict[str, NDArray] = {}
    scale = None
    values = None
    if phot.albedo_map.enabled:
        from .albedo import vertex_albedo

        if mesh.vertex_resolution_m is None:
            values = vertex_albedo(
                mesh.vertices_site, mesh.site, seed=seed, config=phot.albedo_map, resolution_m=mesh.resolution_m
            )
        else:  # band-limited at each vertex's own cell (a clipmap's levels)
            values = np.empty(len(mesh.vertices_site), dtype=np.float32)
            for r in np.unique(mesh.vertex_resolution_m):
                at = mesh.vertex_resolution_m == r
                values[at] = vertex_albedo(mesh.vertices_site[at], mesh.site, seed=seed, config=phot.albedo_map,
                                           resolution_m=float(r))
    if mesh.albedo is not None:  # the terrain's geology (crater maturity)
        values = mesh.albedo if values is None else values * mesh.albedo
    if values is not None:
        attrs[photometry.VERTEX_ALBEDO] = np.asarray(values, dtype=np.float32)
        scale = {"type": "mesh_attribute", "name": photometry.VERTEX_ALBEDO}
    return photometry.make_bsdf(phot, albedo_scale=scale, mi=mi), attrs


class Renderer:
    """Physically based renderer of one terrain patch.

    Parameters
    ----------
    scenario : lunarsim.config.Scenario, optional
        Source of the camera, illumination and render sections and the root seed.
    patch : HeightPatch
        Terrain patch (anything with ``to_mesh()``, ``site``, ``resolution_m``).
    camera : Camera or CameraConfig, optional
        Overrides ``scenario.camera``.
    illumination : IlluminationConfig, optional
        Overrides ``scenario.illumination``.
    render : RenderConfig, optional
        Overrides ``scenario.render``.
    sun : Sun, optional
        Overrides the sun of ``illumination``.
    bsdf : mitsuba.BSDF, optional
        Overrides ``render.photometry`` (tests; e.g. Mitsuba's ``diffuse``).
    catalog : CraterCatalog, optional
        Default catalog for ``ground_truth``'s crater-id layer and ``labels``.
    seed : int, optional
        Root seed (default ``scenario.seed`` or 0).
    """

    def __init__(
        self,
        scenario: Any = None,
        patch: Any = None,
        *,
        camera: Camera | CameraConfig | None = None,
        illumination: IlluminationConfig | None = None,
        render: RenderConfig | None = None,
        sun: Sun | None = None,
        bsdf: Any = None,
        catalog: Any = None,
        seed: int | None = None,
    ) -> None:
        if patch is None:
            raise InputError("Renderer: patch = None: expected a terrain HeightPatch")
        cam = camera if camera is not None else getattr(scenario, "camera", None) or CameraConfig()
        self.camera = cam if isinstance(cam, Camera) else Camera.from_config(cam)
        self.illumination = illumination or getattr(scenario, "illumination", None) or IlluminationConfig()
        self.config = render or getattr(scenario, "render", None) or RenderConfig()
        self.seed = int(seed if seed is not None else getattr(scenario, "seed", 0))
        from . import backend

        backend.init(self.config.variant, threads=self.config.threads)
        self.mesh = TerrainMesh.from_patch(patch)
        self.site = self.mesh.site
        self.sun = sun or Sun.from_config(self.illumination, self.site)
        attrs: dict[str, NDArray] = {}
        if bsdf is None:
            bsdf, attrs = _bsdf_for(self.config, self.mesh, self.seed)
        self.scene = TerrainScene(
            self.mesh,
            self.camera,
            self.sun,
            bsdf=bsdf,
            attributes=attrs,
            spp=self.config.spp,
            bounces=self.illumination.bounces,
            far_clip=self.config.far_clip_m,
            sampler=self.config.sampler,
        )
        self.catalog = catalog
        self._geometry: tuple[int, CraterGeometry] | None = None
        self._crater_ids: tuple[tuple, NDArray[np.int64]] | None = None
        self._warned_dark = False

    def set_sun(self, sun: Sun, illumination: IlluminationConfig | None = None) -> None:
        """Light the patch with another Sun (same model; see :meth:`TerrainScene.set_sun`).

        The mesh, BVH and compiled kernels are kept: what a frame renders afterwards has the
        bytes a new ``Renderer(..., sun=sun)`` would give. ``illumination``: the section the
        Sun comes from (kept as :attr:`illumination`; its ``bounces`` must be unchanged).
        """
        if illumination is not None:
            if illumination.bounces != self.illumination.bounces:
                raise InputError(f"illumination.bounces = {illumination.bounces!r}: this renderer was built "
                                 f"for {self.illumination.bounces!r}; build a new Renderer")
            self.illumination = illumination
        self.scene.set_sun(sun)
        if self.sun.below_horizon != sun.below_horizon:
            self._warned_dark = False
        self.sun = sun

    # ---------------------------------------------------------------- checks

    def check_pose(self, pose: Pose) -> None:
        """Raise InputError when the camera is below the terrain surface."""
        above = self.scene.terrain_above(pose.position_site)
        if above is not None:
            p = pose.position_site
            raise InputError(
                f"camera position_site = {np.round(p, 3).tolist()!r}: is {above:.3f} m below the "
                "terrain surface; expected a camera above the terrain"
            )

    # ---------------------------------------------------------------- frames

    def mitsuba_seed(self, frame: int, seed: int | None = None) -> int:
        """Mitsuba seed of frame ``frame`` (uint32 from the seed tree)."""
        return int_seed(self.seed if seed is None else int(seed), "render.mitsuba", int(frame))

    def render(
        self,
        pose_open: Pose,
        pose_close: Pose | None = None,
        *,
        frame: int = 0,
        seed: int | None = None,
        spp: int | None = None,
    ) -> NDArray[np.float32]:
        """Radiance image (height, width) float32 [W m^-2 sr^-1].

        Parameters
        ----------
        pose_open : Pose
            Pose at shutter opening (site frame).
        pose_close : Pose, optional
            Pose at shutter closing; each sample's pose is interpolated (motion blur).
        frame : int
            Frame index (selects the Mitsuba seed).
        seed : int, optional
            Root seed (default: the renderer's).
        spp : int, optional
            Samples per pixel (default ``render.spp``).

        A Sun entirely below the site horizon gives a valid all-zero frame and one warning.
        """
        self.check_pose(pose_open)
        if pose_close is not None:
            self.check_pose(pose_close)
        if self.sun.below_horizon:
            if not self._warned_dark:
                warnings.warn(
                    f"sun elevation {np.degrees(self.sun.elevation_rad):.2f} deg: the Sun is below "
                    "the horizon; rendering dark frames",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self._warned_dark = True
            return np.zeros((self.camera.height, self.camera.width), dtype=np.float32)
        ms = self.mitsuba_seed(frame, seed)
        log.info("render frame %d: mitsuba seed %d, spp %d", frame, ms, spp or self.config.spp)
        self.scene.set_pose(pose_open, pose_close)
        return self.scene.render(seed=ms, spp=spp)

    def crater_geometry(self, catalog: Any) -> CraterGeometry:
        """The catalog's rim ellipses in this patch's site frame (cached per catalog)."""
        if self._geometry is None or self._geometry[0] != id(catalog):
            self._geometry = (id(catalog), CraterGeometry.from_catalog(catalog, self.site))
        return self._geometry[1]

    def ground_truth(self, pose: Pose, *, catalog: Any = None) -> GroundTruth:
        """Per-pixel-centre ground truth of a pose (see lunarsim.render.groundtruth)."""
        self.check_pose(pose)
        cat = catalog if catalog is not None else self.catalog
        geom = self.crater_geometry(cat) if cat is not None and len(cat) else None
        # The crater-id layer depends on the pose and the catalog, not on the Sun: kept for the
        # last pose, so a re-lit renderer (Renderer.set_sun) does not recompute it.
        key = (pose.position_site.tobytes(), pose.site_from_cam.as_quat().tobytes(), id(cat) if geom else None)
        ids = self._crater_ids[1] if self._crater_ids is not None and self._crater_ids[0] == key else None
        if geom is not None and ids is None:
            from .labels import _cull

            geom = geom.subset(_cull(geom, self.camera, pose, 1.0))
        gt = compute_ground_truth(self.scene, self.camera, pose, self.sun, crater_geometry=geom, crater_id=ids)
        self._crater_ids = (key, gt.crater_id)
        return gt

    def labels(
        self, pose: Pose, catalog: Any = None, *, ground_truth: GroundTruth | None = None
    ) -> dict[str, NDArray]:
        """Crater label table of a pose (computes the ground truth when not given)."""
        cat = catalog if catalog is not None else self.catalog
        if cat is None:
            raise InputError("labels: catalog = None: expected a CraterCatalog")
        gt = ground_truth if ground_truth is not None else self.ground_truth(pose, catalog=cat)
        return crater_labels(
            cat, self.camera, pose, self.site, self.sun, ground_truth=gt,
            min_diameter_px=self.config.label_min_diameter_px,
            min_depth_to_diameter=self.config.label_min_depth_to_diameter, geometry=self.crater_geometry(cat),
        )  # fmt: skip

    def render_frame(
        self,
        pose_open: Pose,
        pose_close: Pose | None = None,
        *,
        frame: int = 0,
        catalog: Any = None,
        seed: int | None = None,
    ) -> Frame:
        """Radiance, ground truth (at ``pose_open``) and labels (when a catalog is known)."""
        rad = self.render(pose_open, pose_close, frame=frame, seed=seed)
        cat = catalog if catalog is not None else self.catalog
        gt = self.ground_truth(pose_open, catalog=cat)
        table = self.labels(pose_open, cat, ground_truth=gt) if cat is not None else None
        return Frame(rad, gt, table, self.mitsuba_seed(frame, seed))
