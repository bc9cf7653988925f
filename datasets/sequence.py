"""The real frame producer: trajectory -> terrain patch -> render -> sensor -> labels.

``lunarsim generate`` uses :class:`SequenceProducer` (registered as ``"lunarsim"``). For each
image time ``t_k`` (:func:`~lunarsim.datasets.trajectory.image_times`):

1. the camera poses at shutter open (``t_k``) and close (``t_k + exposure``) come from the
   truth trajectory (motion blur integrates between them in the renderer's Python sensor),
   plus the prescribed blur motion of ``trajectory.images.blur`` when set
   (:mod:`lunarsim.datasets.blur`: symmetric about the mid-exposure pose, which stays the
   trajectory's);
2. the frame's footprint is the ground seen through the image border from both poses, on
   the reference sphere at the site height; for a single patch, rays above the horizon are
   clipped at ``horizon_range_factor`` x the boresight range;
3. the **patch schedule** (computed once from the whole trajectory, so frame k's patch is a
   function of the scenario and k alone — any worker, any order): the cell size is
   ``resolution_factor`` x the ground pixel size at the image centre, rounded *down* to a
   power of two metres. A near-nadir frame gets one patch (coarsened when the side would
   exceed ``max_cells``), reused while it covers the footprint at the same level, else a new
   one is centred on the footprint. An oblique frame (``patches.lod``: slant ranges across
   the image border differ by more than ``clipmap_range_ratio``, or the border sees the sky)
   gets a clipmap (:mod:`lunarsim.terrain.clipmap`) centred on the boresight's ground point:
   that cell doubling per level, each level a window fitted to the ground the frame sees
   (both poses, a grid of image rays) where its cell is fine enough
   (:func:`~lunarsim.terrain.clipmap.frustum_windows`: at most ``clipmap_cell_factor`` x
   ``resolution_factor`` x the pixel footprint), the coarsest out to the farthest ground the
   image sees (to the horizon and the relief beyond it); reused while its windows hold the
   windows a frame needs;
4. the patch (from the deterministic :class:`~lunarsim.terrain.World`) is rendered with the
   Sun fixed in the planet-fixed frame (the illumination section, at the terrain site);
5. the sensor turns radiance into DN (temporal noise seeded by frame index; auto-exposure
   meters the previous frame, see :meth:`SequenceProducer._exposure`);
6. ground truth and crater labels are computed at the mid-exposure pose.

The poses table (``tables/poses.csv``, one row per frame) names each pose it stores:
``position_open_pf_m_*`` / ``q_open_pf_from_cam_*`` (shutter open, ``t_s``),
``position_mid_pf_m_*`` / ``q_mid_pf_from_cam_*`` (mid-exposure: the pose of the labels, the
ground-truth layers and ``sun_dir_cam``) and ``position_close_pf_m_*`` /
``q_close_pf_from_cam_*`` (shutter close), quaternions scalar-last with w >= 0.

Layers (``output.layers``) are float32 EXR: ``radiance`` [W m^-2 sr^-1], ``range`` and
``depth`` [m], ``normal`` (site frame of the frame's patch), ``position`` (float32 site-frame
point of the patch; planet-fixed = ``patch_origin_pf + R(q_pf_from_site) p``, both in the
frame record, so float64 precision is kept through the site origin), ``incidence`` and
``emission`` [rad], ``shadow`` (1 = terrain pixel whose Sun centre is hidden), ``crater_id``
(uint32: 1 + row of the frame's label table of the innermost crater, 0 = none).
Misses (sky) are NaN in the float layers.

Shared state
------------
Scenarios that differ only in their ``illumination`` (or ``nav``) section - the datasets of
one frame across a sun-elevation sweep - have the same world, trajectory, patch schedule,
terrain patches and Sun-independent tables (catalog, truth, IMU, altimeter). The producer's
:class:`~lunarsim.datasets.cache.TerrainCache` (``SequenceProducer.cache``, one per process)
keeps the last few, keyed by :func:`geometry_key`, and the renderer (patch, mesh, Mitsuba
scene) keyed by it plus the patch and the illumination fields a scene cannot change; the
disk Sun is re-pointed in place (:meth:`lunarsim.render.renderer.Renderer.set_sun`), the
point Sun gets a scene of its own. Frames have the same bytes with or without the cache.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from lunarsim.errors import ConfigError
from lunarsim.frames import SiteFrame, direction_from_elevation_azimuth
from lunarsim.terrain.clipmap import VIEW_MARGIN_M

from .cache import TerrainCache, tree_key
from .producer import FrameOutput, catalog_table

log = logging.getLogger(__name__)

#: Image border samples used for the footprint (per side, corners included).
_BORDER_SAMPLES = 9
#: Image rays (per side of a grid over the image) the clipmap windows are fitted to.
_GRID_SAMPLES = 17
#: Ground beyond what a frame sees that its clipmap's coarsest level covers on every side [m]
#: (terrain that may shade the view: :data:`lunarsim.terrain.clipmap.VIEW_MARGIN_M`).
CLIPMAP_MARGIN_M = VIEW_MARGIN_M
#: Peak memory of a frame: this many bytes per pixel (sensor maps, render and ground-truth
#: buffers, layers; measured: +312 MiB from 512^2 to 1024^2, all layers) on top of
#: FRAME_BASE_BYTES (interpreter, renderer, terrain patch).
FRAME_BYTES_PER_PIXEL = 400
FRAME_BASE_BYTES = 600 * 2**20
#: One frame's single-core wall time: base + per pixel x (spp + 4) [s] (measured on the
#: 2-core reference machine, the demo scenario after its first frame: 0.19 s at 128^2,
#: 1.85 s at 512^2, spp 4).
FRAME_COST_BASE_S = 0.1
FRAME_COST_PER_PIXEL_SPP_S = 8.5e-7
#: A camera this far below the site's terrain level [m] is underground (the footprint, patch
#: schedule and rendering assume a camera above the surface).
UNDERGROUND_TOLERANCE_M = 0.01


def frame_memory_bytes(scenario) -> int:
    """Estimated peak memory of one frame of ``scenario`` [bytes]."""
    return FRAME_BASE_BYTES + FRAME_BYTES_PER_PIXEL * scenario.camera.width_px * scenario.camera.height_px


def available_memory_bytes() -> int | None:
    """Memory this process may still use [bytes]: MemAvailable, capped by a cgroup limit
    (None when neither can be read)."""
    have = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    have = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current", encoding="ascii") as f:
            used = int(f.read().strip())
        if limit != "max":
            room = int(limit) - used
            have = room if have is None else min(have, room)
    except (OSError, ValueError):
        pass
    return have


@dataclass(frozen=True)
class PatchSpec:
    """One terrain patch of the schedule: a single patch (``levels`` 1, ``extent_m`` x
    ``resolution_m``) or a clipmap of ``windows`` (one per level, finest first: node ranges of
    the level's lattice, :data:`lunarsim.terrain.clipmap.Window`; the cell ``resolution_m``
    doubling per level; ``extent_m``: the finest level's wider side), meshed only within
    CLIPMAP_MARGIN_M of ``region_site`` (the ground its frames see, site polygon)."""

    index: int
    center_pf: tuple[float, float, float]
    extent_m: float
    resolution_m: float
    levels: int = 1
    windows: tuple[tuple[int, int, int, int], ...] | None = None
    region_site: tuple[tuple[float, float], ...] | None = None

    @property
    def side_m(self) -> float:
        """Wider side of the whole terrain (the coarsest level) [m]."""
        if self.windows is None:
            return self.extent_m * 2 ** (self.levels - 1)
        i0, i1, j0, j1 = self.windows[-1]
        return max(i1 - i0, j1 - j0) * self.resolution_m * 2 ** (len(self.windows) - 1)

    def level_regions(self) -> list[tuple[NDArray[np.float64], float]]:
        """Per level (finest first): centre (3,) planet-fixed [m] and radius [m] of a circle
        holding it."""
        center = np.asarray(self.center_pf, dtype=np.float64)
        if self.windows is None:
            return [(center, self.extent_m * 2**k / math.sqrt(2.0)) for k in range(self.levels)]
        site = SiteFrame.at_pf(center)
        out = []
        for k, (i0, i1, j0, j1) in enumerate(self.windows):
            r = self.resolution_m * 2**k
            c = site.to_pf(np.array([0.5 * (j0 + j1) * r, 0.5 * (i0 + i1) * r, 0.0]))
            out.append((_unit(c) * np.linalg.norm(center), 0.5 * math.hypot(j1 - j0, i1 - i0) * r))
        return out

    def build(self, world):
        """The patch (HeightPatch) or clipmap (Clipmap) of this spec."""
        center = np.asarray(self.center_pf)
        if self.windows is None:
            return world.patch(center, self.extent_m, self.resolution_m)
        from lunarsim.terrain.clipmap import build_windowed

        return build_windowed(world, center, self.resolution_m, list(self.windows), region_site=self.region_site,
                              region_margin_m=CLIPMAP_MARGIN_M)


@dataclass(frozen=True)
class FramePlan:
    """What the schedule decided for one frame."""

    t_s: float
    exposure_max_s: float
    footprint_center_pf: NDArray[np.float64]
    footprint_radius_m: float
    ground_pixel_m: float
    patch: int


def patch_shape(patch) -> tuple[int, int]:
    """Nodes (ny, nx) of a patch, or of each level of a clipmap."""
    return getattr(patch, "levels", [patch])[0].heights.shape


def _unit(v: NDArray) -> NDArray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def border_pixels(width: int, height: int, n: int = _BORDER_SAMPLES) -> NDArray[np.float64]:
    """Pixel positions along the image border (outer pixel edges) plus the centre."""
    u = np.linspace(-0.5, width - 0.5, n)
    v = np.linspace(-0.5, height - 0.5, n)
    pts = [np.column_stack([u, np.full(n, -0.5)]), np.column_stack([u, np.full(n, height - 0.5)]),
           np.column_stack([np.full(n, -0.5), v]), np.column_stack([np.full(n, width - 0.5), v]),
           [[(width - 1) / 2, (height - 1) / 2]]]  # fmt: skip
    return np.concatenate([np.asarray(p, dtype=np.float64) for p in pts])


def grid_pixels(width: int, height: int, n: int = _GRID_SAMPLES) -> NDArray[np.float64]:
    """An n x n grid of pixel positions over the image, its outer pixel edges included."""
    u, v = np.meshgrid(np.linspace(-0.5, width - 0.5, n), np.linspace(-0.5, height - 0.5, n))
    return np.column_stack([u.ravel(), v.ravel()])


def ground_points(
    position_pf: NDArray, dirs_pf: NDArray, radius_m: float, far_m: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Intersections of rays with the sphere ``radius_m``; misses clipped at ``far_m`` and
    projected radially onto the sphere. Returns (N, 3) points and a hit mask."""
    o = np.broadcast_to(position_pf, dirs_pf.shape)
    b = np.sum(o * dirs_pf, axis=1)
    c = np.sum(o * o, axis=1) - radius_m**2
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    hit = (disc >= 0) & (t > 0)
    t = np.where(hit, np.minimum(t, far_m), far_m)
    p = o + t[:, None] * dirs_pf
    return _unit(p) * radius_m, hit & (t < far_m)


class SequenceProducer:
    """Frame producer of lunarsim scenarios (see the module documentation)."""

    #: Recorded in the manifest; a resume refuses a dataset begun by another version. "2":
    #: issue 12 changed the bytes (sensor fixed pattern per serial and pixel, float64 PSF).
    version = "2"
    uses_renderer = True
    chunk_frames = 4

    def __init__(self, cache: TerrainCache | None = None) -> None:
        #: The Sun-independent state shared by scenarios that differ only in their
        #: illumination (module docstring, "Shared state"); one per producer, i.e. per process
        #: (load_producer keeps one instance per process).
        self.cache = TerrainCache() if cache is None else cache

    # ------------------------------------------------------------------ plan

    def _plan(self, scenario, shared: dict[str, Any] | None = None) -> dict[str, Any]:
        """World, trajectory, times and patch schedule of a scenario (pure, cached per process;
        ``shared``: the plan the parent built, adopted instead of rebuilt)."""
        key = scenario.model_dump_json()
        cache = self.__dict__.setdefault("_plans", {})
        if key not in cache:
            cache.clear()
            cache[key] = shared if shared is not None else _build_plan(scenario, self.cache)
        return cache[key]

    def n_frames(self, scenario) -> int:
        return len(self._plan(scenario)["times"])

    def shared_state(self, scenario) -> dict[str, Any]:
        """The frame plan (picklable, ~1 MB): built once in the parent, not in every worker."""
        return self._plan(scenario)

    def check(self, scenario) -> None:
        """Refuse, before anything is written (and before the plan is built), a job one frame
        of which cannot fit in memory. (An underground trajectory is refused by the plan.)"""
        need = frame_memory_bytes(scenario)
        have = available_memory_bytes()
        if have is not None and need > have:
            cam = scenario.camera
            raise ConfigError(
                f"camera.width_px x camera.height_px = {cam.width_px} x {cam.height_px}: one frame "
                f"needs about {need / 2**30:.1f} GiB of memory ({FRAME_BYTES_PER_PIXEL} bytes per "
                f"pixel plus {FRAME_BASE_BYTES / 2**30:.1f} GiB), this machine has {have / 2**30:.1f} GiB "
                "available: expected a smaller image"
            )

    def task_key(self, scenario, index: int) -> int:
        """Frames of different terrain patches never share a task (a worker builds a patch
        only for the tasks that render it)."""
        return self._plan(scenario)["frames"][index].patch

    def frame_cost_s(self, scenario) -> float:
        """Rough single-core wall time of one frame [s] (render + ground truth + sensor)."""
        cam = scenario.camera
        spp = scenario.render.spp + 2 * (scenario.camera.sensor.exposure_mode == "auto")
        return FRAME_COST_BASE_S + FRAME_COST_PER_PIXEL_SPP_S * cam.width_px * cam.height_px * (spp + 4)

    def prepare(self, scenario, shared: dict[str, Any] | None = None) -> dict[str, Any]:
        from lunarsim.render.camera import Camera
        from lunarsim.render.sensor import Sensor

        plan = self._plan(scenario, shared)
        return {
            "plan": plan,
            "camera": Camera.from_config(scenario.camera),
            "sensor": Sensor.from_camera(scenario.camera, seed=scenario.seed),
            "renderer": None,  # (patch index, Renderer, catalog)
        }

    # ------------------------------------------------------------------ frames

    def _renderer(self, ctx, scenario, k: int):
        from lunarsim.render.renderer import Renderer
        from lunarsim.render.sun import Sun

        plan = ctx["plan"]
        spec = plan["patches"][plan["frames"][k].patch]
        il = scenario.illumination

        def sun_at(site):
            return Sun.from_pf(plan["sun_dir_pf"], site, distance_au=il.sun_distance_au, model=il.sun_model)

        cached = ctx["renderer"]
        if cached is None or cached[0] != spec.index:
            ctx["renderer"] = None  # free the old scene first

            def build():
                world = plan["world"]
                patch = spec.build(world)
                catalog = world.patch_catalog(patch)
                r = Renderer(scenario, patch, camera=ctx["camera"], sun=sun_at(patch.site), catalog=catalog)
                log.info("patch %d: %.0f m from %.3g m (%d level(s) of %d x %d nodes, %d craters)", spec.index,
                         spec.side_m, spec.resolution_m, spec.levels, *patch_shape(patch), len(catalog))  # fmt: skip
                return r, catalog, patch

            key = (plan["geometry_key"], spec.index, _lighting_key(scenario))
            r, catalog, patch = self.cache.get("renderer", key, build)
            ctx["renderer"] = (spec.index, r, catalog, patch)
        r, patch = ctx["renderer"][1], ctx["renderer"][3]
        r.set_sun(sun_at(patch.site), il)  # the cache may share it with another Sun: re-lit in place
        return ctx["renderer"]

    def _poses(self, ctx, site: SiteFrame, t0: float, t1: float):
        from lunarsim.render.camera import Pose

        pos, rot = ctx["plan"]["trajectory"].camera_pose(np.array([t0, t1]))
        return Pose.from_pf(site, rot[0], pos[0]), Pose.from_pf(site, rot[1], pos[1])

    def _exposure(self, ctx, scenario, k: int, renderer, site) -> float:
        """Exposure of frame k [s].

        Fixed mode: ``camera.sensor.exposure_s``. Auto mode meters the *previous* frame as a
        flight camera does, without making frame k depend on frame k-1's output (which would
        serialise generation): frame k-1's pose is re-rendered at 1 spp and the exposure is the
        converged auto-exposure answer for it — the one that puts its
        ``target_percentile`` signal at ``target_dn`` above the black level (linear model,
        clamped to [min_exposure_s, max_exposure_s]). Frame 0 uses ``exposure_s``.
        """
        cfg = scenario.camera.sensor
        if cfg.exposure_mode == "fixed" or k == 0:
            return cfg.exposure_s
        from lunarsim.render.sensor import target_dn

        ae = cfg.auto_exposure
        t_prev = float(ctx["plan"]["times"][k - 1])
        p0, _ = self._poses(ctx, site, t_prev, t_prev)
        rad = renderer.render(p0, frame=k - 1, spp=1)
        sensor = ctx["sensor"]
        signal_dn = cfg.gain_dn_per_e * sensor.eta * sensor.photons(rad, cfg.exposure_s)
        level = float(np.percentile(signal_dn, ae.target_percentile))
        want = target_dn(cfg) - cfg.black_level_dn
        t = ae.max_exposure_s if level <= 0 else cfg.exposure_s * want / level
        return float(min(max(t, ae.min_exposure_s), ae.max_exposure_s))

    def produce(self, ctx, scenario, index: int) -> FrameOutput:
        plan = ctx["plan"]
        fp = plan["frames"][index]
        pidx, renderer, catalog, patch = self._renderer(ctx, scenario, index)
        site = patch.site
        exposure = self._exposure(ctx, scenario, index, renderer, site)
        p_open, p_close = self._poses(ctx, site, fp.t_s, fp.t_s + exposure)
        blur = scenario.trajectory.images.blur
        if blur.enabled:  # prescribed blur on top of the trajectory's motion (lunarsim.datasets.blur)
            from .blur import blurred_poses

            v_pf = plan["trajectory"].state(np.array([fp.t_s])).velocity_pf[0]
            p_open, p_close = blurred_poses(p_open, p_close, blur, ctx["camera"], site, frame=index,
                                            ground_radius_m=float(np.linalg.norm(fp.footprint_center_pf)),
                                            velocity_pf=v_pf)  # fmt: skip
            spec = plan["patches"][fp.patch]
            if not blur_view_covered(spec, (p_open, p_close), ctx["camera"], site, fp.footprint_center_pf,
                                     scenario.output.patches.horizon_range_factor):  # fmt: skip
                log.warning("frame %d: the view of the prescribed blur (trajectory.images.blur) leaves terrain "
                            "patch %d (a patch reused from an earlier frame); its edge pixels may see "
                            "no terrain", index, spec.index)  # fmt: skip
        radiance = renderer.render(p_open, p_close, frame=index)
        p_mid = p_open.interpolate(p_close, 0.5)
        gt = renderer.ground_truth(p_mid, catalog=catalog)
        labels = renderer.labels(p_mid, catalog, ground_truth=gt)
        frame = ctx["sensor"].capture(
            radiance, frame_index=index, exposure_s=exposure, expected=scenario.output.expected_electrons
        )
        if frame.dn.dtype != np.uint16:
            raise ConfigError(
                f"camera.sensor.bits = {scenario.camera.sensor.bits!r}: datasets store 16-bit "
                "images; expected bits <= 16"
            )
        layers = _layers(scenario.output.layers, radiance, gt, labels)
        if frame.expected_e is not None:
            layers["expected_e"] = np.asarray(frame.expected_e, dtype=np.float32)
        record = _record(fp, exposure, p_open, p_close, site, patch, plan, renderer, pidx)
        record["saturated_fraction"] = float(frame.saturated_fraction)
        record["labels_visible"] = int(np.count_nonzero(labels["visible"]))
        return FrameOutput(
            image=frame.dn, layers=layers, tables={"labels": labels}, record=record,
            seeds={"mitsuba": renderer.mitsuba_seed(index)},
        )  # fmt: skip

    # ------------------------------------------------------------------ sequence

    def produce_static(self, scenario, frames: tuple[int, int] | None = None) -> dict[str, dict[str, NDArray]]:
        """Catalog, truth and measurement tables of the selected frames ``[start, stop)``
        (default all): the catalog of their patches, measurements over their time span."""
        from .formats import SharedTable
        from .navsensors import Altimeter, Imu, StarTracker, terrain_raycaster

        plan = self._plan(scenario)
        a, b = frames if frames is not None else (0, len(plan["frames"]))
        if b > a:
            plan = {**plan, "frames": plan["frames"][a:b], "times": plan["times"][a:b]}
        traj, times, world = plan["trajectory"], plan["times"], plan["world"]
        out = scenario.output
        t_a = max(traj.t_start, float(times[0]) - out.measurement_margin_s)
        t_b = min(traj.t_end, float(times[-1]) + scenario.max_exposure_s + out.measurement_margin_s)
        sens = scenario.trajectory.sensors

        def sunless() -> dict[str, dict[str, NDArray]]:  # the tables the Sun does not change
            t = {"catalog": catalog_table(_sequence_catalog(scenario, plan)),
                 "truth": _truth_table(traj, t_a, t_b, out.truth_rate_hz)}
            if sens.imu.enabled:
                t["imu"] = Imu(sens.imu, seed=scenario.seed, t0=traj.t_start).measure(traj, t_a, t_b).table()
            if sens.altimeter.enabled:
                alt = Altimeter(sens.altimeter, seed=scenario.seed, t0=traj.t_start, body=plan["body"])
                res = max(min(f.ground_pixel_m for f in plan["frames"]), 1.0)
                m = alt.measure(traj, t_a, t_b, raycast=terrain_raycaster(world, res,
                                                                          max_range_m=sens.altimeter.max_range_m))
                t["altimeter"] = {"index": m.index, "t": m.t, "range_m": m.range_m,
                                  "valid": m.valid.astype(np.int8), "true_range_m": m.true_range_m}
            return {k: SharedTable(v) for k, v in t.items()}  # each CSV encoded once

        fixed = self.cache.get("static", (plan["geometry_key"], a, b), sunless)
        tables: dict[str, dict[str, NDArray]] = {k: fixed[k] for k in ("catalog", "truth", "imu") if k in fixed}
        if sens.star_tracker.enabled:
            st = StarTracker(sens.star_tracker, seed=scenario.seed, t0=traj.t_start, body=plan["body"])
            s = st.measure(traj, t_a, t_b, sun_dir_pf=plan["sun_dir_pf"])
            tables["star_tracker"] = {"index": s.index, "t": s.t, "valid": s.valid.astype(np.int8),
                                      "q_pf_from_body": s.q_pf_from_body,
                                      "q_inertial_from_body": s.q_inertial_from_body,
                                      "moon_angle_deg": s.moon_angle_deg}  # fmt: skip
        if "altimeter" in fixed:
            tables["altimeter"] = fixed["altimeter"]
        return tables


# ---------------------------------------------------------------------------- helpers


def _sequence_catalog(scenario, plan):
    """The dataset's crater catalog (nav's on-board database): per patch of the schedule,
    every crater inside it that its frames can resolve, i.e. at least
    ``render.label_min_diameter_px`` on the finest of those frames; merged by id."""
    from lunarsim.terrain import CraterCatalog

    world, frames = plan["world"], plan["frames"]
    parts = []
    for spec in (plan["patches"][i] for i in sorted({f.patch for f in frames})):
        g = min(f.ground_pixel_m for f in frames if f.patch == spec.index)
        for k, (c, radius) in enumerate(spec.level_regions()):  # a level k is seen with pixels ~2^k coarser
            d_min = max(scenario.render.label_min_diameter_px * g * 2**k, scenario.terrain.craters.d_min_m)
            parts.append(world.catalog(c, radius, min_diameter_m=d_min))
    cat = CraterCatalog.concatenate(parts)
    _, first = np.unique(np.asarray(cat.id), return_index=True)
    return cat.subset(first)  # sorted by id


def _sun_dir_pf(scenario, site: SiteFrame) -> NDArray[np.float64]:
    il = scenario.illumination
    if il.sun_direction_pf is not None:
        d = np.asarray(il.sun_direction_pf, dtype=np.float64)
        return d / np.linalg.norm(d)
    return site.vector_to_pf(direction_from_elevation_azimuth(il.sun_elevation, il.sun_azimuth))


#: Scenario sections a frame plan's world, trajectory and patch schedule do not depend on.
_SUNLESS_SECTIONS = ("illumination", "nav")
#: Illumination fields a renderer can change in place (the disk Sun's direction and
#: distance, see :meth:`lunarsim.render.renderer.Renderer.set_sun`).
_RELIGHTABLE = ("sun_elevation_deg", "sun_azimuth_deg", "sun_direction_pf", "sun_distance_au")


def geometry_key(scenario) -> str:
    """Key of what a scenario's frames share with any scenario that differs only in its
    illumination (or nav) section, in sensor fields other than the longest exposure or in the
    prescribed blur (``trajectory.images.blur``): world, trajectory, patch schedule, terrain
    patches, measurement tables."""
    tree = scenario.model_dump(mode="json")
    tree = {k: v for k, v in tree.items() if k not in _SUNLESS_SECTIONS}
    # the detector electronics (noise, gain, ADC, PSF...) act after rendering: of the sensor
    # only the longest exposure shapes the plan (image times, motion-blur span, table span)
    tree["camera"] = {**tree["camera"], "sensor": {"max_exposure_s": scenario.max_exposure_s}}
    # a prescribed blur moves the poses within the exposure only (the patch margin covers it,
    # see ImageBlurConfig): the plan and terrain of a blur sweep's frame are shared
    images = {k: v for k, v in tree["trajectory"]["images"].items() if k != "blur"}
    tree["trajectory"] = {**tree["trajectory"], "images": images}
    return tree_key(tree)


def _lighting_key(scenario) -> str:
    """The illumination fields a renderer is built for (the rest it changes in place)."""
    il = scenario.illumination.model_dump(mode="json")
    if il["sun_model"] == "disk":
        il = {k: v for k, v in il.items() if k not in _RELIGHTABLE}
    return tree_key(il)


def _build_plan(scenario, cache: TerrainCache | None = None) -> dict[str, Any]:
    """The frame plan of a scenario: its Sun-independent part (through ``cache``) and the Sun."""
    key = geometry_key(scenario)
    cache = TerrainCache(0) if cache is None else cache
    geometry = cache.get("plan", key, lambda: _build_geometry(scenario))
    return {**geometry, "geometry_key": key, "sun_dir_pf": _sun_dir_pf(scenario, geometry["site"])}


def _build_geometry(scenario) -> dict[str, Any]:
    from lunarsim.render.camera import Camera
    from lunarsim.terrain import World

    from .trajectory import image_times, trajectory_from_scenario

    body = scenario.body.body()
    world = World(scenario.terrain, scenario.seed, body=body)
    tc = scenario.terrain
    lat, lon = math.radians(tc.site_lat_deg), math.radians(tc.site_lon_deg)
    site_h = float(world.height_at(np.array([lat]), np.array([lon]), 10.0)[0])
    traj = trajectory_from_scenario(scenario, site_height_m=site_h)
    times = image_times(scenario.trajectory.images, traj, exposure_s=scenario.max_exposure_s)
    _check_above_ground(scenario, traj, times, body.radius_m + site_h)
    site = SiteFrame.at_latlon(lat, lon, 0.0, body=body)
    camera = Camera.from_config(scenario.camera)
    frames, patches = _schedule(scenario, traj, times, camera, body.radius_m + site_h)
    return {"world": world, "trajectory": traj, "times": times, "frames": frames,
            "patches": patches, "site": site, "body": body}  # fmt: skip


def _check_above_ground(scenario, traj, times, radius_m: float) -> None:
    """Refuse a camera below the site's terrain level (the sphere of radius ``radius_m``) at
    shutter open or close of any image: an underground trajectory has no footprint."""
    expo = scenario.max_exposure_s
    t = np.concatenate([times, times + expo])
    pos, _ = traj.camera_pose(t)
    alt = np.linalg.norm(pos, axis=1) - radius_m
    bad = np.flatnonzero(alt < -UNDERGROUND_TOLERANCE_M)
    if bad.size == 0:
        return
    j = int(bad[0])
    motion = scenario.trajectory.motion
    what = f"trajectory.motion.file = {motion.file!r}" if hasattr(motion, "file") else "trajectory.motion"
    raise ConfigError(
        f"{what}: the camera is {-alt[j]:.3g} m below the terrain level of the site at frame "
        f"{j % len(times)} (t = {t[j]:.6g} s{', shutter close' if j >= len(times) else ''}; "
        f"{np.unique(bad % len(times)).size} of {len(times)} frames underground): expected a "
        "trajectory above the surface"
    )


def _schedule(scenario, traj, times, camera, radius_m: float):
    """Footprints and the greedy, deterministic patch schedule (module docstring, step 3)."""
    from lunarsim.terrain.clipmap import frustum_windows

    cfg = scenario.output.patches
    expo = scenario.max_exposure_s
    pix = border_pixels(camera.width, camera.height)
    rays_cam = camera.unproject(pix)
    g_n = _GRID_SAMPLES
    grid_cam = camera.unproject(grid_pixels(camera.width, camera.height, g_n))
    focal = max(camera.fx, camera.fy)
    pos, rot = traj.camera_pose(np.concatenate([times, times + expo]))
    n = len(times)
    frames: list[FramePlan] = []
    patches: list[PatchSpec] = []
    finest = 2.0 ** math.ceil(math.log2(cfg.min_resolution_m))
    def footprint(k):  # ground through the border (both poses), the frame's cell, oblique?
        pts, ranges, slant, missed = [], [], [], False
        for j in (k, k + n):
            dirs = rot[j].apply(rays_cam)
            bore = rot[j].apply([0.0, 0.0, 1.0])
            p_c, hit_c = ground_points(pos[j], bore[None], radius_m, np.inf)
            r_c = float(np.linalg.norm(p_c[0] - pos[j])) if hit_c[0] else float(np.linalg.norm(pos[j]) - radius_m)
            far = max(cfg.horizon_range_factor * r_c, 1.0)
            p, hit = ground_points(pos[j], dirs, radius_m, far)
            pts.append(p)
            ranges.append(r_c)
            if j == k:
                bore_pf = p_c[0] if hit_c[0] else None
            missed |= not bool(hit.all())
            slant.append(np.linalg.norm(p[hit] - pos[j], axis=1))
        pts = np.concatenate(pts)
        slant = np.concatenate(slant)
        g = min(ranges) / max(camera.fx, camera.fy)
        res = max(2.0 ** math.floor(math.log2(max(g * cfg.resolution_factor, 1e-9))), finest)
        oblique = missed or (slant.size > 0 and slant.max() > cfg.clipmap_range_ratio * slant.min())
        return pts, g, res, cfg.lod == "clipmap" or (cfg.lod == "auto" and oblique), bore_pf

    cells = min(cfg.clipmap_cells, 4 * ((cfg.max_cells - 1) // 4))

    def windows(c, k, res):  # clipmap windows (and region) of frame k around centre c
        return frustum_windows(pos[[k, k + n]], [rot[j].apply(grid_cam).reshape(g_n, g_n, 3) for j in (k, k + n)],
                               c, radius_m, res, focal, max_cell_px=cfg.resolution_factor * cfg.clipmap_cell_factor,
                               margin_m=CLIPMAP_MARGIN_M, max_side_cells=cells)

    feet = [footprint(k) for k in range(n)]
    for k in range(n):
        pts, g, res, use_clipmap, bore_pf = feet[k]
        spec = patches[-1] if patches else None
        if use_clipmap:
            # centred on the boresight's ground point (the nearest ground seen when it misses)
            center = bore_pf if bore_pf is not None else pts[int(np.argmin(np.linalg.norm(pts - pos[k], axis=1)))]
            center = _unit(center) * radius_m
            radius = float(np.max(np.linalg.norm(pts - center, axis=1)))
            if (spec is None or spec.windows is None or spec.resolution_m != res
                    or not _holds(spec, *windows(np.asarray(spec.center_pf), k, res))):
                w, region = _lookahead(k, center, res, feet, windows, cfg.margin**2)
                i0, i1, j0, j1 = w[0]
                spec = PatchSpec(len(patches), tuple(center.tolist()), max(i1 - i0, j1 - j0) * res, res, len(w),
                                 tuple(w), None if region is None else tuple(map(tuple, region.tolist())))
                patches.append(spec)
        else:
            center = _unit(pts.mean(axis=0)) * radius_m
            radius = float(np.max(np.linalg.norm(pts - center, axis=1)))
            extent = 2.0 * radius * cfg.margin
            level = _level(res, extent, cfg)  # the cell this frame's own patch would have
            if spec is None or spec.windows is not None or spec.resolution_m != level or not _covers(spec, pts):
                spec = PatchSpec(len(patches), tuple(center.tolist()), extent, level)
                patches.append(spec)
        frames.append(FramePlan(float(times[k]), expo, center, radius, g, spec.index))
    return frames, patches


def blur_view_covered(spec: PatchSpec, poses, camera, site: SiteFrame, footprint_center_pf: NDArray,
                      horizon_range_factor: float) -> bool:
    """Whether a single patch covers the ground the image border sees from ``poses`` (the
    shutter-open and -close poses with a prescribed blur, which the schedule does not know),
    on the sphere through ``footprint_center_pf``, as the schedule measures it (step 3).
    Clipmaps always count as covering (their coarsest level reaches the horizon)."""
    if spec.levels != 1:
        return True
    radius_m = float(np.linalg.norm(footprint_center_pf))
    rays_cam = camera.unproject(border_pixels(camera.width, camera.height))
    pts = []
    for pose in poses:
        rot, pos = pose.pf_from_cam(site), pose.position_pf(site)
        p_c, hit_c = ground_points(pos, rot.apply([0.0, 0.0, 1.0])[None], radius_m, np.inf)
        r_c = float(np.linalg.norm(p_c[0] - pos)) if hit_c[0] else float(np.linalg.norm(pos) - radius_m)
        pts.append(ground_points(pos, rot.apply(rays_cam), radius_m, max(horizon_range_factor * r_c, 1.0))[0])
    return _covers(spec, np.concatenate(pts))


def _nodes(windows) -> int:
    return sum((i1 - i0 + 1) * (j1 - j0 + 1) for i0, i1, j0, j1 in windows)


def _lookahead(k: int, center, res: float, feet, windows, budget: float):
    """Windows and region of a new clipmap at frame k: frame k's, grown to hold the next
    frames' (same cell and levels) while its nodes stay within ``budget`` x frame k's own, so
    that those frames reuse it."""
    from lunarsim.terrain.clipmap import _hull

    w, region = windows(center, k, res)
    limit = budget * _nodes(w)
    pts = [] if region is None else [region]
    for j in range(k + 1, len(feet)):
        if not feet[j][3] or feet[j][2] != res:
            break
        wj, rj = windows(center, j, res)
        if len(wj) != len(w) or rj is None or region is None:
            break
        union = [(min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])) for a, b in zip(w, wj, strict=True)]
        if _nodes(union) > limit:
            break
        w = union
        pts.append(rj)
    if len(pts) > 1:
        region = _hull(np.concatenate(pts))
    return w, region


def _level(res: float, extent: float, cfg) -> float:
    """Cell size: ``res``, coarsened by powers of two until the side fits in max_cells."""
    while extent / res + 1 > cfg.max_cells:
        res *= 2.0
    return res


def _holds(spec: PatchSpec, need, region) -> bool:
    """Whether a clipmap spec holds the windows ``need`` level by level and the ground
    ``region`` (site polygon of its centre) a frame sees."""
    from lunarsim.terrain.clipmap import _outside

    have = spec.windows
    if len(have) != len(need) or not all(a[0] <= b[0] and b[1] <= a[1] and a[2] <= b[2] and b[3] <= a[3]
                                         for a, b in zip(have, need, strict=True)):
        return False
    if spec.region_site is None:
        return True
    return region is not None and bool(np.all(_outside(region, np.asarray(spec.region_site)) <= 0.0))


def _covers(spec: PatchSpec, pts: NDArray, half: float = 0.5) -> bool:
    """Whether the points lie within ``half`` x the (finest level's) side of the centre."""
    site = SiteFrame.at_pf(np.asarray(spec.center_pf))
    local = site.from_pf(pts)
    return bool(np.all(np.abs(local[:, :2]) <= half * spec.extent_m))


#: output.layers name -> GroundTruth attribute written masked (NaN where the ray misses).
_GT_LAYERS = {"range": "range_m", "depth": "depth_m", "normal": "normal_site",
              "position": "position_site", "incidence": "incidence_rad", "emission": "emission_rad"}  # fmt: skip


def _layers(names, radiance, gt, labels) -> dict[str, NDArray]:
    out: dict[str, NDArray] = {}
    for name in names:
        if name == "radiance":
            out[name] = np.asarray(radiance, dtype=np.float32)
        elif name == "shadow":
            out[name] = gt.shadow.astype(np.float32)
        elif name == "crater_id":
            out[name] = _crater_rows(gt.crater_id, labels["crater_id"])
        else:
            a = np.asarray(getattr(gt, _GT_LAYERS[name]), dtype=np.float32).copy()
            a[~gt.hit] = np.nan
            out[name] = a
    return out


def _crater_rows(mask_ids: NDArray[np.int64], label_ids: NDArray[np.int64]) -> NDArray[np.uint32]:
    """Crater-id mask -> uint32 (1 + row of the label table, 0 = no crater)."""
    out = np.zeros(mask_ids.shape, dtype=np.uint32)
    m = mask_ids >= 0
    if not m.any() or len(label_ids) == 0:
        return out
    order = np.argsort(label_ids, kind="stable")
    pos = np.searchsorted(label_ids[order], mask_ids[m])
    pos = np.clip(pos, 0, len(order) - 1)
    found = label_ids[order][pos] == mask_ids[m]
    rows = np.where(found, order[pos] + 1, 0)
    out[m] = rows.astype(np.uint32)
    return out


def _quat(r: Rotation) -> NDArray[np.float64]:
    q = r.as_quat()
    return -q if q[3] < 0 else q  # canonical sign (w >= 0): deterministic text


def _record(fp, exposure, p_open, p_close, site, patch, plan, renderer, pidx) -> dict[str, Any]:
    traj = plan["trajectory"]
    spec = plan["patches"][pidx]
    st = traj.state(np.array([fp.t_s]))
    p_mid = p_open.interpolate(p_close, 0.5)  # the pose of the labels and ground truth
    sun_cam = p_mid.pf_from_cam(site).inv().apply(plan["sun_dir_pf"])
    alt = float(np.linalg.norm(st.position_pf[0]) - plan["body"].radius_m)
    return {
        "t_s": fp.t_s,
        "exposure_s": exposure,
        "position_open_pf_m": p_open.position_pf(site),
        "q_open_pf_from_cam": _quat(p_open.pf_from_cam(site)),
        "position_mid_pf_m": p_mid.position_pf(site),
        "q_mid_pf_from_cam": _quat(p_mid.pf_from_cam(site)),
        "position_close_pf_m": p_close.position_pf(site),
        "q_close_pf_from_cam": _quat(p_close.pf_from_cam(site)),
        "velocity_pf_m_s": st.velocity_pf[0],
        "altitude_m": alt,
        "sun_dir_cam": sun_cam,
        "footprint_center_pf_m": fp.footprint_center_pf,
        "footprint_radius_m": fp.footprint_radius_m,
        "ground_pixel_m": fp.ground_pixel_m,
        "patch": int(pidx),
        "patch_resolution_m": spec.resolution_m,
        "patch_extent_m": spec.side_m,
        "patch_levels": spec.levels,
        "patch_origin_pf_m": site.origin_pf,
        "q_pf_from_site": _quat(site.pf_from_site),
    }


def _truth_table(traj, t_a: float, t_b: float, rate_hz: float) -> dict[str, NDArray]:
    n = int(math.floor((t_b - t_a) * rate_hz)) + 1
    t = t_a + np.arange(n) / rate_hz
    st = traj.state(t)
    q = st.pf_from_body.as_quat()
    q[q[:, 3] < 0] *= -1
    return {"t": t, "position_pf_m": st.position_pf, "velocity_pf_m_s": st.velocity_pf,
            "q_pf_from_body": q, "angular_rate_body_rad_s": st.angular_rate_body,
            "specific_force_body_m_s2": st.specific_force_body}  # fmt: skip
