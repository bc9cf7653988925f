"""A fast frame producer for the sweep tests: one synthetic crater field per frame.

Use as ``producer: sweep_producer:SweepSynthProducer`` (or ``SweepTrackProducer``: sequences with
pose and range for tracking) with this directory on ``sys.path``.
The image side is ``camera.width_px``, the Sun elevation ``illumination.sun_elevation_deg``
and the noise grows with ``camera.sensor.read_noise_e`` / 1000, so swept scenario fields
change the frames; the craters and noise come from the scenario seed.
"""

from __future__ import annotations

from nav_synthetic import label_table, make_frame, sun_dir_cam

from lunarsim.datasets.producer import FrameOutput


class SweepSynthProducer:
    version = "sweep-synth-1"
    uses_renderer = False

    def n_frames(self, scenario) -> int:
        return scenario.trajectory.images.count or 1

    def prepare(self, scenario):
        return {}

    def produce(self, context, scenario, index: int) -> FrameOutput:
        size = scenario.camera.width_px
        el = scenario.illumination.sun_elevation_deg
        az = 40.0
        noise = 0.01 + scenario.camera.sensor.read_noise_e / 1000.0
        f = make_frame(seed=scenario.seed % 2**32 + index, size=(size, size), n=6, dmin=8.0, dmax=20.0,
                       az_deg=az, el_deg=el, noise=noise)
        labels = label_table(f, el, min_diameter_px=8.0)
        record = {"t_s": scenario.trajectory.images.start_s + index, "exposure_s": 1e-3, "altitude_m": 1000.0,
                  "sun_dir_cam": sun_dir_cam(az, el)}
        return FrameOutput(image=f.image, tables={"labels": labels}, record=record)

    def produce_static(self, scenario):
        return {}


class SweepTrackProducer:
    """Image sequences for the tracking sweep tests: the synthetic crater field (plus a fine
    texture) on the plane z = 0 of a site frame, seen by a nadir camera ``HEIGHT_M`` above it
    that moves along site +x at ``SHIFT_PX_PER_S`` image pixels per second, so frame k (time
    ``start_s + k / frame_rate_hz``) is frame 0 moved by ``-SHIFT_PX_PER_S * dt`` px in u. Each
    frame has the exact range layer of the plane, the pose columns of a dataset and its own
    temporal noise (``0.01 + read_noise_e / 1000`` of the full scale); labels are the craters
    inside the image (shifted with it)."""

    version = "sweep-track-1"
    uses_renderer = False
    HEIGHT_M = 1000.0
    SHIFT_PX_PER_S = 2.0

    def n_frames(self, scenario) -> int:
        return scenario.trajectory.images.count or 1

    def prepare(self, scenario):
        return {}

    def produce(self, context, scenario, index: int) -> FrameOutput:
        import numpy as np
        from scipy import ndimage as ndi

        from lunarsim.frames import SiteFrame
        from lunarsim.render.camera import Camera, Pose

        cam = Camera.from_config(scenario.camera)
        size = scenario.camera.width_px
        el, az = scenario.illumination.sun_elevation_deg, 40.0
        seed = scenario.seed % 2**32
        margin = 64
        f = make_frame(seed=seed, size=(size, size + margin), n=8, dmin=8.0, dmax=20.0, az_deg=az, el_deg=el,
                       noise=0.0)
        tex = ndi.gaussian_filter(np.random.default_rng(seed + 1).normal(size=f.image.shape), 1.2)
        field = f.image * (1.0 + 0.6 * tex / tex.std() * 0.1)
        dt = index / scenario.trajectory.images.frame_rate_hz
        shift = self.SHIFT_PX_PER_S * dt
        v, u = np.mgrid[0:size, 0:size].astype(float)
        img = ndi.map_coordinates(field, [v, u + shift], order=3, mode="nearest")
        full = 4095.0
        noise = 0.01 + scenario.camera.sensor.read_noise_e / 1000.0
        img = img + np.random.default_rng([seed, index]).normal(0.0, noise * full, img.shape)
        img = np.clip(np.round(img), 0, full).astype(np.uint16)
        lab = label_table(f, el, min_diameter_px=8.0)
        uu = lab["u_px"] - shift
        inside = (uu - lab["a_px"] >= 0) & (uu + lab["a_px"] <= size - 1)
        lab = {k: np.asarray(c)[inside] for k, c in {**lab, "u_px": uu}.items()}
        site = SiteFrame.at_latlon(0.0, 0.0)
        x_m = shift * self.HEIGHT_M / cam.fx
        pose = Pose.look_at([x_m, 0.0, self.HEIGHT_M], [x_m, 0.0, 0.0], up=(0.0, 1.0, 0.0))
        d = pose.site_from_cam.apply(cam.unproject(cam.pixel_centers()))
        rng_m = (-pose.position_site[2] / d[:, 2]).reshape(cam.height, cam.width).astype(np.float32)
        record = {"t_s": scenario.trajectory.images.start_s + dt, "exposure_s": 1e-3, "altitude_m": self.HEIGHT_M,
                  "sun_dir_cam": sun_dir_cam(az, el), "position_mid_pf_m": pose.position_pf(site),
                  "q_mid_pf_from_cam": pose.pf_from_cam(site).as_quat(), "patch_origin_pf_m": site.origin_pf,
                  "q_pf_from_site": site.pf_from_site.as_quat()}
        return FrameOutput(image=img, layers={"range": rng_m}, tables={"labels": lab}, record=record)

    def produce_static(self, scenario):
        return {}
