"""Baseline crater detector: a shading template (default) or pairs of shaded and lit objects.

``DetectorConfig.method = "template"`` (default; the "shading-template detection" section
below): a matched filter for the shading of a crater -- d/ds of the Laplacian of Gaussian of
the log image, s the Sun direction -- searched over position and scale, each scale's response
in units of its texture (or of the pixel noise where the texture is weaker); the rim crests
along the Sun axis then refine the radius and move the centre (the filter leans towards the
lit wall); a logistic confidence (P(crater), fitted on realistic renders by
``benchmarks/fit_detector_confidence.py``; its lobe features tell shading from albedo spots,
:func:`confidence_features`) scores each detection, and :func:`operating_point` keeps those
at or above ``min_confidence``. Without a given Sun direction the axis and sign come from the
pairing statistics below.

Oblique views (template method): where :class:`~lunarsim.nav.detections.DetectionMeta` gives
the local vertical in the camera frame (``up_cam``) and the boresight is at least
``rectify_min_off_nadir_deg`` from nadir, the image is first warped to a virtual nadir camera
at the same centre (:mod:`lunarsim.nav.rectify`: a planar ground then images fronto-parallel,
its craters as circles), the template runs there, each circle's centre is corrected for the
relief parallax and the circles are mapped back exactly as conics to image ellipses; rays
towards the horizon beyond ``rectify_max_ray_deg`` are detected on a crop of the original.

``method = "pairs"``: the original baseline, kept selectable. The algorithm of Simard
Bilodeau's thesis (ch. 5; Simard Bilodeau, Clerc, Drai & de Lafontaine, IFAC 2014), itself
after Cheng et al. (2003) and Maass (2011):

1. light direction in the image (given by :class:`~lunarsim.nav.detections.DetectionMeta`, or
   estimated: axis from the double-angle orientation histogram of the image gradient, sign from
   the pairing statistics, since crater shadows lie on the sun side of the interior);
2. preprocessing: percentile contrast normalisation to [0, 1], Gaussian denoising, and for
   the masks a high-pass (minus a wide Gaussian low-pass) against albedo / relief gradients;
3. shaded (I < m - max(k_s s, o)) and illuminated (I > m + max(k_l s, o)) masks, with the local
   mean m and standard deviation s computed per tile and bilinearly interpolated;
4. merged, non-convex objects split with the Euclidean distance transform and a watershed from
   h-maxima markers (the h-maxima hierarchy keeps only maxima of dynamic >= h);
5. each shaded object paired with the illuminated object facing it across the crater along the
   anti-sun direction, with a cost (offset along the sun direction, lateral offset, area
   ratio); pairs chosen one-to-one, greedily by cost;
6. an ellipse fitted (direct least squares) to the boundary pixels of each pair that lie on
   the pair's convex hull (the sun-side rim bounds the shadow, the far rim bounds the lit wall);
7. sub-pixel refinement: along the normals of the ellipse, the maximum of the signed image
   gradient (bright outer flank -> shadow on the sun side, lit wall -> darker flank on the far
   side), then a weighted refit.

Nothing here assumes a shading model: the thresholds are relative to local statistics and the
geometry is that of cast and attached shadows, so DN images from :mod:`lunarsim.render` and
simple synthetic shadings are handled alike. All parameters: :class:`~lunarsim.nav.config.DetectorConfig`.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import ConvexHull, QhullError

from .config import N_CONFIDENCE_FEATURES, DetectorConfig
from .detections import CraterDetections, DetectionMeta
from .ellipse import ellipse_points, fit_ellipses, moments_to_ellipse
from .rectify import Rectification, off_nadir_rad, rectification

log = logging.getLogger(__name__)

_EIGHT = np.ones((3, 3), dtype=bool)


# -- preprocessing ----------------------------------------------------------------------------


def _gray_percentiles(image: np.ndarray, cfg: DetectorConfig) -> tuple[np.ndarray, bool, float, float]:
    """(gray float32 image, all finite, lo, hi): the ``clip_percentiles`` points of an
    (H, W) or (H, W, C) image, sampled every 4th pixel above 2^16 pixels."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., :3].mean(axis=2)
    if img.ndim != 2 or min(img.shape) < 8:
        raise_shape(img.shape)
    img = img.astype(np.float32, copy=False)
    sample = img[::4, ::4] if img.size > 1 << 16 else img
    finite = img.dtype.kind in "iub" or bool(np.isfinite(sample).all())
    lo, hi = np.percentile(sample if finite else sample[np.isfinite(sample)], cfg.clip_percentiles)
    return img, finite, float(lo), float(hi)


