"""LIDAR scans and the view-as-DEM over ray casts on the rendered terrain.

Wire layouts (``pan_protocol_lib.cpp``): SetLidarParameters (265) sends 32 words (20 fields,
then padding); GetLidarMeasurementS (34) / D (32) send position, quaternion and 18 motion
terms (floats / doubles); the LidarMeasurement reply (10) echoes the 20 fields padded to 32
words, then a byte count and ``2 B (W N) (H M)`` PANGU floats (B: one block per result flag
set, W x H beams, N x M sub-samples). The geometry below is lunarsim's reading of the
library's comments; where they are silent it is our choice (marked *ours*):

* scan type 0 only ("TV scan": left to right, top to bottom); other types are refused;
* result flags: bit 0 (range/slope: range [m] and the cosine of the incidence angle, as
  GetLidarPulseResult gives them; a miss gives range -1, cosine 0) and bit 1 (azimuth and
  elevation [deg] of each sample); bits 2 (corner cubes), 3 (emission times) and 16-18
  (scan directions) are refused; blocks in flag order, each sample a pair (*ours*);
* sample (k, l) of the W N x H M grid looks at azimuth ``az + ((k + 1/2) / (W N) - 1/2) fx``
  and elevation ``el + (1/2 - (l + 1/2) / (H M)) fy`` [deg] (*ours*), from the LIDAR's
  position along the direction (sin az cos el, cos az cos el, sin el) of its base axes (x
  right, y boresight, z up), turned into the world by the quaternion exactly as the camera's
  (:mod:`lunarsim.server.conventions`);
* the scan is instantaneous: non-zero velocities, rates, accelerations or jerks are refused.

GetViewAsDEM (31) (*ours*, from the library's description): an ``nx`` x ``ny`` grid in the
camera's image plane, ``dx`` apart to the right and ``dy`` apart upwards, centred on the
camera; each sample casts a ray along the boresight and reports ``rd - t`` (t: distance to
the terrain); rows of increasing x, rows in order of decreasing y (top row first).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import codec
from . import conventions as conv
from .codec import ErrorCode, ProtocolError

#: Field names of SetLidarParameters, in wire order, with their types.
LIDAR_FIELDS = (("fx", "f"), ("fy", "f"), ("nx", "u"), ("ny", "u"), ("tx", "f"), ("ty", "f"), ("n", "u"),
                ("m", "u"), ("t", "u"), ("fl", "u"), ("az", "f"), ("el", "f"), ("th", "f"), ("wx", "f"),
                ("wy", "f"), ("faz", "f"), ("fel", "f"), ("toff", "f"), ("taz0", "f"), ("tel0", "f"))  # fmt: skip
SUPPORTED_FLAGS = 0b11


@dataclass(frozen=True)
class LidarParameters:
    values: tuple

    @classmethod
    def from_request(cls, args: tuple) -> LidarParameters:
        p = dict(zip([n for n, _ in LIDAR_FIELDS], args[: len(LIDAR_FIELDS)], strict=True))
        if p["t"] != 0:
            raise ProtocolError(ErrorCode.UNSUPPORTED, f"SET_LIDAR_PARAMETERS: scan type {p['t']}: lunarsim "
                                "supports type 0 (TV scan) only")  # fmt: skip
        if p["fl"] & ~SUPPORTED_FLAGS or not p["fl"]:
            raise ProtocolError(ErrorCode.UNSUPPORTED, f"SET_LIDAR_PARAMETERS: flags 0x{p['fl']:x}: lunarsim "
                                "returns range/slope (bit 0) and azimuth/elevation (bit 1) only")  # fmt: skip
        if min(p["nx"], p["ny"], p["n"], p["m"]) < 1:
            raise ProtocolError(ErrorCode.BAD_ARGUMENT, "SET_LIDAR_PARAMETERS: nx, ny, n, m must be >= 1")
        if p["nx"] * p["n"] * p["ny"] * p["m"] > codec.MAX_ELEMENTS:
            raise ProtocolError(ErrorCode.TOO_LARGE, f"SET_LIDAR_PARAMETERS: {p['nx'] * p['n']} x "
                                f"{p['ny'] * p['m']} samples: at most {codec.MAX_ELEMENTS}")  # fmt: skip
        if not all(math.isfinite(p[k]) for k in ("fx", "fy", "az", "el")) or not (0 <= p["fx"] < 360 and 0 <= p["fy"] <= 180):
            raise ProtocolError(ErrorCode.BAD_ARGUMENT, "SET_LIDAR_PARAMETERS: fields of view fx in [0, 360), "
                                "fy in [0, 180] deg and a finite centre azimuth/elevation expected")  # fmt: skip
        return cls(tuple(args[: len(LIDAR_FIELDS)]))

    def __getitem__(self, name: str):
        return self.values[[n for n, _ in LIDAR_FIELDS].index(name)]

    def echo(self) -> bytes:
        """The 32 parameter words of the reply."""
        out = [codec.ulong(v) if t == "u" else codec.encode_floats([v]) for (_, t), v in zip(LIDAR_FIELDS, self.values, strict=True)]
        return b"".join(out) + codec.ulong(0) * (32 - len(LIDAR_FIELDS))

    def directions_base(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample azimuths, elevations [deg] (scan order) and unit directions in the base axes."""
        w, h = self["nx"] * self["n"], self["ny"] * self["m"]
        az = self["az"] + ((np.arange(w) + 0.5) / w - 0.5) * self["fx"]
        el = self["el"] + (0.5 - (np.arange(h) + 0.5) / h) * self["fy"]
        az, el = (a.ravel() for a in np.meshgrid(az, el))
        a, e = np.radians(az), np.radians(el)
        return az, el, np.column_stack([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)])


