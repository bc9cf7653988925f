"""Fit the template detector's logistic confidence (``DetectorConfig.confidence_weights``).

Runs :func:`lunarsim.nav.detector.detect_template` (every candidate, no confidence cut) on
*tuning* frames -- the frames ``--sweep-frames`` (default 5-9: terrain seeds the evaluation of
``benchmarks/detect_sweep_frames.py``, frames 0-4, does not use) of every swept value of the
sweep folders of that script, and optionally (``--seeds``, rendered on first use) the
realistic condition matrix of ``benchmarks/detect_conditions.py`` -- labels each candidate 1
when it is a true positive at ``--setting`` (default lenient: the candidate is a crater,
whatever the precision of its ellipse) and 0 otherwise (relief dips, albedo spots, noise,
duplicates; candidates on don't-care labels are left out), adds as negatives every candidate
of ``--noise-frames`` featureless frames (seeded Gaussian noise on a flat level: no crater may
be found there), standardises the features of
:data:`lunarsim.nav.detector.CONFIDENCE_FEATURES` and fits an L2-regularised logistic
regression (L-BFGS on the mean log-loss, every candidate weighing the same). Prints the weights in the units of the raw features, ready for the config, and
the AUC on the fitting set.

    .venv/bin/python benchmarks/fit_detector_confidence.py               # sweep frames 5-9
    .venv/bin/python benchmarks/fit_detector_confidence.py --seeds 10 11  # + rendered matrix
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
from detect_sweep_frames import SWEEPS, matchable, sweep_frames  # noqa: E402
from nav_render import cached_frame  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

import lunarsim.datasets as lds  # noqa: E402
from lunarsim.nav.config import NavConfig  # noqa: E402
from lunarsim.nav.detections import CraterDetections  # noqa: E402
from lunarsim.nav.detector import CONFIDENCE_FEATURES, detect_template  # noqa: E402
from lunarsim.nav.evaluate import frame_meta  # noqa: E402
from lunarsim.nav.scoring import CraterLabels, score_frame  # noqa: E402


def _labelled(image, sun, labels, nav: NavConfig, setting: str):
    ell, _, _, info = detect_template(image, sun, nav.detector)
    d = CraterDetections.from_arrays(*ell.T)
    sc = score_frame(d, labels, setting=setting, config=nav)
    care = sc.det_status >= 0  # 1 TP, 0 FP, -1 ignored (don't-care label)
    return info["features"][care], (sc.det_status[care] == 1).astype(float)


def collect(seeds, cache: str, nav: NavConfig, setting: str = "lenient", *, noise_frames: int = 0,
            noise_seed: int = 0, sweep_frame_ids=()):
    """Features (N, F), TP labels (N,) and frame index (N,) of all candidates of the tuning frames."""
    xs, ys = [], []
    for folder, column, _ in SWEEPS.values():
        if not Path(folder).is_dir():
            continue
        for paths in sweep_frames(folder, column, set(sweep_frame_ids)).values():
            for pth in paths:
                ds = lds.open(pth)
                fr = ds[0]
                sun = frame_meta(fr.record, ds.scenario).sun_dir_px
                labels = matchable(CraterLabels.from_table(fr.labels), nav.detector.min_diameter_px)
                x, y = _labelled(fr.image, np.asarray(sun), labels, nav, setting)
                xs.append(x)
                ys.append(y)
    for cond in MATRIX:
        for s in seeds:
            f = cached_frame(cond, s, cache)
            x, y = _labelled(f.dn, f.sun_dir_px, f.labels, nav, setting)
            xs.append(x)
            ys.append(y)
    rng = np.random.default_rng(noise_seed)
    for _ in range(noise_frames):
        level, sigma = rng.uniform(300.0, 3000.0), rng.uniform(5.0, 60.0)
        img = np.clip(level + sigma * rng.standard_normal((384, 384)), 0, 4095).astype(np.uint16)
        az = rng.uniform(0.0, 2.0 * np.pi)
        _, _, _, info = detect_template(img, np.array([np.cos(az), np.sin(az)]), nav.detector)
        xs.append(info["features"])
        ys.append(np.zeros(len(info["features"])))
    frame = np.concatenate([np.full(len(y), k) for k, y in enumerate(ys)])
    return np.concatenate(xs), np.concatenate(ys), frame


def fit_logistic(x: np.ndarray, y: np.ndarray, *, l2: float = 1e-3, weights: np.ndarray | None = None) -> np.ndarray:
    """Weights (F + 1,) [intercept, per raw feature] of an L2 logistic regression; ``weights``
    (N,): sample weights (default 1)."""
    mu, sd = x.mean(0), x.std(0) + 1e-12
    z = (x - mu) / sd
    sw = np.ones(y.size) if weights is None else np.asarray(weights, dtype=np.float64)
    sw = sw / sw.mean()

    def loss(w):
        t = w[0] + z @ w[1:]
        p = 1.0 / (1.0 + np.exp(-t))
        ll = np.mean(sw * (np.logaddexp(0.0, t) - y * t)) + 0.5 * l2 * np.sum(w[1:] ** 2)
        e = sw * (p - y)
        g = np.concatenate([[np.mean(e)], z.T @ e / y.size + l2 * w[1:]])
        return ll, g

    w = minimize(loss, np.zeros(x.shape[1] + 1), jac=True, method="L-BFGS-B").x
    raw = w[1:] / sd
    return np.concatenate([[w[0] - np.sum(raw * mu)], raw])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", default="/tmp/detect_frames")
    p.add_argument("--seeds", type=int, nargs="*", default=[],
                   help="also the rendered condition matrix at these terrain seeds (e.g. 10 11)")
    p.add_argument("--sweep-frames", type=int, nargs="*", default=[5, 6, 7, 8, 9],
                   help="tuning frames (terrain seeds) per swept value of the sweep folders")
    p.add_argument("--setting", choices=("strict", "lenient"), default="lenient")
    p.add_argument("--noise-frames", type=int, default=100)
    p.add_argument("--save", type=Path, help="write the features and labels (.npz) to refit with --load")
    p.add_argument("--load", type=Path, help="refit on features saved by --save")
    a = p.parse_args(argv)
    nav = NavConfig()
    if a.load is not None:
        z = np.load(a.load)
        x, y, frame = z["x"], z["y"], z["frame"]
    else:
        x, y, frame = collect(a.seeds, a.cache, nav, a.setting, noise_frames=a.noise_frames,
                              sweep_frame_ids=a.sweep_frames)
    if a.save is not None:
        np.savez(a.save, x=x, y=y, frame=frame)
    w = fit_logistic(x, y)
    t = w[0] + x @ w[1:]
    print(f"{y.size} candidates, {int(y.sum())} {a.setting} TP; AUC (fitting set) {auc(t[y == 1], t[y == 0]):.3f}")
    for name, v in zip(("intercept", *CONFIDENCE_FEATURES), w, strict=True):
        print(f"  {name:18s} {v:+.4f}")
    print("confidence_weights = (" + ", ".join(f"{v:.4g}" for v in w) + ")")


if __name__ == "__main__":
    main()