def normalise_image(image: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Gray float32 image in [0, 1]: percentile stretch, then Gaussian denoising.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array, any numeric dtype (DN or radiance).
    """
    img, finite, lo, hi = _gray_percentiles(image, cfg)
    scale = 1.0 / (hi - lo) if hi > lo else 1.0
    out = np.subtract(img, np.float32(lo), dtype=np.float32)
    if not finite:
        np.nan_to_num(out, copy=False, nan=0.0)
    out *= np.float32(scale)
    np.clip(out, 0.0, 1.0, out=out)
    if cfg.denoise_sigma_px > 0:
        out = gaussian_blur(out, cfg.denoise_sigma_px)
    return out


def noise_sigma(image: np.ndarray, cfg: DetectorConfig) -> float:
    """Robust sigma of the white noise left after :func:`normalise_image` (same scaling).

    From the median absolute difference of horizontally adjacent raw pixels (sigma = MAD /
    (0.6745 sqrt 2)), scaled like the image and reduced by the Gaussian filter's noise gain
    (1 / (2 sqrt(pi) sigma) in 2-D).
    """
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2)
    img = img.astype(np.float32, copy=False)
    sample = img[::4, ::4] if img.size > 1 << 16 else img
    lo, hi = np.percentile(sample[np.isfinite(sample)], cfg.clip_percentiles)
    rows = img[::2] if img.shape[0] > 256 else img
    diff = np.abs(np.diff(rows, axis=1))
    sig = float(np.median(diff[np.isfinite(diff)])) / (0.6745 * math.sqrt(2.0))
    sig /= max(hi - lo, 1e-30)
    s = cfg.denoise_sigma_px
    gain = 1.0 if s <= 0 else min(1.0, 1.0 / (2.0 * math.sqrt(math.pi) * s))
    return sig * gain


def raise_shape(shape):
    from lunarsim.errors import InputError

    raise InputError(f"image shape = {shape!r}: expected a 2-D gray image (rows, columns) of at least 8 x 8")


def _row_block_sums(a: np.ndarray, block: int) -> np.ndarray:
    """Sums of consecutive blocks of ``block`` rows (the last block may be shorter)."""
    k = a.shape[0] // block
    out = a[:k * block].reshape(k, block, a.shape[1]).sum(axis=1)
    if a.shape[0] > k * block:
        out = np.concatenate([out, a[k * block:].sum(axis=0, keepdims=True)])
    return out


def _gaussian_kernel(sigma: float, truncate: float = 3.0) -> np.ndarray:
    """Normalised 1-D Gaussian weights of radius int(truncate sigma + 0.5), as scipy.ndimage."""
    r = int(truncate * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def gaussian_blur(img: np.ndarray, sigma: float, truncate: float = 3.0) -> np.ndarray:
    """Separable Gaussian filter, ``mode="nearest"``, float32 in and out.

    Same result as ``scipy.ndimage.gaussian_filter(img, sigma, mode="nearest", truncate=...)``
    to float32 rounding, but the pass along the columns is a weighted sum of shifted, contiguous
    rows (scipy's pass along axis 0 walks strided lines and is several times slower), in one
    compiled pass (:func:`lunarsim.nav.kernels.gaussian_columns`).
    """
    img = np.asarray(img, dtype=np.float32)
    w = _gaussian_kernel(sigma, truncate).astype(np.float32)
    r = w.size // 2
    if r == 0:
        return img.copy()
    from .kernels import gaussian_columns

    out = gaussian_columns(img, w)  # = pad[r:r + h] w_r + sum_k w_k (pad[k:k + h] + pad[2r - k:2r - k + h])
    return ndi.correlate1d(out, w, axis=1, mode="nearest", output=out)


def _interp_index(n: int, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear interpolation from sorted ``centres`` to pixels 0..n-1 (clamped at the ends).

    Returns i0, i1 (n,) intp and the weight f (n,) float32 of centre i1 (1 - f of i0).
    """
    x = np.clip(np.arange(n, dtype=np.float64), centres[0], centres[-1])
    i0 = np.clip(np.searchsorted(centres, x, side="right") - 1, 0, centres.size - 1)
    i1 = np.minimum(i0 + 1, centres.size - 1)
    span = np.where(i1 > i0, centres[i1] - centres[i0], 1.0)
    return i0, i1, ((x - centres[i0]) / span).astype(np.float32)


def _interp_matrix(n: int, centres: np.ndarray) -> np.ndarray:
    """(n, len(centres)) float32 linear interpolation weights from tile centres to pixels (clamped)."""
    i0, i1, f = _interp_index(n, centres)
    out = np.zeros((n, centres.size), np.float32)
    rows = np.arange(n)
    np.add.at(out, (rows, i0), 1.0 - f)
    np.add.at(out, (rows, i1), f)
    return out


def tile_statistics(img: np.ndarray, tile_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard deviation per tile, and the tile-centre coordinates.

    Sums over the tiles (float32 partial sums over rows, float64 across tiles) of the image
    and its square; the last row/column of tiles may be smaller.

    Returns
    -------
    mean, std : (Ty, Tx) float64
        Statistics of each tile.
    centres : tuple of (Ty,) and (Tx,) float64
        Row and column of each tile centre [px].
    """
    h, w = img.shape
    ys, xs = np.arange(0, h, tile_px), np.arange(0, w, tile_px)
    img = np.asarray(img, dtype=np.float32)
    r1 = _row_block_sums(img, tile_px)  # (Ty, W) float32: at most tile_px rows summed
    r2 = _row_block_sums(np.square(img), tile_px)
    s1 = np.add.reduceat(r1.astype(np.float64), xs, axis=1)
    s2 = np.add.reduceat(r2.astype(np.float64), xs, axis=1)
    ny = np.diff(np.append(ys, h)).astype(np.float64)
    nx = np.diff(np.append(xs, w)).astype(np.float64)
    cnt = ny[:, None] * nx[None, :]
    mean = s1 / cnt
    std = np.sqrt(np.maximum(s2 / cnt - mean * mean, 0.0))
    return mean, std, (ys + (ny - 1) / 2.0, xs + (nx - 1) / 2.0)


def interpolate_tiles(values: np.ndarray, centres, shape) -> np.ndarray:
    """Bilinear interpolation of per-tile values between tile centres (clamped at the edges).

    Separable: a small matrix product along the columns, then a two-row blend per image row.
    Returns (H, W) float32.
    """
    rows = values.astype(np.float32) @ _interp_matrix(shape[1], centres[1]).T  # (Ty, W)
    i0, _, f = _interp_index(shape[0], centres[0])
    drows = np.zeros_like(rows)
    drows[:-1] = rows[1:] - rows[:-1]
    out = rows[i0]
    step = drows[i0]
    step *= f[:, None]
    out += step
    return out


def background(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian low-pass of standard deviation ``sigma_px`` [px], computed on a decimated grid.

    Same edge rule as ``scipy.ndimage.gaussian_filter(img, sigma_px, mode="nearest",
    truncate=3)``: the image is extended by replicating its edge pixels (as far as the kernel
    reaches). Then block means over f x f pixels (f = sigma / 4, 1..8), a Gaussian of
    sqrt(sigma^2 - (f^2 - 1) / 12 - f^2 / 6) / f blocks on them (the variances of the block
    mean and of the bilinear interpolation make up the rest), bilinear interpolation back to
    the pixels. For sigma = 16 px (f = 4) the result is within ~1.5e-3 of the full-resolution
    filter for a [0, 1] image, at ~1/10 of the cost.

    Returns (H, W) float32.
    """
    img = np.asarray(img, dtype=np.float32)
    f = int(min(8, max(1, sigma_px // 4)))
    if f == 1:
        return gaussian_blur(img, sigma_px)
    s = math.sqrt(max(sigma_px**2 - (f * f - 1) / 12.0 - f * f / 6.0, 0.0)) / f
    r = int(3.0 * s + 0.5) + 1  # coarse kernel radius (+1 for the interpolation), in blocks
    h, w = img.shape
    hb, wb = -(-h // f) + 2 * r, -(-w // f) + 2 * r
    src = np.pad(img, ((r * f, hb * f - h - r * f), (r * f, wb * f - w - r * f)), mode="edge")
    small = src.reshape(hb, f, wb * f).sum(axis=1).reshape(hb, wb, f).sum(axis=2)
    small *= np.float32(1.0 / (f * f))
    if s > 0:
        small = gaussian_blur(small, s)
    # block k of the padded grid is centred on pixel f k + (f - 1) / 2 - r f
    cx = f * np.arange(wb) + 0.5 * (f - 1) - r * f
    cy = f * np.arange(hb) + 0.5 * (f - 1) - r * f
    i0, i1, wx = _interp_index(w, cx)
    rows = small[:, i0]
    rows += wx * (small[:, i1] - rows)
    j0, j1, wy = _interp_index(h, cy)
    out = rows[j0]
    out += wy[:, None] * (rows[j1] - out)
    return out


def threshold_masks(img: np.ndarray, cfg: DetectorConfig, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Shaded and illuminated boolean masks from the adaptive tiled thresholds.

    The image is first high-passed (minus its Gaussian low-pass of ``background_sigma_px``,
    :func:`background`). Per tile: shade threshold m - max(k_s s, o), lit threshold
    m + max(k_l s, o), with o = max(min_offset, noise_k * noise) and ``noise`` the noise sigma
    of ``img`` (:func:`noise_sigma`); both thresholds are bilinearly interpolated between tile
    centres.
    """
    img = np.asarray(img, dtype=np.float32)
    if cfg.background_sigma_px > 0:
        img = img - background(img, cfg.background_sigma_px)
    mean, std, centres = tile_statistics(img, cfg.tile_px)
    floor = max(cfg.min_offset, cfg.noise_k * noise)
    shade = img < interpolate_tiles(mean - np.maximum(cfg.shade_k * std, floor), centres, img.shape)
    lit = img > interpolate_tiles(mean + np.maximum(cfg.lit_k * std, floor), centres, img.shape)
    if cfg.opening_px > 0:
        st = ndi.generate_binary_structure(2, 1)
        shade = ndi.binary_opening(shade, st, iterations=cfg.opening_px)
        lit = ndi.binary_opening(lit, st, iterations=cfg.opening_px)
    return shade, lit


# -- objects ------------------------------------------------------------------------------------


@dataclass
class Objects:
    """Connected objects of one mask after splitting.

    Attributes
    ----------
    labels : (H, W) int32, 0 = background, objects 1..n
    area : (n,) float64 [px]
    centre : (n, 2) float64, (u, v) [px]
    cov : (n, 2, 2) float64, pixel covariance in (u, v) [px^2]
    pixels, pixel_labels : (P,) flat indices and labels of the object pixels (optional)
    """

    labels: np.ndarray
    area: np.ndarray
    centre: np.ndarray
    cov: np.ndarray
    pixels: np.ndarray | None = field(default=None, repr=False)
    """(P,) intp flat indices (raster order) of all object pixels, when known."""
    pixel_labels: np.ndarray | None = field(default=None, repr=False)
    """(P,) int32 label of each of ``pixels``."""

    def __len__(self) -> int:
        return int(self.area.size)

    @property
    def radius(self) -> np.ndarray:
        return np.sqrt(self.area / np.pi)


def _moments(labels: np.ndarray, n: int, idx: np.ndarray | None = None, lab: np.ndarray | None = None):
    """Area, centre (u, v) and covariance of labels 1..n, from the object pixels.

    ``idx`` (flat indices, raster order) and ``lab`` (their labels) may be given to skip the
    scan of the label image.
    """
    if idx is None:
        idx = np.flatnonzero(labels)
        lab = labels.ravel()[idx]
    v, u = np.divmod(idx, labels.shape[1])
    u = u.astype(np.float64)
    v = v.astype(np.float64)
    cnt = np.bincount(lab, minlength=n + 1)[1:].astype(np.float64)
    safe = np.maximum(cnt, 1.0)
    su = np.bincount(lab, u, n + 1)[1:] / safe
    sv = np.bincount(lab, v, n + 1)[1:] / safe
    du, dv = u - su[lab - 1], v - sv[lab - 1]
    cuu = np.bincount(lab, du * du, n + 1)[1:] / safe
    cuv = np.bincount(lab, du * dv, n + 1)[1:] / safe
    cvv = np.bincount(lab, dv * dv, n + 1)[1:] / safe
    cov = np.stack([np.stack([cuu, cuv], -1), np.stack([cuv, cvv], -1)], -2)
    return cnt, np.stack([su, sv], 1), cov


def _boxes(idx: np.ndarray, lab: np.ndarray, width: int, which: np.ndarray) -> np.ndarray:
    """(len(which), 4) int64 bounding boxes (y0, y1, x0, x1), stop exclusive, of labels ``which``."""
    pos = np.full(int(lab.max(initial=0)) + 1, -1, np.int64)
    pos[which] = np.arange(which.size)
    k = pos[lab]
    sel = k >= 0
    k = k[sel]
    v, u = np.divmod(idx[sel], width)
    big = np.iinfo(np.int64).max
    y0, x0 = np.full(which.size, big), np.full(which.size, big)
    y1, x1 = np.full(which.size, -1), np.full(which.size, -1)
    np.minimum.at(y0, k, v)
    np.maximum.at(y1, k, v)
    np.minimum.at(x0, k, u)
    np.maximum.at(x1, k, u)
    return np.stack([y0, y1 + 1, x0, x1 + 1], 1)


def _label_max(values: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """(n,) maximum of ``values`` over each label 1..n (-inf where a label is empty)."""
    sel = labels > 0
    out = np.full(n + 1, -np.inf)
    np.maximum.at(out, labels[sel], values[sel].astype(np.float64))
    return out[1:]


def _shelf_pack(shapes: list[tuple[int, int]], width: int) -> tuple[list[tuple[int, int]], int, int]:
    """Offsets (y, x) placing rectangles on shelves of the given width; returns (offsets, H, W)."""
    order = sorted(range(len(shapes)), key=lambda k: -shapes[k][0])
    offs: list[tuple[int, int]] = [(0, 0)] * len(shapes)
    y = x = shelf = 0
    wmax = max(width, max(w for _, w in shapes))
    for k in order:
        h, w = shapes[k]
        if x + w > wmax:
            y, x, shelf = y + shelf, 0, 0
        offs[k] = (y, x)
        x += w
        shelf = max(shelf, h)
    return offs, y + shelf, wmax


def _h_maxima_markers(dist: np.ndarray, h: np.ndarray | float, min_radius: float) -> tuple[np.ndarray, int]:
    """Markers: one per h-dome of a distance map (maxima of dynamic >= h).

    ``h`` may vary per pixel (one value per object). The caps {dist > reconstruction(dist - h)}
    are labelled as connected sets, so maxima of a discrete EDT that share one dome (equal tops
    separated by a shallow saddle) give one marker; a cap is kept when its height (the dynamic)
    reaches h and its top (inscribed radius) reaches ``min_radius``.
    """
    from skimage.morphology import reconstruction

    h = np.broadcast_to(np.asarray(h, dtype=np.float64), dist.shape)
    rec = reconstruction(dist - h, dist, method="dilation", footprint=_EIGHT)
    res = dist - rec
    caps, n = ndi.label(res > 1e-6, structure=_EIGHT)
    if n == 0:
        return caps, 0
    top = _label_max(res - h, caps, n)
    peak = _label_max(dist, caps, n)
    keep = (top >= -1e-6) & (peak >= min_radius)
    lut = np.zeros(n + 1, np.int32)
    lut[1:][keep] = np.arange(1, int(keep.sum()) + 1)
    return lut[caps], int(keep.sum())


def _split(labels: np.ndarray, n: int, cands: np.ndarray, cfg: DetectorConfig,
           idx: np.ndarray | None = None, lab: np.ndarray | None = None) -> int:
    """Split candidate objects in place with EDT + h-maxima watershed; returns the new n.

    Screening: the distance maps of all candidates, divided by their h, are packed side by
    side (zero gaps keep them apart). Two domes of dynamic >= h separated by a saddle s are
    two components of {dist/h > t}, each reaching t + 1/2, at some level t in (s, s + 1/2],
    so testing the levels t = 0, 1/2, 1, ... finds every object that can have two h-domes.
    Only those get the exact h-maxima (morphological reconstruction) and the watershed.
    """
    from skimage.segmentation import watershed

    if idx is None:
        idx = np.flatnonzero(labels)
        lab = labels.ravel()[idx]
    bb = _boxes(idx, lab, labels.shape[1], cands)
    boxes, dists, hs = [], [], []
    for k, (by0, by1, bx0, bx1) in zip(cands, bb.tolist(), strict=True):
        y0, x0 = max(by0 - 1, 0), max(bx0 - 1, 0)
        y1, x1 = min(by1 + 1, labels.shape[0]), min(bx1 + 1, labels.shape[1])
        d = ndi.distance_transform_edt(labels[y0:y1, x0:x1] == k)
        boxes.append((y0, y1, x0, x1))
        dists.append(d)
        hs.append(max(cfg.watershed_h_px, cfg.watershed_h_rel * float(d.max())))
    if not boxes:
        return n
    shapes = [(d.shape[0] + 1, d.shape[1] + 1) for d in dists]
    offs, hm, wm = _shelf_pack(shapes, max(labels.shape[1], 256))
    norm = np.zeros((hm, wm), np.float32)
    owner = np.zeros((hm, wm), np.int32)
    for c, (d, (oy, ox), h) in enumerate(zip(dists, offs, hs, strict=True)):
        norm[oy:oy + d.shape[0], ox:ox + d.shape[1]] = d / h
        owner[oy:oy + d.shape[0], ox:ox + d.shape[1]] = c + 1
    passed = np.zeros(len(dists) + 1, bool)
    for t in np.arange(0.0, float(norm.max()), 0.5):
        comp, nc = ndi.label(norm > t, structure=_EIGHT)
        if nc < 2:
            continue
        tall = _label_max(norm, comp, nc) >= t + 0.5
        who = _label_max(owner, comp, nc).astype(np.int64)
        passed |= np.bincount(who[tall], minlength=passed.size) >= 2
    for c in np.flatnonzero(passed[1:]):
        k, d, (y0, y1, x0, x1) = cands[c], dists[c], boxes[c]
        markers, nm = _h_maxima_markers(d, hs[c], cfg.watershed_min_radius_px)
        if nm < 2:
            continue
        sub = labels[y0:y1, x0:x1]
        ws = watershed(-d, markers, mask=sub == k)
        for j in range(2, nm + 1):
            n += 1
            sub[ws == j] = n
    return n


def extract_objects(mask: np.ndarray, cfg: DetectorConfig) -> Objects:
    """Label a mask, drop too small / too large objects, split merged non-convex ones.

    After the labelling, everything works on the list of object pixels (a few % of the
    image) and on the bounding boxes of the objects to split, not on the whole image.
    """
    labels, n = ndi.label(mask, structure=_EIGHT)
    labels = labels.astype(np.int32, copy=False)
    if n == 0:
        return Objects(labels, np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2, 2)),
                       np.zeros(0, np.intp), np.zeros(0, np.int32))
    flat = labels.reshape(-1)
    idx = np.flatnonzero(mask)
    lab = flat[idx]
    area = np.bincount(lab, minlength=n + 1)[1:].astype(np.float64)
    keep = (area >= cfg.min_area_px) & (area <= cfg.max_area_fraction * mask.size)
    big = np.flatnonzero(keep & (area >= cfg.split_min_area_px))
    if big.size:
        # objects filling their moment ellipse (area / (4 pi sqrt(det cov)) >= split_max_fill)
        # are convex (a digital disc gives ~1, a square 0.955, two touching discs ~0.93)
        _, _, cov = _moments(labels, n, idx, lab)
        det = np.maximum(cov[big, 0, 0] * cov[big, 1, 1] - cov[big, 0, 1] ** 2, 1e-12)
        big = big[area[big] / (4.0 * np.pi * np.sqrt(det)) < cfg.split_max_fill]
    cands = big + 1
    n_split = _split(labels, n, cands, cfg, idx, lab) if cands.size else n
    if n_split > n:
        lab = flat[idx]
    n = n_split
    # drop, then relabel 1..m
    lut = np.zeros(n + 1, dtype=np.int32)
    keep_all = np.concatenate([keep, np.ones(n - keep.size, dtype=bool)])
    area_all = np.bincount(lab, minlength=n + 1)[1:]
    keep_all &= area_all >= cfg.min_area_px
    lut[1:][keep_all] = np.arange(1, int(keep_all.sum()) + 1, dtype=np.int32)
    lab = lut[lab]
    flat[idx] = lab
    sel = lab > 0
    idx, lab = idx[sel], lab[sel]
    m = int(keep_all.sum())
    area, centre, cov = _moments(labels, m, idx, lab)
    return Objects(labels, area, centre, cov, idx, lab)


# -- light direction ---------------------------------------------------------------------------


def gradient_sun_axis(img: np.ndarray) -> float:
    """Sun axis in the image [rad, modulo pi] from the double-angle gradient histogram.

    The gradient of a shaded surface is strongest along the projected light direction
    (for an isotropic relief E[(d2h/ds2)^2] = 3 E[(d2h/ds dt)^2]); shadow edges add to it.
    Returns the angle from +u towards +v of the dominant gradient axis.
    """
    gu = np.zeros_like(img)
    gv = np.zeros_like(img)
    gu[:, 1:-1] = img[:, 2:] - img[:, :-2]
    gv[1:-1, :] = img[2:, :] - img[:-2, :]
    j = float(np.sum(gu * gu - gv * gv, dtype=np.float64))
    k = float(np.sum(2.0 * gu * gv, dtype=np.float64))
    return 0.5 * math.atan2(k, j)


def axis_difference_deg(a_rad: float, b_rad: float) -> float:
    """Angle between two axes (directions modulo pi) [deg], in [0, 90]."""
    d = abs(math.degrees(a_rad - b_rad)) % 180.0
    return min(d, 180.0 - d)


def pairs_sun_axis(shade: Objects, lit: Objects, cfg: DetectorConfig) -> float:
    """Sun direction [rad] from the orientation histogram of lit -> nearest-shade vectors.

    In a crater the shaded wall lies on the sun side, so the vector from the lit object to
    the nearest shaded one points towards the Sun. Area-weighted histogram of 72 bins, mode.
    """
    if len(shade) == 0 or len(lit) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    d, j = cKDTree(shade.centre).query(lit.centre)
    vec = shade.centre[j] - lit.centre
    r = np.sqrt((lit.area + shade.area[j]) / np.pi)
    ok = d < cfg.pair_search_factor * r
    if not ok.any():
        return 0.0
    ang = np.arctan2(vec[ok, 1], vec[ok, 0])
    hist, edges = np.histogram(ang, bins=72, range=(-np.pi, np.pi), weights=np.sqrt(lit.area[ok]))
    hist = ndi.uniform_filter1d(hist, 5, mode="wrap")
    i = int(np.argmax(hist))
    return float(0.5 * (edges[i] + edges[i + 1]))


# -- pairing ---------------------------------------------------------------------------------------


def pair_objects(shade: Objects, lit: Objects, sun: np.ndarray, cfg: DetectorConfig):
    """One-to-one pairs (shaded i, lit j) with their costs, greedy by increasing cost.

    Parameters
    ----------
    sun : (2,) float, unit vector towards the Sun in the image.

    Returns
    -------
    i, j : (P,) int64 object indices; cost : (P,) float64.
    """
    ns, nl = len(shade), len(lit)
    if ns == 0 or nl == 0:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros(0)
    from scipy.spatial import cKDTree

    from .kernels import greedy_one_to_one

    # a pair lies within R sqrt(along^2 + lateral^2) of each other, R <= sqrt((A_s + max A_l) / pi):
    # k-d tree candidates, then the exact tests on those pairs only
    reach = math.hypot(max(abs(cfg.pair_along_min), abs(cfg.pair_along_max)), cfg.pair_lateral_max)
    r_max = np.sqrt((shade.area + float(np.max(lit.area))) / np.pi) * reach
    lists = cKDTree(lit.centre).query_ball_point(shade.centre, r_max * (1.0 + 1e-9) + 1e-9)
    cnt = np.fromiter((len(x) for x in lists), np.int64, ns)
    i = np.repeat(np.arange(ns), cnt)
    j = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(cnt.sum()))
    As, d = shade.area[i], lit.centre[j] - shade.centre[i]
    R = np.sqrt((As + lit.area[j]) / np.pi)
    along = -(d[:, 0] * sun[0] + d[:, 1] * sun[1]) / R
    lateral = np.abs(d[:, 0] * sun[1] - d[:, 1] * sun[0]) / R
    ok = (along >= cfg.pair_along_min) & (along <= cfg.pair_along_max) & (lateral <= cfg.pair_lateral_max)
    i, j, As, along, lateral = i[ok], j[ok], As[ok], along[ok], lateral[ok]
    cost = (cfg.w_along * np.abs(along - cfg.pair_along_ref) + cfg.w_lateral * lateral
            + cfg.w_area * np.abs(np.log(As / lit.area[j])))
    good = cost <= cfg.max_pair_cost
    i, j, cost = i[good], j[good], cost[good]
    order = np.lexsort((j, i, cost))
    sel = greedy_one_to_one(order.astype(np.int64), i, j, ns, nl)
    return i[sel].astype(np.int64), j[sel].astype(np.int64), cost[sel]


# -- ellipse per pair ----------------------------------------------------------------------------


def _boundary_lists(labels: np.ndarray, n: int, idx: np.ndarray | None = None, lab: np.ndarray | None = None):
    """Per object, the (u, v) float64 of its boundary pixels (4-neighbourhood; pixels on the
    image border count as boundary), in raster order, as a list of arrays.

    ``idx`` / ``lab``: flat indices (raster order) and labels of the object pixels, if known.
    """
    h, w = labels.shape
    flat = labels.reshape(-1)
    if idx is None:
        idx = np.flatnonzero(flat)
        lab = flat[idx]
    v, u = np.divmod(idx, w)
    inner = (v > 0) & (v < h - 1) & (u > 0) & (u < w - 1)
    ii = idx[inner]
    li = lab[inner]
    inner[inner] = (flat[ii - 1] == li) & (flat[ii + 1] == li) & (flat[ii - w] == li) & (flat[ii + w] == li)
    bnd = ~inner
    l_ = lab[bnd]
    order = np.argsort(l_, kind="stable")
    l_ = l_[order]
    pts = np.stack([u[bnd][order], v[bnd][order]], 1).astype(np.float64)
    cuts = np.searchsorted(l_, np.arange(1, n + 2))
    return [pts[cuts[k]:cuts[k + 1]] for k in range(n)]


def _hull_rim_points(pts: np.ndarray, tol: float) -> np.ndarray | None:
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return None
    eq = hull.equations  # n . p + c <= 0 inside
    dist = -(pts @ eq[:, :2].T + eq[:, 2]).min(axis=1)
    return pts[dist <= tol]


def initial_ellipses(shade: Objects, lit: Objects, i: np.ndarray, j: np.ndarray, cfg: DetectorConfig):
    """Ellipse per pair from the rim points on the pair's convex hull (fallback: union moments).

    Returns (M, 5) float64 (u0, v0, a, b, angle).
    """
    m = i.size
    if m == 0:
        return np.zeros((0, 5))
    bs = _boundary_lists(shade.labels, len(shade), shade.pixels, shade.pixel_labels)
    bl = _boundary_lists(lit.labels, len(lit), lit.pixels, lit.pixel_labels)
    ns, nl = shade.area[i], lit.area[j]
    cen = (shade.centre[i] * ns[:, None] + lit.centre[j] * nl[:, None]) / (ns + nl)[:, None]
    rims = []
    for k in range(m):
        pts = np.concatenate([bs[i[k]], bl[j[k]]])
        rim = _hull_rim_points(pts, cfg.hull_tolerance_px) if pts.shape[0] >= 6 else None
        rims.append(rim if rim is not None else np.zeros((0, 2)))
    kmax = max(1, max(r.shape[0] for r in rims))
    uu, vv, ww = np.zeros((m, kmax)), np.zeros((m, kmax)), np.zeros((m, kmax))
    for k, rim in enumerate(rims):
        d = rim - cen[k]
        rim = rim + 0.5 * d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
        uu[k, :rim.shape[0]], vv[k, :rim.shape[0]], ww[k, :rim.shape[0]] = rim[:, 0], rim[:, 1], 1.0
    ww[np.count_nonzero(ww, axis=1) < 6] = 0.0
    ell = fit_ellipses(uu, vv, ww)
    # fallback: moments of the union of the two objects
    du, dl = shade.centre[i] - cen, lit.centre[j] - cen
    cov = (ns[:, None, None] * (shade.cov[i] + du[:, :, None] * du[:, None, :])
           + nl[:, None, None] * (lit.cov[j] + dl[:, :, None] * dl[:, None, :])) / (ns + nl)[:, None, None]
    a, b, ang = moments_to_ellipse(cov)
    r_union = np.sqrt((ns + nl) / np.pi)
    bad = ~_sane(ell, cen, r_union, cfg)
    ell[bad] = np.stack([cen[:, 0], cen[:, 1], a, b, ang], 1)[bad]
    return ell


def _sane(ell: np.ndarray, cen: np.ndarray, r_union: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """(M,) bool: finite, not too elongated, centred near the pair, not far larger than it."""
    u0, v0, a, b = ell[:, 0], ell[:, 1], ell[:, 2], ell[:, 3]
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(ell), axis=1) & (b > 0.5) & (a <= cfg.max_axis_ratio * b)
        ok &= np.hypot(u0 - cen[:, 0], v0 - cen[:, 1]) < np.maximum(a, 1.0)
        ok &= a < 4.0 * r_union + 3.0
    return ok


# -- sub-pixel refinement --------------------------------------------------------------------------


def refine_ellipses(img: np.ndarray, ell: np.ndarray, sun: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Move each ellipse onto the rim edge: signed gradient maxima along the normals, refit.

    On the sun side of the rim the image brightens outwards (shadow -> lit outer flank), on the
    far side it darkens outwards (lit wall -> flank facing away); the derivative of the image
    sampled along the outward normal, times sign(n . s), peaks at the rim crest on both sides.
    The maxima (parabolic sub-sample interpolation) are refitted, weighted by their strength.
    """
    if ell.shape[0] == 0:
        return ell
    t = np.linspace(0.0, 2.0 * np.pi, cfg.refine_samples, endpoint=False)
    steps = np.linspace(-1.0, 1.0, 26)
    mid = 0.5 * (steps[1:] + steps[:-1])
    out = ell.copy()
    for _ in range(cfg.refine_iterations):
        r = np.sqrt(out[:, 2] * out[:, 3])
        pts, nrm = ellipse_points(*out.T, t)  # (M, K, 2)
        half = cfg.refine_search_px + 0.1 * r
        off = half[:, None, None] * steps[None, None, :]  # (M, 1, S)
        q = pts[:, :, None, :] + off[..., None] * nrm[:, :, None, :]  # (M, K, S, 2)
        prof = _sample(img, q[..., 1], q[..., 0]).reshape(q.shape[:3])
        side = np.sign(nrm[..., 0] * sun[0] + nrm[..., 1] * sun[1])  # (M, K)
        g = np.diff(prof, axis=2) * side[..., None]  # outward derivative (per step), signed
        kb = np.clip(np.argmax(g, axis=2), 1, mid.size - 2)[..., None]
        gm = np.take_along_axis(g, kb, 2)[..., 0]
        g0 = np.take_along_axis(g, kb - 1, 2)[..., 0]
        g1 = np.take_along_axis(g, kb + 1, 2)[..., 0]
        den = g0 - 2.0 * gm + g1
        frac = np.where(den < 0, 0.5 * (g0 - g1) / np.where(den < 0, den, -1.0), 0.0)
        dpos = (mid[kb[..., 0]] + np.clip(frac, -0.5, 0.5) * (steps[1] - steps[0])) * half[:, None]
        edge = pts + dpos[..., None] * nrm
        w = np.where(gm > np.maximum(0.25 * gm.max(axis=1, keepdims=True), 1e-6), gm, 0.0)
        w[np.count_nonzero(w, axis=1) < 8] = 0.0
        new = fit_ellipses(edge[..., 0], edge[..., 1], w)
        rn = np.sqrt(new[:, 2] * new[:, 3])
        good = (np.all(np.isfinite(new), axis=1) & (new[:, 3] > 0.5)
                & (new[:, 2] <= cfg.max_axis_ratio * new[:, 3])
                & (np.hypot(new[:, 0] - out[:, 0], new[:, 1] - out[:, 1]) < 0.35 * r + 1.0)
                & (np.abs(rn - r) < 0.35 * r + 1.0))
        out[good] = new[good]
    return out


# -- shading-template detection ------------------------------------------------------------------
#
# A crater is a depression: its sun-facing wall (the far side) brightens and its other wall
# (the sun side) darkens, in proportion to the wall slope along the Sun direction s. For a
# small-slope relief h the shading is I ~ I0 (1 - k dh/ds), so the image of a crater-shaped dip
# with a raised rim -- the negative of a Laplacian of Gaussian, a "Mexican hat" -- is
# d/ds of the Laplacian of a Gaussian. Correlating the (log) image with that kernel is a matched
# filter for craters of radius ~2.7 sigma; its maxima over position and scale (a
# scale-space blob detector, Lindeberg 1998) are the crater candidates. Relief hills give
# negative responses, and the antisymmetric kernel ignores symmetric albedo spots. The kernel
# is applied as finite differences of Gaussian-smoothed images on an octave pyramid (Lowe
# 2004), each scale normalised by its robust (MAD) standard deviation, so the response is a
# significance in units of that scale's texture and noise.


@dataclass
class TemplateCandidates:
    """Scale-space maxima of the shading-template response.

    Attributes (K candidates)
    ----------
    u, v : (K,) float64, centre [px] (sub-pixel, quadratic interpolation)
    radius : (K,) float64, rim radius from the scale, ``template_radius_per_sigma * sigma`` [px]
    strength : (K,) float64, response at the maximum [MAD units of its scale]
    """

    u: np.ndarray
    v: np.ndarray
    radius: np.ndarray
    strength: np.ndarray

    def __len__(self) -> int:
        return int(self.u.size)

    def subset(self, sel) -> TemplateCandidates:
        return TemplateCandidates(self.u[sel], self.v[sel], self.radius[sel], self.strength[sel])


def log_shading(image: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """(H, W) float32 log image ``log(x + log_offset)``, x = (I - lo) / (hi - lo) clipped at 0.

    hi is the upper ``clip_percentiles`` point; lo the lower one (``log_zero = "range"``) or 0
    (``"dark"``, the default: intensities are taken as proportional to radiance, so a frame
    whose contrast is all noise stays flat in the log instead of being stretched over [0, 1]).

    The log turns the albedo (maturity haloes, maria/highland units) and the exposure into
    additive terms the band-pass kernel removes, so the response measures shading.
    """
    img, finite, lo, hi = _gray_percentiles(image, cfg)
    if cfg.log_zero == "dark":  # the radiometric zero is 0 (DN offsets are small)
        lo = min(0.0, lo)
    out = np.subtract(img, np.float32(lo), dtype=np.float32)
    if not finite:
        np.nan_to_num(out, copy=False, nan=0.0)
    out *= np.float32(1.0 / (hi - lo) if hi > lo else 1.0)
    np.clip(out, 0.0, None, out=out)
    out += np.float32(cfg.log_offset)
    return np.log(out, out=out)


def _directional_laplacian(img: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """d/ds of the 5-point Laplacian of ``img`` (central differences, edges replicated).

    float32 images: one compiled pass (:func:`lunarsim.nav.kernels.directional_laplacian`,
    the same float32 operations as the array expression below, which other dtypes use)."""
    if img.dtype == np.float32:
        from .kernels import directional_laplacian

        return directional_laplacian(img, np.float32(0.5 * sun[0]), np.float32(0.5 * sun[1]))
    p = np.pad(img, 2, mode="edge")
    lap = p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4.0 * p[1:-1, 1:-1]
    du = lap[1:-1, 2:] - lap[1:-1, :-2]
    dv = lap[2:, 1:-1] - lap[:-2, 1:-1]
    du *= np.float32(0.5 * sun[0])
    dv *= np.float32(0.5 * sun[1])
    du += dv
    return du


def _mad_scale(r: np.ndarray) -> float:
    s = r[::4, ::4] if r.size > 1 << 18 else r[::2, ::2] if r.size > 1 << 14 else r
    return float(np.median(np.abs(s))) / 0.6745 + 1e-12


def _parabolic(a, b, c):
    den = a - 2.0 * b + c
    return np.clip(np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0), -0.5, 0.5)


def _stack_maxima(stack: np.ndarray, threshold: float):
    """Maxima of (S+2, h, w) over their 3x3x3 neighbourhood, in scales 1..S and pixels
    at least 2 from the edge, above threshold.

    Returns scale index (sub-sample), row, column (sub-pixel) and the value.
    """
    # only pixels >= 2 from the edge (there the replicated border makes spurious maxima), one
    # compiled pass (the same tests as comparing shifted planes: c > threshold, c >= each of
    # the 26 neighbours)
    from .kernels import stack_maxima

    k, v, u = stack_maxima(np.ascontiguousarray(stack, dtype=np.float32), np.float32(threshold))
    val = stack[k, v, u]
    fu = _parabolic(stack[k, v, u - 1], val, stack[k, v, u + 1])
    fv = _parabolic(stack[k, v - 1, u], val, stack[k, v + 1, u])
    fk = _parabolic(stack[k - 1, v, u], val, stack[k + 1, v, u])
    return k + fk, v + fv, u + fu, val.astype(np.float64)


def _template_pyramid(img: np.ndarray, S: int, s_base: float, max_sigma: float):
    """Yield (octave, [S + 2 Gaussian images]) at sigma_k = s_base 2^((k - 1) / S),
    k = 0..S+1 (octave pixels) on an octave pyramid, up to the octave whose sigma_1 exceeds
    ``max_sigma`` (input pixels). The template response of a level is
    :func:`_directional_laplacian` of its image."""
    sig = s_base * 2.0 ** ((np.arange(S + 2) - 1) / S)
    cur, blur, octave = img, 0.0, 0
    while True:
        gauss = []
        for k in range(S + 2):
            if k > 0 or octave == 0:
                inc = math.sqrt(max(sig[k] ** 2 - blur**2, 0.0))
                cur = gaussian_blur(cur, inc) if inc > 0.05 else cur
                blur = sig[k]
            gauss.append(cur)
        yield octave, gauss
        # next octave: the image at scale index S (sigma_0 of the next octave) decimated
        nxt = gauss[S][::2, ::2]
        octave += 1
        if s_base * 2**octave > max_sigma or min(nxt.shape) < 16:
            return
        cur, blur = nxt, sig[0]


@lru_cache(maxsize=16)
def _noise_gains(S: int, s_base: float, octave: int) -> tuple[float, ...]:
    """Standard deviation of each template response to unit white pixel noise, octave 0 or 1
    (deeper octaves: octave 1's halved per octave, the blurred noise shrinking as 1/sigma).
    Measured once on a fixed 256^2 noise image (seed 0: a constant of the filter bank)."""
    noise = np.random.default_rng(0).standard_normal((256, 256)).astype(np.float32)
    for o, gauss in _template_pyramid(noise, S, s_base, 1e9):
        if o == octave:
            resp = [_directional_laplacian(g, np.array([1.0, 0.0])) for g in gauss]
            return tuple(float(np.std(r[8:-8, 8:-8])) for r in resp)
    raise ValueError(f"octave = {octave}: expected 0 or 1")


class _Inline:
    """Executor stand-in that runs each job at submission."""

    def submit(self, fn, *args):
        from concurrent.futures import Future

        f = Future()
        f.set_result(fn(*args))
        return f


def _level_response(g: np.ndarray, sun: np.ndarray, floor: float) -> np.ndarray:
    """Template response of a Gaussian level in units of its robust standard deviation, or of
    ``floor`` (its response to the pixel noise alone) where the texture is weaker than that."""
    r = _directional_laplacian(g, sun)
    r *= np.float32(1.0 / max(_mad_scale(r), floor))
    return r


def template_candidates(img: np.ndarray, sun: np.ndarray, cfg: DetectorConfig, *,
                        sign: float = 1.0, max_radius_px: float | None = None,
                        noise: float | None = None, pool=None) -> TemplateCandidates:
    """Scale-space maxima of the shading-template response of a :func:`log_shading` image.

    Parameters
    ----------
    img : (H, W) float32
    sun : (2,) float, unit vector towards the Sun in the image.
    sign : +1 or -1 (-1: the response of the opposite Sun direction, for the sign test).
    max_radius_px : float, optional
        Largest crater radius searched [px] (default: ``template_max_radius_fraction`` of the
        smaller image side).
    noise : float, optional
        Pixel noise of ``img`` (default :func:`log_noise_sigma`).
    pool : concurrent.futures.Executor, optional
        Runs the per-level work beside the caller's thread (default: all in the caller's).
    """
    S = cfg.template_scales_per_octave
    kr = cfg.template_radius_per_sigma
    s_base = cfg.template_min_radius_px / kr  # sigma of scale index 1 of octave 0
    rmax = max_radius_px if max_radius_px is not None else cfg.template_max_radius_fraction * min(img.shape)
    floor = cfg.template_noise_floor * (log_noise_sigma(img) if noise is None else noise)
    ex = pool if pool is not None else _Inline()
    sun = np.asarray(sun, dtype=np.float64) * sign
    levels = []  # the responses of a level are computed while the next one is blurred
    for octave, gauss in _template_pyramid(img, S, s_base, rmax / kr):
        g = _noise_gains(S, s_base, min(octave, 1))
        lo = [floor * g[k] * 0.5 ** max(octave - 1, 0) for k in range(S + 2)]
        levels.append((octave, [ex.submit(_level_response, x, sun, lo[k]) for k, x in enumerate(gauss)]))
    jobs = [(octave, ex.submit(_stack_maxima, np.stack([f.result() for f in futs]), cfg.template_threshold))
            for octave, futs in levels]
    us, vs, rs, vals = [], [], [], []
    for octave, job in jobs:
        k, v, u, val = job.result()
        f = 2**octave
        us.append(u * f)
        vs.append(v * f)
        rs.append(kr * s_base * 2.0 ** ((k - 1) / S) * f)
        vals.append(val)
    cand = TemplateCandidates(np.concatenate(us), np.concatenate(vs), np.concatenate(rs), np.concatenate(vals))
    return cand.subset(cand.radius <= rmax)


def suppress_overlaps(u, v, r, score, *, centre_frac: float = 0.7, radius_ratio: float = 2.0) -> np.ndarray:
    """Greedy non-maximum suppression of circles (highest score first): a circle is dropped
    when a kept one lies within ``centre_frac`` of the smaller radius and their radii differ by
    less than ``radius_ratio``. Returns the kept indices (by decreasing score)."""
    from scipy.spatial import cKDTree

    n = u.size
    if n == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-score, kind="stable")
    pts = np.stack([u, v], 1)
    tree = cKDTree(pts)
    near = tree.query_ball_point(pts, centre_frac * r)
    alive = np.ones(n, bool)
    keep = []
    for k in order:
        if not alive[k]:
            continue
        keep.append(k)
        for j in near[k]:
            # j within centre_frac r_k of k; the test uses the smaller radius
            if j != k and alive[j]:
                d = math.hypot(u[j] - u[k], v[j] - v[k])
                lo, hi = min(r[j], r[k]), max(r[j], r[k])
                if d < centre_frac * lo and hi < radius_ratio * lo:
                    alive[j] = False
        alive[k] = False
    return np.asarray(keep, np.int64)


@dataclass
class RimProfile:
    """Rim crests measured along the Sun axis on the azimuthally averaged edge profiles.

    Attributes (K candidates)
    ----------
    r_sun, r_anti : (K,) float64, crest radius on the sun side / the anti-sun side [px]
    g_sun, g_anti : (K,) float64, edge strength there (signed outward log-intensity step)
    """

    r_sun: np.ndarray
    r_anti: np.ndarray
    g_sun: np.ndarray
    g_anti: np.ndarray


def _sample(img: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N,) bilinear samples of ``img`` at rows ``v``, columns ``u`` (any shape, flattened), edges
    replicated: ``ndi.map_coordinates(img, [v, u], order=1, mode="nearest")`` (compiled for
    float32 images, :func:`lunarsim.nav.kernels.bilinear`)."""
    v, u = np.ravel(v).astype(np.float64), np.ravel(u).astype(np.float64)
    if img.dtype != np.float32 or img.ndim != 2 or min(img.shape) < 1:
        return ndi.map_coordinates(img, [v, u], order=1, mode="nearest")
    from .kernels import bilinear

    return bilinear(img, v, u)


def rim_profiles(img: np.ndarray, u, v, r, sun: np.ndarray, cfg: DetectorConfig) -> RimProfile:
    """Crest radius on each side of the Sun axis from the signed radial derivative.

    Along rays from the candidate centre at ``rim_rays`` azimuths the outward derivative of
    the (smoothed) image, signed by the side of the Sun axis (on the sun side the image
    brightens across the crest, from the shaded wall to the lit outer flank; on the far side it
    darkens, from the lit wall to the flank facing away), is averaged over the rays of each
    side weighted by |cos| of the angle to the Sun axis (rays across the axis carry no shading
    signal). The maximum between 0.5 and 1.7 r (parabolic interpolation) is the crest.
    """
    m = u.size
    if m == 0:
        z = np.zeros(0)
        return RimProfile(z, z, z, z)
    K, J = cfg.rim_rays, 37
    th = np.linspace(0.0, 2.0 * np.pi, K, endpoint=False)
    th = th[np.abs(np.cos(th)) >= 0.5]  # rays across the axis would get weight 0: not sampled
    K, c = th.size, np.cos(th)
    phi = th + math.atan2(sun[1], sun[0])
    t = np.linspace(0.5, 1.7, J)
    rho = r[:, None] * t[None, :]
    uu = u[:, None, None] + rho[:, None, :] * np.cos(phi)[None, :, None]
    vv = v[:, None, None] + rho[:, None, :] * np.sin(phi)[None, :, None]
    prof = _sample(img, vv, uu).reshape(m, K, J)
    g = np.diff(prof, axis=2)
    w = c  # signed weights: + sun side, - far side
    sun_w, anti_w = np.maximum(w, 0.0), np.maximum(-w, 0.0)
    gs = np.einsum("mkj,k->mj", g, sun_w / sun_w.sum())
    ga = -np.einsum("mkj,k->mj", g, anti_w / anti_w.sum())
    tm, dt = 0.5 * (t[1:] + t[:-1]), t[1] - t[0]

    def peak(G):
        k = np.clip(np.argmax(G, 1), 1, G.shape[1] - 2)
        i = np.arange(m)
        a, b, cc = G[i, k - 1], G[i, k], G[i, k + 1]
        return (tm[k] + _parabolic(a, b, cc) * dt) * r, b

    rs, gsv = peak(gs)
    ra, gav = peak(ga)
    return RimProfile(rs, ra, gsv.astype(np.float64), gav.astype(np.float64))


@dataclass
class Lobes:
    """Mean log intensity of a candidate's two interior halves and of its surroundings.

    Attributes (K candidates)
    ----------
    sun, anti : (K,) float64, interior half on the Sun side / the anti-sun side (0.25-0.65 r,
        within 60 deg of the Sun axis)
    ring : (K,) float64, the annulus 1.6-2.0 r around the candidate (all azimuths)
    """

    sun: np.ndarray
    anti: np.ndarray
    ring: np.ndarray

    @property
    def odd(self) -> np.ndarray:
        """(anti - sun) / 2: the shading part (a dip's Sun-side wall is dark, its far wall lit)."""
        return 0.5 * (self.anti - self.sun)

    @property
    def even(self) -> np.ndarray:
        """(anti + sun) / 2 - ring: the part symmetric about the centre (albedo: a bright halo
        or ray, a dark patch; or a cast shadow larger than the lit wall)."""
        return 0.5 * (self.anti + self.sun) - self.ring


def lobe_means(img: np.ndarray, u, v, r, sun: np.ndarray) -> Lobes:
    """:class:`Lobes` of circles (u, v, r) [px] on a (smoothed) :func:`log_shading` image."""
    m = np.size(u)
    if m == 0:
        z = np.zeros(0)
        return Lobes(z, z, z)
    u, v, r = (np.asarray(x, dtype=np.float64) for x in (u, v, r))
    th = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    c, phi = np.cos(th), th + math.atan2(sun[1], sun[0])

    def mean(t, sel):
        rho = r[:, None] * np.asarray(t)[None, :]
        uu = u[:, None, None] + rho[:, None, :] * np.cos(phi[sel])[None, :, None]
        vv = v[:, None, None] + rho[:, None, :] * np.sin(phi[sel])[None, :, None]
        return _sample(img, vv, uu).reshape(m, -1).mean(axis=1).astype(np.float64)

    inner = (0.25, 0.45, 0.65)
    return Lobes(mean(inner, c >= 0.5), mean(inner, c <= -0.5), mean((1.6, 2.0), np.ones(th.size, bool)))


CONFIDENCE_FEATURES = ("log_strength", "edge_sun", "edge_anti", "edge_balance", "radius_agreement",
                       "log_radius", "shift", "lobe_odd", "lobe_bright", "lobe_dark", "lobe_symmetry")
assert len(CONFIDENCE_FEATURES) == N_CONFIDENCE_FEATURES  # one definition: the config's count


def confidence_features(cand: TemplateCandidates, rim: RimProfile, lobes: Lobes, noise: float,
                        cfg: DetectorConfig) -> np.ndarray:
    """(K, F) float64 features of :data:`CONFIDENCE_FEATURES` for the confidence model.

    log_strength: log of the template response [MAD units]; edge_sun, edge_anti: crest edge
    strengths over the image noise (log-compressed: log1p(max(g, 0) / noise)); edge_balance:
    min / max of the two (a crater has both crests, a relief dip or an albedo edge rarely
    does); radius_agreement: -|log(crest radius / template radius)| (a crater's crests lie
    where its scale says); log_radius: log of the radius [px]; shift: |crest offset along the
    Sun axis| / radius.

    The lobe features (:func:`lobe_means` at the detected circle) separate shading from
    albedo. The matched filter is antisymmetric along the Sun axis, so a symmetric bright spot
    gives no response at its own centre, but a strong one beside it, where the spot takes the
    place of a lit far wall with nothing dark facing it: on orbit frames (50 km, 113 m pixels)
    most false candidates sit on the bright haloes and rays of small young craters.
    lobe_odd: log1p(max(odd, 0) / noise), the shading contrast; lobe_bright, lobe_dark:
    log1p(max(+-even, 0) / noise), the symmetric brightening / darkening of the interior
    against its surroundings; lobe_symmetry: min(|even| / |odd|, 5) (a dip's interior is
    mostly odd).
    """
    gs, ga = np.maximum(rim.g_sun, 0.0), np.maximum(rim.g_anti, 0.0)
    n = max(noise, 1e-6)
    r_edge = cfg.rim_edge_scale * 0.5 * (rim.r_sun + rim.r_anti)
    odd, even = lobes.odd, lobes.even
    f = np.stack([
        np.log(np.maximum(cand.strength, 1e-6)),
        np.log1p(gs / n), np.log1p(ga / n),
        np.minimum(gs, ga) / np.maximum(np.maximum(gs, ga), 1e-9),
        -np.abs(np.log(np.maximum(r_edge, 1e-6) / cand.radius)),
        np.log(cand.radius),
        np.abs(0.5 * (rim.r_sun - rim.r_anti)) / cand.radius,
        np.log1p(np.maximum(odd, 0.0) / n),
        np.log1p(np.maximum(even, 0.0) / n), np.log1p(np.maximum(-even, 0.0) / n),
        np.minimum(np.abs(even) / np.maximum(np.abs(odd), 1e-3), 5.0),
    ], 1)  # fmt: skip
    return f


def confidence_from_features(f: np.ndarray, weights) -> np.ndarray:
    """Logistic model: 1 / (1 + exp(-(w0 + w . f))), in (0, 1)."""
    w = np.asarray(weights, dtype=np.float64)
    z = w[0] + f @ w[1:]
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0)))


def log_noise_sigma(img: np.ndarray) -> float:
    """Robust sigma of the pixel noise of a :func:`log_shading` image (MAD of horizontal
    differences of adjacent pixels / (0.6745 sqrt 2))."""
    rows = img[::2] if img.shape[0] > 256 else img
    return float(np.median(np.abs(np.diff(rows, axis=1)))) / (0.6745 * math.sqrt(2.0))


def detect_template(image: np.ndarray, sun: np.ndarray | None, cfg: DetectorConfig, *, pool=None,
                    sun_elevation_rad: float | None = None, noise: float | None = None):
    """The shading-template detector. Returns (ellipses (M, 5), confidence (M,), sun, info).

    ``sun``: (2,) unit vector towards the Sun in the image, or None (estimated here: gradient
    axis, sign from the template responses; :class:`BaselineDetector` uses the pairing
    statistics instead). ``pool``: optional executor for a second thread.
    ``sun_elevation_rad``: Sun elevation at the ground, if known (the centre correction
    :func:`centre_bias_per_radius`). ``noise``: the pixel noise of the log image, default
    :func:`log_noise_sigma` of it (a resampled image passes that of its original: the
    interpolation correlates the noise and lowers its per-pixel sigma).
    """
    img = log_shading(image, cfg)
    if noise is None:
        noise = log_noise_sigma(img)
    estimated = sun is None
    if estimated:
        th = gradient_sun_axis(gaussian_blur(img, 1.0))
        axis = np.array([math.cos(th), math.sin(th)])
        pos = template_candidates(img, axis, cfg, noise=noise, pool=pool)
        neg = template_candidates(img, axis, cfg, sign=-1.0, noise=noise, pool=pool)
        # craters (dips) respond positively to the right Sun direction, hills to the wrong one
        if np.sum(np.sort(neg.strength)[-50:]) > np.sum(np.sort(pos.strength)[-50:]):
            axis, cand = -axis, neg
        else:
            cand = pos
        sun = axis
    else:
        sun = np.asarray(sun, dtype=np.float64)
        cand = template_candidates(img, sun, cfg, noise=noise, pool=pool)
    keep = suppress_overlaps(cand.u, cand.v, cand.radius, cand.strength)
    cand = cand.subset(keep)
    smooth = gaussian_blur(img, cfg.rim_smooth_px) if cfg.rim_smooth_px > 0 else img
    if pool is not None and len(cand) > 64:  # half the crest profiles in the second thread
        h = len(cand) // 2
        first = pool.submit(rim_profiles, smooth, cand.u[:h], cand.v[:h], cand.radius[:h], sun, cfg)
        rest = rim_profiles(smooth, cand.u[h:], cand.v[h:], cand.radius[h:], sun, cfg)
        a = first.result()
        rim = RimProfile(*(np.concatenate([x, y]) for x, y in zip(
            (a.r_sun, a.r_anti, a.g_sun, a.g_anti), (rest.r_sun, rest.r_anti, rest.g_sun, rest.g_anti), strict=True)))
    else:
        rim = rim_profiles(smooth, cand.u, cand.v, cand.radius, sun, cfg)
    # radius: geometric blend of the scale and the crest estimates; centre: half the crest
    # offset along the Sun axis (the template's centre leans towards the brighter wall)
    r_edge = cfg.rim_edge_scale * 0.5 * (rim.r_sun + rim.r_anti)
    ok = np.isfinite(r_edge) & (r_edge > 0)
    w = cfg.rim_radius_weight * ok
    radius = np.exp((1.0 - w) * np.log(cand.radius) + w * np.log(np.where(ok, r_edge, 1.0)))
    shift = np.where(ok, cfg.centre_shift_gain * 0.5 * (rim.r_sun - rim.r_anti), 0.0)
    shift = np.clip(shift, -0.35 * cand.radius, 0.35 * cand.radius)
    u, v = cand.u + shift * sun[0], cand.v + shift * sun[1]
    ell = np.stack([u, v, radius, radius, np.zeros_like(radius)], 1)
    feats = confidence_features(cand, rim, lobe_means(smooth, u, v, radius, sun), noise, cfg)
    conf = confidence_from_features(feats, cfg.confidence_weights)
    b = centre_bias_per_radius(sun_elevation_rad, cfg)
    if b != 0.0:  # after the features: the confidence is that of the centre its weights were fitted at
        ell[:, 0] += b * radius * sun[0]
        ell[:, 1] += b * radius * sun[1]
    return ell, conf, sun, {"candidates": len(keep), "estimated": estimated, "features": feats}


def centre_bias_per_radius(sun_elevation_rad: float | None, cfg: DetectorConfig) -> float:
    """The centre correction towards the Sun / radius at a Sun elevation
    (``cfg.centre_bias_per_radius``, linear between its nodes); 0 when the elevation is unknown."""
    t = cfg.centre_bias_per_radius
    if sun_elevation_rad is None or not t or not math.isfinite(sun_elevation_rad):
        return 0.0
    el, b = zip(*t, strict=True)
    return float(np.interp(math.degrees(sun_elevation_rad), el, b))


# -- the detector -------------------------------------------------------------------------------------


@dataclass
class DetectionDiagnostics:
    """Intermediate results of one run (for plots, tuning and tests)."""

    sun_dir_px: np.ndarray
    sun_estimated: bool
    n_shade: int
    n_lit: int
    n_pairs: int
    time_s: float
    shade: Objects | None = field(default=None, repr=False)
    lit: Objects | None = field(default=None, repr=False)
    rectification: Rectification | None = field(default=None, repr=False)


class BaselineDetector:
    """The baseline shaded/lit pairing detector; ``detect(image, meta) -> CraterDetections``.

    Parameters
    ----------
    config : DetectorConfig, optional
        Detector parameters (``nav.detector`` of the scenario).
    """

    def __init__(self, config: DetectorConfig | None = None):
        self.config = config if config is not None else DetectorConfig()
        self.last: DetectionDiagnostics | None = None
        self._executor = None

    def detect(self, image: np.ndarray, meta: DetectionMeta | None = None) -> CraterDetections:
        """Detect craters in one image.

        Parameters
        ----------
        image : (H, W) array, DN or radiance (any numeric dtype).
        meta : DetectionMeta, optional
            ``sun_dir_px`` is used when given; otherwise the light direction is estimated.

        Returns
        -------
        CraterDetections
            Rim ellipses with a confidence in (0, 1] (exp(-pair cost)).
        """
        t0 = time.perf_counter()
        cfg = self.config
        if cfg.method == "template":
            return self._detect_template(image, meta, t0)
        img = normalise_image(image, cfg)
        shade_m, lit_m = threshold_masks(img, cfg, noise_sigma(image, cfg))
        if cfg.threads > 1:
            shade_f = self._pool().submit(extract_objects, shade_m, cfg)
            lit = extract_objects(lit_m, cfg)
            shade = shade_f.result()
        else:
            shade, lit = extract_objects(shade_m, cfg), extract_objects(lit_m, cfg)
        given = meta is not None and meta.sun_dir_px is not None
        if given:
            sun = np.asarray(meta.sun_dir_px, dtype=np.float64)
            i, j, cost = pair_objects(shade, lit, sun, cfg)
        else:
            sun, (i, j, cost) = self._estimate_sun(img, shade, lit)
        ell = initial_ellipses(shade, lit, i, j, cfg)
        ell = refine_ellipses(img, ell, sun, cfg)
        dets = self._finish(ell, cost)
        self.last = DetectionDiagnostics(sun, not given, len(shade), len(lit), int(i.size),
                                         time.perf_counter() - t0, shade, lit)
        log.debug("detect: %d shaded, %d lit, %d pairs, %d detections, %.1f ms", len(shade), len(lit),
                  i.size, len(dets), 1e3 * self.last.time_s)
        return dets

    def _detect_template(self, image, meta, t0) -> CraterDetections:
        cfg = self.config
        given = meta is not None and meta.sun_dir_px is not None
        rect = self._rectification(np.shape(image), meta)
        if rect is not None:
            h, w = np.shape(image)[:2]
            original, image = image, rect.warp(image)
        if given:
            sun = np.asarray(meta.sun_dir_px, dtype=np.float64)
            if rect is not None:  # the image of the same direction at the principal point
                sun = rect.direction(meta.cx, meta.cy, sun)
        else:  # the pairing statistics give the sign (the crater illusion fools the template)
            img = normalise_image(image, cfg)
            shade_m, lit_m = threshold_masks(img, cfg, noise_sigma(image, cfg))
            sun = self._estimate_sun(img, extract_objects(shade_m, cfg), extract_objects(lit_m, cfg))[0]
        noise = None if rect is None else log_noise_sigma(log_shading(original, cfg))
        ell, conf, sun, info = detect_template(image, sun, cfg, pool=self._pool() if cfg.threads > 1 else None,
                                               sun_elevation_rad=None if meta is None else meta.sun_elevation_rad,
                                               noise=noise)
        if rect is not None:
            if cfg.rectify_parallax_per_tan:
                t, ru, rv = rect.tan_from_nadir(ell[:, 0], ell[:, 1])
                shift = cfg.rectify_parallax_per_tan * ell[:, 2] * t
                ell[:, 0] += shift * ru
                ell[:, 1] += shift * rv
            ell = rect.ellipses_back(ell)
            with np.errstate(invalid="ignore"):
                inside = (ell[:, 0] >= -0.5) & (ell[:, 0] <= w - 0.5) & (ell[:, 1] >= -0.5) & (ell[:, 1] <= h - 0.5)
            inside &= rect.covered(np.nan_to_num(ell[:, 0]), np.nan_to_num(ell[:, 1]))
            ell[~inside] = np.nan
            if not given:  # the estimate, back at the principal point of the original
                back = Rectification(np.linalg.inv(rect.G), (h, w), rect.off_nadir_rad)
                sun = back.direction(*rect.map_points(meta.cx, meta.cy), sun)
            else:
                sun = np.asarray(meta.sun_dir_px, dtype=np.float64)
            ell, conf = self._beyond_rectification(original, rect, sun, meta, ell, conf)
            d = 2.0 * np.sqrt(ell[:, 2] * ell[:, 3])
        else:
            d = 2.0 * ell[:, 2]
        ok = np.all(np.isfinite(ell), axis=1) & (d >= cfg.min_diameter_px)
        if cfg.max_diameter_px is not None:
            ok &= d <= cfg.max_diameter_px
        ell, conf = ell[ok], conf[ok]
        keep = np.flatnonzero(_suppress_duplicates(ell, conf))
        keep = keep[operating_point(conf[keep], cfg)]
        dets = CraterDetections.from_arrays(*ell[keep].T, confidence=conf[keep])
        self.last = DetectionDiagnostics(sun, not given, 0, 0, info["candidates"], time.perf_counter() - t0,
                                         rectification=rect)
        log.debug("detect (template): %d candidates, %d detections, %.1f ms", info["candidates"], len(dets),
                  1e3 * self.last.time_s)
        return dets

    def _beyond_rectification(self, image, rect, sun, meta, ell, conf):
        """Append to the rectified detections (``ell``, ``conf``) those of the original image
        whose centres lie beyond the rectified rays (towards the horizon), detected on the
        crop of the original that holds them (grown by ``max_diameter_px`` or 64 px)."""
        cfg = self.config
        margin = int(cfg.max_diameter_px) if cfg.max_diameter_px is not None else 64
        box = rect.uncovered_box(np.shape(image)[:2], margin)
        if box is None:
            return ell, conf
        r0, r1, c0, c1 = box
        if min(r1 - r0, c1 - c0) < 16:
            return ell, conf
        e2, c2, _, _ = detect_template(np.asarray(image)[r0:r1, c0:c1], sun, cfg,
                                       pool=self._pool() if cfg.threads > 1 else None,
                                       sun_elevation_rad=meta.sun_elevation_rad)
        e2[:, 0] += c0
        e2[:, 1] += r0
        keep = ~rect.covered(e2[:, 0], e2[:, 1])
        return np.concatenate([ell, e2[keep]]), np.concatenate([conf, c2[keep]])

    def _rectification(self, shape, meta):
        """The nadir rectification of this image (:mod:`lunarsim.nav.rectify`), or None where
        it does not apply (no ``up_cam`` or intrinsics, or closer to nadir than
        ``rectify_min_off_nadir_deg``)."""
        cfg = self.config
        if (cfg.rectify_min_off_nadir_deg is None or meta is None or meta.up_cam is None
                or None in (meta.fx, meta.fy, meta.cx, meta.cy) or len(shape) not in (2, 3) or min(shape[:2]) < 8):
            return None  # (a bad image shape is reported by the detector itself)
        if math.degrees(off_nadir_rad(meta.up_cam)) < cfg.rectify_min_off_nadir_deg:
            return None
        return rectification(meta.up_cam, meta.fx, meta.fy, meta.cx, meta.cy, shape[:2],
                             max_ray_deg=cfg.rectify_max_ray_deg, max_area_ratio=cfg.rectify_max_area_ratio)

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lunarsim-detect")
        return self._executor

    def _estimate_sun(self, img, shade, lit):
        cfg = self.config
        if cfg.sun_axis_from == "pairs":
            th = pairs_sun_axis(shade, lit, cfg)
        else:
            th = gradient_sun_axis(img)
            th_pairs = pairs_sun_axis(shade, lit, cfg)
            if axis_difference_deg(th, th_pairs) > cfg.sun_axis_max_disagreement_deg:
                th = th_pairs  # the gradient axis of an oblique view leans to the foreshortened axis
        best = None
        for sgn in (1.0, -1.0):
            sun = sgn * np.array([math.cos(th), math.sin(th)])
            res = pair_objects(shade, lit, sun, cfg)
            score = float(np.sum(cfg.max_pair_cost - res[2]))
            if best is None or score > best[0]:
                best = (score, sun, res)
        return best[1], best[2]

    def _finish(self, ell: np.ndarray, cost: np.ndarray) -> CraterDetections:
        cfg = self.config
        ok = np.all(np.isfinite(ell), axis=1)
        ell, cost = ell[ok], cost[ok]
        d = 2.0 * np.sqrt(ell[:, 2] * ell[:, 3])
        ok = (d >= cfg.min_diameter_px) & (ell[:, 2] <= cfg.max_axis_ratio * ell[:, 3])
        if cfg.max_diameter_px is not None:
            ok &= d <= cfg.max_diameter_px
        ell, cost = ell[ok], cost[ok]
        conf = np.exp(-cost)
        keep = _suppress_duplicates(ell, conf)
        ell, conf = ell[keep], conf[keep]
        return CraterDetections.from_arrays(*ell.T, confidence=conf)


def operating_point(confidence: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """(M,) bool: the detections of one frame (after duplicate suppression) that the detector
    returns, from their confidences: ``confidence >= cfg.min_confidence``, and with
    ``keep_rule = "expected_f1"`` the k most confident of those, k maximising
    2 sum_{i<=k} p_i / (k + sum_i p_i) (p sorted decreasing; the numerator is the expected
    number of craters among the k kept, the denominator estimates kept + craters present)."""
    conf = np.asarray(confidence, dtype=np.float64)
    keep = conf >= cfg.min_confidence
    if cfg.keep_rule == "expected_f1" and keep.any():
        p = np.sort(conf[keep])[::-1]
        f1 = 2.0 * np.cumsum(p) / (np.arange(1, p.size + 1) + p.sum())
        keep &= conf >= p[int(np.argmax(f1))]
    return keep


def _suppress_duplicates(ell: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """Keep the more confident of two ellipses passing the strict match test with each other."""
    from scipy.spatial import cKDTree

    m = ell.shape[0]
    if m < 2:
        return np.ones(m, bool)
    r = np.sqrt(ell[:, 2] * ell[:, 3])
    pts = ell[:, :2]
    # a duplicate lies within sqrt(0.5) r_min <= sqrt(0.5) r_k of ellipse k
    near = cKDTree(pts).query_ball_point(pts, math.sqrt(0.5) * r)
    order = np.lexsort((np.arange(m), -conf))
    keep = np.ones(m, bool)
    for k in order:
        if not keep[k]:
            continue
        for j in near[k]:
            if j != k and keep[j]:
                rmin = min(r[j], r[k])
                d2 = (pts[j, 0] - pts[k, 0]) ** 2 + (pts[j, 1] - pts[k, 1]) ** 2
                if d2 / rmin**2 < 0.5 and abs(r[j] - r[k]) / rmin < 0.25:
                    keep[j] = False
    return keep


def detect(image: np.ndarray, meta: DetectionMeta | None = None, *, config: DetectorConfig | None = None) -> CraterDetections:
    """Run the :class:`BaselineDetector` once."""
    return BaselineDetector(config).detect(image, meta)
