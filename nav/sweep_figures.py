"""Figures of a sweep (``lunarsim sweep``): metrics against the swept value, and a contact sheet.

Read from the results folder's ``results.csv`` only. Each figure is written as PNG (150 dpi)
and PDF:

* ``a_detection_matching``: detection rate and (when scored) matching rate;
* ``b_false_rates``: false detection rate and (when scored) false match rate;
* ``c_crater_accuracy``: median centre and radius error of the true positives [px];
* ``d_position_fix``: position-fix error [m] (when fixes are scored);
* ``e_execution_time``: detector, matcher and frame-generation time [s];
* ``f_tracking`` (when tracking is scored): track RMS error [px] (pooled over the frames'
  scored observations), fraction of tracks ever off by more than 1 px (pooled over the
  scored tracks) and the fraction of tracks alive after one frame (median of the frames);
  one curve for all detectors whose rows carry the same tracks (tracking does not depend on
  the detector unless a variant sets ``nav.tracker``).

The x axis is the sweep's ``x`` parameter (default: the first); every combination of the
other parameters is one curve, and so is every detector when the sweep scores several.
``x: snr`` puts each point at the median SNR of its frames (the ``snr`` column,
:mod:`lunarsim.nav.snr`), one curve per detector. Rates are pooled over a point's frames
(sums of counts, then the ratio), errors and times are medians of the per-frame values; the
bands are 95 % bootstrap intervals over the frames (frames resampled with replacement,
:data:`BOOTSTRAP` times, a fixed seed).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

BOOTSTRAP = 400

#: Unit suffixes of scenario field names -> axis label units.
UNITS = {"_deg": "deg", "_km": "km", "_m": "m", "_px": "px", "_s": "s", "_hz": "Hz", "_e": "e-", "_gyr": "Gyr"}


def axis_label(path: str) -> str:
    """``illumination.sun_elevation_deg`` -> ``sun elevation [deg]`` (the unit from the suffix)."""
    leaf = path.rsplit(".", 1)[-1]
    for suf, unit in UNITS.items():
        if leaf.endswith(suf):
            return f"{leaf[: -len(suf)].replace('_', ' ')} [{unit}]"
    return leaf.replace("_", " ")


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def _f(v: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _ratio_stat(num: str, den: tuple[str, ...]):
    def stat(rows: list[dict[str, str]], idx: np.ndarray) -> float:
        a = sum(_f(rows[i][num]) for i in idx)
        b = sum(_f(rows[i][k]) for i in idx for k in den)
        return a / b if b > 0 else math.nan

    return stat


def _median_stat(col: str):
    def stat(rows: list[dict[str, str]], idx: np.ndarray) -> float:
        v = np.array([_f(rows[i][col]) for i in idx])
        v = v[np.isfinite(v)]
        return float(np.median(v)) if v.size else math.nan

    return stat


def _rms_stat(col: str, count: str):
    """Pooled RMS over the frames' observations: sqrt(sum n_i rms_i^2 / sum n_i)."""
    def stat(rows: list[dict[str, str]], idx: np.ndarray) -> float:
        n = np.array([_f(rows[i][count]) for i in idx])
        v = np.array([_f(rows[i][col]) for i in idx])
        ok = np.isfinite(v) & (n > 0)
        return float(np.sqrt(np.sum(n[ok] * v[ok] ** 2) / np.sum(n[ok]))) if ok.any() else math.nan

    return stat


def _weighted_stat(col: str, count: str):
    """A pooled fraction: sum n_i f_i / sum n_i (the counts behind the frames' fractions)."""
    def stat(rows: list[dict[str, str]], idx: np.ndarray) -> float:
        n = np.array([_f(rows[i][count]) for i in idx])
        v = np.array([_f(rows[i][col]) for i in idx])
        ok = np.isfinite(v) & (n > 0)
        return float(np.sum(n[ok] * v[ok]) / np.sum(n[ok])) if ok.any() else math.nan

    return stat


