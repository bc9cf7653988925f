"""Fit the template detector's logistic confidence (``DetectorConfig.confidence_weights``).

Runs :func:`lunarsim.nav.detector.detect_template` (every candidate, no confidence cut) on the
realistic condition matrix of ``benchmarks/detect_conditions.py`` for the *tuning* seeds
(default 10 and 11; the reported seeds are others), labels each candidate 1 when it is a
true positive at ``--setting`` (default lenient: the candidate is a crater, whatever the
precision of its ellipse) and 0 otherwise (relief dips, noise, duplicates; candidates on
don't-care labels are left out), adds as negatives every candidate of ``--noise-frames``
featureless frames (seeded Gaussian noise on a flat level: no crater may be found there),
standardises the features of
:data:`lunarsim.nav.detector.CONFIDENCE_FEATURES` and fits an L2-regularised logistic
regression (L-BFGS on the mean log-loss). Prints the weights in the units of the raw features,
ready for the config, and the AUC on the fitting set.

    .venv/bin/python benchmarks/fit_detector_confidence.py --seeds 10 11
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "nav"))

import numpy as np  # noqa: E402
from detect_conditions import MATRIX, auc  # noqa: E402
from nav_render import cached_frame  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from lunarsim.nav.config import NavConfig  # noqa: E402
from lunarsim.nav.detections import CraterDetections  # noqa: E402
from lunarsim.nav.detector import CONFIDENCE_FEATURES, detect_template  # noqa: E402
from lunarsim.nav.scoring import score_frame  # noqa: E402


def collect(seeds, cache: str, nav: NavConfig, setting: str = "lenient", *, noise_frames: int = 0,
            noise_seed: int = 0):
    """Features (N, F) and TP labels (N,) of all candidates of the tuning frames."""
    xs, ys = [], []
    for cond in MATRIX:
        for s in seeds:
            f = cached_frame(cond, s, cache)
            ell, _, _, info = detect_template(f.dn, f.sun_dir_px, nav.detector)
            d = CraterDetections.from_arrays(*ell.T)
            sc = score_frame(d, f.labels, setting=setting, config=nav)
            care = sc.det_status >= 0  # 1 TP, 0 FP, -1 ignored (don't-care label)
            xs.append(info["features"][care])
            ys.append((sc.det_status[care] == 1).astype(float))
    rng = np.random.default_rng(noise_seed)
    for _ in range(noise_frames):
        level, sigma = rng.uniform(300.0, 3000.0), rng.uniform(5.0, 60.0)
        img = np.clip(level + sigma * rng.standard_normal((384, 384)), 0, 4095).astype(np.uint16)
        az = rng.uniform(0.0, 2.0 * np.pi)
        _, _, _, info = detect_template(img, np.array([np.cos(az), np.sin(az)]), nav.detector)
        xs.append(info["features"])
        ys.append(np.zeros(len(info["features"])))
    return np.concatenate(xs), np.concatenate(ys)


def fit_logistic(x: np.ndarray, y: np.ndarray, *, l2: float = 1e-3) -> np.ndarray:
    """Weights (F + 1,) [intercept, per raw feature] of an L2 logistic regression."""
    mu, sd = x.mean(0), x.std(0) + 1e-12
    z = (x - mu) / sd

    def loss(w):
        t = w[0] + z @ w[1:]
        p = 1.0 / (1.0 + np.exp(-t))
        ll = np.mean(np.logaddexp(0.0, t) - y * t) + 0.5 * l2 * np.sum(w[1:] ** 2)
        g = np.concatenate([[np.mean(p - y)], z.T @ (p - y) / y.size + l2 * w[1:]])
        return ll, g

    w = minimize(loss, np.zeros(x.shape[1] + 1), jac=True, method="L-BFGS-B").x
    raw = w[1:] / sd
    return np.concatenate([[w[0] - np.sum(raw * mu)], raw])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", default="/tmp/detect_frames")
    p.add_argument("--seeds", type=int, nargs="+", default=[10, 11])
    p.add_argument("--setting", choices=("strict", "lenient"), default="lenient")
    p.add_argument("--noise-frames", type=int, default=100)
    a = p.parse_args(argv)
    nav = NavConfig()
    x, y = collect(a.seeds, a.cache, nav, a.setting, noise_frames=a.noise_frames)
    w = fit_logistic(x, y)
    t = w[0] + x @ w[1:]
    print(f"{y.size} candidates, {int(y.sum())} {a.setting} TP; AUC (fitting set) {auc(t[y == 1], t[y == 0]):.3f}")
    for name, v in zip(("intercept", *CONFIDENCE_FEATURES), w, strict=True):
        print(f"  {name:18s} {v:+.4f}")
    print("confidence_weights = (" + ", ".join(f"{v:.4g}" for v in w) + ")")


if __name__ == "__main__":
    main()
