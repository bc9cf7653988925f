"""Per-frame crater labels: exact image conics of catalog rim ellipses, visibility, lighting.

The labelled ellipse is the crater's current rim crest, the one the image shows: the catalog's
rim ellipse scaled by ``crest_diameter_m / diameter_m`` (topographic diffusion moves the crest
of a degraded crater outward, up to ~1.8 D); ``catalog_diameter_px`` keeps the projected
fresh (catalog) diameter.

Geometry
--------
A catalog crater's rim is the ellipse (semi-axes ``a_m >= b_m``, major axis at ``angle_rad``
from local east towards local north) in the plane through ``center_pf`` perpendicular to the
local up (radial) direction. With plane coordinates ``(x, y)`` along the major/minor axes,
``Q = diag(1/a^2, 1/b^2, -1)`` and the plane-to-image homography of the pinhole camera
``H = K [R e1 | R e2 | R (c - o)]`` (``R = cam_from_site``, ``o`` the camera centre), the rim's
image is the conic ``C = H^-T Q H^-1``: ``[u v 1] C [u v 1]^T = 0``.

* ``c00 .. c22`` are that **exact conic of the undistorted (pinhole) image**, normalised so
  that its upper-left 2x2 block is positive definite (inside < 0) and ``det(C) = -1``.
* ``u_px, v_px, a_px, b_px, angle_rad`` describe the ellipse **as it appears in the rendered
  (distorted) image**: without lens distortion they are read from the exact conic; with
  distortion the rim is no longer a conic, and they are the least-squares (algebraic) ellipse
  through :data:`~lunarsim.render.tolerances.RIM_SAMPLES` rim points projected with
  :meth:`Camera.project`. ``angle_rad`` is measured from +u towards +v, in [0, pi).
* ``u_center_px, v_center_px`` project the 3-D centre (differs from the ellipse centre under
  perspective); ``diameter_px = 2 sqrt(a_px b_px)``.

Illumination and visibility (need the frame's :class:`~lunarsim.render.groundtruth.GroundTruth`)
* ``rim_visible_fraction``: rim sample points that project into the image and are not hidden:
  the range layer at their pixel is no shorter than their own range minus a tolerance
  (:data:`~lunarsim.render.tolerances.RIM_OCCLUSION_DIAMETER_FRACTION` of the diameter plus
  :data:`~lunarsim.render.tolerances.RIM_OCCLUSION_PX` pixel footprints), or the pixel sees no
  terrain. Points outside the image count as not visible.
* ``shadow_fraction``: among terrain pixels whose centre lies inside the exact conic (tested in
  undistorted coordinates), the fraction not lit (shadow ray to the Sun centre blocked or
  cos i <= 0). NaN when no pixel centre falls inside.
* ``incidence_deg``: angle between the local up at the crater centre and the Sun.
* ``depth_to_diameter``: the catalog's *current* depth over rim diameter, ``depth_m /
  diameter_m`` (``depth_m`` is the degraded rim-crest-to-floor depth after topographic
  diffusion k t, not the fresh one). NaN when the catalog has no depth.
* ``visible``: ellipse centre on the image, ``rim_visible_fraction >= 0.5``, not fully
  shadowed (``shadow_fraction < 1``), ``diameter_px >= min_diameter_px`` and recognisable:
  by default the catalog's ``visible`` (the terrain's threshold: d/D >= 0.05, or half the fresh
  d/D for the shallow large complex craters, and not obliterated by a younger crater), or
  ``depth_to_diameter >= min_depth_to_diameter`` when a floor is given (a NaN depth passes).

Why a depth-to-diameter floor
-----------------------------
A crater is seen in an optical image through the shading of its walls and the shadow its
up-sun wall casts, both set by the wall slope. For a bowl (paraboloid) of depth d and rim
diameter D the steepest slope, at the rim, is ``atan(4 d / D)``: fresh simple craters
(d/D ~ 0.2, Pike 1977; 0.11-0.17 for small fresh craters, Stopar et al. 2017) have 25-40 deg
walls, but topographic diffusion degrades old craters to d/D of a few hundredths
(Soderblom 1970; Fassett & Thomson 2014). The relative brightness change of a Lambert-like
wall tilted by s towards or away from a Sun at elevation e is ``sin(e +- s) / sin(e) - 1``:

=====  =============  =============  =============
d/D    steepest wall  30 deg sun     60 deg sun
=====  =============  =============  =============
0.02   4.6 deg        +14 % / -14 %  +4 % / -5 %
0.05   11.3 deg       +32 % / -36 %  +9 % / -13 %
0.10   21.8 deg       +57 % / -71 %  +14 % / -29 %
=====  =============  =============  =============

The background relief shades too: the mare preset has a 2.0 deg median slope at 17 m
(Rosenburg et al. 2011), i.e. a Gaussian slope field whose 99.9th percentile is ~10 deg,
and the albedo varies by several per cent. A crater whose walls are no steeper than the
relief around it is not recognisable as a crater in the image; at d/D = 0.05 the steepest
wall (11.3 deg) exceeds the 99.9th percentile of the mare background slopes, at 0.02
(4.6 deg) it is below the background's 90th percentile (4.9 deg) and casts no shadow unless the
Sun is below 5 deg. Such craters are "don't care" in scoring rather than misses.
``render.label_min_depth_to_diameter`` (default: the catalog's own visibility, the same
0.05 floor for simple craters) sets the floor explicitly; lower it for low-sun or low-relief
work, raise it for rough highlands (median slope 7.5 deg), or set 0 to disable the test.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lunarsim.errors import InputError, OutputError
from lunarsim.frames import SiteFrame, enu_axes_pf

from . import tolerances as tol
from .camera import Camera, Pose
from .sun import Sun

#: Column names of the label table, in order (common.md).
LABEL_COLUMNS = (
    "crater_id", "u_px", "v_px", "a_px", "b_px", "angle_rad", "u_center_px", "v_center_px",
    "diameter_px", "rim_visible_fraction", "shadow_fraction", "incidence_deg", "range_m",
    "visible", "c00", "c01", "c02", "c11", "c12", "c22", "depth_to_diameter", "catalog_diameter_px",
)  # fmt: skip

#: (point, crater) pairs tested per chunk by CraterGeometry.id_at.
_PAIR_CHUNK = 1 << 18

#: The depth/diameter floor of ``visible`` when the catalog does not say (module docstring).
DEFAULT_MIN_DEPTH_TO_DIAMETER = 0.05

#: Craters smaller than this in the image are left out of the table altogether [px].
LIST_MIN_DIAMETER_PX = 1.0


# --------------------------------------------------------------------------- crater geometry


@dataclass(frozen=True)
class CraterGeometry:
    """Catalog rim ellipses expressed in one site frame (float64).

    Attributes (K craters)
    ----------------------
    ids : (K,) int64
    center_site, e1_site, e2_site, up_site : (K, 3) float64
        Rim-plane centre [m]; unit major axis, minor axis and local up.
    a_m, b_m : (K,) float64
        Semi-axes [m] of the rim crest the terrain shows (the catalog's ``a_m``, ``b_m``
        scaled by ``crest_diameter_m / diameter_m``: a degraded crater's crest lies outside
        its fresh rim).
    depth_to_diameter : (K,) float64 or None
        Current (degraded) depth over rim diameter, from the catalog's depth_m / diameter_m.
    recognisable : (K,) bool or None
        The catalog's ``visible``: the terrain's own judgement that the crater is still a
        crater (d/D at least its visibility threshold, not obliterated); None: unknown.
    """

    ids: NDArray[np.int64]
    center_site: NDArray[np.float64]
    e1_site: NDArray[np.float64]
    e2_site: NDArray[np.float64]
    up_site: NDArray[np.float64]
    a_m: NDArray[np.float64]
    b_m: NDArray[np.float64]
    depth_to_diameter: NDArray[np.float64] | None = None
    """(K,) current depth_m / diameter_m of the catalog (None or NaN: unknown)."""
    recognisable: NDArray[np.bool_] | None = None
    crest_scale: NDArray[np.float64] | None = None
    """(K,) crest diameter / fresh (catalog) diameter; None: 1."""

    @classmethod
    def from_catalog(cls, catalog: Any, site: SiteFrame) -> CraterGeometry:
        """From a :class:`lunarsim.terrain.CraterCatalog` (columns id, center_pf, a_m, b_m,
        angle_rad and, when present, depth_m and diameter_m; duck-typed)."""
        try:
            ids = np.asarray(catalog.id, dtype=np.int64).reshape(-1)
            c_pf = np.asarray(catalog.center_pf, dtype=np.float64).reshape(-1, 3)
            a = np.asarray(catalog.a_m, dtype=np.float64).reshape(-1)
            b = np.asarray(catalog.b_m, dtype=np.float64).reshape(-1)
            ang = np.asarray(catalog.angle_rad, dtype=np.float64).reshape(-1)
        except AttributeError as e:
            raise InputError(f"catalog: {e}; expected a CraterCatalog (id, center_pf, a_m, b_m, angle_rad)") from None
        if not (len(ids) == len(c_pf) == len(a) == len(b) == len(ang)):
            raise InputError("catalog columns have different lengths")
        if np.any(~(a > 0)) or np.any(~(b > 0)):
            raise InputError("catalog a_m/b_m: expected semi-axes > 0 [m]")
        norm = np.linalg.norm(c_pf, axis=1)
        lat = np.arcsin(np.clip(c_pf[:, 2] / np.where(norm > 0, norm, 1.0), -1, 1))
        lon = np.arctan2(c_pf[:, 1], c_pf[:, 0])
        enu = enu_axes_pf(lat, lon)  # vectorised: one Rotation per crater took ~10 s per patch
        east = site.vector_from_pf(enu[:, :, 0])
        north = site.vector_from_pf(enu[:, :, 1])
        up = site.vector_from_pf(enu[:, :, 2])
        ca, sa = np.cos(ang)[:, None], np.sin(ang)[:, None]
        dd = _depth_to_diameter(catalog, len(ids))
        rec = getattr(catalog, "visible", None)
        if rec is not None:
            rec = np.asarray(rec, dtype=bool).reshape(-1)
            if rec.shape != (len(ids),):
                raise InputError(f"catalog visible: {rec.size} values: expected {len(ids)}")
        scale = _crest_scale(catalog, len(ids))
        a, b = a * scale, b * scale
        return cls(
            ids=ids,
            center_site=site.from_pf(c_pf),
            e1_site=ca * east + sa * north,
            e2_site=-sa * east + ca * north,
            up_site=up,
            a_m=a,
            b_m=b,
            depth_to_diameter=dd,
            recognisable=rec,
            crest_scale=scale,
        )

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, mask: NDArray) -> CraterGeometry:
        return CraterGeometry(*(None if (v := getattr(self, f)) is None else v[mask] for f in self.__dataclass_fields__))

    def rim_points(self, n: int = tol.RIM_SAMPLES) -> NDArray[np.float64]:
        """(K, n, 3) points on the rim ellipses, site frame [m]."""
        t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        x = self.a_m[:, None, None] * np.cos(t)[None, :, None]
        y = self.b_m[:, None, None] * np.sin(t)[None, :, None]
        return self.center_site[:, None, :] + x * self.e1_site[:, None, :] + y * self.e2_site[:, None, :]

    def id_at(self, points_site: NDArray) -> NDArray[np.int64]:
        """Id of the smallest crater whose rim ellipse contains each point (-1: none).

        A point is inside when its orthogonal projection on the crater's rim plane lies
        inside the rim ellipse (and within ``1.5 a`` of the centre in site x and y). Where
        rims nest, the crater of smallest rim area wins (equal areas: the later catalog
        row), as if craters were painted largest first.

        Vectorised: points are binned on a site-plane grid (sorted by cell); each crater's
        ``1.5 a`` box covers a few rows of cells, i.e. contiguous runs of the sorted points,
        and only those (point, crater) pairs are tested.
        """
        p = np.asarray(points_site, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(p), -1, dtype=np.int64)
        if not len(self) or not len(p):
            return out
        paint = np.argsort(-(self.a_m * self.b_m), kind="stable")  # painting order
        rank = np.empty(len(self), dtype=np.int64)
        rank[paint] = np.arange(len(self))
        reach = 1.5 * self.a_m
        c = self.center_site
        px, py = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
        x0, y0 = float(px.min()), float(py.min())
        sx, sy = max(float(px.max()) - x0, 1e-9), max(float(py.max()) - y0, 1e-9)
        # ~4 points per cell on average, at most 4096 cells per side.
        cell = max(math.sqrt(sx * sy * 1.0 / len(p)), max(sx, sy) / 4096.0, 1e-9)
        nx, ny = int(sx // cell) + 1, int(sy // cell) + 1
        key = np.minimum(((py - y0) / cell).astype(np.int64), ny - 1) * nx
        key += np.minimum(((px - x0) / cell).astype(np.int64), nx - 1)
        order = np.argsort(key)
        skey = key[order]
        # Coordinates sorted by cell: each crater reads a few contiguous runs of them.
        spx, spy, spz = px[order], py[order], np.ascontiguousarray(p[:, 2])[order]
        # Cell rows of every crater box, clipped to the grid (none when outside).
        cx0 = np.maximum(np.floor((c[:, 0] - reach - x0) / cell), 0).astype(np.int64)
        cx1 = np.minimum(np.floor((c[:, 0] + reach - x0) / cell), nx - 1).astype(np.int64)
        cy0 = np.maximum(np.floor((c[:, 1] - reach - y0) / cell), 0).astype(np.int64)
        cy1 = np.minimum(np.floor((c[:, 1] + reach - y0) / cell), ny - 1).astype(np.int64)
        nrow = np.where(cx1 >= cx0, np.maximum(cy1 - cy0 + 1, 0), 0)
        k_run = np.repeat(np.arange(len(self)), nrow)
        if not len(k_run):
            return out
        row = cy0[k_run] + np.arange(len(k_run)) - np.repeat(np.cumsum(nrow) - nrow, nrow)
        a = np.searchsorted(skey, row * nx + cx0[k_run], side="left")
        n_run = np.searchsorted(skey, row * nx + cx1[k_run], side="right") - a
        keep = n_run > 0
        k_run, a, n_run = k_run[keep], a[keep], n_run[keep]
        # Per crater (rows): centre, reach, e1 / a, e2 / b.
        coef = np.vstack([c.T, reach, (self.e1_site / self.a_m[:, None]).T, (self.e2_site / self.b_m[:, None]).T])
        best = np.full(len(p), -1, dtype=np.int64)
        ends = np.cumsum(n_run)
        lo = 0
        while lo < len(n_run):  # chunks of ~2^18 pairs keep the temporaries in cache
            hi = max(int(np.searchsorted(ends, ends[lo] - n_run[lo] + _PAIR_CHUNK, side="right")), lo + 1)
            n = n_run[lo:hi]
            kr = k_run[lo:hi]
            pos = np.arange(int(n.sum())) + np.repeat(a[lo:hi] - (np.cumsum(n) - n), n)
            q = np.repeat(coef[:, kr], n, axis=1)  # (10, pairs), contiguous rows
            dx, dy, dz = spx[pos] - q[0], spy[pos] - q[1], spz[pos] - q[2]
            inside = (np.abs(dx) <= q[3]) & (np.abs(dy) <= q[3])
            x = dx * q[4] + dy * q[5] + dz * q[6]
            y = dx * q[7] + dy * q[8] + dz * q[9]
            inside &= x * x + y * y <= 1.0
            np.maximum.at(best, pos[inside], rank[np.repeat(kr, n)[inside]])
            lo = hi
        got = best >= 0
        out[order[got]] = self.ids[paint[best[got]]]
        return out

    def id_at_reference(self, points_site: NDArray) -> NDArray[np.int64]:
        """Unvectorised :meth:`id_at` (one crater at a time, largest first); for the tests."""
        p = np.asarray(points_site, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(p), -1, dtype=np.int64)
        for k in np.argsort(-(self.a_m * self.b_m), kind="stable"):
            d = p - self.center_site[k]
            reach = 1.5 * self.a_m[k]
            x = d @ self.e1_site[k] / self.a_m[k]
            y = d @ self.e2_site[k] / self.b_m[k]
            box = (np.abs(d[:, 0]) <= reach) & (np.abs(d[:, 1]) <= reach)
            out[box & (x * x + y * y <= 1.0)] = self.ids[k]
        return out


def _crest_scale(catalog: Any, n: int) -> NDArray[np.float64]:
    """(n,) crest_diameter_m / diameter_m of a catalog (1 where it has no crest column)."""
    crest, diam = getattr(catalog, "crest_diameter_m", None), getattr(catalog, "diameter_m", None)
    if crest is None or diam is None:
        return np.ones(n)
    crest = np.asarray(crest, dtype=np.float64).reshape(-1)
    diam = np.asarray(diam, dtype=np.float64).reshape(-1)
    if crest.shape != (n,) or diam.shape != (n,):
        raise InputError(f"catalog crest_diameter_m / diameter_m: {crest.size} / {diam.size} values: expected {n}")
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where((diam > 0) & np.isfinite(crest) & (crest > 0), crest / diam, 1.0)
    return r


def _depth_to_diameter(catalog: Any, n: int) -> NDArray[np.float64]:
    """(n,) depth_m / diameter_m of a catalog; NaN where either is missing or not positive."""
    depth, diam = getattr(catalog, "depth_m", None), getattr(catalog, "diameter_m", None)
    if depth is None or diam is None:
        return np.full(n, np.nan)
    depth = np.asarray(depth, dtype=np.float64).reshape(-1)
    diam = np.asarray(diam, dtype=np.float64).reshape(-1)
    if depth.shape != (n,) or diam.shape != (n,):
        raise InputError(f"catalog depth_m / diameter_m: {depth.size} / {diam.size} values: expected {n}")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(diam > 0, depth / diam, np.nan)


# --------------------------------------------------------------------------- conics


def ellipse_conic_plane(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """(K, 3, 3) conic ``diag(1/a^2, 1/b^2, -1)`` of axis-aligned ellipses in plane coords."""
    q = np.zeros((len(a), 3, 3))
    q[:, 0, 0] = 1.0 / a**2
    q[:, 1, 1] = 1.0 / b**2
    q[:, 2, 2] = -1.0
    return q


def normalize_conic(c: NDArray) -> NDArray[np.float64]:
    """Scale conics (K, 3, 3) so the 2x2 block is positive definite and det = -1."""
    c = np.array(c, dtype=np.float64)
    sign = np.where(c[:, 0, 0] + c[:, 1, 1] < 0, -1.0, 1.0)
    c *= sign[:, None, None]
    det = np.linalg.det(c)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.cbrt(-det)
        return c / np.where(s > 0, s, np.nan)[:, None, None]


def ellipse_from_conic(c: NDArray) -> dict[str, NDArray[np.float64]]:
    """Centre, semi-axes (a >= b) and angle (from +u towards +v, [0, pi)) of conics (K, 3, 3).

    Non-ellipses (hyperbolae, degenerate) give NaN.
    """
    c = np.asarray(c, dtype=np.float64)
    m = 0.5 * (c[:, :2, :2] + np.swapaxes(c[:, :2, :2], 1, 2))
    g = c[:, :2, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        det_m = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] ** 2
        ok = det_m > 0
        m_safe = np.where(ok[:, None, None], m, np.eye(2))
        x0 = -np.linalg.solve(m_safe, g[:, :, None])[:, :, 0]
        f0 = np.einsum("ki,ki->k", g, x0) + c[:, 2, 2]
        lam, vec = np.linalg.eigh(m_safe / np.where(ok, -f0, 1.0)[:, None, None])
        ok &= (lam[:, 0] > 0) & (lam[:, 1] > 0)
        a = 1.0 / np.sqrt(lam[:, 0])
        b = 1.0 / np.sqrt(lam[:, 1])
        ang = np.mod(np.arctan2(vec[:, 1, 0], vec[:, 0, 0]), np.pi)
    nan = np.where(ok, 0.0, np.nan)
    return {"u": x0[:, 0] + nan, "v": x0[:, 1] + nan, "a": a + nan, "b": b + nan, "angle": ang + nan}


def fit_ellipse_conic(points: NDArray) -> NDArray[np.float64]:
    """Algebraic least-squares conic through point sets (K, n, 2) (n >= 5), as (K, 3, 3).

    Coordinates are centred and scaled per set first (Hartley-style) for conditioning.
    """
    p = np.asarray(points, dtype=np.float64)
    mu = p.mean(axis=1, keepdims=True)
    s = np.sqrt(np.mean(np.sum((p - mu) ** 2, axis=2), axis=1))[:, None, None]
    q = (p - mu) / s
    x, y = q[..., 0], q[..., 1]
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=2)
    _, _, vt = np.linalg.svd(design)
    A, B, Cc, D, E, F = np.moveaxis(vt[:, -1, :], 1, 0)
    cn = np.zeros((len(p), 3, 3))
    cn[:, 0, 0], cn[:, 0, 1], cn[:, 1, 1] = A, B / 2, Cc
    cn[:, 0, 2], cn[:, 1, 2], cn[:, 2, 2] = D / 2, E / 2, F
    cn[:, 1, 0], cn[:, 2, 0], cn[:, 2, 1] = cn[:, 0, 1], cn[:, 0, 2], cn[:, 1, 2]
    # Undo the normalisation: q = T p with T = [[1/s, 0, -mu/s], [0, 1/s, -mu/s], [0, 0, 1]].
    t = np.zeros((len(p), 3, 3))
    t[:, 0, 0] = t[:, 1, 1] = 1.0 / s[:, 0, 0]
    t[:, 0, 2] = -mu[:, 0, 0] / s[:, 0, 0]
    t[:, 1, 2] = -mu[:, 0, 1] / s[:, 0, 0]
    t[:, 2, 2] = 1.0
    return np.swapaxes(t, 1, 2) @ cn @ t


def image_conics(geom: CraterGeometry, camera: Camera, pose: Pose) -> NDArray[np.float64]:
    """Exact pinhole image conics (K, 3, 3) of the rim ellipses, normalised (det = -1)."""
    r = pose.site_from_cam.inv().as_matrix()
    cols = np.stack(
        [geom.e1_site @ r.T, geom.e2_site @ r.T, (geom.center_site - pose.position_site) @ r.T], axis=2
    )
    h = camera.K[None, :, :] @ cols
    with np.errstate(invalid="ignore", divide="ignore"):
        hinv = np.linalg.inv(h)
    c = np.swapaxes(hinv, 1, 2) @ ellipse_conic_plane(geom.a_m, geom.b_m) @ hinv
    return normalize_conic(c)


# --------------------------------------------------------------------------- label table


def empty_table() -> dict[str, NDArray]:
    """A label table with no rows (correct dtypes)."""
    t = {k: np.zeros(0, dtype=np.float64) for k in LABEL_COLUMNS}
    t["crater_id"] = np.zeros(0, dtype=np.int64)
    t["visible"] = np.zeros(0, dtype=bool)
    return t


def _cull(geom: CraterGeometry, camera: Camera, pose: Pose, min_px: float) -> NDArray[np.bool_]:
    """Craters that may be in view and at least ``min_px`` across (coarse, conservative)."""
    pc = pose.cam_from_site(geom.center_site)
    rng = np.linalg.norm(pc, axis=1)
    r_px = camera.fx * geom.a_m / np.maximum(rng, 1e-9)
    front = pc[:, 2] > geom.a_m
    uv = camera.project_pinhole(np.where(front[:, None], pc, 1.0))
    # With distortion the pinhole position can differ from the observed one; be generous.
    margin = r_px + 0.25 * max(camera.width, camera.height) * camera.has_distortion
    inside = (
        (uv[:, 0] > -margin) & (uv[:, 0] < camera.width + margin)
        & (uv[:, 1] > -margin) & (uv[:, 1] < camera.height + margin)
    )  # fmt: skip
    return front & inside & (2.0 * np.sqrt(geom.a_m * geom.b_m) * camera.fx / np.maximum(rng, 1e-9) >= min_px)


def crater_labels(
    catalog: Any,
    camera: Camera,
    pose: Pose,
    site: SiteFrame,
    sun: Sun,
    *,
    ground_truth: Any = None,
    min_diameter_px: float = 3.0,
    min_depth_to_diameter: float | None = 0.0,
    geometry: CraterGeometry | None = None,
) -> dict[str, NDArray]:
    """The label table of one frame (columns :data:`LABEL_COLUMNS`).

    Parameters
    ----------
    catalog : CraterCatalog
        Catalog craters (ignored when ``geometry`` is given).
    camera : Camera
    pose : Pose
        Camera pose in ``site``.
    site : SiteFrame
        Frame of the pose (the patch's).
    sun : Sun
    ground_truth : GroundTruth, optional
        The frame's layers; without it rim_visible_fraction and shadow_fraction are NaN and
        ``visible`` only checks the image bounds and the size.
    min_diameter_px : float
        Smallest diameter that counts as visible.
    min_depth_to_diameter : float or None
        Shallower craters (current depth / diameter) are not visible (module docstring);
        0 disables the test; None: the catalog's own ``visible`` decides (the terrain's
        recognisability threshold, which is lower for the shallow large complex craters).
    geometry : CraterGeometry, optional
        Precomputed :meth:`CraterGeometry.from_catalog` (reuse across frames).

    Returns
    -------
    dict of (K,) numpy arrays, one row per crater possibly in view, by increasing id.
    """
    geom = geometry if geometry is not None else CraterGeometry.from_catalog(catalog, site)
    if not len(geom):
        return empty_table()
    geom = geom.subset(_cull(geom, camera, pose, min(LIST_MIN_DIAMETER_PX, min_diameter_px)))
    rim = geom.rim_points()
    k, n = rim.shape[:2]
    rim_cam = pose.cam_from_site(rim.reshape(-1, 3)).reshape(k, n, 3)
    geom = geom.subset(np.all(rim_cam[:, :, 2] > 0, axis=1))  # the whole rim in front
    rim_cam = rim_cam[np.all(rim_cam[:, :, 2] > 0, axis=1)]
    if not len(geom):
        return empty_table()
    order = np.argsort(geom.ids, kind="stable")
    geom, rim_cam = geom.subset(order), rim_cam[order]
    k = len(geom)

    conic = image_conics(geom, camera, pose)
    rim_px = camera.project(rim_cam.reshape(-1, 3)).reshape(k, n, 2)
    ell = ellipse_from_conic(fit_ellipse_conic(rim_px) if camera.has_distortion else conic)
    center_cam = pose.cam_from_site(geom.center_site)
    uc = camera.project(center_cam)
    rng = np.linalg.norm(center_cam, axis=1)
    cos_i = np.clip(geom.up_site @ sun.direction_site, -1.0, 1.0)
    table = {
        "crater_id": geom.ids.astype(np.int64),
        "u_px": ell["u"], "v_px": ell["v"], "a_px": ell["a"], "b_px": ell["b"],
        "angle_rad": ell["angle"], "u_center_px": uc[:, 0], "v_center_px": uc[:, 1],
        "diameter_px": 2.0 * np.sqrt(ell["a"] * ell["b"]),
        "rim_visible_fraction": np.full(k, np.nan), "shadow_fraction": np.full(k, np.nan),
        "incidence_deg": np.degrees(np.arccos(cos_i)), "range_m": rng,
        "depth_to_diameter": (np.full(k, np.nan) if geom.depth_to_diameter is None
                              else np.asarray(geom.depth_to_diameter, dtype=np.float64)),
    }  # fmt: skip
    scale = np.ones(k) if geom.crest_scale is None else geom.crest_scale
    table["catalog_diameter_px"] = table["diameter_px"] / scale
    if ground_truth is not None:
        table["rim_visible_fraction"] = _rim_visible(geom, rim_cam, rim_px, camera, ground_truth)
        table["shadow_fraction"] = _shadow_fraction(conic, table, camera, ground_truth)
    in_image = camera.in_image(np.column_stack([table["u_px"], table["v_px"]]))
    visible = in_image & (table["diameter_px"] >= min_diameter_px)
    if min_depth_to_diameter is None:
        if geom.recognisable is not None:
            visible &= geom.recognisable
        else:
            visible &= ~(table["depth_to_diameter"] < DEFAULT_MIN_DEPTH_TO_DIAMETER)
    else:
        visible &= ~(table["depth_to_diameter"] < min_depth_to_diameter)  # NaN (unknown) passes
    if ground_truth is not None:
        visible &= table["rim_visible_fraction"] >= 0.5
        visible &= ~(table["shadow_fraction"] >= 1.0)
    table["visible"] = visible
    for name, (i, j) in zip(("c00", "c01", "c02", "c11", "c12", "c22"),
                            ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), strict=True):
        table[name] = conic[:, i, j]
    return {key: table[key] for key in LABEL_COLUMNS}


def _rim_visible(geom, rim_cam, rim_px, camera: Camera, gt) -> NDArray[np.float64]:
    k, n = rim_px.shape[:2]
    flat = rim_px.reshape(-1, 2)
    ok = camera.in_image(flat) & np.all(np.isfinite(flat), axis=1)
    col = np.clip(np.rint(flat[:, 0]).astype(np.int64, copy=False), 0, camera.width - 1)
    row = np.clip(np.rint(flat[:, 1]).astype(np.int64, copy=False), 0, camera.height - 1)
    r_layer = gt.range_m[row, col].astype(np.float64)
    r_pt = np.linalg.norm(rim_cam.reshape(-1, 3), axis=1)
    d = np.repeat(2.0 * np.sqrt(geom.a_m * geom.b_m), n)
    slack = tol.RIM_OCCLUSION_DIAMETER_FRACTION * d + tol.RIM_OCCLUSION_PX * r_pt / camera.fx
    seen = ok & (np.isnan(r_layer) | (r_layer >= r_pt - slack))
    return seen.reshape(k, n).mean(axis=1)


@lru_cache(maxsize=4)
def _undistorted_pixel_grid(camera: Camera) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(H, W) undistorted (pinhole) coordinates of every pixel centre (cached per camera)."""
    from .groundtruth import pixel_center_rays_cam

    rays = pixel_center_rays_cam(camera)
    und_u = (camera.fx * rays[:, 0] / rays[:, 2] + camera.cx).reshape(camera.height, camera.width)
    und_v = (camera.fy * rays[:, 1] / rays[:, 2] + camera.cy).reshape(camera.height, camera.width)
    und_u.setflags(write=False)
    und_v.setflags(write=False)
    return und_u, und_v