#: metric name -> (label, statistic over frame rows)
METRICS: dict[str, tuple[str, Any]] = {
    "detection_rate": ("detection rate", _ratio_stat("tp", ("tp", "fn"))),
    "matching_rate": ("matching rate", _ratio_stat("correct", ("n_detections",))),
    "false_detection_rate": ("false detection rate", _ratio_stat("fp", ("tp", "fp"))),
    "false_match_rate": ("false match rate", _ratio_stat("wrong", ("identified",))),
    "centre_err_px_median": ("centre error [px]", _median_stat("centre_err_px_median")),
    "radius_err_px_median": ("radius error [px]", _median_stat("radius_err_px_median")),
    "position_error_m": ("position-fix error [m]", _median_stat("position_error_m")),
    "detect_time_s": ("detector time [s]", _median_stat("detect_time_s")),
    "match_time_s": ("matcher time [s]", _median_stat("match_time_s")),
    "generate_time_s": ("frame generation time [s]", _median_stat("generate_time_s")),
    "track_rms_px": ("track RMS error [px]", _rms_stat("track_rms_px", "track_n_scored")),
    "track_frac_over_1px": ("tracks off by > 1 px", _weighted_stat("track_frac_over_1px", "track_n_tracks_scored")),
    "track_alive_after_1": ("tracks alive after 1 frame", _median_stat("track_alive_after_1")),
}


def estimate(rows: list[dict[str, str]], metric: str, *, rng: np.random.Generator, n_boot: int = BOOTSTRAP):
    """Point estimate and 95 % bootstrap interval (over frames) of one metric."""
    stat = METRICS[metric][1]
    idx = np.arange(len(rows))
    est = stat(rows, idx)
    if len(rows) < 2:
        return est, math.nan, math.nan
    boots = np.array([stat(rows, rng.integers(0, len(rows), len(rows))) for _ in range(n_boot)])
    boots = boots[np.isfinite(boots)]
    if not boots.size:
        return est, math.nan, math.nan
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return est, float(lo), float(hi)


def curves(rows: list[dict[str, str]], x: str, others: list[str], metric: str):
    """{curve label: (x values, estimates, lo, hi)} of one metric, one curve per other-parameter combination."""
    rng = np.random.default_rng(0)
    groups: dict[tuple, dict[str, list]] = {}
    for r in rows:
        groups.setdefault(tuple(r[o] for o in others), {}).setdefault(r[x], []).append(r)
    out = {}
    for key, by_x in groups.items():
        xs = sorted(by_x, key=lambda v: (_f(v), v))
        stats = np.array([estimate(by_x[v], metric, rng=rng) for v in xs], float).reshape(-1, 3)
        label = ", ".join(f"{o.rsplit('.', 1)[-1]} = {k}" for o, k in zip(others, key, strict=True)) or "all frames"
        out[label] = (xs, stats[:, 0], stats[:, 1], stats[:, 2])
    return out


def _plot(ax, rows, x: str, others: list[str], metric: str, style: str, name_prefix: str = "") -> None:
    for label, (xs, est, lo, hi) in curves(rows, x, others, metric).items():
        xv = np.array([_f(v) for v in xs])
        if not np.all(np.isfinite(xv)):  # categorical values
            xv = np.arange(len(xs), dtype=float)
            ax.set_xticks(xv, xs)
        line = ax.plot(xv, est, style, label=f"{name_prefix}{label}")[0]
        if np.any(np.isfinite(lo)):
            ax.fill_between(xv, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)


#: x column of figures against the SNR (``x: snr``) and its axis label.
SNR_X = "snr_point_median"
SNR_LABEL = "SNR (median of the frames)"


def _at_median(rows: list[dict[str, str]], col: str, keys: list[str]) -> list[dict[str, str]]:
    """Rows with ``SNR_X``: the median ``col`` of the rows sharing their ``keys`` values and detector."""
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        groups.setdefault((*(r[k] for k in keys), r.get("detector")), []).append(_f(r[col]))
    med = {}
    for k, v in groups.items():
        a = np.array(v)
        a = a[np.isfinite(a)]
        med[k] = f"{float(np.median(a)):.6g}" if a.size else "nan"
    return [{**r, SNR_X: med[(*(r[k] for k in keys), r.get("detector"))]} for r in rows]


