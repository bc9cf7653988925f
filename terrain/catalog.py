"""The crater catalog: georeferenced ground truth for labels and the nav crater database."""

from __future__ import annotations

import csv
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lunarsim.errors import InputError, OutputError
from lunarsim.frames import MOON, latlon_to_pf

_CSV_COLUMNS = ("id", "lat_rad", "lon_rad", "x_pf_m", "y_pf_m", "z_pf_m", "diameter_m", "depth_m",
                "rim_height_m", "age_gyr", "degradation", "a_m", "b_m", "angle_rad", "crest_diameter_m",
                "visible")
#: Columns a catalog CSV may omit (older files): filled from the others.
_OPTIONAL = ("crest_diameter_m", "visible")


@dataclass(frozen=True)
class CraterCatalog:
    """Craters as columns (numpy arrays, all of length N).

    Attributes
    ----------
    id : (N,) int64
        Unique, deterministic crater id (encodes diameter band, world-map cell and index).
    lat_rad, lon_rad : (N,) float64
        Planetocentric latitude / longitude of the crater centre [rad].
    center_pf : (N, 3) float64
        Planet-fixed centre on the rim plane [m]: the plane through the rim crest,
        perpendicular to the local radial (up) direction.
    diameter_m : (N,) float64
        Fresh rim-crest diameter 2 sqrt(a b) [m] (the crater's size class).
    depth_m, rim_height_m : (N,) float64
        Current (degraded) rim-crest-to-floor depth and rim height above the pre-impact
        surface [m], measured on the radial profile like a DEM profile.
    age_gyr : (N,) float64
        Formation age [Gyr before present].
    degradation : (N,) float64
        Degradation state k*t [m^2] (topographic diffusion).
    a_m, b_m : (N,) float64
        Rim ellipse semi-axes [m], a >= b (circle: a = b = D/2).
    angle_rad : (N,) float64
        Major-axis direction in the local ENU tangent plane, from east towards north [rad].
    crest_diameter_m : (N,) float64
        Diameter of the current rim crest [m]: diffusion moves the crest of a degraded crater
        outward (up to ~1.4 D); default: diameter_m.
    visible : (N,) bool
        Recognisable crater: its d/D at least the terrain's visibility threshold and not
        obliterated by a younger crater (else 'ghost' relief); default: True.
    """

    id: NDArray[np.int64]
    lat_rad: NDArray[np.float64]
    lon_rad: NDArray[np.float64]
    center_pf: NDArray[np.float64]
    diameter_m: NDArray[np.float64]
    depth_m: NDArray[np.float64]
    rim_height_m: NDArray[np.float64]
    age_gyr: NDArray[np.float64]
    degradation: NDArray[np.float64]
    a_m: NDArray[np.float64]
    b_m: NDArray[np.float64]
    angle_rad: NDArray[np.float64]
    crest_diameter_m: NDArray[np.float64] | None = None
    visible: NDArray[np.bool_] | None = None

    def __post_init__(self):
        n = len(np.asarray(self.id))
        if self.crest_diameter_m is None:
            object.__setattr__(self, "crest_diameter_m", np.asarray(self.diameter_m, dtype=np.float64))
        if self.visible is None:
            object.__setattr__(self, "visible", np.ones(n, dtype=bool))
        for f in fields(self):
            dtype = {"id": np.int64, "visible": np.bool_}.get(f.name, np.float64)
            v = np.asarray(getattr(self, f.name), dtype=dtype)
            want = (n, 3) if f.name == "center_pf" else (n,)
            if v.shape != want:
                raise InputError(f"CraterCatalog.{f.name} has shape {v.shape}: expected {want}")
            object.__setattr__(self, f.name, v)

    @classmethod
    def empty(cls) -> CraterCatalog:
        """A catalog with no craters."""
        z = np.zeros(0)
        return cls(id=np.zeros(0, np.int64), lat_rad=z, lon_rad=z, center_pf=np.zeros((0, 3)),
                   diameter_m=z, depth_m=z, rim_height_m=z, age_gyr=z, degradation=z, a_m=z,
                   b_m=z, angle_rad=z)

    def __len__(self) -> int:
        return int(self.id.shape[0])

    def subset(self, mask: ArrayLike) -> CraterCatalog:
        """Rows selected by a boolean mask or an index array."""
        m = np.asarray(mask)
        return type(self)(**{f.name: getattr(self, f.name)[m] for f in fields(self)})

    def sorted_by_id(self) -> CraterCatalog:
        return self.subset(np.argsort(self.id, kind="stable"))

    @classmethod
    def concatenate(cls, parts: list[CraterCatalog]) -> CraterCatalog:
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    def query(
        self,
        *,
        center_pf: ArrayLike | None = None,
        radius_m: float | None = None,
        min_diameter_m: float | None = None,
        max_diameter_m: float | None = None,
    ) -> CraterCatalog:
        """Craters within ``radius_m`` (great-circle distance on the centres' sphere) of
        ``center_pf`` and with diameter in [min_diameter_m, max_diameter_m]."""
        keep = np.ones(len(self), dtype=bool)
        if (center_pf is None) != (radius_m is None):
            raise InputError("query: give center_pf and radius_m together")
        if center_pf is not None:
            c = np.asarray(center_pf, dtype=np.float64).reshape(3)
            if not radius_m >= 0:
                raise InputError(f"radius_m = {radius_m!r}: expected >= 0")
            u = self.center_pf / np.linalg.norm(self.center_pf, axis=1, keepdims=True)
            cu = c / np.linalg.norm(c)
            ang = np.arccos(np.clip(u @ cu, -1.0, 1.0))
            keep &= ang * np.linalg.norm(c) <= radius_m
        if min_diameter_m is not None:
            keep &= self.diameter_m >= min_diameter_m
        if max_diameter_m is not None:
            keep &= self.diameter_m <= max_diameter_m
        return self.subset(keep)

    def to_csv(self, path: str | Path) -> Path:
        """Write the catalog as CSV (columns: id, lat_rad, lon_rad, x/y/z_pf_m, diameter_m, ...)."""
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        try:
            with tmp.open("w", newline="", encoding="utf-8") as f:
                w = csv.writer(f)
                w.writerow(_CSV_COLUMNS)
                cols = [self.id, self.lat_rad, self.lon_rad, self.center_pf[:, 0], self.center_pf[:, 1],
                        self.center_pf[:, 2], self.diameter_m, self.depth_m, self.rim_height_m,
                        self.age_gyr, self.degradation, self.a_m, self.b_m, self.angle_rad,
                        self.crest_diameter_m, self.visible.astype(np.int64)]
                for row in zip(*(c.tolist() for c in cols), strict=True):
                    w.writerow([str(row[0])] + [repr(float(v)) for v in row[1:-1]] + [str(int(row[-1]))])
            tmp.replace(p)
        except OSError as e:
            raise OutputError(f"{p}: cannot write crater catalog ({e})") from None
        return p

    @classmethod
    def from_csv(cls, path: str | Path) -> CraterCatalog:
        """Read a catalog written by :meth:`to_csv` (round-trips exactly)."""
        p = Path(path)
        try:
            with p.open(newline="", encoding="utf-8") as f:
                r = csv.reader(f)
                header = next(r, None)
                rows = list(r)
        except OSError as e:
            raise InputError(f"{p}: cannot read crater catalog ({e})") from None
        names = tuple(header or ())
        required = tuple(c for c in _CSV_COLUMNS if c not in _OPTIONAL)
        if names not in (_CSV_COLUMNS, required):
            raise InputError(f"{p}: header = {header!r}: expected {list(_CSV_COLUMNS)}")
        if not rows:
            return cls.empty()
        try:
            ids = np.array([int(x[0]) for x in rows], dtype=np.int64)
            vals = np.array([[float(v) for v in x[1:]] for x in rows], dtype=np.float64)
        except (ValueError, IndexError):
            raise InputError(f"{p}: malformed row; expected {len(names)} numeric columns") from None
        if vals.shape[1] != len(names) - 1:
            raise InputError(f"{p}: malformed row; expected {len(names)} numeric columns")
        col = {name: vals[:, i - 1] for i, name in enumerate(names) if i > 0}
        return cls(id=ids, lat_rad=col["lat_rad"], lon_rad=col["lon_rad"],
                   center_pf=np.column_stack([col["x_pf_m"], col["y_pf_m"], col["z_pf_m"]]),
                   diameter_m=col["diameter_m"], depth_m=col["depth_m"],
                   rim_height_m=col["rim_height_m"], age_gyr=col["age_gyr"],
                   degradation=col["degradation"], a_m=col["a_m"], b_m=col["b_m"],
                   angle_rad=col["angle_rad"], crest_diameter_m=col.get("crest_diameter_m"),
                   visible=None if "visible" not in col else col["visible"] != 0)


def center_pf_from(lat_rad, lon_rad, rim_plane_height_m, radius_m: float = MOON.radius_m):
    """Planet-fixed rim-plane centres from lat/lon and the rim-plane height above the sphere."""
    return latlon_to_pf(lat_rad, lon_rad, rim_plane_height_m, radius_m=radius_m)