#: Window sizes [px] of the batched shadow-fraction evaluation; larger craters loop.
_WINDOWS = (8, 16, 32, 64)


def _conic_q(c, uu, vv):
    return (c[0, 0] * uu * uu + 2 * c[0, 1] * uu * vv + c[1, 1] * vv * vv
            + 2 * c[0, 2] * uu + 2 * c[1, 2] * vv + c[2, 2])  # fmt: skip


def _shadow_fraction(conic, table, camera: Camera, gt) -> NDArray[np.float64]:
    """Unlit fraction of the terrain pixel centres inside each exact conic (NaN: none).

    The pixel box ``centre +- (a + 2)`` of each crater is searched; boxes up to 64 px are
    evaluated together in fixed-size windows, larger ones one by one.
    """
    und_u, und_v = _undistorted_pixel_grid(camera)
    out = np.full(len(conic), np.nan)
    u, v, a = table["u_px"], table["v_px"], table["a_px"]
    ok = np.isfinite(u + v + a)
    r = np.where(ok, a, 0.0) + 2.0
    uf, vf = np.where(ok, u, -1e9), np.where(ok, v, -1e9)
    with np.errstate(invalid="ignore"):
        c0 = np.clip(np.floor(uf - r), 0, camera.width).astype(np.int64)
        c1 = np.clip(np.ceil(uf + r) + 1, 0, camera.width).astype(np.int64)
        r0 = np.clip(np.floor(vf - r), 0, camera.height).astype(np.int64)
        r1 = np.clip(np.ceil(vf + r) + 1, 0, camera.height).astype(np.int64)
    todo = ok & (c1 > c0) & (r1 > r0)
    size = np.maximum(c1 - c0, r1 - r0)
    for w in _WINDOWS:
        sel = np.nonzero(todo & (size <= w))[0]
        todo[sel] = False
        if not len(sel):
            continue
        k = np.arange(w)
        rows = r0[sel, None] + k  # (n, w)
        cols = c0[sel, None] + k
        valid = (rows < r1[sel, None])[:, :, None] & (cols < c1[sel, None])[:, None, :]
        rr = np.minimum(rows, camera.height - 1)[:, :, None]
        cc = np.minimum(cols, camera.width - 1)[:, None, :]
        uu, vv = und_u[rr, cc], und_v[rr, cc]
        cs = np.moveaxis(conic[sel], 0, -1)[:, :, :, None, None]  # (3, 3, n, 1, 1)
        q = _conic_q(cs, uu, vv)
        inside = (q <= 0) & gt.hit[rr, cc] & valid
        n_in = inside.sum(axis=(1, 2))
        n_lit = (inside & gt.lit[rr, cc]).sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            out[sel] = np.where(n_in > 0, 1.0 - n_lit / np.maximum(n_in, 1), np.nan)
    for i in np.nonzero(todo)[0]:
        uu, vv = und_u[r0[i] : r1[i], c0[i] : c1[i]], und_v[r0[i] : r1[i], c0[i] : c1[i]]
        inside = (_conic_q(conic[i], uu, vv) <= 0) & gt.hit[r0[i] : r1[i], c0[i] : c1[i]]
        if inside.any():
            out[i] = 1.0 - gt.lit[r0[i] : r1[i], c0[i] : c1[i]][inside].mean()
    return out


# --------------------------------------------------------------------------- CSV


def write_labels_csv(table: dict[str, NDArray], path: str | os.PathLike) -> Path:
    """Write a label table as CSV (header = column names; atomic temp-file + rename)."""
    path = Path(path)
    cols = [c for c in LABEL_COLUMNS if c in table] + [c for c in table if c not in LABEL_COLUMNS]
    n = len(next(iter(table.values()))) if table else 0
    lines = [",".join(cols)]
    for i in range(n):
        row = []
        for c in cols:
            v = table[c][i]
            if isinstance(v, np.bool_ | bool):
                row.append("true" if v else "false")
            elif isinstance(v, np.integer | int):
                row.append(str(int(v)))
            else:
                row.append("nan" if not np.isfinite(v) else repr(float(v)))
        lines.append(",".join(row))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
        os.replace(tmp, path)
    except OSError as e:
        raise OutputError(f"{path}: cannot write the label table ({e})") from None
    return path


__all__ = [
    "LABEL_COLUMNS", "CraterGeometry", "crater_labels", "ellipse_from_conic", "fit_ellipse_conic",
    "image_conics", "normalize_conic", "write_labels_csv", "empty_table",
]  # fmt: skip
