"""White and persistent parts of the detector's crater centre errors on a rendered dataset.

Runs the baseline detector on every frame of a lunarsim dataset (what the flight system
knows: ``nav.evaluate.frame_meta``), matches its detections to the frame's labels
(``nav.scoring.score_frame``, ``--setting``) and takes, for every matched detection, the
detected centre minus the label's projected crater centre (``u_center_px``, ``v_center_px``:
the point the filter's crater line of sight aims at) and the label's radius (a + b) / 2.
Craters matched in two or more frames give the variance components of
:func:`lunarsim.nav.centre_errors.centre_error_components`, with and without the constant
term: the measurement behind the defaults ``nav.matching.centre_persistent_fraction`` /
``centre_persistent_px`` (which were measured on the matcher's identified craters of the 512^2
demo descent; this script uses the labels instead, so its figures are a cross-check).

    .venv/bin/python benchmarks/centre_error_components.py demo-output/dataset [--setting strict]

Measured (2 cores, load 0.4-0.5; the 512^2 demo descent, 30 frames, ~8 s): strict, 6029
repeated observations of 613 craters: white 0.338 px, persistent 0.643 px (+) 0.0685 r
(fraction only: 0.0901 r); lenient (looser matches, larger errors): white 0.730 px,
persistent 1.183 px (+) 0.0746 r.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

import lunarsim.datasets as lds
from lunarsim.nav.centre_errors import centre_error_components
from lunarsim.nav.config import NavConfig
from lunarsim.nav.detector import BaselineDetector
from lunarsim.nav.evaluate import frame_meta, nav_config
from lunarsim.nav.scoring import TP, CraterLabels, score_frame


def matched_residuals(path: str, setting: str, nav: NavConfig):
    """(crater ids (N,), residuals (N, 2) [px], radii (N,) [px]) of the matched detections."""
    ds = lds.open(path)
    det = BaselineDetector(nav.detector)
    ids, res, rad = [], [], []
    for i in range(len(ds)):
        frame = ds[i]
        raw = frame.labels
        labels = CraterLabels.from_table(raw, source=f"{path} labels of frame {i}")  # same rows, same order
        dets = det.detect(frame.image, frame_meta(frame.record, ds.scenario))
        sc = score_frame(dets, labels, setting=setting, config=nav)
        k = np.flatnonzero(sc.det_status == TP)
        j = sc.det_label[k]
        ids.append(labels["crater_id"][j])
        res.append(np.c_[dets.u_px[k] - np.asarray(raw["u_center_px"])[j],
                         dets.v_px[k] - np.asarray(raw["v_center_px"])[j]])
        rad.append(0.5 * (labels["a_px"][j] + labels["b_px"][j]))
    return np.concatenate(ids), np.concatenate(res), np.concatenate(rad)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset")
    p.add_argument("--setting", default="lenient", choices=("strict", "lenient"))
    a = p.parse_args(argv)
    nav = nav_config(a.dataset) or NavConfig()
    ids, e, r = matched_residuals(a.dataset, a.setting, nav)
    print(f"{a.dataset}: {len(ids)} matched detections ({a.setting}) of {len(np.unique(ids))} craters; "
          f"load {os.getloadavg()[0]:.2f}")
    c1 = centre_error_components(ids, e, r)
    c2 = centre_error_components(ids, e, r, constant_term=True)
    print(f"  {c1.n_obs} repeated observations of {c1.n_craters} craters; white {c1.white_sigma_px:.3f} px")
    print(f"  persistent, fraction only:      {c1.persistent_fraction:.4f} r")
    print(f"  persistent, constant + fraction: {c2.persistent_px:.3f} px (+) {c2.persistent_fraction:.4f} r")
    print(f"  defaults: {nav.matching.centre_persistent_px:.3f} px (+) {nav.matching.centre_persistent_fraction:.4f} r")


if __name__ == "__main__":
    main()
