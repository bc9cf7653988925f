"""A fast frame producer for the sweep tests: one synthetic crater field per frame.

Use as ``producer: sweep_producer:SweepSynthProducer`` with this directory on ``sys.path``.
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
