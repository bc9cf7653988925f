"""Relative image processing: feature tracking and its scoring (Simard Bilodeau, thesis ch. 6).

Three parts, each usable alone:

**Trackers.** :class:`Tracker` is the interface (``step(image, t, *, prediction=None) ->
FrameTracks``), so a user's tracker is driven and scored exactly as the baseline is.
:class:`KltTracker` is the baseline of the thesis:

1. the frame's local mean is removed (:func:`highpass`: Kanade-Lucas assumes constant
   brightness, auto-exposure and view-dependent reflectance break it) and the result is
   normalised to 8 bits by robust percentiles (:func:`to_uint8`; OpenCV's tracker needs
   8-bit images, the sensor writes 12/16-bit);
2. features are minimum-eigenvalue (Shi-Tomasi) corners found on a *scaled* (downsampled)
   image: ``cv2.cornerMinEigenVal``, local maxima over a square window, a relative and an
   absolute threshold, then spread over the image by a grid of buckets (each bucket keeps at
   most its share of the strongest corners; :func:`detect_features`);
3. each feature is tracked by pyramidal Kanade-Lucas (``cv2.calcOpticalFlowPyrLK``) from the
   previous frame, started at the location predicted by the navigation state when a
   :class:`MotionPrediction` is given (``cv2.OPTFLOW_USE_INITIAL_FLOW``), else at its last
   position;
4. *adaptive descriptor update*: a track's reference template is the patch of the frame it was
   last anchored in, not of the previous frame, so the position does not random-walk from
   frame to frame; the frame-to-frame result is refined against the anchor frame and a
   forward-backward check is made against it. The template is re-anchored on the current
   frame when its normalised cross-correlation (NCC) with the current patch falls
   ``template_update_drop`` below the NCC of the previous frame's patch with it (appearance
   drift beyond what image noise does to both: scale change during descent, rotation,
   light), when it no longer tracks (forward-backward failure: the track falls back to
   frame-to-frame tracking) or when its anchor is ``max_anchor_age`` frames old; a track
   whose patch matches neither template (both NCC below ``min_ncc``) is lost;
5. outlier rejection: forward-backward error, distance to the predicted epipolar line
   (search-space reduction: a track farther than ``epipolar_max_px`` from the line its
   previous position maps to under the predicted motion is rejected) and RANSAC on the
   frame-to-frame correspondences (``cv2.findFundamentalMat`` or ``cv2.findHomography``);
6. features are replenished where tracks died; every track keeps one integer id.

**Track tables.** :class:`Tracks`: one row per (frame, track): ``frame`` (dataset frame
index), ``t_s`` [s], ``track_id``, ``u_px``, ``v_px`` (column, row; the centre of the top-left
pixel is (0, 0), as :mod:`lunarsim.render.camera`). ``tracks.csv`` has exactly these columns
(:data:`TRACK_COLUMNS`; others are ignored); a bad file is an :class:`InputError` naming the
file, row, column and value.

**Scoring** against the dataset's own geometry (:func:`score_tracks`): the first observation
of a track is back-projected with the frame's ``range`` layer (distance along the pixel ray,
bilinear between pixel centres; or ``depth``, the camera z) and the true mid-exposure pose to
a terrain point; that point is projected with the camera model into every later frame of the
track and compared with the tracked position (``error_px``, the drift from the point the track
started on); ``step_error_px`` does the same from the track's previous observation (the
frame-to-frame error). A point out of the image, at a depth discontinuity (the four range
samples around it differ by more than ``edge_rel``) or hidden in the later frame (that frame's
range at the projection differs from the point's distance by more than ``occlusion_rel``) has
no truth and is not scored. Metrics (:func:`summarise_scores`): fraction of tracks still alive
n frames after their birth (n = 1, 2, 5, 10; only tracks born at least n frames before the
last frame count), median track length [frames], RMS / median / p95 of ``error_px``, fraction
of scored tracks whose error ever exceeds 1 px, RMS of ``step_error_px``, tracker time per
frame.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator

from lunarsim.errors import InputError
from lunarsim.schema import Section

log = logging.getLogger(__name__)

#: Columns of ``tracks.csv`` (in this order when written).
TRACK_COLUMNS = ("frame", "t_s", "track_id", "u_px", "v_px")
#: Frame offsets n of the "alive after n frames" metrics.
ALIVE_AFTER = (1, 2, 5, 10)
#: A tracked position farther than this from the truth is "off" [px].
OFF_PX = 1.0


def _cv2():
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - a declared dependency
        raise InputError("feature tracking needs OpenCV: pip install opencv-python-headless") from e
    return cv2


# --------------------------------------------------------------------------- config


class TrackerConfig(Section):
    """Parameters of the baseline KLT tracker (:class:`KltTracker`; thesis ch. 6).

    Lengths are full-resolution image pixels (``_px``) unless the name says otherwise.
    """

    highpass_sigma_px: float = Field(4.0, ge=0.0)
    """Before the 8-bit normalisation the local mean (a Gaussian of this sigma) is subtracted,
    so that brightness changes between frames (auto-exposure, view-dependent reflectance,
    broad shading) do not pull the Kanade-Lucas solution, which assumes constant brightness
    (0: off). On the demo (30 frames) this cuts the median error from 0.63 to 0.11 px and
    the tracks ever off by > 1 px from 48 % to 2 %. Pass 1 (frame to frame) runs on the
    plain image, whose pyramid keeps the capture range for large motions."""
    clip_percentiles: tuple[float, float] = (0.5, 99.5)
    """8-bit normalisation: these percentiles of the frame map to 0 and 255."""
    max_features: int = Field(300, ge=1)
    """Most tracks kept at once."""
    replenish_fraction: float = Field(0.8, ge=0.0, le=1.0)
    """New features are detected when fewer than this fraction of max_features are alive."""
    detect_scale: float = Field(0.5, gt=0.0, le=1.0)
    """Features are detected on the image scaled by this factor (the thesis's scaled image)."""
    block_size: int = Field(5, ge=3)
    """Side of the window of the structure tensor of cv2.cornerMinEigenVal [scaled px]."""
    nms_px: float = Field(6.0, ge=1.0)
    """Local-maximum window half-size for feature extraction."""
    quality_level: float = Field(0.1, gt=0.0, lt=1.0)
    """Corners weaker than this fraction of the frame's strongest (in the high-passed image)
    are ignored. On the demo 0.02-0.1 give the same figures (~270 tracks per frame, median
    error 0.11 px); without the high-pass, weak corners tracked worse."""
    min_eigenvalue: float = Field(1e-4, ge=0.0)
    """Absolute floor of the corner's minimum eigenvalue (OpenCV's normalised units)."""
    min_distance_px: float = Field(10.0, ge=0.0)
    """New features are at least this far from live tracks."""
    grid: int = Field(8, ge=1, le=64)
    """The image is split into grid x grid buckets; each keeps at most ceil(n / grid^2) of the n
    features requested (spatial spread)."""
    border_px: int = Field(12, ge=0)
    """Features and tracks closer than this to the image border are dropped."""
    window_px: int = Field(21, ge=5)
    """Side of the Kanade-Lucas window (odd)."""
    pyramid_levels: int = Field(3, ge=0, le=8)
    """Pyramid levels above the full-resolution image (0: single level)."""
    max_iterations: int = Field(30, ge=1)
    """Most Kanade-Lucas iterations per pyramid level."""
    epsilon_px: float = Field(0.01, gt=0.0)
    """Kanade-Lucas stops when an update is smaller than this."""
    fb_max_px: float = Field(0.5, gt=0.0)
    """Forward-backward check: the track tracked back onto its anchor frame must land within
    this distance of the anchor position."""
    template_px: int = Field(11, ge=3)
    """Side of the template whose normalised cross-correlation decides template updates."""
    template_update_drop: float = Field(0.1, ge=0.0, le=2.0)
    """The template is re-anchored on the current frame when its NCC with the current patch
    is this much below the NCC of the previous frame's patch with it. A relative test: image
    noise lowers both alike (an absolute NCC threshold re-anchors every noisy frame, which
    turns the anchor into frame-to-frame tracking and its random walk)."""
    min_ncc: float = Field(0.5, ge=-1.0, le=1.0)
    """Tracks whose patch matches neither the anchor template nor the previous frame's
    patch with an NCC of at least this are lost."""
    max_anchor_age: int = Field(10, ge=1)
    """A template is re-anchored at least every this many frames."""
    ransac: str = Field("auto", pattern="^(auto|fundamental|homography|none)$")
    """Model of the RANSAC outlier rejection on the frame-to-frame correspondences: ``auto``
    (a homography where it fits, else a fundamental matrix), ``fundamental``, ``homography``."""
    planar_inlier_fraction: float = Field(0.8, gt=0.0, le=1.0)
    """``ransac = auto``: the homography is used when it explains this fraction of the tracks."""
    ransac_px: float = Field(1.0, gt=0.0)
    """RANSAC inlier threshold (epipolar distance, or homography transfer error)."""
    ransac_confidence: float = Field(0.999, gt=0.0, lt=1.0)
    """RANSAC confidence (probability that an outlier-free sample is drawn)."""
    epipolar_max_px: float = Field(2.0, gt=0.0)
    """With a prediction: tracks farther than this from the predicted epipolar line (or, for a
    predicted pure rotation, from the predicted point) are rejected."""

    @model_validator(mode="after")
    def _check(self):
        lo, hi = self.clip_percentiles
        if not 0.0 <= lo < hi <= 100.0:
            raise ValueError(f"clip_percentiles = {self.clip_percentiles!r}: expected 0 <= lo < hi <= 100")
        for name in ("window_px", "template_px", "block_size"):
            if getattr(self, name) % 2 == 0:
                raise ValueError(f"{name} = {getattr(self, name)}: expected an odd number of pixels")
        return self


# --------------------------------------------------------------------------- image helpers


def to_uint8(image: ArrayLike, percentiles: tuple[float, float] = (0.5, 99.5)) -> NDArray[np.uint8]:
    """A gray image stretched to 8 bits between two of its percentiles.

    Parameters
    ----------
    image : (H, W) array, any real dtype (uint16 DN from the sensor)
    percentiles : (2,) float
        Lower and upper percentile [%] mapped to 0 and 255 (estimated on a pixel sample
        for speed; values outside are clipped).

    Returns
    -------
    (H, W) uint8
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise InputError(f"image shape {img.shape}: expected a non-empty gray (H, W) image")
    step = max(1, int(math.sqrt(img.size / 65536)))
    sample = img[::step, ::step].astype(np.float64, copy=False)
    sample = sample[np.isfinite(sample)]
    if sample.size == 0:
        raise InputError("image: no finite pixel")
    lo, hi = np.percentile(sample, percentiles)
    scale = 255.0 / max(hi - lo, 1e-12)
    out = (np.nan_to_num(img.astype(np.float32), nan=float(lo)) - np.float32(lo)) * np.float32(scale)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def highpass(image: ArrayLike, sigma_px: float) -> NDArray:
    """``image`` minus its Gaussian local mean of standard deviation ``sigma_px`` [px]
    (float32; the image itself when ``sigma_px`` is 0)."""
    if sigma_px <= 0:
        return np.asarray(image)
    cv2 = _cv2()
    f = np.asarray(image, dtype=np.float32)
    if f.ndim != 2:
        raise InputError(f"image shape {f.shape}: expected a gray (H, W) image")
    return f - cv2.GaussianBlur(f, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def detect_features(image8: NDArray[np.uint8], n: int, config: TrackerConfig, *,
                    avoid_px: ArrayLike | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Minimum-eigenvalue corners on the scaled image, local maxima, spread by buckets.

    Parameters
    ----------
    image8 : (H, W) uint8
    n : int
        Most features returned.
    config : TrackerConfig
    avoid_px : (M, 2) float, optional
        Existing points (u, v) [px]; no feature within ``min_distance_px`` of them.

    Returns
    -------
    uv_px : (K, 2) float64
        Feature positions (u, v) in the full-resolution image, K <= n, strongest first.
    score : (K,) float64
        Minimum eigenvalue of each.
    """
    cv2 = _cv2()
    h, w = image8.shape
    s = float(config.detect_scale)
    small = image8 if s == 1.0 else cv2.resize(image8, (max(1, round(w * s)), max(1, round(h * s))),
                                               interpolation=cv2.INTER_AREA)
    sx, sy = small.shape[1] / w, small.shape[0] / h
    eig = cv2.cornerMinEigenVal(small, blockSize=config.block_size, ksize=3)
    k = 2 * max(1, round(config.nms_px * s)) + 1
    peak = eig >= cv2.dilate(eig, np.ones((k, k), np.uint8))
    thr = max(config.quality_level * float(eig.max()), config.min_eigenvalue)
    rows, cols = np.nonzero(peak & (eig > thr))
    if n <= 0 or rows.size == 0:
        return np.zeros((0, 2)), np.zeros(0)
    score = eig[rows, cols].astype(np.float64)
    u = (cols + 0.5) / sx - 0.5
    v = (rows + 0.5) / sy - 0.5
    b = config.border_px
    keep = (u >= b) & (u <= w - 1 - b) & (v >= b) & (v <= h - 1 - b)
    if avoid_px is not None and len(avoid_px) and config.min_distance_px > 0:
        occupied = np.zeros((h, w), np.uint8)
        r = max(1, round(config.min_distance_px))
        for pu, pv in np.asarray(avoid_px, dtype=np.float64):
            cv2.circle(occupied, (round(pu), round(pv)), r, 1, -1)
        keep &= occupied[np.clip(np.round(v).astype(int), 0, h - 1), np.clip(np.round(u).astype(int), 0, w - 1)] == 0
    u, v, score = u[keep], v[keep], score[keep]
    g = config.grid
    cell = np.minimum((v * g / h).astype(int), g - 1) * g + np.minimum((u * g / w).astype(int), g - 1)
    order = np.lexsort((-score, cell))  # by cell, strongest first within a cell
    cell_sorted = cell[order]
    first = np.searchsorted(cell_sorted, cell_sorted, side="left")
    rank = np.arange(order.size) - first
    cap = math.ceil(n / (g * g))
    chosen = order[rank < cap]
    chosen = chosen[np.argsort(-score[chosen], kind="stable")][:n]
    return np.column_stack([u[chosen], v[chosen]]), score[chosen]


def _patches(image8: NDArray[np.uint8], uv: NDArray, size: int) -> NDArray[np.float32]:
    """(N, size, size) float32 patches centred on sub-pixel positions (bilinear)."""
    cv2 = _cv2()
    n = len(uv)
    if n == 0:
        return np.zeros((0, size, size), np.float32)
    r = (np.arange(size, dtype=np.float32) - (size - 1) / 2)
    mx = (uv[:, 0, None, None].astype(np.float32) + r[None, None, :]).repeat(size, axis=1)
    my = (uv[:, 1, None, None].astype(np.float32) + r[None, :, None]).repeat(size, axis=2)
    out = cv2.remap(image8, mx.reshape(n * size, size), my.reshape(n * size, size), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(n, size, size).astype(np.float32)


def ncc(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Normalised cross-correlation of matching patches (N, h, w) -> (N,) in [-1, 1]."""
    if len(a) == 0:
        return np.zeros(0)
    a = a.reshape(len(a), -1).astype(np.float64)
    b = b.reshape(len(b), -1).astype(np.float64)
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-9, (a * b).sum(axis=1) / den, 0.0)


# --------------------------------------------------------------------------- prediction


@dataclass(frozen=True)
class MotionPrediction:
    """What the navigation state predicts about the motion between two frames.

    Attributes
    ----------
    camera : lunarsim.render.camera.Camera or None
        The camera model (the project's projection module).
    pose_prev, pose_cur : lunarsim.render.camera.Pose or None
        Predicted camera poses of the previous and the current frame, in one site frame.
        Without them (a homography-only prediction) no epipolar gate is applied.
    plane_point_site, plane_normal_site : (3,) float, optional
        A terrain plane (a point and its normal, site frame [m]): the predicted location of a
        feature is where its previous ray meets the plane, seen from ``pose_cur``. Without
        it the epipolar constraint is still applied, and the search starts at ``homography``
        applied to the previous position when that is given, else at the previous position.
    homography : (3, 3) float, optional
        Previous pixel -> current pixel (homogeneous), used when no plane is given.
    """

    camera: Any = None
    pose_prev: Any = None
    pose_cur: Any = None
    plane_point_site: NDArray[np.float64] | None = None
    plane_normal_site: NDArray[np.float64] = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    homography: NDArray[np.float64] | None = None

    @property
    def has_poses(self) -> bool:
        """Camera and both poses are given (the epipolar gate can be applied)."""
        return self.camera is not None and self.pose_prev is not None and self.pose_cur is not None

    def relative(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``R, t`` with ``X_cur = R X_prev + t`` (camera frames of the two poses)."""
        cur_from_site = self.pose_cur.site_from_cam.inv()
        r = (cur_from_site * self.pose_prev.site_from_cam).as_matrix()
        t = cur_from_site.apply(self.pose_prev.position_site - self.pose_cur.position_site)
        return r, t

    def predict(self, uv_prev: ArrayLike) -> NDArray[np.float64]:
        """(N, 2) predicted positions in the current frame (NaN where none)."""
        uv = np.asarray(uv_prev, dtype=np.float64).reshape(-1, 2)
        if self.plane_point_site is not None and self.has_poses:
            d = self.pose_prev.site_from_cam.apply(self.camera.unproject(uv))
            n = np.asarray(self.plane_normal_site, dtype=np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (np.asarray(self.plane_point_site) - self.pose_prev.position_site) @ n / (d @ n)
            s = np.where(s > 0, s, np.nan)
            x = self.pose_prev.position_site + s[:, None] * d
            return self.camera.project(self.pose_cur.cam_from_site(x))
        if self.homography is not None:
            p = np.column_stack([uv, np.ones(len(uv))]) @ np.asarray(self.homography, dtype=np.float64).T
            with np.errstate(divide="ignore", invalid="ignore"):
                return p[:, :2] / p[:, 2:3]
        return np.full_like(uv, np.nan)

    def epipolar_distance(self, uv_prev: ArrayLike, uv_cur: ArrayLike) -> NDArray[np.float64]:
        """(N,) distance [px, pinhole image] of each current point from the epipolar line of
        its previous point; for a (near) pure rotation, from the rotation's image of it."""
        cam = self.camera
        p1 = cam.undistort(np.asarray(uv_prev, dtype=np.float64).reshape(-1, 2), check=False)
        p2 = cam.undistort(np.asarray(uv_cur, dtype=np.float64).reshape(-1, 2), check=False)
        k = cam.K
        kinv = np.linalg.inv(k)
        r, t = self.relative()
        h1 = np.column_stack([p1, np.ones(len(p1))])
        h2 = np.column_stack([p2, np.ones(len(p2))])
        depth_scale = np.linalg.norm(self.pose_prev.position_site - self.pose_cur.position_site)
        if depth_scale < 1e-9:
            q = h1 @ (k @ r @ kinv).T
            return np.hypot(q[:, 0] / q[:, 2] - p2[:, 0], q[:, 1] / q[:, 2] - p2[:, 1])
        tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        f = kinv.T @ tx @ r @ kinv
        lines = h1 @ f.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.abs((lines * h2).sum(axis=1)) / np.hypot(lines[:, 0], lines[:, 1])


# --------------------------------------------------------------------------- tracker API


@dataclass(frozen=True)
class FrameTracks:
    """The tracks of one frame: ``track_id`` (N,) int64 and ``uv_px`` (N, 2) float64 (u, v) [px]."""

    track_id: NDArray[np.int64]
    uv_px: NDArray[np.float64]

    def __post_init__(self) -> None:
        ids = np.asarray(self.track_id, dtype=np.int64).reshape(-1)
        uv = np.asarray(self.uv_px, dtype=np.float64).reshape(-1, 2)
        if len(ids) != len(uv):
            raise InputError(f"FrameTracks: {len(ids)} ids for {len(uv)} positions")
        object.__setattr__(self, "track_id", ids)
        object.__setattr__(self, "uv_px", uv)

    def __len__(self) -> int:
        return len(self.track_id)


@runtime_checkable
class Tracker(Protocol):
    """A feature tracker driven frame by frame (``KltTracker`` or a user's own).

    ``step`` is called once per frame in time order; it returns the tracks alive in that
    frame, each with an id that stays the same while the track lives (a new feature gets a
    new id; ids are never reused).
    """

    def step(self, image: NDArray, t: float, *, prediction: MotionPrediction | None = None) -> FrameTracks:
        """Track into ``image`` (H, W) taken at ``t`` [s]; ``prediction``: the predicted motion
        from the previous frame (None: no navigation aid)."""
        ...


@dataclass
class TrackerStats:
    """Counts of the last :meth:`KltTracker.step` (for logs and tests)."""

    tracked: int = 0
    lost_lk: int = 0
    lost_fb: int = 0
    lost_epipolar: int = 0
    lost_ransac: int = 0
    lost_ncc: int = 0
    reanchored: int = 0
    fallback: int = 0
    """Tracks whose anchor template failed (kept from the frame-to-frame result, re-anchored)."""
    warped: int = 0
    """Anchor groups tracked through a homography-warped template."""
    new: int = 0
    time_s: float = 0.0


class KltTracker:
    """The baseline tracker of thesis ch. 6 (see the module docstring for the steps).

    Parameters
    ----------
    config : TrackerConfig, optional

    Attributes
    ----------
    last : TrackerStats
        What the last step did.
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config if config is not None else TrackerConfig()
        self.last = TrackerStats()
        self.reset()

    def reset(self) -> None:
        """Forget every track (the next step starts afresh; ids keep counting)."""
        self._step = -1
        self._prev: NDArray[np.uint8] | None = None  # high-passed 8-bit frame
        self._prev_raw: NDArray[np.uint8] | None = None  # plain 8-bit frame (pass 1)
        self._ids = np.zeros(0, np.int64)
        self._uv = np.zeros((0, 2), np.float64)
        self._anchor = np.zeros(0, np.int64)
        self._anchor_uv = np.zeros((0, 2), np.float64)
        self._anchors: dict[int, NDArray[np.uint8]] = {}
        self._next_id = getattr(self, "_next_id", 0)

    def _lk(self, a: NDArray[np.uint8], b: NDArray[np.uint8], p0: NDArray, p1: NDArray):
        cv2 = _cv2()
        c = self.config
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, c.max_iterations, c.epsilon_px)
        q, st, _ = cv2.calcOpticalFlowPyrLK(
            a, b, p0.astype(np.float32).reshape(-1, 1, 2), p1.astype(np.float32).reshape(-1, 1, 2).copy(),
            winSize=(c.window_px, c.window_px), maxLevel=c.pyramid_levels, criteria=crit,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        return q.reshape(-1, 2).astype(np.float64), st.reshape(-1).astype(bool)

    def step(self, image: NDArray, t: float, *, prediction: MotionPrediction | None = None) -> FrameTracks:
        """Track into a new frame (see :class:`Tracker`)."""
        t0 = time.perf_counter()
        c = self.config
        raw = to_uint8(image, c.clip_percentiles)
        img = to_uint8(highpass(image, c.highpass_sigma_px), c.clip_percentiles) if c.highpass_sigma_px > 0 else raw
        self._step += 1
        self.last = st = TrackerStats()
        if self._prev is not None and self._prev.shape != img.shape:
            raise InputError(f"image shape {img.shape}: the tracker's previous frames were {self._prev.shape}")
        if len(self._ids):
            self._track(img, raw, prediction, st)
        self._anchors[self._step] = img
        want = c.max_features - len(self._ids)
        if len(self._ids) < c.replenish_fraction * c.max_features or not len(self._ids):
            uv, _ = detect_features(img, want, c, avoid_px=self._uv)
            m = len(uv)
            self._ids = np.concatenate([self._ids, self._next_id + np.arange(m, dtype=np.int64)])
            self._next_id += m
            self._uv = np.concatenate([self._uv, uv])
            self._anchor = np.concatenate([self._anchor, np.full(m, self._step, np.int64)])
            self._anchor_uv = np.concatenate([self._anchor_uv, uv])
            st.new = m
        live = set(self._anchor.tolist()) | {self._step}
        self._anchors = {k: v for k, v in self._anchors.items() if k in live}
        self._prev, self._prev_raw = img, raw
        st.time_s = time.perf_counter() - t0
        return FrameTracks(self._ids.copy(), self._uv.copy())

    def _track(self, img: NDArray[np.uint8], raw: NDArray[np.uint8], prediction: MotionPrediction | None,
               st: TrackerStats) -> None:
        c = self.config
        prev_uv = self._uv
        guess = prev_uv.copy()
        if prediction is not None:
            p = prediction.predict(prev_uv)
            fin = np.all(np.isfinite(p), axis=1)
            guess[fin] = p[fin]
        # pass 1: frame to frame on the plain images (the pyramid's capture range)
        uv, ok = self._lk(self._prev_raw, raw, prev_uv, guess)
        uv, fb, fallback, score = self._refine(img, uv, ok, st)  # pass 2: warped anchor templates
        st.fallback = int(fallback.sum())
        h, w = img.shape
        b = c.border_px
        inside = (uv[:, 0] >= b) & (uv[:, 0] <= w - 1 - b) & (uv[:, 1] >= b) & (uv[:, 1] <= h - 1 - b)
        keep = ok & inside & np.all(np.isfinite(uv), axis=1)
        st.lost_lk = int((~keep).sum())
        good = fb <= c.fb_max_px
        st.lost_fb = int((keep & ~good).sum())
        keep &= good
        if prediction is not None and prediction.has_poses and keep.any():
            d = np.full(len(uv), np.inf)
            d[keep] = prediction.epipolar_distance(prev_uv[keep], uv[keep])
            good = d <= c.epipolar_max_px
            st.lost_epipolar = int((keep & ~good).sum())
            keep &= good
        bad = self._ransac(prev_uv, uv, np.nonzero(keep)[0])
        st.lost_ransac = int(bad.size)
        keep[bad] = False
        score_prev = np.full(len(uv), -1.0)
        idx = np.nonzero(keep)[0]
        score_prev[idx] = ncc(_patches(self._prev, prev_uv[idx], c.template_px), _patches(img, uv[idx], c.template_px))
        lost = keep & (np.maximum(score, score_prev) < c.min_ncc)
        st.lost_ncc = int(lost.sum())
        keep &= ~lost
        self._ids, self._uv = self._ids[keep], uv[keep]
        self._anchor, self._anchor_uv = self._anchor[keep], self._anchor_uv[keep]
        re = (fallback[keep] | (score[keep] < score_prev[keep] - c.template_update_drop)
              | (self._step - self._anchor >= c.max_anchor_age))
        self._anchor[re] = self._step
        self._anchor_uv[re] = self._uv[re]
        st.reanchored = int(re.sum())
        st.tracked = int(keep.sum())

    def _refine(self, img: NDArray[np.uint8], uv: NDArray, ok: NDArray, st: TrackerStats):
        """Track each anchor template into ``img``, the anchor frame first warped by the
        homography its tracks follow (so a zoom or rotation does not bias the translation-only
        Kanade-Lucas); forward-backward check and NCC on the warped template. Tracks whose
        template fails fall back to frame-to-frame tracking from the previous frame (checked
        against it) and are re-anchored. Runs on the high-passed frames.

        Returns
        -------
        uv : (N, 2) positions; fb : (N,) forward-backward errors [px]; fallback : (N,) bool;
        score : (N,) template NCC
        """
        cv2 = _cv2()
        c = self.config
        h, w = img.shape
        n = len(uv)
        fb, score = np.full(n, np.inf), np.full(n, -1.0)
        fallback = np.zeros(n, bool)
        for a in np.unique(self._anchor):
            sel = np.nonzero((self._anchor == a) & ok)[0]
            if not sel.size:
                continue
            ref, src = self._anchors[int(a)], self._anchor_uv[sel]
            hmat = _warp_model(src, uv[sel], c.window_px)
            if hmat is not None:
                st.warped += 1
                ref = cv2.warpPerspective(ref, hmat, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                src = _apply_h(hmat, src)
            q, ok2 = self._lk(ref, img, src, uv[sel])
            back, ok3 = self._lk(img, ref, q, src)
            e = np.where(ok2 & ok3, np.hypot(*(back - src).T), np.inf)
            g = e <= c.fb_max_px
            uv[sel[g]], fb[sel[g]] = q[g], e[g]
            score[sel[g]] = ncc(_patches(ref, src[g], c.template_px), _patches(img, q[g], c.template_px))
            fallback[sel[~g]] = True
        sel = np.nonzero(ok & fallback)[0]
        if sel.size:
            prev_uv = self._uv[sel]
            q, ok2 = self._lk(self._prev, img, prev_uv, uv[sel])
            back, ok3 = self._lk(img, self._prev, q, prev_uv)
            uv[sel] = q
            fb[sel] = np.where(ok2 & ok3, np.hypot(*(back - prev_uv).T), np.inf)
            score[sel] = ncc(_patches(self._prev, prev_uv, c.template_px), _patches(img, uv[sel], c.template_px))
        return uv, fb, fallback, score

    def _ransac(self, prev_uv: NDArray, uv: NDArray, idx: NDArray) -> NDArray[np.int64]:
        """Indices (of ``idx``) that RANSAC rejects on the frame-to-frame correspondences.

        ``auto``: a homography when it explains at least ``planar_inlier_fraction`` of the
        tracks (a distant, nearly planar terrain, where a fundamental matrix cannot reject
        anything: every second planar motion fits some F), else a fundamental matrix.
        """
        cv2 = _cv2()
        c = self.config
        if c.ransac == "none" or idx.size < 10:
            return np.zeros(0, np.int64)
        a32, b32 = prev_uv[idx].astype(np.float32), uv[idx].astype(np.float32)
        mask = None
        if c.ransac in ("homography", "auto"):
            _, mask = cv2.findHomography(a32, b32, cv2.RANSAC, c.ransac_px, confidence=c.ransac_confidence)
            if c.ransac == "auto" and (mask is None or mask.mean() < c.planar_inlier_fraction):
                mask = None
        if mask is None and c.ransac != "homography":
            _, mask = cv2.findFundamentalMat(a32, b32, cv2.FM_RANSAC, c.ransac_px, c.ransac_confidence)
        if mask is None:
            return np.zeros(0, np.int64)
        return idx[mask.reshape(-1) == 0]


def _apply_h(hmat: NDArray, uv: NDArray) -> NDArray[np.float64]:
    p = np.column_stack([uv, np.ones(len(uv))]) @ hmat.T
    return p[:, :2] / p[:, 2:3]


def _warp_model(src: NDArray, dst: NDArray, window_px: int) -> NDArray[np.float64] | None:
    """The homography ``src -> dst`` (RANSAC, 3 px) when it deforms a Kanade-Lucas window by
    more than 0.05 px (scale, rotation, shear), else None (translation-only tracking suffices)."""
    cv2 = _cv2()
    if len(src) < 8:
        return None
    hmat, mask = cv2.findHomography(src.astype(np.float32), dst.astype(np.float32), cv2.RANSAC, 3.0)
    if hmat is None or mask is None or mask.sum() < 8 or not np.all(np.isfinite(hmat)):
        return None
    # deformation of the window at the tracks' centre: Jacobian of the homography there
    u, v = src.mean(axis=0)
    eps = 1.0
    j = np.column_stack([_apply_h(hmat, np.array([[u + eps, v]])) - _apply_h(hmat, np.array([[u - eps, v]])),
                         _apply_h(hmat, np.array([[u, v + eps]])) - _apply_h(hmat, np.array([[u, v - eps]]))]) / (2 * eps)
    if np.abs(j.reshape(2, 2) - np.eye(2)).max() * window_px / 2 < 0.05:
        return None
    return hmat


# --------------------------------------------------------------------------- track tables


@dataclass
class Tracks:
    """A track table: one row per (frame, track) (module docstring; :data:`TRACK_COLUMNS`).

    Attributes
    ----------
    frame : (N,) int64
        Dataset frame index.
    t_s : (N,) float64
        Frame time [s].
    track_id : (N,) int64
    u_px, v_px : (N,) float64
        Tracked position (column, row) [px]; centre of the top-left pixel (0, 0).
    """

    frame: NDArray[np.int64]
    t_s: NDArray[np.float64]
    track_id: NDArray[np.int64]
    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]

    def __post_init__(self) -> None:
        self.frame = np.asarray(self.frame, dtype=np.int64).reshape(-1)
        self.track_id = np.asarray(self.track_id, dtype=np.int64).reshape(-1)
        for name in ("t_s", "u_px", "v_px"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        n = {len(getattr(self, k)) for k in TRACK_COLUMNS}
        if len(n) != 1:
            raise InputError(f"Tracks: columns of different lengths {n}")

    def __len__(self) -> int:
        return len(self.frame)

    @classmethod
    def from_frames(cls, frames: Iterable[tuple[int, float, FrameTracks]]) -> Tracks:
        """Stack per-frame results ``(frame index, t_s, FrameTracks)``."""
        cols: dict[str, list] = {k: [] for k in TRACK_COLUMNS}
        for k, t, ft in frames:
            n = len(ft)
            cols["frame"].append(np.full(n, k, np.int64))
            cols["t_s"].append(np.full(n, t, np.float64))
            cols["track_id"].append(ft.track_id)
            cols["u_px"].append(ft.uv_px[:, 0])
            cols["v_px"].append(ft.uv_px[:, 1])
        return cls(**{k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()})

    def write_csv(self, path: str | Path) -> Path:
        """Write ``tracks.csv`` atomically (positions to 1e-4 px, times to 1 ns)."""
        from lunarsim.datasets.atomic import write_bytes

        buf = io.StringIO()
        buf.write(",".join(TRACK_COLUMNS) + "\n")
        for k, t, i, u, v in zip(self.frame, self.t_s, self.track_id, self.u_px, self.v_px, strict=True):
            buf.write(f"{k},{t:.9f},{i},{u:.4f},{v:.4f}\n")
        path = Path(path)
        write_bytes(path, buf.getvalue().encode("utf-8"), fsync=False)
        return path

    @classmethod
    def read_csv(cls, path: str | Path) -> Tracks:
        """Read and validate a ``tracks.csv`` (InputError naming file, row, column and value)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise InputError(f"{path}: track file not found") from None
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"{path}: cannot read the track file: {e}") from None
        rows = list(csv.reader(io.StringIO(text)))
        if not rows:
            raise InputError(f"{path}: empty track file: expected a header {','.join(TRACK_COLUMNS)}")
        header = [h.strip() for h in rows[0]]
        missing = [c for c in TRACK_COLUMNS if c not in header]
        if missing:
            raise InputError(f"{path}: column {missing[0]!r} missing (header {header}): expected the columns "
                             f"{', '.join(TRACK_COLUMNS)}")
        pos = {c: header.index(c) for c in TRACK_COLUMNS}
        cols: dict[str, list] = {c: [] for c in TRACK_COLUMNS}
        for line, row in enumerate(rows[1:], start=2):
            if not row or all(not x.strip() for x in row):
                continue
            if len(row) != len(header):
                raise InputError(f"{path}, line {line}: {len(row)} values for {len(header)} columns")
            for c in TRACK_COLUMNS:
                cols[c].append(_parse_cell(path, line, c, row[pos[c]]))
        tr = cls(**cols)
        key = tr.frame * (int(tr.track_id.max()) + 1 if len(tr) else 1) + tr.track_id
        uniq, first, count = np.unique(key, return_index=True, return_counts=True)
        if np.any(count > 1):
            j = first[np.argmax(count > 1)]
            raise InputError(f"{path}: track_id {tr.track_id[j]} appears twice in frame {tr.frame[j]}: expected "
                             "one row per (frame, track_id)")
        return tr

    def frames(self) -> NDArray[np.int64]:
        """Sorted unique frame indices."""
        return np.unique(self.frame)

    def in_frame(self, k: int) -> FrameTracks:
        """The rows of frame ``k``."""
        m = self.frame == k
        return FrameTracks(self.track_id[m], np.column_stack([self.u_px[m], self.v_px[m]]))


def _parse_cell(path: Path, line: int, column: str, raw: str):
    s = raw.strip()
    allowed = {"frame": "an integer frame index >= 0", "track_id": "an integer id >= 0",
               "t_s": "a finite time [s]", "u_px": "a finite pixel coordinate [px]",
               "v_px": "a finite pixel coordinate [px]"}[column]
    try:
        if column in ("frame", "track_id"):
            x = float(s)
            if not (math.isfinite(x) and x == int(x) and x >= 0):
                raise ValueError
            return int(x)
        x = float(s)
        if not math.isfinite(x):
            raise ValueError
        return x
    except ValueError:
        raise InputError(f"{path}, line {line}: {column} = {raw!r}: expected {allowed}") from None


# --------------------------------------------------------------------------- driving a tracker


def run_tracker(tracker: Tracker, images: Iterable[tuple[int, float, NDArray]], *,
                predictions: Callable[[int, int], MotionPrediction | None] | None = None,
                ) -> tuple[Tracks, dict[int, float]]:
    """Drive a tracker over ``(frame index, t_s, image)`` in time order.

    Parameters
    ----------
    predictions : callable, optional
        ``predictions(prev_frame, frame)`` -> the motion prediction handed to ``step`` (or None).

    Returns
    -------
    tracks : Tracks
    time_s : dict frame index -> wall time of ``step`` [s]
    """
    out, times, prev = [], {}, None
    for k, t, img in images:
        pred = predictions(prev, k) if (predictions is not None and prev is not None) else None
        t0 = time.perf_counter()
        ft = tracker.step(img, t, prediction=pred)
        times[int(k)] = time.perf_counter() - t0
        out.append((int(k), float(t), ft))
        prev = k
    return Tracks.from_frames(out), times


# --------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class FrameGeometry:
    """The truth of one frame for scoring.

    Attributes
    ----------
    frame : int
        Dataset frame index.
    t_s : float
    camera : lunarsim.render.camera.Camera
    pose : lunarsim.render.camera.Pose
        True mid-exposure camera pose, in a site frame common to all frames scored together.
    distance : (H, W) float array, or a callable returning it
        ``range`` (distance along the pixel-centre ray [m]) or ``depth`` (camera z [m]) at
        each pixel centre; NaN where the ray misses the terrain. A callable (a dataset
        layer) is read on use and not kept: :meth:`loaded` materialises it once.
    kind : str
        ``"range"`` or ``"depth"``.
    """

    frame: int
    t_s: float
    camera: Any
    pose: Any
    distance: NDArray | Callable[[], NDArray]
    kind: str = "range"

    def __post_init__(self) -> None:
        if self.kind not in ("range", "depth"):
            raise InputError(f"FrameGeometry.kind = {self.kind!r}: expected 'range' or 'depth'")
        if not callable(self.distance):
            object.__setattr__(self, "distance", self._checked(self.distance))

    def _checked(self, d) -> NDArray:
        d = np.asarray(d)
        if d.shape != (self.camera.height, self.camera.width):
            raise InputError(f"frame {self.frame}: {self.kind} layer shape {d.shape}: expected the camera's "
                             f"{(self.camera.height, self.camera.width)}")
        return d

    def loaded(self) -> FrameGeometry:
        """This geometry with its layer read (itself when it holds the array)."""
        if not callable(self.distance):
            return self
        return FrameGeometry(self.frame, self.t_s, self.camera, self.pose, self._checked(self.distance()), self.kind)

    @property
    def layer(self) -> NDArray:
        """The (H, W) layer (read now when ``distance`` is a callable)."""
        return self.loaded().distance

    def sample(self, uv: NDArray, edge_rel: float) -> NDArray[np.float64]:
        """Bilinear layer value at (N, 2) pixels; NaN off the image, next to a miss or where
        the four samples differ by more than ``edge_rel`` of their mean (depth edge)."""
        d = np.asarray(self.layer, dtype=np.float64)
        h, w = d.shape
        u, v = uv[:, 0], uv[:, 1]
        ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
        u0 = np.clip(np.floor(np.where(ok, u, 0)).astype(int), 0, max(w - 2, 0))
        v0 = np.clip(np.floor(np.where(ok, v, 0)).astype(int), 0, max(h - 2, 0))
        u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
        fu, fv = np.where(ok, u, 0) - u0, np.where(ok, v, 0) - v0
        q = np.stack([d[v0, u0], d[v0, u1], d[v1, u0], d[v1, u1]])
        val = (q[0] * (1 - fu) * (1 - fv) + q[1] * fu * (1 - fv) + q[2] * (1 - fu) * fv + q[3] * fu * fv)
        with np.errstate(invalid="ignore"):
            edge = (q.max(axis=0) - q.min(axis=0)) > edge_rel * np.abs(q.mean(axis=0))
        return np.where(ok & np.all(np.isfinite(q), axis=0) & ~edge, val, np.nan)

    def back_project(self, uv: NDArray, edge_rel: float) -> NDArray[np.float64]:
        """(N, 3) site-frame terrain points seen at pixels (N, 2) (NaN without truth)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        out = np.full((len(uv), 3), np.nan)
        dist = self.sample(uv, edge_rel)
        ok = np.isfinite(dist)
        if ok.any():
            ray = self.camera.unproject(uv[ok])
            scale = dist[ok] if self.kind == "range" else dist[ok] / ray[:, 2]
            out[ok] = self.pose.position_site + self.pose.site_from_cam.apply(ray * scale[:, None])
        return out

    def project_visible(self, points_site: NDArray, *, edge_rel: float, occlusion_rel: float) -> NDArray[np.float64]:
        """(N, 2) pixels of site points, NaN where out of the image or hidden (module docstring)."""
        p = np.asarray(points_site, dtype=np.float64).reshape(-1, 3)
        out = np.full((len(p), 2), np.nan)
        fin = np.all(np.isfinite(p), axis=1)
        if not fin.any():
            return out
        pc = self.pose.cam_from_site(p[fin])
        uv = self.camera.project(pc)
        dist = np.linalg.norm(pc, axis=1) if self.kind == "range" else pc[:, 2]
        seen = self.sample(uv, edge_rel)
        with np.errstate(invalid="ignore"):
            vis = np.isfinite(seen) & (np.abs(seen - dist) <= occlusion_rel * dist)
        out[np.nonzero(fin)[0][vis]] = uv[vis]
        return out


@dataclass
class TrackScores:
    """Per-observation truth of a track table (aligned with the table's rows after sorting)."""

    tracks: Tracks
    """The scored rows, sorted by (track_id, frame)."""
    position: NDArray[np.int64]
    """Position of each row's frame in the scored frame sequence."""
    error_px: NDArray[np.float64]
    """Distance from the truth of the track's first observation (NaN: first row or no truth)."""
    step_error_px: NDArray[np.float64]
    """Distance from the truth of the track's previous observation (NaN: first row or no truth)."""
    frames: list[int]
    times_s: list[float]
    time_per_frame_s: dict[int, float] = field(default_factory=dict)


def score_tracks(tracks: Tracks, geometry: Sequence[FrameGeometry], *, edge_rel: float = 0.05,
                 occlusion_rel: float = 0.02, time_per_frame_s: dict[int, float] | None = None) -> TrackScores:
    """Compare tracked positions with the reprojection of the true terrain points.

    Parameters
    ----------
    tracks : Tracks
        Rows whose frame is not in ``geometry`` are ignored.
    geometry : sequence of FrameGeometry
        The frames, in time order, poses in one common site frame.
    edge_rel : float
        Depth-edge test of the back-projection (relative spread of the four range samples).
    occlusion_rel : float
        Visibility test: a point is seen in a frame when that frame's range at its projection
        is within this fraction of its distance.
    time_per_frame_s : dict, optional
        Tracker wall time per frame index [s] (reported with the scores).

    Returns
    -------
    TrackScores
    """
    pos_of = {int(g.frame): i for i, g in enumerate(geometry)}
    if np.any(np.diff([int(g.frame) for g in geometry]) <= 0):
        raise InputError("score_tracks: geometry frames must be in increasing frame index order, each once")
    keep = np.isin(tracks.frame, list(pos_of))
    tr = Tracks(*(getattr(tracks, k)[keep] for k in TRACK_COLUMNS))
    order = np.lexsort((tr.frame, tr.track_id))
    tr = Tracks(*(getattr(tr, k)[order] for k in TRACK_COLUMNS))
    n = len(tr)
    position = np.array([pos_of[int(k)] for k in tr.frame], dtype=np.int64)
    uv = np.column_stack([tr.u_px, tr.v_px])
    same = np.zeros(n, bool)
    same[1:] = tr.track_id[1:] == tr.track_id[:-1]
    prev = np.where(same, np.arange(n) - 1, -1)
    starts = np.nonzero(~same)[0]
    first = starts[np.cumsum(~same) - 1] if n else np.zeros(0, np.int64)
    points = np.full((n, 3), np.nan)
    err = np.full(n, np.nan)
    step = np.full(n, np.nan)
    # one pass in time order: a row's first and previous observations are in earlier frames
    for p, g in enumerate(geometry):
        rows = np.nonzero(position == p)[0]
        if not rows.size:
            continue
        g = g.loaded()  # read a dataset layer once, drop it after this frame
        points[rows] = g.back_project(uv[rows], edge_rel)
        rows = rows[same[rows]]
        for src, out in ((first[rows], err), (prev[rows], step)):
            pred = g.project_visible(points[src], edge_rel=edge_rel, occlusion_rel=occlusion_rel)
            out[rows] = np.hypot(*(uv[rows] - pred).T)
    return TrackScores(tr, position, err, step, [int(g.frame) for g in geometry], [float(g.t_s) for g in geometry],
                       dict(time_per_frame_s or {}))


def _stats(e: NDArray) -> dict[str, float]:
    e = e[np.isfinite(e)]
    if not e.size:
        return {"rms_px": math.nan, "median_px": math.nan, "p95_px": math.nan}
    return {"rms_px": float(np.sqrt(np.mean(e**2))), "median_px": float(np.median(e)),
            "p95_px": float(np.percentile(e, 95))}


def frame_table(s: TrackScores) -> list[dict[str, Any]]:
    """One row per scored frame: counts, error statistics and tracker time (``track_scores.csv``)."""
    rows = []
    born = np.ones(len(s.tracks), bool)
    born[1:] = s.tracks.track_id[1:] != s.tracks.track_id[:-1]
    for p, (k, t) in enumerate(zip(s.frames, s.times_s, strict=True)):
        m = s.position == p
        e = s.error_px[m]
        st = _stats(e)
        fin = e[np.isfinite(e)]
        rows.append({"frame": k, "t_s": t, "n_tracks": int(m.sum()), "n_new": int((m & born).sum()),
                     "n_scored": int(fin.size), **st,
                     "rms_step_px": _stats(s.step_error_px[m])["rms_px"],
                     "frac_over_1px": float(np.mean(fin > OFF_PX)) if fin.size else math.nan,
                     "ms": 1e3 * s.time_per_frame_s[k] if k in s.time_per_frame_s else math.nan})
    return rows


def summarise_scores(s: TrackScores) -> dict[str, Any]:
    """Pooled tracking metrics (module docstring)."""
    tr = s.tracks
    ids, start = np.unique(tr.track_id, return_index=True)
    end = np.append(start[1:], len(tr)) - 1
    birth, death = s.position[start], s.position[end]
    last = len(s.frames) - 1
    alive = {}
    for n in ALIVE_AFTER:
        eligible = birth + n <= last
        alive[f"alive_after_{n}"] = float(np.mean(death[eligible] >= birth[eligible] + n)) if eligible.any() else math.nan
    length = death - birth + 1
    worst = np.full(len(ids), np.nan)
    fin = np.isfinite(s.error_px)
    if fin.any():
        seg = np.searchsorted(start, np.nonzero(fin)[0], side="right") - 1
        worst_f = np.full(len(ids), -np.inf)
        np.maximum.at(worst_f, seg, s.error_px[fin])
        worst = np.where(np.isfinite(worst_f), worst_f, np.nan)
    scored = np.isfinite(worst)
    times = [v for k, v in s.time_per_frame_s.items() if k in set(s.frames)]
    return {
        "n_frames": len(s.frames), "n_tracks": int(len(ids)), "n_observations": int(len(tr)),
        "n_scored": int(fin.sum()),
        "n_no_truth": int((np.isnan(s.error_px) & np.append(False, tr.track_id[1:] == tr.track_id[:-1])).sum()),
        "mean_tracks_per_frame": float(len(tr) / max(len(s.frames), 1)),
        **alive,
        "median_track_length": float(np.median(length)) if len(length) else math.nan,
        **_stats(s.error_px),
        "rms_step_px": _stats(s.step_error_px)["rms_px"],
        "n_tracks_scored": int(scored.sum()),
        "frac_tracks_over_1px": float(np.mean(worst[scored] > OFF_PX)) if scored.any() else math.nan,
        "frac_observations_over_1px": float(np.mean(s.error_px[fin] > OFF_PX)) if fin.any() else math.nan,
        "ms_per_frame": float(1e3 * np.median(times[1:] if len(times) > 1 else times)) if times else math.nan,
    }


# --------------------------------------------------------------------------- datasets


def frame_geometry(frame, camera, site0) -> FrameGeometry:
    """The :class:`FrameGeometry` of a dataset frame, its pose expressed in ``site0``.

    Raises
    ------
    InputError
        The frame has neither a ``range`` nor a ``depth`` layer (names what it has and the
        ``output.layers`` setting that writes one), or lacks its pose.
    """
    from lunarsim.render.camera import Pose

    from .evaluate import frame_truth

    layers = frame.layers
    kind = "range" if "range" in layers else "depth" if "depth" in layers else None
    if kind is None:
        raise InputError(f"{frame.dataset.path}: frame {frame.index} has no 'range' layer (layers: "
                         f"{sorted(layers) or 'none'}): track scoring needs the range (or depth) layer; "
                         "generate the dataset with output.layers including 'range'")
    site, pose = frame_truth(frame.record)
    pose0 = Pose.from_pf(site0, pose.pf_from_cam(site), pose.position_pf(site))
    ds, position = frame.dataset, frame.position

    def read() -> NDArray:  # a fresh Frame each time: nothing stays cached
        return np.asarray(ds[position].layers[kind])

    return FrameGeometry(int(frame.index), float(frame.record.get("t_s", math.nan)), camera, pose0, read, kind)


def truth_prediction(g_prev: FrameGeometry, g_cur: FrameGeometry) -> MotionPrediction:
    """A prediction from the true poses and a terrain plane through the median point of the
    previous frame's layer (a stand-in for the on-board navigation state and DEM)."""
    g_prev = g_prev.loaded()
    h, w = g_prev.layer.shape
    v, u = np.mgrid[0:h:16, 0:w:16]
    pts = g_prev.back_project(np.column_stack([u.ravel(), v.ravel()]).astype(float), edge_rel=np.inf)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    plane = np.median(pts, axis=0) if len(pts) else None
    return MotionPrediction(g_cur.camera, g_prev.pose, g_cur.pose, plane_point_site=plane)


def track_dataset(path: str | Path, *, config: TrackerConfig | None = None, tracker: Tracker | None = None,
                  tracks: str | Path | Tracks | None = None, max_frames: int | None = None,
                  predict: bool = False) -> dict[str, Any]:
    """Run a tracker on a dataset (or load external tracks) and score it.

    Parameters
    ----------
    path : path-like
        Dataset directory (read with :func:`lunarsim.datasets.open`).
    config : TrackerConfig, optional
        Baseline parameters (default: :class:`TrackerConfig`).
    tracker : Tracker, optional
        A tracker to run instead of the baseline.
    tracks : path-like or Tracks, optional
        External tracks (``tracks.csv``) to score instead of running a tracker.
    max_frames : int, optional
        Use the first N frames only.
    predict : bool
        Give the tracker a :func:`truth_prediction` each frame.

    Returns
    -------
    dict
        ``tracks`` (Tracks), ``scores`` (TrackScores), ``frames`` (per-frame rows),
        ``summary`` (pooled metrics), ``tracker`` (what produced the tracks), ``dataset``.
    """
    import lunarsim.datasets as lds
    from lunarsim.render.camera import Camera

    from .evaluate import frame_truth

    ds = lds.open(path)
    if len(ds) < 2:
        raise InputError(f"{path}: {len(ds)} frame(s): tracking needs at least 2")
    if max_frames is not None and max_frames < 2:
        raise InputError(f"--max-frames = {max_frames!r}: expected at least 2 frames")
    n = len(ds) if max_frames is None else min(len(ds), max_frames)
    camera = Camera.from_config(ds.scenario.camera)
    site0, _ = frame_truth(ds[0].record)
    geom = [frame_geometry(ds[i], camera, site0) for i in range(n)]
    if isinstance(tracks, str | Path):
        label, tracks = str(tracks), Tracks.read_csv(tracks)
    elif tracks is not None:
        label = "external"
    times: dict[int, float] = {}
    if tracks is None:
        trk = tracker if tracker is not None else KltTracker(config)
        label = "baseline" if tracker is None else type(tracker).__name__
        by_index = {g.frame: g for g in geom}
        pred = (lambda a, b: truth_prediction(by_index[a], by_index[b])) if predict else None
        images = ((g.frame, g.t_s, ds[i].image) for i, g in enumerate(geom))
        tracks, times = run_tracker(trk, images, predictions=pred)
    scores = score_tracks(tracks, geom, time_per_frame_s=times)
    return {"dataset": str(path), "tracker": label, "predict": bool(predict), "tracks": tracks,
            "scores": scores, "frames": frame_table(scores), "summary": summarise_scores(scores),
            "config": (config or TrackerConfig()).model_dump() if label == "baseline" else None}


def write_tracking_results(result: dict[str, Any], out: str | Path, *, write_tracks: bool = True) -> list[Path]:
    """Write ``tracks.csv`` (when ``write_tracks``), ``track_scores.csv`` and ``summary.json``."""
    import json

    from lunarsim.datasets.atomic import write_bytes
    from lunarsim.errors import OutputError

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"-o {out}: cannot create the results directory: {e}") from None
    paths = []
    if write_tracks:
        paths.append(result["tracks"].write_csv(out / "tracks.csv"))
    rows = result["frames"]
    buf = io.StringIO()
    cols = list(rows[0]) if rows else ["frame"]
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()})
    write_bytes(out / "track_scores.csv", buf.getvalue().encode("utf-8"), fsync=False)
    paths.append(out / "track_scores.csv")

    def clean(v):
        return None if isinstance(v, float) and not math.isfinite(v) else v

    doc = {"dataset": result["dataset"], "tracker": result["tracker"], "predict": result["predict"],
           "config": result["config"], "rules": (__doc__ or "").partition("**Scoring**")[2].strip(),
           "summary": {k: clean(v) for k, v in result["summary"].items()}}
    write_bytes(out / "summary.json", (json.dumps(doc, indent=1) + "\n").encode("utf-8"), fsync=False)
    paths.append(out / "summary.json")
    return paths


def summary_table(summary: dict[str, Any]) -> str:
    """A short text table of the pooled metrics."""
    def fmt(v):
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else (
            f"{v:.3f}" if isinstance(v, float) else str(v))

    keys = ["n_frames", "n_tracks", "mean_tracks_per_frame", *[f"alive_after_{n}" for n in ALIVE_AFTER],
            "median_track_length", "rms_px", "median_px", "p95_px", "rms_step_px", "frac_tracks_over_1px",
            "ms_per_frame"]
    return "\n".join(f"  {k:<24s} {fmt(summary.get(k)):>10s}" for k in keys)
