"""A frame producer of synthetic crater images (nav_synthetic) for the ``lunarsim score`` tests.

Use as ``producer="nav_producer:NavSynthProducer"`` with this directory on ``sys.path``.
Frame k: a 192 x 192 crater field, sun elevation 35-55 deg, labels in the shared columns,
and ``sun_dir_cam_x/y/z`` in the record (nadir camera: image u = camera x, v = camera y).
"""

from __future__ import annotations

from nav_synthetic import label_table, make_frame, sun_dir_cam

from lunarsim.datasets.producer import FrameOutput


class NavSynthProducer:
    version = "nav-synth-1"
    uses_renderer = False

    def n_frames(self, scenario) -> int:
        return 3

    def prepare(self, scenario):
        return {}

    def produce(self, context, scenario, index: int) -> FrameOutput:
        az, el = 40.0 + 100.0 * index, 35.0 + 10.0 * index
        f = make_frame(seed=scenario.seed * 10 + index, size=(192, 192), n=10, az_deg=az, el_deg=el)
        labels = label_table(f, el, min_diameter_px=10.0)
        record = {"t_s": float(index), "exposure_s": 1e-3,
                  "sun_dir_cam": sun_dir_cam(az, el)}
        return FrameOutput(image=f.image, tables={"labels": labels}, record=record)

    def produce_static(self, scenario):
        return {}