def measurement(service, view, params: LidarParameters | None, args: tuple) -> bytes:
    """LidarMeasurement reply for GetLidarMeasurementS/D arguments (position, q, motion)."""
    if params is None:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, "GET_LIDAR_MEASUREMENT: send SET_LIDAR_PARAMETERS (265) first")
    if any(v != 0 for v in args[7:]):
        raise ProtocolError(ErrorCode.UNSUPPORTED, "GET_LIDAR_MEASUREMENT: lunarsim scans are instantaneous: "
                            "velocities, rates, accelerations and jerks must be 0")  # fmt: skip
    pose = conv.pose_from_quaternion(args[:3], args[3:7])
    site_from_base = pose.site_from_cam * conv._PANBASE_FROM_CV.inv()
    az, el, d_base = params.directions_base()
    d = site_from_base.apply(d_base)
    hit, t, n = service.cast(view, np.broadcast_to(pose.position_site, d.shape), d)
    blocks = []
    if params["fl"] & 1:
        cos_i = np.where(hit, np.abs(np.sum(np.nan_to_num(n) * d, axis=1)), 0.0)
        blocks.append(np.column_stack([np.where(hit, t, -1.0), cos_i]))
    if params["fl"] & 2:
        blocks.append(np.column_stack([az, el]))
    data = codec.encode_floats(np.concatenate(blocks)) if blocks else b""
    return codec.ulong(codec.Reply.LIDAR_MEASUREMENT) + params.echo() + codec.ulong(len(data)) + data


def view_as_dem(service, view, args: tuple) -> bytes:
    """FloatArray reply of GetViewAsDEM (31) (see the module docstring)."""
    cid, _boulders, nx, ny, dx, dy, rd = args
    if cid not in (0, 1):
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"GET_VIEW_AS_DEM: camera {cid}: lunarsim serves camera 0 "
                            "(1, the library's 'remote camera', is the same camera)")  # fmt: skip
    if nx * ny > codec.MAX_ELEMENTS:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"GET_VIEW_AS_DEM: {nx} x {ny} samples: at most {codec.MAX_ELEMENTS}")
    if not all(math.isfinite(v) for v in (dx, dy, rd)) or dx <= 0 or dy <= 0:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, "GET_VIEW_AS_DEM: spacings dx, dy > 0 and a finite rd expected")
    rot = view.pose.site_from_cam
    right, up, fwd = rot.apply([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    i, j = np.meshgrid((np.arange(nx) - (nx - 1) / 2) * dx, ((ny - 1) / 2 - np.arange(ny)) * dy)
    o = view.pose.position_site + i.reshape(-1, 1) * right + j.reshape(-1, 1) * up
    hit, t, _ = service.cast(view, o, np.broadcast_to(fwd, o.shape))
    return codec.float_array(np.where(hit, rd - t, 0.0), hit)
