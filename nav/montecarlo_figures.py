"""Figures of Monte Carlo studies in the thesis's layout (PNG + PDF).

- ``errors_position.*``, ``errors_velocity.*``, ``errors_attitude.*``: error vs time per axis,
  every run (thin), the filter's +-3 sigma envelope (RMS over runs of the filter sigma) and
  the Monte Carlo +-3 std spread about the mean.
- ``nees.*``: mean NEES per block over time with the two-sided 95 % bounds.
- ``comparison.*`` (comparisons): box plots of the final position / velocity / attitude
  errors per strategy or suite, and the NEES inside-bounds fraction.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .montecarlo import BLOCK_DOF

_QUANT = (("pos_site", "position", "enu", 1.0, "m"), ("vel_site", "velocity", "enu", 1.0, "m/s"),
          ("att_body", "attitude", "xyz", math.degrees(1.0), "deg"))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, base: Path) -> list[Path]:
    base.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for ext in ("png", "pdf"):
        p = base.with_suffix(f".{ext}")
        tmp = p.with_name(f".{p.name}.tmp")
        fig.savefig(tmp, dpi=120, format=ext)
        tmp.replace(p)
        out.append(p)
    return out


#: the figures of a study (:func:`study_figures` ``only``)
STUDY_FIGURES = ("position", "velocity", "attitude", "nees")


def study_figures(env: dict, results: Sequence[dict], out: Path, *, title: str = "", max_runs: int = 50,
                  only: Sequence[str] | None = None) -> list[Path]:
    """Error-vs-time and NEES figures of one study into ``out`` (``only``: those of
    :data:`STUDY_FIGURES` named, each independent of the others: they can be drawn by
    separate processes)."""
    plt = _plt()
    out = Path(out)
    want = STUDY_FIGURES if only is None else tuple(only)
    t = env["t"] - env["t"][0]
    written = []
    for key, name, axes, s, unit in _QUANT:
        if name not in want:
            continue
        fig, axs = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
        for j, ax in enumerate(axs):
            for r in results[:max_runs]:
                ax.plot(t, r[f"err_{key}"][:, j] * s, color="0.6", lw=0.4, alpha=0.6)
            sig = env[f"{key}_sigma"][:, j] * s
            mu, sd = env[f"{key}_mean"][:, j] * s, env[f"{key}_std"][:, j] * s
            ax.plot(t, 3 * sig, "r-", lw=1.2, label="filter ±3σ")
            ax.plot(t, -3 * sig, "r-", lw=1.2)
            ax.plot(t, mu + 3 * sd, "b--", lw=1.0, label="MC mean ±3 std")
            ax.plot(t, mu - 3 * sd, "b--", lw=1.0)
            ax.set_ylabel(f"{axes[j]} [{unit}]")
            lin = max(float(np.nanmin(3 * sig)), 1e-9)
            ax.set_yscale("symlog", linthresh=lin, linscale=0.4)
            ax.set_yticks([v for v in ax.get_yticks() if v == 0 or abs(v) >= lin])
            ax.grid(alpha=0.3)
        axs[0].legend(loc="upper right", fontsize=8)
        axs[0].set_title(f"{name} error ({'site ENU' if key != 'att_body' else 'body axes'}) {title}")
        axs[-1].set_xlabel("time since start [s]")
        fig.tight_layout()
        written += _save(fig, out / f"errors_{name}")
        plt.close(fig)
    if "nees" not in want:
        return written
    blocks = [b for b in BLOCK_DOF if f"nees_{b}_mean" in env]
    fig, axs = plt.subplots(len(blocks), 1, figsize=(8, 1.6 * len(blocks) + 1.6), sharex=True)
    for ax, b in zip(axs, blocks, strict=True):
        ax.plot(t, env[f"nees_{b}_mean"], "k-", lw=0.8, label="mean NEES")
        ax.plot(t, env[f"nees_{b}_lo"], "r--", lw=1.0, label="95 % bounds")
        ax.plot(t, env[f"nees_{b}_hi"], "r--", lw=1.0)
        ax.set_yscale("log")
        ax.set_ylabel(b)
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8)
    axs[0].set_title(f"NEES {title}")
    axs[-1].set_xlabel("time since start [s]")
    fig.tight_layout()
    written += _save(fig, out / "nees")
    plt.close(fig)
    return written


def _final_errors(study: Path) -> dict[str, np.ndarray]:
    with (study / "runs.csv").open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("final_pos_norm_m", "final_vel_norm_m_s",
                                                              "final_att_norm_deg")}


def comparison_figure(out: Path, names: Sequence[str], *, title: str = "") -> list[Path]:
    """Box plots of the final errors of the sub-studies ``out/<name>`` and their NEES fractions."""
    import json

    plt = _plt()
    out = Path(out)
    data = [_final_errors(out / n) for n in names]
    fig, axs = plt.subplots(1, 4, figsize=(15, 4.5))
    for ax, (k, lab) in zip(axs[:3], (("final_pos_norm_m", "final position error [m]"),
                                      ("final_vel_norm_m_s", "final velocity error [m/s]"),
                                      ("final_att_norm_deg", "final attitude error [deg]")), strict=True):
        ax.boxplot([d[k] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(names) + 1), list(names))
        ax.set_yscale("log")
        ax.set_ylabel(lab)
        ax.tick_params(axis="x", rotation=40)
        ax.grid(alpha=0.3)
    frac = []
    for n in names:
        s = json.loads((out / n / "summary.json").read_text(encoding="utf-8"))
        frac.append([s[f"nees_{b}"]["inside_fraction"] for b in ("position", "velocity", "attitude")])
    frac = np.array(frac)
    x = np.arange(len(names))
    for j, b in enumerate(("position", "velocity", "attitude")):
        axs[3].bar(x + (j - 1) * 0.27, frac[:, j], width=0.27, label=b)
    axs[3].axhline(0.9, color="r", ls="--", lw=1)
    axs[3].set_xticks(x, list(names), rotation=40)
    axs[3].set_ylabel("NEES inside 95 % bounds (fraction of time)")
    axs[3].set_ylim(0, 1.05)
    axs[3].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    written = _save(fig, out / "comparison")
    plt.close(fig)
    return written