def axes_of(rows: list[dict[str, str]], cfg) -> tuple[list[dict[str, str]], str, list[str]]:
    """(rows, x column, curve columns) of the figures: the sweep's x parameter and one curve per
    combination of the other parameters and, when the table holds several, per detector;
    ``x: snr``: each point at the median SNR of its frames (:data:`SNR_X`)."""
    x = cfg.x_param
    others = [k for k in cfg.parameters if k != x]
    if x == "snr":  # a column, not a parameter
        rows, x, others = _at_median(rows, "snr", list(cfg.parameters)), SNR_X, []
    if len({r.get("detector", "baseline") for r in rows}) > 1:
        others = [*others, "detector"]
    return rows, x, others


def _tracking_rows(rows: list[dict[str, str]], others: list[str]) -> tuple[list[dict[str, str]], list[str]]:
    """Rows and curve columns of the tracking figure: the tracks of a frame are the same for
    every detector (unless a variant sets ``nav.tracker``), so one curve per distinct set of
    tracking figures: the first detector's rows, plus those of a detector whose differ."""
    cols = [c for c in rows[0] if c.startswith("track_") and c != "track_ms_per_frame"]
    by_det: dict[str, dict[tuple, tuple]] = {}
    for r in rows:
        by_det.setdefault(r.get("detector", "baseline"), {})[(r["point"], r["frame"])] = tuple(r[c] for c in cols)
    kept: list[str] = []
    for d, figs in by_det.items():
        if not any(by_det[k] == figs for k in kept):
            kept.append(d)
    shown = [r for r in rows if r.get("detector", "baseline") in kept]
    return shown, (others if len(kept) > 1 else [o for o in others if o != "detector"])


def sweep_figures(out: str | Path, cfg) -> list[Path]:
    """Write figures (a)-(e) of a sweep folder into ``out/figures`` (PNG + PDF); returns the paths."""
    from matplotlib.figure import Figure

    out = Path(out)
    rows = _read(out / "results.csv")
    if not rows:
        return []
    rows, x, others = axes_of(rows, cfg)
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    panels = {
        "a_detection_matching": [("detection_rate", "matching_rate" if cfg.match else None)],
        "b_false_rates": [("false_detection_rate", "false_match_rate" if cfg.match else None)],
        "c_crater_accuracy": [("centre_err_px_median", "radius_err_px_median")],
        "d_position_fix": [("position_error_m", None)] if cfg.match else [],
        "e_execution_time": [("detect_time_s", "match_time_s" if cfg.match else None), ("generate_time_s", None)],
        "f_tracking": [("track_rms_px", "track_frac_over_1px"), ("track_alive_after_1", None)]
        if cfg.tracking and "track_rms_px" in rows[0] else [],
    }
    paths = []
    for name, spec in panels.items():
        if not spec:
            continue
        metrics = [m for pair in spec for m in pair if m]
        fig = Figure(figsize=(4.2 * len(metrics), 3.6))
        axes = np.atleast_1d(fig.subplots(1, len(metrics)))
        shown, curve_by = rows, others
        if name == "f_tracking" and "detector" in others:  # tracking does not depend on the detector
            shown, curve_by = _tracking_rows(rows, others)
        for ax, m in zip(axes, metrics, strict=True):
            _plot(ax, shown, x, curve_by, m, "o-")
            ax.set_xlabel(SNR_LABEL if x == SNR_X else axis_label(x))
            if x == SNR_X:
                from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

                ax.set_xscale("log")
                ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
                ax.xaxis.set_major_formatter(ScalarFormatter())
                ax.xaxis.set_minor_formatter(NullFormatter())
            ax.set_ylabel(METRICS[m][0])
            if m.endswith("rate") or m in ("track_frac_over_1px", "track_alive_after_1"):
                ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize="small", title="95 % bootstrap band", title_fontsize="x-small")
        fig.suptitle(f"{cfg.name}: {len(rows)} rows, x = {cfg.x_param}", fontsize="medium")
        fig.tight_layout()
        for ext in ("png", "pdf"):
            p = fig_dir / f"{name}.{ext}"
            fig.savefig(p, dpi=150)
            paths.append(p)
    return paths


# --------------------------------------------------------------------------- contact sheet

#: colours of the contact sheet (RGB): detections that are true positives, false alarms, missed labels
TP_RGB, FP_RGB, MISS_RGB = (40, 220, 40), (255, 40, 40), (255, 210, 0)


