"""Figures the report draws itself from a dataset's files: a contact sheet of example frames,
the trajectory (altitude vs time, ground track) and the navigation-sensor measurements.

matplotlib's object API only (``Figure`` + ``savefig`` to memory): no pyplot, no global
backend state.
"""

from __future__ import annotations

import io
import math

import numpy as np
from matplotlib.figure import Figure as MplFigure
from matplotlib.ticker import MaxNLocator

#: Resolution of the figures the report draws [dots per inch].
DPI = 110
#: Crater rims drawn per frame of a contact sheet (the largest visible ones).
MAX_LABELS = 40


def png_bytes(fig: MplFigure) -> bytes:
    """Encode a matplotlib figure as PNG."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    return buf.getvalue()


def stretch(img: np.ndarray) -> np.ndarray:
    """(H, W) float in [0, 1]: the image stretched between its 0.5 and 99.5 percentiles."""
    finite = img[np.isfinite(img)]
    if finite.size == 0:
        return np.zeros_like(img)
    lo, hi = np.percentile(finite, (0.5, 99.5))
    return np.clip((img - lo) / max(hi - lo, 1e-12), 0.0, 1.0)


def contact_sheet(frames: list[tuple[str, np.ndarray, list[dict[str, str]] | None]]) -> bytes:
    """A grid of example frames with their crater labels drawn (visible rims in yellow).

    Parameters
    ----------
    frames : list of (title, image, labels)
        ``image`` is (H, W) float; ``labels`` the rows of the frame's label table (columns
        ``u_px, v_px, a_px, b_px, angle_rad`` and optionally ``visible``) or None. The
        :data:`MAX_LABELS` largest visible rims of each frame are drawn.
    """
    from matplotlib.patches import Ellipse

    n = len(frames)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig = MplFigure(figsize=(3.2 * cols, 3.4 * rows))
    for i, (title, img, labels) in enumerate(frames):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(stretch(img), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        for u, v, a, b, ang in _largest_rims(labels or []):
            ax.add_patch(Ellipse((u, v), 2 * a, 2 * b, angle=math.degrees(ang), fill=False,
                                 edgecolor="yellow", linewidth=0.8))
        ax.set_title(title, fontsize=8)
        ax.set_axis_off()
    fig.suptitle(f"Example frames (the {MAX_LABELS} largest visible labelled rims in yellow)", fontsize=10)
    return png_bytes(fig)


def _largest_rims(labels: list[dict[str, str]]) -> list[tuple[float, ...]]:
    rims = []
    for r in labels:
        try:
            rim = tuple(float(r[k]) for k in ("u_px", "v_px", "a_px", "b_px")) + (float(r.get("angle_rad") or 0.0),)
        except (KeyError, ValueError):
            continue
        if str(r.get("visible", "True")).lower() not in ("false", "0") and all(map(math.isfinite, rim)):
            rims.append(rim)
    return sorted(rims, key=lambda rim: -rim[2])[:MAX_LABELS]


def lat_lon_deg(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planetocentric latitude and east longitude [deg] of planet-fixed positions [m]."""
    lat = np.degrees(np.arctan2(z, np.hypot(x, y)))
    lon = np.degrees(np.arctan2(y, x))
    return lat, lon


def trajectory(t_s: np.ndarray, altitude_m: np.ndarray, *, lat_deg: np.ndarray | None = None,
               lon_deg: np.ndarray | None = None, frames_t_s: np.ndarray | None = None,
               frames_alt_m: np.ndarray | None = None) -> bytes:
    """Altitude vs time and (when positions are known) the ground track.

    Parameters
    ----------
    t_s, altitude_m : (N,) float
        Trajectory time [s] and altitude above the mean radius [m].
    lat_deg, lon_deg : (N,) float, optional
        Ground track [deg].
    frames_t_s, frames_alt_m : (K,) float, optional
        The image times, marked on the altitude curve.
    """
    track = lat_deg is not None and lon_deg is not None and np.isfinite(lat_deg).any()
    fig = MplFigure(figsize=(10 if track else 6, 3.6))
    ax = fig.add_subplot(1, 2 if track else 1, 1)
    km = altitude_m / 1e3
    ax.plot(t_s, km, "-", color="tab:blue", label="trajectory")
    if frames_t_s is not None and frames_alt_m is not None and len(frames_t_s):
        ax.plot(frames_t_s, frames_alt_m / 1e3, "o", ms=3, color="tab:orange", label="images")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("altitude [km]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if track:
        ax2 = fig.add_subplot(1, 2, 2)
        ax2.plot(lon_deg, lat_deg, "-", color="tab:blue")
        ax2.plot(lon_deg[:1], lat_deg[:1], "o", color="tab:green", label="start")
        ax2.plot(lon_deg[-1:], lat_deg[-1:], "s", color="tab:red", label="end")
        ax2.set_xlabel("east longitude [deg]")
        ax2.set_ylabel("latitude [deg]")
        ax2.set_title("ground track", fontsize=9)
        ax2.ticklabel_format(useOffset=False)
        ax2.xaxis.set_major_locator(MaxNLocator(4))
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=8)
    return png_bytes(fig)


def sensor_series(series: list[tuple[str, np.ndarray, dict[str, np.ndarray]]]) -> bytes:
    """One panel per navigation-sensor table: up to three of its columns against time.

    Parameters
    ----------
    series : list of (table name, t [s], {column: values})
    """
    fig = MplFigure(figsize=(7, 2.4 * len(series)))
    for i, (name, t, cols) in enumerate(series):
        ax = fig.add_subplot(len(series), 1, i + 1)
        for col, y in cols.items():
            ax.plot(t, y, "-", lw=0.8, label=col)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return png_bytes(fig)
