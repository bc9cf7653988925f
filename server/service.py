"""What the server answers with: one scenario's terrain, renderer, sensor and ground truth.

:class:`SceneService` is shared by every connection; :class:`View` is one connection's camera
state (pose, field of view, Sun, frame counter). The terrain is built once, as
``lunarsim render`` builds it for the scenario's ``camera.view``
(:func:`lunarsim.render.output.scenario_terrain`) but, where it is a clipmap, fitted to every
direction from the camera (``fit="around"``: clients turn it); renderers are built per (focal lengths,
Sun) and cached. Mitsuba scenes are not thread-safe: every call that touches one holds
:attr:`SceneService.lock`, so concurrent clients are served one render at a time.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lunarsim.errors import InputError, bad_value
from lunarsim.render.camera import Camera, Pose

from . import conventions as conv
from .codec import MAX_ELEMENTS

log = logging.getLogger(__name__)

#: Largest image a request may produce [pixels] (64 Mpx).
MAX_IMAGE_PIXELS = 1 << 26
#: Image encodings: PGM (P5, maxval 2^bits - 1, 16-bit big-endian above 8 bits), PPM (P6,
#: 8-bit grey as RGB) or raw (8-bit grey bytes, rows top to bottom, no header).
IMAGE_FORMATS = ("pgm", "ppm", "raw")
#: Renderers kept (one per field of view / Sun combination).
RENDERER_CACHE = 2


def encode_image(dn: NDArray, max_dn: int, fmt: str) -> bytes:
    """Encode a (H, W) integer image with values in [0, max_dn] as PGM, PPM or raw bytes."""
    h, w = dn.shape
    if fmt == "pgm":
        if max_dn < 256:
            return b"P5\n%d %d\n%d\n" % (w, h, max_dn) + dn.astype(np.uint8).tobytes()
        return b"P5\n%d %d\n%d\n" % (w, h, max_dn) + dn.astype(">u2").tobytes()
    grey = ((dn.astype(np.uint64) * 255 + max_dn // 2) // max_dn).astype(np.uint8)
    if fmt == "ppm":
        return b"P6\n%d %d\n255\n" % (w, h) + np.repeat(grey[..., None], 3, axis=2).tobytes()
    if fmt == "raw":
        return grey.tobytes()
    raise bad_value("image format", fmt, ", ".join(IMAGE_FORMATS))


def range_levels(range_m: NDArray, offset_m: float, scale_per_m: float) -> NDArray[np.uint16]:
    """PANGU range-image levels: clamp((r - o) k, 0, 1) * 65535, rounded; no terrain: 65535."""
    x = (np.asarray(range_m, dtype=np.float64) - offset_m) * scale_per_m
    x = np.where(np.isfinite(x), x, 1.0)
    return np.round(np.clip(x, 0.0, 1.0) * 65535.0).astype(np.uint16)


@dataclass
class View:
    """One connection's camera state."""

    pose: Pose
    fx: float
    fy: float
    sun: tuple[float, float, float] | None = None
    """(distance [m], azimuth [rad], elevation [rad]) set by a client; None: the scenario's."""
    frame: int = 0
    """Index of the next image (Mitsuba seed and sensor noise stream)."""
    last_image_unix_s: float | None = None
    camera_id: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class SceneService:
    """A scenario ready to answer PANGU requests.

    Parameters
    ----------
    scenario : lunarsim.config.Scenario
    image_format : {"pgm", "ppm", "raw"}
    """

    def __init__(self, scenario: Any, *, image_format: str = "pgm") -> None:
        from lunarsim.render.output import scenario_terrain

        if image_format not in IMAGE_FORMATS:
            raise bad_value("--image-format", image_format, ", ".join(IMAGE_FORMATS))
        self.scenario = scenario
        self.image_format = image_format
        self.lock = threading.RLock()
        t0 = time.perf_counter()
        self.world, poses, self.patch = scenario_terrain(scenario, fit="around")
        self.default_pose = poses[0]
        cam = scenario.camera
        self.width, self.height = int(cam.width_px), int(cam.height_px)
        if self.width * self.height > MAX_IMAGE_PIXELS:
            raise bad_value("camera width_px x height_px", self.width * self.height,
                            f"at most {MAX_IMAGE_PIXELS} pixels for the server")  # fmt: skip
        self._renderers: OrderedDict[tuple, tuple[Any, Any]] = OrderedDict()
        self.default_fx, self.default_fy = float(cam.fx), float(cam.fy)
        r, _ = self._get(self.default_fx, self.default_fy, None)
        self.site = r.site
        self.top_z = float(r.mesh.vertices_site[:, 2].max()) + 1000.0
        self.build_s = time.perf_counter() - t0
        log.info("scene built in %.2f s (%d triangles)", self.build_s, len(r.mesh.faces))

    # ------------------------------------------------------------------ state

    def new_view(self) -> View:
        return View(self.default_pose, self.default_fx, self.default_fy)

    def _get(self, fx: float, fy: float, sun: tuple | None):
        """(Renderer, Sensor) for focal lengths and Sun (built on first use, LRU cached)."""
        from lunarsim.render.renderer import Renderer
        from lunarsim.render.sensor import Sensor

        key = (fx, fy, sun)
        if key in self._renderers:
            self._renderers.move_to_end(key)
            return self._renderers[key]
        sc = self.scenario
        cam_cfg = self.camera_config(fx, fy)
        sun_obj = None
        if sun is not None:
            il = sc.illumination
            sun_obj = conv.sun_from_pangu(*sun, model=il.sun_model)
        while len(self._renderers) >= RENDERER_CACHE:
            self._renderers.popitem(last=False)  # free the old scene first
        r = Renderer(sc, self.patch, camera=Camera.from_config(cam_cfg), sun=sun_obj)
        s = Sensor.from_camera(cam_cfg, seed=sc.seed)
        self._renderers[key] = (r, s)
        return r, s

    def camera_config(self, fx: float, fy: float):
        """``camera`` section with focal lengths fx, fy [px] (the scenario's own when equal)."""
        cam = self.scenario.camera
        if fx == float(cam.fx) and fy == float(cam.fy):
            return cam
        return cam.model_copy(update={"fx_px": fx, "fy_px": fy})

    def renderer(self, view: View):
        """(Renderer, Sensor) of a view; call with :attr:`lock` held."""
        return self._get(view.fx, view.fy, view.sun)

    def _sensor(self, view: View, shared):
        """The shared sensor, or the view's own when it auto-exposes (its loop is per client)."""
        if shared.auto is None:
            return shared
        from lunarsim.render.sensor import Sensor

        key = ("sensor", view.fx, view.fy)
        if key not in view.extra:
            view.extra[key] = Sensor.from_camera(self.camera_config(view.fx, view.fy), seed=self.scenario.seed)
        return view.extra[key]

    # ------------------------------------------------------------------ images

    def image(self, view: View) -> bytes:
        """Sensor image of the view's pose (consumes one frame index)."""
        requested = time.time()
        with self.lock:
            r, sensor = self.renderer(view)
            k = view.frame
            radiance = r.render(view.pose, frame=k)
        dn = self._sensor(view, sensor).capture(radiance, frame_index=k).dn
        view.frame += 1
        view.last_image_unix_s = requested
        return encode_image(dn, int(self.scenario.camera.sensor.max_dn), self.image_format)

    def range_image(self, view: View, offset_m: float, scale_per_m: float) -> bytes:
        """Range image of the view (ground-truth range, see :func:`range_levels`)."""
        if not (math.isfinite(offset_m) and math.isfinite(scale_per_m) and scale_per_m > 0):
            raise bad_value("range offset/scale", [offset_m, scale_per_m], "finite numbers, scale > 0 [1/m]")
        with self.lock:
            r, _ = self.renderer(view)
            rng = r.ground_truth(view.pose).range_m
        return encode_image(range_levels(rng, offset_m, scale_per_m), 65535, self.image_format)

    def range_texture(self) -> bytes:
        """The 1-D range texture (65536 x 1): level X stands for range ``o + X / 65535 / k``."""
        return encode_image(np.arange(65536, dtype=np.uint16).reshape(1, -1), 65535, self.image_format)

    def camera(self, view: View) -> Camera:
        """The view's camera model (no renderer needed)."""
        return Camera.from_config(self.camera_config(view.fx, view.fy))

    # ------------------------------------------------------------------ ray casts

    def cast(self, view: View, origins_site: ArrayLike, dirs_site: ArrayLike):
        """Cast rays against the rendered terrain mesh (site frame).

        Returns hit (N,) bool, t (N,) float64 [m] (NaN: miss), normal_site (N, 3).
        """
        o = np.asarray(origins_site, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(dirs_site, dtype=np.float64).reshape(-1, 3)
        if len(o) > MAX_ELEMENTS:
            raise bad_value("ray count", len(o), f"at most {MAX_ELEMENTS}")
        n = np.linalg.norm(d, axis=1)
        if not (np.all(np.isfinite(d)) and np.all(n > 0)):
            raise InputError("ray directions: expected finite, non-zero vectors")
        conv.position(o, "ray origins")
        d = d / n[:, None]
        if len(o) == 0:
            return np.zeros(0, bool), np.zeros(0), np.zeros((0, 3))
        with self.lock:
            r, _ = self.renderer(view)
            return _ray_cast(r.scene, o, d)


def _ray_cast(scene, o: NDArray, d: NDArray):
    """Rays (N, 3) site -> hit, t, geometric normal (site) with ``scene.ray_intersect``."""
    import drjit as dr

    from lunarsim.render.groundtruth import device_array
    from lunarsim.render.sun import SHADOW_RAY_MAX_M

    mi = scene.mi
    orr = scene.to_render(o)
    ray = mi.Ray3f(mi.Point3f(*(device_array(mi, orr[:, k]) for k in range(3))),
                   mi.Vector3f(*(device_array(mi, d[:, k]) for k in range(3))))
    ray.maxt = SHADOW_RAY_MAX_M
    si = scene.scene.ray_intersect(ray)
    valid = si.is_valid()
    dr.eval(si, valid)
    t = np.array(si.t, dtype=np.float64).reshape(-1)
    hit = np.array(valid, dtype=bool).reshape(-1) & np.isfinite(t)
    nrm = np.column_stack([np.array(si.n[k], dtype=np.float64).reshape(-1) for k in range(3)])
    t[~hit] = np.nan
    nrm[~hit] = np.nan
    return hit, t, nrm