def _draw(rgb: np.ndarray, u, v, a, b, ang, color) -> None:
    from skimage.draw import ellipse_perimeter

    h, w = rgb.shape[:2]
    for uu, vv, aa, bb, t in zip(u, v, a, b, ang, strict=True):
        if not (np.isfinite(uu) and np.isfinite(vv)) or aa < 1 or bb < 1:
            continue
        rr, cc = ellipse_perimeter(int(round(vv)), int(round(uu)), int(round(aa)), int(round(bb)),
                                   orientation=math.pi / 2 - t, shape=(h, w))
        rgb[rr, cc] = color


def frame_overlay(dataset: str | Path, nav_cfg) -> tuple[np.ndarray, dict[str, int]]:
    """(H, W, 3) uint8 of a one-frame dataset with TP (green), false alarms (red) and misses (yellow)."""
    import lunarsim.datasets as lds

    from .detector import BaselineDetector
    from .evaluate import frame_meta
    from .scoring import CraterLabels, score_frame

    ds = lds.open(dataset)
    fr = ds[0]
    img = np.asarray(fr.image, float)
    dets = BaselineDetector(nav_cfg.detector).detect(fr.image, frame_meta(fr.record, ds.scenario))
    labels = CraterLabels.from_table(fr.labels, source=f"{dataset} labels")
    fs = score_frame(dets, labels, setting="strict", config=nav_cfg)
    lo, hi = np.percentile(img, (0.5, 99.5))
    g = np.clip((img - lo) / max(hi - lo, 1e-12) * 255.0, 0, 255).astype(np.uint8)
    rgb = np.repeat(g[..., None], 3, axis=2)
    miss = fs.label_care & ~fs.label_found
    _draw(rgb, *(np.asarray(labels[c], float)[miss] for c in ("u_px", "v_px", "a_px", "b_px", "angle_rad")), MISS_RGB)
    for status, color in ((0, FP_RGB), (1, TP_RGB)):
        k = fs.det_status == status
        _draw(rgb, dets.u_px[k], dets.v_px[k], dets.a_px[k], dets.b_px[k], dets.angle_rad[k], color)
    return rgb, {"tp": fs.tp, "fp": fs.fp, "fn": fs.fn}


def contact_sheet(out: str | Path, sweep, n_points: int) -> list[Path]:
    """``figures/contact_sheet.png/.pdf``: frame 0 of the chosen points, labelled, detections drawn."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    from .sweep import _nav_for, dataset_key

    out = Path(out)
    cfg = sweep.config
    drawn = next((d for d in cfg.detectors if d.folder is None), None)
    if drawn is None:  # only detection files: the sheet draws the baseline's (or a variant's) detections
        return []
    chosen = cfg.contact_points if cfg.contact_points is not None else sorted({0, (n_points - 1) // 2, n_points - 1})
    chosen = [i for i in chosen if 0 <= i < n_points]
    if not chosen:
        return []
    fig = Figure(figsize=(3.2 * len(chosen), 4.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(chosen)))
    for ax, i in zip(axes, chosen, strict=True):
        fr = sweep.frames[i][0]
        ds = out / "datasets" / dataset_key(fr["scenario"], cfg.producer)
        rgb, c = frame_overlay(ds, _nav_for(fr["scenario"]["nav"], drawn.set))
        ax.imshow(rgb, interpolation="nearest")
        vals = "\n".join(f"{k.rsplit('.', 1)[-1]} = {v:.4g}" if isinstance(v, float) else f"{k.rsplit('.', 1)[-1]} = {v}"
                         for k, v in sweep.points[i].items())
        ax.set_title(f"point {i}: {vals}\nTP {c['tp']}  FP {c['fp']}  miss {c['fn']}", fontsize="small")
        ax.set_axis_off()
    fig.legend(handles=[Patch(color=np.array(col) / 255, label=t) for col, t in
                        ((TP_RGB, "true positive"), (FP_RGB, "false alarm"), (MISS_RGB, "missed crater"))],
               loc="outside lower center", ncol=3, fontsize="small", title=f"detector {drawn.name}",
               title_fontsize="small")
    (out / "figures").mkdir(exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        p = out / "figures" / f"contact_sheet.{ext}"
        fig.savefig(p, dpi=150)
        paths.append(p)
    return paths
