"""Synthetic crater images for the detector tests (and benchmarks/bench_detect.py).

An analytic heightfield - a gently rough plane with paraboloid bowl craters (depth 0.2 D,
rim 0.04 D, ejecta falling off as (R/r)^3) - seen from nadir with 1 px = 1 height unit, shaded
with a Lambert or Lommel-Seeliger law and cast shadows found by ray-marching towards the Sun.
Sun azimuth is measured in the image from +u towards +v, the direction towards the Sun.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi


@dataclass
class SyntheticFrame:
    image: np.ndarray  # (H, W) uint16 DN
    u: np.ndarray  # crater centres [px]
    v: np.ndarray
    r: np.ndarray  # rim radius [px]
    sun_azimuth_rad: float
    sun_elevation_rad: float
    heights: np.ndarray

    @property
    def sun_dir_px(self):
        return (float(np.cos(self.sun_azimuth_rad)), float(np.sin(self.sun_azimuth_rad)))

    def labels(self, min_diameter_px: float = 10.0) -> dict[str, np.ndarray]:
        n = self.u.size
        return {
            "crater_id": np.arange(n, dtype=np.int64) + 1,
            "u_px": self.u, "v_px": self.v, "a_px": self.r, "b_px": self.r,
            "angle_rad": np.zeros(n), "diameter_px": 2 * self.r,
            "visible": 2 * self.r >= min_diameter_px,
            "incidence_deg": np.full(n, 90.0 - np.degrees(self.sun_elevation_rad)),
            "rim_visible_fraction": np.ones(n),
        }


def place_craters(rng, size, n, dmin, dmax, margin=4.0):
    """Non-overlapping craters (centres, radii), diameters log-uniform in [dmin, dmax]."""
    us, vs, rs = [], [], []
    tries = 0
    while len(rs) < n and tries < 20000:
        tries += 1
        r = 0.5 * float(np.exp(rng.uniform(np.log(dmin), np.log(dmax))))
        u, v = rng.uniform(r + margin, size[1] - 1 - r - margin), rng.uniform(r + margin, size[0] - 1 - r - margin)
        if all(np.hypot(u - a, v - b) > 1.6 * (r + c) + 2 for a, b, c in zip(us, vs, rs, strict=True)):
            us.append(u)
            vs.append(v)
            rs.append(r)
    return np.array(us), np.array(vs), np.array(rs)


def heightfield(size, u, v, r, rng, roughness=0.15):
    h = ndi.gaussian_filter(rng.normal(size=size), 6.0)
    h *= roughness / max(h.std(), 1e-12)
    yy, xx = np.mgrid[0:size[0], 0:size[1]].astype(np.float64)
    for uc, vc, rc in zip(u, v, r, strict=True):
        D = 2 * rc
        depth, rim = 0.2 * D, 0.04 * D
        y0, y1 = int(max(vc - 4 * rc, 0)), int(min(vc + 4 * rc + 1, size[0]))
        x0, x1 = int(max(uc - 4 * rc, 0)), int(min(uc + 4 * rc + 1, size[1]))
        rr = np.hypot(xx[y0:y1, x0:x1] - uc, yy[y0:y1, x0:x1] - vc) / rc
        prof = np.where(rr <= 1.0, depth * (rr**2 - 1.0) + rim, rim / np.maximum(rr, 1.0) ** 3)
        h[y0:y1, x0:x1] += prof
    return h


def shade(h, az, el, law="lambert", albedo=0.12):
    hv, hu = np.gradient(h)
    n = np.stack([-hu, -hv, np.ones_like(h)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    s = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    mu0 = np.clip(n @ s, 0.0, None)
    if law == "lambert":
        refl = albedo * mu0
    else:  # Lommel-Seeliger, nadir view (cos e ~ n_z)
        mu = n[..., 2]
        refl = albedo * mu0 / (mu0 + mu)
    # cast shadows: march towards the Sun
    ny, nx = h.shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(np.float64)
    lit = np.ones(h.shape, bool)
    tan_el = np.tan(el)
    span = h.max() - h.min()
    t = 0.5
    while t * tan_el <= span + 1e-9 and t < 2 * max(nx, ny):
        hs = ndi.map_coordinates(h, [yy + t * np.sin(az), xx + t * np.cos(az)], order=1, mode="nearest")
        lit &= hs <= h + t * tan_el + 1e-6
        t += 0.5
    return refl * lit


def make_frame(seed=0, size=(256, 256), n=15, dmin=10.0, dmax=60.0, az_deg=30.0, el_deg=45.0,
               law="lambert", noise=0.01, bits=12) -> SyntheticFrame:
    rng = np.random.default_rng(seed)
    u, v, r = place_craters(rng, size, n, dmin, dmax)
    h = heightfield(size, u, v, r, rng)
    az, el = np.radians(az_deg), np.radians(el_deg)
    refl = shade(h, az, el, law)
    ref = 0.12 * np.sin(el) if law == "lambert" else 0.12 * np.sin(el) / (np.sin(el) + 1)
    full = (2**bits - 1)
    dn = 0.02 * full + refl / ref * 0.4 * full  # flat ground at ~40 % of full scale
    dn = dn + rng.normal(0.0, noise * full, size)
    img = np.clip(np.round(dn), 0, full).astype(np.uint16)
    return SyntheticFrame(img, u, v, r, az, el, h)


def label_table(f: SyntheticFrame, el_deg: float, min_diameter_px: float) -> dict:
    """The frame's craters in the dataset label columns (circles, nadir, 1000 m range)."""
    lab = f.labels(min_diameter_px=min_diameter_px)
    n = f.u.size
    return {
        "crater_id": lab["crater_id"], "u_px": f.u, "v_px": f.v, "a_px": f.r, "b_px": f.r,
        "angle_rad": np.zeros(n), "diameter_px": 2 * f.r, "rim_visible_fraction": np.ones(n),
        "shadow_fraction": np.full(n, 0.3), "incidence_deg": np.full(n, 90.0 - el_deg),
        "range_m": np.full(n, 1000.0), "visible": np.ones(n, bool),
    }


def sun_dir_cam(az_deg: float, el_deg: float) -> list[float]:
    """Unit vector towards the Sun in the camera frame of a nadir camera (u = x, v = y)."""
    a, e = np.radians(az_deg), np.radians(el_deg)
    return [np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)]
